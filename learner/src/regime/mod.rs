//! `learner run --regime active|passive|tandem`: every regime on one training loop.
//!
//! The loop ([`Run::run`]) is the same for all: each turn it receives the leased slots' steps,
//! acts in lockstep, finishes an evaluation, takes back ended leases, starts what is due (an
//! evaluation, a collection) and trains in bursts of at most a second. A regime supplies only
//! what differs (see [`Parts`]): its batch source (`source`), its clock and interaction policy
//! (`schedule`). Shared parts: run set-up, resume, checkpoint and stop (`folder`, [`Run::open`],
//! [`Run::stop`]); lockstep acting (`lockstep`); evaluation with the paper's metrics (`eval`).
//!
//! Active: leases `learner.slots` train slots for the whole run, counts the env steps it
//! receives, and trains while `updates < allowed(env_steps)` on batches it records. Acting
//! pauses while updates lag the ratio by more than two chunks' worth (the server stores steps a
//! chunk at a time), so the envs wait for a slow learner as in the reference; train steps left
//! waiting are *held* four times per `actor.action_timeout_ms` (at most every 10 s).
//!
//! Offline (Passive, Tandem): no train lease (except while collecting), virtual env steps, as
//! many updates as the Active made. Every regime evaluates every `learner.eval_every_env_steps`
//! env steps (`learner.eval_episodes` episodes on `learner.eval_slots` eval slots; training
//! pauses until they are done) and writes `metrics.jsonl`.
mod active;
pub mod eval;
pub mod folder;
pub mod lockstep;
mod passive;
pub mod schedule;
pub mod source;
mod tandem;
pub mod wm_stream;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use proto::config::Config;
use proto::control::{LeaseAmount, LeaseMode};
use proto::names::services;
use proto::regime::{Interaction, Regime, TrainRatio, View};
use proto::transport::Transport;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, AgentConfig, PolicyMode};
use crate::batch::BatchClient;
use crate::leasing::{HeartbeatThread, Held, LeaseClient, LeaseError};
use crate::preset::Preset;
use crate::run::{spaces, LearnerMetrics, RunSummary};
use folder::{append_jsonl, keep_jsonl, Checkpointed, Folder, HashLog, RunInfo};
use lockstep::Lockstep;
use schedule::{Collections, Schedule};
use source::BatchSource;
use wm_stream::{WmFollower, WmPublisher};

/// How long the learner waits for free slots when it (re)leases.
const LEASE_WAIT: Duration = Duration::from_secs(120);

/// What `learner run` was asked for.
#[derive(Debug, Clone)]
pub struct Options {
    pub regime: Regime,
    /// The Active learner's folder (offline regimes); default `<run_dir>/active`.
    pub from_run: Option<PathBuf>,
    /// Passive: the dataset to train on (default: the Active's).
    pub dataset: Option<String>,
    /// Passive: the view of that dataset.
    pub view: View,
    /// Offline: the update budget (default: the Active's updates when it stopped).
    pub max_updates: Option<u64>,
    /// Offline: the initial weights (`--init own|same|mix:α`).
    pub init: Init,
    /// Passive: when to collect data of its own.
    pub interact: Interaction,
    /// The agent's seed (default: the experiment's for the Active, a mix of it and the learner
    /// name for offline learners, so they are initialised independently).
    pub seed: Option<u64>,
    /// Active: stop after this many env steps.
    pub max_env_steps: Option<u64>,
}

/// How often a due evaluation that found no free slots is tried again, and for how long.
const EVAL_RETRY: Duration = Duration::from_millis(200);
const EVAL_GIVE_UP: Duration = Duration::from_secs(120);

/// A due evaluation waiting for free slots.
#[derive(Debug, Clone, Copy)]
struct PendingEval {
    since: Instant,
    next_try: Instant,
}

pub use proto::regime::Init;

/// The side file of a learner's checkpoint with its [`RunState`].
const RUN_STATE: &str = "run_state.json";

/// Counters a resumed learner continues from (`checkpoint/run_state.json`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct RunState {
    #[serde(default)]
    regime: Option<Regime>,
    env_steps: u64,
    episodes: u64,
    next_eval: u64,
    /// Running hash of the batches received up to the checkpoint.
    #[serde(default)]
    batch_hash: u64,
    #[serde(default)]
    collections: Collections,
    /// The Active history these weights belong to ([`RunInfo::history`]).
    #[serde(default)]
    history: u64,
}

/// What differs between regimes, resolved from the options before the loop starts.
struct Parts {
    info: RunInfo,
    source: BatchSource,
    schedule: Schedule,
    max_updates: Option<u64>,
    /// The Active's folder, for a Tandem that follows a running Active.
    active: Option<Folder>,
    /// The dataset collections go into (Passive with interaction): the learner's own.
    collect_dataset: Option<String>,
    /// Tandem_sameWM: the Active learner whose world model it takes.
    twin: Option<String>,
}

/// What every regime's set-up reads.
struct Setup<'a> {
    config: &'a Config,
    id: &'a str,
    opts: &'a Options,
}

impl Setup<'_> {
    /// The batch shape, B × T.
    fn shape(&self) -> (u32, u32) {
        (self.config.buffer.batch_size, self.config.buffer.batch_length)
    }

    fn schedule(&self, online: bool, interaction: Interaction) -> Schedule {
        let (b, t) = self.shape();
        let c = self.config;
        let ratio = TrainRatio { train_ratio: c.buffer.train_ratio, batch_steps: b as u64 * t as u64, min_steps: c.buffer.min_steps };
        Schedule { ratio, online, interaction, collect_steps: c.learner.collect_steps, check_every: c.learner.check_every_env_steps }
    }

    /// An offline learner's seed: given, or the experiment's mixed with its name.
    fn offline_seed(&self) -> u64 {
        self.opts.seed.unwrap_or_else(|| self.config.experiment.seed ^ proto::wire::batch_hash(proto::wire::HASH_START, self.id.as_bytes()))
    }

    /// The Active learner's folder an offline learner reads.
    fn active_folder(&self) -> Folder {
        Folder::new(self.opts.from_run.clone().unwrap_or_else(|| self.config.experiment.run_dir.join("active")))
    }
}

