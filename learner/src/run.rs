//! `learner run --regime active`: the Active agent training online through the real processes.
//!
//! One thread, one loop. Each turn:
//! 1. read the steps of the leased slots (train lease: `learner.slots` slots of one actor, steps
//!    stored into `learner.dataset`; eval lease while an evaluation runs: `learner.eval_slots`
//!    slots in `eval` mode, never stored);
//! 2. once every slot of a lease has a step that waits for an action (lockstep, as the reference's
//!    batched envs), run one policy call for all of them and publish the actions;
//! 3. train while the train ratio allows it: the learner counts the env steps it received and asks
//!    for a batch in `record` mode (recording = the learner's name) whenever
//!    `updates < 1 + (env_steps − min_steps) · train_ratio / (B·T)` (the buffer-server's limiter
//!    uses the same rule on the steps it has stored, so a batch may have to wait for a chunk).
//!    Training runs in bursts of at most a second between acting rounds, and acting pauses while
//!    the updates lag the ratio by more than two chunks' worth, so the ratio holds however slow
//!    an update is (the envs wait for the learner, as in the reference);
//! 4. every `learner.eval_every_env_steps` env steps start an evaluation of the task policy
//!    (`learner.eval_episodes` episodes), scored into `metrics.jsonl` (with its duration,
//!    `eval_seconds`); training and the train slots pause until it is done; every
//!    `learner.checkpoint_every_updates` updates write a checkpoint.
//!
//! Train steps left waiting (while evaluating, while training catches up with the ratio) are
//! *held* four times per `actor.action_timeout_ms` (at most every 10 s), so that the actor keeps
//! the lease instead of taking the pause for a stuck learner.
//!
//! Env steps are agent steps received under the train lease (resets included), the x-axis of the
//! paper's curves. The run folder of learner `<id>` is `<run_dir>/<id>/`: `metrics.jsonl`,
//! `checkpoint/` (agent) and `state.json` (counters). A learner started on a folder with a
//! checkpoint resumes from it. If the train lease ends (the actor restarted, or went silent) the
//! learner leases again and goes on with fresh episodes. Ctrl-C (SIGINT/SIGTERM) writes a last
//! checkpoint, gives the leases back and prints a JSON summary.
//!
//! Known limit: batches recorded after the last checkpoint of a learner that crashed were trained
//! on and then lost with the crash; the resumed learner trains on new batches, so its recording
//! holds batches this agent's weights no longer reflect.
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use prometheus::{Histogram, HistogramOpts, IntCounter, IntGauge, Registry};
use proto::config::Config;
use proto::control::{ActionSpec, BatchMode, LeaseAmount, LeaseMode, ObsSpec};
use proto::names::services;
use proto::telemetry::metric_name;
use proto::transport::Transport;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::agent::{Agent, AgentConfig, PolicyMode, PolicyState};
use crate::batch::BatchClient;
use crate::leasing::{Held, LeaseClient, LeasedStep};
use crate::nets::{ActSpace, ObsSpace};
use crate::preset::Preset;

/// How long the learner waits for free slots when it (re)leases.
const LEASE_WAIT: Duration = Duration::from_secs(120);

/// The learner's Prometheus metrics (`learner_<name>_<unit>[_total]`).
pub struct LearnerMetrics {
    pub registry: Registry,
    pub env_steps: IntCounter,
    pub updates: IntCounter,
    pub episodes: IntCounter,
    pub eval_return: prometheus::Gauge,
    pub leased_slots: IntGauge,
    pub train_seconds: Histogram,
    pub fetch_seconds: Histogram,
    pub policy_seconds: Histogram,
}

