//! The lease book: which actor slots serve which learner, in which mode.
//!
//! Leasable actors (`actor serve`) register their slots; a learner asks for `n` slots of one actor
//! (`train` into a named dataset, or `eval`, never stored) and gets them all or none. Grants are
//! first come, first served across learners: a learner that was refused waits in a queue, and a
//! later request from another learner is refused while the first in the queue could be served by
//! the free slots, so a learner that keeps asking cannot starve one that asked earlier.
//!
//! Liveness: a learner's heartbeat (any heartbeat, lease request or release) and an actor's poll
//! are signs of life. A learner silent for `timeout` loses its leases; an actor silent for
//! `timeout`, one that registers again (it restarted) or unregisters loses its leases too. The
//! holder learns of it from its next heartbeat's list of live leases; the actor from its next poll.
use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant};

use proto::control::{ActionSpec, ActorRegistration, Assignment, LeaseGrant, LeaseMode, LeaseRequest, ObsSpec};

/// A waiting learner is forgotten when it has not asked again for this long.
const WAIT_FORGET: Duration = Duration::from_secs(3);

/// Why a lease ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndReason {
    /// The holder or the actor gave it back.
    Released,
    /// The holder's heartbeats stopped.
    HolderSilent,
    /// The holder restarted: a new process under its id asked for leases or sent a heartbeat.
    HolderRestarted,
    /// The actor stopped polling, restarted or left.
    ActorGone,
}

impl EndReason {
    pub fn label(self) -> &'static str {
        match self {
            EndReason::Released => "released",
            EndReason::HolderSilent => "holder_silent",
            EndReason::HolderRestarted => "holder_restarted",
            EndReason::ActorGone => "actor_gone",
        }
    }
}

/// Why a request was not granted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    /// Not now: no actor has the slots free, or an earlier learner waits for them.
    NoSlots(String),
    /// Never, as asked.
    Invalid(String),
}

struct ActorEntry {
    slots: u32,
    dataset: String,
    env: String,
    obs: ObsSpec,
    action: ActionSpec,
    last_seen: Instant,
}

struct Lease {
    assignment: Assignment,
    actor: String,
}

struct Waiting {
    learner: String,
    slots: u32,
    eval: bool,
    dataset: Option<String>,
    since: Instant,
    last_asked: Instant,
}

/// The book itself; time is passed in so tests can drive it.
pub struct LeaseBook {
    timeout: Duration,
    next_id: u64,
    actors: BTreeMap<String, ActorEntry>,
    leases: BTreeMap<u64, Lease>,
    learners: HashMap<String, Instant>,
    /// Each learner's process instance, as its requests and heartbeats name it.
    instances: HashMap<String, u64>,
    waiting: Vec<Waiting>,
    /// Datasets of train leases that ended since [`LeaseBook::take_ended_train`] was last called.
    ended_train: Vec<String>,
}

impl LeaseBook {
    pub fn new(timeout: Duration) -> Self {
        Self {
            timeout,
            next_id: 1,
            actors: BTreeMap::new(),
            leases: BTreeMap::new(),
            learners: HashMap::new(),
            instances: HashMap::new(),
            waiting: Vec::new(),
            ended_train: Vec::new(),
        }
    }

    /// A leasable actor (re)registered: any leases it held are over (it restarted).
    pub fn add_actor(&mut self, reg: &ActorRegistration, now: Instant) -> Vec<(u64, EndReason)> {
        let ended = self.end_where(|l| l.actor == reg.actor, EndReason::ActorGone);
        let entry = ActorEntry {
            slots: reg.slots,
            dataset: reg.dataset.clone(),
            env: reg.env.clone(),
            obs: reg.obs.clone(),
            action: reg.action.clone(),
            last_seen: now,
        };
        self.actors.insert(reg.actor.clone(), entry);
        ended
    }

    /// The actor left (or its stream broke): its leases end.
    pub fn remove_actor(&mut self, actor: &str) -> Vec<(u64, EndReason)> {
        self.actors.remove(actor);
        self.end_where(|l| l.actor == actor, EndReason::ActorGone)
    }

