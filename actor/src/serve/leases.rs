//! The lease book of `actor serve`: polls (phase 1: revoked leases free their slots, new ones
//! take theirs), handshakes with the holders (phase 2), and leases done on every slot given back
//! (phase 6).
use std::collections::HashSet;
use std::time::{Duration, Instant};

use proto::control::{Assignment, LeaseMode, Reply, Request};
use proto::names::services;
use proto::rng::SplitMix64;
use proto::transport::{PendingReader, Polled, StreamOptions, StreamReader};

use super::slots::Run;
use super::{Serving, POLL_BUSY, POLL_IDLE};
use crate::link::ActorError;

/// A lease this actor holds.
pub(super) struct LeaseState {
    pub(super) assignment: Assignment,
    /// The holder reads our steps and we read its actions: the slots may start.
    pub(super) started: bool,
    since: Instant,
}

pub(super) enum ActionStream {
    Connecting(PendingReader),
    Reading(StreamReader),
}

fn lease_seed(seed: u64, slot: u32) -> u64 {
    seed ^ (slot as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

impl Serving<'_> {
    /// Phase 1: polls the lease book: revoked leases free their slots, new ones take theirs.
    pub(super) fn poll(&mut self, now: Instant) -> Result<(), ActorError> {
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
    pub(super) fn handshakes(&mut self, now: Instant) -> Result<bool, ActorError> {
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

    /// Phase 6: leases done on every slot go back.
    pub(super) fn give_back_finished(&mut self) -> Result<bool, ActorError> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lease_seeds_differ_per_slot_and_lease() {
        assert_ne!(lease_seed(1, 0), lease_seed(1, 1));
        assert_ne!(lease_seed(1, 0), lease_seed(2, 0));
        assert_eq!(lease_seed(5, 3), lease_seed(5, 3));
    }
}
