//! The buffer-server's event loop: control requests, stream handshakes, ingest, durability.
//!
//! One thread, woken through the process inbox. Each turn: answer control requests, advance
//! handshakes, drain every actor's step stream into its dataset, and write full chunks. A step
//! counts as acknowledged once its chunk is written (and fsynced under the `chunk` policy).
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Duration;

use proto::config::{Config, FsyncPolicy};
use proto::control::{self, ActorRegistration, ErrorCode, ErrorReply, Reply, Request};
use proto::names::services;
use proto::transport::{ControlServer, PendingReader, Polled, StreamOptions, StreamReader, Transport, TransportError};
use proto::wire::{step_flags, PayloadKind, StepView};

use crate::metrics::BufferMetrics;
use crate::store::{DatasetMeta, DatasetWriter, StoreError};
use crate::summary::{self, DatasetSummary};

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

struct Dataset {
    dir: PathBuf,
    meta: DatasetMeta,
    writer: DatasetWriter,
    /// Records buffered in the current chunk, per (actor, slot): acknowledged when it is written.
    pending: HashMap<(String, u32), u64>,
    /// Next per-slot sequence number stored, per (source, slot), so a restarted actor continues.
    next_seq: HashMap<(u16, u32), u64>,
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
    /// Steps durable per slot.
    acknowledged: Vec<u64>,
}

/// The server's state.
pub struct BufferServer {
    config: Config,
    transport: Transport,
    control: ControlServer,
    datasets: HashMap<String, Dataset>,
    actors: HashMap<String, Actor>,
    metrics: BufferMetrics,
}

/// Per (source, slot): one past the highest sequence number stored in the dataset folder.
fn stored_next_seq(dir: &std::path::Path) -> Result<HashMap<(u16, u32), u64>, StoreError> {
    let mut next = HashMap::new();
    for seg in crate::store::segments(dir)? {
        crate::store::scan_segment(&seg, |r| {
            if let Ok(step) = StepView::decode(r.payload) {
                let e = next.entry((r.source, step.meta.slot)).or_insert(0);
                *e = (*e).max(r.header.seq + 1);
            }
        })?;
    }
    Ok(next)
}

fn valid_name(s: &str) -> bool {
    !s.is_empty() && s.len() <= 64 && s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

fn error(code: ErrorCode, message: impl Into<String>) -> Reply {
    Reply::Error(ErrorReply { code, message: message.into() })
}

impl BufferServer {
    pub fn open(config: Config, metrics: BufferMetrics) -> Result<Self, ServerError> {
        let ns = config.experiment.namespace();
        let transport = Transport::open(&ns, services::BUFFER_SERVER_PROCESS)?;
        let control = ControlServer::create(&transport, &ns.service(services::BUFFER_CONTROL))?;
        Ok(Self { config, transport, control, datasets: HashMap::new(), actors: HashMap::new(), metrics })
    }

    fn datasets_dir(&self) -> PathBuf {
        self.config.experiment.run_dir.join("datasets")
    }

    /// Serves until SIGINT/SIGTERM, then makes everything durable and returns the stored summaries.
    pub fn serve(mut self) -> Result<Vec<DatasetSummary>, ServerError> {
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
            let reply = match call.body().map(control::decode::<Request>) {
                Some(Ok(envelope)) => (envelope.id, self.handle(envelope.body)?),
                Some(Err(e)) => (0, error(ErrorCode::Malformed, format!("could not decode the request: {e}"))),
                None => (0, error(ErrorCode::Malformed, "request framing is broken (no inbox prefix)")),
            };
            if let Reply::Error(e) = &reply.1 {
                self.metrics.control_errors.inc();
                tracing::warn!(code = ?e.code, message = %e.message, "control request refused");
            }
            call.reply(&self.transport, &control::encode(reply.0, &reply.1))?;
        }
        let names: Vec<String> = self.actors.keys().cloned().collect();
        // Actors registered by the requests above are still connecting; unregistered ones are gone.
        for name in &names {
            busy |= self.drain_actor(name, DRAIN_PER_TURN)? > 0;
        }
        Ok(busy)
    }

    fn handle(&mut self, request: Request) -> Result<Reply, ServerError> {
        Ok(match request {
            Request::Ping => Reply::Pong,
            Request::RegisterActor(reg) => self.register(reg)?,
            Request::UnregisterActor { actor, published } => self.unregister(&actor, &published)?,
            Request::Lease(_) | Request::LeaseRelease { .. } | Request::Heartbeat { .. } | Request::Batch(_) => {
                error(ErrorCode::Internal, "leases and batches are not served by this version of the buffer-server yet")
            }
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
            let dir = self.datasets_dir().join(&reg.dataset);
            let chunk = self.config.buffer.chunk_steps;
            let (writer, report) = DatasetWriter::open(&dir, chunk, self.config.buffer.fsync)?;
            let meta = match DatasetMeta::load(&dir)? {
                Some(meta) => meta,
                None => DatasetMeta { name: reg.dataset.clone(), env: reg.env.clone(), obs: reg.obs.clone(), action: reg.action.clone(), sources: vec![] },
            };
            let next_seq = stored_next_seq(&dir)?;
            tracing::info!(dataset = %reg.dataset, torn = report.torn_tail_bytes, stored = next_seq.values().sum::<u64>(), "opened dataset");
            self.datasets.insert(reg.dataset.clone(), Dataset { dir, meta, writer, pending: HashMap::new(), next_seq });
        }
        let ds = self.datasets.get_mut(&reg.dataset).expect("inserted above");
        if ds.meta.env != reg.env || ds.meta.obs != reg.obs || ds.meta.action != reg.action {
            return Ok(error(
                ErrorCode::UnknownDataset,
                format!(
                    "dataset {:?} holds {} {:?} data; actor {:?} produces {} {:?}: use another dataset name",
                    reg.dataset, ds.meta.env, ds.meta.obs, reg.actor, reg.env, reg.obs
                ),
            ));
        }
        let source = match ds.meta.sources.iter().position(|s| s == &reg.actor) {
            Some(i) => i,
            None => {
                ds.meta.sources.push(reg.actor.clone());
                ds.meta.save(&ds.dir)?;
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
        tracing::info!(actor = %reg.actor, slots, env = %reg.env, dataset = %dataset, "actor registered");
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
        let a = self.actors.remove(actor).expect("checked above");
        self.metrics.actors.set(self.actors.len() as i64);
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
                Err(e) => {
                    tracing::error!(actor = name, error = %e, "step stream failed; dropping the actor");
                    self.actors.remove(name);
                    self.metrics.actors.set(self.actors.len() as i64);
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
    fn drain_until_full(&mut self, name: &str, limit: usize) -> Result<(usize, bool), TransportError> {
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
            *ds.pending.entry((name.to_owned(), slot as u32)).or_insert(0) += 1;
            if ds.writer.append(actor.source, slot as u32, &header, frame.payload()) {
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
            self.metrics.acknowledged.inc_by(written.len() as u64);
            for ((actor, slot), n) in ds.pending.drain() {
                if let Some(a) = self.actors.get_mut(&actor) {
                    a.acknowledged[slot as usize] += n;
                }
            }
        }
        Ok(())
    }

    fn sync_all(&mut self) -> Result<(), ServerError> {
        let names: Vec<String> = self.datasets.keys().cloned().collect();
        for name in names {
            let durable = self.config.buffer.fsync != FsyncPolicy::Never;
            self.write_chunk(&name, durable)?;
        }
        Ok(())
    }
}