    /// The actor's live leases; also its sign of life. `None` if it is not a leasable actor.
    pub fn poll(&mut self, actor: &str, now: Instant) -> Option<Vec<Assignment>> {
        let entry = self.actors.get_mut(actor)?;
        entry.last_seen = now;
        Some(self.leases.values().filter(|l| l.actor == actor).map(|l| l.assignment.clone()).collect())
    }

    /// Notes the process instance of `learner` (0: unknown, ignored). A new instance under a known
    /// id is a restart: the predecessor's leases end now (its actors would wait for actions that
    /// never come, and its liveness would otherwise be refreshed by the successor's requests).
    pub fn instance(&mut self, learner: &str, instance: u64) -> Vec<(u64, EndReason)> {
        if instance == 0 {
            return vec![];
        }
        match self.instances.insert(learner.to_owned(), instance) {
            Some(before) if before != instance => {
                let ended = self.end_where(|l| l.assignment.learner == learner, EndReason::HolderRestarted);
                if !ended.is_empty() {
                    tracing::warn!(learner, leases = ?ended.iter().map(|e| e.0).collect::<Vec<_>>(), "the learner restarted: its predecessor's leases end");
                }
                ended
            }
            _ => vec![],
        }
    }

    /// A heartbeat of `learner`; returns its live leases.
    pub fn heartbeat(&mut self, learner: &str, now: Instant) -> Vec<u64> {
        self.learners.insert(learner.to_owned(), now);
        self.leases.values().filter(|l| l.assignment.learner == learner).map(|l| l.assignment.lease_id).collect()
    }

    fn free_slots(&self, actor: &str) -> Vec<u32> {
        let Some(entry) = self.actors.get(actor) else { return vec![] };
        let mut used = vec![false; entry.slots as usize];
        for l in self.leases.values().filter(|l| l.actor == actor) {
            for &s in &l.assignment.slots {
                used[s as usize] = true;
            }
        }
        (0..entry.slots).filter(|&s| !used[s as usize]).collect()
    }

    /// The first actor (by name) with `n` free slots that fits the mode.
    fn find(&self, n: u32, dataset: Option<&str>) -> Option<(String, Vec<u32>)> {
        self.actors.iter().find_map(|(name, a)| {
            if dataset.is_some_and(|d| d != a.dataset) {
                return None;
            }
            let free = self.free_slots(name);
            (free.len() >= n as usize).then(|| (name.clone(), free[..n as usize].to_vec()))
        })
    }

    /// Grants all of `req.slots` on one actor, or refuses.
    pub fn request(&mut self, req: &LeaseRequest, now: Instant) -> Result<LeaseGrant, Refusal> {
        self.learners.insert(req.learner.clone(), now);
        if req.slots == 0 {
            return Err(Refusal::Invalid("a lease needs at least one slot".into()));
        }
        let amount = match req.amount {
            proto::control::LeaseAmount::Steps(n) | proto::control::LeaseAmount::Episodes(n) => n,
        };
        if amount == 0 {
            return Err(Refusal::Invalid("a lease needs an amount of at least 1 step or episode".into()));
        }
        let dataset = match &req.mode {
            LeaseMode::Train { dataset } => Some(dataset.as_str()),
            LeaseMode::Eval => None,
        };
        let largest = self.actors.values().filter(|a| dataset.is_none_or(|d| d == a.dataset)).map(|a| a.slots).max();
        match largest {
            None if self.actors.is_empty() => {
                return Err(self.wait(req, now, "no leasable actor is registered yet (start one with `actor serve`)".into()));
            }
            None => {
                let stores: Vec<String> = self.actors.iter().map(|(n, a)| format!("{n} → {} ({})", a.dataset, a.env)).collect();
                return Err(self.wait(
                    req,
                    now,
                    format!(
                        "no leasable actor stores into dataset {:?} (actors: {}); start one with `actor serve --dataset {}`",
                        dataset.unwrap_or_default(),
                        stores.join(", "),
                        dataset.unwrap_or_default()
                    ),
                ));
            }
            Some(m) if m < req.slots => {
                return Err(Refusal::Invalid(format!("{} slots asked for, but the largest actor that fits has {m}", req.slots)));
            }
            Some(_) => {}
        }
        // First come, first served: an earlier waiter from another learner that the free slots
        // could serve goes first.
        self.waiting.retain(|w| now.duration_since(w.last_asked) < WAIT_FORGET);
        let ahead = self.waiting.iter().filter(|w| w.learner != req.learner).min_by_key(|w| w.since).and_then(|w| {
            let mine_since = self.waiting.iter().find(|m| m.learner == req.learner).map(|m| m.since).unwrap_or(now);
            (w.since < mine_since && self.find(w.slots, if w.eval { None } else { w.dataset.as_deref() }).is_some()).then(|| w.learner.clone())
        });
        if let Some(first) = ahead {
            return Err(self.wait(req, now, format!("learner {first:?} asked first and waits for these slots")));
        }
        let Some((actor, slots)) = self.find(req.slots, dataset) else {
            return Err(self.wait(req, now, format!("no actor has {} slots free now", req.slots)));
        };
        self.waiting.retain(|w| w.learner != req.learner);
        let lease_id = self.next_id;
        self.next_id += 1;
        let assignment = Assignment {
            lease_id,
            learner: req.learner.clone(),
            slots: slots.clone(),
            mode: req.mode.clone(),
            amount: req.amount,
            seed: req.seed,
            start: req.start.clone(),
        };
        self.leases.insert(lease_id, Lease { assignment, actor: actor.clone() });
        let a = &self.actors[&actor];
        Ok(LeaseGrant { lease_id, slots, env: a.env.clone(), obs: a.obs.clone(), action: a.action.clone(), actor, dataset_steps: None })
    }

