//! The actor's link to the buffer-server, shared by both actors ([`crate::pipeline`] and
//! [`crate::serve`]): its env slots, its step stream and control client, and what keeps every
//! published step safe.
//!
//! Each slot's train steps take consecutive per-slot sequence numbers (continuing across actor
//! restarts from what the server holds). The actor keeps every step it published until the server
//! reports it durable ([`Link::trim`]). If the buffer-server dies (its reader disappears, or a
//! control call fails), [`Link::recover`] registers again with whichever server comes up, learns
//! from the reply which steps are durable, and publishes the rest again: a crash of the server
//! loses no step and leaves no gap, as long as the server returns within [`RECONNECT_TIMEOUT`].
use std::collections::VecDeque;
use std::time::{Duration, Instant};

use proto::config::Config;
use proto::control::{self, ActorRegistration, Reply, Request, ServerStopped};
use proto::names::services;
use proto::rng::SplitMix64;
use proto::transport::{ControlClient, StreamOptions, StreamWriter, Transport, TransportError};
use proto::wire::{self, step_flags, ActionKind, ObsKind, PayloadKind, StepMeta};

use crate::env::{self, Env, EnvError, StepInfo};
use crate::metrics::ActorMetrics;

/// Why an actor stopped early.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("the buffer-server sent an unreadable reply: {0}")]
    Protocol(#[from] proto::wire::DecodeError),
    #[error("the buffer-server refused: {0}")]
    Rejected(String),
    #[error(
        "lost the buffer-server of namespace {namespace:?}{}, and none answered for {waited:?}: start it again, then run the actor again \
         (every step the server acknowledged is stored; last error: {last})",
        reason.as_ref().map_or(String::new(), |r| format!(": it stopped with the error \"{r}\""))
    )]
    ServerGone { namespace: String, reason: Option<String>, waited: Duration, last: String },
    #[error("the buffer-server acknowledged {acknowledged:?} steps per slot but {published:?} were published")]
    Incomplete { published: Vec<u64>, acknowledged: Vec<u64> },
}

pub(crate) const CONTROL_TIMEOUT: Duration = Duration::from_secs(30);
/// How long the actor keeps trying to reach a buffer-server after losing it.
pub const RECONNECT_TIMEOUT: Duration = proto::transport::SERVER_RESTART_GRACE;
/// Most unacknowledged steps kept per slot; beyond that the oldest are dropped (and would show as
/// a gap if the server then lost them).
const RETAIN_MAX: usize = 1 << 15;

/// Per-slot state of the running episode.
pub(crate) struct Slot {
    pub(crate) env: Box<dyn Env>,
    pub(crate) rng: SplitMix64,
    pub(crate) episode_return: f64,
    /// Whether a step of the running episode succeeded (envs with a success criterion).
    pub(crate) episode_success: bool,
    /// Where the slot's step stream and episode stand: apart from `env`, so that a step is
    /// published while its observation bytes, borrowed from the env, are still held.
    pub(crate) stream: SlotStream,
}

/// What [`Link::publish`] reads and advances for a slot.
pub(crate) struct SlotStream {
    /// Per-slot sequence number of the next step (continues across actor restarts).
    pub(crate) seq: u64,
    /// Sequence number this run started at.
    pub(crate) first_seq: u64,
    /// Published steps not yet reported durable: (seq, payload), oldest first.
    pub(crate) retained: VecDeque<(u64, Vec<u8>)>,
    pub(crate) episode: u64,
    pub(crate) step_in_episode: u32,
}

/// Checks a step for non-finite values (an env failure, e.g. NaN physics): its reward and
/// discount, and the observation values of `obs` (the bytes of a step record of `kind`). A bad
/// step's non-finite reward and discount are replaced (by 0 and 1) and it ends the episode.
/// Returns whether the step was bad and the observation bytes to publish: `obs` itself, or,
/// where it holds non-finite values, a copy of it in `repaired` with those values 0.
pub(crate) fn sanitize<'a>(info: &mut StepInfo, obs: &'a [u8], kind: ObsKind, repaired: &'a mut Vec<u8>) -> (bool, &'a [u8]) {
    let mut bad = !info.reward.is_finite() || !info.discount.is_finite();
    let mut publish = obs;
    if kind == ObsKind::F32Vector {
        // Non-finite: all exponent bits set. One branch-free read-only pass finds whether any
        // value is; only then are the bytes copied and fixed.
        const EXPONENT: u32 = 0x7f80_0000;
        let any = obs.chunks_exact(4).fold(false, |any, b| any | ((u32::from_le_bytes([b[0], b[1], b[2], b[3]]) & EXPONENT) == EXPONENT));
        if any {
            repaired.clear();
            repaired.extend_from_slice(obs);
            for b in repaired.chunks_exact_mut(4).filter(|b| !f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite()) {
                b.copy_from_slice(&0.0f32.to_le_bytes());
            }
            publish = repaired;
            bad = true;
        }
    }
    if bad {
        if !info.reward.is_finite() {
            info.reward = 0.0;
        }
        if !info.discount.is_finite() {
            info.discount = 1.0;
        }
        info.is_last = true;
    }
    (bad, publish)
}

