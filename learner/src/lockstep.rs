//! One lease served in lockstep, as the reference's batched envs: each slot's latest step waits
//! until every running slot has one, then one policy call answers them all.
//!
//! The lockstep knows nothing of the policy: [`Lockstep::ready`] hands out the waiting steps in
//! the lease's slot order and [`Lockstep::answer`] publishes the caller's actions. The agent's
//! latent state per slot lives here ([`Lockstep::state`]), so each row keeps its own. An
//! evaluation's lockstep also keeps the last [`WINDOW_STEPS`] steps of each episode (a FIFO,
//! paper App. A.7) with the action that led to each, for the world-model metrics.
use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

use proto::control::{ActionSpec, LeaseAmount, ObsSpec};
use proto::transport::Transport;
use tch::{Kind, Tensor};

use crate::agent::{Agent, PolicyMode, PolicyState};
use crate::leasing::{Held, LeaseClient, LeaseError, LeasedStep};
use crate::run::LearnerMetrics;

/// Steps of an evaluation episode kept for the world-model metrics (paper App. A.7: up to 500).
pub const WINDOW_STEPS: usize = 500;

/// One stored step of an evaluation episode.
#[derive(Debug, Clone)]
pub struct WindowStep {
    pub obs: Vec<u8>,
    /// The env action that led to this step (empty at `is_first`).
    pub action: Vec<f32>,
    pub reward: f32,
    pub is_first: bool,
    pub is_terminal: bool,
}

/// A finished episode: its score and length, and (evaluations) its last ≤ 500 steps.
#[derive(Debug, Clone)]
pub struct Finished {
    pub ret: f64,
    pub len: u64,
    /// Whether any step succeeded, for envs that define success (the paper's success rate).
    pub success: Option<bool>,
    pub window: Vec<WindowStep>,
}

pub struct Lockstep {
    pub held: Held,
    /// The agent's latent state per slot (rows in the lease's slot order); `None` for policies
    /// without one.
    pub state: Option<PolicyState>,
    pub mode: PolicyMode,
    pending: BTreeMap<u32, LeasedStep>,
    /// Per slot: return and length of the running episode.
    running: BTreeMap<u32, (f64, u64)>,
    /// Per slot: whether a step of the running episode succeeded (`None`: no success defined).
    succeeded: BTreeMap<u32, Option<bool>>,
    /// Per slot: the episode's last steps, when windows are kept.
    windows: Option<BTreeMap<u32, VecDeque<WindowStep>>>,
    /// Most steps a window keeps ([`WINDOW_STEPS`] unless [`Lockstep::with_window_cap`]).
    window_cap: usize,
    /// Per slot: the action answered last (the `action` of its next step).
    last_action: BTreeMap<u32, Vec<f32>>,
    pub finished: Vec<Finished>,
    /// Episodes per slot after which the actor stops the slot (`Episodes(n)` leases).
    per_slot: Option<u64>,
    done: BTreeMap<u32, u64>,
    /// When the waiting steps were last answered or held.
    answered: Instant,
    /// When the lease was taken.
    pub started: Instant,
    /// Steps received under this lease.
    pub received: u64,
}

impl Lockstep {
    /// A lockstep over `held`; `state` is the agent's for its slots (see [`Lockstep::for_agent`]).
    pub fn new(held: Held, state: Option<PolicyState>, mode: PolicyMode, keep_windows: bool) -> Self {
        let per_slot = match held.amount {
            LeaseAmount::Episodes(n) => Some(n),
            LeaseAmount::Steps(_) => None,
        };
        Self {
            held,
            state,
            mode,
            pending: BTreeMap::new(),
            running: BTreeMap::new(),
            succeeded: BTreeMap::new(),
            windows: keep_windows.then(BTreeMap::new),
            window_cap: WINDOW_STEPS,
            last_action: BTreeMap::new(),
            finished: Vec::new(),
            per_slot,
            done: BTreeMap::new(),
            answered: Instant::now(),
            started: Instant::now(),
            received: 0,
        }
    }

    /// A lockstep whose slots the agent drives in `mode`.
    pub fn for_agent(agent: &Agent, held: Held, mode: PolicyMode, keep_windows: bool) -> Self {
        let state = agent.initial_state(held.grant.slots.len());
        Self::new(held, Some(state), mode, keep_windows)
    }

    /// Keeps up to `cap` last steps per episode instead of [`WINDOW_STEPS`] (`usize::MAX`: all).
    pub fn with_window_cap(mut self, cap: usize) -> Self {
        self.window_cap = cap.max(1);
        self
    }

    pub fn lease_id(&self) -> u64 {
        self.held.grant.lease_id
    }

    /// Whether a slot still runs episodes.
    fn active(&self, slot: u32) -> bool {
        self.per_slot.is_none_or(|n| self.done.get(&slot).copied().unwrap_or(0) < n)
    }

    /// Every slot ran its episodes (`Episodes(n)` leases).
    pub fn all_done(&self) -> bool {
        self.held.grant.slots.iter().all(|&s| !self.active(s))
    }

