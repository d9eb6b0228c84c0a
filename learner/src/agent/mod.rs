//! The DreamerV3 agent: one world model, one actor-critic (or Plan2Explore's two), one LaProp
//! over all of their parameters (the 2024 reference's single optimiser), and the policy that
//! acts in the environments.
//!
//! **One update** on a batch `[B, T]` (DreamerV3 section 2 and 3, the reference's `Agent.train`):
//!
//! ```text
//! (L_wm, post) = WorldModel::loss(batch)               post: posterior states [B, T]
//! imag         = imagine H = 15 prior steps from sg(post) flattened to N = B·T starts
//! L_ac         = 1.0·L_policy + 1.0·L_value + 0.3·L_repval          (behavior/mod.rs)
//! θ ← LaProp(∇θ (L_wm + L_ac))                          one backward, one step
//! θ' ← (1 − τ)·θ' + τ·θ                                 slow critic(s)
//! ```
//!
//! With Plan2Explore, `L_ac` is the ensemble loss plus the exploration and task behaviours'
//! losses (expl.rs); the exploration policy collects data and the task policy is evaluated.
//!
//! **Deliberate difference from the reference.** Every update starts the RSSM of every sequence
//! from the zero initial state. The reference's `replay_context` stores with each replayed step
//! the latent it last had (when collected or trained on) and resumes the sequence from it; we
//! keep no such cache.
//! The first steps of each sequence then carry a filtering transient, which the reference avoids.
//!
//! **Randomness.** libtorch's generator state cannot be read or restored through tch, so the
//! agent re-seeds the global generator (`tch::manual_seed`) at the top of every `train` call from
//! `(seed, updates)` and of every `policy` call from `(seed, policy calls)`. A checkpoint stores
//! both counters, which makes a resumed run draw the same numbers as an uninterrupted one: its
//! next losses are identical bit for bit on CPU. Anything else in the process that draws from
//! libtorch's generator while an agent call runs breaks that; agent calls themselves take a
//! process-wide lock, so two agents in one process do not interleave.
//!
//! **Acting.** A policy call filters one observation per slot into the posterior, exactly as
//! in training, and samples the behaviour's policy. The action it remembers as the slot's next
//! `prev_action` is the one the environment receives (clipped to `[−1, 1]` when continuous),
//! so acting sees the same previous actions as training on the stored steps does; the
//! reference remembers the unclipped sample.
//!
//! **Timings.** `time/world_model`, `time/imagination` and `time/actor_critic` are the forward
//! passes of the three parts; `time/backward_step` is the one backward pass through the summed
//! loss plus the optimiser and slow-critic updates; `time/train` is the whole call. On CUDA the
//! device is synchronised at each boundary so that each part is charged its own kernels.
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Mutex, MutexGuard};
use std::time::Instant;

use tch::{nn, Device, Kind, Tensor};

use crate::behavior::{host_metrics, Behavior, BehaviorConfig, Replay};
use crate::expl::{Plan2Explore, Plan2ExploreConfig};
use crate::nets::{ActSpace, ObsSpace, PolicyInputAutoencoder, RssmState, WmInputs, WorldModel};
use crate::optim::{LaProp, LaPropConfig, OptimError};
use crate::preset::Preset;
use crate::returns::StateError;

/// The batched policy call ([`Agent::initial_state`], [`Agent::policy`]).
mod acting;

/// One training batch, every tensor `[B, T, ..]` on the agent's device.
#[derive(Debug)]
pub struct TrainBatch {
    /// Image observations `[B, T, H, W, C]` u8, when the observation space has an image.
    pub image: Option<Tensor>,
    /// Vector observations `[B, T, D]` f32, when the observation space has a vector.
    pub vector: Option<Tensor>,
    /// The action that led to observation `t` `[B, T, A]` f32 (already shifted, zero where
    /// `is_first`); one-hot when discrete.
    pub prev_action: Tensor,
    /// Reward of arriving at observation `t` `[B, T]` f32.
    pub reward: Tensor,
    /// Episode starts `[B, T]` bool.
    pub is_first: Tensor,
    /// Episode ends (terminal or truncated) `[B, T]` bool.
    pub is_last: Tensor,
    /// Terminal steps `[B, T]` bool.
    pub is_terminal: Tensor,
}

