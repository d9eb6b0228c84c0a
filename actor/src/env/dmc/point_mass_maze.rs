//! `dmc/point_mass_maze`: ExORL's Point Mass Maze, task `reach_bottom_right` (control timestep
//! 0.02 s = 1 physics step). No package ships it: the model is our `actor/assets/point_mass_maze.xml`,
//! written from the published description (see that file for what is ExORL's and what is ours),
//! and the Python reference it is checked against is our own script on dm_control, not ExORL.
//!
//! - Reward: near = `tolerance(|target − mass|, bounds=(0, .015), margin=.015)` (gaussian, 0.1),
//!   small_control = (mean_i `tolerance(ctrl_i, margin=1, value_at_margin=0, sigmoid='quadratic')`
//!   + 4) / 5; reward = near · small_control.
//! - Observation: `position` = qpos (2), `velocity` = qvel (2); 4 values.
//! - Start: `randomize_limited_and_rotational_joints`, then x ~ U(−.29, −.15), y ~ U(.15, .29) (the
//!   top-left quadrant; ExORL draws these two from numpy's global generator, we from the task's).
use std::path::Path;

use mujoco_rs::wrappers::mj_model::MjtObjBase;
use mujoco_rs::wrappers::MjModel;

use super::{randomize_limited_and_rotational_joints, Built, Rng, Sim, Task};
use crate::env::mujoco::rewards::{small_control, tolerance, Sigmoid, DEFAULT_VALUE_AT_MARGIN};

/// The model, compiled into the binary; its `./common/` includes are dm_control's.
pub const XML: &str = include_str!("../../../assets/point_mass_maze.xml");
const TARGET_SIZE: f64 = 0.015;

pub(crate) fn build(suite: &Path) -> Result<Built, String> {
    let common = suite.join("common");
    let xml = XML.replace("file=\"./common/", &format!("file=\"{}/", common.display()));
    let model = MjModel::from_xml_string(&xml).map_err(|e| format!("MuJoCo could not load the point-mass maze model: {e}"))?;
    let sim = Sim::new(model, 1);
    let task = PointMassMaze { target: sim.id(MjtObjBase::mjOBJ_GEOM, "target")?, mass: sim.id(MjtObjBase::mjOBJ_GEOM, "pointmass")? };
    Ok(Built { sim, task: Box::new(task) })
}

struct PointMassMaze {
    target: usize,
    mass: usize,
}

impl Task for PointMassMaze {
    fn initialize_episode(&mut self, sim: &mut Sim, rng: &mut Rng) {
        randomize_limited_and_rotational_joints(sim, rng);
        sim.data.qpos_mut()[0] = rng.uniform(-0.29, -0.15);
        sim.data.qpos_mut()[1] = rng.uniform(0.15, 0.29);
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f64>) {
        out.extend_from_slice(sim.data.qpos());
        out.extend_from_slice(sim.data.qvel());
    }

    fn reward(&self, sim: &Sim) -> f64 {
        let (t, m) = (sim.data.geom_xpos()[self.target], sim.data.geom_xpos()[self.mass]);
        let dist = ((t[0] - m[0]).powi(2) + (t[1] - m[1]).powi(2) + (t[2] - m[2]).powi(2)).sqrt();
        let near = tolerance(dist, 0.0, TARGET_SIZE, TARGET_SIZE, Sigmoid::Gaussian, DEFAULT_VALUE_AT_MARGIN);
        near * ((small_control(sim.data.ctrl()) + 4.0) / 5.0)
    }
}
