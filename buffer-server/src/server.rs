//! The buffer-server's event loop: control requests, stream handshakes, ingest, durability.
//!
//! One thread, woken through the process inbox. Each turn: answer control requests, advance
//! handshakes, drain every actor's step stream into its dataset, and write full chunks. A step
//! counts as acknowledged once its chunk is written (and fsynced under the `chunk` policy).
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Duration;

use std::time::Instant;

use proto::config::{Config, FsyncPolicy};
use proto::control::{self, ActorRegistration, BatchMode, BatchReady, BatchRequest, ErrorCode, ErrorReply, ObsSpec, Reply, Request};
use proto::names::services;
use proto::transport::{ControlCall, ControlServer, PendingReader, Polled, StreamOptions, StreamReader, StreamWriter, Transport, TransportError};
use proto::wire::{self, step_flags, BatchLayout, BatchMeta, PayloadKind, StepView};

use crate::batch::Pool;
use crate::index::{Index, SegmentMaps};
use crate::leases::{EndReason, LeaseBook, Refusal};
use crate::metrics::BufferMetrics;
use crate::recording::{RecordedWindow, Recording, RecordingMeta};
use crate::sampler::{RatioLimiter, WindowSampler, WindowStart};
use crate::store::{DatasetMeta, DatasetWriter, MetaFile, ProducingRun, StoreError};
use crate::summary::{self, DatasetSummary};
use crate::views::{self, View, VIEW_NAMES};

/// Why the server stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(30);
/// Frames drained from one stream per turn, so control requests are never starved.
const DRAIN_PER_TURN: usize = 4096;
/// How long after a dataset's last train lease ended its open chunk is written: the steps the
/// actor published before the end are drained by then. An offline learner's budget counts every
/// step the online learner trained with; a partial chunk that waited to fill would hide them.
const FLUSH_AFTER: Duration = Duration::from_millis(200);

struct Dataset {
    dir: PathBuf,
    meta: DatasetMeta,
    writer: DatasetWriter,
    /// Next per-slot sequence number stored, per (source, slot), so a restarted actor continues.
    next_seq: HashMap<(u16, u32), u64>,
    /// Where every written step lies, for sampling.
    index: Index,
    maps: SegmentMaps,
    /// When `meta.json` was last rewritten with the current counts.
    meta_saved: Instant,
}

impl Dataset {
    /// Copies the index's counts into the metadata and rewrites `meta.json`.
    fn save_meta(&mut self) -> Result<(), StoreError> {
        self.meta.steps = self.index.len;
        self.meta.episodes = self.index.episodes;
        for (s, &(source, slot)) in self.index.streams.iter().enumerate() {
            let n = self.index.stream_len(s);
            if n > 0 {
                let next = self.index.seq(s, n - 1) + 1;
                let e = self.meta.next_seq.entry(crate::store::slot_key(source, slot)).or_insert(0);
                *e = (*e).max(next);
            }
        }
        self.meta_saved = Instant::now();
        self.meta.save(&self.dir)
    }
}

/// `meta.json`'s counts are rewritten at most this often while chunks are written.
const META_SAVE_EVERY: Duration = Duration::from_secs(1);

/// What the server keeps per learner that asks for batches.
struct LearnerBatches {
    /// The learner's batch stream, created at its first request.
    writer: Option<StreamWriter>,
    sampler: WindowSampler,
    /// Running hash of the batch contents this learner received, in order.
    running_hash: u64,
    /// Sampled (or recorded) batches served, for the train-ratio limiter.
    sampled: u64,
}

impl LearnerBatches {
    /// A learner's state before its first batch: its sampler seeded from the experiment's seed and
    /// the learner's name.
    fn new(experiment_seed: u64, learner: &str) -> Self {
        let seed = experiment_seed ^ wire::batch_hash(wire::HASH_START, learner.as_bytes());
        Self { writer: None, sampler: WindowSampler::new(seed), running_hash: wire::HASH_START, sampled: 0 }
    }
}

/// A replay request for a batch that is not recorded yet.
struct Parked {
    call: ControlCall,
    id: u64,
    request: BatchRequest,
    deadline: Instant,
}

enum ActorStream {
    Connecting(PendingReader),
    Reading(StreamReader),
}

struct Actor {
    registration: ActorRegistration,
    source: u16,
    stream: Option<ActorStream>,
    /// Next expected per-slot sequence number.
    next_seq: Vec<u64>,
    /// Per slot, one past the highest durable sequence number.
    acknowledged: Vec<u64>,
}

/// The server's state.
pub struct BufferServer {
    config: Config,
    transport: Transport,
    control: ControlServer,
    datasets: HashMap<String, Dataset>,
    actors: HashMap<String, Actor>,
    learners: HashMap<String, LearnerBatches>,
    recordings: HashMap<String, Recording>,
    parked: Vec<Parked>,
    leases: LeaseBook,
    /// Datasets whose last train lease ended, and when: their open chunk is written once the
    /// steps in flight have been drained ([`FLUSH_AFTER`]).
    to_flush: HashMap<String, Instant>,
    metrics: BufferMetrics,
    /// [`proto::names::run_dir_identity`] of the run folder, taken at the first request that
    /// names one (the folder exists by then).
    run_identity: std::cell::OnceCell<String>,
}

use proto::names::valid_name;

fn error(code: ErrorCode, message: impl Into<String>) -> Reply {
    Reply::Error(ErrorReply { code, message: message.into() })
}

impl BufferServer {
    pub fn open(config: Config, metrics: BufferMetrics) -> Result<Self, ServerError> {
        let ns = config.experiment.namespace();
        let transport = Transport::open(&ns, services::BUFFER_SERVER_PROCESS)?;
        let control = ControlServer::create(&transport, &ns.service(services::BUFFER_CONTROL))?;
        Ok(Self {
            transport,
            control,
            datasets: HashMap::new(),
            actors: HashMap::new(),
            learners: HashMap::new(),
            recordings: HashMap::new(),
            parked: Vec::new(),
            to_flush: HashMap::new(),
            leases: LeaseBook::new(Duration::from_millis(config.buffer.lease_timeout_ms)),
            config,
            metrics,
            run_identity: std::cell::OnceCell::new(),
        })
    }

    /// A refusal when `request` comes from a process of another run folder: an actor or learner
    /// started with this server's namespace but another `experiment.run_dir` would otherwise
    /// store into, or train on, another experiment's data.
    fn foreign_run(&self, request: &Request) -> Option<Reply> {
        let (who, theirs) = match request {
            Request::RegisterActor(reg) => (format!("actor {:?}", reg.actor), &reg.run_dir),
            Request::Lease(req) => (format!("learner {:?}", req.learner), &req.run_dir),
            Request::OpenBatches { learner, run_dir, .. } => (format!("learner {learner:?}"), run_dir),
            _ => return None,
        };
        let ours = self.run_identity.get_or_init(|| proto::names::run_dir_identity(&self.config.experiment.run_dir));
        if theirs == ours {
            return None;
        }
        let ns = self.transport.namespace();
        let theirs = if theirs.is_empty() { "no run folder (a process of an older build?)".to_owned() } else { format!("run folder {theirs}") };
        Some(error(
            ErrorCode::WrongRunDir,
            format!(
                "{who} names {theirs}, but this buffer-server of namespace \"{ns}\" serves run folder {ours}: two experiments share the namespace; \
                 give each its own experiment.namespace, or start the {} with experiment.run_dir = {ours:?}",
                if who.starts_with("actor") { "actor" } else { "learner" }
            ),
        ))
    }

    fn datasets_dir(&self) -> PathBuf {
        self.config.experiment.run_dir.join("datasets")
    }

