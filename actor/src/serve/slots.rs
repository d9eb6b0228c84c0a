//! The leased slots of `actor serve`: a slot's run under its lease, episode resets (phase 3),
//! actions checked and applied (phase 4), holders that stopped answering (phase 5), and the
//! bookkeeping of train and eval steps (the `EVAL` flag, the summary's counts, the slot gauges).
use std::time::{Duration, Instant};

use proto::control::{ActionSpec, LeaseAmount};
use proto::rng::SplitMix64;
use proto::wire::{step_flags, ActionKind, ActionView, ObsKind};

use super::ServeSummary;
use crate::link::{sanitize, ActorError, Link, Outgoing, Slot};
use crate::metrics::ActorMetrics;

/// A leased slot.
pub(super) struct Run {
    pub(super) lease_id: u64,
    pub(super) eval: bool,
    pub(super) amount: LeaseAmount,
    pub(super) rng: SplitMix64,
    /// Actions applied (env steps) and episodes finished under this lease.
    pub(super) steps: u64,
    pub(super) episodes: u64,
    /// Next thing to publish is a reset.
    pub(super) needs_reset: bool,
    /// The state the slot's first episode starts at (DMC; the lease's `start`), until used.
    pub(super) start: Option<String>,
    /// The published step that waits for its action: (stream_seq, since).
    pub(super) awaiting: Option<(u64, Instant)>,
    pub(super) done: bool,
}

/// The env slots, their leases' runs and the link they publish on: what a reset or an action
/// touches.
pub(super) struct Slots<'a> {
    pub(super) link: Link<'a>,
    pub(super) slots: Vec<Slot>,
    pub(super) runs: Vec<Option<Run>>,
    pub(super) metrics: &'a ActorMetrics,
    pub(super) summary: ServeSummary,
    pub(super) action_spec: ActionSpec,
    pub(super) obs_kind: ObsKind,
    pub(super) zero_action: Vec<f32>,
    /// Where envs that do not keep their own observation bytes write them, and where a step's
    /// non-finite values are fixed (see `sanitize`).
    pub(super) scratch: Vec<u8>,
    pub(super) repaired: Vec<u8>,
    /// The action being applied, checked.
    pub(super) action: Vec<f32>,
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

impl Slots<'_> {
    pub(super) fn set_gauges(&self) {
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
    pub(super) fn reset(&mut self, i: usize, learner: &str) -> Result<(), ActorError> {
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
    pub(super) fn apply(&mut self, view: &ActionView<'_>) -> Result<bool, ActorError> {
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
    pub(super) fn time_out(&mut self, timeout: Duration) {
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
    pub(super) fn steps_short(&self) -> bool {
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