pub struct Run<'a> {
    config: &'a Config,
    id: String,
    metrics: &'a LearnerMetrics,
    transport: Transport,
    leases: LeaseClient,
    _heartbeats: HeartbeatThread,
    batches: BatchClient,
    agent: Agent,
    folder: Folder,
    state: RunState,
    parts: Parts,
    hash_log: Option<HashLog>,
    /// Active with `learner.world_model_readers > 0`: its world model after every update.
    wm_publisher: Option<WmPublisher>,
    /// Tandem_sameWM: the Active's world model before each update.
    wm_follower: Option<WmFollower>,
    eval: eval::Evaluator,
    /// The train lease: the Active's for the whole run, an offline learner's while it collects.
    train: Option<Lockstep>,
    evaluating: Option<Lockstep>,
    /// A due evaluation that found no free slots: tried again every [`EVAL_RETRY`].
    eval_pending: Option<PendingEval>,
    /// At the end (`--max-env-steps`, the update budget): a last evaluation, then stop.
    finishing: bool,
    final_eval: Option<f64>,
    evals: Vec<(u64, f64)>,
    train_returns: Vec<f64>,
    sums: BTreeMap<String, (f64, u64)>,
    next_fetch: Instant,
    started: Instant,
    resumed: bool,
    hold_every: Duration,
    lag_updates: u64,
    max_env_steps: Option<u64>,
    waiting: Waiting,
}

/// Runs learner `id` in the regime of `opts` until SIGINT/SIGTERM or its end. A Tandem that
/// learns, mid-run, that the Active history its checkpoint followed is gone starts over once.
pub fn run(config: &Config, id: &str, opts: Options, metrics: &LearnerMetrics) -> anyhow::Result<RunSummary> {
    match Run::open(config, id, opts.clone(), metrics)?.run() {
        Err(e) if e.downcast_ref::<HistoryGone>().is_some() => {
            tracing::warn!("{e}");
            Run::open(config, id, opts, metrics)?.run()
        }
        other => other,
    }
}

/// A Tandem's checkpoint replays an Active history that no longer exists (the Active started
/// over from update 0 after a kill before its first checkpoint). Its checkpoint and metrics lines
/// were set aside; the learner starts over.
#[derive(Debug, thiserror::Error)]
#[error(
    "{learner}: its checkpoint (env step {env_steps}) replays Active history {ours:016x}, but the Active now trains history {now:016x} \
     (it started over): the checkpoint is set aside as {aside} and this learner starts over from update 0"
)]
pub struct HistoryGone {
    learner: String,
    env_steps: u64,
    ours: u64,
    now: u64,
    aside: String,
}

/// After this long without a batch, a learner says what it waits for, once per this interval.
const WAIT_LOG_EVERY: Duration = Duration::from_secs(60);

/// A learner that gets no batch: since when, and when it last said why.
#[derive(Debug)]
struct Waiting {
    every: Duration,
    since: Option<Instant>,
    logged: Option<Instant>,
}

impl Default for Waiting {
    fn default() -> Self {
        Self { every: WAIT_LOG_EVERY, since: None, logged: None }
    }
}

impl Waiting {
    fn got_batch(&mut self) {
        (self.since, self.logged) = (None, None);
    }

    /// Logs `why` once per `every` after the first `every` of waiting; returns whether it did.
    fn no_batch(&mut self, why: impl FnOnce() -> String) -> bool {
        let now = Instant::now();
        let since = *self.since.get_or_insert(now);
        let last = self.logged.unwrap_or(since);
        if now.duration_since(last) < self.every {
            return false;
        }
        self.logged = Some(now);
        tracing::warn!(waited_s = now.duration_since(since).as_secs(), "no batch for this learner yet: {}", why());
        true
    }
}

impl<'a> Run<'a> {
    /// Set-up: the regime's parts, the agent (fresh, `--init same`, or resumed), the leases.
    pub fn open(config: &'a Config, id: &str, opts: Options, metrics: &'a LearnerMetrics) -> anyhow::Result<Self> {
        let started = Instant::now();
        anyhow::ensure!(id.len() <= 60, "learner id {id:?} is too long: at most 60 characters (its evaluation stream is named <id>-ref)");
        let ns = config.experiment.namespace();
        let transport = Transport::open(&ns, &services::learner_process(id))?;
        let folder = Folder::new(config.experiment.run_dir.join(id));
        let mut leases = LeaseClient::new(&transport, id, &config.experiment.run_dir)?;
        leases.set_regime(opts.regime);
        let heartbeats = HeartbeatThread::spawn(&ns, id);
        let (parts, train_held) = Self::parts(config, id, &opts, &transport, &mut leases)?;
        let resume_from = resume_point(&folder, id, &parts)?;
        let state_exists = resume_from.is_some();
        let mut agent = Self::agent(config, &opts, &parts.info, state_exists)?;
        // Only a learner whose inputs all check out gets a folder.
        std::fs::create_dir_all(&folder.dir).with_context(|| format!("cannot create the learner folder {}", folder.dir.display()))?;
        let mut state = RunState { regime: Some(opts.regime), next_eval: config.learner.eval_every_env_steps, ..RunState::default() };
        if let Some(dir) = &resume_from {
            agent.load(dir).with_context(|| format!("cannot resume from {}", dir.display()))?;
            // The counters saved with these weights (older folders kept them in state.json).
            state = saved_state(dir, &folder)?;
            let was = state.regime.unwrap_or(Regime::Active);
            anyhow::ensure!(was == opts.regime, "{} holds a {was} learner; this is --regime {}: use another --id", folder.dir.display(), opts.regime);
            tracing::info!(updates = agent.updates(), env_steps = state.env_steps, "resumed from the checkpoint");
        } else if opts.regime == Regime::Active {
            agent.save(&folder.init()).context("cannot keep the update-0 weights (init/)")?;
        }
        // Lines a killed run wrote after its checkpoint (or, with none, all of them) are set
        // aside: the curve goes on from the checkpoint once, not twice.
        let (done_steps, next_eval) = (state.env_steps, state.next_eval);
        let gone = keep_jsonl(&folder.metrics(), &format!("after-{}", agent.updates()), |l| {
            let at = l["env_steps"].as_u64().unwrap_or(0);
            if l["kind"] == "eval" {
                at < next_eval && state_exists
            } else {
                at <= done_steps && state_exists
            }
        })?;
        if gone > 0 {
            tracing::warn!(
                lines = gone,
                updates = agent.updates(),
                "metrics.jsonl: lines written after the checkpoint (by a run that was killed) are set aside in metrics.jsonl.after-<updates>"
            );
        }
        // The Active's history: kept by a resumed Active, drawn anew at update 0 (a Tandem's is
        // the Active's it replays, from the Active's run.json).
        let mut parts = parts;
        if opts.regime == Regime::Active {
            parts.info.history = match state.history {
                0 => fresh_history(id),
                h => h,
            };
            // One recording per history: a Tandem never replays a batch of a history that is gone.
            let recording = format!("{id}-{:016x}", parts.info.history);
            parts.info.recording = Some(recording.clone());
            parts.source = BatchSource::Record { dataset: parts.info.dataset.clone(), recording };
        }
        state.history = parts.info.history;
        parts.info.threads = tch::get_num_threads();
        Folder::write_json(&folder.run_info(), &parts.info)?;
        let _ = std::fs::remove_file(folder.summary());
        let batches = BatchClient::open(&transport, id, if state_exists { state.batch_hash } else { proto::wire::HASH_START }, &config.experiment.run_dir)?;
        let hash_log = match opts.regime {
            Regime::Active => Some(HashLog::append_after(folder.hashes(), agent.updates())?),
            _ => None,
        };
        let wm_publisher = match (opts.regime, config.learner.world_model_readers) {
            (Regime::Active, n) if n > 0 => Some(WmPublisher::create(&transport, id, n, &agent)?),
            _ => None,
        };
        let wm_follower = match (&parts.twin, &parts.active) {
            (Some(twin), Some(active)) => Some(WmFollower::connect(&transport, twin, active.clone(), &agent)?),
            _ => None,
        };
        let eval = eval::Evaluator::open(&transport, id, config, &parts.info)?;
        let train = train_held.map(|held| Lockstep::for_agent(&agent, held, PolicyMode::Explore, false));
        metrics.leased_slots.set(train.as_ref().map_or(0, |t| t.held.grant.slots.len() as i64));
        tracing::info!(learner = id, regime = %opts.regime, env = %parts.info.env, dataset = %parts.info.dataset, seed = parts.info.seed,
            max_updates = ?parts.max_updates, params = ?agent.param_counts(), "learner running");
        let batch_steps = (config.buffer.batch_size as u64 * config.buffer.batch_length as u64) as f64;
        Ok(Self {
            config,
            id: id.to_owned(),
            metrics,
            transport,
            leases,
            _heartbeats: heartbeats,
            batches,
            agent,
            folder,
            state,
            parts,
            hash_log,
            wm_publisher,
            wm_follower,
            eval,
            train,
            evaluating: None,
            eval_pending: None,
            finishing: false,
            final_eval: None,
            evals: Vec::new(),
            train_returns: Vec::new(),
            sums: BTreeMap::new(),
            next_fetch: Instant::now(),
            started,
            resumed: state_exists,
            hold_every: Duration::from_millis((config.actor.action_timeout_ms / 4).clamp(1, 10_000)),
            lag_updates: 2 * (config.buffer.chunk_steps as f64 * config.buffer.train_ratio / batch_steps).ceil() as u64 + 2,
            max_env_steps: opts.max_env_steps,
            waiting: Waiting::default(),
        })
    }

