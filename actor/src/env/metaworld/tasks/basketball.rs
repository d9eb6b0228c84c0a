//! The task `basketball`, from `metaworld/envs/sawyer_basketball_v3.py`.
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{draw_until, obj, pos_quat, v3, xy_dist, HAND_HIGH, HAND_LOW};
use crate::env::metaworld::rewards::{caging, hamacher, long_tail, Density};
use crate::env::metaworld::{dist, norm, sub, Arm, Episode, Evaluation, Field, Spec, Task, Vec3, OBS_DIM};

/// `basketball-v3`: lift the ball into the hoop.
#[derive(Default)]
pub(super) struct Basketball {
    ball: usize,
    basket: usize,
    goal: usize,
}

static BASKETBALL: Spec = Spec {
    xml: "sawyer_basketball.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.6f32 as f64, 0.2f32 as f64],
    random_low: &[-0.1, 0.6, 0.0299, -0.1, 0.85, 0.0],
    random_high: &[0.1, 0.7, 0.0301, 0.1, 0.9 + 1e-7, 0.0],
    goal_low: [-0.1, 0.85 - 0.083, 0.2499],
    goal_high: [0.1, 0.9 + 1e-7 - 0.083, 0.2501],
};

/// The ball's start height: `init_config["obj_init_pos"][2]`, a float32 0.03, kept by every reset.
const BASKETBALL_BALL_Z: f64 = 0.03f32 as f64;

impl Task for Basketball {
    fn spec(&self) -> &'static Spec {
        &BASKETBALL
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        (self.ball, self.basket) = ids!(arm, mjOBJ_BODY, "bsktball", "basket_goal");
        self.goal = arm.id(MjtObjBase::mjOBJ_SITE, "goal")?;
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        let v = draw_until(draw, |v| xy_dist(&v[..2], &v[3..5]) >= 0.15);
        episode.obj_init_pos = [v[0], v[1], BASKETBALL_BALL_Z];
        arm.set_body_pos(self.basket, v3(&v[3..]));
        arm.set_object(episode.obj_init_pos);
        // The package keeps a view of the goal site's position, sets the site's local position
        // to it, and goes on reading the view: the target is the site's position after each
        // forward pass (`goal` below), which this copy equals at the start.
        episode.target_pos = arm.site_xpos(self.goal);
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.body_xpos(self.ball), arm.data.xquat()[self.ball]);
    }

    fn goal(&self, arm: &Arm, _episode: &Episode) -> Vec3 {
        arm.site_xpos(self.goal)
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], action: &[f64]) -> Evaluation {
        const TARGET_RADIUS: f64 = 0.08;
        let ball = obj(obs);
        let mut target = arm.site_xpos(self.goal);
        target[2] = 0.3;
        let scaled = |p: Vec3| {
            let d = sub(p, target);
            norm(&[d[0], d[1], d[2] * 2.0])
        };
        let target_to_obj = scaled(ball);
        let in_place = long_tail(target_to_obj, 0.0, TARGET_RADIUS, scaled(episode.obj_init_pos));
        let tcp_opened = obs[3];
        let tcp_to_obj = dist(ball, arm.tcp_center());
        let lifted = tcp_to_obj < 0.035 && tcp_opened > 0.0 && ball[2] - 0.01 > episode.obj_init_pos[2];
        let mut grasped = caging(arm, episode, action, ball, 0.025, 0.06, 0.01, 0.005, Density::High);
        if lifted {
            grasped = 1.0;
        }
        let mut reward = hamacher(grasped, in_place);
        if lifted {
            reward += 1.0 + 5.0 * in_place;
        }
        if target_to_obj < TARGET_RADIUS {
            reward = 10.0;
        }
        Evaluation { reward, success: target_to_obj <= TARGET_RADIUS }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "basket_goal"), (Field::SitePos, "goal")]
    }
}
