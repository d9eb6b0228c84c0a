//! The **imagination OOD ratio**: how far the current policy would take the agent from its data,
//! measured with no env interaction (beyond the paper: its OOD ratio needs evaluation episodes).
//!
//! From a replay batch the world model observes (as in training), the posterior states at offsets
//! `0, H, 2H, …` (each with `H` steps of data after it) are the starts. From each, the model imagines
//! `H` steps twice, without gradients:
//!
//! - **policy**: actions sampled from the current policy (as the actor-critic update imagines);
//! - **open loop**: the actions the data took after that start.
//!
//! The policy-input autoencoder (App. A.8), trained on replay posteriors, scores the imagined
//! states (steps `1..=H`) by its squared reconstruction error, per part of the state `[h, z]`:
//!
//! - `imag_ratio = ℓ_h(policy) / ℓ_h(open loop)`, the error on the deterministic part `h`: both
//!   rollouts start from the same states and only the actions differ, so what imagination does to
//!   any state cancels; ≈ 1 when the policy does what the data did, above 1 when it leads where the
//!   data never went. **The signal the offline trigger uses.** Why `h`: the stochastic part of an
//!   imagined state is a fresh categorical sample at every step, whose reconstruction error is
//!   mostly sampling noise, in distribution or not; `h` integrates the actions taken, and leaves
//!   the states the autoencoder knows when they are actions the data never took. (The unit test
//!   below measures it: `h`'s error grows about 1.9× for a policy that leaves the data's region,
//!   the whole state's about 1.15×. A probe not kept in the repository decoded those rollouts:
//!   the world model itself stops at the region's border while the policy pushes on.)
//! - `imag_ratio_full`: the same on the whole state `[h, z]`;
//! - `imag_ratio_replay = ℓ(policy) / ℓ(replay posteriors)` on the whole state: imagined (prior)
//!   states differ from posteriors even in distribution, so it sits above 1 by an offset.
//!
//! The alternatives stay in every line that carries the signal, for calibration.
use tch::{Kind, Tensor};

use crate::agent::{Agent, TrainBatch};

/// Mean squared reconstruction errors of the policy-input autoencoder: on `h` and on `[h, z]`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Errors {
    pub deter: f64,
    pub full: f64,
}

/// One measurement, with the errors it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct ImaginationReport {
    /// On the states imagined under the policy.
    pub policy: Errors,
    /// On the states imagined under the data's own actions.
    pub open_loop: Errors,
    /// On the batch's posterior states.
    pub replay: Errors,
    /// Imagined rollouts (starts) of each kind.
    pub starts: usize,
    /// Wall time of the measurement (observe, imagine twice, score).
    pub seconds: f64,
}

fn ratio(a: f64, b: f64) -> Option<f64> {
    (b > 0.0 && a.is_finite()).then(|| a / b)
}

impl ImaginationReport {
    /// `ℓ_h(policy) / ℓ_h(open loop)`: the trigger's signal.
    pub fn ratio(&self) -> Option<f64> {
        ratio(self.policy.deter, self.open_loop.deter)
    }

    /// The keys of a metrics line: the signal, its alternatives, the errors, the cost.
    pub fn keys(&self) -> proto::files::Imagination {
        proto::files::Imagination {
            imag_ratio: self.ratio(),
            imag_ratio_full: ratio(self.policy.full, self.open_loop.full),
            imag_ratio_replay: ratio(self.policy.full, self.replay.full),
            imag_pae_h_policy: self.policy.deter,
            imag_pae_policy: self.policy.full,
            imag_pae_h_open_loop: self.open_loop.deter,
            imag_pae_open_loop: self.open_loop.full,
            imag_pae_h_replay: self.replay.deter,
            imag_pae_replay: self.replay.full,
            imag_starts: self.starts as u64,
            imag_seconds: self.seconds,
        }
    }
}

/// The imagination OOD ratio of `agent`'s current policy on replay `batch` (module header).
pub fn measure(agent: &Agent, batch: &TrainBatch) -> Result<ImaginationReport, tch::TchError> {
    let beh = agent.task_behavior();
    measure_with(agent, batch, beh.config().imag_length, |feat| beh.policy(feat).sample())
}

/// [`measure`] with another policy `act(feat [N, F]) → action [N, A]` (tests use fixed ones).
pub fn measure_with(agent: &Agent, batch: &TrainBatch, horizon: i64, mut act: impl FnMut(&Tensor) -> Tensor) -> Result<ImaginationReport, tch::TchError> {
    let t0 = std::time::Instant::now();
    tch::no_grad(|| {
        let rssm = &agent.wm.rssm;
        let (_, _, post) = agent.wm.loss(&batch.wm_inputs());
        let post = post.detach();
        let length = post.deter.size()[1];
        let offsets: Vec<i64> = (0..length - horizon).step_by(horizon as usize).collect();
        if offsets.is_empty() {
            return Err(tch::TchError::Shape(format!("imagination ratio: batch length {length} leaves no start with {horizon} steps after it")));
        }
        let starts = crate::nets::RssmState::cat(&offsets.iter().map(|&t| post.select(1, t)).collect::<Vec<_>>(), 0);
        // The data's actions after each start: prev_action[t + 1 ..= t + H].
        let data_actions = Tensor::cat(&offsets.iter().map(|&t| batch.prev_action.narrow(1, t + 1, horizon)).collect::<Vec<_>>(), 0);
        let (policy_states, _) = rssm.imagine(&starts, horizon, |s| act(&rssm.feat(s)));
        let mut k = 0;
        let (open_states, _) = rssm.imagine(&starts, horizon, |_| {
            k += 1;
            data_actions.select(1, k - 1)
        });
        let deter = starts.deter.size()[1];
        let score = |states: &crate::nets::RssmState| {
            let x = rssm.feat(states);
            let err = (agent.pae.forward(&x) - &x).square();
            Errors { deter: err.narrow(-1, 0, deter).mean(Kind::Float).double_value(&[]), full: err.mean(Kind::Float).double_value(&[]) }
        };
        Ok(ImaginationReport {
            policy: score(&policy_states),
            open_loop: score(&open_states),
            replay: score(&post),
            starts: starts.deter.size()[0] as usize,
            seconds: t0.elapsed().as_secs_f64(),
        })
    })
}

