//! `dmc/hopper_hop` (dm_control `hopper.py`, `Hopper(hopping=True)`; control timestep 0.02 s = 4
//! physics steps).
//!
//! - Reward: standing = `tolerance(height, bounds=(0.6, 2))` (margin 0: indicator), height =
//!   xipos[torso, z] − xipos[foot, z]; hopping = `tolerance(subtreelinvel_x, bounds=(2, ∞),
//!   margin=1, value_at_margin=0.5, sigmoid='linear')`; reward = standing · hopping.
//! - Observation: `position` = qpos[1:] (6), `velocity` = qvel (7), `touch` = log1p(touch_toe,
//!   touch_heel) (2, acceleration-stage sensors); 15 values.
//! - Start: `randomize_limited_and_rotational_joints`.
use std::path::Path;

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{randomize_limited_and_rotational_joints, Built, Rng, Sim, Task};
use crate::env::mujoco::rewards::{tolerance, Sigmoid, DEFAULT_VALUE_AT_MARGIN};

const STAND_HEIGHT: f64 = 0.6;
const HOP_SPEED: f64 = 2.0;

pub(crate) fn build(suite: &Path) -> Result<Built, String> {
    let sim = Sim::load(&suite.join("hopper.xml"), 4)?;
    let task = Hopper {
        torso: sim.id(MjtObjBase::mjOBJ_BODY, "torso")?,
        foot: sim.id(MjtObjBase::mjOBJ_BODY, "foot")?,
        speed: sim.sensor("torso_subtreelinvel")?.0,
        touch_toe: sim.sensor("touch_toe")?.0,
        touch_heel: sim.sensor("touch_heel")?.0,
    };
    Ok(Built { sim, task: Box::new(task) })
}

struct Hopper {
    torso: usize,
    foot: usize,
    /// `sensordata` addresses.
    speed: usize,
    touch_toe: usize,
    touch_heel: usize,
}

impl Task for Hopper {
    fn initialize_episode(&mut self, sim: &mut Sim, rng: &mut Rng) {
        randomize_limited_and_rotational_joints(sim, rng);
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f64>) {
        out.extend_from_slice(&sim.data.qpos()[1..]);
        out.extend_from_slice(sim.data.qvel());
        let s = sim.data.sensordata();
        out.extend_from_slice(&[s[self.touch_toe].ln_1p(), s[self.touch_heel].ln_1p()]);
    }

    fn reward(&self, sim: &Sim) -> f64 {
        let xipos = sim.data.xipos();
        let height = xipos[self.torso][2] - xipos[self.foot][2];
        let standing = tolerance(height, STAND_HEIGHT, 2.0, 0.0, Sigmoid::Gaussian, DEFAULT_VALUE_AT_MARGIN);
        let speed = sim.data.sensordata()[self.speed];
        let hopping = tolerance(speed, HOP_SPEED, f64::INFINITY, HOP_SPEED / 2.0, Sigmoid::Linear, 0.5);
        standing * hopping
    }
}
