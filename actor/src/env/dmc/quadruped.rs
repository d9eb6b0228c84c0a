//! `dmc/quadruped_run` (dm_control `quadruped.py`, `Move(desired_speed=5)`; control timestep
//! 0.02 s = 4 physics steps), on the model `quadruped.make_model(floor_size=100)` builds: floor
//! 100 × 100, and the walls, the ball, the target site, the terrain geom and the rangefinder
//! sensors removed (we make the same edits through MuJoCo's model-editing API).
//!
//! - Reward: upright = `tolerance(xmat[torso, zz], bounds=(1, ∞), sigmoid='linear', margin=2,
//!   value_at_margin=0)`; move = `tolerance(velocimeter_x, bounds=(5, ∞), margin=5,
//!   value_at_margin=0.5, sigmoid='linear')`; reward = upright · move.
//! - Observation: `egocentric_state` = (qpos, qvel) of the hinge joints and the actuator
//!   activations (12 + 12 + 12), `torso_velocity` = velocimeter (3), `torso_upright` (1), `imu` =
//!   accelerometer and gyro sensors in sensor order (6), `force_torque` = arcsinh of the force and
//!   torque sensors in sensor order (24); 78 values. Accelerometer, force and torque are
//!   acceleration-stage sensors (they lag by the last physics sub-step, as in dm_control).
//! - Start: root orientation = normalised N(0, I₄) quaternion at x = y = 0; z rises from 0 in
//!   0.01 steps (each try from a reset state) until the forward pass finds no contact.
use std::path::Path;

use mujoco_rs::prelude::SpecObject;
use mujoco_rs::wrappers::mj_editing::MjSpec;
use mujoco_rs::wrappers::mj_model::{MjtJoint, MjtObjBase, MjtSensor};
use mujoco_rs::wrappers::SpecElement;

use super::{normalised, Built, Rng, Sim, Task};
use crate::env::mujoco::rewards::{tolerance, Sigmoid};

const RUN_SPEED: f64 = 5.0;
/// `_DEFAULT_TIME_LIMIT * _RUN_SPEED`.
const FLOOR_SIZE: f64 = 100.0;
const WALLS: [&str; 4] = ["wall_px", "wall_py", "wall_nx", "wall_ny"];

/// The run model: `quadruped.xml` with `make_model(floor_size=100)`'s edits.
fn run_model(suite: &Path) -> Result<mujoco_rs::wrappers::MjModel, String> {
    let path = suite.join("quadruped.xml");
    let mut spec = MjSpec::from_xml(&path).map_err(|e| format!("MuJoCo could not parse {}: {e}", path.display()))?;
    let missing = |kind: &str, name: &str| format!("{} has no {kind} {name:?}", path.display());
    spec.geom_mut("floor").ok_or_else(|| missing("geom", "floor"))?.size_mut()[..2].copy_from_slice(&[FLOOR_SIZE, FLOOR_SIZE]);
    let deleted = |r: Result<(), mujoco_rs::error::MjEditError>| r.map_err(|e| format!("editing {}: {e}", path.display()));
    // SAFETY (all deletions): each element is deleted once, and no handle of the spec outlives
    // its deletion.
    for wall in WALLS.into_iter().chain(["terrain"]) {
        deleted(unsafe { spec.geom_mut(wall).ok_or_else(|| missing("geom", wall))?.delete() })?;
    }
    deleted(unsafe { spec.body_mut("ball").ok_or_else(|| missing("body", "ball"))?.delete() })?;
    deleted(unsafe { spec.site_mut("target").ok_or_else(|| missing("site", "target"))?.delete() })?;
    let rangefinders = spec.sensor_iter().filter(|s| s.type_() == MjtSensor::mjSENS_RANGEFINDER).map(|s| s.name().to_owned()).collect::<Vec<String>>();
    for name in rangefinders {
        deleted(unsafe { spec.sensor_mut(&name).ok_or_else(|| missing("sensor", &name))?.delete() })?;
    }
    spec.compile().map_err(|e| format!("MuJoCo could not compile the edited {}: {e}", path.display()))
}

