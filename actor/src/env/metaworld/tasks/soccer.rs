//! The task `soccer`, from `metaworld/envs/sawyer_soccer_v3.py`.
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{draw_until, obj, own_caging, pos_quat, v3, xy_dist, Grip, HAND_HIGH, HAND_LOW};
use crate::env::metaworld::rewards::{long_tail, scipy_quat};
use crate::env::metaworld::{dist, norm, sub, Arm, Episode, Evaluation, Field, Spec, Task, Vec3, OBS_DIM};

/// `soccer-v3`: push the ball into the goal.
#[derive(Default)]
pub(super) struct Soccer {
    ball: usize,
    goal_body: usize,
    goal: usize,
}

static SOCCER: Spec = Spec {
    xml: "sawyer_soccer.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.6, 0.2],
    random_low: &[-0.1, 0.6, 0.03, -0.1, 0.8, 0.0],
    random_high: &[0.1, 0.7, 0.03, 0.1, 0.9, 0.0],
    goal_low: [-0.1, 0.8, 0.0],
    goal_high: [0.1, 0.9, 0.0],
};

impl Task for Soccer {
    fn spec(&self) -> &'static Spec {
        &SOCCER
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        (self.ball, self.goal_body) = ids!(arm, mjOBJ_BODY, "soccer_ball", "goal_whole");
        self.goal = arm.id(MjtObjBase::mjOBJ_SITE, "goal")?;
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        let v = draw_until(draw, |v| xy_dist(&v[..2], &v[3..5]) >= 0.15);
        episode.target_pos = v3(&v[3..]);
        episode.obj_init_pos = [v[0], v[1], 0.03];
        arm.set_body_pos(self.goal_body, episode.target_pos);
        arm.set_object(episode.obj_init_pos);
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.body_xpos(self.ball), scipy_quat(&arm.data.xmat()[self.ball]));
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], action: &[f64]) -> Evaluation {
        const OBJ_RADIUS: f64 = 0.013;
        const TARGET_RADIUS: f64 = 0.07;
        let ball = obj(obs);
        let target = episode.target_pos;
        let x_scaled = |a: Vec3, b: Vec3| {
            let d = sub(a, b);
            norm(&[d[0] * 3.0, d[1], d[2]])
        };
        let target_to_obj = x_scaled(ball, target);
        // The package's margin is measured from the ball *now* to its start.
        let mut in_place = long_tail(target_to_obj, 0.0, TARGET_RADIUS, x_scaled(ball, episode.obj_init_pos));
        let goal_line = target[1] - 0.1;
        if ball[1] > goal_line && (ball[0] - target[0]).abs() > 0.1 {
            in_place = (in_place - 2.0 * ((ball[1] - goal_line) / (1.0 - goal_line))).clamp(0.0, 1.0);
        }
        let grasped = own_caging(arm, episode, action, ball, OBJ_RADIUS, 0.05, Grip::Pads);
        let mut reward = 3.0 * grasped + 6.5 * in_place;
        if target_to_obj < TARGET_RADIUS {
            reward = 10.0;
        }
        Evaluation { reward, success: dist(ball, target) <= 0.07 }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "goal_whole"), (Field::SitePos, "goal")]
    }
}