    /// The regime's batch source, clock and interaction, and (Active) its train lease.
    fn parts(config: &Config, id: &str, opts: &Options, transport: &Transport, leases: &mut LeaseClient) -> anyhow::Result<(Parts, Option<Held>)> {
        anyhow::ensure!(opts.regime == Regime::Passive || opts.interact == Interaction::Never, "--interact {} is for --regime passive", opts.interact);
        anyhow::ensure!(
            matches!(opts.regime, Regime::Passive | Regime::PassiveSameWm) || opts.view == View::Full,
            "--view {} is for --regime passive (Tandem replays the Active's batches)",
            opts.view
        );
        anyhow::ensure!(opts.view.overlay().is_none(), "--view {}: overlays are added by --interact, not named", opts.view);
        let setup = Setup { config, id, opts };
        Ok(match opts.regime {
            Regime::Active => {
                let (parts, held) = active::parts(&setup, transport, leases)?;
                (parts, Some(held))
            }
            Regime::Passive | Regime::PassiveSameWm => (passive::parts(&setup)?, None),
            Regime::Tandem | Regime::TandemSameWm => (tandem::parts(&setup, transport)?, None),
        })
    }

    /// A fresh agent for the run's specs, or the Active's update-0 weights with `--init same`.
    fn agent(config: &Config, opts: &Options, info: &RunInfo, resuming: bool) -> anyhow::Result<Agent> {
        let mut agent = fresh_agent(config, info)?;
        let opt = optimizer(config);
        let active_dir = opts.from_run.clone().unwrap_or_else(|| config.experiment.run_dir.join("active"));
        if let (Init::Mix(alpha), false) = (opts.init, resuming) {
            let init = Folder::new(active_dir.clone()).init();
            anyhow::ensure!(
                init.join("meta.json").exists(),
                "--init mix:{alpha}: {} holds no update-0 weights of the Active (init/meta.json); it is written when an Active starts fresh",
                init.display()
            );
            if alpha == 0.0 {
                // Exactly the Active's weights (and its optimizer's update-0 state).
                agent.load(&init).with_context(|| format!("--init same: cannot load {}", init.display()))?;
            } else {
                let mut active = fresh_agent(config, info)?;
                active.load(&init).with_context(|| format!("--init mix:{alpha}: cannot load {}", init.display()))?;
                agent.mix_weights_from(&active, alpha)?;
            }
            agent.set_seed(info.seed);
            same_threads(&Folder::new(active_dir.clone()), info);
            tracing::info!(from = %init.display(), alpha, "starting from (1 − α)·the Active's update-0 weights + α·its own");
        }
        if opts.regime == Regime::TandemSameWm {
            // Its world model is the Active's of each update (wm_stream), never trained here.
            agent.freeze_world_model();
        }
        if opts.regime == Regime::PassiveSameWm {
            if !resuming {
                let final_wm = active_dir.join("checkpoint");
                let mut active = Agent::with_optimizer(agent.config().clone(), opt)?;
                active.load(&final_wm).with_context(|| format!("passive_same_wm: cannot load the Active's final world model from {}", final_wm.display()))?;
                agent.copy_world_model_from(&active)?;
                tracing::info!(from = %final_wm.display(), "the Active's final world model, frozen");
            }
            agent.freeze_world_model();
        }
        Ok(agent)
    }

    /// The loop (module header).
    pub fn run(mut self) -> anyhow::Result<RunSummary> {
        let mut finished = false;
        while !self.transport.termination_requested() {
            if self.at_end() {
                finished = true;
                break;
            }
            match self.turn() {
                Ok(()) => {}
                // Told to stop while a peer was already gone (a whole process group gets SIGTERM
                // at once): the checkpoint is written all the same.
                Err(e) if self.transport.termination_requested() && e.downcast_ref::<HistoryGone>().is_none() => {
                    tracing::info!(error = %e, "stopping: a call failed after termination was requested");
                    break;
                }
                Err(e) => return Err(e),
            }
        }
        self.stop(finished)
    }

    /// One turn of the loop: steps in, actions out, evaluations, leases, training.
    fn turn(&mut self) -> anyhow::Result<()> {
        let mut busy = self.receive()?;
        busy |= self.act()?;
        busy |= self.finish_evaluation()?;
        self.take_back_ended()?;
        self.start_due()?;
        busy |= self.train_burst()?;
        if !busy {
            self.leases.wait(&self.transport, Duration::from_millis(5))?;
        }
        Ok(())
    }