impl TrainBatch {
    /// The keys the world model reads.
    pub fn wm_inputs(&self) -> WmInputs<'_> {
        WmInputs {
            image: self.image.as_ref(),
            vector: self.vector.as_ref(),
            prev_action: &self.prev_action,
            reward: &self.reward,
            is_first: &self.is_first,
            is_terminal: &self.is_terminal,
        }
    }
}

/// What an [`Agent`] is built from.
#[derive(Debug, Clone)]
pub struct AgentConfig {
    /// Network sizes and world-model constants.
    pub preset: Preset,
    /// What the agent observes.
    pub obs: ObsSpace,
    /// What the agent does.
    pub act: ActSpace,
    /// Where the networks live.
    pub device: Device,
    /// Seeds the initialisation and, with the update and call counters, every random draw.
    pub seed: u64,
    /// Plan2Explore with critic weights `(w_task, w_expl)`; `None` is plain DreamerV3.
    pub explore: Option<(f64, f64)>,
}

/// The recurrent state of the policy for `K` environment slots, on the agent's device.
#[derive(Debug)]
pub struct PolicyState {
    /// The posterior latent after the last observation of each slot `[K]`.
    latent: RssmState,
    /// The action each slot took last `[K, A]` (one-hot when discrete, clipped when continuous),
    /// the `prev_action` of its next observation.
    prev_action: Tensor,
}

impl PolicyState {
    /// Number of slots.
    pub fn slots(&self) -> usize {
        self.prev_action.size()[0] as usize
    }
}

/// Which policy acts, and how.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyMode {
    /// The collecting policy (the exploration policy under Plan2Explore), sampled.
    Explore,
    /// The task policy, sampled (the reference samples in evaluation too).
    Eval,
}

/// Why an agent operation failed.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The configuration cannot be built.
    #[error("agent config: {0}")]
    Config(String),
    /// A batch or observation tensor does not fit the agent's spaces.
    #[error("{what}: expected {expected}, got {actual}")]
    Shape { what: String, expected: String, actual: String },
    /// Saving or loading a checkpoint failed.
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
    /// libtorch reported an error.
    #[error("libtorch failed: {0}")]
    Torch(#[from] tch::TchError),
}

/// The actor-critic part: one behaviour, or Plan2Explore's ensemble and two behaviours.
#[derive(Debug)]
#[allow(clippy::large_enum_variant)] // one per agent; boxing would buy nothing
pub(crate) enum Behaviors {
    /// Plain DreamerV3.
    Single(Behavior),
    /// Plan2Explore.
    Explore(Plan2Explore),
}

/// The DreamerV3 agent (module header).
#[derive(Debug)]
pub struct Agent {
    pub(crate) cfg: AgentConfig,
    pub(crate) opt_cfg: LaPropConfig,
    /// Every trained parameter: world model and actor-critic (slow critics live in their own
    /// frozen stores, inside the behaviours).
    pub(crate) vs: nn::VarStore,
    pub(crate) wm: WorldModel,
    pub(crate) beh: Behaviors,
    /// The policy-input autoencoder (OOD detector of the actor's inputs, paper App. A.8).
    pub(crate) pae: PolicyInputAutoencoder,
    pub(crate) opt: LaProp,
    /// Updates done.
    pub(crate) updates: u64,
    /// Policy calls done.
    pub(crate) policy_calls: u64,
    /// The world model is not trained (Passive_sameWM): updates train the actor-critic only.
    pub(crate) wm_frozen: bool,
}

/// Serialises agent calls that re-seed and draw from libtorch's global generator.
static RNG: Mutex<()> = Mutex::new(());

fn rng_lock() -> MutexGuard<'static, ()> {
    RNG.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A well-mixed 64-bit value for each `(seed, stream, counter)`: draw `counter` of the SplitMix64
/// sequence of stream `stream`.
fn mix(seed: u64, stream: u64, counter: u64) -> u64 {
    proto::rng::SplitMix64::nth(seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03), counter)
}

const STREAM_INIT: u64 = 1;
const STREAM_TRAIN: u64 = 2;
const STREAM_POLICY: u64 = 3;