    /// Serves until SIGINT/SIGTERM, then makes everything durable and returns the stored summaries.
    pub fn serve(self) -> Result<Vec<DatasetSummary>, ServerError> {
        self.serve_until(|| false)
    }

    /// [`Self::serve`], also stopping when `stop` returns true (checked every turn and at least
    /// every 100 ms): how a benchmark runs the server in a thread.
    pub fn serve_until(mut self, stop: impl Fn() -> bool) -> Result<Vec<DatasetSummary>, ServerError> {
        let ns = self.transport.namespace().clone();
        proto::control::ServerStopped::clear(&ns);
        self.serve_turns(stop).inspect_err(|e| {
            // Left before our transport closes, so a client that sees us gone can read why (the
            // run folder's disk may be the reason: this file is in shared memory).
            let _ = proto::control::ServerStopped::now(e.to_string()).write(&ns);
        })
    }

    fn serve_turns(&mut self, stop: impl Fn() -> bool) -> Result<Vec<DatasetSummary>, ServerError> {
        tracing::info!(namespace = %self.transport.namespace(), run_dir = %self.config.experiment.run_dir.display(), "buffer-server serving");
        while !self.transport.termination_requested() && !stop() {
            let busy = self.turn()?;
            if !busy {
                self.transport.wait(Duration::from_millis(100))?;
            }
        }
        tracing::info!("termination requested: draining streams and syncing datasets");
        let names: Vec<String> = self.actors.keys().cloned().collect();
        for name in &names {
            self.drain_actor(name, usize::MAX)?;
        }
        self.sync_all()?;
        let mut out = Vec::new();
        let mut names: Vec<&String> = self.datasets.keys().collect();
        names.sort();
        for name in names {
            out.push(summary::summarize(&self.datasets[name].dir)?);
        }
        Ok(out)
    }

    /// One turn of the loop; returns whether there was anything to do.
    fn turn(&mut self) -> Result<bool, ServerError> {
        let mut busy = false;
        let names: Vec<String> = self.actors.keys().cloned().collect();
        for name in &names {
            busy |= self.advance_handshake(name)?;
        }
        while let Some(call) = self.control.try_recv()? {
            busy = true;
            let (id, request) = match call.body().map(control::decode::<Request>) {
                Some(Ok(envelope)) => (envelope.id, envelope.body),
                Some(Err(e)) => {
                    self.answer(call, 0, error(ErrorCode::Malformed, format!("could not decode the request: {e}")))?;
                    continue;
                }
                None => {
                    self.answer(call, 0, error(ErrorCode::Malformed, "request framing is broken (no inbox prefix)"))?;
                    continue;
                }
            };
            if let Request::Batch(req) = request {
                self.batch(call, id, req)?;
                continue;
            }
            let reply = self.handle(request)?;
            self.answer(call, id, reply)?;
        }
        for learner in self.learners.values_mut() {
            if let Some(w) = &mut learner.writer {
                busy |= w.accept_readers(&self.transport)? > 0;
            }
        }
        busy |= self.serve_parked()?;
        let ended = self.leases.expire(Instant::now());
        busy |= !ended.is_empty();
        self.lease_ends(&ended);
        // Actors registered by the requests above are still connecting; unregistered ones are gone.
        for name in &names {
            busy |= self.drain_actor(name, DRAIN_PER_TURN)? > 0;
        }
        busy |= self.flush_ended()?;
        Ok(busy)
    }

    /// Writes the open chunk of every dataset whose train leases all ended [`FLUSH_AFTER`] ago.
    fn flush_ended(&mut self) -> Result<bool, ServerError> {
        let now = Instant::now();
        for dataset in self.leases.take_ended_train() {
            self.to_flush.insert(dataset, now);
        }
        let due: Vec<String> = self.to_flush.iter().filter(|(_, t)| now.duration_since(**t) >= FLUSH_AFTER).map(|(d, _)| d.clone()).collect();
        for dataset in &due {
            self.to_flush.remove(dataset);
            if self.leases.trains_into(dataset) {
                continue;
            }
            let buffered = self.datasets.get(dataset).map_or(0, |d| d.writer.buffered());
            if buffered > 0 {
                self.write_chunk(dataset, self.config.buffer.fsync != FsyncPolicy::Never)?;
                if let Some(ds) = self.datasets.get_mut(dataset) {
                    ds.save_meta()?;
                }
                tracing::info!(dataset, steps = buffered, "the dataset's train leases ended: its open chunk is written");
            }
        }
        Ok(!due.is_empty())
    }

    /// Writes the producing regime into a dataset's metadata (the first one stays; a second
    /// regime storing into the same dataset is logged).
    fn record_regime(&mut self, dataset: &str, regime: proto::regime::Regime) -> Result<(), ServerError> {
        let Some(ds) = self.datasets.get_mut(dataset) else { return Ok(()) };
        match &ds.meta.regime {
            None => {
                ds.meta.regime = Some(regime);
                ds.meta.save(&ds.dir)?;
            }
            Some(r) if *r != regime => {
                tracing::warn!(dataset, first = %r, now = %regime, "a second regime stores into this dataset; the metadata keeps the first")
            }
            Some(_) => {}
        }
        Ok(())
    }

    /// Counts and logs leases that ended other than by a release.
    fn lease_ends(&mut self, ended: &[(u64, EndReason)]) {
        for (lease, reason) in ended {
            tracing::warn!(lease, reason = reason.label(), "lease ended");
            self.metrics.lease_ends.with_label_values(&[reason.label()]).inc();
        }
        if !ended.is_empty() {
            self.update_lease_gauges();
        }
    }

    /// A lease request: a learner restarted under its id first loses its predecessor's leases.
    fn lease_request(&mut self, req: &proto::control::LeaseRequest) -> Result<proto::control::LeaseGrant, Refusal> {
        let ended = self.leases.instance(&req.learner, req.instance);
        self.lease_ends(&ended);
        self.leases.request(req, Instant::now())
    }

    fn update_lease_gauges(&self) {
        let (train, eval) = self.leases.held_slots();
        self.metrics.leases_held.with_label_values(&["train"]).set(train as i64);
        self.metrics.leases_held.with_label_values(&["eval"]).set(eval as i64);
    }

    /// Sends a reply, counting and logging errors.
    fn answer(&mut self, call: ControlCall, id: u64, reply: Reply) -> Result<(), ServerError> {
        if let Some(e) = reply.as_error().filter(|e| e.code != ErrorCode::NoSlots) {
            self.metrics.control_errors.inc();
            tracing::warn!(code = ?e.code, message = %e.message, "control request refused");
        }
        self.deliver(call, id, &reply);
        Ok(())
    }

    /// Sends a control reply. A reply iceoryx2 cannot loan or send is logged and counted, and the
    /// server serves on. (A reply to a client killed while its request was parked is not such a
    /// case: it is sent without error; tests/tests/corruption.rs checks the server survives it.)
    fn deliver(&self, call: ControlCall, id: u64, reply: &Reply) {
        if let Err(e) = call.reply(&self.transport, &control::encode(id, reply)) {
            self.metrics.control_errors.inc();
            tracing::warn!(error = %e, "a control reply could not be delivered (its client is gone?); serving on");
        }
    }