    /// An offline learner holds a train lease only while it collects.
    fn collecting(&self) -> bool {
        !self.parts.schedule.online && self.train.is_some()
    }

    fn allowed(&self) -> u64 {
        self.parts.schedule.allowed(self.state.env_steps, self.collecting(), self.parts.max_updates)
    }

    /// At `--max-env-steps` or the update budget: one last evaluation, then stop.
    fn at_end(&mut self) -> bool {
        let reached = match self.parts.schedule.online {
            true => self.max_env_steps.is_some_and(|m| self.state.env_steps >= m),
            false => self.parts.max_updates.is_some_and(|m| self.agent.updates() >= m) && !self.collecting(),
        };
        if !self.finishing && reached {
            self.finishing = true;
            tracing::info!(env_steps = self.state.env_steps, updates = self.agent.updates(), "reached the end: a last evaluation, then stop");
            if self.evaluating.is_none() {
                self.state.next_eval = self.state.env_steps;
            }
        }
        self.finishing && self.evaluating.is_none() && self.state.next_eval > self.state.env_steps
    }

    /// Reads the leased slots' steps: train steps move the clock (and, offline, count as
    /// self-generated data); evaluation steps go to the evaluation.
    fn receive(&mut self) -> anyhow::Result<bool> {
        let mut steps = Vec::new();
        self.leases.poll_steps(&self.transport, &mut steps)?;
        let busy = !steps.is_empty();
        for step in steps {
            if let Some(train) = self.train.as_mut().filter(|t| t.lease_id() == step.lease_id) {
                self.state.env_steps += 1;
                self.metrics.env_steps.inc();
                if !self.parts.schedule.online {
                    self.state.collections.added_steps += 1;
                    self.state.collections.added_actions += u64::from(!step.is_first);
                }
                if let Some(f) = train.take(step) {
                    let (ret, len) = (f.ret, f.len);
                    self.state.episodes += 1;
                    self.metrics.episodes.inc();
                    self.train_returns.push(ret);
                    let line = serde_json::json!({"kind": "episode", "env_steps": self.state.env_steps, "updates": self.agent.updates(), "return": ret, "length": len});
                    append_jsonl(&self.folder.metrics(), &line)?;
                }
            } else if let Some(e) = self.evaluating.as_mut().filter(|e| e.lease_id() == step.lease_id) {
                e.take(step);
            }
        }
        Ok(busy)
    }

    /// One lockstep round of the train slots (paused while evaluating, at the end, and while
    /// training lags the ratio) and of the evaluation's slots.
    fn act(&mut self) -> anyhow::Result<bool> {
        let mut busy = false;
        let may_act = !self.finishing && self.evaluating.is_none() && self.allowed() <= self.agent.updates() + self.lag_updates;
        if let Some(train) = self.train.as_mut() {
            if may_act {
                busy |= train.act_with(&mut self.agent, &mut self.leases, &self.transport, self.metrics)?;
            }
            train.hold(&mut self.leases, &self.transport, self.hold_every)?;
        }
        if let Some(e) = self.evaluating.as_mut() {
            busy |= e.act_with(&mut self.agent, &mut self.leases, &self.transport, self.metrics)?;
        }
        Ok(busy)
    }

    /// An evaluation whose episodes are all done: its metrics line, and the OOD trigger.
    fn finish_evaluation(&mut self) -> anyhow::Result<bool> {
        if !self.evaluating.as_ref().is_some_and(|e| e.all_done()) {
            return Ok(false);
        }
        let e = self.evaluating.take().expect("checked above");
        self.leases.forget(e.lease_id());
        if let Some(train) = self.train.as_mut() {
            // Scoring takes a moment; the waiting train steps get a fresh action timeout first.
            train.hold(&mut self.leases, &self.transport, Duration::ZERO)?;
        }
        let (dataset, view) = self.parts.source.view();
        let report = self.eval.score(&self.transport, &self.agent, &e, &dataset, &view)?;
        self.metrics.eval_return.set(report.return_mean);
        if let Some(rate) = report.success_rate {
            self.metrics.eval_success_rate.set(rate);
        }
        self.evals.push((self.state.env_steps, report.return_mean));
        if self.finishing {
            self.final_eval = Some(report.return_mean);
        }
        // One collection at a time (with the paper's 5K between evaluations and 2K per
        // collection they never overlap).
        let decide = !self.finishing && self.train.is_none() && self.parts.schedule.ood_due(report.ood_ratio);
        let mut line = report.line(self.state.env_steps, self.agent.updates(), self.started.elapsed().as_secs_f64());
        self.add_collection_keys(&mut line);
        if let Interaction::Ood { threshold } = self.parts.schedule.interaction {
            line["ood_threshold"] = serde_json::json!(if threshold.is_finite() { Some(threshold) } else { None });
            line["collect"] = serde_json::json!(decide);
            // The last evaluation decides nothing: the learner stops after it.
            if !self.finishing {
                line["decided_by"] = serde_json::json!("ood_ratio");
            }
        }
        tracing::info!(env_steps = self.state.env_steps, updates = self.agent.updates(), return_mean = report.return_mean, success_rate = ?report.success_rate, ood_ratio = ?report.ood_ratio, "evaluation");
        append_jsonl(&self.folder.metrics(), &line)?;
        if decide {
            self.start_collection("the OOD ratio is above the threshold")?;
        }
        Ok(true)
    }

    fn add_collection_keys(&self, line: &mut serde_json::Value) {
        let c = &self.state.collections;
        line["self_generated_steps"] = serde_json::json!(c.added_steps);
        line["self_generated_actions"] = serde_json::json!(c.added_actions);
        line["collections"] = serde_json::json!(c.started);
        let base = dataset_meta(&self.config.experiment.run_dir, &self.parts.info.dataset).map(|m| m.steps).unwrap_or(0);
        line["self_generated_pct"] = serde_json::json!(if base > 0 { Some(100.0 * c.added_steps as f64 / base as f64) } else { None });
    }

