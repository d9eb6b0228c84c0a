//! The task `window-open`, from `metaworld/envs/sawyer_window_open_v3.py`.
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{pos_quat, v3, HAND_HIGH, HAND_LOW};
use crate::env::metaworld::rewards::{hamacher, long_tail};
use crate::env::metaworld::{add, dist, Arm, Episode, Evaluation, Field, Spec, Task, OBS_DIM};

/// `window-open-v3`: slide the window open along x.
#[derive(Default)]
pub(super) struct WindowOpen {
    window: usize,
    handle: usize,
    goal: usize,
    slide_qpos: usize,
}

static WINDOW_OPEN: Spec = Spec {
    xml: "sawyer_window_horizontal.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.4f32 as f64, 0.2f32 as f64],
    random_low: &[-0.1, 0.7, 0.16],
    random_high: &[0.1, 0.9, 0.16],
    goal_low: HAND_LOW,
    goal_high: HAND_HIGH,
};

impl Task for WindowOpen {
    fn spec(&self) -> &'static Spec {
        &WINDOW_OPEN
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        self.window = arm.id(MjtObjBase::mjOBJ_BODY, "window")?;
        (self.handle, self.goal) = ids!(arm, mjOBJ_SITE, "handleOpenStart", "goal");
        let joint = arm.id(MjtObjBase::mjOBJ_JOINT, "window_slide")?;
        self.slide_qpos = arm.model().jnt_qposadr()[joint] as usize;
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        episode.obj_init_pos = v3(&draw());
        episode.target_pos = add(episode.obj_init_pos, [0.2, 0.0, 0.0]);
        arm.set_body_pos(self.window, episode.obj_init_pos);
        // No forward pass between: the handle where the window was.
        episode.extra = arm.site_xpos(self.handle);
        arm.data.qpos_mut()[self.slide_qpos] = 0.0;
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.site_xpos(self.handle), [0.0; 4]);
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, _obs: &[f64; OBS_DIM], _action: &[f64]) -> Evaluation {
        const TARGET_RADIUS: f64 = 0.05;
        const HANDLE_RADIUS: f64 = 0.02;
        let handle = arm.site_xpos(self.handle);
        let target = episode.target_pos;
        let target_to_obj = (handle[0] - target[0]).abs();
        let target_to_obj_init = (episode.obj_init_pos[0] - target[0]).abs();
        let in_place = long_tail(target_to_obj, 0.0, TARGET_RADIUS, (target_to_obj_init - TARGET_RADIUS).abs());
        let tcp_to_obj = dist(handle, arm.tcp_center());
        let tcp_to_obj_init = dist(episode.extra, episode.init_tcp);
        let reach = long_tail(tcp_to_obj, 0.0, HANDLE_RADIUS, (tcp_to_obj_init - HANDLE_RADIUS).abs());
        Evaluation { reward: 10.0 * hamacher(reach, in_place), success: target_to_obj <= TARGET_RADIUS }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "window"), (Field::SitePos, "goal")]
    }

    fn extra(&self) -> Option<(&'static str, usize)> {
        Some(("window_handle_pos_init", 3))
    }
}
