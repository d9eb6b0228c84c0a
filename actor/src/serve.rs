//! `actor serve`: K slots of one env that step only under a lease.
//!
//! The actor registers its slots with the buffer-server as leasable and polls it for its leases
//! (every [`POLL_IDLE`], or [`POLL_BUSY`] while slots run; the poll is also its sign of life). A
//! lease names its holder (a learner), the slots, the mode (`train`: steps are stored into the
//! actor's dataset; `eval`: steps carry the `EVAL` flag and are never stored), the amount per slot
//! and a seed. For each new lease the actor connects to the holder's action stream (anew once all
//! the holder's leases ended: it may have restarted) and waits until the holder — the same process
//! incarnation, not a killed predecessor of its name — reads its step stream; then it resets the lease's slots (episode seeds drawn from the
//! lease seed and the slot's position in the lease) and publishes the first step of each. From then on every step waits
//! for the holder's action that answers it (matched by lease, slot and the step's `stream_seq`).
//!
//! A lease ends when its amount is done on every slot (`Steps(n)`: the n-th step after the reset
//! is marked `is_last`, a truncation; `Episodes(n)`: after n episodes), when the holder sends no
//! action for `actor.action_timeout_ms` (the actor gives the lease back and logs it; a *hold*, an
//! action payload with the `HOLD` flag, keeps a step waiting and restarts its timeout), or when the
//! buffer-server revokes it (the holder's heartbeats stopped). Its slots then go idle and the next
//! lease resets them. An env failure (a non-finite reward or observation, e.g. NaN physics) ends
//! the episode with the `ENV_FAILURE` flag and a log line; the slot resets and the lease goes on.
//!
//! Durability is the link's, shared with the pipeline actor: train steps are kept until the server
//! reports them durable, and republished to a restarted server ([`crate::link`]).
use std::collections::{HashMap, HashSet};
use std::time::{Duration, Instant};

use proto::config::Config;
use proto::control::{ActionSpec, Assignment, LeaseAmount, LeaseMode, Reply, Request};
use proto::names::services;
use proto::rng::SplitMix64;
use proto::transport::{PendingReader, Polled, StreamOptions, StreamReader, Transport};
use proto::wire::{step_flags, ActionKind, ActionView, ObsKind, PayloadKind};
use serde::Serialize;

use crate::link::{connect, make_slots, sanitize, ActorError, Link, Outgoing, Slot};
use crate::metrics::ActorMetrics;

/// Poll interval while no slot runs.
pub const POLL_IDLE: Duration = Duration::from_millis(25);
/// Poll interval while slots run (revocations arrive this late at most, plus the server's turn).
pub const POLL_BUSY: Duration = Duration::from_millis(100);
/// How often train steps the server holds durably are released from the resend buffer.
const TRIM_EVERY: Duration = Duration::from_secs(1);

/// What `actor serve` did, printed as JSON when it stops.
#[derive(Debug, Clone, Serialize)]
pub struct ServeSummary {
    pub actor: String,
    pub env: String,
    pub slots: u32,
    /// Leases served, by how they ended.
    pub leases_done: u64,
    pub leases_action_timeout: u64,
    pub leases_revoked: u64,
    /// Holds received: steps a lease holder kept waiting, restarting their action timeout.
    pub action_holds: u64,
    /// Steps published under train leases (stored) and eval leases (not stored).
    pub train_steps: u64,
    pub eval_steps: u64,
    pub episodes: u64,
    pub env_failures: u64,
    /// Per slot: train steps published (ever, this actor id) and held durably by the server.
    pub published: Vec<u64>,
    pub acknowledged: Vec<u64>,
    pub reconnects: u64,
}

/// A leased slot.
struct Run {
    lease_id: u64,
    eval: bool,
    amount: LeaseAmount,
    rng: SplitMix64,
    /// Actions applied (env steps) and episodes finished under this lease.
    steps: u64,
    episodes: u64,
    /// Next thing to publish is a reset.
    needs_reset: bool,
    /// The state the slot's first episode starts at (DMC; the lease's `start`), until used.
    start: Option<String>,
    /// The published step that waits for its action: (stream_seq, since).
    awaiting: Option<(u64, Instant)>,
    done: bool,
}

