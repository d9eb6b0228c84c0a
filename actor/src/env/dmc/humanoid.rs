//! `dmc/humanoid_walk` (dm_control `humanoid.py`, `Humanoid(move_speed=1, pure_state=False)`;
//! control timestep 0.025 s = 5 physics steps).
//!
//! - Reward: standing = `tolerance(xpos[head, z], bounds=(1.4, ∞), margin=0.35)` (gaussian, 0.1);
//!   upright = `tolerance(xmat[torso, zz], bounds=(0.9, ∞), sigmoid='linear', margin=1.9,
//!   value_at_margin=0)`; small_control = (4 + mean_i tolerance(ctrl_i, margin=1,
//!   value_at_margin=0, sigmoid='quadratic')) / 5; move = (5·`tolerance(|com_vel_xy|, bounds=(1, ∞),
//!   margin=1, value_at_margin=0, sigmoid='linear')` + 1) / 6; reward = small_control · standing ·
//!   upright · move.
//! - Observation: `joint_angles` = qpos[7:] (21), `head_height` (1), `extremities` = hands and
//!   feet (left hand, left foot, right hand, right foot) relative to the torso in the torso frame
//!   (12), `torso_vertical` = xmat[torso, (zx, zy, zz)] (3), `com_velocity` =
//!   sensordata[torso_subtreelinvel] (3), `velocity` = qvel (27); 67 values.
//! - Start: `randomize_limited_and_rotational_joints` redrawn until no contact.
use std::path::Path;

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{in_frame, randomize_limited_and_rotational_joints, Built, Rng, Sim, Task};
use crate::env::mujoco::rewards::{small_control, tolerance, Sigmoid, DEFAULT_VALUE_AT_MARGIN};

const STAND_HEIGHT: f64 = 1.4;
const WALK_SPEED: f64 = 1.0;

pub(crate) fn build(suite: &Path) -> Result<Built, String> {
    let sim = Sim::load(&suite.join("humanoid.xml"), 5)?;
    let body = |name: &str| sim.id(MjtObjBase::mjOBJ_BODY, name);
    let task = Humanoid {
        torso: body("torso")?,
        head: body("head")?,
        extremities: [body("left_hand")?, body("left_foot")?, body("right_hand")?, body("right_foot")?],
        com_velocity: sim.sensor("torso_subtreelinvel")?.0,
    };
    Ok(Built { sim, task: Box::new(task) })
}

struct Humanoid {
    torso: usize,
    head: usize,
    /// Bodies in dm_control's order: for side in (left, right), for limb in (hand, foot).
    extremities: [usize; 4],
    /// `sensordata` address of the torso's subtree linear velocity.
    com_velocity: usize,
}

impl Task for Humanoid {
    fn initialize_episode(&mut self, sim: &mut Sim, rng: &mut Rng) {
        loop {
            randomize_limited_and_rotational_joints(sim, rng);
            sim.after_reset();
            if sim.ncon() == 0 {
                break;
            }
        }
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f64>) {
        let d = &sim.data;
        out.extend_from_slice(&d.qpos()[7..]);
        out.push(d.xpos()[self.head][2]);
        let (torso_pos, torso_mat) = (d.xpos()[self.torso], &d.xmat()[self.torso]);
        for &b in &self.extremities {
            let p = d.xpos()[b];
            out.extend_from_slice(&in_frame([p[0] - torso_pos[0], p[1] - torso_pos[1], p[2] - torso_pos[2]], torso_mat));
        }
        out.extend_from_slice(&torso_mat[6..9]);
        out.extend_from_slice(&d.sensordata()[self.com_velocity..self.com_velocity + 3]);
        out.extend_from_slice(d.qvel());
    }

    fn reward(&self, sim: &Sim) -> f64 {
        let d = &sim.data;
        let standing = tolerance(d.xpos()[self.head][2], STAND_HEIGHT, f64::INFINITY, STAND_HEIGHT / 4.0, Sigmoid::Gaussian, DEFAULT_VALUE_AT_MARGIN);
        let upright = tolerance(d.xmat()[self.torso][8], 0.9, f64::INFINITY, 1.9, Sigmoid::Linear, 0.0);
        let control = (4.0 + small_control(d.ctrl())) / 5.0;
        let v = &d.sensordata()[self.com_velocity..self.com_velocity + 2];
        let speed = (v[0] * v[0] + v[1] * v[1]).sqrt();
        let moving = (5.0 * tolerance(speed, WALK_SPEED, f64::INFINITY, WALK_SPEED, Sigmoid::Linear, 0.0) + 1.0) / 6.0;
        control * (standing * upright) * moving
    }
}
