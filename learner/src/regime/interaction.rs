//! When a learner uses actor time: evaluations (and the wait for their slots), the train lease
//! taken back or ended, collections (`fixed:N`, `ood:T` at an evaluation, `offline:T` at a check)
//! and the `check` and `eval` lines those decisions leave.
use super::*;

/// How often a due evaluation that found no free slots is tried again, and for how long.
const EVAL_RETRY: Duration = Duration::from_millis(200);
const EVAL_GIVE_UP: Duration = Duration::from_secs(120);

impl Run<'_> {
    /// An evaluation whose episodes are all done: its metrics line, and the OOD trigger.
    pub(super) fn finish_evaluation(&mut self) -> anyhow::Result<bool> {
        if !self.evaluating.as_ref().is_some_and(|e| e.all_done()) {
            return Ok(false);
        }
        let e = self.evaluating.take().expect("checked above");
        self.leases.forget(e.lease_id());
        if let Some(train) = self.train.as_mut() {
            // Scoring takes a moment; the waiting train steps get a fresh action timeout first.
            train.hold(&mut self.leases, &self.transport, Duration::ZERO)?;
        }
        let (dataset, view) = self.parts.source.view();
        let report = self.eval.score(&self.transport, &self.agent, &e, &dataset, &view)?;
        self.metrics.eval_return.set(report.return_mean);
        if let Some(rate) = report.success_rate {
            self.metrics.eval_success_rate.set(rate);
        }
        self.evals.push((self.state.env_steps, report.return_mean));
        if self.finishing {
            self.final_eval = Some(report.return_mean);
        }
        // One collection at a time (with the paper's 5K between evaluations and 2K per
        // collection they never overlap).
        let decide = !self.finishing && self.train.is_none() && self.parts.schedule.ood_due(report.ood_ratio);
        let mut line = report.line(self.state.env_steps, self.agent.updates(), self.started.elapsed().as_secs_f64());
        line.collections = self.collection_counts();
        if let Interaction::Ood { threshold } = self.parts.schedule.interaction {
            line.decision = Some(OodDecision {
                ood_threshold: threshold.is_finite().then_some(threshold),
                collect: decide,
                // The last evaluation decides nothing: the learner stops after it.
                decided_by: (!self.finishing).then(|| "ood_ratio".to_owned()),
            });
        }
        tracing::info!(env_steps = self.state.env_steps, updates = self.agent.updates(), return_mean = report.return_mean, success_rate = ?report.success_rate, ood_ratio = ?report.ood_ratio, "evaluation");
        append_jsonl(&self.folder.metrics(), &MetricsLine::Eval(line))?;
        if decide {
            self.start_collection("the OOD ratio is above the threshold")?;
        }
        Ok(true)
    }

    fn collection_counts(&self) -> proto::files::Collections {
        let c = &self.state.collections;
        let base = dataset_meta(&self.config.experiment.run_dir, &self.parts.info.dataset).map(|m| m.steps).unwrap_or(0);
        proto::files::Collections {
            self_generated_steps: c.added_steps,
            self_generated_actions: c.added_actions,
            collections: c.started,
            self_generated_pct: (base > 0).then(|| 100.0 * c.added_steps as f64 / base as f64),
        }
    }

    /// Leases the server ended: the Active takes its train lease again; a collection that ended
    /// is done (its data is overlaid from then on); an unfinished evaluation is dropped.
    pub(super) fn take_back_ended(&mut self) -> anyhow::Result<()> {
        let ended = match self.leases.keep_alive(&self.transport) {
            Ok(ended) => ended,
            // The server may be restarting (or, at a Ctrl-C of the whole process group, stopping).
            Err(e) => {
                tracing::warn!(error = %e, "a heartbeat failed");
                Vec::new()
            }
        };
        if !ended.is_empty() {
            // The holder learns of an end from the server, maybe before it read the lease's last
            // steps (published before the actor gave the lease back): read them first.
            self.receive()?;
        }
        for ended in ended {
            let id = ended.grant.lease_id;
            if self.train.as_ref().is_some_and(|t| t.lease_id() == id) {
                if self.parts.schedule.online {
                    tracing::warn!(actor = %ended.grant.actor, "the train lease ended (actor restarted?); leasing again");
                    let seed = self.parts.info.seed ^ self.state.env_steps;
                    let dataset = self.parts.info.dataset.clone();
                    let held = self.leases.lease(
                        &self.transport,
                        self.config.learner.slots,
                        LeaseMode::Train { dataset },
                        LeaseAmount::Steps(u64::MAX),
                        seed,
                        LEASE_WAIT,
                    )?;
                    self.check_specs(&held)?;
                    self.train = Some(Lockstep::for_agent(&self.agent, held, PolicyMode::Explore, false));
                } else {
                    self.train = None;
                    self.metrics.leased_slots.set(0);
                    self.state.env_steps = self.parts.schedule.env_steps_after_update(self.state.env_steps, self.agent.updates(), false);
                    if let (BatchSource::Sample { overlay, .. }, Some(own)) = (&mut self.parts.source, &self.parts.collect_dataset) {
                        *overlay = Some(own.clone());
                    }
                    tracing::info!(
                        added = self.state.collections.added_steps,
                        env_steps = self.state.env_steps,
                        "collection done; its data is sampled with the dataset from now on"
                    );
                }
            } else if self.evaluating.as_ref().is_some_and(|e| e.lease_id() == id && !e.all_done()) {
                tracing::warn!("the eval lease ended before its episodes finished; the evaluation is dropped");
                self.evaluating = None;
            }
        }
        Ok(())
    }

    fn check_specs(&self, held: &Held) -> anyhow::Result<()> {
        let (g, i) = (&held.grant, &self.parts.info);
        anyhow::ensure!(
            g.obs == i.obs && g.action == i.action,
            "actor {:?} serves {} ({:?}, {:?}); this learner trains on {} ({:?}, {:?}) from dataset {:?}: point it at an actor of that env",
            g.actor,
            g.env,
            g.obs,
            g.action,
            i.env,
            i.obs,
            i.action,
            i.dataset
        );
        Ok(())
    }

    /// Starts an evaluation when one is due, and a `fixed:N` collection.
    pub(super) fn start_due(&mut self) -> anyhow::Result<()> {
        self.start_evaluation_if_due()?;
        if !self.finishing
            && self.train.is_none()
            && !self.parts.schedule.online
            && self.parts.schedule.fixed_due(&mut self.state.collections, self.state.env_steps)
        {
            self.start_collection("the fixed schedule")?;
        }
        // A check waits for a running evaluation or collection to end: it decides with no lease.
        if !self.finishing
            && self.train.is_none()
            && self.evaluating.is_none()
            && !self.parts.schedule.online
            && self.parts.schedule.check_due(&mut self.state.collections, self.state.env_steps)
        {
            self.offline_check()?;
        }
        Ok(())
    }

    /// Starts an evaluation when one is due. An offline learner that holds no train lease and
    /// finds no free slots (other learners of the experiment evaluating on the same actor) tries
    /// again every [`EVAL_RETRY`], for up to [`EVAL_GIVE_UP`], and does not train meanwhile, so
    /// its evaluation happens at the update it was due. Otherwise (the Active, a collecting
    /// Passive, or past [`EVAL_GIVE_UP`]) the evaluation is skipped, with a warning.
    fn start_evaluation_if_due(&mut self) -> anyhow::Result<()> {
        if self.evaluating.is_some() || self.state.env_steps < self.state.next_eval || self.eval_pending.is_some_and(|p| Instant::now() < p.next_try) {
            return Ok(());
        }
        // Tandem_sameWM evaluates with the Active's world model of the same update count.
        if let Some(f) = self.wm_follower.as_mut() {
            if !f.take(&self.transport, &mut self.agent)? {
                return Ok(());
            }
        }
        let l = &self.config.learner;
        let per_slot = l.eval_episodes.div_ceil(l.eval_slots) as u64;
        let seed = self.parts.info.seed ^ 0xE7A1 ^ self.state.env_steps;
        let wait = if self.eval_pending.is_some() { Duration::ZERO } else { Duration::from_secs(2) };
        match self.leases.lease(&self.transport, l.eval_slots, LeaseMode::Eval, LeaseAmount::Episodes(per_slot), seed, wait) {
            Ok(held) => {
                self.state.next_eval = self.state.env_steps + self.config.learner.eval_every_env_steps;
                self.eval_pending = None;
                self.check_specs(&held)?;
                self.evaluating = Some(Lockstep::for_agent(&self.agent, held, PolicyMode::Eval, true));
            }
            Err(e) => {
                let now = Instant::now();
                let since = self.eval_pending.map_or(now, |p| p.since);
                // Only slots that others hold free up: a learner that holds a train lease (the
                // Active, a collecting Passive) may itself hold the slots it lacks, and with no
                // actor at all (or another error) there is nothing to wait for.
                let taken = matches!(&e, LeaseError::NoSlots { why, .. } if !why.contains("no leasable actor"));
                let may_wait = taken && !self.parts.schedule.online && !self.collecting();
                if !may_wait || now.duration_since(since) >= EVAL_GIVE_UP {
                    let waited = now.duration_since(since);
                    tracing::warn!(error = %e, env_steps = self.state.env_steps, ?waited, "no slots for an evaluation (give the actor learner.slots + learner.eval_slots slots per learner that evaluates at once); skipped");
                    self.state.next_eval = self.state.env_steps + if self.finishing { 1 } else { self.config.learner.eval_every_env_steps };
                    self.eval_pending = None;
                } else {
                    if self.eval_pending.is_none() {
                        tracing::info!(env_steps = self.state.env_steps, "an evaluation is due but no slots are free; trying again every {EVAL_RETRY:?}");
                    }
                    self.eval_pending = Some(PendingEval { since, next_try: now + EVAL_RETRY });
                }
            }
        }
        Ok(())
    }

    /// An offline learner whose evaluation is due waits for it before it trains on.
    pub(super) fn waits_for_evaluation(&self) -> bool {
        self.eval_pending.is_some() && !self.parts.schedule.online
    }

    /// `offline:T`: the imagination OOD ratio of the current policy on a replay batch of the
    /// learner's own view — no env interaction, no lease — then a `check` line (which number
    /// decided, and what the check cost) and a collection when the ratio is above T.
    fn offline_check(&mut self) -> anyhow::Result<()> {
        let Interaction::Offline { threshold } = self.parts.schedule.interaction else { return Ok(()) };
        let (dataset, view) = self.parts.source.view();
        let report = self.eval.imagination(&self.transport, &self.agent, &dataset, &view);
        let ratio = report.as_ref().and_then(|r| r.ratio());
        let decide = self.parts.schedule.offline_due(ratio);
        let line = CheckLine {
            env_steps: self.state.env_steps,
            updates: self.agent.updates(),
            seconds: self.started.elapsed().as_secs_f64(),
            decided_by: "imag_ratio".to_owned(),
            offline_threshold: threshold.is_finite().then_some(threshold),
            collect: decide,
            held_leases: self.leases.held().len() as u64,
            collections: self.collection_counts(),
            imagination: report.as_ref().map(ImaginationReport::keys),
        };
        tracing::info!(env_steps = self.state.env_steps, imag_ratio = ?ratio, threshold, collect = decide, "offline check");
        append_jsonl(&self.folder.metrics(), &MetricsLine::Check(line))?;
        if decide {
            self.start_collection("the imagination OOD ratio is above the threshold")?;
        }
        Ok(())
    }

    /// An offline learner leases train slots for `learner.collect_steps` env actions of its own
    /// policy into its own dataset (paper Alg. 3); every step they store (episode starts too)
    /// counts as self-generated and moves the clock, as the Active's steps do.
    fn start_collection(&mut self, why: &str) -> anyhow::Result<()> {
        let Some(dataset) = self.parts.collect_dataset.clone() else { return Ok(()) };
        let slots = self.config.learner.slots;
        let per_slot = self.parts.schedule.collect_steps.div_ceil(slots as u64);
        let seed = self.parts.info.seed ^ 0xC011 ^ self.state.env_steps;
        match self.leases.lease(&self.transport, slots, LeaseMode::Train { dataset: dataset.clone() }, LeaseAmount::Steps(per_slot), seed, LEASE_WAIT) {
            Ok(held) => {
                self.check_specs(&held)?;
                // Its dataset holds what it generated so far: more than it counted when a kill cut
                // a collection short after the checkpoint it resumed from (the server may not have
                // taken in the last steps of the previous collection yet: never count down).
                if let Some(stored) = held.grant.dataset_steps.filter(|&n| n > self.state.collections.added_steps) {
                    tracing::info!(stored, counted = self.state.collections.added_steps, dataset = %dataset, "self-generated steps: counting what the dataset holds");
                    self.state.collections.added_steps = stored;
                }
                self.state.collections.started += 1;
                self.metrics.leased_slots.set(held.grant.slots.len() as i64);
                tracing::info!(why, dataset = %dataset, steps = per_slot * slots as u64, env_steps = self.state.env_steps, "collecting data of its own policy");
                self.train = Some(Lockstep::for_agent(&self.agent, held, PolicyMode::Explore, false));
            }
            Err(e) => tracing::warn!(error = %e, dataset = %dataset, "no train slots for a collection (start an `actor serve --dataset {dataset}`); skipped"),
        }
        Ok(())
    }
}
