//! `dmc/<domain>_<task>`: DeepMind Control Suite tasks on MuJoCo, faithful to dm_control 1.0.50.
//!
//! Each task file ports one dm_control task: its reward, its observation dict (flattened in the
//! dict's key order, arrays C-order), its initial-state distribution and its control timestep
//! (`n_sub_steps` physics steps per control step). The suite XMLs are read at run time from the
//! installed dm_control (see [`suite_dir`]); none is copied into this repository.
//!
//! What every task shares, and how dm_control does it (`dm_control/rl/control.py`,
//! `dm_control/mujoco/engine.py`, `legacy_step=True`):
//! - **Reset**: `mj_resetData`, then the task's `initialize_episode`, then `mj_forward` with
//!   actuation disabled (`after_reset`). The first observation is read from that forward pass.
//! - **Control step**: `ctrl = action` (not clipped: MuJoCo clamps limited controls itself, and
//!   rewards that read `physics.control()` see the raw action), then `mj_step2` (finishing the step
//!   whose `mj_step1` ran before), `mj_step` × (n_sub_steps − 1), and `mj_step1`. So positions,
//!   velocities and position/velocity sensors are those of the new state, while
//!   acceleration-stage sensors (touch, accelerometer, force, torque) still hold the values that
//!   `mj_step2` computed *before* the last integration: dm_control's observations mix the two
//!   times, and so do ours.
//! - **Episode**: 1000 control steps, no terminal states (discount 1). As in DreamerV3's DMC
//!   setting, one agent step repeats its action for [`ACTION_REPEAT`] control steps and sums their
//!   rewards, so an episode has 500 agent steps and ends with `is_last` (never `is_terminal`).
//! - **Observations**: `proprio` is the flattened dict; `vision` a 64×64 RGB frame drawn after
//!   each agent step (and at reset) with a [`RenderPreset`] (see [`render`]).
//!
//! MuJoCo's warnings and errors go to `tracing` (target `mujoco`), so none lands in a
//! `MUJOCO_LOG.TXT` in the working directory. The [`Env`] impl is the one both MuJoCo families
//! share ([`super::mujoco`]).
use std::path::{Path, PathBuf};
use std::time::Instant;

use mujoco_rs::mujoco_c::{mj_resetData, mj_step1, mj_step2};
use mujoco_rs::wrappers::mj_model::{MjtDisableBit, MjtObjBase};
use mujoco_rs::wrappers::{MjData, MjModel};
use proto::config::ObsMode;

pub use super::mujoco::render::RenderPreset;
use super::mujoco::render::{self, Camera, IMAGE_SIZE};
use super::mujoco::{route_mujoco_log, Rng, Simulated};
use super::{Env, EnvError};

mod ball_in_cup;
mod cheetah;
mod finger;
mod hopper;
mod humanoid;
mod point_mass_maze;
mod quadruped;
mod reacher;
pub mod replay;
mod walker;

/// Env ids of this family that this build hosts.
pub const IDS: &[&str] = &[
    "dmc/cheetah_run",
    "dmc/walker_walk",
    "dmc/reacher_hard",
    "dmc/cup_catch",
    "dmc/finger_turn_hard",
    "dmc/hopper_hop",
    "dmc/quadruped_run",
    "dmc/humanoid_walk",
    "dmc/point_mass_maze",
];

/// Control steps per episode (dm_control's time limit / control timestep, for every hosted task).
pub const EPISODE_CONTROL_STEPS: u32 = 1000;

/// Control steps per agent step: DreamerV3's DMC action repeat.
pub const ACTION_REPEAT: u32 = 2;

/// Environment variable naming the installed `dm_control` package folder (the one holding
/// `suite/`); overrides the search next to the executable.
pub const DM_CONTROL_ENV: &str = "TANDEM_DM_CONTROL";

/// Makes `dmc/<name>`, `vision` drawn with the default preset ([`RenderPreset::Fast`]); `None` if
/// this family has no env of that name.
pub fn make(name: &str, obs: ObsMode) -> Option<Result<Box<dyn Env>, EnvError>> {
    make_with(name, obs, RenderPreset::Fast)
}