struct LeaseState {
    assignment: Assignment,
    /// The holder reads our steps and we read its actions: the slots may start.
    started: bool,
    since: Instant,
}

enum ActionStream {
    Connecting(PendingReader),
    Reading(StreamReader),
}

fn lease_seed(seed: u64, slot: u32) -> u64 {
    seed ^ (slot as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// The action for a step of `spec`, checked: a discrete index in range, or a finite vector clipped
/// into the box.
fn checked_action(spec: &ActionSpec, view: &ActionView<'_>, out: &mut Vec<f32>) -> Result<(), String> {
    out.clear();
    out.extend(view.values());
    match *spec {
        ActionSpec::Discrete { n } => {
            let a = out.first().copied().unwrap_or(f32::NAN);
            if view.meta.action_kind != ActionKind::Discrete || out.len() != 1 || !(a >= 0.0 && a < n as f32 && a.fract() == 0.0) {
                return Err(format!("expected one discrete action index in 0..{n}, got {:?} {out:?}", view.meta.action_kind));
            }
        }
        ActionSpec::Continuous { dim, low, high } => {
            if view.meta.action_kind != ActionKind::Continuous || out.len() != dim as usize || out.iter().any(|x| !x.is_finite()) {
                return Err(format!("expected {dim} finite continuous values, got {:?} {out:?}", view.meta.action_kind));
            }
            for x in out.iter_mut() {
                *x = x.clamp(low, high);
            }
        }
    }
    Ok(())
}

/// Serves leases on `config.actor.slots` slots until SIGINT/SIGTERM; train steps go to `dataset`.
pub fn serve(config: &Config, actor_id: &str, dataset: &str, metrics: &ActorMetrics, stop: proto::transport::Stop) -> Result<ServeSummary, ActorError> {
    let transport = Transport::open(&config.experiment.namespace(), &services::actor_process(actor_id))?.stopped_by(stop);
    let mut serving = Serving::start(&transport, config, actor_id, dataset, metrics)?;
    while !transport.termination_requested() {
        serving.turn()?;
    }
    tracing::info!("termination requested: unregistering once every train step is durable");
    serving.finish()
}

/// `actor serve` between two turns of its loop. One turn: (1) poll the lease book, (2) complete
/// handshakes, (3) reset the slots of started leases, (4) step the slots the holders' actions
/// answer, (5) give up on holders that stopped answering, (6) give back leases that are done;
/// then flush, release durable steps, and wait a little if nothing happened.
struct Serving<'a> {
    transport: &'a Transport,
    actor_id: String,
    action_timeout: Duration,
    slots: Slots<'a>,
    leases: HashMap<u64, LeaseState>,
    /// Leases we ended ourselves; ignored in polls until the server forgets them too.
    given_back: HashSet<u64>,
    /// Action streams, by holder.
    streams: HashMap<String, ActionStream>,
    next_poll: Instant,
    last_poll: Instant,
    next_trim: Instant,
}

/// The env slots, their leases' runs and the link they publish on: what a reset or an action
/// touches.
struct Slots<'a> {
    link: Link<'a>,
    slots: Vec<Slot>,
    runs: Vec<Option<Run>>,
    metrics: &'a ActorMetrics,
    summary: ServeSummary,
    action_spec: ActionSpec,
    obs_kind: ObsKind,
    zero_action: Vec<f32>,
    /// Where envs that do not keep their own observation bytes write them, and where a step's
    /// non-finite values are fixed (see `sanitize`).
    scratch: Vec<u8>,
    repaired: Vec<u8>,
    /// The action being applied, checked.
    action: Vec<f32>,
}

/// Logs a part of the loop that held it up for long (everything here should take µs).
struct Laps(Instant);

impl Laps {
    fn lap(&mut self, what: &str) {
        let took = self.0.elapsed();
        if took > Duration::from_millis(500) {
            tracing::warn!(ms = took.as_millis() as u64, part = what, "a part of the actor loop took long");
        }
        self.0 = Instant::now();
    }
}