impl LearnerMetrics {
    pub fn new() -> Self {
        let registry = Registry::new();
        let counter = |name: &str, unit: &str, help: &str| {
            let c = IntCounter::new(metric_name("learner", name, unit, true), help).expect("valid metric");
            registry.register(Box::new(c.clone())).expect("unique metric");
            c
        };
        let histogram = |name: &str, help: &str| {
            let h = Histogram::with_opts(
                HistogramOpts::new(metric_name("learner", name, "seconds", false), help)
                    .buckets(prometheus::exponential_buckets(1e-4, 2.0, 18).expect("valid buckets")),
            )
            .expect("valid metric");
            registry.register(Box::new(h.clone())).expect("unique metric");
            h
        };
        let eval_return = prometheus::Gauge::new(metric_name("learner", "eval_return", "", false), "Mean return of the last evaluation.").expect("valid metric");
        registry.register(Box::new(eval_return.clone())).expect("unique metric");
        let leased_slots = IntGauge::new(metric_name("learner", "leased", "slots", false), "Actor slots leased now.").expect("valid metric");
        registry.register(Box::new(leased_slots.clone())).expect("unique metric");
        Self {
            env_steps: counter("env", "steps", "Env steps received under the train lease."),
            updates: counter("update", "", "Train steps (updates) done."),
            episodes: counter("train_episode", "episodes", "Training episodes finished."),
            eval_return,
            leased_slots,
            train_seconds: histogram("update", "Time of one update."),
            fetch_seconds: histogram("batch_fetch", "Time to fetch one batch into tensors."),
            policy_seconds: histogram("policy", "Time of one batched policy call."),
            registry,
        }
    }
}

impl Default for LearnerMetrics {
    fn default() -> Self {
        Self::new()
    }
}

/// Counters that a resumed learner continues from.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct RunState {
    env_steps: u64,
    episodes: u64,
    next_eval: u64,
    /// Running hash of the batches received up to the checkpoint.
    #[serde(default)]
    batch_hash: u64,
}

/// What `learner run` prints when it stops.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub learner: String,
    pub regime: String,
    pub env: String,
    pub env_steps: u64,
    pub updates: u64,
    pub train_episodes: u64,
    /// (env steps, mean return) of every evaluation of this run.
    pub evals: Vec<(u64, f64)>,
    /// Mean return of the evaluation at `--max-env-steps`, if it ran.
    pub final_eval: Option<f64>,
    pub train_return_mean_last_20: f64,
    pub running_hash: String,
    pub resumed: bool,
    pub seconds: f64,
}

/// Maps the env's specs onto the agent's spaces.
pub fn spaces(obs: &ObsSpec, action: &ActionSpec) -> (ObsSpace, ActSpace) {
    let obs = match *obs {
        ObsSpec::Image { height, width, channels } => ObsSpace { image: Some((height as i64, width as i64, channels as i64)), vector: None },
        ObsSpec::Vector { dim } => ObsSpace { image: None, vector: Some(dim as i64) },
    };
    let act = match *action {
        ActionSpec::Discrete { n } => ActSpace::Discrete(n as i64),
        ActionSpec::Continuous { dim, .. } => ActSpace::Continuous(dim as i64),
    };
    (obs, act)
}