    /// Leases the server ended: the Active takes its train lease again; a collection that ended
    /// is done (its data is overlaid from then on); an unfinished evaluation is dropped.
    fn take_back_ended(&mut self) -> anyhow::Result<()> {
        let ended = match self.leases.keep_alive(&self.transport) {
            Ok(ended) => ended,
            // The server may be restarting (or, at a Ctrl-C of the whole process group, stopping).
            Err(e) => {
                tracing::warn!(error = %e, "a heartbeat failed");
                Vec::new()
            }
        };
        if !ended.is_empty() {
            // The holder learns of an end from the server, maybe before it read the lease's last
            // steps (published before the actor gave the lease back): read them first.
            self.receive()?;
        }
        for ended in ended {
            let id = ended.grant.lease_id;
            if self.train.as_ref().is_some_and(|t| t.lease_id() == id) {
                if self.parts.schedule.online {
                    tracing::warn!(actor = %ended.grant.actor, "the train lease ended (actor restarted?); leasing again");
                    let seed = self.parts.info.seed ^ self.state.env_steps;
                    let dataset = self.parts.info.dataset.clone();
                    let held = self.leases.lease(
                        &self.transport,
                        self.config.learner.slots,
                        LeaseMode::Train { dataset },
                        LeaseAmount::Steps(u64::MAX),
                        seed,
                        LEASE_WAIT,
                    )?;
                    self.check_specs(&held)?;
                    self.train = Some(Lockstep::for_agent(&self.agent, held, PolicyMode::Explore, false));
                } else {
                    self.train = None;
                    self.metrics.leased_slots.set(0);
                    self.state.env_steps = self.parts.schedule.env_steps_after_update(self.state.env_steps, self.agent.updates(), false);
                    if let (BatchSource::Sample { overlay, .. }, Some(own)) = (&mut self.parts.source, &self.parts.collect_dataset) {
                        *overlay = Some(own.clone());
                    }
                    tracing::info!(
                        added = self.state.collections.added_steps,
                        env_steps = self.state.env_steps,
                        "collection done; its data is sampled with the dataset from now on"
                    );
                }
            } else if self.evaluating.as_ref().is_some_and(|e| e.lease_id() == id && !e.all_done()) {
                tracing::warn!("the eval lease ended before its episodes finished; the evaluation is dropped");
                self.evaluating = None;
            }
        }
        Ok(())
    }

    fn check_specs(&self, held: &Held) -> anyhow::Result<()> {
        let (g, i) = (&held.grant, &self.parts.info);
        anyhow::ensure!(
            g.obs == i.obs && g.action == i.action,
            "actor {:?} serves {} ({:?}, {:?}); this learner trains on {} ({:?}, {:?}) from dataset {:?}: point it at an actor of that env",
            g.actor,
            g.env,
            g.obs,
            g.action,
            i.env,
            i.obs,
            i.action,
            i.dataset
        );
        Ok(())
    }

    /// Starts an evaluation when one is due, and a `fixed:N` collection.
    fn start_due(&mut self) -> anyhow::Result<()> {
        self.start_evaluation_if_due()?;
        if !self.finishing
            && self.train.is_none()
            && !self.parts.schedule.online
            && self.parts.schedule.fixed_due(&mut self.state.collections, self.state.env_steps)
        {
            self.start_collection("the fixed schedule")?;
        }
        // A check waits for a running evaluation or collection to end: it decides with no lease.
        if !self.finishing
            && self.train.is_none()
            && self.evaluating.is_none()
            && !self.parts.schedule.online
            && self.parts.schedule.check_due(&mut self.state.collections, self.state.env_steps)
        {
            self.offline_check()?;
        }
        Ok(())
    }

    /// Starts an evaluation when one is due. An offline learner that holds no train lease and
    /// finds no free slots (other learners of the experiment evaluating on the same actor) tries
    /// again every [`EVAL_RETRY`], for up to [`EVAL_GIVE_UP`], and does not train meanwhile, so
    /// its evaluation happens at the update it was due. Otherwise (the Active, a collecting
    /// Passive, or past [`EVAL_GIVE_UP`]) the evaluation is skipped, with a warning.
    fn start_evaluation_if_due(&mut self) -> anyhow::Result<()> {
        if self.evaluating.is_some() || self.state.env_steps < self.state.next_eval || self.eval_pending.is_some_and(|p| Instant::now() < p.next_try) {
            return Ok(());
        }
        // Tandem_sameWM evaluates with the Active's world model of the same update count.
        if let Some(f) = self.wm_follower.as_mut() {
            if !f.take(&self.transport, &mut self.agent)? {
                return Ok(());
            }
        }
        let l = &self.config.learner;
        let per_slot = l.eval_episodes.div_ceil(l.eval_slots) as u64;
        let seed = self.parts.info.seed ^ 0xE7A1 ^ self.state.env_steps;
        let wait = if self.eval_pending.is_some() { Duration::ZERO } else { Duration::from_secs(2) };
        match self.leases.lease(&self.transport, l.eval_slots, LeaseMode::Eval, LeaseAmount::Episodes(per_slot), seed, wait) {
            Ok(held) => {
                self.state.next_eval = self.state.env_steps + self.config.learner.eval_every_env_steps;
                self.eval_pending = None;
                self.check_specs(&held)?;
                self.evaluating = Some(Lockstep::for_agent(&self.agent, held, PolicyMode::Eval, true));
            }
            Err(e) => {
                let now = Instant::now();
                let since = self.eval_pending.map_or(now, |p| p.since);
                // Only slots that others hold free up: a learner that holds a train lease (the
                // Active, a collecting Passive) may itself hold the slots it lacks, and with no
                // actor at all (or another error) there is nothing to wait for.
                let taken = matches!(&e, LeaseError::NoSlots { why, .. } if !why.contains("no leasable actor"));
                let may_wait = taken && !self.parts.schedule.online && !self.collecting();
                if !may_wait || now.duration_since(since) >= EVAL_GIVE_UP {
                    let waited = now.duration_since(since);
                    tracing::warn!(error = %e, env_steps = self.state.env_steps, ?waited, "no slots for an evaluation (give the actor learner.slots + learner.eval_slots slots per learner that evaluates at once); skipped");
                    self.state.next_eval = self.state.env_steps + if self.finishing { 1 } else { self.config.learner.eval_every_env_steps };
                    self.eval_pending = None;
                } else {
                    if self.eval_pending.is_none() {
                        tracing::info!(env_steps = self.state.env_steps, "an evaluation is due but no slots are free; trying again every {EVAL_RETRY:?}");
                    }
                    self.eval_pending = Some(PendingEval { since, next_try: now + EVAL_RETRY });
                }
            }
        }
        Ok(())
    }

    /// An offline learner whose evaluation is due waits for it before it trains on.
    fn waits_for_evaluation(&self) -> bool {
        self.eval_pending.is_some() && !self.parts.schedule.online
    }

