//! What the two MuJoCo families, `dmc/*` and `metaworld/*`, share: the task's random numbers
//! ([`Rng`]), MuJoCo's log routed to `tracing`, `vision` frames ([`render`]), dm_control's
//! `tolerance` ([`rewards`]), what `actor replay` reads ([`replay`]), and one [`Env`] impl over
//! what differs between them ([`Simulated`]).
use std::sync::Once;

use mujoco_rs::prelude::{MjLogMessage, MjtLogLevel};
use proto::control::{ActionSpec, ObsSpec};
use proto::rng::SplitMix64;
use serde::de::DeserializeOwned;

use super::{Env, Observation, Step, StepInfo};
use render::IMAGE_SIZE;

pub mod render;
pub mod replay;
pub mod rewards;

/// The task's random numbers (our own stream: the distributions are the Python packages', the
/// draws are not numpy's).
pub(crate) struct Rng(SplitMix64);

impl Rng {
    pub(crate) fn new(seed: u64) -> Self {
        Self(SplitMix64::new(seed))
    }

    /// Uniform in `[lo, hi)` with 53 bits.
    pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let u = (self.0.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
        lo + (hi - lo) * u
    }

    /// Standard normal (Box–Muller).
    pub(crate) fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(0.0, 1.0);
        let u2 = self.uniform(0.0, 1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// Sends MuJoCo's messages to `tracing` (target `mujoco`) instead of its default (stdout and
/// `MUJOCO_LOG.TXT` in the working directory), once per process, before either family first
/// touches MuJoCo.
pub(crate) fn route_mujoco_log() {
    static ROUTED: Once = Once::new();
    // SAFETY: every MuJoCo use of the two families starts in their env builders, which wait here
    // until the handler is in place, so no thread of ours runs MuJoCo while it is set.
    ROUTED.call_once(|| unsafe { mujoco_rs::logging::set_log_handler(mujoco_to_tracing) });
}

fn mujoco_to_tracing(m: &MjLogMessage) {
    let func = m.func().unwrap_or_default();
    let subject = m.subject();
    let body = m.body().unwrap_or_default();
    let sep = if func.is_empty() { "" } else { ": " };
    let text = if body.is_empty() { format!("{func}{sep}{subject}") } else { format!("{func}{sep}{subject}\n{body}") };
    match m.level() {
        // MuJoCo ends the process after an error message returns.
        MjtLogLevel::mjLOG_ERROR => tracing::error!(target: "mujoco", "{text}"),
        MjtLogLevel::mjLOG_WARNING => tracing::warn!(target: "mujoco", "{text}"),
        MjtLogLevel::mjLOG_INFO => tracing::info!(target: "mujoco", "{text}"),
        MjtLogLevel::mjLOG_DEBUG => tracing::debug!(target: "mujoco", "{text}"),
    }
}

/// A MuJoCo task as its [`Env`] sees it: what differs between the families. The env acts in
/// [−1, 1]; its observation is the f64 vector as f32 (`proprio`) or the frame (`vision`); every
/// step has discount 1 and none is terminal (episodes end at a time limit, with `is_last`).
pub(crate) trait Simulated: Send {
    /// What [`Env::reset_at_into`] reads: the family's `actor replay` start state (`S.json`).
    type Start: DeserializeOwned;
    /// Action length.
    fn action_dim(&self) -> usize;
    /// The current observation in f64.
    fn observation(&self) -> &[f64];
    /// `vision`: the current frame (`IMAGE_SIZE`² × 3 RGB bytes, top row first); `None` under
    /// `proprio`.
    fn image(&self) -> Option<&[u8]>;
    /// Starts an episode drawn from `seed`.
    fn start(&mut self, seed: u64);
    /// Starts an episode at `start`; `seed` seeds what the episode draws later. An error says why
    /// the state does not fit.
    fn start_at(&mut self, seed: u64, start: &Self::Start) -> Result<(), String>;
    /// One agent step: the summed reward and whether the episode's time is up.
    fn act(&mut self, action: &[f32]) -> (f64, bool);
    /// Whether the last step succeeded, for tasks with a success criterion.
    fn task_success(&self) -> Option<bool> {
        None
    }
    /// Simulator steps taken since the env was made.
    fn physics_steps(&self) -> u64;
    /// Simulator steps one agent step takes.
    fn physics_steps_per_agent_step(&self) -> u32;
    /// Bare simulator steps per second of the same model over `steps` steps (`actor bench`).
    fn bare_physics_rate(&mut self, steps: usize) -> f64;
}

/// The step's info; the observation is the env's current one.
fn info<T: Simulated>(env: &T, reward: f64, is_first: bool, is_last: bool) -> StepInfo {
    StepInfo { reward: reward as f32, discount: 1.0, is_first, is_last, is_terminal: false, success: env.task_success() }
}

fn record<T: Simulated>(env: &T, reward: f64, is_first: bool, is_last: bool) -> Step {
    let obs = match env.image() {
        None => Observation::Vector(env.observation().iter().map(|&x| x as f32).collect()),
        Some(frame) => Observation::Image(frame.to_vec()),
    };
    info(env, reward, is_first, is_last).with_obs(obs)
}

/// The observation as the bytes of a step record, into `out` (equal to
/// `record(..).obs.write_bytes(out)`).
fn write_observation<T: Simulated>(env: &T, out: &mut Vec<u8>) {
    out.clear();
    match env.image() {
        None => {
            let obs = env.observation();
            out.resize(4 * obs.len(), 0);
            for (b, &x) in out.chunks_exact_mut(4).zip(obs) {
                b.copy_from_slice(&(x as f32).to_le_bytes());
            }
        }
        Some(frame) => out.extend_from_slice(frame),
    }
}

impl<T: Simulated> Env for T {
    fn obs_spec(&self) -> ObsSpec {
        match self.image() {
            None => ObsSpec::Vector { dim: self.observation().len() as u32 },
            Some(_) => ObsSpec::Image { height: IMAGE_SIZE as u32, width: IMAGE_SIZE as u32, channels: 3 },
        }
    }

    fn action_spec(&self) -> ActionSpec {
        ActionSpec::Continuous { dim: self.action_dim() as u32, low: -1.0, high: 1.0 }
    }

    fn reset(&mut self, seed: u64) -> Step {
        self.start(seed);
        record(self, 0.0, true, false)
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let (reward, last) = self.act(action);
        record(self, reward, false, last)
    }

    fn reset_into<'a>(&'a mut self, seed: u64, scratch: &'a mut Vec<u8>) -> (StepInfo, &'a [u8]) {
        self.start(seed);
        write_observation(self, scratch);
        (info(self, 0.0, true, false), scratch)
    }

    fn reset_at_into<'a>(&'a mut self, seed: u64, start: &str, scratch: &'a mut Vec<u8>) -> Result<(StepInfo, &'a [u8]), String> {
        let state: T::Start = serde_json::from_str(start).map_err(|e| format!("not a valid start state (an `actor replay` S.json): {e}"))?;
        self.start_at(seed, &state)?;
        write_observation(self, scratch);
        Ok((info(self, 0.0, true, false), scratch))
    }

    fn step_into<'a>(&'a mut self, action: &[f32], scratch: &'a mut Vec<u8>) -> (StepInfo, &'a [u8]) {
        let (reward, last) = self.act(action);
        write_observation(self, scratch);
        (info(self, reward, false, last), scratch)
    }

    fn bare_physics_steps_per_second(&mut self, steps: usize) -> Option<f64> {
        Some(self.bare_physics_rate(steps))
    }

    fn physics_steps_taken(&self) -> Option<u64> {
        Some(self.physics_steps())
    }

    fn physics_steps_per_env_step(&self) -> Option<u32> {
        Some(self.physics_steps_per_agent_step())
    }

    fn success(&self) -> Option<bool> {
        self.task_success()
    }
}