    fn wait(&mut self, req: &LeaseRequest, now: Instant, why: String) -> Refusal {
        match self.waiting.iter_mut().find(|w| w.learner == req.learner) {
            Some(w) => {
                w.last_asked = now;
                w.slots = req.slots;
            }
            None => self.waiting.push(Waiting {
                learner: req.learner.clone(),
                slots: req.slots,
                eval: matches!(req.mode, LeaseMode::Eval),
                dataset: match &req.mode {
                    LeaseMode::Train { dataset } => Some(dataset.clone()),
                    LeaseMode::Eval => None,
                },
                since: now,
                last_asked: now,
            }),
        }
        Refusal::NoSlots(why)
    }

    /// Ends a lease (the holder or the actor gave it back). Returns whether it existed.
    pub fn release(&mut self, lease_id: u64) -> bool {
        let lease = self.leases.remove(&lease_id);
        if let Some(LeaseMode::Train { dataset }) = lease.as_ref().map(|l| &l.assignment.mode) {
            self.ended_train.push(dataset.clone());
        }
        lease.is_some()
    }

    /// The datasets whose train leases ended (released, or ended by the book) since the last call:
    /// their learner stopped feeding them, so their open chunk need not wait to fill.
    pub fn take_ended_train(&mut self) -> Vec<String> {
        std::mem::take(&mut self.ended_train)
    }

    /// Whether a live train lease stores into `dataset`.
    pub fn trains_into(&self, dataset: &str) -> bool {
        self.leases.values().any(|l| matches!(&l.assignment.mode, LeaseMode::Train { dataset: d } if d == dataset))
    }

    /// Ends the leases of silent learners and silent actors.
    pub fn expire(&mut self, now: Instant) -> Vec<(u64, EndReason)> {
        let timeout = self.timeout;
        let silent_learners: Vec<String> = self.learners.iter().filter(|(_, t)| now.duration_since(**t) > timeout).map(|(l, _)| l.clone()).collect();
        for l in &silent_learners {
            self.learners.remove(l);
        }
        let mut ended = self.end_where(|l| silent_learners.contains(&l.assignment.learner), EndReason::HolderSilent);
        let silent_actors: Vec<String> = self.actors.iter().filter(|(_, a)| now.duration_since(a.last_seen) > timeout).map(|(n, _)| n.clone()).collect();
        for a in &silent_actors {
            // It has to register again before it serves leases again.
            self.actors.remove(a);
            tracing::warn!(actor = %a, "a leasable actor stopped polling; its leases end");
            ended.extend(self.end_where(|l| &l.actor == a, EndReason::ActorGone));
        }
        ended
    }

