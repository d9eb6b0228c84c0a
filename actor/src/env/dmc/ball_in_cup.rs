//! `dmc/cup_catch` (dm_control `ball_in_cup.py`, task `catch`; control timestep 0.02 s = 10
//! physics steps).
//!
//! - Reward: 1 if the ball is inside the cup, i.e. |site_xpos[target, (x, z)] − xpos[ball, (x, z)]|
//!   < site_size[target, (0, 2)] − geom_size[ball, 0] in both coordinates, else 0.
//! - Observation: `position` = qpos (4), `velocity` = qvel (4); 8 values.
//! - Start: ball_x ~ U(−0.2, 0.2), ball_z ~ U(0.2, 0.5), redrawn until the forward pass finds no
//!   contact.
use std::path::Path;

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{Built, Rng, Sim, Task};

pub(crate) fn build(suite: &Path) -> Result<Built, String> {
    let sim = Sim::load(&suite.join("ball_in_cup.xml"), 10)?;
    let joint_qpos = |name: &str| -> Result<usize, String> {
        let id = sim.id(MjtObjBase::mjOBJ_JOINT, name)?;
        Ok(sim.model().jnt_qposadr()[id] as usize)
    };
    let task = BallInCup {
        ball_x: joint_qpos("ball_x")?,
        ball_z: joint_qpos("ball_z")?,
        target: sim.id(MjtObjBase::mjOBJ_SITE, "target")?,
        ball_body: sim.id(MjtObjBase::mjOBJ_BODY, "ball")?,
        ball_geom: sim.id(MjtObjBase::mjOBJ_GEOM, "ball")?,
    };
    Ok(Built { sim, task: Box::new(task) })
}

struct BallInCup {
    /// qpos addresses of the ball's slide joints.
    ball_x: usize,
    ball_z: usize,
    /// The site marking the inside of the cup.
    target: usize,
    ball_body: usize,
    ball_geom: usize,
}

impl Task for BallInCup {
    fn initialize_episode(&mut self, sim: &mut Sim, rng: &mut Rng) {
        loop {
            sim.data.qpos_mut()[self.ball_x] = rng.uniform(-0.2, 0.2);
            sim.data.qpos_mut()[self.ball_z] = rng.uniform(0.2, 0.5);
            sim.after_reset();
            if sim.ncon() == 0 {
                break;
            }
        }
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f64>) {
        out.extend_from_slice(sim.data.qpos());
        out.extend_from_slice(sim.data.qvel());
    }

    fn reward(&self, sim: &Sim) -> f64 {
        let target = sim.data.site_xpos()[self.target];
        let ball = sim.data.xpos()[self.ball_body];
        let size = sim.model().site_size()[self.target];
        let ball_size = sim.model().geom_size()[self.ball_geom][0];
        let inside = (target[0] - ball[0]).abs() < size[0] - ball_size && (target[2] - ball[2]).abs() < size[2] - ball_size;
        if inside {
            1.0
        } else {
            0.0
        }
    }
}
