//! A run's set-up, resume, checkpoint and stop: the regime's parts and the agent it starts
//! with, the checkpoint it resumes from (or sets aside), and the summary it leaves.
use super::*;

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

impl<'a> Run<'a> {
    /// Set-up: the regime's parts, the agent (fresh, `--init same`, or resumed), the leases.
    pub fn open(config: &'a Config, id: &str, opts: Options, metrics: &'a LearnerMetrics, stop: Stop) -> anyhow::Result<Self> {
        let started = Instant::now();
        refuse_unless!(id.len() <= 60, "learner id {id:?} is too long: at most 60 characters (its evaluation stream is named <id>-ref)");
        let ns = config.experiment.namespace();
        let transport = Transport::open(&ns, &services::learner_process(id))?.stopped_by(stop);
        let folder = Folder::new(config.experiment.run_dir.join(id));
        let mut leases = LeaseClient::new(&transport, id, &config.experiment.run_dir)?;
        leases.set_regime(opts.regime);
        let heartbeats = HeartbeatThread::spawn(&ns, id);
        let (mut parts, train_held) = Self::parts(config, id, &opts, &transport, &mut leases)?;
        let resume_from = resume_point(&folder, id, &parts)?;
        let state_exists = resume_from.is_some();
        let mut agent = Self::agent(config, &opts, &parts, state_exists)?;
        let mut state = resume_or_start(config, &opts, &folder, &parts, resume_from.as_deref(), &mut agent)?;
        write_run_info(&folder, id, &mut parts, &mut state, state_exists, agent.updates())?;
        let hash = if state_exists { state.batch_hash } else { proto::wire::HASH_START };
        let shape = BatchShape::of(&parts.info, agent.config().device);
        let batches = BatchClient::open(&transport, id, hash, &config.experiment.run_dir, shape.clone())?;
        let (hash_log, wm_publisher, wm_follower) = replay_links(config, id, &parts, &folder, &transport, &agent)?;
        let eval = eval::Evaluator::open(&transport, id, config, &parts.info, shape)?;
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
    pub(super) fn parts(config: &Config, id: &str, opts: &Options, transport: &Transport, leases: &mut LeaseClient) -> anyhow::Result<(Parts, Option<Held>)> {
        refuse_unless!(opts.regime == Regime::Passive || opts.interact == Interaction::Never, "--interact {} is for --regime passive", opts.interact);
        refuse_unless!(
            matches!(opts.regime, Regime::Passive | Regime::PassiveSameWm) || opts.view == View::Full,
            "--view {} is for --regime passive (Tandem replays the Active's batches)",
            opts.view
        );
        refuse_unless!(opts.view.overlay().is_none(), "--view {}: overlays are added by --interact, not named", opts.view);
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
    pub(super) fn agent(config: &Config, opts: &Options, parts: &Parts, resuming: bool) -> anyhow::Result<Agent> {
        let info = &parts.info;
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
        if parts.start == Start::ActiveLiveWorldModel {
            // Its world model is the Active's of each update (wm_stream), never trained here.
            agent.freeze_world_model();
        }
        if parts.start == Start::ActiveFinalWorldModel {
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

    /// A replay that diverged from the Active: the Active history this learner follows is gone
    /// (the Active started over), or — the same history — the recording or hashes are damaged.
    pub(super) fn history_gone(&self, diverged: anyhow::Error) -> anyhow::Error {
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
    pub(super) fn follow_active(&mut self) -> anyhow::Result<()> {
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
    pub(super) fn save(&mut self) -> anyhow::Result<()> {
        self.state.batch_hash = self.batches.running_hash();
        let state = serde_json::to_vec_pretty(&self.state)?;
        self.agent.save_with(&self.folder.checkpoint(), &[(RUN_STATE, state)])?;
        Folder::write_json(&self.folder.checkpointed(), &Checkpointed { updates: self.agent.updates(), env_steps: self.state.env_steps })
    }

    /// Ctrl-C or the end: a last checkpoint, the leases given back, the summary.
    pub(super) fn stop(mut self, finished: bool) -> anyhow::Result<RunSummary> {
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

/// The learner folder, created only now that every input has checked out, and the counters the
/// run starts from: the checkpoint's at `resume_from` (its weights loaded into `agent`), or fresh
/// ones (a recording learner then keeps its update-0 weights in `init/`).
fn resume_or_start(
    config: &Config,
    opts: &Options,
    folder: &Folder,
    parts: &Parts,
    resume_from: Option<&std::path::Path>,
    agent: &mut Agent,
) -> anyhow::Result<RunState> {
    // Only a learner whose inputs all check out gets a folder.
    std::fs::create_dir_all(&folder.dir).with_context(|| format!("cannot create the learner folder {}", folder.dir.display()))?;
    let mut state = RunState { regime: Some(opts.regime), next_eval: config.learner.eval_every_env_steps, ..RunState::default() };
    if let Some(dir) = resume_from {
        agent.load(dir).with_context(|| format!("cannot resume from {}", dir.display()))?;
        // The counters saved with these weights (older folders kept them in state.json).
        state = saved_state(dir, folder)?;
        let was = state.regime.unwrap_or(Regime::Active);
        refuse_unless!(was == opts.regime, "{} holds a {was} learner; this is --regime {}: use another --id", folder.dir.display(), opts.regime);
        tracing::info!(updates = agent.updates(), env_steps = state.env_steps, "resumed from the checkpoint");
    } else if parts.records() {
        agent.save(&folder.init()).context("cannot keep the update-0 weights (init/)")?;
    }
    Ok(state)
}

/// This start's files, in this order: the metrics lines a killed run wrote after its checkpoint
/// set aside (`resumed`: `state` is the checkpoint's), the history drawn or kept (a recording
/// learner), `run.json` written, and the last stop's `summary.json` removed.
fn write_run_info(folder: &Folder, id: &str, parts: &mut Parts, state: &mut RunState, resumed: bool, updates: u64) -> anyhow::Result<()> {
    set_aside_unsaved_lines(folder, resumed.then_some(&*state), updates)?;
    if parts.records() {
        parts.start_history(id, state.history);
    }
    state.history = parts.info.history;
    parts.info.threads = tch::get_num_threads();
    Folder::write_json(&folder.run_info(), &parts.info)?;
    let _ = std::fs::remove_file(folder.summary());
    Ok(())
}

/// What ties an Active to the learners that replay it: the batches it trains on (their hashes
/// after each update) and its world model after each update for its Tandem_sameWM twins; and a
/// twin's follower of that world model.
fn replay_links(
    config: &Config,
    id: &str,
    parts: &Parts,
    folder: &Folder,
    transport: &Transport,
    agent: &Agent,
) -> anyhow::Result<(Option<HashLog>, Option<WmPublisher>, Option<WmFollower>)> {
    let hash_log = parts.records().then(|| HashLog::append_after(folder.hashes(), agent.updates())).transpose()?;
    let wm_publisher = match (parts.records(), config.learner.world_model_readers) {
        (true, n) if n > 0 => Some(WmPublisher::create(transport, id, n, agent)?),
        _ => None,
    };
    let wm_follower = match (&parts.twin, &parts.active) {
        (Some(twin), Some(active)) => Some(WmFollower::connect(transport, twin, active.clone(), agent)?),
        _ => None,
    };
    Ok((hash_log, wm_publisher, wm_follower))
}

/// Lines a killed run wrote after its checkpoint (`resumed`: the counters saved with it), or
/// with none all of them, are set aside in `metrics.jsonl.after-<updates>`: the curve goes on
/// from the checkpoint once, not twice.
fn set_aside_unsaved_lines(folder: &Folder, resumed: Option<&RunState>, updates: u64) -> anyhow::Result<()> {
    let (done_steps, next_eval) = resumed.map_or((0, 0), |s| (s.env_steps, s.next_eval));
    let gone = keep_jsonl(&folder.metrics(), &format!("after-{updates}"), |l| match l {
        MetricsLine::Eval(e) => resumed.is_some() && e.env_steps < next_eval,
        other => resumed.is_some() && other.env_steps() <= done_steps,
    })?;
    if gone > 0 {
        tracing::warn!(
            lines = gone,
            updates,
            "metrics.jsonl: lines written after the checkpoint (by a run that was killed) are set aside in metrics.jsonl.after-<updates>"
        );
    }
    Ok(())
}

impl Parts {
    /// The Active's history: kept by a resumed Active (`saved`), drawn anew at update 0 (a
    /// Tandem's is the Active's it replays, from the Active's run.json). One recording per
    /// history: a Tandem never replays a batch of a history that is gone.
    fn start_history(&mut self, id: &str, saved: u64) {
        self.info.history = match saved {
            0 => fresh_history(id),
            h => h,
        };
        let recording = format!("{id}-{:016x}", self.info.history);
        self.info.recording = Some(recording.clone());
        self.source = BatchSource::Record { dataset: self.info.dataset.clone(), recording };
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
    if let (Some(dir), true) = (&resume_from, matches!(parts.source, BatchSource::Replay { .. })) {
        let ours = saved_state(dir, folder)?.history;
        if other_history(ours, parts.info.history) {
            tracing::warn!("{}", set_aside_history(folder, id, ours, parts.info.history)?);
            resume_from = None;
        }
    }
    if resume_from.is_none() {
        if let Some(stopped) = folder.stopped()? {
            refuse!(
                "{} is missing, but {} says this learner stopped at update {} (a stop writes its checkpoint first): restore checkpoint/ \
                 (or .checkpoint.previous) from a backup, or move the folder {} aside to start this learner over deliberately",
                folder.checkpoint().display(),
                folder.summary().display(),
                stopped.updates,
                folder.dir.display()
            );
        }
        if let Some(mark) = folder.last_checkpointed()? {
            refuse!(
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
pub(super) fn other_history(ours: u64, now: u64) -> bool {
    ours != 0 && now != 0 && ours != now
}

/// The counters saved with the checkpoint in `dir` (older folders kept them in `state.json`).
pub(super) fn saved_state(dir: &std::path::Path, folder: &Folder) -> anyhow::Result<RunState> {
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

pub(super) fn optimizer(config: &Config) -> crate::optim::LaPropConfig {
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
pub(super) fn dataset_meta(run_dir: &std::path::Path, name: &str) -> anyhow::Result<proto::files::DatasetMeta> {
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