fn reseed(seed: u64, stream: u64, counter: u64) {
    tch::manual_seed(mix(seed, stream, counter) as i64);
}

/// Wall-clock spans of the parts of one update; waits for the device at each boundary.
struct Clock {
    device: Device,
    last: Instant,
}

impl Clock {
    fn new(device: Device) -> Clock {
        Clock { device, last: Instant::now() }
    }

    /// Seconds since the previous lap.
    fn lap(&mut self) -> f64 {
        if let Device::Cuda(i) = self.device {
            tch::Cuda::synchronize(i as i64);
        }
        let now = Instant::now();
        let dt = (now - self.last).as_secs_f64();
        self.last = now;
        dt
    }
}

fn shape_err(what: &str, expected: impl std::fmt::Debug, actual: impl std::fmt::Debug) -> AgentError {
    AgentError::Shape { what: what.to_owned(), expected: format!("{expected:?}"), actual: format!("{actual:?}") }
}

fn check(what: &str, t: &Tensor, shape: &[i64], kinds: &[Kind]) -> Result<(), AgentError> {
    if t.size() != shape {
        return Err(shape_err(what, shape, t.size()));
    }
    if !kinds.contains(&t.kind()) {
        return Err(shape_err(&format!("{what} dtype"), kinds, t.kind()));
    }
    Ok(())
}

const FLAG_KINDS: &[Kind] = &[Kind::Bool, Kind::Uint8, Kind::Float];

impl Agent {
    /// The behaviour that acts for the task (the task half of Plan2Explore).
    pub fn task_behavior(&self) -> &Behavior {
        match &self.beh {
            Behaviors::Single(b) => b,
            Behaviors::Explore(p) => &p.task,
        }
    }

    /// A fresh agent with the reference's optimiser settings (LaProp, lr 4e-5, 1000 warm-up
    /// updates).
    pub fn new(cfg: AgentConfig) -> Result<Self, AgentError> {
        Agent::with_optimizer(cfg, LaPropConfig::default())
    }

    /// A fresh agent with other optimiser settings (tests use a larger rate and no warm-up).
    pub fn with_optimizer(cfg: AgentConfig, opt_cfg: LaPropConfig) -> Result<Self, AgentError> {
        if cfg.obs.image.is_none() && cfg.obs.vector.is_none() {
            return Err(AgentError::Config("the observation space has neither an image nor a vector".into()));
        }
        if let Some((h, w, c)) = cfg.obs.image {
            let factor = 1i64 << cfg.preset.mults.len();
            if h % factor != 0 || w % factor != 0 || c < 1 {
                return Err(AgentError::Config(format!("image {h}×{w}×{c}: height and width must divide by {factor}")));
            }
        }
        if cfg.act.dim() < 1 || cfg.obs.vector.is_some_and(|d| d < 1) {
            return Err(AgentError::Config(format!("empty action or vector space: {:?}, {:?}", cfg.act, cfg.obs)));
        }
        if let Some((t, e)) = cfg.explore {
            if !(t >= 0.0 && e >= 0.0 && t + e > 0.0) {
                return Err(AgentError::Config(format!("explore weights (w_task {t}, w_expl {e}) must be ≥ 0 with a positive sum")));
            }
        }
        let _rng = rng_lock();
        reseed(cfg.seed, STREAM_INIT, 0);
        let vs = nn::VarStore::new(cfg.device);
        let root = vs.root();
        let wm = WorldModel::new(&root, &cfg.preset, &cfg.obs, &cfg.act);
        let base = BehaviorConfig::from_preset(&cfg.preset);
        let beh = match cfg.explore {
            None => Behaviors::Single(Behavior::new(&root, wm.rssm.feat_dim(), cfg.act, &cfg.preset, base)),
            Some((w_task, w_expl)) => {
                let p2e = Plan2ExploreConfig { w_task, w_expl, ..Plan2ExploreConfig::default() };
                Behaviors::Explore(Plan2Explore::new(&root, &cfg.preset, cfg.act, base, &p2e))
            }
        };
        // Built last, so the other modules' initial weights do not depend on it.
        let pae = PolicyInputAutoencoder::new(&root / "pae", wm.rssm.feat_dim(), cfg.preset.units, cfg.preset.policy_layers);
        let opt = LaProp::new(vs.trainable_variables(), opt_cfg);
        Ok(Agent { cfg, opt_cfg, vs, wm, beh, pae, opt, updates: 0, policy_calls: 0, wm_frozen: false })
    }

