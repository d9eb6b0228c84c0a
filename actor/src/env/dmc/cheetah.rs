//! `dmc/cheetah_run` (dm_control `cheetah.py`, task `run`; control timestep 0.01 s = 1 physics step).
//!
//! - Reward: `tolerance(speed, bounds=(10, ∞), margin=10, value_at_margin=0, sigmoid='linear')`,
//!   speed = `sensordata['torso_subtreelinvel'][0]`.
//! - Observation: `position` = qpos[1:] (8), `velocity` = qvel (9); 17 values.
//! - Start: limited joints uniform in their range, then 200 physics steps with zero control to
//!   let the model settle, and time reset to 0.
use std::path::Path;

use super::{Built, Rng, Sim, Task};
use crate::env::mujoco::rewards::{tolerance, Sigmoid};

const RUN_SPEED: f64 = 10.0;

pub(crate) fn build(suite: &Path) -> Result<Built, String> {
    let sim = Sim::load(&suite.join("cheetah.xml"), 1)?;
    let (speed, _) = sim.sensor("torso_subtreelinvel")?;
    Ok(Built { sim, task: Box::new(Cheetah { speed }) })
}

struct Cheetah {
    /// `sensordata` address of the torso's subtree linear velocity.
    speed: usize,
}

impl Task for Cheetah {
    fn initialize_episode(&mut self, sim: &mut Sim, rng: &mut Rng) {
        let m = sim.model();
        let limited: Vec<(usize, [f64; 2])> =
            (0..m.njnt() as usize).filter(|&j| m.jnt_limited()[j]).map(|j| (m.jnt_qposadr()[j] as usize, m.jnt_range()[j])).collect();
        for (adr, [lo, hi]) in limited {
            sim.data.qpos_mut()[adr] = rng.uniform(lo, hi);
        }
        // dm_control's `physics.step(nstep=200)` in legacy mode: its first mj_step2 runs on the
        // forward pass of the reset pose, not of the new qpos; we keep that quirk.
        let zeros = vec![0.0; sim.model().nu() as usize];
        let n = sim.n_sub_steps;
        sim.n_sub_steps = 200;
        sim.control_step(&zeros);
        sim.n_sub_steps = n;
        sim.data.set_time(0.0);
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f64>) {
        out.extend_from_slice(&sim.data.qpos()[1..]);
        out.extend_from_slice(sim.data.qvel());
    }

    fn reward(&self, sim: &Sim) -> f64 {
        let speed = sim.data.sensordata()[self.speed];
        tolerance(speed, RUN_SPEED, f64::INFINITY, RUN_SPEED, Sigmoid::Linear, 0.0)
    }
}