    /// `offline:T`: the imagination OOD ratio of the current policy on a replay batch of the
    /// learner's own view — no env interaction, no lease — then a `check` line (which number
    /// decided, and what the check cost) and a collection when the ratio is above T.
    fn offline_check(&mut self) -> anyhow::Result<()> {
        let Interaction::Offline { threshold } = self.parts.schedule.interaction else { return Ok(()) };
        let (dataset, view) = self.parts.source.view();
        let report = self.eval.imagination(&self.transport, &self.agent, &dataset, &view);
        let ratio = report.as_ref().and_then(|r| r.ratio());
        let decide = self.parts.schedule.offline_due(ratio);
        let mut line = serde_json::json!({
            "kind": "check", "env_steps": self.state.env_steps, "updates": self.agent.updates(),
            "seconds": self.started.elapsed().as_secs_f64(), "decided_by": "imag_ratio",
            "offline_threshold": if threshold.is_finite() { Some(threshold) } else { None }, "collect": decide,
            "held_leases": self.leases.held().len(),
        });
        if let Some(r) = &report {
            r.keys(&mut line);
        }
        self.add_collection_keys(&mut line);
        tracing::info!(env_steps = self.state.env_steps, imag_ratio = ?ratio, threshold, collect = decide, "offline check");
        append_jsonl(&self.folder.metrics(), &line)?;
        if decide {
            self.start_collection("the imagination OOD ratio is above the threshold")?;
        }
        Ok(())
    }

    /// An offline learner leases train slots for `learner.collect_steps` env actions of its own
    /// policy into its own dataset (paper Alg. 3); every step they store (episode starts too)
    /// counts as self-generated and moves the clock, as the Active's steps do.
    fn start_collection(&mut self, why: &str) -> anyhow::Result<()> {
        let Some(dataset) = self.parts.collect_dataset.clone() else { return Ok(()) };
        let slots = self.config.learner.slots;
        let per_slot = self.parts.schedule.collect_steps.div_ceil(slots as u64);
        let seed = self.parts.info.seed ^ 0xC011 ^ self.state.env_steps;
        match self.leases.lease(&self.transport, slots, LeaseMode::Train { dataset: dataset.clone() }, LeaseAmount::Steps(per_slot), seed, LEASE_WAIT) {
            Ok(held) => {
                self.check_specs(&held)?;
                // Its dataset holds what it generated so far: more than it counted when a kill cut
                // a collection short after the checkpoint it resumed from (the server may not have
                // taken in the last steps of the previous collection yet: never count down).
                if let Some(stored) = held.grant.dataset_steps.filter(|&n| n > self.state.collections.added_steps) {
                    tracing::info!(stored, counted = self.state.collections.added_steps, dataset = %dataset, "self-generated steps: counting what the dataset holds");
                    self.state.collections.added_steps = stored;
                }
                self.state.collections.started += 1;
                self.metrics.leased_slots.set(held.grant.slots.len() as i64);
                tracing::info!(why, dataset = %dataset, steps = per_slot * slots as u64, env_steps = self.state.env_steps, "collecting data of its own policy");
                self.train = Some(Lockstep::for_agent(&self.agent, held, PolicyMode::Explore, false));
            }
            Err(e) => tracing::warn!(error = %e, dataset = %dataset, "no train slots for a collection (start an `actor serve --dataset {dataset}`); skipped"),
        }
        Ok(())
    }

    /// Trains while the clock allows, in a burst of at most a second.
    fn train_burst(&mut self) -> anyhow::Result<bool> {
        let burst = Instant::now();
        let mut busy = false;
        while !self.finishing
            && self.evaluating.is_none()
            && !self.waits_for_evaluation()
            && self.agent.updates() < self.allowed()
            && self.wm_readers_ready()?
            && Instant::now() >= self.next_fetch
            && burst.elapsed() < Duration::from_secs(1)
            && !self.transport.termination_requested()
        {
            if !self.update()? {
                self.next_fetch = Instant::now() + Duration::from_millis(20);
                break;
            }
            busy = true;
            // Learn of ended leases during long stretches of training, and keep the waiting
            // train steps from timing out.
            if let Some(train) = self.train.as_mut() {
                train.hold(&mut self.leases, &self.transport, self.hold_every)?;
            }
            self.take_back_ended()?;
        }
        Ok(busy)
    }

    /// An Active that streams its world model trains once its readers are connected (and, after
    /// one was killed, once it is back).
    fn wm_readers_ready(&mut self) -> anyhow::Result<bool> {
        let Some(p) = self.wm_publisher.as_mut() else { return Ok(true) };
        let (train, leases, transport, hold_every) = (&mut self.train, &mut self.leases, &self.transport, self.hold_every);
        let hold = || train.as_mut().map_or(Ok(()), |t| t.hold(leases, transport, hold_every).map_err(Into::into));
        p.ready(transport, &self.agent, hold)
    }

    /// Updates between checkpoints: a Tandem_sameWM's at most [`wm_stream::TWIN_CHECKPOINT_EVERY`],
    /// so a restarted twin resumes within the frames its Active keeps.
    fn checkpoint_every(&self) -> u64 {
        let every = self.config.learner.checkpoint_every_updates;
        if self.wm_follower.is_some() {
            every.min(wm_stream::TWIN_CHECKPOINT_EVERY)
        } else {
            every
        }
    }

    /// One update; false when the source has no batch yet.
    fn update(&mut self) -> anyhow::Result<bool> {
        // Tandem_sameWM: the Active's world model before its update of this index (published
        // before the Active fetched this batch: waiting here cannot deadlock).
        if let Some(f) = self.wm_follower.as_mut() {
            if !f.take(&self.transport, &mut self.agent)? {
                return Ok(false);
            }
        }
        let tf = Instant::now();
        let (b, t) = (self.config.buffer.batch_size, self.config.buffer.batch_length);
        let device = self.agent.config().device;
        let transport = &self.transport;
        let stop = || transport.termination_requested();
        let fetched =
            self.parts.source.fetch(&mut self.batches, transport, self.agent.updates(), (b, t), &self.parts.info.obs, &self.parts.info.action, device, &stop);
        let fetched = match fetched {
            Err(e) if e.downcast_ref::<source::Diverged>().is_some() => return Err(self.history_gone(e)),
            other => other?,
        };
        let Some(fetched) = fetched else {
            self.follow_active()?;
            let (batches, max_updates, updates) = (&self.batches, self.parts.max_updates, self.agent.updates());
            self.waiting.no_batch(|| format!("update {updates} of {max_updates:?}: the buffer-server says: {}", batches.last_not_ready()));
            return Ok(false);
        };
        self.waiting.got_batch();
        self.metrics.fetch_seconds.observe(tf.elapsed().as_secs_f64());
        let tt = Instant::now();
        let mut m = self.agent.train(&fetched.batch)?;
        self.metrics.train_seconds.observe(tt.elapsed().as_secs_f64());
        self.metrics.updates.inc();
        if let Some(log) = self.hash_log.as_mut() {
            log.push(self.batches.running_hash())?;
        }
        let u = self.agent.updates();
        self.state.env_steps = self.parts.schedule.env_steps_after_update(self.state.env_steps, u, self.collecting());
        // After the update's bookkeeping: a publish cut short by a stop leaves a consistent
        // checkpoint behind.
        if let Some(p) = self.wm_publisher.as_mut() {
            let (train, leases, transport, hold_every) = (&mut self.train, &mut self.leases, &self.transport, self.hold_every);
            // While a slower twin holds us up, the waiting train steps are held as in a burst.
            let hold = || train.as_mut().map_or(Ok(()), |t| t.hold(leases, transport, hold_every).map_err(Into::into));
            m.insert("time/wm_publish".into(), p.publish(transport, &self.agent, hold)?);
        }
        for (k, v) in m {
            let e = self.sums.entry(k).or_insert((0.0, 0));
            e.0 += v;
            e.1 += 1;
        }
        if u.is_multiple_of(self.config.learner.log_every_updates) {
            let mut line =
                serde_json::json!({"kind": "train", "env_steps": self.state.env_steps, "updates": u, "seconds": self.started.elapsed().as_secs_f64()});
            for (k, (s, n)) in std::mem::take(&mut self.sums) {
                line[k] = serde_json::json!(s / n as f64);
            }
            append_jsonl(&self.folder.metrics(), &line)?;
        }
        if u.is_multiple_of(self.checkpoint_every()) {
            self.save()?;
        }
        Ok(true)
    }