    fn handle(&mut self, request: Request) -> Result<Reply, ServerError> {
        if let Some(refusal) = self.foreign_run(&request) {
            return Ok(refusal);
        }
        Ok(match request {
            Request::Ping => Reply::Pong,
            Request::RegisterActor(reg) => self.register(reg)?,
            Request::UnregisterActor { actor, published } => self.unregister(&actor, &published)?,
            Request::Lease(req) => match self.lease_request(&req) {
                Ok(mut grant) => {
                    self.metrics.lease_grants.inc();
                    if let (proto::control::LeaseMode::Train { dataset }, Some(regime)) = (&req.mode, &req.regime) {
                        self.record_regime(dataset, *regime)?;
                    }
                    if let proto::control::LeaseMode::Train { dataset } = &req.mode {
                        grant.dataset_steps = self.datasets.get(dataset).map(|d| d.index.len + d.writer.buffered() as u64);
                    }
                    tracing::info!(learner = %req.learner, lease = grant.lease_id, actor = %grant.actor, slots = ?grant.slots, mode = ?req.mode, amount = ?req.amount, "lease granted");
                    self.update_lease_gauges();
                    Reply::LeaseGrant(grant)
                }
                Err(Refusal::NoSlots(why)) => {
                    // Not an error worth a warning: the learner asks again.
                    self.metrics.lease_refusals.inc();
                    return Ok(Reply::Error(ErrorReply { code: ErrorCode::NoSlots, message: why }));
                }
                Err(Refusal::Invalid(why)) => error(ErrorCode::Malformed, format!("lease request of learner {:?}: {why}", req.learner)),
            },
            Request::LeaseRelease { lease_id } => {
                if self.leases.release(lease_id) {
                    tracing::info!(lease = lease_id, "lease released");
                    self.metrics.lease_ends.with_label_values(&[EndReason::Released.label()]).inc();
                    self.update_lease_gauges();
                }
                // Releasing twice (holder and actor both) is fine.
                Reply::LeaseReleased { lease_id }
            }
            Request::Heartbeat { learner, instance } => {
                let ended = self.leases.instance(&learner, instance);
                self.lease_ends(&ended);
                Reply::HeartbeatOk { leases: self.leases.heartbeat(&learner, Instant::now()) }
            }
            Request::ActorPoll { actor } => match self.leases.poll(&actor, Instant::now()) {
                Some(leases) => Reply::Assignments { leases },
                None => error(ErrorCode::UnknownActor, format!("actor {actor:?} is not registered as leasable; register (again) with `leasable: true`")),
            },
            Request::OpenBatches { learner, running_hash, .. } => self.open_batches(&learner, running_hash)?,
            Request::Acknowledged { actor } => match self.actors.get(&actor) {
                Some(a) => Reply::Acknowledged { actor, acknowledged: a.acknowledged.clone() },
                None => error(ErrorCode::UnknownActor, format!("actor {actor:?} is not registered")),
            },
            Request::Batch(_) => unreachable!("batch requests are answered by `batch`"),
        })
    }

    fn register(&mut self, reg: ActorRegistration) -> Result<Reply, ServerError> {
        if !valid_name(&reg.actor) || !valid_name(&reg.dataset) {
            return Ok(error(
                ErrorCode::Malformed,
                format!("actor {:?} / dataset {:?}: names must be 1-64 characters of a-z, A-Z, 0-9, '_' or '-'", reg.actor, reg.dataset),
            ));
        }
        if !self.datasets.contains_key(&reg.dataset) {
            let fresh = DatasetMeta {
                name: reg.dataset.clone(),
                env: reg.env.clone(),
                obs: reg.obs.clone(),
                action: reg.action.clone(),
                sources: vec![],
                render: reg.render.clone(),
                run: ProducingRun { namespace: self.transport.namespace().to_string(), run_dir: self.config.experiment.run_dir.display().to_string() },
                regime: None,
                steps: 0,
                episodes: 0,
                next_seq: Default::default(),
            };
            if let Err(e) = self.open_dataset(&reg.dataset, Some(fresh)) {
                // A damaged dataset is refused to its producer; the server serves on.
                tracing::error!(dataset = %reg.dataset, actor = %reg.actor, error = %e, "cannot open the dataset");
                return Ok(error(ErrorCode::UnknownDataset, format!("dataset {:?}: {e}", reg.dataset)));
            }
        }
        let ds = self.datasets.get_mut(&reg.dataset).expect("inserted above");
        let images = matches!(reg.obs, ObsSpec::Image { .. });
        if ds.meta.env != reg.env || ds.meta.obs != reg.obs || ds.meta.action != reg.action || (images && ds.meta.render != reg.render) {
            return Ok(error(
                ErrorCode::UnknownDataset,
                format!(
                    "dataset {:?} holds {} {:?} data (render {:?}); actor {:?} produces {} {:?} (render {:?}): use another dataset name",
                    reg.dataset, ds.meta.env, ds.meta.obs, ds.meta.render, reg.actor, reg.env, reg.obs, reg.render
                ),
            ));
        }
        let source = match ds.meta.sources.iter().position(|s| s == &reg.actor) {
            Some(i) => i,
            None => {
                ds.meta.sources.push(reg.actor.clone());
                ds.save_meta()?;
                ds.meta.sources.len() - 1
            }
        } as u16;
        let ds = &self.datasets[&reg.dataset];
        let ns = self.transport.namespace().clone();
        let service = ns.service(&services::actor_steps(&reg.actor));
        let pending = PendingReader::start(&self.transport, &service, &services::actor_process(&reg.actor), &StreamOptions::default(), HANDSHAKE_TIMEOUT)?;
        if self.actors.contains_key(&reg.actor) {
            tracing::warn!(actor = %reg.actor, "actor registered again (restarted?): reconnecting its stream");
        }
        let slots = reg.slots as usize;
        let dataset = reg.dataset.clone();
        let next_seq: Vec<u64> = (0..reg.slots).map(|slot| ds.next_seq.get(&(source, slot)).copied().unwrap_or(0)).collect();
        self.actors.insert(
            reg.actor.clone(),
            Actor {
                registration: reg.clone(),
                source,
                stream: Some(ActorStream::Connecting(pending)),
                next_seq: next_seq.clone(),
                acknowledged: next_seq.clone(),
            },
        );
        self.metrics.actors.set(self.actors.len() as i64);
        if reg.leasable {
            let ended = self.leases.add_actor(&reg, Instant::now());
            self.lease_ends(&ended);
        }
        tracing::info!(actor = %reg.actor, slots, env = %reg.env, dataset = %dataset, leasable = reg.leasable, "actor registered");
        Ok(Reply::Registered { actor: reg.actor, dataset, next_seq })
    }

    fn unregister(&mut self, actor: &str, published: &[u64]) -> Result<Reply, ServerError> {
        if !self.actors.contains_key(actor) {
            return Ok(error(ErrorCode::UnknownActor, format!("actor {actor:?} is not registered")));
        }
        // The actor published only after its handshake was answered, so the welcome is waiting for
        // us even if this turn has not polled it yet: finish the handshake first.
        let deadline = std::time::Instant::now() + HANDSHAKE_TIMEOUT;
        while matches!(self.actors.get(actor).and_then(|a| a.stream.as_ref()), Some(ActorStream::Connecting(_))) {
            if std::time::Instant::now() > deadline {
                break;
            }
            if !self.advance_handshake(actor)? {
                self.transport.wait(Duration::from_millis(10))?;
            }
        }
        if !self.actors.contains_key(actor) {
            return Ok(error(ErrorCode::UnknownActor, format!("actor {actor:?}: its step stream failed before it unregistered")));
        }
        // Everything the actor published before asking is already in our stream buffer.
        self.drain_actor(actor, usize::MAX)?;
        let Some(dataset) = self.actors.get(actor).map(|a| a.registration.dataset.clone()) else {
            return Ok(error(ErrorCode::UnknownActor, format!("actor {actor:?}: its step stream failed while draining")));
        };
        let sync = self.config.buffer.fsync != FsyncPolicy::Never;
        self.write_chunk(&dataset, sync)?;
        if let Some(ds) = self.datasets.get_mut(&dataset) {
            ds.save_meta()?;
        }
        let a = self.actors.remove(actor).expect("checked above");
        self.metrics.actors.set(self.actors.len() as i64);
        let ended = self.leases.remove_actor(actor);
        self.lease_ends(&ended);
        if a.acknowledged.as_slice() != published {
            tracing::error!(actor, ?published, acknowledged = ?a.acknowledged, "actor published steps that were not stored");
        }
        tracing::info!(actor, acknowledged = ?a.acknowledged, "actor unregistered");
        Ok(Reply::Unregistered { actor: actor.to_owned(), acknowledged: a.acknowledged })
    }

