//! The learner's side of leases: asking the buffer-server for actor slots, reading their steps,
//! answering with actions, heartbeats.
//!
//! Order of a lease: `Lease` request (refused with `NoSlots` while none are free: asked again until
//! the timeout) → grant (actor, slots, env specs) → connect a reader to the actor's step stream
//! (one per actor, shared by the leases on it) and let the actor's reader join our action stream;
//! the actor resets the slots once both are connected. Each published step of a leased slot that is
//! not `is_last` waits for our action, which names the lease, the slot and the step's `stream_seq`.
//! A heartbeat every [`HEARTBEAT_EVERY`] keeps the leases; its reply lists those still live, so a
//! lease the server ended (its actor restarted or went silent) is reported by [`LeaseClient::heartbeat`].
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use proto::control::{self, ActionSpec, ErrorCode, LeaseAmount, LeaseGrant, LeaseMode, LeaseRequest, Reply, Request};
use proto::names::{services, Namespace};
use proto::transport::{ControlClient, StreamOptions, StreamReader, StreamWriter, Transport, TransportError};
use proto::wire::{self, step_flags, ActionMeta, PayloadKind, StepView};

/// Heartbeats at least this often while leases are held.
pub const HEARTBEAT_EVERY: Duration = Duration::from_millis(500);
const CONTROL_TIMEOUT: Duration = Duration::from_secs(10);

#[derive(Debug, thiserror::Error)]
pub enum LeaseError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("the buffer-server sent an unreadable reply: {0}")]
    Protocol(#[from] wire::DecodeError),
    #[error("the buffer-server refused the lease: {0}")]
    Refused(String),
    #[error("no slots were free within {waited:?}: {why}")]
    NoSlots { waited: Duration, why: String },
    #[error("unexpected reply from the buffer-server: {0}")]
    Unexpected(String),
    /// The episodes of a lease did not finish in time.
    #[error("the episodes did not finish within {waited:?}: {why}")]
    TimedOut { waited: Duration, why: String },
    /// Ctrl-C (SIGINT/SIGTERM) arrived while waiting.
    #[error("interrupted (SIGINT/SIGTERM): {0}")]
    Interrupted(String),
}

/// One step of a leased slot, copied out of shared memory.
#[derive(Debug, Clone)]
pub struct LeasedStep {
    pub lease_id: u64,
    pub slot: u32,
    /// What an action answering this step names.
    pub stream_seq: u64,
    /// The observation bytes (f32 little-endian, or u8 pixels).
    pub obs: Vec<u8>,
    pub reward: f32,
    pub is_first: bool,
    pub is_last: bool,
    pub is_terminal: bool,
    pub env_failure: bool,
    /// The env's success at this step, where it defines one (Metaworld).
    pub success: Option<bool>,
}

/// A lease held.
#[derive(Debug, Clone)]
pub struct Held {
    pub grant: LeaseGrant,
    pub mode: LeaseMode,
    pub amount: LeaseAmount,
}

/// Sends the learner's heartbeats from a thread of its own (with its own iceoryx2 node), so a
/// long update (seconds on a CPU for the large presets) never lets the leases lapse. The main
/// loop's [`LeaseClient::keep_alive`] still learns which leases ended. Stops when dropped.
pub struct HeartbeatThread {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl HeartbeatThread {
    pub fn spawn(namespace: &Namespace, learner: &str) -> Self {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (ns, learner, flag) = (namespace.clone(), learner.to_owned(), stop.clone());
        let handle = std::thread::Builder::new()
            .name("heartbeat".into())
            .spawn(move || {
                let run = || -> Result<(), LeaseError> {
                    let transport = Transport::open(&ns, &format!("{}-heartbeat", services::learner_process(&learner)))?;
                    // A heartbeat to a server that is gone is given up after 2 s (the next one goes to
                    // whichever server comes back), so dropping this thread never waits long.
                    let client = ControlClient::create(&transport, &ns.service(services::BUFFER_CONTROL), services::BUFFER_SERVER_PROCESS)?
                        .fail_without_server(4 * HEARTBEAT_EVERY);
                    let mut id = 0u64;
                    let mut answered = true;
                    while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                        id += 1;
                        let body = control::encode(id, &Request::Heartbeat { learner: learner.clone(), instance: proto::transport::process_instance() });
                        match client.call(&transport, &body, CONTROL_TIMEOUT) {
                            Ok(_) if !answered => {
                                tracing::info!("heartbeats are answered again");
                                answered = true;
                            }
                            Ok(_) => {}
                            // Once per outage, not every half second.
                            Err(e) if answered => {
                                tracing::warn!(error = %e, "a heartbeat got no answer");
                                answered = false;
                            }
                            Err(_) => {}
                        }
                        std::thread::sleep(HEARTBEAT_EVERY);
                    }
                    Ok(())
                };
                if let Err(e) = run() {
                    tracing::error!(error = %e, "the heartbeat thread stopped; leases rely on the main loop's heartbeats");
                }
            })
            .expect("a thread can be spawned");
        Self { stop, handle: Some(handle) }
    }
}

