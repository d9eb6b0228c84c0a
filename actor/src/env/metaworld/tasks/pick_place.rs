//! The task `pick-place`, from `metaworld/envs/sawyer_pick_place_v3.py`.
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{draw_until, obj, own_caging, pos_quat, v3, xy_dist, Grip, HAND_HIGH, HAND_LOW};
use crate::env::metaworld::rewards::{hamacher, long_tail, scipy_quat};
use crate::env::metaworld::{dist, Arm, Episode, Evaluation, Field, Spec, Task, OBS_DIM};

/// `pick-place-v3`: pick the puck up and place it at the goal.
#[derive(Default)]
pub(super) struct PickPlace {
    puck: usize,
    puck_geom: usize,
    goal: usize,
}

static PICK_PLACE: Spec = Spec {
    xml: "sawyer_pick_place_v3.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.6, 0.2],
    random_low: &[-0.1, 0.6, 0.02, -0.1, 0.8, 0.05],
    random_high: &[0.1, 0.7, 0.02, 0.1, 0.9, 0.3],
    goal_low: [-0.1, 0.8, 0.05],
    goal_high: [0.1, 0.9, 0.3],
};

impl Task for PickPlace {
    fn spec(&self) -> &'static Spec {
        &PICK_PLACE
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        self.puck = arm.id(MjtObjBase::mjOBJ_BODY, "obj")?;
        self.puck_geom = arm.id(MjtObjBase::mjOBJ_GEOM, "objGeom")?;
        self.goal = arm.id(MjtObjBase::mjOBJ_SITE, "goal")?;
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        let v = draw_until(draw, |v| xy_dist(&v[..2], &v[3..5]) >= 0.15);
        episode.target_pos = v3(&v[3..]);
        episode.obj_init_pos = v3(&v[..3]);
        arm.set_object(episode.obj_init_pos);
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.body_xpos(self.puck), scipy_quat(&arm.data.geom_xmat()[self.puck_geom]));
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], action: &[f64]) -> Evaluation {
        const TARGET_RADIUS: f64 = 0.05;
        let puck = obj(obs);
        let tcp_opened = obs[3];
        let target = episode.target_pos;
        let obj_to_target = dist(puck, target);
        let tcp_to_obj = dist(puck, arm.tcp_center());
        let in_place = long_tail(obj_to_target, 0.0, TARGET_RADIUS, dist(episode.obj_init_pos, target));
        let grasped = own_caging(arm, episode, action, puck, 0.015, 0.05, Grip::Hamacher);
        let mut reward = hamacher(grasped, in_place);
        if tcp_to_obj < 0.02 && tcp_opened > 0.0 && puck[2] - 0.01 > episode.obj_init_pos[2] {
            reward += 1.0 + 5.0 * in_place;
        }
        if obj_to_target < TARGET_RADIUS {
            reward = 10.0;
        }
        Evaluation { reward, success: obj_to_target <= 0.07 }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::SitePos, "goal")]
    }
}
