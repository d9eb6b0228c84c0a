//! The self-driven actor of the quickstart pipeline: K slots of one env under a seeded random
//! policy, every step published once on the actor's step stream for the buffer-server to store.
//!
//! Order of events: register with the buffer-server → wait until it completed the stream handshake
//! (so nothing is published to a reader that is not listening) → run the slots round by round →
//! unregister with the per-slot step counts and wait until the server reports them all durable.
//! Every [`ACK_EVERY_ROUNDS`] rounds the actor asks which steps are durable; a lost server is
//! recovered from without a gap ([`crate::link`]).
use std::time::Instant;

use proto::config::Config;
use proto::control::ActionSpec;
use proto::names::services;
use proto::transport::Transport;
use proto::wire::{step_flags, ObsKind};
use serde::Serialize;

use crate::link::{connect, make_slots, sanitize, ActorError, Link, Outgoing, Slot};
use crate::metrics::ActorMetrics;

/// What the actor did, printed as JSON at the end.
#[derive(Debug, Clone, Serialize)]
pub struct PipelineSummary {
    pub actor: String,
    pub env: String,
    pub slots: u32,
    /// Per slot, one past the last sequence number published (steps ever published by this actor
    /// id into the dataset, each episode's first step included).
    pub published: Vec<u64>,
    /// Per slot, the steps the buffer-server holds durably for this actor id.
    pub acknowledged: Vec<u64>,
    /// Steps published in this run, all slots (republished steps not counted).
    pub steps_this_run: u64,
    /// Times the actor lost the buffer-server and registered again.
    pub reconnects: u64,
    pub episodes: u64,
    /// Mean undiscounted return of the finished episodes.
    pub return_mean: f64,
    pub steps_per_second: f64,
}

/// Rounds between asking the server which steps are durable (to release retained copies).
pub const ACK_EVERY_ROUNDS: u64 = 128;

/// Runs the pipeline actor `actor_id` to completion (or until SIGINT/SIGTERM).
pub fn run(config: &Config, actor_id: &str, dataset: &str, metrics: &ActorMetrics, stop: proto::transport::Stop) -> Result<PipelineSummary, ActorError> {
    let ns = config.experiment.namespace();
    let transport = Transport::open(&ns, &services::actor_process(actor_id))?.stopped_by(stop);
    let slots_n = config.actor.slots;
    let mut slots = make_slots(config, |i| config.experiment.seed.wrapping_mul(1_000_003).wrapping_add(i as u64))?;
    let action_spec = slots[0].env.action_spec();
    let obs_kind = slots[0].env.obs_spec().kind();
    let mut link = connect(&transport, config, actor_id, dataset, false, metrics, &mut slots)?;
    tracing::info!(actor = actor_id, env = %config.actor.env, slots = slots_n, "registered; publishing steps");

    let started = Instant::now();
    let mut policy = RandomSteps::new(action_spec, obs_kind, slots_n, metrics);
    let interrupted = publish_rounds(&transport, &mut link, &mut slots, &mut policy, config.pipeline.steps_per_slot)?;
    let elapsed = started.elapsed().as_secs_f64();
    link.writer.flush(&transport);

    let (published, acknowledged) = link.unregister(&mut slots)?;
    if interrupted {
        tracing::info!("stopped early by a termination request; everything published is durable");
    }
    let total: u64 = slots.iter().map(|s| s.stream.seq - s.stream.first_seq).sum();
    let returns = &policy.returns;
    Ok(PipelineSummary {
        actor: actor_id.to_owned(),
        env: config.actor.env.clone(),
        slots: slots_n,
        published,
        acknowledged,
        steps_this_run: total,
        reconnects: metrics.reconnects.get(),
        episodes: returns.len() as u64,
        return_mean: if returns.is_empty() { 0.0 } else { returns.iter().sum::<f64>() / returns.len() as f64 },
        steps_per_second: total as f64 / elapsed.max(1e-9),
    })
}