    fn advance_handshake(&mut self, name: &str) -> Result<bool, ServerError> {
        let actor = self.actors.get_mut(name).expect("caller iterates registered actors");
        let Some(ActorStream::Connecting(_)) = &actor.stream else { return Ok(false) };
        let Some(ActorStream::Connecting(pending)) = actor.stream.take() else { unreachable!() };
        match pending.poll(&self.transport) {
            Ok(Polled::Ready(reader)) => {
                tracing::info!(actor = name, first = reader.first_promised(), "step stream connected");
                actor.stream = Some(ActorStream::Reading(reader));
                Ok(true)
            }
            Ok(Polled::Pending(p)) => {
                actor.stream = Some(ActorStream::Connecting(p));
                Ok(false)
            }
            Err(e) => {
                tracing::error!(actor = name, error = %e, "step stream handshake failed; dropping the actor");
                self.actors.remove(name);
                self.metrics.actors.set(self.actors.len() as i64);
                let ended = self.leases.remove_actor(name);
                self.lease_ends(&ended);
                Ok(true)
            }
        }
    }

    /// Moves up to `limit` frames of one actor's stream into its dataset, writing chunks as they
    /// fill. Returns frames handled. A broken stream drops the actor (logged); the server goes on.
    fn drain_actor(&mut self, name: &str, limit: usize) -> Result<usize, ServerError> {
        let mut handled = 0;
        while handled < limit {
            let (n, full) = match self.drain_until_full(name, limit - handled) {
                Ok(v) => v,
                Err(ServerError::Store(e)) => return Err(e.into()),
                Err(e) => {
                    tracing::error!(actor = name, error = %e, "step stream failed; dropping the actor");
                    self.actors.remove(name);
                    self.metrics.actors.set(self.actors.len() as i64);
                    let ended = self.leases.remove_actor(name);
                    self.lease_ends(&ended);
                    return Ok(handled);
                }
            };
            handled += n;
            if !full {
                break;
            }
            let dataset = self.actors[name].registration.dataset.clone();
            self.write_chunk(&dataset, false)?;
        }
        Ok(handled)
    }

    /// Appends frames until the chunk is full, the stream is empty or `limit` is reached.
    /// Returns (frames handled, chunk full).
    /// A failed stream is a [`ServerError::Transport`]; failed storage a [`ServerError::Store`].
    fn drain_until_full(&mut self, name: &str, limit: usize) -> Result<(usize, bool), ServerError> {
        let Some(actor) = self.actors.get_mut(name) else { return Ok((0, false)) };
        let Some(ActorStream::Reading(reader)) = &mut actor.stream else { return Ok((0, false)) };
        let ds = self.datasets.get_mut(&actor.registration.dataset).expect("registered actors have a dataset");
        let mut handled = 0;
        while handled < limit {
            let Some(frame) = reader.try_recv()? else { break };
            handled += 1;
            let header = *frame.header();
            let step = match (header.validate(frame.payload().len()), StepView::decode(frame.payload())) {
                (Ok(PayloadKind::Step), Ok(step)) if (step.meta.slot as usize) < actor.next_seq.len() => step,
                (kind, step) => {
                    self.metrics.invalid.inc();
                    tracing::warn!(actor = name, ?kind, step = ?step.err(), "dropped a record that is not a valid step of this actor");
                    continue;
                }
            };
            if step.meta.flags & step_flags::EVAL != 0 {
                self.metrics.eval_skipped.inc();
                continue;
            }
            let slot = step.meta.slot as usize;
            let expected = actor.next_seq[slot];
            if header.seq < expected {
                self.metrics.duplicates.inc();
                tracing::warn!(actor = name, slot, seq = header.seq, expected, "dropped a duplicate step");
                continue;
            }
            if header.seq > expected {
                self.metrics.gaps.inc_by(header.seq - expected);
                tracing::error!(actor = name, slot, seq = header.seq, expected, "gap in a slot's steps");
            }
            actor.next_seq[slot] = header.seq + 1;
            ds.next_seq.insert((actor.source, slot as u32), header.seq + 1);
            self.metrics.received.inc();
            if ds.writer.append(actor.source, slot as u32, &header, frame.payload())? {
                return Ok((handled, true));
            }
        }
        Ok((handled, false))
    }

    /// Writes the dataset's buffered chunk and acknowledges its records.
    fn write_chunk(&mut self, dataset: &str, durable: bool) -> Result<(), ServerError> {
        let Some(ds) = self.datasets.get_mut(dataset) else { return Ok(()) };
        let durable = durable || self.config.buffer.fsync == FsyncPolicy::Chunk;
        let written = ds.writer.write_chunk(durable)?;
        if !written.is_empty() {
            ds.index.add(&written);
            if ds.meta_saved.elapsed() >= META_SAVE_EVERY {
                ds.save_meta()?;
            }
            self.metrics.acknowledged.inc_by(written.len() as u64);
            self.metrics.dataset_steps.with_label_values(&[dataset]).set(ds.index.len as i64);
            // The written records say which producer slots are now durable up to which seq.
            for a in self.actors.values_mut().filter(|a| a.registration.dataset == dataset) {
                for r in written.iter().filter(|r| r.source == a.source) {
                    if let Some(ack) = a.acknowledged.get_mut(r.slot as usize) {
                        *ack = (*ack).max(r.seq + 1);
                    }
                }
            }
        }
        Ok(())
    }

