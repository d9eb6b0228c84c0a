//! The task `assembly`, from `metaworld/envs/sawyer_assembly_peg_v3.py`.
use super::{draw_until, obj, pos_quat, v3, xy_dist, HAND_HIGH, HAND_LOW};
use crate::env::metaworld::rewards::{caging, long_tail, Density};
use crate::env::metaworld::{norm, sub, Arm, Episode, Evaluation, Field, Spec, Task, Vec3, OBS_DIM};

/// `assembly-v3` (`SawyerNutAssemblyEnvV3`): put the round nut over the peg.
#[derive(Default)]
pub(super) struct Assembly {
    nut_grasp: usize,
    nut: usize,
    nut_site: usize,
    peg: usize,
    peg_top: usize,
}

static ASSEMBLY: Spec = Spec {
    xml: "sawyer_assembly_peg.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.6f32 as f64, 0.2f32 as f64],
    random_low: &[0.0, 0.6, 0.02, -0.1, 0.75, 0.1],
    random_high: &[0.0, 0.6, 0.02, 0.1, 0.85, 0.1],
    goal_low: [-0.1, 0.75, 0.1],
    goal_high: [0.1, 0.85, 0.1],
};

impl Task for Assembly {
    fn spec(&self) -> &'static Spec {
        &ASSEMBLY
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        (self.nut_grasp, self.nut_site, self.peg_top) = ids!(arm, mjOBJ_SITE, "RoundNut-8", "RoundNut", "pegTop");
        (self.nut, self.peg) = ids!(arm, mjOBJ_BODY, "RoundNut", "peg");
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        let v = draw_until(draw, |v| xy_dist(&v[..2], &v[3..5]) >= 0.1);
        episode.obj_init_pos = v3(&v[..3]);
        episode.target_pos = v3(&v[3..]);
        arm.set_object(episode.obj_init_pos);
        arm.set_body_pos(self.peg, sub(episode.target_pos, [0.0, 0.0, 0.05]));
        arm.set_site_pos(self.peg_top, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.site_xpos(self.nut_grasp), arm.data.xquat()[self.nut]);
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], action: &[f64]) -> Evaluation {
        const WRENCH_HANDLE_LENGTH: f64 = 0.02;
        let hand = v3(&obs[..3]);
        let wrench = obj(obs);
        let wrench_center = arm.site_xpos(self.nut_site);
        let mut wrench_threshed = wrench;
        if (wrench[0] - hand[0]).abs() < WRENCH_HANDLE_LENGTH / 2.0 {
            wrench_threshed[0] = hand[0];
        }
        let ideal = [0.707, 0.0, 0.0, 0.707];
        let quat_error = norm(&[obs[7] - ideal[0], obs[8] - ideal[1], obs[9] - ideal[2], obs[10] - ideal[3]]);
        let reward_quat = (1.0 - quat_error / 0.4).max(0.0);
        let reward_grab = caging(arm, episode, action, wrench_threshed, 0.015, 0.02, 0.01, 0.01, Density::Medium);
        let (in_place, success) = assembly_in_place(wrench_center, episode.target_pos);
        let mut reward = (2.0 * reward_grab + 6.0 * in_place) * reward_quat;
        if success {
            reward = 10.0;
        }
        Evaluation { reward, success }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "peg"), (Field::SitePos, "pegTop")]
    }
}

/// `_reward_pos`: the nut's centre over the peg (aligned within 2 cm and below the peg's top).
fn assembly_in_place(wrench_center: Vec3, target: Vec3) -> (f64, bool) {
    let mut error = sub(target, wrench_center);
    let radius = norm(&error[..2]);
    let success = radius < 0.02 && error[2] > 0.0;
    let threshold = if success { 0.02 } else { 0.01 };
    let target_height = if radius > threshold { 0.02 * (radius - threshold).ln() + 0.2 } else { 0.0 };
    error[2] = target_height - wrench_center[2];
    let lifted = wrench_center[2] > 0.02 || radius < threshold;
    let scaled = norm(&[error[0], error[1], error[2] * 3.0]);
    let in_place = 0.1 * f64::from(u8::from(lifted)) + 0.9 * long_tail(scaled, 0.0, 0.02, 0.4);
    (in_place, success)
}