    fn end_where(&mut self, pred: impl Fn(&Lease) -> bool, reason: EndReason) -> Vec<(u64, EndReason)> {
        let ids: Vec<u64> = self.leases.iter().filter(|(_, l)| pred(l)).map(|(id, _)| *id).collect();
        for id in &ids {
            if let Some(LeaseMode::Train { dataset }) = self.leases.remove(id).map(|l| l.assignment.mode) {
                self.ended_train.push(dataset);
            }
        }
        ids.into_iter().map(|id| (id, reason)).collect()
    }

    /// Live leases by mode: (train, eval) slot counts.
    pub fn held_slots(&self) -> (usize, usize) {
        let mut out = (0, 0);
        for l in self.leases.values() {
            match l.assignment.mode {
                LeaseMode::Train { .. } => out.0 += l.assignment.slots.len(),
                LeaseMode::Eval => out.1 += l.assignment.slots.len(),
            }
        }
        out
    }

    /// The mode of a live lease, to route its steps.
    pub fn mode(&self, lease_id: u64) -> Option<&LeaseMode> {
        self.leases.get(&lease_id).map(|l| &l.assignment.mode)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::control::LeaseAmount;

    fn add(book: &mut LeaseBook, actor: &str, slots: u32, dataset: &str, now: Instant) -> Vec<(u64, EndReason)> {
        let reg = ActorRegistration {
            actor: actor.into(),
            slots,
            env: "toy/corridor".into(),
            obs: ObsSpec::Vector { dim: 9 },
            action: ActionSpec::Discrete { n: 2 },
            dataset: dataset.into(),
            render: "paper".into(),
            leasable: true,
            run_dir: String::new(),
        };
        book.add_actor(&reg, now)
    }

    fn req(learner: &str, slots: u32) -> LeaseRequest {
        LeaseRequest {
            learner: learner.into(),
            slots,
            mode: LeaseMode::Train { dataset: "d".into() },
            amount: LeaseAmount::Steps(100),
            seed: 7,
            regime: None,
            start: None,
            instance: 0,
            run_dir: String::new(),
        }
    }

    #[test]
    fn grants_distinct_slots_and_refuses_when_full() {
        let t = Instant::now();
        let mut book = LeaseBook::new(Duration::from_secs(5));
        add(&mut book, "a", 4, "d", t);
        let g1 = book.request(&req("l1", 3), t).unwrap();
        assert_eq!((g1.actor.as_str(), g1.slots.as_slice()), ("a", &[0, 1, 2][..]));
        assert!(matches!(book.request(&req("l2", 2), t), Err(Refusal::NoSlots(_))));
        let g2 = book.request(&req("l2", 1), t).unwrap();
        assert_eq!(g2.slots, vec![3]);
        assert_eq!(book.poll("a", t).unwrap().len(), 2);
        assert_eq!(book.held_slots(), (4, 0));
        assert!(book.release(g1.lease_id));
        assert!(!book.release(g1.lease_id));
        assert_eq!(book.request(&req("l3", 3), t).unwrap().slots, vec![0, 1, 2]);
    }

    #[test]
    fn requests_that_can_never_fit_are_invalid_and_wrong_datasets_are_named() {
        let t = Instant::now();
        let mut book = LeaseBook::new(Duration::from_secs(5));
        assert!(matches!(book.request(&req("l", 1), t), Err(Refusal::NoSlots(m)) if m.contains("no leasable actor")));
        add(&mut book, "a", 2, "other", t);
        assert!(matches!(book.request(&req("l", 1), t), Err(Refusal::NoSlots(m)) if m.contains("\"d\"")));
        add(&mut book, "b", 2, "d", t);
        assert!(matches!(book.request(&req("l", 3), t), Err(Refusal::Invalid(_))));
        assert!(matches!(book.request(&req("l", 0), t), Err(Refusal::Invalid(_))));
        // Eval leases go to any actor.
        let eval = LeaseRequest { mode: LeaseMode::Eval, ..req("l", 2) };
        assert_eq!(book.request(&eval, t).unwrap().actor, "a");
    }

    #[test]
    fn the_first_learner_to_wait_is_served_first() {
        let t = Instant::now();
        let ms = |n| t + Duration::from_millis(n);
        let mut book = LeaseBook::new(Duration::from_secs(5));
        add(&mut book, "a", 2, "d", t);
        let g = book.request(&req("greedy", 2), t).unwrap();
        // `patient` asks and waits; `greedy` gives its slots back and asks again at once.
        assert!(book.request(&req("patient", 2), ms(10)).is_err());
        book.release(g.lease_id);
        assert!(matches!(book.request(&req("greedy", 2), ms(20)), Err(Refusal::NoSlots(m)) if m.contains("patient")));
        assert!(book.request(&req("patient", 2), ms(30)).is_ok());
        // A waiter that stopped asking is forgotten.
        let mut book = LeaseBook::new(Duration::from_secs(5));
        add(&mut book, "a", 2, "d", t);
        let g = book.request(&req("x", 2), t).unwrap();
        assert!(book.request(&req("gone", 2), ms(1)).is_err());
        book.release(g.lease_id);
        assert!(book.request(&req("x", 2), ms(1) + WAIT_FORGET + Duration::from_millis(1)).is_ok());
    }

    #[test]
    fn silent_learners_and_actors_lose_their_leases() {
        let t = Instant::now();
        let s = |n| t + Duration::from_secs(n);
        let mut book = LeaseBook::new(Duration::from_secs(5));
        add(&mut book, "a", 2, "d", t);
        add(&mut book, "b", 2, "d", t);
        let g1 = book.request(&req("alive", 2), t).unwrap();
        let g2 = book.request(&req("silent", 2), t).unwrap();
        assert_eq!((g1.actor.as_str(), g2.actor.as_str()), ("a", "b"));
        for k in 1..=6 {
            book.heartbeat("alive", s(k));
            book.poll("a", s(k));
            book.poll("b", s(k));
        }
        assert_eq!(book.expire(s(6)), vec![(g2.lease_id, EndReason::HolderSilent)]);
        assert_eq!(book.heartbeat("alive", s(6)), vec![g1.lease_id]);
        // Actor `a` stops polling (the learner stays alive, `b` keeps polling).
        book.heartbeat("alive", s(12));
        book.poll("b", s(12));
        assert_eq!(book.expire(s(12)), vec![(g1.lease_id, EndReason::ActorGone)]);
        // A restarted actor's leases end at its registration.
        assert!(book.poll("a", s(12)).is_none(), "a silent actor must register again");
        let g3 = book.request(&req("alive", 1), s(12)).unwrap();
        assert_eq!(g3.actor, "b");
        assert_eq!(add(&mut book, &g3.actor, 2, "d", s(12)), vec![(g3.lease_id, EndReason::ActorGone)]);
        assert!(book.heartbeat("alive", s(12)).is_empty());
    }

    /// Issue 12 item 7: a learner restarted at once under its id used to keep its predecessor's
    /// lease alive with its own requests (the slots never came free).
    #[test]
    fn a_learner_restarted_under_its_id_ends_its_predecessors_leases() {
        let t = Instant::now();
        let mut book = LeaseBook::new(Duration::from_secs(5));
        add(&mut book, "a", 2, "d", t);
        let first = LeaseRequest { instance: 11, ..req("l", 2) };
        let g = book.request(&first, t).unwrap();
        assert!(book.instance("l", 11).is_empty(), "the same process: nothing ends");
        assert!(book.instance("l", 0).is_empty(), "an unknown instance ends nothing");
        assert!(book.instance("other", 12).is_empty(), "a new learner id ends nothing");
        let again = LeaseRequest { instance: 12, ..req("l", 2) };
        assert!(matches!(book.request(&again, t), Err(Refusal::NoSlots(_))), "the predecessor holds the slots until told");
        assert_eq!(book.instance("l", 12), vec![(g.lease_id, EndReason::HolderRestarted)]);
        assert!(book.heartbeat("l", t).is_empty());
        assert!(book.request(&again, t).is_ok(), "the restarted learner gets the slots at once");
        assert!(book.instance("l", 12).is_empty());
    }
}