    /// Opens the dataset folder `name` (creating it with `fresh` metadata if given and absent),
    /// truncating a torn tail and indexing what it holds. Returns false if it does not exist and
    /// no `fresh` metadata was given.
    fn open_dataset(&mut self, name: &str, fresh: Option<DatasetMeta>) -> Result<bool, ServerError> {
        let dir = self.datasets_dir().join(name);
        let mut meta = match (DatasetMeta::load(&dir)?, fresh) {
            (Some(meta), _) => meta,
            (None, fresh) => {
                match crate::store::orphaned_segments(&dir)? {
                    Some(records) if records > 0 => {
                        return Err(StoreError::Meta {
                            path: dir.join("meta.json"),
                            detail: format!(
                                "missing, but the folder's segments hold {records} records: the dataset is damaged and is not used; \
                                 restore its meta.json (e.g. from a backup), or move the folder out of {} to start a new dataset of that name",
                                self.datasets_dir().display()
                            ),
                        }
                        .into());
                    }
                    // A folder an older version left half-created holds no records.
                    Some(_) => std::fs::remove_dir_all(&dir).map_err(|source| StoreError::Io { path: dir.clone(), source })?,
                    None => {}
                }
                let Some(fresh) = fresh else { return Ok(false) };
                crate::store::create_dataset(&dir, &fresh)?;
                fresh
            }
        };
        let new_segment = self.config.buffer.on_damage == "new_segment";
        let (index, damaged, unindexed) = Index::load_checked(&dir)?;
        if let Some((path, damage)) = damaged.first().filter(|_| !new_segment) {
            return Err(StoreError::Damaged { path: path.clone(), detail: crate::store::describe_damage(damage) }.into());
        }
        if index.len < meta.steps {
            // Steps its meta.json counted are not in the segments (a segment deleted or emptied, or
            // damaged): loss is never taken for a clean dataset.
            let detail = format!(
                "meta.json counted {} steps, the segments hold {} ({} missing: a segment deleted, emptied or damaged)",
                meta.steps,
                index.len,
                meta.steps - index.len
            );
            if !new_segment {
                return Err(StoreError::Meta {
                    path: dir.join("meta.json"),
                    detail: format!(
                        "{detail}; the dataset is not used: restore the segments, or set buffer.on_damage = \"new_segment\" to go on with what is there"
                    ),
                }
                .into());
            }
            tracing::error!(dataset = name, %detail, "going on with what the segments hold (buffer.on_damage = new_segment)");
        }
        // Nothing is written before the checks above: a refused dataset stays as it was.
        let (mut writer, report) = DatasetWriter::open_with(&dir, self.config.buffer.chunk_steps, self.config.buffer.fsync, new_segment)?;
        writer.set_segment_bytes(self.config.buffer.segment_kib * 1024);
        let mut next_seq = HashMap::new();
        for (s, key) in index.streams.iter().enumerate() {
            let n = index.stream_len(s);
            if n > 0 {
                next_seq.insert(*key, index.seq(s, n - 1) + 1);
            }
        }
        // Never below what was stored before (steps lost from the segments become a gap).
        for (key, &high) in &meta.next_seq {
            let Some((source, slot)) = crate::store::parse_slot_key(key) else { continue };
            let e = next_seq.entry((source, slot)).or_insert(0);
            if *e < high {
                tracing::warn!(dataset = name, source, slot, stored = *e, before = high, "slot continues from its earlier high-water mark: steps are missing");
                *e = high;
            }
        }
        tracing::info!(
            dataset = name,
            torn = report.torn_tail_bytes,
            stored = index.len,
            index_files_read = unindexed.read,
            segments_scanned = unindexed.scanned() + 1,
            "opened dataset"
        );
        unindexed.write();
        let mut maps = SegmentMaps::new(&dir);
        check_identity(&dir, name, &meta, &index, &mut maps, &self.config.experiment.run_dir, &self.transport.namespace().to_string())?;
        self.metrics.dataset_steps.with_label_values(&[name]).set(index.len as i64);
        // The segments are the truth: counts a killed server did not get to save are corrected here.
        let stale = (meta.steps, meta.episodes) != (index.len, index.episodes);
        (meta.steps, meta.episodes) = (index.len, index.episodes);
        let mut ds = Dataset { dir, meta, writer, next_seq, index, maps, meta_saved: Instant::now() };
        if stale {
            ds.save_meta()?;
        }
        self.datasets.insert(name.to_owned(), ds);
        Ok(true)
    }

    /// [`BufferServer::try_batch`], with damaged storage (a dataset, a recording) answered as an error
    /// naming it: the server serves on.
    fn batch_outcome(&mut self, req: &BatchRequest) -> Result<BatchOutcome, ServerError> {
        match self.try_batch(req) {
            Err(ServerError::Store(e)) => {
                tracing::error!(learner = %req.learner, error = %e, "a batch request met damaged storage");
                Ok(BatchOutcome::Ready(error(ErrorCode::Internal, e.to_string())))
            }
            other => other,
        }
    }

    /// Answers a batch request now, or parks a replay of a batch not yet recorded.
    fn batch(&mut self, call: ControlCall, id: u64, request: BatchRequest) -> Result<(), ServerError> {
        match self.batch_outcome(&request)? {
            BatchOutcome::Ready(reply) => self.answer(call, id, reply),
            BatchOutcome::NotYet(_) => {
                let deadline = Instant::now() + Duration::from_millis(request.timeout_ms);
                self.parked.push(Parked { call, id, request, deadline });
                Ok(())
            }
        }
    }

    /// Serves parked replays whose batch exists now, and times out the others.
    fn serve_parked(&mut self) -> Result<bool, ServerError> {
        let mut served = false;
        for p in std::mem::take(&mut self.parked) {
            match self.batch_outcome(&p.request)? {
                BatchOutcome::Ready(reply) => {
                    served = true;
                    self.answer(p.call, p.id, reply)?;
                }
                BatchOutcome::NotYet(why) if Instant::now() >= p.deadline => {
                    served = true;
                    let msg = format!("{why}, still after {} ms", p.request.timeout_ms);
                    // Not a fault: the limiter (or a replay of a batch not recorded yet) asks the
                    // learner to come back later.
                    tracing::debug!(learner = %p.request.learner, %msg, "batch not ready");
                    self.metrics.batch_not_ready.inc();
                    self.deliver(p.call, p.id, &error(ErrorCode::Timeout, msg));
                }
                BatchOutcome::NotYet(_) => self.parked.push(p),
            }
        }
        Ok(served)
    }

    /// A batch request in phases: where its windows come from ([`BufferServer::batch_source`]),
    /// which windows ([`choose_windows`]), the recording entry they will be ([`record_entry`]),
    /// every step checked, then the batch written into the learner's stream and, once it is
    /// delivered, recorded.
    fn try_batch(&mut self, req: &BatchRequest) -> Result<BatchOutcome, ServerError> {
        let started = Instant::now();
        let fail = |code, msg: String| Ok(BatchOutcome::Ready(error(code, msg)));
        let src = match self.batch_source(req)? {
            Ok(src) => src,
            Err(now) => return Ok(now),
        };
        let (ds, mut ov) = source_datasets(&mut self.datasets, &src);
        let seed = self.config.experiment.seed;
        let learner = self.learners.entry(req.learner.clone()).or_insert_with(|| LearnerBatches::new(seed, &req.learner));
        let windows = match choose_windows(&self.config, &self.recordings, learner, req, &src, ds, ov.as_deref()) {
            Ok(w) => w,
            Err(now) => return Ok(now),
        };
        // Nothing is recorded for a learner that cannot receive the batch.
        if learner.writer.as_ref().is_none_or(|w| w.readers().is_empty()) {
            return fail(
                ErrorCode::NoBatchStream,
                format!("learner {:?} has no connected batch stream: send OpenBatches and connect to the service it names first", req.learner),
            );
        }
        let (index, to_record) = match &req.mode {
            BatchMode::Replay { index, .. } => (Some(*index), None),
            BatchMode::Sample => (None, None),
            BatchMode::Record { recording, .. } => match record_entry(&self.config, &mut self.recordings, recording, req, &src, ds, ov.as_deref(), &windows) {
                Ok((i, entry)) => (Some(i), Some((recording.clone(), entry))),
                Err(now) => return Ok(now),
            },
        };
        let meta = batch_meta(req, &ds.meta, index);
        let mut pool = Pool { base: (&ds.index, &mut ds.maps), overlay: ov.as_mut().map(|o| (&o.index, &mut o.maps)) };
        if let Err(e) = check_windows(&mut pool, &windows, &meta, &src) {
            return fail(ErrorCode::Internal, e);
        }
        let (service, hash) = match publish_batch(&self.transport, learner, &mut pool, &windows, &meta) {
            Ok(Ok(sent)) => sent,
            Ok(Err(e)) => {
                // Delivered zero-filled: close the stream so the frame is never read (the learner gets
                // this error, not the batch; it reopens its stream) and record nothing.
                tracing::error!(error = %e, learner = %req.learner, "a step failed to read after validation; the batch is withheld");
                self.learners.remove(&req.learner);
                let detail = format!("{e} (read after validation; the batch was withheld and the learner's batch stream closed)");
                return fail(ErrorCode::Internal, format!("dataset {:?}: {detail}", src.dataset));
            }
            Err(e) => {
                self.learners.remove(&req.learner);
                return fail(ErrorCode::Timeout, format!("could not deliver the batch to learner {:?}: {e}", req.learner));
            }
        };
        if let Some((recording, entry)) = to_record {
            if let Err(e) = self.keep_record(&recording, entry) {
                self.learners.remove(&req.learner);
                return fail(ErrorCode::Internal, e);
            }
        }
        let learner = self.learners.get_mut(&req.learner).expect("served above");
        learner.running_hash = hash;
        if !matches!(req.mode, BatchMode::Replay { .. }) {
            learner.sampled += 1;
        }
        self.metrics.batches.inc();
        self.metrics.batch_seconds.observe(started.elapsed().as_secs_f64());
        Ok(BatchOutcome::Ready(Reply::Batch(BatchReady { index, service, running_hash: hash })))
    }

