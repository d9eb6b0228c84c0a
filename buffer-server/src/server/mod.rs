//! The buffer-server's event loop: control requests, stream handshakes, ingest, durability.
//!
//! One thread, woken through the process inbox. Each turn: answer control requests, advance
//! handshakes, drain every actor's step stream into its dataset, and write full chunks. A step
//! counts as acknowledged once its chunk is written (and fsynced under the `chunk` policy).
mod actors;
mod batches;
mod datasets;

use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Duration;

use std::time::Instant;

use proto::config::{Config, FsyncPolicy};
use proto::control::{self, ActorRegistration, BatchMode, BatchReady, BatchRequest, ErrorCode, ErrorReply, ObsSpec, Reply, Request};
use proto::names::services;
use proto::transport::{ControlCall, ControlServer, PendingReader, Polled, Stop, StreamOptions, StreamReader, StreamWriter, Transport, TransportError};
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
    /// The server of `config`'s experiment; it serves until a signal or `stop`.
    pub fn open(config: Config, metrics: BufferMetrics, stop: Stop) -> Result<Self, ServerError> {
        let ns = config.experiment.namespace();
        let transport = Transport::open(&ns, services::BUFFER_SERVER_PROCESS)?.stopped_by(stop);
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

    /// Serves until SIGINT/SIGTERM or the [`Stop`] it was opened with (checked every turn and at
    /// least every 100 ms), then makes everything durable and returns the stored summaries.
    pub fn serve(mut self) -> Result<Vec<DatasetSummary>, ServerError> {
        let ns = self.transport.namespace().clone();
        proto::control::ServerStopped::clear(&ns);
        self.serve_turns().inspect_err(|e| {
            // Left before our transport closes, so a client that sees us gone can read why (the
            // run folder's disk may be the reason: this file is in shared memory).
            let _ = proto::control::ServerStopped::now(e.to_string()).write(&ns);
        })
    }

    fn serve_turns(&mut self) -> Result<Vec<DatasetSummary>, ServerError> {
        tracing::info!(namespace = %self.transport.namespace(), run_dir = %self.config.experiment.run_dir.display(), "buffer-server serving");
        while !self.transport.termination_requested() {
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
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The server's loop, run in a thread of this process, stops when its handle is used (no
    /// signal involved: the process-wide flag stays down), makes its datasets durable and returns.
    #[test]
    fn a_server_in_a_thread_stops_through_its_stop_handle_and_returns_its_summaries() {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().subsec_nanos();
        let ns = format!("stop-{}-{nanos:x}", std::process::id());
        let run_dir = std::env::temp_dir().join(format!("tandem-{ns}"));
        let mut config = Config::default();
        config.experiment.namespace = ns.clone();
        config.experiment.run_dir = run_dir.clone();
        let stop = Stop::new();
        let (done, finished) = std::sync::mpsc::channel();
        let server = {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let served = BufferServer::open(config, BufferMetrics::new(), stop).and_then(BufferServer::serve);
                let _ = done.send(());
                served
            })
        };
        // It serves, and goes on serving, until asked.
        assert!(finished.recv_timeout(Duration::from_millis(500)).is_err(), "the server stopped unasked");
        stop.request();
        assert!(finished.recv_timeout(Duration::from_secs(10)).is_ok(), "the server did not stop within 10 s of the request");
        let summaries = server.join().expect("the server thread").expect("a clean stop");
        assert!(summaries.is_empty(), "no dataset was opened: {summaries:?}");
        let ns = proto::names::Namespace::new(&ns).unwrap();
        let other = Transport::open(&ns, "bystander").unwrap();
        assert!(!other.termination_requested(), "a handle's stop is not the process's signal");
        drop(other);
        let _ = std::fs::remove_dir_all(&run_dir);
    }
}