impl<'a> Serving<'a> {
    fn start(transport: &'a Transport, config: &Config, actor_id: &str, dataset: &str, metrics: &'a ActorMetrics) -> Result<Self, ActorError> {
        let slots_n = config.actor.slots;
        // Episode seeds come from each lease's seed.
        let mut slots = make_slots(config, |_| 0)?;
        let action_spec = slots[0].env.action_spec();
        let obs_kind = slots[0].env.obs_spec().kind();
        let link = connect(transport, config, actor_id, dataset, true, metrics, &mut slots)?;
        tracing::info!(actor = actor_id, env = %config.actor.env, slots = slots_n, dataset, "registered; serving leases");
        let summary = ServeSummary {
            actor: actor_id.to_owned(),
            env: config.actor.env.clone(),
            slots: slots_n,
            leases_done: 0,
            leases_action_timeout: 0,
            leases_revoked: 0,
            action_holds: 0,
            train_steps: 0,
            eval_steps: 0,
            episodes: 0,
            env_failures: 0,
            published: vec![],
            acknowledged: vec![],
            reconnects: 0,
        };
        let slots = Slots {
            link,
            slots,
            runs: (0..slots_n).map(|_| None).collect(),
            metrics,
            summary,
            zero_action: vec![0.0f32; action_spec.values() as usize],
            action_spec,
            obs_kind,
            scratch: Vec::new(),
            repaired: Vec::new(),
            action: Vec::new(),
        };
        slots.set_gauges();
        let now = Instant::now();
        Ok(Serving {
            transport,
            actor_id: actor_id.to_owned(),
            action_timeout: Duration::from_millis(config.actor.action_timeout_ms),
            slots,
            leases: HashMap::new(),
            given_back: HashSet::new(),
            streams: HashMap::new(),
            next_poll: now,
            last_poll: now,
            next_trim: now + TRIM_EVERY,
        })
    }

    /// One turn of the loop.
    fn turn(&mut self) -> Result<(), ActorError> {
        let now = Instant::now();
        let mut laps = Laps(now);
        if now >= self.next_poll {
            self.poll(now)?;
        }
        laps.lap("before 2. Handshakes");
        let mut busy = self.handshakes(now)?;
        laps.lap("before 3. Resets");
        busy |= self.resets()?;
        laps.lap("before 4. Actions");
        busy |= self.actions()?;
        laps.lap("before 5. Holders");
        self.slots.time_out(self.action_timeout);
        laps.lap("before 6. Leases done");
        busy |= self.give_back_finished()?;
        laps.lap("before flush");
        if busy {
            self.slots.link.writer.flush(self.transport);
        }
        laps.lap("flush");
        if Instant::now() >= self.next_trim {
            self.next_trim = Instant::now() + TRIM_EVERY;
            self.slots.link.trim(&mut self.slots.slots)?;
        }
        laps.lap("trim");
        if !busy {
            let until_poll = self.next_poll.saturating_duration_since(Instant::now());
            self.transport.wait(until_poll.min(Duration::from_millis(5)))?;
        }
        Ok(())
    }

    /// Unregisters once every train step is durable; the summary.
    fn finish(mut self) -> Result<ServeSummary, ActorError> {
        let (published, acknowledged) = self.slots.link.unregister(&mut self.slots.slots)?;
        let mut summary = self.slots.summary;
        summary.published = published;
        summary.acknowledged = acknowledged;
        summary.reconnects = self.slots.metrics.reconnects.get();
        summary.env_failures = self.slots.metrics.env_failures.get();
        Ok(summary)
    }

    /// Phase 1: polls the lease book: revoked leases free their slots, new ones take theirs.
    fn poll(&mut self, now: Instant) -> Result<(), ActorError> {
        let running = self.slots.runs.iter().any(|r| r.is_some());
        self.next_poll = now + if running { POLL_BUSY } else { POLL_IDLE };
        let asked = Instant::now();
        let reply = self.slots.link.call(&Request::ActorPoll { actor: self.actor_id.clone() });
        if asked.elapsed() > Duration::from_millis(500) {
            tracing::warn!(ms = asked.elapsed().as_millis() as u64, "the buffer-server took long to answer a poll");
        }
        if now.duration_since(self.last_poll) > Duration::from_secs(1) {
            tracing::warn!(ms = now.duration_since(self.last_poll).as_millis() as u64, "polls were delayed");
        }
        self.last_poll = now;
        let assigned = match reply {
            Ok(Reply::Assignments { leases }) => leases,
            Ok(other) => {
                tracing::warn!(reply = ?other, "unexpected reply to a poll");
                return Ok(());
            }
            Err(ActorError::Transport(_)) | Err(ActorError::Rejected(_)) => {
                // The server restarted (it does not know us) or is gone: register again. Its
                // lease book starts empty, so every lease is over.
                self.slots.link.recover(&mut self.slots.slots)?;
                vec![]
            }
            Err(e) => return Err(e),
        };
        let live: HashSet<u64> = assigned.iter().map(|a| a.lease_id).collect();
        self.given_back.retain(|id| live.contains(id));
        self.revoke_all_but(&live);
        // Streams of learners we no longer serve are dropped, before new leases are read: a
        // learner restarted under its name (revoked and granted again between two polls) gets a
        // new action stream, not the one of its dead predecessor.
        let leases = &self.leases;
        self.streams.retain(|learner, _| leases.values().any(|l| &l.assignment.learner == learner));
        for a in assigned {
            if !self.leases.contains_key(&a.lease_id) && !self.given_back.contains(&a.lease_id) {
                self.assign(a, now)?;
            }
        }
        self.slots.set_gauges();
        Ok(())
    }