    /// Appends a delivered batch's windows to its recording; the error text (the batch is then
    /// withheld) names the recording and the batch.
    fn keep_record(&mut self, recording: &str, entry: Vec<RecordedWindow>) -> Result<(), String> {
        let rec = self.recordings.get_mut(recording).expect("opened by record_entry");
        if let Err(e) = rec.append(entry) {
            tracing::error!(error = %e, recording, "a delivered batch could not be recorded; withheld");
            let batch = rec.entries.len();
            return Err(format!("recording {recording:?} could not take batch {batch}: {e} (the batch was withheld and the learner's batch stream closed)"));
        }
        self.metrics.recording_batches.with_label_values(&[recording]).set(rec.entries.len() as i64);
        Ok(())
    }

    /// The dataset and view a batch request reads (a replay: its recording's), opened and
    /// checked; or the answer to give now (a malformed request, an unknown view or dataset, a
    /// recording that does not exist yet).
    #[allow(clippy::result_large_err)]
    fn batch_source(&mut self, req: &BatchRequest) -> Result<Result<BatchSource, BatchOutcome>, ServerError> {
        let fail = |code, msg: String| Ok(Err(BatchOutcome::Ready(error(code, msg))));
        if !valid_name(&req.learner) || !valid_name(&req.dataset) {
            return fail(
                ErrorCode::Malformed,
                format!("learner {:?} / dataset {:?}: names must be 1-64 characters of a-z, A-Z, 0-9, '_' or '-'", req.learner, req.dataset),
            );
        }
        if req.batch_size == 0 || req.batch_length == 0 || req.batch_size as u64 * req.batch_length as u64 > 1 << 20 {
            return fail(
                ErrorCode::Malformed,
                format!("batch {}×{} is invalid: both must be ≥ 1 and their product ≤ 1048576", req.batch_size, req.batch_length),
            );
        }
        // A replay reads the dataset and view its recording was made from (a recording file
        // naming no view is refused here; a request's own view was checked as it was decoded).
        let (dataset, view_name) = match &req.mode {
            BatchMode::Replay { recording, .. } => match self.recording(recording)? {
                Some(r) if (r.meta.batch_size, r.meta.batch_length) == (req.batch_size, req.batch_length) => (r.meta.dataset.clone(), r.meta.view.clone()),
                Some(r) => {
                    let (b, t) = (r.meta.batch_size, r.meta.batch_length);
                    return fail(
                        ErrorCode::Malformed,
                        format!("recording {recording:?} holds {b}×{t} batches; the request asks for {}×{}", req.batch_size, req.batch_length),
                    );
                }
                None => return Ok(Err(BatchOutcome::NotYet(format!("recording {recording:?} does not exist")))),
            },
            _ => (req.dataset.clone(), req.view.to_string()),
        };
        let Some(view) = View::parse(&view_name) else {
            return fail(ErrorCode::UnknownView, format!("view {view_name:?} is not served: use {VIEW_NAMES}"));
        };
        if !self.datasets.contains_key(&dataset) && !self.open_dataset(&dataset, None)? {
            let known = self.dataset_names(|_| true)?;
            return fail(ErrorCode::UnknownDataset, format!("no dataset {dataset:?} under {} (datasets there: {known:?})", self.datasets_dir().display()));
        }
        if let Some(overlay) = view.overlay() {
            if let Some(why) = self.check_overlay(&dataset, overlay)? {
                return fail(ErrorCode::UnknownDataset, why);
            }
        }
        Ok(Ok(BatchSource { dataset, view_name, view }))
    }

    /// Creates the batch stream of `learner` (once); the learner then connects a reader to it.
    fn open_batches(&mut self, learner: &str, running_hash: Option<u64>) -> Result<Reply, ServerError> {
        if !valid_name(learner) {
            return Ok(error(ErrorCode::Malformed, format!("learner {learner:?}: names must be 1-64 characters of a-z, A-Z, 0-9, '_' or '-'")));
        }
        let service = self.transport.namespace().service(&services::learner_batches(learner));
        let seed = self.config.experiment.seed;
        let entry = self.learners.entry(learner.to_owned()).or_insert_with(|| LearnerBatches::new(seed, learner));
        if entry.writer.is_none() {
            entry.writer = Some(StreamWriter::create(&self.transport, &service, StreamOptions::for_batches())?);
        }
        if let Some(hash) = running_hash {
            entry.running_hash = hash;
        }
        Ok(Reply::BatchesOpen { service })
    }

    /// Datasets under the run folder (on disk or open) whose metadata passes `keep`, sorted.
    fn dataset_names(&self, keep: impl Fn(&DatasetMeta) -> bool) -> Result<Vec<String>, ServerError> {
        let mut names: Vec<String> = self.datasets.iter().filter(|(_, d)| keep(&d.meta)).map(|(n, _)| n.clone()).collect();
        if let Ok(entries) = std::fs::read_dir(self.datasets_dir()) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if valid_name(&name) && !self.datasets.contains_key(&name) && DatasetMeta::load(&e.path()).ok().flatten().is_some_and(|m| keep(&m)) {
                    names.push(name);
                }
            }
        }
        names.sort();
        Ok(names)
    }

    /// Opens the overlay of a `with_overlay` view on `base`; `Some(why)` if it cannot be one.
    fn check_overlay(&mut self, base: &str, overlay: &str) -> Result<Option<String>, ServerError> {
        let base_meta = self.datasets[base].meta.clone();
        let fits = |m: &DatasetMeta| same_data(m, &base_meta) && m.name != base;
        if overlay == base {
            let valid = self.dataset_names(fits)?;
            return Ok(Some(format!(
                "view \"with_overlay:{overlay}\": the overlay must be another dataset than the base {base:?}; datasets that can overlay it: {valid:?}"
            )));
        }
        if !valid_name(overlay) || (!self.datasets.contains_key(overlay) && !self.open_dataset(overlay, None)?) {
            let valid = self.dataset_names(fits)?;
            return Ok(Some(format!(
                "overlay dataset {overlay:?} (view \"with_overlay:{overlay}\") does not exist under {}; datasets that can overlay {base:?} (same env, specs and render): {valid:?}",
                self.datasets_dir().display()
            )));
        }
        let m = &self.datasets[overlay].meta;
        if !same_data(m, &base_meta) {
            let valid = self.dataset_names(fits)?;
            return Ok(Some(format!(
                "overlay dataset {overlay:?} holds {} {:?} {:?} (render {:?}) but {base:?} holds {} {:?} {:?} (render {:?}); datasets that can overlay {base:?}: {valid:?}",
                m.env, m.obs, m.action, m.render, base_meta.env, base_meta.obs, base_meta.action, base_meta.render
            )));
        }
        Ok(None)
    }

    /// The recording `name`, loaded from disk on first use; `None` if it does not exist yet.
    fn recording(&mut self, name: &str) -> Result<Option<&Recording>, ServerError> {
        if !self.recordings.contains_key(name) {
            let dir = self.config.experiment.run_dir.join("recordings");
            if !dir.join(format!("{name}.rec")).exists() {
                return Ok(None);
            }
            self.recordings.insert(name.to_owned(), Recording::load(&dir, name)?);
        }
        Ok(self.recordings.get(name))
    }

    fn sync_all(&mut self) -> Result<(), ServerError> {
        let names: Vec<String> = self.datasets.keys().cloned().collect();
        for name in names {
            let durable = self.config.buffer.fsync != FsyncPolicy::Never;
            self.write_chunk(&name, durable)?;
            self.datasets.get_mut(&name).expect("listed above").save_meta()?;
        }
        Ok(())
    }
}