/// Makes `dmc/<name>`, `vision` drawn with `preset` (ignored for `proprio`); `None` if this family
/// has no env of that name.
pub fn make_with(name: &str, obs: ObsMode, preset: RenderPreset) -> Option<Result<Box<dyn Env>, EnvError>> {
    if !IDS.contains(&format!("dmc/{name}").as_str()) {
        return None;
    }
    Some(DmcEnv::with_obs(name, ACTION_REPEAT, obs, preset).map(|e| Box::new(e) as Box<dyn Env>))
}

/// The installed dm_control's `suite/` folder: `$TANDEM_DM_CONTROL/suite`, else
/// `<repo>/.deps/dm_control/suite` found from the executable (`target/<profile>/actor` or a test
/// binary in `target/<profile>/deps/`), else from this crate's source folder.
pub fn suite_dir() -> Result<PathBuf, String> {
    let mut tried = Vec::new();
    if let Some(root) = std::env::var_os(DM_CONTROL_ENV) {
        let dir = PathBuf::from(root).join("suite");
        if dir.join("cheetah.xml").is_file() {
            return Ok(dir);
        }
        return Err(format!(
            "{DM_CONTROL_ENV} is set, but {} holds no dm_control suite XMLs (cheetah.xml); point it at the \
             dm_control package folder, or unset it and run deploy/bootstrap",
            dir.display()
        ));
    }
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).take(4).map(Path::to_path_buf));
    }
    roots.push(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."));
    for root in roots {
        let dir = root.join(".deps/dm_control/suite");
        if dir.join("cheetah.xml").is_file() {
            return Ok(dir);
        }
        tried.push(dir.display().to_string());
    }
    Err(format!(
        "no dm_control suite XMLs found (looked in {}); run deploy/bootstrap, or set {DM_CONTROL_ENV} to the \
         dm_control package folder",
        tried.join(", ")
    ))
}

pub(crate) fn build_error(name: &str, reason: impl std::fmt::Display) -> EnvError {
    EnvError::Build { id: format!("dmc/{name}"), reason: reason.to_string() }
}

/// The camera DreamerV3 renders for a DMC task (`embodied/envs/dmc.py`): 2 for quadruped, else 0.
pub fn camera_id(name: &str) -> usize {
    if name.starts_with("quadruped_") {
        2
    } else {
        0
    }
}

/// A model field a task randomises per episode, addressed by element name (replay's `task` object).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ModelField {
    GeomPos,
    GeomSize,
    SitePos,
    SiteSize,
}

impl ModelField {
    pub(crate) fn key(self) -> &'static str {
        match self {
            ModelField::GeomPos => "geom_pos",
            ModelField::GeomSize => "geom_size",
            ModelField::SitePos => "site_pos",
            ModelField::SiteSize => "site_size",
        }
    }

    fn object(self) -> MjtObjBase {
        match self {
            ModelField::GeomPos | ModelField::GeomSize => MjtObjBase::mjOBJ_GEOM,
            ModelField::SitePos | ModelField::SiteSize => MjtObjBase::mjOBJ_SITE,
        }
    }
}

/// One MuJoCo model and its data, stepped the way dm_control's `Physics` steps it.
pub(crate) struct Sim {
    /// The data, owning its model (tasks change a few model values per episode).
    pub(crate) data: MjData<Box<MjModel>>,
    /// Physics steps per control step.
    pub(crate) n_sub_steps: usize,
    /// Physics steps taken since the data was made (episode starts' settling included).
    pub(crate) physics_steps: u64,
}

impl Sim {
    pub(crate) fn new(model: MjModel, n_sub_steps: usize) -> Self {
        Self { data: MjData::new(Box::new(model)), n_sub_steps, physics_steps: 0 }
    }

    pub(crate) fn load(path: &Path, n_sub_steps: usize) -> Result<Self, String> {
        let model = MjModel::from_xml(path).map_err(|e| format!("MuJoCo could not load {}: {e}", path.display()))?;
        Ok(Self::new(model, n_sub_steps))
    }

    pub(crate) fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// The id of the named element, or an error naming it.
    pub(crate) fn id(&self, kind: MjtObjBase, name: &str) -> Result<usize, String> {
        self.model().name_to_id(kind, name).ok_or_else(|| format!("the model has no {kind:?} named {name:?}"))
    }

    /// The address and length of the named sensor in `sensordata`.
    pub(crate) fn sensor(&self, name: &str) -> Result<(usize, usize), String> {
        let id = self.id(MjtObjBase::mjOBJ_SENSOR, name)?;
        Ok((self.model().sensor_adr()[id] as usize, self.model().sensor_dim()[id] as usize))
    }

