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
//!
//! This file is the loop: `Serving` and its turn in six phases. By concept beside it: `leases`
//! (the lease book: polls, new leases and their holders' action streams, handshakes, giving leases
//! back: phases 1, 2 and 6) and `slots` (the leased slots: episode resets, actions applied, train
//! and eval steps counted, timeouts: what phases 3 to 5 do to a slot).
use std::collections::{HashMap, HashSet};
use std::time::{Duration, Instant};

use proto::config::Config;
use proto::names::services;
use proto::transport::Transport;
use proto::wire::{ActionView, PayloadKind};
use serde::Serialize;

use crate::link::{connect, make_slots, ActorError};
use crate::metrics::ActorMetrics;

mod leases;
mod slots;

use leases::{ActionStream, LeaseState};
use slots::Slots;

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
}