/// Whether two datasets hold the same kind of data (env, specs and, for images, render preset), so
/// one can overlay the other.
fn same_data(a: &DatasetMeta, b: &DatasetMeta) -> bool {
    let images = matches!(a.obs, ObsSpec::Image { .. });
    a.env == b.env && a.obs == b.obs && a.action == b.action && (!images || a.render == b.render)
}

/// Where a batch request's windows come from.
struct BatchSource {
    dataset: String,
    view_name: String,
    view: View,
}

/// Refuses a `meta.json` that is not this dataset's: another dataset's name, another live run's
/// folder, or a layout (observation, action, producers) that the stored records do not have. The
/// first and last record of every segment are read; nothing is written.
fn check_identity(
    dir: &std::path::Path,
    name: &str,
    meta: &DatasetMeta,
    index: &Index,
    maps: &mut SegmentMaps,
    run_dir: &std::path::Path,
    namespace: &str,
) -> Result<(), StoreError> {
    let path = dir.join("meta.json");
    let refuse = |detail: String| {
        Err(StoreError::Meta {
            path: path.clone(),
            detail: format!(
                "{detail}: this meta.json is not this dataset's; restore the dataset's own meta.json, or move the folder out of the datasets folder"
            ),
        })
    };
    if meta.name != name {
        return refuse(format!("names dataset {:?}, but the folder is {name:?}", meta.name));
    }
    // A folder moved with its run keeps its old path in meta.json, which then no longer exists;
    // a path that exists and is another run's is a copied meta.json.
    let theirs = std::path::Path::new(&meta.run.run_dir);
    let other_run = meta.run.namespace != "import"
        && !meta.run.run_dir.is_empty()
        && meta.run.namespace != namespace
        && theirs.is_dir()
        && std::fs::canonicalize(theirs).ok() != std::fs::canonicalize(run_dir).ok();
    if other_run {
        return refuse(format!(
            "was written by run {} (namespace {:?}), which exists and is not this run {}",
            meta.run.run_dir,
            meta.run.namespace,
            run_dir.display()
        ));
    }
    let want = (meta.obs.kind(), meta.obs.bytes(), meta.action.kind(), meta.action.values());
    for (s, &(source, slot)) in index.streams.iter().enumerate() {
        if (source as usize) >= meta.sources.len() && index.stream_len(s) > 0 {
            return refuse(format!("lists {} producers, but records of producer {source} (slot {slot}) are stored", meta.sources.len()));
        }
    }
    // The first and last record of every segment: a segment replaced by another dataset's is
    // caught at open, not at the first batch that touches it.
    for (first, last) in index.segment_ends() {
        for loc in [first, last] {
            let step = match maps.step(loc) {
                Ok((_, step)) => step,
                Err(e) => return Err(StoreError::Meta { path: path.clone(), detail: format!("cannot read a stored record to check the layout: {e}") }),
            };
            let m = &step.meta;
            let have = (m.obs_kind, m.obs_len, m.action_kind, m.action_len);
            let index_ok = match meta.action {
                proto::control::ActionSpec::Discrete { n } => step.action().all(|a| !a.is_finite() || a < n as f32),
                proto::control::ActionSpec::Continuous { .. } => true,
            };
            if have != want || !index_ok {
                return refuse(format!(
                    "says env {} with {:?} observations and {:?} actions ({:?} of {} bytes, {:?} of {} values), but the record at segment {} offset {} \
                     holds {:?} of {} bytes and a {:?} action of {} values",
                    meta.env, meta.obs, meta.action, want.0, want.1, want.2, want.3, loc.segment, loc.offset, have.0, have.1, have.2, have.3
                ));
            }
        }
    }
    Ok(())
}

/// The windows of a batch: sampled from the view within the train ratio (`Sample`, `Record`),
/// or those of the recorded entry (`Replay`); or the answer to give now (one per request: its
/// size does not matter, hence the `allow`).
#[allow(clippy::result_large_err)]
fn choose_windows(
    config: &Config,
    recordings: &HashMap<String, Recording>,
    learner: &mut LearnerBatches,
    req: &BatchRequest,
    src: &BatchSource,
    ds: &Dataset,
    ov: Option<&Dataset>,
) -> Result<Vec<WindowStart>, BatchOutcome> {
    let fail = |code, msg: String| Err(BatchOutcome::Ready(error(code, msg)));
    let (dataset, view_name) = (&src.dataset, &src.view_name);
    let t = req.batch_length as u64;
    match &req.mode {
        BatchMode::Sample | BatchMode::Record { .. } => {
            let inserted = ds.index.len + ov.map_or(0, |o| o.index.len);
            let limiter = RatioLimiter { train_ratio: config.buffer.train_ratio, batch_steps: req.batch_size as u64 * t, min_steps: config.buffer.min_steps };
            if !limiter.may_serve(learner.sampled, inserted) {
                return Err(BatchOutcome::NotYet(format!(
                    "learner {:?} has had {} batches; train ratio {} with {}×{} batches and min_steps {} allows {} after {} env steps",
                    req.learner,
                    learner.sampled,
                    limiter.train_ratio,
                    req.batch_size,
                    t,
                    limiter.min_steps,
                    limiter.allowed(inserted),
                    inserted
                )));
            }
            let capacity = config.buffer.capacity_steps;
            let spans = views::spans(&src.view, dataset, &ds.index, ov.map(|o| &o.index), capacity, config.experiment.seed);
            learner.sampler.set_spans(spans);
            match learner.sampler.sample_batch(req.batch_size as usize, t) {
                Some(windows) => Ok(windows),
                None => fail(
                    ErrorCode::NoCapacity,
                    format!("dataset {dataset:?} view {view_name:?} holds no window of {t} steps yet ({inserted} steps stored, capacity {capacity})"),
                ),
            }
        }
        BatchMode::Replay { recording, index } => {
            let rec = recordings.get(recording).expect("loaded by batch_source");
            let Some(entry) = rec.entries.get(*index as usize) else {
                if let Some(damage) = &rec.damage {
                    return fail(ErrorCode::Internal, format!("batch {index} of recording {recording:?} cannot be replayed: {damage}"));
                }
                return Err(BatchOutcome::NotYet(format!("batch {index} of recording {recording:?} is not recorded ({} are)", rec.entries.len())));
            };
            if entry.is_empty() {
                return fail(ErrorCode::Malformed, format!("batch {index} of recording {recording:?} was lost: its learner trained on it, but the buffer-server stopped before recording it; a Tandem cannot replay this recording past batch {index}"));
            }
            // A recorded window stays valid whatever the view's bounds are now (evicted steps
            // stay on disk and in the index).
            match resolve_windows(&ds.index, ov.map(|o| &o.index), entry, t) {
                Some(w) => Ok(w),
                None => fail(
                    ErrorCode::Internal,
                    format!("batch {index} of recording {recording:?} refers to steps dataset {dataset:?} (view {view_name:?}) does not hold"),
                ),
            }
        }
    }
}