    /// A replay that diverged from the Active: the Active history this learner follows is gone
    /// (the Active started over), or — the same history — the recording or hashes are damaged.
    fn history_gone(&self, diverged: anyhow::Error) -> anyhow::Error {
        let Some(active) = &self.parts.active else { return diverged };
        let now = match active.wait_run_info(Duration::ZERO, || false) {
            Ok(info) => info.history,
            Err(_) => return diverged,
        };
        let ours = self.state.history;
        if !other_history(ours, now) {
            return diverged;
        }
        match set_aside_history(&self.folder, &self.id, ours, now) {
            Ok(gone) => gone.into(),
            Err(e) => e.context(diverged.to_string()),
        }
    }

    /// A Tandem without an update budget learns it when its Active stops.
    fn follow_active(&mut self) -> anyhow::Result<()> {
        if self.parts.max_updates.is_none() {
            if let Some(active) = &self.parts.active {
                if let Some(u) = active.finished_updates()? {
                    tracing::info!(updates = u, "the Active has stopped; replaying up to its last update");
                    self.parts.max_updates = Some(u);
                }
            }
        }
        Ok(())
    }

    /// The checkpoint: weights and the counters and batch hash they belong to, one atomic unit.
    fn save(&mut self) -> anyhow::Result<()> {
        self.state.batch_hash = self.batches.running_hash();
        let state = serde_json::to_vec_pretty(&self.state)?;
        self.agent.save_with(&self.folder.checkpoint(), &[(RUN_STATE, state)])?;
        Folder::write_json(&self.folder.checkpointed(), &Checkpointed { updates: self.agent.updates(), env_steps: self.state.env_steps })
    }

    /// Ctrl-C or the end: a last checkpoint, the leases given back, the summary.
    fn stop(mut self, finished: bool) -> anyhow::Result<RunSummary> {
        tracing::info!(updates = self.agent.updates(), env_steps = self.state.env_steps, "stopping: writing a checkpoint and giving the leases back");
        self.save()?;
        let ids: Vec<u64> = self.leases.held().keys().copied().collect();
        for lease in ids {
            if let Err(e) = self.leases.release(&self.transport, lease) {
                tracing::warn!(lease, error = %e, "could not give a lease back (the server ends it when our heartbeats stop)");
            }
        }
        let last: Vec<f64> = self.train_returns.iter().rev().take(20).copied().collect();
        let c = &self.state.collections;
        let summary = RunSummary {
            learner: self.id.clone(),
            regime: self.parts.info.regime,
            env: self.parts.info.env.clone(),
            dataset: self.parts.info.dataset.clone(),
            seed: self.parts.info.seed,
            env_steps: self.state.env_steps,
            updates: self.agent.updates(),
            train_episodes: self.state.episodes,
            evals: self.evals,
            final_eval: self.final_eval,
            train_return_mean_last_20: crate::episodes::mean_std(&last).0,
            running_hash: format!("{:016x}", self.batches.running_hash()),
            collections: c.started,
            self_generated_steps: c.added_steps,
            self_generated_actions: c.added_actions,
            resumed: self.resumed,
            seconds: self.started.elapsed().as_secs_f64(),
            finished,
        };
        Folder::write_json(&self.folder.summary(), &summary)?;
        Ok(summary)
    }
}

/// `--init same` with the Active's seed replays the Active bit for bit only on as many libtorch
/// threads as it trained with (its `run.json`): take its count, and say so.
fn same_threads(active: &Folder, info: &RunInfo) {
    let Ok(theirs) = active.wait_run_info(Duration::ZERO, || false) else { return };
    let (ours, want) = (tch::get_num_threads(), theirs.threads);
    if theirs.seed == info.seed && want > 0 && want != ours {
        tch::set_num_threads(want);
        tracing::warn!(
            active_threads = want,
            threads_before = ours,
            "the Active's seed and weights: using its libtorch thread count, so the replay is exact (other counts drift in the last bits)"
        );
    }
}

/// The checkpoint to resume from: `checkpoint/`, or `.checkpoint.previous` when that is the one
/// whose checksums hold (`checkpoint::complete`); none for a fresh start. A Tandem's checkpoint of
/// an Active history that is gone is set aside (it starts over); a summary without a checkpoint
/// is refused (every stop writes its checkpoint first, so it was lost).
fn resume_point(folder: &Folder, id: &str, parts: &Parts) -> anyhow::Result<Option<std::path::PathBuf>> {
    let mut resume_from = crate::checkpoint::complete(&folder.checkpoint());
    if let (Some(dir), true) = (&resume_from, matches!(parts.info.regime, Regime::Tandem | Regime::TandemSameWm)) {
        let ours = saved_state(dir, folder)?.history;
        if other_history(ours, parts.info.history) {
            tracing::warn!("{}", set_aside_history(folder, id, ours, parts.info.history)?);
            resume_from = None;
        }
    }
    if resume_from.is_none() {
        if let Some(stopped) = folder.stopped()? {
            anyhow::bail!(
                "{} is missing, but {} says this learner stopped at update {} (a stop writes its checkpoint first): restore checkpoint/ \
                 (or .checkpoint.previous) from a backup, or move the folder {} aside to start this learner over deliberately",
                folder.checkpoint().display(),
                folder.summary().display(),
                stopped.updates,
                folder.dir.display()
            );
        }
        if let Some(mark) = folder.last_checkpointed()? {
            anyhow::bail!(
                "{} is missing (and no .checkpoint.previous holds), but {} says a checkpoint of this learner was written at update {} \
                 (env step {}): restore checkpoint/ (or .checkpoint.previous) from a backup, or move the folder {} aside to start this \
                 learner over deliberately",
                folder.checkpoint().display(),
                folder.checkpointed().display(),
                mark.updates,
                mark.env_steps,
                folder.dir.display()
            );
        }
    }
    Ok(resume_from)
}