impl Drop for HeartbeatThread {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// The lease client of one learner process.
pub struct LeaseClient {
    learner: String,
    namespace: Namespace,
    client: ControlClient,
    actions: StreamWriter,
    readers: BTreeMap<String, StreamReader>,
    held: BTreeMap<u64, Held>,
    next_id: u64,
    last_heartbeat: Instant,
    payload: Vec<u8>,
    /// Recorded in the metadata of the datasets our train leases store into.
    regime: Option<proto::regime::Regime>,
    /// [`proto::names::run_dir_identity`] of the learner's run folder, sent with each request.
    run_dir: String,
    /// Steps read while ending leases (a heartbeat drains the streams before it drops a lease,
    /// so the steps an actor published before giving the lease back are not lost).
    backlog: Vec<LeasedStep>,
    /// The newest per-slot sequence number read of each leased slot's train steps.
    seen: SeenSeqs,
}

/// The newest per-slot sequence number read of each actor slot's train steps, by the actor's
/// stream epoch (one per actor process): an actor that lost its buffer-server publishes its
/// unacknowledged train steps again (new `stream_seq`, same `seq`), and a learner that already
/// read them must not count them twice. A restarted actor writes under a new epoch.
#[derive(Debug, Default)]
struct SeenSeqs {
    newest: BTreeMap<(u64, u32), u64>,
    /// Republished steps dropped so far.
    dropped: u64,
}

impl SeenSeqs {
    /// Whether the train step `seq` of slot `slot` of the writer `epoch` is read for the first time.
    fn first_read(&mut self, epoch: u64, slot: u32, seq: u64) -> bool {
        match self.newest.get(&(epoch, slot)) {
            Some(&newest) if seq <= newest => {
                self.dropped += 1;
                if self.dropped == 1 {
                    tracing::info!(slot, seq, newest, "dropping steps an actor published again after losing its buffer-server (read before)");
                }
                false
            }
            _ => {
                self.newest.insert((epoch, slot), seq);
                true
            }
        }
    }
}

impl LeaseClient {
    /// Creates the learner's action stream; `transport` must be opened as
    /// [`services::learner_process`]`(learner)`. `run_dir` is the learner's run folder (the
    /// server refuses requests from another experiment's).
    pub fn new(transport: &Transport, learner: &str, run_dir: &std::path::Path) -> Result<Self, LeaseError> {
        let namespace = transport.namespace().clone();
        // Calls ride out a restart of the server (a first lease request retries on its own).
        let client = ControlClient::create(transport, &namespace.service(services::BUFFER_CONTROL), services::BUFFER_SERVER_PROCESS)?
            .fail_without_server(proto::transport::SERVER_RESTART_GRACE);
        let actions = StreamWriter::create(transport, &namespace.service(&services::learner_actions(learner)), StreamOptions::for_actions())?;
        Ok(Self {
            learner: learner.to_owned(),
            namespace,
            client,
            actions,
            readers: BTreeMap::new(),
            held: BTreeMap::new(),
            next_id: 0,
            last_heartbeat: Instant::now(),
            payload: Vec::new(),
            backlog: Vec::new(),
            seen: SeenSeqs::default(),
            regime: None,
            run_dir: proto::names::run_dir_identity(run_dir),
        })
    }

    /// Names the learner's regime (`active`, …) in its lease requests.
    pub fn set_regime(&mut self, regime: proto::regime::Regime) {
        self.regime = Some(regime);
    }

    fn call(&mut self, transport: &Transport, request: &Request) -> Result<Reply, LeaseError> {
        self.next_id += 1;
        let bytes = self.client.call(transport, &control::encode(self.next_id, request), CONTROL_TIMEOUT)?;
        Ok(control::decode::<Reply>(&bytes)?.body)
    }

    pub fn held(&self) -> &BTreeMap<u64, Held> {
        &self.held
    }

    /// Leases `slots` slots of one actor, asking again while none are free, for up to `timeout`.
    pub fn lease(&mut self, transport: &Transport, slots: u32, mode: LeaseMode, amount: LeaseAmount, seed: u64, timeout: Duration) -> Result<Held, LeaseError> {
        self.lease_from(transport, slots, mode, amount, seed, None, timeout)
    }

