//! `learner run --regime active|passive|tandem`: every regime on one training loop.
//!
//! The loop ([`Run::run`]) is the same for all: each turn it receives the leased slots' steps,
//! acts in lockstep, finishes an evaluation, takes back ended leases, starts what is due (an
//! evaluation, a collection) and trains in bursts of at most a second. A regime supplies only
//! what differs (see [`Parts`]): its batch source (`source`), its clock and interaction schedule
//! (`schedule`) and how its agent starts ([`Start`]). Shared parts: set-up, resume, checkpoint
//! and stop (`lifecycle`); when to use actor time — evaluations, collections, offline checks
//! (`interaction`); evaluation with the paper's metrics (`eval`); the folder's files
//! (`crate::folder`); lockstep acting (`crate::lockstep`).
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
/// Returns a [`Refused`] error (through `anyhow`): `refuse!("...", args)`.
macro_rules! refuse {
    ($($msg:tt)+) => {
        return Err(anyhow::Error::new($crate::regime::Refused(format!($($msg)+))))
    };
}

/// [`refuse!`] unless `cond` holds.
macro_rules! refuse_unless {
    ($cond:expr, $($msg:tt)+) => {
        if !$cond {
            refuse!($($msg)+);
        }
    };
}

mod active;
pub mod eval;
mod interaction;
mod lifecycle;
mod passive;
pub mod schedule;
pub mod source;
mod tandem;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use proto::config::Config;
use proto::control::{LeaseAmount, LeaseMode};
use proto::files::{CheckLine, EpisodeLine, MetricsLine, OodDecision, TrainLine};
use proto::names::services;
use proto::regime::{Interaction, Regime, TrainRatio, View};
use proto::transport::{Stop, Transport};
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, AgentConfig, PolicyMode};
use crate::batch::{BatchClient, BatchShape};
use crate::folder::{append_jsonl, keep_jsonl, Checkpointed, Folder, HashLog, RunInfo};
use crate::imagination::ImaginationReport;
use crate::leasing::{HeartbeatThread, Held, LeaseClient, LeaseError};
use crate::lockstep::Lockstep;
use crate::preset::Preset;
use crate::run::{spaces, LearnerMetrics, RunSummary};
use crate::wm_stream::{WmFollower, WmPublisher};
use schedule::{Collections, Schedule};
use source::BatchSource;

use lifecycle::dataset_meta;
pub(crate) use lifecycle::fresh_agent;
pub use lifecycle::HistoryGone;

/// How long the learner waits for free slots when it (re)leases.
pub(crate) const LEASE_WAIT: Duration = Duration::from_secs(120);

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

/// A due evaluation waiting for free slots.
#[derive(Debug, Clone, Copy)]
struct PendingEval {
    since: Instant,
    next_try: Instant,
}

/// What differs between regimes, resolved from the options before the loop starts (each
/// regime's file builds its own).
struct Parts {
    info: RunInfo,
    start: Start,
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

/// How a regime's agent starts (before `--init` and a resume).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Start {
    /// Its own weights, from its seed; it trains every part.
    Fresh,
    /// Passive_sameWM: the Active's final world model, frozen.
    ActiveFinalWorldModel,
    /// Tandem_sameWM: the Active's world model of each update (`crate::wm_stream`), never trained
    /// here.
    ActiveLiveWorldModel,
}

impl Parts {
    /// The Active: it records the batches it trains on (for Tandem twins), under a history of its
    /// own, and keeps its update-0 weights (for `--init same`).
    fn records(&self) -> bool {
        matches!(self.source, BatchSource::Record { .. })
    }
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
    /// A due evaluation that found no free slots: tried again every `interaction::EVAL_RETRY`.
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

/// Options, or a learner folder, that cannot run as given: running again unchanged fails the
/// same way (a person must change the command or the folder).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Refused(pub String);

/// How [`run`] fails.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Refused before training: conflicting options, a folder of another regime, a checkpoint
    /// that its folder says was written but is missing. The process exits with
    /// [`proto::cli::EXIT_REFUSED`] and is not restarted.
    #[error("refused: {0}")]
    Refused(String),
    /// Failed while setting up or running: a peer gone or not answering in time, data or a file
    /// that does not check out, the agent. Run again, the learner resumes from its checkpoint.
    #[error(transparent)]
    Failed(anyhow::Error),
}

impl From<anyhow::Error> for RunError {
    fn from(e: anyhow::Error) -> Self {
        match e.downcast::<Refused>() {
            Ok(Refused(why)) => Self::Refused(why),
            Err(e) => Self::Failed(e),
        }
    }
}

impl RunError {
    /// The process's exit code for this error.
    pub fn exit_code(&self) -> i32 {
        match self {
            Self::Refused(_) => proto::cli::EXIT_REFUSED,
            Self::Failed(_) => 1,
        }
    }
}

/// Runs learner `id` in the regime of `opts` until SIGINT/SIGTERM, `stop`, or its end. A Tandem
/// that learns, mid-run, that the Active history its checkpoint followed is gone starts over once.
pub fn run(config: &Config, id: &str, opts: Options, metrics: &LearnerMetrics, stop: Stop) -> Result<RunSummary, RunError> {
    let once = || Run::open(config, id, opts.clone(), metrics, stop.clone())?.run();
    match once() {
        Err(e) if e.downcast_ref::<HistoryGone>().is_some() => {
            tracing::warn!("{e}");
            Ok(once()?)
        }
        other => Ok(other?),
    }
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
                    let line = EpisodeLine { env_steps: self.state.env_steps, updates: self.agent.updates(), ret, length: len };
                    append_jsonl(&self.folder.metrics(), &MetricsLine::Episode(line))?;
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

    /// Updates between checkpoints: a Tandem_sameWM's at most [`crate::wm_stream::TWIN_CHECKPOINT_EVERY`],
    /// so a restarted twin resumes within the frames its Active keeps.
    fn checkpoint_every(&self) -> u64 {
        let every = self.config.learner.checkpoint_every_updates;
        if self.wm_follower.is_some() {
            every.min(crate::wm_stream::TWIN_CHECKPOINT_EVERY)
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
        let transport = &self.transport;
        let stop = || transport.termination_requested();
        let fetched = self.parts.source.fetch(&mut self.batches, transport, self.agent.updates(), &stop);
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
            let means = std::mem::take(&mut self.sums).into_iter().map(|(k, (s, n))| (k, s / n as f64)).collect();
            let line = TrainLine { env_steps: self.state.env_steps, updates: u, seconds: self.started.elapsed().as_secs_f64(), means };
            append_jsonl(&self.folder.metrics(), &MetricsLine::Train(line))?;
        }
        if u.is_multiple_of(self.checkpoint_every()) {
            self.save()?;
        }
        Ok(true)
    }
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
