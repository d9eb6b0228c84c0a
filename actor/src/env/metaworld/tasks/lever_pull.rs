//! The task `lever-pull`, from `metaworld/envs/sawyer_lever_pull_v3.py`.
use std::f64::consts::PI;

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{obj, pos_quat, v3, HAND_HIGH};
use crate::env::metaworld::rewards::{hamacher, long_tail, scipy_quat};
use crate::env::metaworld::{add, dist, norm, sub, Arm, Episode, Evaluation, Field, Spec, Task, Vec3, OBS_DIM};

/// `lever-pull-v3`: pull the lever up a quarter turn.
#[derive(Default)]
pub(super) struct LeverPull {
    lever: usize,
    lever_start: usize,
    lever_geom: usize,
    goal: usize,
    axis_qpos: usize,
}

const LEVER_RADIUS: f64 = 0.2;

static LEVER_PULL: Spec = Spec {
    xml: "sawyer_lever_pull.xml",
    hand_low: [-0.5, 0.4, -0.15],
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.4f32 as f64, 0.2f32 as f64],
    random_low: &[-0.1, 0.7, 0.0],
    random_high: &[0.1, 0.8, 0.0],
    goal_low: [-0.5, 0.4, -0.15],
    goal_high: HAND_HIGH,
};

impl Task for LeverPull {
    fn spec(&self) -> &'static Spec {
        &LEVER_PULL
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        self.lever = arm.id(MjtObjBase::mjOBJ_BODY, "lever")?;
        (self.lever_start, self.goal) = ids!(arm, mjOBJ_SITE, "leverStart", "goal");
        self.lever_geom = arm.id(MjtObjBase::mjOBJ_GEOM, "objGeom")?;
        let joint = arm.id(MjtObjBase::mjOBJ_JOINT, "LeverAxis")?;
        self.axis_qpos = arm.model().jnt_qposadr()[joint] as usize;
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        episode.obj_init_pos = v3(&draw());
        // No forward pass follows: the first observation still sees the lever where it was.
        arm.set_body_pos(self.lever, episode.obj_init_pos);
        episode.extra = add(episode.obj_init_pos, [0.12, -LEVER_RADIUS, 0.25]);
        episode.target_pos = add(episode.obj_init_pos, [0.12, 0.0, 0.25 + LEVER_RADIUS]);
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.site_xpos(self.lever_start), scipy_quat(&arm.data.geom_xmat()[self.lever_geom]));
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], _action: &[f64]) -> Evaluation {
        let gripper = v3(&obs[..3]);
        let lever = obj(obs);
        let shoulder = |hand: Vec3, lever: Vec3| {
            let d = sub(add(hand, [0.0, 0.055, 0.07]), lever);
            norm(&[d[0] * 4.0, d[1], d[2] * 4.0])
        };
        let lever_pos_init = episode.extra;
        let ready_to_lift = long_tail(shoulder(gripper, lever), 0.0, 0.02, shoulder(episode.init_tcp, lever_pos_init));
        let lever_angle = -arm.data.qpos()[self.axis_qpos];
        let lever_error = (lever_angle - PI / 2.0).abs();
        let target = episode.target_pos;
        let in_place = long_tail(dist(lever, target), 0.0, 0.04, dist(lever_pos_init, target));
        Evaluation { reward: 10.0 * hamacher(ready_to_lift, in_place), success: lever_error <= PI / 24.0 }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "lever"), (Field::SitePos, "goal")]
    }

    fn extra(&self) -> Option<(&'static str, usize)> {
        Some(("lever_pos_init", 3))
    }
}