/// The observations of `steps` as one policy input: `[K,H,W,C]` u8 or `[K,D]` f32.
fn obs_tensor(steps: &[&LeasedStep], obs: &ObsSpec) -> (Option<Tensor>, Option<Tensor>) {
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
fn env_actions(actions: &Tensor, spec: &ActionSpec) -> Vec<Vec<f32>> {
    let rows: Vec<Vec<f32>> = Vec::<Vec<f32>>::try_from(actions.to_kind(Kind::Float).to_device(tch::Device::Cpu)).unwrap_or_default();
    match *spec {
        ActionSpec::Discrete { .. } => rows,
        ActionSpec::Continuous { low, high, .. } => rows
            .into_iter()
            .map(|r| r.into_iter().map(|a| low + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (high - low)).collect())
            .collect(),
    }
}

/// One lease served in lockstep: the slots' latest steps that wait for actions.
struct Lockstep {
    held: Held,
    state: PolicyState,
    pending: BTreeMap<u32, LeasedStep>,
    mode: PolicyMode,
    /// Per slot: return and length of the running episode.
    running: BTreeMap<u32, (f64, u64)>,
    /// Finished episodes: (return, length).
    finished: Vec<(f64, u64)>,
    /// Episodes per slot after which the actor stops the slot (eval leases).
    per_slot: Option<u64>,
    done: BTreeMap<u32, u64>,
    /// When the waiting steps were last answered or held.
    answered: Instant,
    /// When the lease was taken.
    started: Instant,
}

impl Lockstep {
    fn new(agent: &Agent, held: Held, mode: PolicyMode) -> Self {
        let state = agent.initial_state(held.grant.slots.len());
        let per_slot = match held.amount {
            LeaseAmount::Episodes(n) => Some(n),
            LeaseAmount::Steps(_) => None,
        };
        Self { held, state, pending: BTreeMap::new(), mode, running: BTreeMap::new(), finished: Vec::new(), per_slot, done: BTreeMap::new(), answered: Instant::now(), started: Instant::now() }
    }

    /// Holds the steps waiting for an action if nothing answered them for `every`: the actor
    /// restarts its action timeout instead of giving the lease back while this learner
    /// evaluates or trains to catch up with its train ratio.
    fn hold(&mut self, client: &mut LeaseClient, transport: &Transport, every: Duration) -> anyhow::Result<()> {
        if self.pending.is_empty() || self.answered.elapsed() < every {
            return Ok(());
        }
        for step in self.pending.values() {
            client.hold(transport, step, &self.held.grant.action)?;
        }
        client.flush(transport);
        self.answered = Instant::now();
        tracing::debug!(slots = self.pending.len(), "held the waiting train steps");
        Ok(())
    }

    /// Whether a slot still runs episodes.
    fn active(&self, slot: u32) -> bool {
        self.per_slot.is_none_or(|n| self.done.get(&slot).copied().unwrap_or(0) < n)
    }

    fn all_done(&self) -> bool {
        self.held.grant.slots.iter().all(|&s| !self.active(s))
    }

    /// Takes one step of this lease; returns the finished episode, if any.
    fn take(&mut self, step: LeasedStep) -> Option<(f64, u64)> {
        let r = self.running.entry(step.slot).or_insert((0.0, 0));
        if step.is_first {
            *r = (0.0, 0);
        } else {
            r.0 += step.reward as f64;
            r.1 += 1;
        }
        if step.is_last {
            let done = *r;
            self.finished.push(done);
            *self.done.entry(step.slot).or_default() += 1;
            return Some(done);
        }
        self.pending.insert(step.slot, step);
        None
    }

    /// All slots wait for an action: one batched policy call, actions published.
    fn act(&mut self, agent: &mut Agent, client: &mut LeaseClient, transport: &Transport, metrics: &LearnerMetrics) -> anyhow::Result<bool> {
        let slots = &self.held.grant.slots;
        if self.pending.is_empty() || slots.iter().any(|s| self.active(*s) && !self.pending.contains_key(s)) {
            return Ok(false);
        }
        // Rows in the lease's slot order, so each row keeps its latent state; a slot that finished
        // its episodes gets a stand-in row whose action is not sent.
        let any = self.pending.values().next().expect("not empty");
        let steps: Vec<&LeasedStep> = slots.iter().map(|s| self.pending.get(s).unwrap_or(any)).collect();
        let (image, vector) = obs_tensor(&steps, &self.held.grant.obs);
        let is_first: Vec<bool> = steps.iter().map(|s| s.is_first).collect();
        let t = Instant::now();
        let actions = agent.policy(image.as_ref(), vector.as_ref(), &is_first, &mut self.state, self.mode)?;
        metrics.policy_seconds.observe(t.elapsed().as_secs_f64());
        let actions = env_actions(&actions, &self.held.grant.action);
        tracing::trace!(mode = ?self.mode, slots = ?self.held.grant.slots, ?is_first, ?actions, obs0 = ?steps.iter().map(|s| s.obs.len()).collect::<Vec<_>>(), "acted");
        for ((slot, s), a) in slots.iter().zip(&steps).zip(&actions) {
            if self.pending.contains_key(slot) {
                client.act(transport, s, &self.held.grant.action, a)?;
            }
        }
        client.flush(transport);
        self.pending.clear();
        self.answered = Instant::now();
        Ok(true)
    }
}

fn append_jsonl(path: &PathBuf, value: &serde_json::Value) -> anyhow::Result<()> {
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("cannot append to {}", path.display()))?;
    writeln!(f, "{value}")?;
    Ok(())
}

