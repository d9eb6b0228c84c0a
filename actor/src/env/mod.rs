//! The environment interface the actor hosts, and the registry of env ids.
//!
//! Env ids are `<family>/<name>`: `toy/…` (small deterministic envs for tests and the quickstart),
//! `minatar/<game>` (the five MinAtar games), `dmc/<domain>_<task>` (nine DeepMind Control tasks) and
//! `metaworld/<task>` (eight Metaworld manipulation tasks).
use proto::config::{ObsMode, RenderPreset};
use proto::control::{ActionSpec, ObsSpec};

pub mod corridor;
pub mod dmc;
pub mod maze;
pub mod metaworld;
pub mod minatar;
pub mod mujoco;

/// An observation as the env produced it.
#[derive(Debug, Clone, PartialEq)]
pub enum Observation {
    /// `proprio`: an f32 vector.
    Vector(Vec<f32>),
    /// `vision`: u8 pixels, H×W×C.
    Image(Vec<u8>),
}

impl Observation {
    /// The bytes that travel in a step record (f32 little-endian, or the pixels).
    pub fn write_bytes(&self, out: &mut Vec<u8>) {
        out.clear();
        match self {
            Observation::Vector(v) => out.extend(v.iter().flat_map(|x| x.to_le_bytes())),
            Observation::Image(p) => out.extend_from_slice(p),
        }
    }
}

/// One env transition, DreamerV3-style: the observation after the step and what came with it.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub obs: Observation,
    pub reward: f32,
    /// 0 at a terminal state, 1 otherwise.
    pub discount: f32,
    /// First step after `reset`.
    pub is_first: bool,
    /// Episode ends here (terminal or truncated).
    pub is_last: bool,
    /// The end is a true terminal state (not a time limit).
    pub is_terminal: bool,
}

impl Step {
    /// The step without its observation.
    pub fn info(&self) -> StepInfo {
        StepInfo { reward: self.reward, discount: self.discount, is_first: self.is_first, is_last: self.is_last, is_terminal: self.is_terminal, success: None }
    }
}

/// A [`Step`] without its observation: what [`Env::step_into`] returns beside the observation
/// bytes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    pub reward: f32,
    /// 0 at a terminal state, 1 otherwise.
    pub discount: f32,
    /// First step after `reset`.
    pub is_first: bool,
    /// Episode ends here (terminal or truncated).
    pub is_last: bool,
    /// The end is a true terminal state (not a time limit).
    pub is_terminal: bool,
    /// The env's success at this step (Metaworld's `info["success"]`); `None` where it has none.
    pub success: Option<bool>,
}

impl StepInfo {
    /// The step with its observation.
    pub fn with_obs(self, obs: Observation) -> Step {
        let StepInfo { reward, discount, is_first, is_last, is_terminal, success: _ } = self;
        Step { obs, reward, discount, is_first, is_last, is_terminal }
    }
}