    /// Leases the server no longer lists were revoked: their slots go idle.
    fn revoke_all_but(&mut self, live: &HashSet<u64>) {
        let revoked: Vec<u64> = self.leases.keys().filter(|id| !live.contains(id)).copied().collect();
        for id in revoked {
            let l = self.leases.remove(&id).expect("listed above");
            tracing::warn!(lease = id, learner = %l.assignment.learner, "lease revoked by the buffer-server; slots idle");
            self.slots.metrics.leases.with_label_values(&["revoked"]).inc();
            self.slots.summary.leases_revoked += 1;
            for &s in &l.assignment.slots {
                self.slots.runs[s as usize] = None;
            }
        }
    }

    /// Takes a new lease: its slots, and a connection to its holder's actions.
    fn assign(&mut self, a: Assignment, now: Instant) -> Result<(), ActorError> {
        let runs = &mut self.slots.runs;
        if a.slots.iter().any(|&s| s as usize >= runs.len() || runs[s as usize].is_some()) {
            tracing::error!(lease = a.lease_id, slots = ?a.slots, "lease names slots that are out of range or busy; ignored");
            return Ok(());
        }
        tracing::info!(lease = a.lease_id, learner = %a.learner, slots = ?a.slots, mode = ?a.mode, amount = ?a.amount, "lease assigned");
        if !self.streams.contains_key(&a.learner) {
            let service = self.transport.namespace().service(&services::learner_actions(&a.learner));
            let holder = services::learner_process(&a.learner);
            let pending = PendingReader::start(self.transport, &service, &holder, &StreamOptions::for_actions(), self.action_timeout)?;
            self.streams.insert(a.learner.clone(), ActionStream::Connecting(pending));
        }
        let eval = matches!(a.mode, LeaseMode::Eval);
        // Seeded by the slot's position in the lease, not by which slot it got: the same lease
        // seed gives the same episodes on any free slot (`learner analyze`).
        for (k, &s) in a.slots.iter().enumerate() {
            runs[s as usize] = Some(Run {
                lease_id: a.lease_id,
                eval,
                amount: a.amount,
                rng: SplitMix64::new(lease_seed(a.seed, k as u32)),
                steps: 0,
                episodes: 0,
                needs_reset: true,
                start: a.start.clone(),
                awaiting: None,
                done: false,
            });
        }
        self.leases.insert(a.lease_id, LeaseState { assignment: a, started: false, since: now });
        Ok(())
    }

