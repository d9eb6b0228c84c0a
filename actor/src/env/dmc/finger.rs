//! `dmc/finger_turn_hard` (dm_control `finger.py`, `Turn(target_radius=0.03)`; control timestep
//! 0.02 s = 2 physics steps).
//!
//! All observations are functions of sensors, as in dm_control (tip, target and spinner are
//! `framepos` sensors; the touch sensors are acceleration-stage, so they lag the positions by the
//! last physics sub-step, see the module docs of `dmc`).
//! - Reward: 1 if `dist_to_target` ≤ 0, else 0.
//! - Observation: `position` = (proximal, distal, tip − spinner in (x, z)) (4), `velocity` =
//!   (proximal, distal, hinge) joint velocities (3), `touch` = log1p(touchtop, touchbottom) (2),
//!   `target_position` = target − spinner in (x, z) (2), `dist_to_target` = |target − tip| −
//!   site_size[target, 0] (1); 12 values.
//! - Start: target angle θ ~ U(−π, π) on the circle of radius Σ geom_size[cap1] around the hinge
//!   anchor: site_pos[target, (x, z)] = anchor + radius·(sin θ, cos θ); site_size[target, 0] = 0.03;
//!   then `randomize_limited_and_rotational_joints` redrawn (≤ 1000 times) until no contact.
//!   Random model fields (replay): `site_pos/target`, `site_size/target`.
use std::path::Path;

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{randomize_limited_and_rotational_joints, Built, ModelField, Rng, Sim, Task};

const HARD_TARGET_SIZE: f64 = 0.03;

pub(crate) fn build(suite: &Path) -> Result<Built, String> {
    let sim = Sim::load(&suite.join("finger.xml"), 2)?;
    let adr = |name: &str| sim.sensor(name).map(|(a, _)| a);
    let task = Finger {
        proximal: adr("proximal")?,
        distal: adr("distal")?,
        proximal_velocity: adr("proximal_velocity")?,
        distal_velocity: adr("distal_velocity")?,
        hinge_velocity: adr("hinge_velocity")?,
        tip: adr("tip")?,
        target: adr("target")?,
        spinner: adr("spinner")?,
        touchtop: adr("touchtop")?,
        touchbottom: adr("touchbottom")?,
        hinge: sim.id(MjtObjBase::mjOBJ_JOINT, "hinge")?,
        cap1: sim.id(MjtObjBase::mjOBJ_GEOM, "cap1")?,
        target_site: sim.id(MjtObjBase::mjOBJ_SITE, "target")?,
    };
    Ok(Built { sim, task: Box::new(task) })
}

/// `sensordata` addresses of the sensors the observation reads, and the ids of the elements the
/// start distribution needs.
struct Finger {
    proximal: usize,
    distal: usize,
    proximal_velocity: usize,
    distal_velocity: usize,
    hinge_velocity: usize,
    tip: usize,
    target: usize,
    spinner: usize,
    touchtop: usize,
    touchbottom: usize,
    hinge: usize,
    cap1: usize,
    target_site: usize,
}

impl Finger {
    /// (x, z) of framepos sensor `a` relative to the spinner.
    fn relative(&self, s: &[f64], a: usize) -> [f64; 2] {
        [s[a] - s[self.spinner], s[a + 2] - s[self.spinner + 2]]
    }

    fn dist_to_target(&self, sim: &Sim) -> f64 {
        let s = sim.data.sensordata();
        let (tip, target) = (self.relative(s, self.tip), self.relative(s, self.target));
        let (dx, dz) = (target[0] - tip[0], target[1] - tip[1]);
        (dx * dx + dz * dz).sqrt() - sim.model().site_size()[self.target_site][0]
    }
}

impl Task for Finger {
    fn initialize_episode(&mut self, sim: &mut Sim, rng: &mut Rng) {
        let angle = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
        let anchor = sim.data.xanchor()[self.hinge];
        let radius: f64 = sim.model().geom_size()[self.cap1].iter().sum();
        let mut pos = sim.model().site_pos()[self.target_site];
        pos[0] = anchor[0] + radius * angle.sin();
        pos[2] = anchor[2] + radius * angle.cos();
        sim.set_field(ModelField::SitePos, "target", &pos).expect("finger has a target site");
        let mut size = sim.model().site_size()[self.target_site];
        size[0] = HARD_TARGET_SIZE;
        sim.set_field(ModelField::SiteSize, "target", &size).expect("finger has a target site");
        for _ in 0..1000 {
            randomize_limited_and_rotational_joints(sim, rng);
            sim.after_reset();
            if sim.ncon() == 0 {
                return;
            }
        }
        // dm_control raises here; the finger model always finds a free pose well within the limit.
        tracing::warn!("dmc/finger_turn_hard: no collision-free start after 1000 draws; keeping the last");
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f64>) {
        let s = sim.data.sensordata();
        out.extend_from_slice(&[s[self.proximal], s[self.distal]]);
        out.extend_from_slice(&self.relative(s, self.tip));
        out.extend_from_slice(&[s[self.proximal_velocity], s[self.distal_velocity], s[self.hinge_velocity]]);
        out.extend_from_slice(&[s[self.touchtop].ln_1p(), s[self.touchbottom].ln_1p()]);
        out.extend_from_slice(&self.relative(s, self.target));
        out.push(self.dist_to_target(sim));
    }

    fn reward(&self, sim: &Sim) -> f64 {
        if self.dist_to_target(sim) <= 0.0 {
            1.0
        } else {
            0.0
        }
    }

    fn randomised_fields(&self) -> &'static [(ModelField, &'static str)] {
        &[(ModelField::SitePos, "target"), (ModelField::SiteSize, "target")]
    }
}