/// An environment slot.
pub trait Env: Send {
    fn obs_spec(&self) -> ObsSpec;
    fn action_spec(&self) -> ActionSpec;
    /// Starts an episode; the returned step has `is_first` set, zero reward and discount 1.
    fn reset(&mut self, seed: u64) -> Step;
    /// Applies an action (discrete: one value holding the index; continuous: the vector).
    fn step(&mut self, action: &[f32]) -> Step;
    /// [`Env::reset`] with the observation as the bytes a step record carries
    /// ([`Observation::write_bytes`]): the path the actor serves through. Returns the step and
    /// its observation bytes, which are either written into `scratch` (the default) or the env's
    /// own (an env that keeps its observation bytes between steps updates them in place instead
    /// of writing every byte again). `scratch` need not hold anything from an earlier call. The
    /// bytes must equal `reset`'s.
    fn reset_into<'a>(&'a mut self, seed: u64, scratch: &'a mut Vec<u8>) -> (StepInfo, &'a [u8]) {
        let step = self.reset(seed);
        step.obs.write_bytes(scratch);
        (step.info(), scratch)
    }
    /// [`Env::reset_into`] at a given state instead of one drawn from the seed: `start` is the
    /// JSON of an `actor replay` state file (`seed` seeds what the episode draws later). Only DMC and Metaworld
    /// envs have one; an error says why the state does not fit.
    fn reset_at_into<'a>(&'a mut self, _seed: u64, _start: &str, _scratch: &'a mut Vec<u8>) -> Result<(StepInfo, &'a [u8]), String> {
        Err("only dmc/<task> and metaworld/<task> envs start from a state file".into())
    }
    /// [`Env::step`] with the observation as the bytes a step record carries (see
    /// [`Env::reset_into`]).
    fn step_into<'a>(&'a mut self, action: &[f32], scratch: &'a mut Vec<u8>) -> (StepInfo, &'a [u8]) {
        let step = self.step(action);
        step.obs.write_bytes(scratch);
        (step.info(), scratch)
    }
    /// For physics-based envs: bare simulator steps per second of the same model, measured over
    /// `steps` steps, as the baseline of `actor bench`. `None` where there is no simulator.
    fn bare_physics_steps_per_second(&mut self, _steps: usize) -> Option<f64> {
        None
    }
    /// For physics-based envs: simulator steps taken since the env was made, episode starts
    /// included (some tasks settle the model for hundreds of steps before the first observation).
    fn physics_steps_taken(&self) -> Option<u64> {
        None
    }
    /// For physics-based envs: simulator steps one env step takes (action repeat × sub-steps).
    fn physics_steps_per_env_step(&self) -> Option<u32> {
        None
    }
    /// For tasks with a success criterion (Metaworld): whether the last step succeeded (the
    /// package's `info["success"]`); `None` where the env has none.
    fn success(&self) -> Option<bool> {
        None
    }
}

/// Why an env could not be made.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown env id {id:?}; available: {available}")]
    Unknown { id: String, available: String },
    #[error("env {id:?} has no {mode:?} observations; use obs = \"{supported}\"")]
    UnsupportedObs { id: String, mode: ObsMode, supported: &'static str },
    /// The env exists but could not be built here (e.g. a simulator asset is missing).
    #[error("env {id:?} could not be built: {reason}")]
    Build { id: String, reason: String },
}

/// Env ids this build can host.
pub fn available() -> Vec<&'static str> {
    let mut ids = vec!["toy/corridor", "toy/fragile", "toy/maze"];
    ids.extend_from_slice(minatar::IDS);
    ids.extend_from_slice(dmc::IDS);
    ids.extend_from_slice(metaworld::IDS);
    ids
}

/// Makes the env `id` with observation mode `obs`; simulated `vision` frames drawn with the
/// `fast` preset (tools and tests). Runs choose the preset from config: [`make_with`].
pub fn make(id: &str, obs: ObsMode) -> Result<Box<dyn Env>, EnvError> {
    make_with(id, obs, RenderPreset::Fast)
}

/// Makes the env `id` with observation mode `obs`, drawing simulated frames with `render`.
pub fn make_with(id: &str, obs: ObsMode, render: RenderPreset) -> Result<Box<dyn Env>, EnvError> {
    let unknown = || EnvError::Unknown { id: id.into(), available: available().join(", ") };
    match id.split_once('/') {
        Some(("toy", "corridor")) => match obs {
            ObsMode::Proprio => Ok(Box::new(corridor::Corridor::default())),
            ObsMode::Vision => Err(EnvError::UnsupportedObs { id: id.into(), mode: obs, supported: "proprio" }),
        },
        Some(("toy", "fragile")) => match obs {
            ObsMode::Proprio => Ok(Box::new(corridor::Fragile::default())),
            ObsMode::Vision => Err(EnvError::UnsupportedObs { id: id.into(), mode: obs, supported: "proprio" }),
        },
        Some(("toy", "maze")) => match obs {
            ObsMode::Proprio => Ok(Box::new(maze::Maze::default())),
            ObsMode::Vision => Err(EnvError::UnsupportedObs { id: id.into(), mode: obs, supported: "proprio" }),
        },
        Some(("minatar", name)) => minatar::make(name, obs).unwrap_or_else(|| Err(unknown())),
        Some(("dmc", name)) => dmc::make_with(name, obs, render).unwrap_or_else(|| Err(unknown())),
        Some(("metaworld", name)) => {
            metaworld::make_with(name, obs, render).unwrap_or_else(|| Err(EnvError::Unknown { id: id.into(), available: metaworld::IDS.join(", ") }))
        }
        _ => Err(unknown()),
    }
}