    /// Phase 2: handshakes: learners connecting to our steps, our readers of their actions; a lease
    /// starts once its holder reads our steps and we read its actions.
    fn handshakes(&mut self, now: Instant) -> Result<bool, ActorError> {
        let mut busy = self.slots.link.writer.accept_readers(self.transport)? > 0;
        let connecting: Vec<String> =
            self.streams.iter().filter(|(_, s)| matches!(s, ActionStream::Connecting(_))).map(|(learner, _)| learner.clone()).collect();
        for learner in connecting {
            let Some(ActionStream::Connecting(p)) = self.streams.remove(&learner) else { unreachable!("listed as connecting") };
            match p.poll(self.transport) {
                Ok(Polled::Ready(r)) => {
                    tracing::info!(learner = %learner, "reading the learner's actions");
                    self.streams.insert(learner, ActionStream::Reading(r));
                    busy = true;
                }
                Ok(Polled::Pending(p)) => {
                    self.streams.insert(learner, ActionStream::Connecting(p));
                }
                Err(e) => tracing::warn!(learner = %learner, error = %e, "could not connect to the learner's actions; its leases will time out"),
            }
        }
        for l in self.leases.values_mut().filter(|l| !l.started) {
            let holder = services::learner_process(&l.assignment.learner);
            // The process whose actions we read must be the one that reads our steps: a reader of
            // the holder's name from before a restart (killed, never unsubscribed) does not count,
            // or the first steps would go to nobody and the lease would hang until its timeout.
            let writer = match self.streams.get(&l.assignment.learner) {
                Some(ActionStream::Reading(r)) => Some(r.writer_incarnation()),
                _ => None,
            };
            if writer.is_some() && self.slots.link.writer.reader_incarnation(&holder) == writer {
                l.started = true;
            } else if now.duration_since(l.since) > self.action_timeout {
                tracing::warn!(lease = l.assignment.lease_id, learner = %l.assignment.learner, "the holder never connected; giving the lease back");
                for &s in &l.assignment.slots {
                    if let Some(r) = self.slots.runs[s as usize].as_mut() {
                        r.done = true;
                    }
                }
            }
        }
        Ok(busy)
    }

    /// Phase 3: resets the slots of started leases that begin an episode.
    fn resets(&mut self) -> Result<bool, ActorError> {
        let mut busy = false;
        for i in 0..self.slots.slots.len() {
            let Some(run) = self.slots.runs[i].as_ref() else { continue };
            let Some(lease) = self.leases.get(&run.lease_id).filter(|l| l.started) else { continue };
            if run.needs_reset && !run.done {
                self.slots.reset(i, &lease.assignment.learner)?;
                busy = true;
            }
        }
        Ok(busy)
    }

    /// Phase 4: applies the actions that arrived.
    fn actions(&mut self) -> Result<bool, ActorError> {
        let mut stepped = false;
        for stream in self.streams.values_mut() {
            let ActionStream::Reading(reader) = stream else { continue };
            while let Some(frame) = reader.try_recv()? {
                match (frame.header().validate(frame.payload().len()), ActionView::decode(frame.payload())) {
                    (Ok(PayloadKind::Action), Ok(view)) => stepped |= self.slots.apply(&view)?,
                    (kind, v) => tracing::warn!(?kind, error = ?v.err(), "dropped a frame on an action stream that is not a valid action"),
                }
            }
        }
        Ok(stepped)
    }

    /// Phase 6: leases done on every slot go back.
    fn give_back_finished(&mut self) -> Result<bool, ActorError> {
        let runs = &self.slots.runs;
        let finished: Vec<u64> = self
            .leases
            .iter()
            .filter(|(_, l)| l.assignment.slots.iter().all(|&s| runs[s as usize].as_ref().is_none_or(|r| r.done)))
            .map(|(id, _)| *id)
            .collect();
        for &id in &finished {
            let l = self.leases.remove(&id).expect("listed above");
            let timed_out = l.assignment.slots.iter().any(|&s| self.slots.runs[s as usize].as_ref().is_some_and(|r| r.steps_short()));
            let end = if timed_out { "action_timeout" } else { "done" };
            self.slots.metrics.leases.with_label_values(&[end]).inc();
            if timed_out {
                self.slots.summary.leases_action_timeout += 1;
            } else {
                self.slots.summary.leases_done += 1;
            }
            for &s in &l.assignment.slots {
                self.slots.runs[s as usize] = None;
            }
            self.given_back.insert(id);
            tracing::info!(lease = id, end, "lease over; slots idle");
            match self.slots.link.call(&Request::LeaseRelease { lease_id: id }) {
                Ok(_) => {}
                Err(ActorError::Transport(e)) => tracing::warn!(lease = id, error = %e, "could not give the lease back (the server will end it)"),
                Err(ActorError::Rejected(e)) => tracing::warn!(lease = id, error = %e, "the server refused the release"),
                Err(e) => return Err(e),
            }
            self.slots.set_gauges();
        }
        Ok(!finished.is_empty())
    }
}

