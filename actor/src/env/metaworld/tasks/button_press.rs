//! The task `button-press`, from `metaworld/envs/sawyer_button_press_v3.py`.
use super::{obj, pos_quat, v3, HAND_HIGH, HAND_LOW};
use crate::env::metaworld::rewards::{hamacher, long_tail};
use crate::env::metaworld::{add, dist, Arm, Episode, Evaluation, Field, Spec, Task, OBS_DIM};

/// `button-press-v3`: push the button in (along y).
#[derive(Default)]
pub(super) struct ButtonPress {
    button: usize,
    box_body: usize,
    hole: usize,
    button_start: usize,
}

static BUTTON_PRESS: Spec = Spec {
    xml: "sawyer_button_press.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.4f32 as f64, 0.2f32 as f64],
    random_low: &[-0.1, 0.85, 0.115],
    random_high: &[0.1, 0.9, 0.115],
    goal_low: HAND_LOW,
    goal_high: HAND_HIGH,
};

impl Task for ButtonPress {
    fn spec(&self) -> &'static Spec {
        &BUTTON_PRESS
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        (self.button, self.box_body) = ids!(arm, mjOBJ_BODY, "button", "box");
        (self.hole, self.button_start) = ids!(arm, mjOBJ_SITE, "hole", "buttonStart");
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        episode.obj_init_pos = v3(&draw());
        arm.set_body_pos(self.box_body, episode.obj_init_pos);
        // `_set_obj_xyz(0)`: the button's slide joint (qpos 9) back to 0, at rest.
        arm.data.qpos_mut()[9] = 0.0;
        arm.data.qvel_mut()[9] = 0.0;
        arm.forward();
        episode.target_pos = arm.site_xpos(self.hole);
        episode.extra = [(episode.target_pos[1] - arm.site_xpos(self.button_start)[1]).abs(), 0.0, 0.0];
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, add(arm.body_xpos(self.button), [0.0, -0.193, 0.0]), arm.data.xquat()[self.button]);
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], _action: &[f64]) -> Evaluation {
        let button = obj(obs);
        let tcp = arm.tcp_center();
        let tcp_to_obj = dist(button, tcp);
        let tcp_to_obj_init = dist(button, episode.init_tcp);
        let obj_to_target = (episode.target_pos[1] - button[1]).abs();
        let tcp_closed = obs[3].max(0.0);
        let near_button = long_tail(tcp_to_obj, 0.0, 0.05, tcp_to_obj_init);
        let pressed = long_tail(obj_to_target, 0.0, 0.005, episode.extra[0]);
        let mut reward = 2.0 * hamacher(tcp_closed, near_button);
        if tcp_to_obj <= 0.05 {
            reward += 8.0 * pressed;
        }
        Evaluation { reward, success: obj_to_target <= 0.02 }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "box")]
    }

    fn extra(&self) -> Option<(&'static str, usize)> {
        Some(("obj_to_target_init", 1))
    }
}