#[cfg(test)]
mod tests_support {
    use super::*;
    use crate::agent::AgentConfig;
    use crate::nets::{ActSpace, ObsSpace};
    use crate::optim::LaPropConfig;
    use crate::preset::Preset;
    use tch::Device;

    /// A point on a line, `x ∈ [0, 1]`, moved ±0.1 by action 0 (left) or 1 (right). The data's
    /// policy stays in `[0, 0.3]`: random moves, turned back at the edges. Observation `[x, 1 − x]`.
    pub fn region_batch(rows: i64, len: i64, seed: u64) -> TrainBatch {
        let mut rng = proto::rng::SplitMix64::new(seed);
        let (mut obs, mut prev, mut first) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..rows {
            let mut x = 0.3 * rng.below(1000) as f32 / 1000.0;
            for t in 0..len {
                if t > 0 {
                    let right = if x >= 0.39 {
                        false
                    } else if x <= 0.01 {
                        true
                    } else {
                        rng.below(2) == 1
                    };
                    x = (x + if right { 0.04 } else { -0.04 }).clamp(0.0, 1.0);
                    prev.extend(if right { [0.0f32, 1.0] } else { [1.0, 0.0] });
                } else {
                    prev.extend([0.0f32, 0.0]);
                }
                obs.extend([x, 1.0 - x]);
                first.push(t == 0);
            }
        }
        TrainBatch {
            image: None,
            vector: Some(Tensor::from_slice(&obs).view([rows, len, 2])),
            prev_action: Tensor::from_slice(&prev).view([rows, len, 2]),
            reward: Tensor::zeros([rows, len], (Kind::Float, Device::Cpu)),
            is_first: Tensor::from_slice(&first).view([rows, len]),
            is_last: Tensor::zeros([rows, len], (Kind::Bool, Device::Cpu)),
            is_terminal: Tensor::zeros([rows, len], (Kind::Bool, Device::Cpu)),
        }
    }

    /// A tiny agent trained `updates` times on region batches.
    pub fn trained_agent(updates: u64) -> Agent {
        let cfg = AgentConfig {
            preset: Preset::by_name("tiny").unwrap(),
            obs: ObsSpace { image: None, vector: Some(2) },
            act: ActSpace::Discrete(2),
            device: Device::Cpu,
            seed: 5,
            explore: None,
        };
        let mut agent = Agent::with_optimizer(cfg, LaPropConfig { lr: 1e-3, warmup: 0, ..Default::default() }).unwrap();
        for i in 0..updates {
            agent.train(&region_batch(8, 48, i)).unwrap();
        }
        agent
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::*;
    use super::*;
    use tch::Device;

    #[test]
    fn the_imagination_ratio_is_about_one_for_a_policy_that_stays_in_the_data_and_above_one_for_one_that_leaves() {
        let agent = trained_agent(400);
        let held_out = region_batch(16, 48, 10_000);
        let onehot = |right: &Tensor| Tensor::stack(&[1.0 - right, right.shallow_clone()], -1);
        let n_of = |feat: &Tensor| feat.size()[0];
        // Stays: random moves, like the data (from starts inside the region).
        let mut rng = proto::rng::SplitMix64::new(3);
        let stays = measure_with(&agent, &held_out, 15, |feat| {
            let coins: Vec<f32> = (0..n_of(feat)).map(|_| rng.below(2) as f32).collect();
            onehot(&Tensor::from_slice(&coins))
        })
        .unwrap();
        // Leaves: always right, 15 · 0.1 = 1.5 past its start, out of [0, 0.3].
        let leaves = measure_with(&agent, &held_out, 15, |feat| onehot(&Tensor::ones([n_of(feat)], (Kind::Float, Device::Cpu)))).unwrap();
        let (own, out) = (stays.ratio().unwrap(), leaves.ratio().unwrap());
        eprintln!("imagination ratio: {own:.3} staying ({stays:?}), {out:.3} leaving ({leaves:?})");
        assert!((own - 1.0).abs() < 0.15, "a policy that moves as the data did: {own}");
        // The trained agent varies with how the machine's load splits libtorch's math across
        // threads (400 updates amplify the last bits): leaving measured 1.88 alone and 1.35 (staying
        // 0.97) in the full suite on 2 busy cores. The bound is below both, well above staying.
        assert!(out > 1.25 * own, "a policy that leaves the region: {out} (staying: {own})");
        // The policy's own measurement runs too, on the same starts.
        let policy = measure(&agent, &held_out).unwrap();
        assert_eq!(policy.starts, stays.starts);
        assert!(policy.ratio().is_some_and(f64::is_finite) && policy.seconds > 0.0);
    }
}