    /// [`LeaseClient::lease`] whose slots start their first episode at a DMC start state (the JSON
    /// of an `actor replay` state file), when `start` is given.
    #[allow(clippy::too_many_arguments)]
    pub fn lease_from(
        &mut self,
        transport: &Transport,
        slots: u32,
        mode: LeaseMode,
        amount: LeaseAmount,
        seed: u64,
        start: Option<String>,
        timeout: Duration,
    ) -> Result<Held, LeaseError> {
        let started = Instant::now();
        let request = Request::Lease(LeaseRequest {
            learner: self.learner.clone(),
            slots,
            mode: mode.clone(),
            amount,
            seed,
            regime: self.regime,
            start,
            instance: proto::transport::process_instance(),
            run_dir: self.run_dir.clone(),
        });
        let grant = loop {
            match self.call(transport, &request) {
                Ok(Reply::LeaseGrant(g)) => break g,
                Ok(Reply::Error(e)) if e.code == ErrorCode::NoSlots => {
                    if started.elapsed() > timeout || transport.termination_requested() {
                        return Err(LeaseError::NoSlots { waited: started.elapsed(), why: e.message });
                    }
                    tracing::debug!(why = %e.message, "no slots yet; asking again");
                }
                Ok(Reply::Error(e)) => return Err(LeaseError::Refused(format!("{:?}: {}", e.code, e.message))),
                Ok(other) => return Err(LeaseError::Unexpected(format!("{other:?}"))),
                // The server may still be starting.
                Err(LeaseError::Transport(e)) if started.elapsed() < timeout && !transport.termination_requested() => {
                    tracing::debug!(error = %e, "buffer-server not reachable yet; asking again");
                }
                Err(e) => return Err(e),
            }
            self.keep_alive(transport)?;
            std::thread::sleep(Duration::from_millis(50));
        };
        tracing::info!(lease = grant.lease_id, actor = %grant.actor, slots = ?grant.slots, env = %grant.env, "lease granted");
        if !self.readers.contains_key(&grant.actor) {
            let service = self.namespace.service(&services::actor_steps(&grant.actor));
            let reader = StreamReader::connect(transport, &service, &services::actor_process(&grant.actor), &StreamOptions::default(), CONTROL_TIMEOUT)?;
            self.readers.insert(grant.actor.clone(), reader);
        }
        let held = Held { grant, mode, amount };
        self.held.insert(held.grant.lease_id, held.clone());
        // The actor's reader of our actions joins when it sees the lease (its next poll).
        self.actions.accept_readers(transport)?;
        Ok(held)
    }

    /// Copies every waiting step of our leases into `out`; returns how many. Also lets actors join
    /// the action stream and sends a heartbeat when one is due (ended leases are logged and
    /// dropped; [`LeaseClient::heartbeat`] reports them to callers that care).
    pub fn poll_steps(&mut self, transport: &Transport, out: &mut Vec<LeasedStep>) -> Result<usize, LeaseError> {
        self.actions.accept_readers(transport)?;
        let mut n = self.backlog.len();
        out.append(&mut self.backlog);
        let mut broken = Vec::new();
        for (actor, reader) in self.readers.iter_mut() {
            loop {
                let frame = match reader.try_recv() {
                    Ok(Some(f)) => f,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::warn!(actor = %actor, error = %e, "step stream of an actor failed");
                        broken.push(actor.clone());
                        break;
                    }
                };
                let Ok(PayloadKind::Step) = frame.header().validate(frame.payload().len()) else { continue };
                let Ok(step) = StepView::decode(frame.payload()) else { continue };
                if !self.held.contains_key(&step.meta.lease_id) {
                    continue;
                }
                let f = step.meta.flags;
                // Eval steps are not stored and take no sequence number of their own.
                if f & step_flags::EVAL == 0 && !self.seen.first_read(frame.header().epoch, step.meta.slot, frame.header().seq) {
                    continue;
                }
                out.push(LeasedStep {
                    lease_id: step.meta.lease_id,
                    slot: step.meta.slot,
                    stream_seq: frame.header().stream_seq,
                    obs: step.obs.to_vec(),
                    reward: step.meta.reward,
                    is_first: f & step_flags::IS_FIRST != 0,
                    is_last: f & step_flags::IS_LAST != 0,
                    is_terminal: f & step_flags::IS_TERMINAL != 0,
                    env_failure: f & step_flags::ENV_FAILURE != 0,
                    success: step_flags::success(f),
                });
                n += 1;
            }
        }
        for actor in broken {
            self.readers.remove(&actor);
        }
        Ok(n)
    }

    /// Waits until a step may be waiting or `timeout` passes.
    pub fn wait(&self, transport: &Transport, timeout: Duration) -> Result<(), LeaseError> {
        transport.wait(timeout)?;
        Ok(())
    }