impl Slots<'_> {
    fn set_gauges(&self) {
        let (mut idle, mut train, mut eval) = (0, 0, 0);
        for r in &self.runs {
            match r {
                None => idle += 1,
                Some(r) if r.eval => eval += 1,
                Some(_) => train += 1,
            }
        }
        self.metrics.lease_slots.with_label_values(&["idle"]).set(idle);
        self.metrics.lease_slots.with_label_values(&["train"]).set(train);
        self.metrics.lease_slots.with_label_values(&["eval"]).set(eval);
    }

    /// Starts an episode on slot `i` (its run is of a started lease held by `learner`) and
    /// publishes its first step.
    fn reset(&mut self, i: usize, learner: &str) -> Result<(), ActorError> {
        let (slot, run) = (&mut self.slots[i], self.runs[i].as_mut().expect("a leased slot"));
        run.needs_reset = false;
        slot.stream.step_in_episode = 0;
        slot.episode_return = 0.0;
        slot.episode_success = false;
        let seed = run.rng.next_u64();
        let (mut step, obs) = match run.start.take() {
            None => slot.env.reset_into(seed, &mut self.scratch),
            Some(start) => match slot.env.reset_at_into(seed, &start, &mut self.scratch) {
                Ok(s) => s,
                Err(why) => {
                    tracing::error!(lease = run.lease_id, %learner, slot = i, %why, "the lease's start state does not fit this env; giving the lease back");
                    run.done = true;
                    return Ok(());
                }
            },
        };
        let (failed, obs) = sanitize(&mut step, obs, self.obs_kind, &mut self.repaired);
        let flags = if run.eval { step_flags::EVAL } else { 0 } | if failed { step_flags::ENV_FAILURE } else { 0 } | step_flags::of_success(step.success);
        let out = Outgoing { slot: i as u32, step: &step, obs, action: &self.zero_action, lease_id: run.lease_id, flags };
        let seq = self.link.publish(&mut slot.stream, out)?;
        slot.count_success(self.metrics);
        count(&mut self.summary, run.eval);
        if failed {
            end_failed(i, slot, run, self.metrics);
        } else {
            run.awaiting = Some((seq, Instant::now()));
        }
        Ok(())
    }

    /// Applies one action of a holder: a hold restarts its step's timeout; an action that answers
    /// the step its slot waits on steps the env and publishes the result. Returns whether a slot
    /// stepped.
    fn apply(&mut self, view: &ActionView<'_>) -> Result<bool, ActorError> {
        let i = view.meta.slot as usize;
        let Some(run) = self.runs.get_mut(i).and_then(|r| r.as_mut()) else { return Ok(false) };
        if run.lease_id != view.meta.lease_id || run.awaiting.map(|a| a.0) != Some(view.meta.responds_to_seq) {
            // An action of an ended lease, or for a step already answered.
            return Ok(false);
        }
        if view.meta.hold {
            // The holder keeps the step waiting: its action timeout starts again.
            run.awaiting = Some((view.meta.responds_to_seq, Instant::now()));
            self.metrics.action_holds.inc();
            self.summary.action_holds += 1;
            return Ok(false);
        }
        if let Err(why) = checked_action(&self.action_spec, view, &mut self.action) {
            tracing::warn!(lease = run.lease_id, slot = i, %why, "dropped an invalid action; the slot keeps waiting");
            return Ok(false);
        }
        let (_, since) = run.awaiting.take().expect("checked above");
        self.metrics.action_wait.observe(since.elapsed().as_secs_f64());
        let slot = &mut self.slots[i];
        slot.stream.step_in_episode += 1;
        let (mut step, obs) = slot.env.step_into(&self.action, &mut self.scratch);
        run.steps += 1;
        let (failed, obs) = sanitize(&mut step, obs, self.obs_kind, &mut self.repaired);
        let flags = if run.eval { step_flags::EVAL } else { 0 } | if failed { step_flags::ENV_FAILURE } else { 0 } | step_flags::of_success(step.success);
        let amount_done = match run.amount {
            LeaseAmount::Steps(n) => run.steps >= n,
            LeaseAmount::Episodes(n) => step.is_last && run.episodes + 1 >= n,
        };
        if amount_done && !step.is_last {
            // The lease's last step: a truncation.
            step.is_last = true;
        }
        slot.episode_return += step.reward as f64;
        let out = Outgoing { slot: i as u32, step: &step, obs, action: &self.action, lease_id: run.lease_id, flags };
        let seq = self.link.publish(&mut slot.stream, out)?;
        slot.count_success(self.metrics);
        count(&mut self.summary, run.eval);
        if failed {
            end_failed(i, slot, run, self.metrics);
        }
        if step.is_last {
            run.episodes += 1;
            slot.stream.episode += 1;
            self.summary.episodes += 1;
            self.metrics.episodes.inc();
            slot.end_episode(self.metrics);
            run.needs_reset = true;
        }
        if amount_done {
            run.done = true;
        } else if !step.is_last {
            run.awaiting = Some((seq, Instant::now()));
        }
        Ok(true)
    }

    /// Phase 5: slots whose holder sent no action within `timeout` are done: their lease goes back.
    fn time_out(&mut self, timeout: Duration) {
        let now = Instant::now();
        for (i, r) in self.runs.iter_mut().enumerate() {
            let Some(run) = r.as_mut() else { continue };
            if run.awaiting.is_some_and(|(_, since)| now.duration_since(since) > timeout) {
                tracing::warn!(
                    lease = run.lease_id,
                    slot = i,
                    timeout_ms = timeout.as_millis() as u64,
                    "no action from the lease holder in time; giving the lease back"
                );
                run.done = true;
                run.awaiting = None;
            }
        }
    }
}