    /// Takes one step of this lease; returns the episode it finished, if any.
    pub fn take(&mut self, step: LeasedStep) -> Option<&Finished> {
        self.received += 1;
        let r = self.running.entry(step.slot).or_insert((0.0, 0));
        if step.is_first {
            *r = (0.0, 0);
        } else {
            r.0 += step.reward as f64;
            r.1 += 1;
        }
        let (ret, len) = *r;
        let won = self.succeeded.entry(step.slot).or_insert(None);
        if step.is_first {
            *won = None;
        }
        if let Some(s) = step.success {
            *won = Some(won.unwrap_or(false) || s);
        }
        let success = *won;
        if let Some(windows) = self.windows.as_mut() {
            let w = windows.entry(step.slot).or_default();
            if step.is_first {
                w.clear();
            }
            if w.len() >= self.window_cap {
                w.pop_front();
            }
            let action = if step.is_first { Vec::new() } else { self.last_action.get(&step.slot).cloned().unwrap_or_default() };
            w.push_back(WindowStep { obs: step.obs.clone(), action, reward: step.reward, is_first: step.is_first, is_terminal: step.is_terminal });
        }
        if step.is_last {
            let window = self.windows.as_mut().and_then(|w| w.remove(&step.slot)).map(Vec::from).unwrap_or_default();
            self.finished.push(Finished { ret, len, success, window });
            *self.done.entry(step.slot).or_default() += 1;
            return self.finished.last();
        }
        self.pending.insert(step.slot, step);
        None
    }

    /// The waiting steps, one row per slot of the lease in slot order, once every running slot
    /// has one (a slot that finished its episodes gets a stand-in row whose action is not sent).
    pub fn ready(&self) -> Option<Vec<&LeasedStep>> {
        let slots = &self.held.grant.slots;
        if self.pending.is_empty() || slots.iter().any(|s| self.active(*s) && !self.pending.contains_key(s)) {
            return None;
        }
        let any = self.pending.values().next().expect("not empty");
        Some(slots.iter().map(|s| self.pending.get(s).unwrap_or(any)).collect())
    }

    /// Publishes `actions` (rows as [`Lockstep::ready`] gave them) for the waiting steps.
    pub fn answer(&mut self, client: &mut LeaseClient, transport: &Transport, actions: &[Vec<f32>]) -> Result<(), LeaseError> {
        let slots = self.held.grant.slots.clone();
        for (slot, a) in slots.iter().zip(actions) {
            if let Some(s) = self.pending.get(slot) {
                client.act(transport, s, &self.held.grant.action, a)?;
                self.last_action.insert(*slot, a.clone());
            }
        }
        client.flush(transport);
        self.pending.clear();
        self.answered = Instant::now();
        Ok(())
    }

    /// All slots wait: one batched call of the agent, actions published. Returns whether it acted.
    pub fn act_with(&mut self, agent: &mut Agent, client: &mut LeaseClient, transport: &Transport, metrics: &LearnerMetrics) -> anyhow::Result<bool> {
        let Some(steps) = self.ready() else { return Ok(false) };
        let (image, vector) = obs_tensor(&steps, &self.held.grant.obs);
        let is_first: Vec<bool> = steps.iter().map(|s| s.is_first).collect();
        let t = Instant::now();
        let state = self.state.as_mut().expect("an agent's lockstep has its state");
        let actions = agent.policy(image.as_ref(), vector.as_ref(), &is_first, state, self.mode)?;
        metrics.policy_seconds.observe(t.elapsed().as_secs_f64());
        let actions = env_actions(&actions, &self.held.grant.action)?;
        self.answer(client, transport, &actions)?;
        Ok(true)
    }

    /// Holds the waiting steps if nothing answered them for `every`: the actor restarts its
    /// action timeout instead of giving the lease back while this learner evaluates or trains
    /// to catch up with its train ratio.
    pub fn hold(&mut self, client: &mut LeaseClient, transport: &Transport, every: Duration) -> Result<(), LeaseError> {
        if self.pending.is_empty() || self.answered.elapsed() < every {
            return Ok(());
        }
        for step in self.pending.values() {
            client.hold(transport, step, &self.held.grant.action)?;
        }
        client.flush(transport);
        self.answered = Instant::now();
        tracing::debug!(slots = self.pending.len(), "held the waiting steps");
        Ok(())
    }
}

/// The observations of `steps` as one policy input: `[K,H,W,C]` u8 or `[K,D]` f32.
pub fn obs_tensor(steps: &[&LeasedStep], obs: &ObsSpec) -> (Option<Tensor>, Option<Tensor>) {
    let bytes: Vec<u8> = steps.iter().flat_map(|s| s.obs.iter().copied()).collect();
    let k = steps.len() as i64;
    match *obs {
        ObsSpec::Image { height, width, channels } => {
            (Some(Tensor::from_data_size(&bytes, &[k, height as i64, width as i64, channels as i64], Kind::Uint8)), None)
        }
        ObsSpec::Vector { dim } => (None, Some(Tensor::from_data_size(&bytes, &[k, dim as i64], Kind::Float))),
    }
}

/// The agent's actions (`[K, A']`, continuous in [-1, 1]) as env actions.
pub fn env_actions(actions: &Tensor, spec: &ActionSpec) -> anyhow::Result<Vec<Vec<f32>>> {
    let rows: Vec<Vec<f32>> = Vec::<Vec<f32>>::try_from(actions.to_kind(Kind::Float).to_device(tch::Device::Cpu))
        .map_err(|e| anyhow::anyhow!("the policy's actions {:?} are not a [K, A] float tensor: {e}", actions.size()))?;
    Ok(match *spec {
        ActionSpec::Discrete { .. } => rows,
        ActionSpec::Continuous { low, high, .. } => {
            rows.into_iter().map(|r| r.into_iter().map(|a| low + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (high - low)).collect()).collect()
        }
    })
}