/// One step to publish: slot `slot`'s `step` with its observation bytes `obs` and the action that
/// led to it, under `lease_id` (0: none), with `flags` (`EVAL`, `ENV_FAILURE`) added to those the
/// step itself sets.
pub(crate) struct Outgoing<'a> {
    pub(crate) slot: u32,
    pub(crate) step: &'a StepInfo,
    pub(crate) obs: &'a [u8],
    pub(crate) action: &'a [f32],
    pub(crate) lease_id: u64,
    pub(crate) flags: u32,
}

/// The actor's connection to the buffer-server: its step stream and control client.
pub(crate) struct Link<'a> {
    pub(crate) transport: &'a Transport,
    pub(crate) writer: StreamWriter,
    pub(crate) client: ControlClient,
    pub(crate) registration: ActorRegistration,
    pub(crate) metrics: &'a ActorMetrics,
    pub(crate) next_id: u64,
    /// When the link was made (ms since the Unix epoch): a server stop reason older than this is
    /// not about our server.
    pub(crate) since_unix_ms: u64,
    obs_kind: ObsKind,
    action_kind: ActionKind,
    /// The encoded step being published.
    payload: Vec<u8>,
}

impl Link<'_> {
    /// Encodes and publishes `out` on the slot's `stream`. An `EVAL` step is not stored, so it
    /// takes no per-slot sequence number and is not kept for resending. Returns its `stream_seq`.
    pub(crate) fn publish(&mut self, stream: &mut SlotStream, out: Outgoing<'_>) -> Result<u64, ActorError> {
        let step = out.step;
        let flag = |set: bool, bit: u32| if set { bit } else { 0 };
        let flags =
            out.flags | flag(step.is_first, step_flags::IS_FIRST) | flag(step.is_last, step_flags::IS_LAST) | flag(step.is_terminal, step_flags::IS_TERMINAL);
        let meta = StepMeta {
            lease_id: out.lease_id,
            episode: stream.episode,
            step_in_episode: stream.step_in_episode,
            slot: out.slot,
            reward: step.reward,
            discount: step.discount,
            flags,
            obs_kind: self.obs_kind,
            action_kind: self.action_kind,
            obs_len: out.obs.len() as u32,
            action_len: out.action.len() as u32,
        };
        self.payload.resize(meta.payload_len(), 0);
        wire::encode_step(&meta, out.obs, out.action, &mut self.payload).expect("payload sized from its meta");
        let t = Instant::now();
        let stream_seq = self.writer.publish(self.transport, PayloadKind::Step, stream.seq, &self.payload)?;
        self.metrics.publish_wait.observe(t.elapsed().as_secs_f64());
        self.metrics.steps.inc();
        if flags & step_flags::EVAL == 0 {
            if stream.retained.len() >= RETAIN_MAX {
                stream.retained.pop_front();
            }
            stream.retained.push_back((stream.seq, self.payload.clone()));
            stream.seq += 1;
        }
        Ok(stream_seq)
    }

    pub(crate) fn call(&mut self, request: &Request) -> Result<Reply, ActorError> {
        self.next_id += 1;
        call(self.transport, &self.client, self.next_id, request)
    }

    /// Registers and waits for the server's reader. Returns the server's per-slot next sequence
    /// numbers (what it holds durably). Retries until `timeout` while no server answers.
    pub(crate) fn register(&mut self, timeout: Duration) -> Result<Vec<u64>, ActorError> {
        let deadline = Instant::now() + timeout;
        let request = Request::RegisterActor(self.registration.clone());
        loop {
            match self.call(&request) {
                Ok(Reply::Registered { next_seq, .. }) if next_seq.len() == self.registration.slots as usize => {
                    self.writer.wait_for_readers(self.transport, 1, CONTROL_TIMEOUT)?;
                    return Ok(next_seq);
                }
                Ok(other) => return Err(ActorError::Rejected(format!("unexpected reply to RegisterActor: {other:?}"))),
                Err(ActorError::Transport(e)) if Instant::now() < deadline && !self.transport.termination_requested() => {
                    tracing::debug!(error = %e, "no buffer-server yet; retrying");
                    std::thread::sleep(Duration::from_millis(100));
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// After losing the server: registers again and republishes what it does not hold.
    pub(crate) fn recover(&mut self, slots: &mut [Slot]) -> Result<(), ActorError> {
        let ns = self.transport.namespace().clone();
        let actor = &self.registration.actor;
        match ServerStopped::read(&ns, self.since_unix_ms) {
            Some(stop) => {
                tracing::warn!(%actor, reason = %stop.error, pid = stop.pid, "lost the buffer-server: it stopped with an error; registering again (start it again within {RECONNECT_TIMEOUT:?})")
            }
            None => tracing::warn!(%actor, "lost the buffer-server; registering again (for up to {RECONNECT_TIMEOUT:?})"),
        }
        self.metrics.reconnects.inc();
        self.writer.forget_readers();
        let lost_at = Instant::now();
        let next_seq = self.register(RECONNECT_TIMEOUT).map_err(|e| match e {
            // Ctrl-C while waiting for the lost server ends the wait; the error still says why.
            ActorError::Transport(last) => ActorError::ServerGone {
                namespace: ns.to_string(),
                reason: ServerStopped::read(&ns, self.since_unix_ms).map(|s| s.error),
                waited: Duration::from_secs(lost_at.elapsed().as_secs()),
                last: last.to_string(),
            },
            e => e,
        })?;
        let mut payload = Vec::new();
        for (slot, durable) in slots.iter_mut().zip(next_seq) {
            slot.stream.retained.retain(|(seq, _)| *seq >= durable);
            if let Some((oldest, _)) = slot.stream.retained.front() {
                if *oldest > durable {
                    tracing::error!(durable, oldest, "steps lost: the server holds fewer than the actor still retains");
                }
            }
            for (seq, bytes) in &slot.stream.retained {
                payload.clone_from(bytes);
                self.writer.publish(self.transport, PayloadKind::Step, *seq, &payload)?;
                self.metrics.resent.inc();
            }
        }
        self.writer.flush(self.transport);
        Ok(())
    }

    /// Releases retained steps the server reports durable; recovers if the server is gone.
    pub(crate) fn trim(&mut self, slots: &mut [Slot]) -> Result<(), ActorError> {
        let request = Request::Acknowledged { actor: self.registration.actor.clone() };
        match self.call(&request) {
            Ok(Reply::Acknowledged { acknowledged, .. }) => {
                for (slot, durable) in slots.iter_mut().zip(acknowledged) {
                    while slot.stream.retained.front().is_some_and(|(seq, _)| *seq < durable) {
                        slot.stream.retained.pop_front();
                    }
                }
                Ok(())
            }
            // A restarted server does not know us until we register again.
            Ok(_) | Err(ActorError::Transport(_)) | Err(ActorError::Rejected(_)) => self.recover(slots),
            Err(e) => Err(e),
        }
    }

    /// Unregisters once everything published is durable (republishing what a restarted server
    /// lacks). Returns (published, acknowledged) per slot.
    pub(crate) fn unregister(&mut self, slots: &mut [Slot]) -> Result<(Vec<u64>, Vec<u64>), ActorError> {
        self.writer.flush(self.transport);
        // Per-slot sequence numbers reached: what the buffer-server must hold once we unregister.
        let published: Vec<u64> = slots.iter().map(|s| s.stream.seq).collect();
        let unregister = Request::UnregisterActor { actor: self.registration.actor.clone(), published: published.clone() };
        let mut attempts = 0;
        let acknowledged = loop {
            attempts += 1;
            match self.call(&unregister) {
                Ok(Reply::Unregistered { acknowledged, .. }) if acknowledged == published || attempts >= 3 => break acknowledged,
                // The server restarted (or lost steps in flight): republish what it lacks, then ask again.
                Ok(Reply::Unregistered { .. }) | Ok(Reply::Error(_)) | Err(ActorError::Transport(_)) | Err(ActorError::Rejected(_)) if attempts < 3 => {
                    self.recover(slots)?;
                }
                Ok(other) => return Err(ActorError::Rejected(format!("unexpected reply to UnregisterActor: {other:?}"))),
                Err(e) => return Err(e),
            }
        };
        if acknowledged != published {
            return Err(ActorError::Incomplete { published, acknowledged });
        }
        Ok((published, acknowledged))
    }
}

pub(crate) fn call(transport: &Transport, client: &ControlClient, id: u64, request: &Request) -> Result<Reply, ActorError> {
    let bytes = client.call(transport, &control::encode(id, request), CONTROL_TIMEOUT)?;
    match control::decode::<Reply>(&bytes)?.body {
        Reply::Error(e) => Err(ActorError::Rejected(format!("{:?}: {}", e.code, e.message))),
        other => Ok(other),
    }
}

/// The `config.actor.slots` env slots of an actor; slot i's episode seeds come from `seed(i)`.
pub(crate) fn make_slots(config: &Config, seed: impl Fn(u32) -> u64) -> Result<Vec<Slot>, ActorError> {
    (0..config.actor.slots)
        .map(|i| {
            Ok(Slot {
                env: env::make_with(&config.actor.env, config.actor.obs, config.actor.render)?,
                rng: SplitMix64::new(seed(i)),
                episode_return: 0.0,
                episode_success: false,
                stream: SlotStream { seq: 0, first_seq: 0, retained: VecDeque::new(), episode: 0, step_in_episode: 0 },
            })
        })
        .collect()
}

/// Creates the actor's step stream and control client, registers `slots` (leasable or not) and
/// continues their sequence numbers where the stored data ends (a restarted actor).
pub(crate) fn connect<'a>(
    transport: &'a Transport,
    config: &Config,
    actor_id: &str,
    dataset: &str,
    leasable: bool,
    metrics: &'a ActorMetrics,
    slots: &mut [Slot],
) -> Result<Link<'a>, ActorError> {
    let ns = transport.namespace();
    let obs_spec = slots[0].env.obs_spec();
    let action_spec = slots[0].env.action_spec();
    metrics.slots.set(slots.len() as i64);
    let max_payload = wire::max_step_payload(obs_spec.bytes(), action_spec.values());
    let steps_service = ns.service(&services::actor_steps(actor_id));
    let writer = StreamWriter::create(transport, &steps_service, StreamOptions { max_payload, ..StreamOptions::default() })?;
    // A server that is gone is noticed within a second, not at the end of a call's timeout.
    let client =
        ControlClient::create(transport, &ns.service(services::BUFFER_CONTROL), services::BUFFER_SERVER_PROCESS)?.fail_without_server(Duration::from_secs(1));
    let registration = ActorRegistration {
        actor: actor_id.to_owned(),
        slots: slots.len() as u32,
        env: config.actor.env.clone(),
        obs: obs_spec.clone(),
        action: action_spec.clone(),
        dataset: dataset.to_owned(),
        render: config.actor.render.to_string(),
        leasable,
        run_dir: proto::names::run_dir_identity(&config.experiment.run_dir),
    };
    let since_unix_ms = ServerStopped::now(String::new()).unix_ms;
    let (obs_kind, action_kind) = (obs_spec.kind(), action_spec.kind());
    let mut link = Link { transport, writer, client, registration, metrics, next_id: 0, since_unix_ms, obs_kind, action_kind, payload: Vec::new() };
    for (slot, seq) in slots.iter_mut().zip(link.register(CONTROL_TIMEOUT)?) {
        slot.stream.seq = seq;
        slot.stream.first_seq = seq;
    }
    Ok(link)
}

impl Slot {
    /// Counts a step's success, for envs that report one, into the episode and `metrics`.
    pub(crate) fn count_success(&mut self, metrics: &ActorMetrics) {
        if self.env.success() == Some(true) {
            metrics.success_steps.inc();
            self.episode_success = true;
        }
    }

    /// Counts a finished episode's success into `metrics` and clears it.
    pub(crate) fn end_episode(&mut self, metrics: &ActorMetrics) {
        if std::mem::take(&mut self.episode_success) {
            metrics.successful_episodes.inc();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(reward: f32) -> StepInfo {
        StepInfo { reward, discount: 1.0, is_first: false, is_last: false, is_terminal: false, success: None }
    }

    fn bytes(values: &[f32]) -> Vec<u8> {
        values.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn sanitize_publishes_a_copy_with_non_finite_values_zeroed_and_ends_the_episode() {
        let mut step = info(f32::NAN);
        let obs = bytes(&[1.5, f32::NAN, -0.0, f32::INFINITY, f32::NEG_INFINITY, f32::MAX]);
        let mut repaired = Vec::new();
        let (bad, published) = sanitize(&mut step, &obs, ObsKind::F32Vector, &mut repaired);
        assert!(bad);
        assert_eq!(published, bytes(&[1.5, 0.0, -0.0, 0.0, 0.0, f32::MAX]));
        assert_eq!((step.reward, step.is_last), (0.0, true));

        let mut step = info(2.0);
        let obs = bytes(&[0.25, -3.0, f32::MIN_POSITIVE]);
        let mut repaired = vec![7; 3];
        let (bad, published) = sanitize(&mut step, &obs, ObsKind::F32Vector, &mut repaired);
        assert!(!bad);
        assert_eq!((published, step), (&obs[..], info(2.0)));
        assert_eq!(repaired, vec![7; 3], "a good step is published as it is, without a copy");
    }

    #[test]
    fn sanitize_leaves_image_bytes_alone() {
        let mut step = info(1.0);
        let pixels = vec![0xff; 64];
        let mut repaired = Vec::new();
        let (bad, published) = sanitize(&mut step, &pixels, ObsKind::U8Image, &mut repaired);
        assert!(!bad);
        assert_eq!(published, &pixels[..]);
    }
}

#[cfg(test)]
mod success_tests {
    use std::collections::VecDeque;

    use proto::control::{ActionSpec, ObsSpec};
    use proto::rng::SplitMix64;

    use super::*;
    use crate::env::{Env, Observation, Step};

    /// An env whose steps succeed where `plan` says so (`None`: no success criterion).
    struct Planned {
        plan: Vec<Option<bool>>,
        t: usize,
    }

    impl Env for Planned {
        fn obs_spec(&self) -> ObsSpec {
            ObsSpec::Vector { dim: 1 }
        }
        fn action_spec(&self) -> ActionSpec {
            ActionSpec::Discrete { n: 1 }
        }
        fn reset(&mut self, _seed: u64) -> Step {
            Step { obs: Observation::Vector(vec![0.0]), reward: 0.0, discount: 1.0, is_first: true, is_last: false, is_terminal: false }
        }
        fn step(&mut self, _action: &[f32]) -> Step {
            self.t += 1;
            Step { obs: Observation::Vector(vec![0.0]), reward: 0.0, discount: 1.0, is_first: false, is_last: false, is_terminal: false }
        }
        fn success(&self) -> Option<bool> {
            self.plan[self.t]
        }
    }

    fn slot(plan: Vec<Option<bool>>) -> Slot {
        let stream = SlotStream { seq: 0, first_seq: 0, retained: VecDeque::new(), episode: 0, step_in_episode: 0 };
        Slot { env: Box::new(Planned { plan, t: 0 }), rng: SplitMix64::new(0), episode_return: 0.0, episode_success: false, stream }
    }

    /// Steps the slot through its plan, ending an episode after each of `ends`' steps.
    fn play(metrics: &ActorMetrics, slot: &mut Slot, steps: usize, ends: &[usize]) {
        for t in 1..=steps {
            slot.env.step(&[0.0]);
            slot.count_success(metrics);
            if ends.contains(&t) {
                slot.end_episode(metrics);
            }
        }
    }

    #[test]
    fn successful_steps_and_episodes_are_counted_once_each_and_envs_without_success_count_none() {
        let m = ActorMetrics::new();
        // Episode 1 (steps 1-3) succeeds twice, episode 2 (steps 4-5) never, episode 3 (step 6) once.
        let mut s = slot(vec![None, Some(false), Some(true), Some(true), Some(false), Some(false), Some(true)]);
        play(&m, &mut s, 6, &[3, 5, 6]);
        assert_eq!((m.success_steps.get(), m.successful_episodes.get()), (3, 2));
        let mut none = slot(vec![None; 4]);
        play(&m, &mut none, 3, &[3]);
        assert_eq!((m.success_steps.get(), m.successful_episodes.get()), (3, 2), "no success criterion, nothing counted");
    }
}
