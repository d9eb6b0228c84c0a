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
//! Durability is the pipeline actor's: train steps are kept until the server reports them durable,
//! and republished to a restarted server ([`crate::pipeline`]).
use std::collections::{HashMap, HashSet};
use std::time::{Duration, Instant};

use proto::config::Config;
use proto::control::{ActionSpec, Assignment, LeaseAmount, LeaseMode, Reply, Request};
use proto::names::services;
use proto::rng::SplitMix64;
use proto::transport::{PendingReader, Polled, StreamOptions, StreamReader, Transport};
use proto::wire::{step_flags, ActionKind, ActionView, PayloadKind};
use serde::Serialize;

use crate::metrics::ActorMetrics;
use crate::pipeline::{action_len, connect, make_slots, obs_kind, publish_step, sanitize, ActorError, Slot};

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
pub fn serve(config: &Config, actor_id: &str, dataset: &str, metrics: &ActorMetrics) -> Result<ServeSummary, ActorError> {
    let ns = config.experiment.namespace();
    let transport = Transport::open(&ns, &services::actor_process(actor_id))?;
    let slots_n = config.actor.slots;
    // Episode seeds come from each lease's seed.
    let mut slots = make_slots(config, |_| 0)?;
    let action_spec = slots[0].env.action_spec();
    let obs_kind = obs_kind(&slots[0].env.obs_spec());
    let mut link = connect(&transport, config, actor_id, dataset, true, metrics, &mut slots)?;
    tracing::info!(actor = actor_id, env = %config.actor.env, slots = slots_n, dataset, "registered; serving leases");
    let action_timeout = Duration::from_millis(config.actor.action_timeout_ms);

    let mut summary = ServeSummary {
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
    let mut runs: Vec<Option<Run>> = (0..slots_n).map(|_| None).collect();
    let mut leases: HashMap<u64, LeaseState> = HashMap::new();
    // Leases we ended ourselves; ignored in polls until the server forgets them too.
    let mut given_back: HashSet<u64> = HashSet::new();
    let mut streams: HashMap<String, ActionStream> = HashMap::new();
    let mut next_poll = Instant::now();
    let mut last_poll = Instant::now();
    let mut next_trim = Instant::now() + TRIM_EVERY;
    let zero_action = vec![0.0f32; action_len(&action_spec) as usize];
    // Where envs that do not keep their own observation bytes write them, and where a step's
    // non-finite values are fixed (see `sanitize`).
    let (mut scratch, mut repaired) = (Vec::new(), Vec::new());
    let mut payload = Vec::new();
    let mut action = Vec::new();
    let set_gauges = |runs: &[Option<Run>]| {
        let (mut idle, mut train, mut eval) = (0, 0, 0);
        for r in runs {
            match r {
                None => idle += 1,
                Some(r) if r.eval => eval += 1,
                Some(_) => train += 1,
            }
        }
        metrics.lease_slots.with_label_values(&["idle"]).set(idle);
        metrics.lease_slots.with_label_values(&["train"]).set(train);
        metrics.lease_slots.with_label_values(&["eval"]).set(eval);
    };
    set_gauges(&runs);

    // Logs a part of the loop that held it up for long (everything here should take µs).
    let section = |mark: &mut Instant, what: &str| {
        let took = mark.elapsed();
        if took > Duration::from_millis(500) {
            tracing::warn!(ms = took.as_millis() as u64, part = what, "a part of the actor loop took long");
        }
        *mark = Instant::now();
    };
    while !transport.termination_requested() {
        let mut busy = false;
        let now = Instant::now();
        let mut mark = now;

        // 1. Poll the lease book.
        if now >= next_poll {
            let running = runs.iter().any(|r| r.is_some());
            next_poll = now + if running { POLL_BUSY } else { POLL_IDLE };
            let asked = Instant::now();
            let reply = link.call(&Request::ActorPoll { actor: actor_id.to_owned() });
            if asked.elapsed() > Duration::from_millis(500) {
                tracing::warn!(ms = asked.elapsed().as_millis() as u64, "the buffer-server took long to answer a poll");
            }
            if now.duration_since(last_poll) > Duration::from_secs(1) {
                tracing::warn!(ms = now.duration_since(last_poll).as_millis() as u64, "polls were delayed");
            }
            last_poll = now;
            let assigned = match reply {
                Ok(Reply::Assignments { leases }) => Some(leases),
                Ok(other) => {
                    tracing::warn!(reply = ?other, "unexpected reply to a poll");
                    None
                }
                Err(ActorError::Transport(_)) | Err(ActorError::Rejected(_)) => {
                    // The server restarted (it does not know us) or is gone: register again. Its
                    // lease book starts empty, so every lease is over.
                    link.recover(&mut slots)?;
                    Some(vec![])
                }
                Err(e) => return Err(e),
            };
            if let Some(assigned) = assigned {
                let live: HashSet<u64> = assigned.iter().map(|a| a.lease_id).collect();
                given_back.retain(|id| live.contains(id));
                // Revoked leases: their slots go idle.
                let revoked: Vec<u64> = leases.keys().filter(|id| !live.contains(id)).copied().collect();
                for id in revoked {
                    let l = leases.remove(&id).expect("listed above");
                    tracing::warn!(lease = id, learner = %l.assignment.learner, "lease revoked by the buffer-server; slots idle");
                    metrics.leases.with_label_values(&["revoked"]).inc();
                    summary.leases_revoked += 1;
                    for &s in &l.assignment.slots {
                        runs[s as usize] = None;
                    }
                }
                // Streams of learners we no longer serve are dropped, before new leases are read:
                // a learner restarted under its name (revoked and granted again between two polls)
                // gets a new action stream, not the one of its dead predecessor.
                streams.retain(|learner, _| leases.values().any(|l| &l.assignment.learner == learner));
                for a in assigned {
                    if leases.contains_key(&a.lease_id) || given_back.contains(&a.lease_id) {
                        continue;
                    }
                    if a.slots.iter().any(|&s| s >= slots_n || runs[s as usize].is_some()) {
                        tracing::error!(lease = a.lease_id, slots = ?a.slots, "lease names slots that are out of range or busy; ignored");
                        continue;
                    }
                    tracing::info!(lease = a.lease_id, learner = %a.learner, slots = ?a.slots, mode = ?a.mode, amount = ?a.amount, "lease assigned");
                    if !streams.contains_key(&a.learner) {
                        let service = ns.service(&services::learner_actions(&a.learner));
                        let pending = PendingReader::start(
                            &transport,
                            &service,
                            &services::learner_process(&a.learner),
                            &StreamOptions::for_actions(),
                            action_timeout,
                        )?;
                        streams.insert(a.learner.clone(), ActionStream::Connecting(pending));
                    }
                    let eval = matches!(a.mode, LeaseMode::Eval);
                    // Seeded by the slot's position in the lease, not by which slot it got: the
                    // same lease seed gives the same episodes on any free slot (`learner analyze`).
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
                    leases.insert(a.lease_id, LeaseState { assignment: a, started: false, since: now });
                }
                set_gauges(&runs);
            }
        }

        section(&mut mark, "before 2. Handshakes");
        // 2. Handshakes: learners connecting to our steps, our readers of their actions.
        busy |= link.writer.accept_readers(&transport)? > 0;
        let learners: Vec<String> = streams.keys().cloned().collect();
        for learner in learners {
            if let Some(ActionStream::Connecting(_)) = streams.get(&learner) {
                let Some(ActionStream::Connecting(p)) = streams.remove(&learner) else { unreachable!() };
                match p.poll(&transport) {
                    Ok(Polled::Ready(r)) => {
                        tracing::info!(learner = %learner, "reading the learner's actions");
                        streams.insert(learner, ActionStream::Reading(r));
                        busy = true;
                    }
                    Ok(Polled::Pending(p)) => {
                        streams.insert(learner, ActionStream::Connecting(p));
                    }
                    Err(e) => tracing::warn!(learner = %learner, error = %e, "could not connect to the learner's actions; its leases will time out"),
                }
            }
        }
        for l in leases.values_mut().filter(|l| !l.started) {
            let holder = services::learner_process(&l.assignment.learner);
            // The process whose actions we read must be the one that reads our steps: a reader of
            // the holder's name from before a restart (killed, never unsubscribed) does not count,
            // or the first steps would go to nobody and the lease would hang until its timeout.
            let writer = match streams.get(&l.assignment.learner) {
                Some(ActionStream::Reading(r)) => Some(r.writer_incarnation()),
                _ => None,
            };
            if writer.is_some() && link.writer.reader_incarnation(&holder) == writer {
                l.started = true;
            } else if now.duration_since(l.since) > action_timeout {
                tracing::warn!(lease = l.assignment.lease_id, learner = %l.assignment.learner, "the holder never connected; giving the lease back");
                for &s in &l.assignment.slots {
                    if let Some(r) = runs[s as usize].as_mut() {
                        r.done = true;
                    }
                }
            }
        }

        section(&mut mark, "before 3. Resets");
        // 3. Resets of started leases.
        for (i, slot) in slots.iter_mut().enumerate() {
            let Some(run) = runs[i].as_mut() else { continue };
            if !run.needs_reset || run.done || !leases.get(&run.lease_id).is_some_and(|l| l.started) {
                continue;
            }
            run.needs_reset = false;
            slot.stream.step_in_episode = 0;
            slot.episode_return = 0.0;
            let seed = run.rng.next_u64();
            let (mut step, obs) = match run.start.take() {
                None => slot.env.reset_into(seed, &mut scratch),
                Some(start) => match slot.env.reset_at_into(seed, &start, &mut scratch) {
                    Ok(s) => s,
                    Err(why) => {
                        tracing::error!(lease = run.lease_id, learner = %leases.get(&run.lease_id).map_or("?", |l| l.assignment.learner.as_str()), slot = i, %why, "the lease's start state does not fit this env; giving the lease back");
                        run.done = true;
                        continue;
                    }
                },
            };
            let (failed, obs) = sanitize(&mut step, obs, obs_kind, &mut repaired);
            let flags = if run.eval { step_flags::EVAL } else { 0 } | if failed { step_flags::ENV_FAILURE } else { 0 };
            let s = publish_step(&transport, &mut link.writer, metrics, i as u32, &mut slot.stream, &step, obs_kind, obs, &zero_action, &action_spec, run.lease_id, flags, &mut payload)?;
            if run.eval {
                summary.eval_steps += 1;
            } else {
                summary.train_steps += 1;
            }
            if failed {
                end_failed(i, slot, run, metrics, &mut summary);
            } else {
                run.awaiting = Some((s, Instant::now()));
            }
            busy = true;
        }

        section(&mut mark, "before 4. Actions");
        // 4. Actions.
        let mut stepped = false;
        for stream in streams.values_mut() {
            let ActionStream::Reading(reader) = stream else { continue };
            while let Some(frame) = reader.try_recv()? {
                let view = match (frame.header().validate(frame.payload().len()), ActionView::decode(frame.payload())) {
                    (Ok(PayloadKind::Action), Ok(v)) => v,
                    (kind, v) => {
                        tracing::warn!(?kind, error = ?v.err(), "dropped a frame on an action stream that is not a valid action");
                        continue;
                    }
                };
                let i = view.meta.slot as usize;
                let Some(run) = runs.get_mut(i).and_then(|r| r.as_mut()) else { continue };
                if run.lease_id != view.meta.lease_id || run.awaiting.map(|a| a.0) != Some(view.meta.responds_to_seq) {
                    // An action of an ended lease, or for a step already answered.
                    continue;
                }
                if view.meta.hold {
                    // The holder keeps the step waiting: its action timeout starts again.
                    run.awaiting = Some((view.meta.responds_to_seq, Instant::now()));
                    metrics.action_holds.inc();
                    summary.action_holds += 1;
                    continue;
                }
                if let Err(why) = checked_action(&action_spec, &view, &mut action) {
                    tracing::warn!(lease = run.lease_id, slot = i, %why, "dropped an invalid action; the slot keeps waiting");
                    continue;
                }
                let (_, since) = run.awaiting.take().expect("checked above");
                metrics.action_wait.observe(since.elapsed().as_secs_f64());
                let slot = &mut slots[i];
                slot.stream.step_in_episode += 1;
                let (mut step, obs) = slot.env.step_into(&action, &mut scratch);
                run.steps += 1;
                let (failed, obs) = sanitize(&mut step, obs, obs_kind, &mut repaired);
                let mut flags = if run.eval { step_flags::EVAL } else { 0 };
                if failed {
                    flags |= step_flags::ENV_FAILURE;
                }
                let amount_done = match run.amount {
                    LeaseAmount::Steps(n) => run.steps >= n,
                    LeaseAmount::Episodes(n) => step.is_last && run.episodes + 1 >= n,
                };
                if amount_done && !step.is_last {
                    // The lease's last step: a truncation.
                    step.is_last = true;
                }
                slot.episode_return += step.reward as f64;
                let s = publish_step(&transport, &mut link.writer, metrics, i as u32, &mut slot.stream, &step, obs_kind, obs, &action, &action_spec, run.lease_id, flags, &mut payload)?;
                if run.eval {
                    summary.eval_steps += 1;
                } else {
                    summary.train_steps += 1;
                }
                stepped = true;
                if failed {
                    end_failed(i, slot, run, metrics, &mut summary);
                }
                if step.is_last {
                    run.episodes += 1;
                    slot.stream.episode += 1;
                    summary.episodes += 1;
                    metrics.episodes.inc();
                    run.needs_reset = true;
                }
                if amount_done {
                    run.done = true;
                } else if !step.is_last {
                    run.awaiting = Some((s, Instant::now()));
                }
            }
        }
        if stepped {
            busy = true;
        }

        section(&mut mark, "before 5. Holders");
        // 5. Holders that stopped sending actions.
        let now = Instant::now();
        for (i, r) in runs.iter_mut().enumerate() {
            let Some(run) = r.as_mut() else { continue };
            if let Some((_, since)) = run.awaiting {
                if now.duration_since(since) > action_timeout {
                    tracing::warn!(lease = run.lease_id, slot = i, timeout_ms = action_timeout.as_millis() as u64, "no action from the lease holder in time; giving the lease back");
                    run.done = true;
                    run.awaiting = None;
                }
            }
        }

        section(&mut mark, "before 6. Leases done");
        // 6. Leases done on every slot go back.
        let finished: Vec<u64> = leases
            .iter()
            .filter(|(_, l)| l.assignment.slots.iter().all(|&s| runs[s as usize].as_ref().is_none_or(|r| r.done)))
            .map(|(id, _)| *id)
            .collect();
        for id in finished {
            let l = leases.remove(&id).expect("listed above");
            let timed_out = l.assignment.slots.iter().any(|&s| runs[s as usize].as_ref().is_some_and(|r| r.steps_short()));
            let end = if timed_out { "action_timeout" } else { "done" };
            metrics.leases.with_label_values(&[end]).inc();
            if timed_out {
                summary.leases_action_timeout += 1;
            } else {
                summary.leases_done += 1;
            }
            for &s in &l.assignment.slots {
                runs[s as usize] = None;
            }
            given_back.insert(id);
            tracing::info!(lease = id, end, "lease over; slots idle");
            match link.call(&Request::LeaseRelease { lease_id: id }) {
                Ok(_) => {}
                Err(ActorError::Transport(e)) => tracing::warn!(lease = id, error = %e, "could not give the lease back (the server will end it)"),
                Err(ActorError::Rejected(e)) => tracing::warn!(lease = id, error = %e, "the server refused the release"),
                Err(e) => return Err(e),
            }
            set_gauges(&runs);
            busy = true;
        }

        section(&mut mark, "before flush");
        if busy {
            link.writer.flush(&transport);
        }
        section(&mut mark, "flush");
        if Instant::now() >= next_trim {
            next_trim = Instant::now() + TRIM_EVERY;
            link.trim(&mut slots)?;
        }
        section(&mut mark, "trim");
        if !busy {
            let until_poll = next_poll.saturating_duration_since(Instant::now());
            transport.wait(until_poll.min(Duration::from_millis(5)))?;
        }
    }
    tracing::info!("termination requested: unregistering once every train step is durable");
    let (published, acknowledged) = link.unregister(&mut slots)?;
    summary.published = published;
    summary.acknowledged = acknowledged;
    summary.reconnects = metrics.reconnects.get();
    summary.env_failures = metrics.env_failures.get();
    Ok(summary)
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

fn end_failed(i: usize, slot: &mut Slot, run: &mut Run, metrics: &ActorMetrics, _summary: &mut ServeSummary) {
    metrics.env_failures.inc();
    tracing::error!(slot = i, lease = run.lease_id, episode = slot.stream.episode, step = slot.stream.step_in_episode, "env failure (non-finite physics); episode ended");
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