/// Counts a published step in the summary.
fn count(summary: &mut ServeSummary, eval: bool) {
    if eval {
        summary.eval_steps += 1;
    } else {
        summary.train_steps += 1;
    }
}

impl Run {
    /// Whether the lease ended before its amount was done (the holder stopped answering).
    fn steps_short(&self) -> bool {
        match self.amount {
            LeaseAmount::Steps(n) => self.steps < n,
            LeaseAmount::Episodes(n) => self.episodes < n,
        }
    }
}

fn end_failed(i: usize, slot: &mut Slot, run: &mut Run, metrics: &ActorMetrics) {
    metrics.env_failures.inc();
    tracing::error!(
        slot = i,
        lease = run.lease_id,
        episode = slot.stream.episode,
        step = slot.stream.step_in_episode,
        "env failure (non-finite physics); episode ended"
    );
    run.needs_reset = true;
    run.awaiting = None;
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::wire;

    #[test]
    fn lease_seeds_differ_per_slot_and_lease() {
        assert_ne!(lease_seed(1, 0), lease_seed(1, 1));
        assert_ne!(lease_seed(1, 0), lease_seed(2, 0));
        assert_eq!(lease_seed(5, 3), lease_seed(5, 3));
    }

    #[test]
    fn actions_are_checked_against_the_spec() {
        let encode = |kind: ActionKind, values: &[f32]| {
            let meta = wire::ActionMeta { lease_id: 1, responds_to_seq: 0, slot: 0, action_kind: kind, action_len: values.len() as u32, hold: false };
            let mut buf = vec![0u8; wire::ACTION_META_BYTES + 4 * values.len()];
            wire::encode_action(&meta, values, &mut buf).unwrap();
            buf
        };
        let mut out = Vec::new();
        let discrete = ActionSpec::Discrete { n: 3 };
        for (v, ok) in [(0.0, true), (2.0, true), (3.0, false), (-1.0, false), (1.5, false), (f32::NAN, false)] {
            let buf = encode(ActionKind::Discrete, &[v]);
            assert_eq!(checked_action(&discrete, &ActionView::decode(&buf).unwrap(), &mut out).is_ok(), ok, "{v}");
        }
        let boxed = ActionSpec::Continuous { dim: 2, low: -1.0, high: 1.0 };
        let buf = encode(ActionKind::Continuous, &[2.0, -0.5]);
        checked_action(&boxed, &ActionView::decode(&buf).unwrap(), &mut out).unwrap();
        assert_eq!(out, vec![1.0, -0.5]);
        let buf = encode(ActionKind::Continuous, &[0.0]);
        assert!(checked_action(&boxed, &ActionView::decode(&buf).unwrap(), &mut out).is_err());
        let buf = encode(ActionKind::Continuous, &[0.0, f32::INFINITY]);
        assert!(checked_action(&boxed, &ActionView::decode(&buf).unwrap(), &mut out).is_err());
    }
}