/// Runs the slots round by round until each published `target` steps in this run: after each
/// round the steps are flushed, then a lost server is recovered from (no reader got the round) or,
/// every [`ACK_EVERY_ROUNDS`] rounds, durable steps are released; a termination request ends the
/// rounds there. Returns whether one did.
fn publish_rounds(transport: &Transport, link: &mut Link<'_>, slots: &mut [Slot], policy: &mut RandomSteps<'_>, target: u64) -> Result<bool, ActorError> {
    let mut round = 0u64;
    while slots.iter().any(|s| s.stream.seq - s.stream.first_seq < target) {
        for (i, slot) in slots.iter_mut().enumerate() {
            if slot.stream.seq - slot.stream.first_seq >= target {
                continue;
            }
            policy.step(i, slot, link)?;
        }
        link.writer.flush(transport);
        round += 1;
        if link.writer.last_recipients() == 0 {
            link.recover(slots)?;
        } else if round.is_multiple_of(ACK_EVERY_ROUNDS) {
            link.trim(slots)?;
        }
        if transport.termination_requested() {
            tracing::warn!("termination requested; unregistering with what was published");
            return Ok(true);
        }
    }
    Ok(false)
}

/// The seeded random policy on every slot, and what its steps need between them.
struct RandomSteps<'a> {
    action_spec: ActionSpec,
    obs_kind: ObsKind,
    metrics: &'a ActorMetrics,
    /// Where envs that do not keep their own observation bytes write them, and where a step's
    /// non-finite values are fixed (see `sanitize`).
    scratch: Vec<u8>,
    repaired: Vec<u8>,
    action: Vec<f32>,
    zero_action: Vec<f32>,
    /// The undiscounted returns of the finished episodes.
    returns: Vec<f64>,
    /// Per slot: the next step is an episode's first (a reset).
    pending_reset: Vec<bool>,
}

impl<'a> RandomSteps<'a> {
    fn new(action_spec: ActionSpec, obs_kind: ObsKind, slots_n: u32, metrics: &'a ActorMetrics) -> Self {
        RandomSteps {
            zero_action: vec![0.0f32; action_spec.values() as usize],
            action_spec,
            obs_kind,
            metrics,
            scratch: Vec::new(),
            repaired: Vec::new(),
            action: Vec::new(),
            returns: Vec::new(),
            pending_reset: vec![true; slots_n as usize],
        }
    }

    /// One step of slot `i` (a reset where an episode begins, else a random action), published.
    fn step(&mut self, i: usize, slot: &mut Slot, link: &mut Link<'_>) -> Result<(), ActorError> {
        let metrics = self.metrics;
        let ((mut step, obs), act) = if self.pending_reset[i] {
            self.pending_reset[i] = false;
            slot.stream.step_in_episode = 0;
            slot.episode_return = 0.0;
            slot.episode_success = false;
            let seed = slot.rng.next_u64();
            (slot.env.reset_into(seed, &mut self.scratch), &self.zero_action)
        } else {
            self.action_spec.random(&mut slot.rng, &mut self.action);
            slot.stream.step_in_episode += 1;
            (slot.env.step_into(&self.action, &mut self.scratch), &self.action)
        };
        let (failed, obs) = sanitize(&mut step, obs, self.obs_kind, &mut self.repaired);
        if failed {
            metrics.env_failures.inc();
            tracing::error!(slot = i, episode = slot.stream.episode, step = slot.stream.step_in_episode, "env failure (non-finite physics); episode ended");
        }
        let extra = if failed { step_flags::ENV_FAILURE } else { 0 } | step_flags::of_success(step.success);
        slot.episode_return += step.reward as f64;
        link.publish(&mut slot.stream, Outgoing { slot: i as u32, step: &step, obs, action: act, lease_id: 0, flags: extra })?;
        slot.count_success(metrics);
        if step.is_last {
            self.returns.push(slot.episode_return);
            slot.stream.episode += 1;
            metrics.episodes.inc();
            slot.end_episode(metrics);
            self.pending_reset[i] = true;
        }
        Ok(())
    }
}