/// Runs the Active learner `id` until SIGINT/SIGTERM (or `max_env_steps`, if given).
pub fn run_active(config: &Config, id: &str, max_env_steps: Option<u64>, metrics: &LearnerMetrics) -> anyhow::Result<RunSummary> {
    let started = Instant::now();
    let ns = config.experiment.namespace();
    let transport = Transport::open(&ns, &services::learner_process(id))?;
    let device = crate::parse_device(&config.learner.device)?;
    let preset = Preset::by_name(&config.learner.preset).map_err(|e| anyhow::anyhow!(e))?;
    let dir = config.experiment.run_dir.join(id);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create the learner folder {}", dir.display()))?;
    let metrics_path = dir.join("metrics.jsonl");
    let checkpoint = dir.join("checkpoint");
    let state_path = dir.join("state.json");

    let mut leases = LeaseClient::new(&transport, id)?;
    leases.set_regime("active");
    let _heartbeats = crate::leasing::HeartbeatThread::spawn(&ns, id);
    let dataset = config.learner.dataset.clone();
    let train_mode = LeaseMode::Train { dataset: dataset.clone() };
    let seed = config.experiment.seed;
    let held = leases.lease(&transport, config.learner.slots, train_mode.clone(), LeaseAmount::Steps(u64::MAX), seed, LEASE_WAIT)?;
    metrics.leased_slots.set(held.grant.slots.len() as i64);
    let (obs_spec, action_spec, env) = (held.grant.obs.clone(), held.grant.action.clone(), held.grant.env.clone());
    let (obs_space, act_space) = spaces(&obs_spec, &action_spec);
    let opt = crate::optim::LaPropConfig { lr: config.learner.lr, warmup: config.learner.warmup_updates as i64, ..Default::default() };
    let explore = (config.learner.behavior == "plan2explore").then(|| (1.0 - config.learner.w_expl, config.learner.w_expl));
    let mut agent = Agent::with_optimizer(AgentConfig { preset, obs: obs_space, act: act_space, device, seed, explore }, opt)?;
    let mut state = RunState { next_eval: config.learner.eval_every_env_steps, ..RunState::default() };
    let resumed = checkpoint.join("meta.json").exists();
    if resumed {
        agent.load(&checkpoint).with_context(|| format!("cannot resume from {}", checkpoint.display()))?;
        state = serde_json::from_str(&std::fs::read_to_string(&state_path).with_context(|| format!("checkpoint without {}", state_path.display()))?)
            .with_context(|| format!("{} is not a learner state file", state_path.display()))?;
        tracing::info!(updates = agent.updates(), env_steps = state.env_steps, "resumed from the checkpoint");
    }
    tracing::info!(learner = id, env = %env, slots = ?held.grant.slots, params = ?agent.param_counts(), "Active learner running");
    let mut batches = BatchClient::open(&transport, id)?;
    if resumed {
        batches.resume_hash(state.batch_hash);
    }
    let mut train = Lockstep::new(&agent, held, PolicyMode::Explore);
    let mut eval: Option<Lockstep> = None;
    let (b, t) = (config.buffer.batch_size, config.buffer.batch_length);
    let batch_steps = (b as u64 * t as u64) as f64;
    let allowed = |env_steps: u64| -> u64 {
        let min = config.buffer.min_steps;
        if env_steps < min {
            0
        } else {
            1 + ((env_steps - min) as f64 * config.buffer.train_ratio / batch_steps).floor() as u64
        }
    };
    // Waiting train steps are held four times per `actor.action_timeout_ms` (at most every 10 s).
    let hold_every = Duration::from_millis((config.actor.action_timeout_ms / 4).clamp(1, 10_000));
    let lag_updates = 2 * (config.buffer.chunk_steps as f64 * config.buffer.train_ratio / batch_steps).ceil() as u64 + 2;
    let mut evals = Vec::new();
    let mut train_returns: Vec<f64> = Vec::new();
    let mut sums: BTreeMap<String, (f64, u64)> = BTreeMap::new();
    let mut steps = Vec::new();
    let save = |agent: &Agent, state: &mut RunState, hash: u64| -> anyhow::Result<()> {
        state.batch_hash = hash;
        agent.save(&checkpoint)?;
        let tmp = state_path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_vec(state)?)?;
        std::fs::rename(&tmp, &state_path)?;
        Ok(())
    };

    let mut ended_leases: Vec<Held> = Vec::new();
    // At `max_env_steps` the learner stops acting and training and runs a last evaluation.
    let mut finishing = false;
    let mut next_fetch = Instant::now();
    let mut final_eval: Option<f64> = None;
    while !transport.termination_requested() {
        let mut busy = false;
        if !finishing && max_env_steps.is_some_and(|m| state.env_steps >= m) {
            finishing = true;
            tracing::info!(env_steps = state.env_steps, "reached --max-env-steps: a last evaluation, then stop");
            if eval.is_none() {
                state.next_eval = state.env_steps;
            }
        }
        if finishing && eval.is_none() && state.next_eval > state.env_steps {
            break;
        }
        steps.clear();
        leases.poll_steps(&transport, &mut steps)?;
        for step in steps.drain(..) {
            busy = true;
            if step.lease_id == train.held.grant.lease_id {
                state.env_steps += 1;
                metrics.env_steps.inc();
                if let Some((ret, len)) = train.take(step) {
                    state.episodes += 1;
                    metrics.episodes.inc();
                    train_returns.push(ret);
                    append_jsonl(&metrics_path, &serde_json::json!({"kind": "episode", "env_steps": state.env_steps, "updates": agent.updates(), "return": ret, "length": len}))?;
                }
            } else if let Some(e) = eval.as_mut().filter(|e| e.held.grant.lease_id == step.lease_id) {
                e.take(step);
            }
        }
        // An evaluation pauses training and the train slots until its episodes are done, as the
        // reference's evaluation does: every episode is scored with the policy of the env step
        // the evaluation started at, and it finishes in seconds instead of trickling along one
        // step per train burst.
        let evaluating = eval.is_some();
        // Acting waits while training is behind the train ratio by more than the server's
        // storage lag (it counts steps a chunk at a time), as the reference's ratio limiter
        // makes the envs wait for the learner.
        if !finishing && !evaluating && allowed(state.env_steps) <= agent.updates() + lag_updates {
            busy |= train.act(&mut agent, &mut leases, &transport, metrics)?;
        }
        train.hold(&mut leases, &transport, hold_every)?;
        if let Some(e) = eval.as_mut() {
            busy |= e.act(&mut agent, &mut leases, &transport, metrics)?;
            if e.all_done() {
                let rets: Vec<f64> = e.finished.iter().map(|f| f.0).collect();
                let lens: Vec<f64> = e.finished.iter().map(|f| f.1 as f64).collect();
                let (mean, std) = crate::episodes::mean_std(&rets);
                metrics.eval_return.set(mean);
                evals.push((state.env_steps, mean));
                if finishing {
                    final_eval = Some(mean);
                }
                tracing::info!(env_steps = state.env_steps, updates = agent.updates(), return_mean = mean, "evaluation");
                append_jsonl(
                    &metrics_path,
                    &serde_json::json!({"kind": "eval", "env_steps": state.env_steps, "updates": agent.updates(), "episodes": rets.len(),
                        "return_mean": mean, "return_std": std, "length_mean": crate::episodes::mean_std(&lens).0, "seconds": started.elapsed().as_secs_f64(),
                        "eval_seconds": e.started.elapsed().as_secs_f64()}),
                )?;
                leases.forget(e.held.grant.lease_id);
                eval = None;
            }
        }
        // Leases the server ended (their last steps were read above): the train lease is taken
        // again, an unfinished evaluation is dropped.
        match leases.keep_alive(&transport) {
            Ok(ended) => ended_leases.extend(ended),
            // The server may be restarting (or, at a Ctrl-C of the whole process group, stopping).
            Err(e) => tracing::warn!(error = %e, "a heartbeat failed"),
        }
        for ended in std::mem::take(&mut ended_leases) {
            if ended.grant.lease_id == train.held.grant.lease_id {
                tracing::warn!(actor = %ended.grant.actor, "the train lease ended (actor restarted?); leasing again");
                let held = leases.lease(&transport, config.learner.slots, train_mode.clone(), LeaseAmount::Steps(u64::MAX), seed ^ state.env_steps, LEASE_WAIT)?;
                anyhow::ensure!(held.grant.obs == obs_spec && held.grant.action == action_spec, "the new lease's env {} differs from the run's {env}", held.grant.env);
                train = Lockstep::new(&agent, held, PolicyMode::Explore);
            } else if eval.as_ref().is_some_and(|e| e.held.grant.lease_id == ended.grant.lease_id && !e.all_done()) {
                tracing::warn!("the eval lease ended before its episodes finished; the evaluation is dropped");
                eval = None;
            }
        }
        // Evaluation due: lease eval slots (skipped with a warning if none are free).
        if eval.is_none() && state.env_steps >= state.next_eval {
            state.next_eval = state.env_steps + config.learner.eval_every_env_steps;
            let per_slot = config.learner.eval_episodes.div_ceil(config.learner.eval_slots) as u64;
            match leases.lease(&transport, config.learner.eval_slots, LeaseMode::Eval, LeaseAmount::Episodes(per_slot), seed ^ 0xE7A1 ^ state.env_steps, Duration::from_secs(2)) {
                Ok(held) => eval = Some(Lockstep::new(&agent, held, PolicyMode::Eval)),
                Err(e) => {
                    tracing::warn!(error = %e, "no slots for an evaluation (give the actor learner.slots + learner.eval_slots slots); skipped");
                    if finishing {
                        break;
                    }
                }
            }
        }
        // Train while the ratio allows (after a refusal, ask again in a while: the server stores
        // steps a chunk at a time).
        // Bursts end after a second, so the leased slots (and an evaluation) are served between.
        let burst = Instant::now();
        while !finishing
            && eval.is_none()
            && agent.updates() < allowed(state.env_steps)
            && Instant::now() >= next_fetch
            && burst.elapsed() < Duration::from_secs(1)
            && !transport.termination_requested()
        {
            let tf = Instant::now();
            let fetched = batches.fetch(&transport, &dataset, "full", BatchMode::Record { recording: id.to_owned() }, (b, t), 0, &obs_spec, &action_spec, device)?;
            let Some(fetched) = fetched else {
                next_fetch = Instant::now() + Duration::from_millis(20);
                break;
            };
            metrics.fetch_seconds.observe(tf.elapsed().as_secs_f64());
            let tt = Instant::now();
            let m = agent.train(&fetched.batch)?;
            metrics.train_seconds.observe(tt.elapsed().as_secs_f64());
            tracing::debug!(update = agent.updates(), fetch_s = tt.duration_since(tf).as_secs_f64(), train_s = tt.elapsed().as_secs_f64(), "update");
            metrics.updates.inc();
            busy = true;
            for (k, v) in m {
                let e = sums.entry(k).or_insert((0.0, 0));
                e.0 += v;
                e.1 += 1;
            }
            let u = agent.updates();
            if u % config.learner.log_every_updates == 0 {
                let mut line = serde_json::json!({"kind": "train", "env_steps": state.env_steps, "updates": u, "seconds": started.elapsed().as_secs_f64()});
                for (k, (s, n)) in std::mem::take(&mut sums) {
                    line[k] = serde_json::json!(s / n as f64);
                }
                append_jsonl(&metrics_path, &line)?;
            }
            if u % config.learner.checkpoint_every_updates == 0 {
                save(&agent, &mut state, batches.running_hash())?;
            }
            // Learn of ended leases during long stretches of training, and keep the waiting
            // train steps from timing out.
            train.hold(&mut leases, &transport, hold_every)?;
            match leases.keep_alive(&transport) {
                Ok(ended) => ended_leases.extend(ended),
                Err(e) => tracing::warn!(error = %e, "a heartbeat failed"),
            }
        }
        if !busy {
            leases.wait(&transport, Duration::from_millis(5))?;
        }
    }
    tracing::info!(updates = agent.updates(), env_steps = state.env_steps, "stopping: writing a checkpoint and giving the leases back");
    save(&agent, &mut state, batches.running_hash())?;
    let ids: Vec<u64> = leases.held().keys().copied().collect();
    for lease in ids {
        if let Err(e) = leases.release(&transport, lease) {
            tracing::warn!(lease, error = %e, "could not give a lease back (the server ends it when our heartbeats stop)");
        }
    }
    let last: Vec<f64> = train_returns.iter().rev().take(20).copied().collect();
    Ok(RunSummary {
        learner: id.to_owned(),
        regime: "active".into(),
        env,
        env_steps: state.env_steps,
        updates: agent.updates(),
        train_episodes: state.episodes,
        evals,
        final_eval,
        train_return_mean_last_20: crate::episodes::mean_std(&last).0,
        running_hash: format!("{:016x}", batches.running_hash()),
        resumed,
        seconds: started.elapsed().as_secs_f64(),
    })
}