    /// dm_control's `Physics.reset`: `mj_resetData`, then a forward pass without actuation.
    pub(crate) fn reset(&mut self) {
        // SAFETY: model and data belong together; mj_resetData only writes into the data.
        unsafe { mj_resetData(self.data.model().ffi(), self.data.ffi_mut()) };
        self.after_reset();
    }

    /// dm_control's `Physics.after_reset`: `mj_forward` with actuation disabled.
    pub(crate) fn after_reset(&mut self) {
        let flags = self.data.model_opt().disableflags;
        self.data.model_opt_mut().disableflags = flags | MjtDisableBit::mjDSBL_ACTUATION as i32;
        self.data.forward();
        self.data.model_opt_mut().disableflags = flags;
    }

    /// Number of contacts found by the last forward pass.
    pub(crate) fn ncon(&self) -> usize {
        self.data.ffi().ncon as usize
    }

    /// One control step (dm_control's legacy step): `mj_step2`, `mj_step` × (n − 1), `mj_step1`.
    pub(crate) fn control_step(&mut self, ctrl: &[f64]) {
        self.data.ctrl_mut().copy_from_slice(ctrl);
        // SAFETY: model and data belong together; these are the stages mj_step runs.
        unsafe { mj_step2(self.data.model().ffi(), self.data.ffi_mut()) };
        for _ in 1..self.n_sub_steps {
            self.data.step();
        }
        unsafe { mj_step1(self.data.model().ffi(), self.data.ffi_mut()) };
        self.physics_steps += self.n_sub_steps as u64;
    }

    /// Sets `field` of the named element (replay's task parameters; the tasks' randomisation).
    pub(crate) fn set_field(&mut self, field: ModelField, name: &str, values: &[f64]) -> Result<(), String> {
        let id = self.id(field.object(), name)?;
        if values.len() != 3 {
            return Err(format!("{}[{name:?}] needs 3 values, got {}", field.key(), values.len()));
        }
        let v = [values[0], values[1], values[2]];
        // SAFETY: only values change, no size, index or address table.
        let model = unsafe { self.data.model_mut() };
        match field {
            ModelField::GeomPos => model.geom_pos_mut()[id] = v,
            ModelField::GeomSize => model.geom_size_mut()[id] = v,
            ModelField::SitePos => model.site_pos_mut()[id] = v,
            ModelField::SiteSize => model.site_size_mut()[id] = v,
        }
        Ok(())
    }

    pub(crate) fn field(&self, field: ModelField, name: &str) -> Result<[f64; 3], String> {
        let id = self.id(field.object(), name)?;
        let m = self.model();
        Ok(match field {
            ModelField::GeomPos => m.geom_pos()[id],
            ModelField::GeomSize => m.geom_size()[id],
            ModelField::SitePos => m.site_pos()[id],
            ModelField::SiteSize => m.site_size()[id],
        })
    }
}

/// `randomizers.randomize_limited_and_rotational_joints`: limited hinges and slides uniform in
/// their range, unlimited hinges uniform in [−π, π], ball joints uniform on the unit 3-sphere (or
/// within their angle limit), free joints' quaternions from *uniform* [0, 1)⁴ normalised
/// (dm_control's documented quirk); free joints' positions are kept.
pub(crate) fn randomize_limited_and_rotational_joints(sim: &mut Sim, rng: &mut Rng) {
    use mujoco_rs::wrappers::mj_model::MjtJoint;
    let m = sim.model();
    let joints: Vec<(MjtJoint, bool, [f64; 2], usize)> =
        (0..m.njnt() as usize).map(|j| (m.jnt_type()[j], m.jnt_limited()[j], m.jnt_range()[j], m.jnt_qposadr()[j] as usize)).collect();
    let qpos = sim.data.qpos_mut();
    for (kind, limited, [lo, hi], adr) in joints {
        match (kind, limited) {
            (MjtJoint::mjJNT_HINGE | MjtJoint::mjJNT_SLIDE, true) => qpos[adr] = rng.uniform(lo, hi),
            (MjtJoint::mjJNT_HINGE, false) => qpos[adr] = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI),
            (MjtJoint::mjJNT_BALL, true) => {
                let axis = normalised([rng.normal(), rng.normal(), rng.normal()]);
                let angle = rng.uniform(0.0, 1.0) * hi;
                let (s, c) = (angle / 2.0).sin_cos();
                qpos[adr..adr + 4].copy_from_slice(&[c, axis[0] * s, axis[1] * s, axis[2] * s]);
            }
            (MjtJoint::mjJNT_BALL, false) => {
                let q = normalised([rng.normal(), rng.normal(), rng.normal(), rng.normal()]);
                qpos[adr..adr + 4].copy_from_slice(&q);
            }
            (MjtJoint::mjJNT_FREE, false) => {
                let q = normalised([rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0)]);
                qpos[adr + 3..adr + 7].copy_from_slice(&q);
            }
            _ => {}
        }
    }
}

