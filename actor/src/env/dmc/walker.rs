//! `dmc/walker_walk` (dm_control `walker.py`, `PlanarWalker(move_speed=1)`; control timestep
//! 0.025 s = 10 physics steps).
//!
//! - Reward: standing = `tolerance(torso_height, bounds=(1.2, ∞), margin=0.6)` (gaussian, 0.1);
//!   upright = (1 + xmat[torso, zz]) / 2; stand = (3·standing + upright) / 4;
//!   move = `tolerance(subtreelinvel_x, bounds=(1, ∞), margin=0.5, value_at_margin=0.5,
//!   sigmoid='linear')`; reward = stand · (5·move + 1) / 6.
//! - Observation: `orientations` = xmat[1:, (xx, xz)] (7 bodies × 2), `height` = xpos[torso, z],
//!   `velocity` = qvel (9); 24 values.
//! - Start: `randomize_limited_and_rotational_joints`.
use std::path::Path;

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{randomize_limited_and_rotational_joints, Built, Rng, Sim, Task};
use crate::env::mujoco::rewards::{tolerance, Sigmoid, DEFAULT_VALUE_AT_MARGIN};

const STAND_HEIGHT: f64 = 1.2;
const WALK_SPEED: f64 = 1.0;

pub(crate) fn build(suite: &Path) -> Result<Built, String> {
    let sim = Sim::load(&suite.join("walker.xml"), 10)?;
    let torso = sim.id(MjtObjBase::mjOBJ_BODY, "torso")?;
    let (speed, _) = sim.sensor("torso_subtreelinvel")?;
    Ok(Built { sim, task: Box::new(Walker { torso, speed }) })
}

struct Walker {
    torso: usize,
    /// `sensordata` address of the torso's subtree linear velocity.
    speed: usize,
}

impl Task for Walker {
    fn initialize_episode(&mut self, sim: &mut Sim, rng: &mut Rng) {
        randomize_limited_and_rotational_joints(sim, rng);
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f64>) {
        for xmat in &sim.data.xmat()[1..] {
            out.extend_from_slice(&[xmat[0], xmat[2]]);
        }
        out.push(sim.data.xpos()[self.torso][2]);
        out.extend_from_slice(sim.data.qvel());
    }

    fn reward(&self, sim: &Sim) -> f64 {
        let height = sim.data.xpos()[self.torso][2];
        let standing = tolerance(height, STAND_HEIGHT, f64::INFINITY, STAND_HEIGHT / 2.0, Sigmoid::Gaussian, DEFAULT_VALUE_AT_MARGIN);
        let upright = (1.0 + sim.data.xmat()[self.torso][8]) / 2.0;
        let stand = (3.0 * standing + upright) / 4.0;
        let speed = sim.data.sensordata()[self.speed];
        let moving = tolerance(speed, WALK_SPEED, f64::INFINITY, WALK_SPEED / 2.0, Sigmoid::Linear, 0.5);
        stand * (5.0 * moving + 1.0) / 6.0
    }
}
