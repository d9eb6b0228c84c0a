//! Running whole episodes on leased slots under a policy: evaluation (`eval` leases) and the
//! random-policy baseline of `learner act`.
//!
//! Each round collects every step that arrived; once every running slot waits for an action the
//! policy answers them as one batch (the lockstep the learners use). Returns are summed per slot
//! and episode; an episode counts when its `is_last` step arrives.
use std::time::{Duration, Instant};

use proto::control::{ActionSpec, LeaseAmount, LeaseMode};
use proto::rng::SplitMix64;
use proto::transport::Transport;
use serde::Serialize;

use crate::leasing::{LeaseClient, LeaseError, LeasedStep};
use crate::lockstep::Lockstep;

/// A policy over a batch of steps of leased slots.
pub trait Policy {
    /// Actions for `steps` (same order); every step is of a slot that waits for an action.
    fn act(&mut self, steps: &[&LeasedStep], spec: &ActionSpec) -> Vec<Vec<f32>>;
}

/// Uniformly random actions.
pub struct RandomPolicy(pub SplitMix64);

impl Policy for RandomPolicy {
    fn act(&mut self, steps: &[&LeasedStep], spec: &ActionSpec) -> Vec<Vec<f32>> {
        steps
            .iter()
            .map(|_| {
                let mut action = Vec::new();
                spec.random(&mut self.0, &mut action);
                action
            })
            .collect()
    }
}

/// What a run of episodes gave.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodesSummary {
    pub env: String,
    pub mode: String,
    pub episodes: u64,
    pub return_mean: f64,
    pub return_std: f64,
    pub length_mean: f64,
    pub steps: u64,
    pub env_failures: u64,
    pub seconds: f64,
}

/// Leases `slots` slots in `mode` for `episodes_per_slot` episodes each and runs them under
/// `policy`, in lockstep (the learner's own loop, `crate::lockstep`). Gives up after `timeout`.
#[allow(clippy::too_many_arguments)]
pub fn run_episodes(
    transport: &Transport,
    client: &mut LeaseClient,
    policy: &mut dyn Policy,
    slots: u32,
    mode: LeaseMode,
    episodes_per_slot: u64,
    seed: u64,
    timeout: Duration,
) -> Result<EpisodesSummary, LeaseError> {
    let started = Instant::now();
    let held = client.lease(transport, slots, mode.clone(), LeaseAmount::Episodes(episodes_per_slot), seed, timeout)?;
    let lease = held.grant.lease_id;
    let spec = held.grant.action.clone();
    let env = held.grant.env.clone();
    let mut lockstep = Lockstep::new(held, None, crate::agent::PolicyMode::Eval, false);
    let mut failures = 0u64;
    let mut batch = Vec::new();
    let target = slots as u64 * episodes_per_slot;
    let mut ended = false;
    while !lockstep.all_done() {
        let finished = lockstep.finished.len();
        if transport.termination_requested() {
            return Err(LeaseError::Interrupted(format!("{finished} of {target} episodes had finished")));
        }
        if started.elapsed() > timeout {
            return Err(LeaseError::TimedOut { waited: started.elapsed(), why: format!("{finished} of {target} episodes finished in time") });
        }
        if client.keep_alive(transport)?.iter().any(|h| h.grant.lease_id == lease) {
            ended = true;
        }
        batch.clear();
        if client.poll_steps(transport, &mut batch)? == 0 {
            if ended {
                // The actor gives the lease back after its last step, so everything is here.
                return Err(LeaseError::Refused(format!(
                    "lease {lease} ended (actor restarted, or gave up waiting for actions) after {finished} of {target} episodes"
                )));
            }
            client.wait(transport, Duration::from_millis(5))?;
            continue;
        }
        for s in batch.drain(..).filter(|s| s.lease_id == lease) {
            failures += s.env_failure as u64;
            lockstep.take(s);
        }
        if let Some(steps) = lockstep.ready() {
            let actions = policy.act(&steps, &spec);
            lockstep.answer(client, transport, &actions)?;
        }
    }
    client.forget(lease);
    let returns: Vec<f64> = lockstep.finished.iter().map(|f| f.ret).collect();
    let lengths: Vec<f64> = lockstep.finished.iter().map(|f| f.len as f64).collect();
    let (mean, std) = mean_std(&returns);
    Ok(EpisodesSummary {
        env,
        mode: match mode {
            LeaseMode::Train { .. } => "train".into(),
            LeaseMode::Eval => "eval".into(),
        },
        episodes: returns.len() as u64,
        return_mean: mean,
        return_std: std,
        length_mean: mean_std(&lengths).0,
        steps: lockstep.received,
        env_failures: failures,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Mean and (population) standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (0.0, 0.0);
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    (mean, (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt())
}