    /// The configuration it was built with (the seed is the checkpoint's after [`Agent::load`]).
    pub fn config(&self) -> &AgentConfig {
        &self.cfg
    }

    /// Whether variable `name` belongs to the world model ([`crate::nets::WORLD_MODEL_MODULES`]).
    fn in_world_model(name: &str) -> bool {
        name.split('.').next().is_some_and(|m| crate::nets::WORLD_MODEL_MODULES.contains(&m))
    }

    /// The world model's variables, sorted by name (they share storage with the agent's: a
    /// copy into one under `no_grad` changes the agent).
    pub(crate) fn world_model_variables(&self) -> Vec<(String, Tensor)> {
        let mut vars: Vec<(String, Tensor)> = self.vs.variables().into_iter().filter(|(name, _)| Self::in_world_model(name)).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    /// Copies the world model's weights of `other` (an agent of the same preset and spaces) into
    /// this one; the actor-critic stays this agent's own.
    pub fn copy_world_model_from(&mut self, other: &Agent) -> Result<(), AgentError> {
        let theirs = other.vs.variables();
        let mut copied = 0;
        tch::no_grad(|| -> Result<(), AgentError> {
            for (name, mut mine) in self.vs.variables() {
                if !Self::in_world_model(&name) {
                    continue;
                }
                let src = theirs.get(&name).ok_or_else(|| shape_err(&format!("world-model variable {name}"), "present in both agents", "missing"))?;
                if src.size() != mine.size() {
                    return Err(shape_err(&format!("world-model variable {name}"), mine.size(), src.size()));
                }
                mine.f_copy_(src)?;
                copied += 1;
            }
            Ok(())
        })?;
        if copied == 0 {
            return Err(AgentError::Config("no world-model variables to copy".into()));
        }
        Ok(())
    }

    /// The paper's initialisation experiment (App. "Different model initialization"): every
    /// weight becomes `(1 − alpha)·theirs + alpha·mine` (`alpha` 0: theirs exactly, 1: mine).
    pub fn mix_weights_from(&mut self, other: &Agent, alpha: f64) -> Result<(), AgentError> {
        let theirs = other.vs.variables();
        tch::no_grad(|| -> Result<(), AgentError> {
            for (name, mut mine) in self.vs.variables() {
                let src = theirs.get(&name).ok_or_else(|| shape_err(&format!("variable {name}"), "present in both agents", "missing"))?;
                if src.size() != mine.size() {
                    return Err(shape_err(&format!("variable {name}"), mine.size(), src.size()));
                }
                let mixed = src.f_mul_scalar(1.0 - alpha)?.f_add(&mine.f_mul_scalar(alpha)?)?;
                mine.f_copy_(&mixed)?;
            }
            Ok(())
        })
    }

    /// Freezes the world model: from now on updates compute its loss for the metrics (without
    /// gradients) and train the actor-critic only. Its weights never change: no gradient reaches
    /// them, and LaProp's step of a parameter whose gradient was always zero is zero.
    pub fn freeze_world_model(&mut self) {
        self.wm_frozen = true;
    }

    /// Seeds the random draws of the updates and policy calls from here on (an offline learner
    /// that starts from another agent's weights keeps its own seed).
    pub fn set_seed(&mut self, seed: u64) {
        self.cfg.seed = seed;
    }

    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    fn check_batch(&self, batch: &TrainBatch) -> Result<(i64, i64), AgentError> {
        let size = batch.is_first.size();
        if size.len() != 2 || size[1] < 2 {
            return Err(shape_err("TrainBatch.is_first", "[B, T] with T ≥ 2", size));
        }
        let (b, t) = (size[0], size[1]);
        check("TrainBatch.is_first", &batch.is_first, &[b, t], FLAG_KINDS)?;
        check("TrainBatch.is_last", &batch.is_last, &[b, t], FLAG_KINDS)?;
        check("TrainBatch.is_terminal", &batch.is_terminal, &[b, t], FLAG_KINDS)?;
        check("TrainBatch.reward", &batch.reward, &[b, t], &[Kind::Float])?;
        check("TrainBatch.prev_action", &batch.prev_action, &[b, t, self.cfg.act.dim()], &[Kind::Float])?;
        match (&batch.image, self.cfg.obs.image) {
            (Some(x), Some((h, w, c))) => check("TrainBatch.image", x, &[b, t, h, w, c], &[Kind::Uint8])?,
            (None, None) => {}
            (x, want) => return Err(shape_err("TrainBatch.image", want, x.as_ref().map(|x| x.size()))),
        }
        match (&batch.vector, self.cfg.obs.vector) {
            (Some(x), Some(d)) => check("TrainBatch.vector", x, &[b, t, d], &[Kind::Float])?,
            (None, None) => {}
            (x, want) => return Err(shape_err("TrainBatch.vector", want, x.as_ref().map(|x| x.size()))),
        }
        let all = [Some(&batch.prev_action), Some(&batch.reward), batch.image.as_ref(), batch.vector.as_ref()];
        for t in all.into_iter().flatten().chain([&batch.is_first, &batch.is_last, &batch.is_terminal]) {
            if t.device() != self.cfg.device {
                return Err(shape_err("TrainBatch device", self.cfg.device, t.device()));
            }
        }
        Ok((b, t))
    }

    /// One update on `batch` (module header). Metrics: the world model's `loss/*`, `dyn_ent`,
    /// `rep_ent`; the actor-critic's (prefixed `explore/`, `task/` under Plan2Explore);
    /// `loss/total`; `opt/*`; and the `time/*` spans in seconds.
    pub fn train(&mut self, batch: &TrainBatch) -> Result<BTreeMap<String, f64>, AgentError> {
        self.check_batch(batch)?;
        let _rng = rng_lock();
        reseed(self.cfg.seed, STREAM_TRAIN, self.updates);
        let start = Instant::now();
        let mut clock = Clock::new(self.cfg.device);
        let inputs = batch.wm_inputs();
        let (wm_loss, mut metrics, post) = if self.wm_frozen { tch::no_grad(|| self.wm.loss(&inputs)) } else { self.wm.loss(&inputs) };
        let t_wm = clock.lap();
        let replay = Replay { post: &post, reward: &batch.reward, is_last: &batch.is_last, is_terminal: &batch.is_terminal };
        let mut spans = [0.0; 2];
        // Through the unit-tested losses, their parts timed apart.
        let mut lap = |part: usize| spans[part] += clock.lap();
        let (ac_loss, ac_metrics) = match &mut self.beh {
            Behaviors::Single(beh) => beh.loss_on_device(&self.wm, &replay, None, true, &mut lap),
            Behaviors::Explore(p2e) => p2e.loss_on_device(&self.wm, &replay, &batch.prev_action, &batch.is_first, true, &mut lap),
        };
        let pae_loss = self.pae.loss(&self.wm.rssm.feat(&post)).mean(Kind::Float);
        let total = if self.wm_frozen { ac_loss } else { wm_loss + ac_loss } + &pae_loss;
        self.opt.backward(&total);
        let t_backward = clock.lap();
        let stats = self.opt.apply();
        match &mut self.beh {
            Behaviors::Single(beh) => beh.update_slow(),
            Behaviors::Explore(p2e) => p2e.update_slow(),
        }
        let t_step = clock.lap();
        let mut tensors = ac_metrics;
        tensors.push(("loss/total".to_owned(), total.detach()));
        tensors.push(("loss/policy_input".to_owned(), pae_loss.detach()));
        metrics.extend(host_metrics(tensors));
        metrics.extend(stats.metrics("opt"));
        self.updates += 1;
        metrics.insert("time/world_model".into(), t_wm);
        metrics.insert("time/imagination".into(), spans[0]);
        metrics.insert("time/actor_critic".into(), spans[1]);
        metrics.insert("time/backward_step".into(), t_backward + t_step);
        metrics.insert("time/backward".into(), t_backward);
        metrics.insert("time/optimizer".into(), t_step);
        metrics.insert("time/train".into(), start.elapsed().as_secs_f64());
        Ok(metrics)
    }

    /// Trained parameters per module: `enc`, `rssm`, `dec`, `rew`, `con`, `policy`, `value`
    /// (the task behaviour's under Plan2Explore), `pae` (the policy-input autoencoder), and with
    /// Plan2Explore `expl_ensemble`, `expl_policy`, `expl_value`; plus `total`. Slow critics are copies and not counted.
    pub fn param_counts(&self) -> BTreeMap<String, i64> {
        let mut counts = BTreeMap::new();
        for (name, t) in self.vs.variables() {
            let name = name.strip_prefix("task.").unwrap_or(&name).to_owned();
            let module = if let Some(rest) = name.strip_prefix("explore.") {
                if rest.starts_with("pol.") { "expl_policy" } else { "expl_value" }.to_owned()
            } else if name.starts_with("ens.") {
                "expl_ensemble".to_owned()
            } else if name.starts_with("pol.") {
                "policy".to_owned()
            } else if name.starts_with("val_") {
                "value".to_owned()
            } else {
                name.split('.').next().unwrap_or("").to_owned()
            };
            let n = t.numel() as i64;
            *counts.entry(module).or_insert(0) += n;
            *counts.entry("total".to_owned()).or_insert(0) += n;
        }
        counts
    }

    /// Writes a checkpoint into `dir` (atomically; see checkpoint.rs).
    pub fn save(&self, dir: &Path) -> Result<(), AgentError> {
        crate::checkpoint::save(self, dir).map_err(AgentError::from)
    }

    /// [`Agent::save`] with side files in the same atomic unit (`checkpoint::save_with`).
    pub fn save_with(&self, dir: &Path, side: &[(&str, Vec<u8>)]) -> Result<(), AgentError> {
        crate::checkpoint::save_with(self, dir, side).map_err(AgentError::from)
    }

    /// Restores a checkpoint written by [`Agent::save`] of an agent with the same preset,
    /// spaces, behaviour and optimiser settings; the seed and counters become the checkpoint's.
    pub fn load(&mut self, dir: &Path) -> Result<(), AgentError> {
        crate::checkpoint::load(self, dir).map_err(AgentError::from)
    }

    /// The slow critics and normalisers, prefixed `beh/` (checkpoint.rs).
    pub(crate) fn behavior_state(&self) -> Vec<(String, Tensor)> {
        let state = match &self.beh {
            Behaviors::Single(b) => b.state(),
            Behaviors::Explore(p) => p.state(),
        };
        state.into_iter().map(|(k, v)| (format!("beh/{k}"), v)).collect()
    }

    /// Restores what [`Agent::behavior_state`] and the optimiser's state saved.
    pub(crate) fn load_train_state(&mut self, state: &[(String, Tensor)]) -> Result<(), TrainStateError> {
        let strip = |prefix: &str| -> Vec<(String, Tensor)> {
            state.iter().filter_map(|(k, v)| k.strip_prefix(prefix).map(|k| (k.to_owned(), v.shallow_clone()))).collect()
        };
        self.opt.load_state(&strip("opt/"))?;
        let beh = strip("beh/");
        match &mut self.beh {
            Behaviors::Single(b) => b.load_state(&beh)?,
            Behaviors::Explore(p) => p.load_state(&beh)?,
        }
        Ok(())
    }
}

/// Why the optimiser or behaviour state of a checkpoint could not be restored.
#[derive(Debug, thiserror::Error)]
pub enum TrainStateError {
    /// The optimiser's slots do not fit.
    #[error(transparent)]
    Optim(#[from] OptimError),
    /// A slow critic or normaliser does not fit.
    #[error(transparent)]
    Behavior(#[from] StateError),
}

/// A fixed synthetic batch for tests and the benchmark: observations follow a per-sequence
/// phase and the actions, rewards follow the phase, one episode start at `t = 0`.
#[cfg(test)]
pub(crate) fn synthetic_batch(b: i64, t: i64, obs: &ObsSpace, act: &ActSpace, device: Device) -> TrainBatch {
    let f = (Kind::Float, device);
    let steps = Tensor::arange(t, f).view([1, t]).expand([b, t], false);
    let phase = (&steps * 0.3 + Tensor::arange(b, f).view([b, 1])).sin();
    let image = obs.image.map(|(h, w, c)| {
        let ramp = Tensor::arange(h * w * c, f).view([1, 1, h, w, c]) / (h * w * c) as f64;
        ((ramp + phase.view([b, t, 1, 1, 1]) * 0.4 + 0.4).clamp(0.0, 1.0) * 255.0).to_kind(Kind::Uint8)
    });
    let vector = obs.vector.map(|d| phase.unsqueeze(-1) * (Tensor::arange(d, f).view([1, 1, d]) + 1.0));
    let is_first = steps.eq(0.0);
    let keep = is_first.logical_not().to_kind(Kind::Float).unsqueeze(-1);
    let prev_action = match *act {
        ActSpace::Discrete(n) => {
            let index = (&steps + Tensor::arange(b, f).view([b, 1])).remainder(n as f64).to_kind(Kind::Int64);
            index.one_hot(n).to_kind(Kind::Float)
        }
        ActSpace::Continuous(n) => (phase.unsqueeze(-1) * Tensor::linspace(-1.0, 1.0, n, f).view([1, 1, n])).tanh(),
    } * keep;
    let reward = phase.gt(0.5).to_kind(Kind::Float);
    let is_last = steps.eq((t - 1) as f64);
    let is_terminal = steps.zeros_like().to_kind(Kind::Bool);
    TrainBatch { image, vector, prev_action, reward, is_first, is_last, is_terminal }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::vals;

    pub(super) fn tiny(obs: ObsSpace, act: ActSpace, explore: Option<(f64, f64)>) -> Agent {
        let cfg = AgentConfig { preset: Preset::tiny(), obs, act, device: Device::Cpu, seed: 7, explore };
        Agent::with_optimizer(cfg, LaPropConfig { lr: 1e-3, warmup: 0, ..LaPropConfig::default() }).unwrap()
    }

    /// Compiles only while an agent can move to another thread (the learner's train loop).
    #[allow(dead_code)]
    fn agent_is_send() {
        fn send<T: Send>() {}
        send::<Agent>();
        send::<PolicyState>();
    }

    pub(super) const VECTOR: ObsSpace = ObsSpace { image: None, vector: Some(5) };

    /// The sum of every variable under `prefixes` (a cheap fingerprint of their values).
    fn weight_sum(agent: &Agent, keep: impl Fn(&str) -> bool) -> f64 {
        agent.vs.variables().iter().filter(|(n, _)| keep(n)).map(|(_, t)| vals(t).iter().sum::<f64>()).sum()
    }

    #[test]
    fn a_frozen_world_model_is_copied_exactly_and_never_changes_while_the_policy_trains() {
        let act = ActSpace::Discrete(3);
        let batch = synthetic_batch(3, 8, &VECTOR, &act, Device::Cpu);
        let mut trained = tiny(VECTOR, act, None);
        for _ in 0..3 {
            trained.train(&batch).unwrap();
        }
        let mut frozen = tiny(VECTOR, act, None);
        frozen.set_seed(99);
        frozen.copy_world_model_from(&trained).unwrap();
        let wm = Agent::in_world_model;
        let pol = |n: &str| n.starts_with("pol.");
        assert_eq!(weight_sum(&frozen, wm), weight_sum(&trained, wm), "copied exactly");
        frozen.freeze_world_model();
        let policy_before = weight_sum(&frozen, pol);
        for _ in 0..3 {
            let m = frozen.train(&batch).unwrap();
            assert!(m["loss/model"].is_finite(), "the world model's loss is still reported");
        }
        assert_eq!(weight_sum(&frozen, wm), weight_sum(&trained, wm), "the frozen world model did not move");
        assert_ne!(weight_sum(&frozen, pol), policy_before, "the policy trained");
    }
    pub(super) const IMAGE_AND_VECTOR: ObsSpace = ObsSpace { image: Some((16, 16, 3)), vector: Some(4) };

    #[test]
    fn train_runs_with_vector_obs_and_discrete_actions_and_with_images_and_continuous_actions() {
        // Expected: every loss term of world_model.rs and behavior/mod.rs plus the timings present
        // and finite; each timed part positive and inside the whole call.
        for (obs, act) in [(VECTOR, ActSpace::Discrete(3)), (IMAGE_AND_VECTOR, ActSpace::Continuous(2))] {
            let mut agent = tiny(obs, act, None);
            let batch = synthetic_batch(3, 8, &obs, &act, Device::Cpu);
            let m = agent.train(&batch).unwrap();
            assert_eq!(agent.updates(), 1);
            let mut keys = vec!["loss/rew", "loss/con", "loss/dyn", "loss/rep", "loss/model", "loss/policy"];
            keys.extend(["loss/value", "loss/repval", "loss/total", "opt/grad_norm", "ret/extr", "ent"]);
            keys.extend(["time/world_model", "time/imagination", "time/actor_critic", "time/backward_step"]);
            keys.extend(if obs.image.is_some() { ["loss/image", "loss/vector"] } else { ["loss/vector", "loss/vector"] });
            for key in keys {
                assert!(m.get(key).is_some_and(|v| v.is_finite()), "{obs:?} {act:?}: {key} in {m:?}");
            }
            for key in ["time/world_model", "time/imagination", "time/actor_critic", "time/backward_step"] {
                assert!(m[key] > 0.0 && m[key] <= m["time/train"], "{key}: {m:?}");
            }
            // A batch of the wrong width is refused with both shapes named.
            let mut bad = synthetic_batch(3, 8, &obs, &act, Device::Cpu);
            bad.prev_action = Tensor::zeros([3, 8, act.dim() + 1], (Kind::Float, Device::Cpu));
            let err = agent.train(&bad).unwrap_err().to_string();
            assert!(err.contains("prev_action") && err.contains(&format!("{}", act.dim() + 1)), "{err}");
        }
    }

    #[test]
    fn plan2explore_trains_both_behaviours_and_acts_with_either() {
        // Expected: the ensemble loss and both behaviours' losses under their prefixes (expl.rs),
        // the exploration modules counted apart, and either policy answering [K, 1].
        let (obs, act) = (VECTOR, ActSpace::Discrete(3));
        let mut agent = tiny(obs, act, Some((0.0, 1.0)));
        let m = agent.train(&synthetic_batch(2, 6, &obs, &act, Device::Cpu)).unwrap();
        for key in ["loss/ensemble", "explore/loss/policy", "explore/ret/expl", "task/loss/repval", "task/ret/extr"] {
            assert!(m.get(key).is_some_and(|v| v.is_finite()), "{key} in {m:?}");
        }
        let counts = agent.param_counts();
        for key in ["expl_ensemble", "expl_policy", "expl_value", "policy", "value", "enc", "rssm"] {
            assert!(counts.get(key).is_some_and(|&n| n > 0), "{key} in {counts:?}");
        }
        let mut state = agent.initial_state(2);
        let v = Tensor::zeros([2, 5], (Kind::Float, Device::Cpu));
        for mode in [PolicyMode::Explore, PolicyMode::Eval] {
            let a = agent.policy(None, Some(&v), &[true, true], &mut state, mode).unwrap();
            assert_eq!(a.size(), vec![2, 1]);
        }
    }

    #[test]
    fn the_world_model_loss_falls_over_30_updates_on_a_fixed_batch() {
        // lr 1e-3 without warm-up (the reference's 4e-5 with 1000 warm-up updates would not move
        // in 30). Seen: loss/model 14.1 averaged over the first three updates, 6.6 over the last three.
        let (obs, act) = (VECTOR, ActSpace::Discrete(3));
        let mut agent = tiny(obs, act, None);
        let batch = synthetic_batch(4, 16, &obs, &act, Device::Cpu);
        let losses: Vec<f64> = (0..30).map(|_| agent.train(&batch).unwrap()["loss/model"]).collect();
        let first = losses[..3].iter().sum::<f64>() / 3.0;
        let last = losses[27..].iter().sum::<f64>() / 3.0;
        assert!(last < 0.8 * first, "loss/model went from {first} to {last}: {losses:?}");
    }
}