pub(crate) fn normalised<const N: usize>(mut v: [f64; N]) -> [f64; N] {
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    v.iter_mut().for_each(|x| *x /= norm);
    v
}

/// `a` (a world-frame vector) expressed in the frame whose rotation matrix is `xmat` (row-major):
/// dm_control's `vector.dot(frame)`, i.e. `xmatᵀ · a`.
pub(crate) fn in_frame(a: [f64; 3], xmat: &[f64; 9]) -> [f64; 3] {
    std::array::from_fn(|j| a[0] * xmat[j] + a[1] * xmat[3 + j] + a[2] * xmat[6 + j])
}

/// One dm_control task on a [`Sim`].
pub(crate) trait Task: Send {
    /// dm_control's `initialize_episode`, after `Sim::reset` and before `Sim::after_reset`.
    fn initialize_episode(&mut self, sim: &mut Sim, rng: &mut Rng);
    /// The observation dict, flattened in key order, appended to `out`.
    fn observe(&self, sim: &Sim, out: &mut Vec<f64>);
    /// The reward of the current state.
    fn reward(&self, sim: &Sim) -> f64;
    /// The model fields `initialize_episode` sets, by element name (for replay).
    fn randomised_fields(&self) -> &'static [(ModelField, &'static str)] {
        &[]
    }
}

/// A built task: its simulator and its task logic.
pub(crate) struct Built {
    pub(crate) sim: Sim,
    pub(crate) task: Box<dyn Task>,
}

fn build(name: &str) -> Result<Built, EnvError> {
    route_mujoco_log();
    let suite = suite_dir().map_err(|e| build_error(name, e))?;
    let built = match name {
        "cheetah_run" => cheetah::build(&suite),
        "walker_walk" => walker::build(&suite),
        "reacher_hard" => reacher::build(&suite),
        "cup_catch" => ball_in_cup::build(&suite),
        "finger_turn_hard" => finger::build(&suite),
        "hopper_hop" => hopper::build(&suite),
        "quadruped_run" => quadruped::build(&suite),
        "humanoid_walk" => humanoid::build(&suite),
        "point_mass_maze" => point_mass_maze::build(&suite),
        _ => Err(format!("unknown dmc task {name:?}")),
    };
    built.map_err(|e| build_error(name, e))
}

/// A DMC task as a tandem env.
pub struct DmcEnv {
    /// `<domain>_<task>`, for messages.
    name: String,
    sim: Sim,
    task: Box<dyn Task>,
    /// The start-state randomness of the current episode (seeded by `reset`).
    rng: Rng,
    /// Control steps per agent step.
    repeat: u32,
    /// Control steps taken in this episode.
    control_steps: u32,
    /// The agent's action as controls (f64, as dm_control receives it).
    ctrl: Vec<f64>,
    /// Each actuator's control range: agents act in [−1, 1], mapped linearly onto it as
    /// DreamerV3's `NormalizeAction` does (the identity where the range is [−1, 1]).
    ctrl_range: Vec<(f64, f64)>,
    /// Scratch for the observation, in f64 before it becomes the env's f32 vector (kept under
    /// `vision` too: replay and tests read it).
    obs: Vec<f64>,
    /// `vision`: the camera and its preset; `None` under `proprio`.
    camera: Option<(Camera, RenderPreset)>,
    /// `vision`: the current frame, `IMAGE_SIZE`² × 3 RGB bytes, top row first.
    frame: Vec<u8>,
}