/// Whether two Active history ids are known (0: a folder of an earlier version) and differ.
fn other_history(ours: u64, now: u64) -> bool {
    ours != 0 && now != 0 && ours != now
}

/// The counters saved with the checkpoint in `dir` (older folders kept them in `state.json`).
fn saved_state(dir: &std::path::Path, folder: &Folder) -> anyhow::Result<RunState> {
    let path = Some(dir.join(RUN_STATE)).filter(|p| p.exists()).unwrap_or_else(|| folder.state());
    serde_json::from_str(&std::fs::read_to_string(&path).with_context(|| format!("checkpoint without {}", path.display()))?)
        .with_context(|| format!("{} is not a learner state file", path.display()))
}

/// Moves a checkpoint of a gone Active history (and its `.previous`) and every metrics line aside
/// as `*.stale-<history>`, so the learner starts over; nothing is deleted.
fn set_aside_history(folder: &Folder, id: &str, ours: u64, now: u64) -> anyhow::Result<HistoryGone> {
    let ckpt = folder.checkpoint();
    let env_steps = crate::checkpoint::complete(&ckpt).and_then(|d| saved_state(&d, folder).ok()).map_or(0, |s| s.env_steps);
    let aside = folder.dir.join(format!("checkpoint.stale-{ours:016x}"));
    let _ = std::fs::remove_dir_all(&aside);
    if ckpt.exists() {
        std::fs::rename(&ckpt, &aside).with_context(|| format!("cannot move {} aside to {}", ckpt.display(), aside.display()))?;
    }
    let previous = folder.dir.join(".checkpoint.previous");
    if previous.exists() {
        let to = folder.dir.join(format!("checkpoint.stale-{ours:016x}.previous"));
        let _ = std::fs::remove_dir_all(&to);
        std::fs::rename(&previous, &to).with_context(|| format!("cannot move {} aside", previous.display()))?;
    }
    keep_jsonl(&folder.metrics(), &format!("stale-{ours:016x}"), |_| false)?;
    let _ = std::fs::remove_file(folder.run_info());
    if folder.checkpointed().exists() {
        let to = folder.dir.join(format!("checkpointed.json.stale-{ours:016x}"));
        std::fs::rename(folder.checkpointed(), &to).with_context(|| format!("cannot move {} aside", folder.checkpointed().display()))?;
    }
    if folder.summary().exists() {
        let to = folder.dir.join(format!("summary.json.stale-{ours:016x}"));
        std::fs::rename(folder.summary(), &to).with_context(|| format!("cannot move {} aside", folder.summary().display()))?;
    }
    Ok(HistoryGone { learner: id.to_owned(), env_steps, ours, now, aside: aside.display().to_string() })
}

/// A new Active history's id: unique per start (time, process, learner).
fn fresh_history(id: &str) -> u64 {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    let h = proto::wire::batch_hash(proto::wire::HASH_START, format!("{id}/{}/{nanos}", std::process::id()).as_bytes());
    h.max(1)
}

fn optimizer(config: &Config) -> crate::optim::LaPropConfig {
    crate::optim::LaPropConfig { lr: config.learner.lr, warmup: config.learner.warmup_updates as i64, ..Default::default() }
}

/// A fresh agent of the config's preset, device and behaviour for a learner of `info`'s specs
/// and seed (what a checkpoint of that learner loads into).
pub(crate) fn fresh_agent(config: &Config, info: &RunInfo) -> anyhow::Result<Agent> {
    let device = crate::check_device(&config.learner.device)?;
    let preset = Preset::by_name(&config.learner.preset).map_err(|e| anyhow::anyhow!(e))?;
    let (obs, act) = spaces(&info.obs, &info.action);
    let explore = (config.learner.behavior == "plan2explore").then_some((1.0 - config.learner.w_expl, config.learner.w_expl));
    Ok(Agent::with_optimizer(AgentConfig { preset, obs, act, device, seed: info.seed, explore }, optimizer(config))?)
}

/// The `meta.json` the buffer-server keeps of dataset `name` ([`proto::files::DatasetMeta`]).
fn dataset_meta(run_dir: &std::path::Path, name: &str) -> anyhow::Result<proto::files::DatasetMeta> {
    let root = run_dir.join("datasets");
    let path = root.join(name).join("meta.json");
    let text = std::fs::read(&path).map_err(|e| {
        let known: Vec<String> = std::fs::read_dir(&root)
            .map(|d| d.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).filter(|n| !n.starts_with('.')).collect())
            .unwrap_or_default();
        anyhow::anyhow!("no dataset {name:?} in {} ({e}); datasets there: {known:?}", root.display())
    })?;
    serde_json::from_slice(&text).with_context(|| format!("{} is not a dataset's metadata", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_parses_own_same_and_the_papers_mix_and_refuses_the_rest() {
        let parse = |s: &str| s.parse::<Init>();
        assert_eq!(parse("own"), Ok(Init::Own));
        assert_eq!(parse("same"), Ok(Init::Mix(0.0)));
        assert_eq!(parse("mix:0"), Ok(Init::Mix(0.0)));
        assert_eq!(parse("mix:0.01"), Ok(Init::Mix(0.01)));
        assert_eq!(parse("mix:1"), Ok(Init::Own), "mix:1 is own");
        for bad in ["mix:1.5", "mix:-0.1", "mix:", "mix:x", "half", ""] {
            let err = parse(bad).unwrap_err();
            assert!(err.contains("mix:α") && err.contains(bad), "{bad}: {err}");
        }
        assert!(Init::Mix(0.5).uses_active() && !Init::Own.uses_active());
    }

    #[test]
    fn a_learner_without_batches_says_why_once_per_interval_after_the_first() {
        let mut w = Waiting { every: Duration::from_millis(60), ..Waiting::default() };
        assert!(!w.no_batch(|| "limiter".into()), "not at once");
        std::thread::sleep(Duration::from_millis(70));
        assert!(w.no_batch(|| "limiter".into()), "after one interval");
        assert!(!w.no_batch(|| "limiter".into()), "at most once per interval");
        std::thread::sleep(Duration::from_millis(70));
        assert!(w.no_batch(|| "limiter".into()));
        w.got_batch();
        assert!(!w.no_batch(|| "limiter".into()), "a batch starts the wait anew");
    }
}