pub(crate) fn build(suite: &Path) -> Result<Built, String> {
    let sim = Sim::new(run_model(suite)?, 4);
    let m = sim.model();
    let hinges: Vec<usize> = (0..m.njnt() as usize).filter(|&j| m.jnt_type()[j] == MjtJoint::mjJNT_HINGE).collect();
    let sensors_of = |kinds: &[MjtSensor]| -> Vec<usize> {
        (0..m.nsensor() as usize)
            .filter(|&s| kinds.contains(&m.sensor_type()[s]))
            .flat_map(|s| {
                let adr = m.sensor_adr()[s] as usize;
                adr..adr + m.sensor_dim()[s] as usize
            })
            .collect()
    };
    let root = sim.id(MjtObjBase::mjOBJ_JOINT, "root")?;
    let task = Quadruped {
        hinge_qpos: hinges.iter().map(|&j| m.jnt_qposadr()[j] as usize).collect(),
        hinge_qvel: hinges.iter().map(|&j| m.jnt_dofadr()[j] as usize).collect(),
        imu: sensors_of(&[MjtSensor::mjSENS_GYRO, MjtSensor::mjSENS_ACCELEROMETER]),
        force_torque: sensors_of(&[MjtSensor::mjSENS_FORCE, MjtSensor::mjSENS_TORQUE]),
        velocimeter: sim.sensor("velocimeter")?.0,
        torso: sim.id(MjtObjBase::mjOBJ_BODY, "torso")?,
        root_qpos: m.jnt_qposadr()[root] as usize,
    };
    Ok(Built { sim, task: Box::new(task) })
}

struct Quadruped {
    hinge_qpos: Vec<usize>,
    hinge_qvel: Vec<usize>,
    /// `sensordata` indices of the IMU (accelerometer, gyro) and of the force/torque sensors.
    imu: Vec<usize>,
    force_torque: Vec<usize>,
    velocimeter: usize,
    torso: usize,
    root_qpos: usize,
}

impl Task for Quadruped {
    fn initialize_episode(&mut self, sim: &mut Sim, rng: &mut Rng) {
        let orientation = normalised([rng.normal(), rng.normal(), rng.normal(), rng.normal()]);
        // `_find_non_contacting_height`: every try starts from a freshly reset state.
        let mut z = 0.0;
        for _ in 0..10_000 {
            sim.reset();
            let r = self.root_qpos;
            sim.data.qpos_mut()[r..r + 3].copy_from_slice(&[0.0, 0.0, z]);
            sim.data.qpos_mut()[r + 3..r + 7].copy_from_slice(&orientation);
            sim.after_reset();
            if sim.ncon() == 0 {
                return;
            }
            z += 0.01;
        }
        tracing::warn!("dmc/quadruped_run: no contact-free height within 100 m; keeping the last");
    }

    fn observe(&self, sim: &Sim, out: &mut Vec<f64>) {
        let d = &sim.data;
        out.extend(self.hinge_qpos.iter().map(|&i| d.qpos()[i]));
        out.extend(self.hinge_qvel.iter().map(|&i| d.qvel()[i]));
        out.extend_from_slice(d.act());
        out.extend_from_slice(&d.sensordata()[self.velocimeter..self.velocimeter + 3]);
        out.push(d.xmat()[self.torso][8]);
        out.extend(self.imu.iter().map(|&i| d.sensordata()[i]));
        out.extend(self.force_torque.iter().map(|&i| d.sensordata()[i].asinh()));
    }

    fn reward(&self, sim: &Sim) -> f64 {
        let d = &sim.data;
        let upright = tolerance(d.xmat()[self.torso][8], 1.0, f64::INFINITY, 2.0, Sigmoid::Linear, 0.0);
        let speed = d.sensordata()[self.velocimeter];
        let moving = tolerance(speed, RUN_SPEED, f64::INFINITY, RUN_SPEED, Sigmoid::Linear, 0.5);
        upright * moving
    }
}