/// The entry `windows` will be in `recording` (opened or created for this dataset and view), and
/// its index; it is appended only once the batch is delivered, so a Tandem never replays a batch
/// its Active did not get. Or the answer to give now.
#[allow(clippy::too_many_arguments, clippy::result_large_err)]
fn record_entry(
    config: &Config,
    recordings: &mut HashMap<String, Recording>,
    recording: &str,
    req: &BatchRequest,
    src: &BatchSource,
    ds: &Dataset,
    ov: Option<&Dataset>,
    windows: &[WindowStart],
) -> Result<(u64, Vec<RecordedWindow>), BatchOutcome> {
    let fail = |code, msg: String| Err(BatchOutcome::Ready(error(code, msg)));
    let (dataset, view_name) = (&src.dataset, &src.view_name);
    let entry: Vec<RecordedWindow> = windows
        .iter()
        .map(|w| {
            let part = if w.overlay { &ov.expect("overlay windows come from an overlay").index } else { &ds.index };
            let (source, slot) = part.streams[w.stream];
            RecordedWindow { overlay: w.overlay, source, slot, first_seq: part.seq(w.stream, w.start) }
        })
        .collect();
    let dir = config.experiment.run_dir.join("recordings");
    let rec = match recordings.entry(recording.to_owned()) {
        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
        std::collections::hash_map::Entry::Vacant(v) => {
            let meta = RecordingMeta {
                name: recording.to_owned(),
                dataset: dataset.clone(),
                view: view_name.clone(),
                batch_size: req.batch_size,
                batch_length: req.batch_length,
                learner: req.learner.clone(),
                id: None,
            };
            match Recording::open(&dir, meta) {
                Ok(r) => v.insert(r),
                Err(e) => return fail(ErrorCode::Malformed, e.to_string()),
            }
        }
    };
    if (rec.meta.dataset.as_str(), rec.meta.view.as_str()) != (dataset.as_str(), view_name.as_str()) {
        let (d, v) = (&rec.meta.dataset, &rec.meta.view);
        return fail(
            ErrorCode::Malformed,
            format!("recording {recording:?} is of dataset {d:?} view {v:?}; the request asks for {dataset:?} view {view_name:?}: use another recording name"),
        );
    }
    if let BatchMode::Record { at: Some(at), .. } = req.mode {
        let len = rec.entries.len() as u64;
        if at > len {
            // The learner trained on batches whose entries never reached the file (this server
            // stopped between delivering and recording them): holes keep the indices the learner's
            // update counts, and a Tandem replaying one stops there with an error naming it.
            tracing::error!(recording, learner = %req.learner, at, holes = at - len, "the learner is past the recording's end: batches {len}..{at} were delivered but never recorded; they are marked lost (a Tandem cannot replay past batch {len})");
            for _ in len..at {
                if let Err(e) = rec.append_hole() {
                    return fail(ErrorCode::Internal, format!("recording {recording:?}: {e}"));
                }
            }
        }
        if at < len {
            match rec.set_aside_from(at) {
                Ok(kept) => {
                    tracing::warn!(recording, learner = %req.learner, at, set_aside = len - at, copy = %kept.display(), "the learner resumed at batch {at} (killed after its checkpoint): the recorded batches of the updates it lost are set aside; recording from {at} on")
                }
                Err(e) => return fail(ErrorCode::Internal, format!("recording {recording:?}: {e}")),
            }
        }
    }
    Ok((rec.entries.len() as u64, entry))
}

/// The dataset a batch is cut from, and its overlay (`with_overlay` views).
fn source_datasets<'d>(datasets: &'d mut HashMap<String, Dataset>, src: &BatchSource) -> (&'d mut Dataset, Option<&'d mut Dataset>) {
    match src.view.overlay() {
        None => (datasets.get_mut(&src.dataset).expect("opened by batch_source"), None),
        Some(o) => {
            let [ds, ov] = datasets.get_disjoint_mut([src.dataset.as_str(), o]);
            (ds.expect("opened by batch_source"), Some(ov.expect("checked by batch_source")))
        }
    }
}

/// Validates every step of the windows (readable, and of the dataset's sizes) before anything is
/// written into shared memory, so a damaged store never yields a half-written or zero-filled batch.
fn check_windows(pool: &mut Pool<'_>, windows: &[WindowStart], meta: &BatchMeta, src: &BatchSource) -> Result<(), String> {
    for w in windows {
        for k in 0..meta.length as u64 {
            if let Err(e) = crate::batch::check_step(pool, w, k, meta) {
                let name = if w.overlay { src.view.overlay().unwrap_or_default() } else { src.dataset.as_str() };
                return Err(format!("dataset {name:?}: {e}"));
            }
        }
    }
    Ok(())
}

/// Cuts the batch straight into the learner's batch stream and wakes the learner. Returns the
/// stream's service and the running hash after this batch; inside, the step that failed to read
/// after validation (the frame then went out zero-filled and must not be read).
fn publish_batch(
    transport: &Transport,
    learner: &mut LearnerBatches,
    pool: &mut Pool<'_>,
    windows: &[WindowStart],
    meta: &BatchMeta,
) -> Result<Result<(String, u64), crate::index::ReadError>, proto::transport::TransportError> {
    let layout = BatchLayout::of(meta).expect("sizes were bounded by batch_source");
    let writer = learner.writer.as_mut().expect("the caller checked the batch stream");
    let service = writer.service().to_owned();
    let prev = learner.running_hash;
    let mut hash = prev;
    let mut read_error = None;
    // SAFETY: `assemble` writes every byte of the slice (sections and padding), and so does the
    // zero fill after a read error.
    let sent = unsafe {
        writer.publish_in_place(transport, PayloadKind::Batch, meta.index, layout.total, |buf| {
            if let Err(e) = crate::batch::assemble(pool, windows, meta, &layout, buf) {
                read_error = Some(e);
                for b in buf.iter_mut() {
                    b.write(0);
                }
            }
            hash = crate::batch::finish_hash(prev, buf);
        })
    };
    writer.flush(transport);
    sent?;
    Ok(read_error.map_or(Ok((service, hash)), Err))
}

/// The batch header of a request on a dataset of `meta`'s specs (`index`: its recording index).
fn batch_meta(req: &BatchRequest, meta: &DatasetMeta, index: Option<u64>) -> BatchMeta {
    let (obs_kind, obs_bytes) = (meta.obs.kind(), meta.obs.bytes());
    let (action_kind, action_len) = (meta.action.kind(), meta.action.values());
    BatchMeta {
        batch_size: req.batch_size,
        length: req.batch_length,
        obs_kind,
        action_kind,
        obs_bytes,
        action_len,
        index: index.unwrap_or(u64::MAX),
        running_hash: 0,
    }
}

enum BatchOutcome {
    Ready(Reply),
    /// Not servable yet (a replay of a batch not recorded yet, or a learner ahead of its train
    /// ratio); the text says why, for the timeout error.
    NotYet(String),
}

/// Maps recorded windows back to stream positions of the base (or overlay) dataset; `None` if a
/// step is not held.
fn resolve_windows(base: &Index, overlay: Option<&Index>, entry: &[RecordedWindow], length: u64) -> Option<Vec<WindowStart>> {
    entry
        .iter()
        .map(|w| {
            let index = if w.overlay { overlay? } else { base };
            let stream = index.streams.iter().position(|k| *k == (w.source, w.slot))?;
            let start = index.position_of_seq(stream, w.first_seq)?;
            (start + length <= index.stream_len(stream)).then_some(WindowStart { overlay: w.overlay, stream, start })
        })
        .collect()
}