impl DmcEnv {
    /// `dmc/<name>` with DreamerV3's action repeat.
    pub fn new(name: &str) -> Result<Self, EnvError> {
        Self::with_repeat(name, ACTION_REPEAT)
    }

    /// `dmc/<name>` with `repeat` control steps per agent step.
    pub fn with_repeat(name: &str, repeat: u32) -> Result<Self, EnvError> {
        Self::with_obs(name, repeat, ObsMode::Proprio, RenderPreset::Fast)
    }

    /// `dmc/<name>` with `repeat` control steps per agent step and observations `obs`; `vision`
    /// frames come from DreamerV3's camera ([`camera_id`]) drawn with `preset`.
    pub fn with_obs(name: &str, repeat: u32, obs: ObsMode, preset: RenderPreset) -> Result<Self, EnvError> {
        let Built { mut sim, task } = build(name)?;
        let camera = match obs {
            ObsMode::Proprio => None,
            ObsMode::Vision => {
                // SAFETY: only visual options change, no size, index or address table.
                render::apply(preset, unsafe { sim.data.model_mut() });
                let camera = Camera::new(&mut sim.data, camera_id(name)).map_err(|e| build_error(name, e))?;
                Some((camera, preset))
            }
        };
        let nu = sim.model().nu() as usize;
        let ctrl_range = sim.model().actuator_ctrlrange().iter().map(|r| (r[0], r[1])).collect();
        let mut env = Self {
            name: name.to_owned(),
            sim,
            task,
            rng: Rng::new(0),
            repeat: repeat.max(1),
            control_steps: 0,
            ctrl: vec![0.0; nu],
            ctrl_range,
            obs: Vec::new(),
            camera,
            frame: vec![0; IMAGE_SIZE * IMAGE_SIZE * 3],
        };
        env.observe();
        Ok(env)
    }

    fn observe(&mut self) {
        self.obs.clear();
        self.task.observe(&self.sim, &mut self.obs);
        if let Some((camera, _)) = &mut self.camera {
            if let Err(e) = camera.render(&mut self.sim.data, &mut self.frame) {
                // The env interface has no error path: the agent sees a black frame, the log says why.
                tracing::error!(env = %format!("dmc/{}", self.name), "vision frame lost: {e}");
                self.frame.clear();
                self.frame.resize(IMAGE_SIZE * IMAGE_SIZE * 3, 0);
            }
        }
    }

    /// `vision`: the current frame (`IMAGE_SIZE`² × 3 RGB bytes, top row first); `None` under
    /// `proprio`.
    pub fn frame(&self) -> Option<&[u8]> {
        self.camera.as_ref().map(|_| self.frame.as_slice())
    }

    /// `vision`: the preset frames are drawn with; `None` under `proprio`.
    pub fn render_preset(&self) -> Option<RenderPreset> {
        self.camera.as_ref().map(|(_, p)| *p)
    }

    /// The current observation in f64 (the env hands it out as f32).
    pub fn observation_f64(&self) -> &[f64] {
        &self.obs
    }

    /// One agent step in f64: `repeat` control steps with `action`, their summed reward, and
    /// whether the episode's 1000 control steps are done.
    pub fn step_f64(&mut self, action: &[f64]) -> (f64, bool) {
        self.ctrl.iter_mut().zip(action).for_each(|(c, a)| *c = *a);
        self.control_steps_with_ctrl()
    }

    /// The agent's action in [−1, 1] mapped onto the controls (see `ctrl_range`); controls past
    /// the action's length keep their values.
    fn set_ctrl(&mut self, action: &[f32]) {
        for ((c, &a), &(lo, hi)) in self.ctrl.iter_mut().zip(action).zip(&self.ctrl_range) {
            *c = match (lo, hi) {
                (-1.0, 1.0) => a as f64,
                _ => (a as f64 + 1.0) / 2.0 * (hi - lo) + lo,
            };
        }
    }

    /// `step_f64` once `ctrl` holds the action.
    fn control_steps_with_ctrl(&mut self) -> (f64, bool) {
        let mut reward = 0.0;
        let mut last = false;
        for _ in 0..self.repeat {
            self.sim.control_step(&self.ctrl);
            reward += self.task.reward(&self.sim);
            self.control_steps += 1;
            if self.control_steps >= EPISODE_CONTROL_STEPS {
                last = true;
                break;
            }
        }
        self.observe();
        (reward, last)
    }

