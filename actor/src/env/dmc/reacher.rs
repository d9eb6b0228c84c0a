//! `dmc/reacher_hard` (dm_control `reacher.py`, `Reacher(target_size=0.015)`; control timestep
//! 0.02 s = 1 physics step).
//!
//! - Reward: `tolerance(|finger→target|, bounds=(0, r_target + r_finger))` (margin 0: indicator),
//!   distances in the xy plane between the geoms `target` and `finger`.
//! - Observation: `position` = qpos (2), `to_target` = geom_xpos[target, :2] − geom_xpos[finger, :2],
//!   `velocity` = qvel (2); 6 values.
//! - Start: target radius set to 0.015; `randomize_limited_and_rotational_joints`; target placed
//!   at angle θ ~ U(0, 2π), radius ρ ~ U(0.05, 0.2): geom_pos[target, x] = ρ sin θ, y = ρ cos θ.
//!   Random model fields (replay): `geom_pos/target`, `geom_size/target`.
use std::path::Path;

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{randomize_limited_and_rotational_joints, Built, ModelField, Rng, Sim, Task};
use crate::env::mujoco::rewards::{tolerance, Sigmoid, DEFAULT_VALUE_AT_MARGIN};

const SMALL_TARGET: f64 = 0.015;

pub(crate) fn build(suite: &Path) -> Result<Built, String> {
    let sim = Sim::load(&suite.join("reacher.xml"), 1)?;
    let target = sim.id(MjtObjBase::mjOBJ_GEOM, "target")?;
    let finger = sim.id(MjtObjBase::mjOBJ_GEOM, "finger")?;
    Ok(Built { sim, task: Box::new(Reacher { target, finger }) })
}

struct Reacher {
    target: usize,
    finger: usize,
}

impl Reacher {
    fn finger_to_target(&self, sim: &Sim) -> [f64; 2] {
        let (t, f) = (sim.data.geom_xpos()[self.target], sim.data.geom_xpos()[self.finger]);
        [t[0] - f[0], t[1] - f[1]]
    }
}

impl Task for Reacher {
    fn initialize_episode(&mut self, sim: &mut Sim, rng: &mut Rng) {
        let mut size = sim.field(ModelField::GeomSize, "target").expect("reacher has a target geom");
        size[0] = SMALL_TARGET;
        sim.set_field(ModelField::GeomSize, "target", &size).expect("reacher has a target geom");
        randomize_limited_and_rotational_joints(sim, rng);
        let angle = rng.uniform(0.0, 2.0 * std::f64::consts::PI);
        let radius = rng.uniform(0.05, 0.20);
        let mut pos = sim.field(ModelField::GeomPos, "target").expect("reacher has a target geom");
        pos[0] = radius * angle.sin();
        pos[1] = radius * angle.cos();
        sim.set_field(ModelField::GeomPos, "target", &pos).expect("reacher has a target geom");
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f64>) {
        out.extend_from_slice(sim.data.qpos());
        out.extend_from_slice(&self.finger_to_target(sim));
        out.extend_from_slice(sim.data.qvel());
    }

    fn reward(&self, sim: &Sim) -> f64 {
        let size = sim.model().geom_size();
        let radii = size[self.target][0] + size[self.finger][0];
        let [dx, dy] = self.finger_to_target(sim);
        tolerance((dx * dx + dy * dy).sqrt(), 0.0, radii, 0.0, Sigmoid::Gaussian, DEFAULT_VALUE_AT_MARGIN)
    }

    fn randomised_fields(&self) -> &'static [(ModelField, &'static str)] {
        &[(ModelField::GeomPos, "target"), (ModelField::GeomSize, "target")]
    }
}