    /// Publishes the action answering `step` (call [`LeaseClient::flush`] after a round).
    pub fn act(&mut self, transport: &Transport, step: &LeasedStep, spec: &ActionSpec, values: &[f32]) -> Result<(), LeaseError> {
        self.publish_action(transport, step, spec, values, false)
    }

    /// Publishes a hold for `step`: no action yet, and the actor restarts its action timeout
    /// for the step (call [`LeaseClient::flush`] after a round).
    pub fn hold(&mut self, transport: &Transport, step: &LeasedStep, spec: &ActionSpec) -> Result<(), LeaseError> {
        self.publish_action(transport, step, spec, &[], true)
    }

    fn publish_action(&mut self, transport: &Transport, step: &LeasedStep, spec: &ActionSpec, values: &[f32], hold: bool) -> Result<(), LeaseError> {
        let meta = ActionMeta {
            lease_id: step.lease_id,
            responds_to_seq: step.stream_seq,
            slot: step.slot,
            action_kind: spec.kind(),
            action_len: values.len() as u32,
            hold,
        };
        self.payload.resize(wire::ACTION_META_BYTES + 4 * values.len(), 0);
        wire::encode_action(&meta, values, &mut self.payload).map_err(|e| LeaseError::Unexpected(e.to_string()))?;
        self.actions.publish(transport, PayloadKind::Action, step.stream_seq, &self.payload)?;
        Ok(())
    }

    /// Wakes the actors for the actions published.
    pub fn flush(&mut self, transport: &Transport) {
        self.actions.flush(transport);
    }

    /// Sends a heartbeat if one is due.
    pub fn keep_alive(&mut self, transport: &Transport) -> Result<Vec<Held>, LeaseError> {
        if self.last_heartbeat.elapsed() < HEARTBEAT_EVERY {
            return Ok(vec![]);
        }
        self.heartbeat(transport)
    }

    /// Sends a heartbeat now; returns the leases the server ended (they are dropped here).
    pub fn heartbeat(&mut self, transport: &Transport) -> Result<Vec<Held>, LeaseError> {
        self.last_heartbeat = Instant::now();
        let live = match self.call(transport, &Request::Heartbeat { learner: self.learner.clone(), instance: proto::transport::process_instance() })? {
            Reply::HeartbeatOk { leases } => leases,
            other => return Err(LeaseError::Unexpected(format!("{other:?}"))),
        };
        let ended: Vec<u64> = self.held.keys().filter(|id| !live.contains(id)).copied().collect();
        if !ended.is_empty() {
            let mut backlog = std::mem::take(&mut self.backlog);
            self.poll_steps(transport, &mut backlog)?;
            self.backlog = backlog;
        }
        let ended: Vec<Held> = ended.into_iter().filter_map(|id| self.held.remove(&id)).collect();
        for h in &ended {
            tracing::warn!(lease = h.grant.lease_id, actor = %h.grant.actor, "lease ended by the buffer-server");
        }
        // Readers of actors we hold nothing on any more are dropped (a restarted actor is a new writer).
        let actors: Vec<String> = self.held.values().map(|h| h.grant.actor.clone()).collect();
        self.readers.retain(|a, _| actors.contains(a));
        Ok(ended)
    }

    /// Forgets a lease the actor finished (its amount is done); the actor gives it back itself.
    pub fn forget(&mut self, lease_id: u64) {
        self.held.remove(&lease_id);
    }

    /// Gives a lease back.
    pub fn release(&mut self, transport: &Transport, lease_id: u64) -> Result<(), LeaseError> {
        self.held.remove(&lease_id);
        match self.call(transport, &Request::LeaseRelease { lease_id })? {
            Reply::LeaseReleased { .. } => Ok(()),
            other => Err(LeaseError::Unexpected(format!("{other:?}"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::SeenSeqs;

    #[test]
    fn a_republished_train_step_is_read_once_and_a_restarted_actor_starts_afresh() {
        let mut seen = SeenSeqs::default();
        for seq in 0..5 {
            assert!(seen.first_read(7, 0, seq) && seen.first_read(7, 1, seq));
        }
        // The server restarted: the actor publishes seq 3 and 4 of both slots again, then goes on.
        assert!(!seen.first_read(7, 0, 3) && !seen.first_read(7, 0, 4) && !seen.first_read(7, 1, 4));
        assert!(seen.first_read(7, 0, 5) && seen.first_read(7, 1, 5));
        assert_eq!(seen.dropped, 3);
        // A restarted actor (a new stream epoch) may continue from a lower sequence number.
        assert!(seen.first_read(8, 0, 2));
    }
}