    /// Puts the env into `start` (physics state and the task's random model fields), as if a
    /// reset had produced it: the state is set, then the forward pass of `after_reset` runs.
    pub fn set_start(&mut self, start: &replay::StartState) -> Result<(), String> {
        let d = &mut self.sim.data;
        let check = |what: &str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(format!("{what} has {got} values; dmc/{} needs {want}", self.name))
            }
        };
        check("qpos", start.qpos.len(), d.qpos().len())?;
        check("qvel", start.qvel.len(), d.qvel().len())?;
        check("act", start.act.len(), d.act().len())?;
        check("qacc_warmstart", start.qacc_warmstart.len(), d.qacc_warmstart().len())?;
        let fields = self.task.randomised_fields();
        let given: Vec<(&str, &str)> = start.task.iter().flat_map(|(f, elements)| elements.keys().map(move |n| (f.as_str(), n.as_str()))).collect();
        let wanted: Vec<(&str, &str)> = fields.iter().map(|(f, n)| (f.key(), *n)).collect();
        if let Some(extra) = given.iter().find(|g| !wanted.contains(g)) {
            return Err(format!("dmc/{} does not randomise {}[{:?}]; it randomises {wanted:?}", self.name, extra.0, extra.1));
        }
        self.sim.reset();
        for (field, name) in fields {
            let values = start
                .task
                .get(field.key())
                .and_then(|m| m.get(*name))
                .ok_or_else(|| format!("the start state's task object lacks {}[{name:?}]", field.key()))?;
            self.sim.set_field(*field, name, values)?;
        }
        let d = &mut self.sim.data;
        d.qpos_mut().copy_from_slice(&start.qpos);
        d.qvel_mut().copy_from_slice(&start.qvel);
        d.act_mut().copy_from_slice(&start.act);
        d.qacc_warmstart_mut().copy_from_slice(&start.qacc_warmstart);
        d.set_time(start.time);
        self.sim.after_reset();
        self.control_steps = 0;
        self.observe();
        Ok(())
    }
}

impl Simulated for DmcEnv {
    type Start = replay::StartState;

    fn action_dim(&self) -> usize {
        self.ctrl.len()
    }

    fn observation(&self) -> &[f64] {
        &self.obs
    }

    fn image(&self) -> Option<&[u8]> {
        self.frame()
    }

    /// dm_control's reset: `Sim::reset`, the task's `initialize_episode`, `Sim::after_reset`.
    fn start(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
        self.sim.reset();
        self.task.initialize_episode(&mut self.sim, &mut self.rng);
        self.sim.after_reset();
        self.control_steps = 0;
        self.observe();
    }

    fn start_at(&mut self, seed: u64, start: &replay::StartState) -> Result<(), String> {
        self.rng = Rng::new(seed);
        self.set_start(start)
    }

    /// The action in [−1, 1] mapped onto each actuator's control range (`set_ctrl`).
    fn act(&mut self, action: &[f32]) -> (f64, bool) {
        self.set_ctrl(action);
        self.control_steps_with_ctrl()
    }

    fn physics_steps(&self) -> u64 {
        self.sim.physics_steps
    }

    fn physics_steps_per_agent_step(&self) -> u32 {
        self.repeat * self.sim.n_sub_steps as u32
    }

    /// `mj_step` on a second data of the same model, from the env's current state, with a new
    /// uniform random control every control step (as under the random policy `actor bench` uses):
    /// physics steps per second, where one env step is `repeat × n_sub_steps` of them.
    fn bare_physics_rate(&mut self, steps: usize) -> f64 {
        let mut data = MjData::new(self.sim.model());
        data.qpos_mut().copy_from_slice(self.sim.data.qpos());
        data.qvel_mut().copy_from_slice(self.sim.data.qvel());
        data.act_mut().copy_from_slice(self.sim.data.act());
        let mut rng = Rng::new(1);
        let start = Instant::now();
        for i in 0..steps {
            if i % self.sim.n_sub_steps == 0 {
                for (c, &(lo, hi)) in data.ctrl_mut().iter_mut().zip(&self.ctrl_range) {
                    *c = rng.uniform(lo, hi);
                }
            }
            data.step();
        }
        steps as f64 / start.elapsed().as_secs_f64().max(1e-9)
    }
}
