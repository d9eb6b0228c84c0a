//! `actor rollout`: episodes of one env under a policy, in process, summarised as JSON; and
//! `actor bench`: env steps per second beside the bare simulator's.
use std::time::Instant;

use proto::config::{ObsMode, RenderPreset};
use proto::rng::SplitMix64;
use serde::Serialize;

use crate::env::{self, EnvError};
use crate::pipeline::random_action;

#[derive(Debug, Clone, Serialize)]
pub struct RolloutSummary {
    pub env: String,
    pub episodes: u64,
    pub return_mean: f64,
    pub return_std: f64,
    /// Agent steps per episode (the reset step not counted).
    pub length_mean: f64,
    pub length_std: f64,
    pub steps_per_second: f64,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Runs `episodes` episodes of `id` under a seeded uniform random policy.
pub fn rollout(id: &str, obs: ObsMode, render: RenderPreset, episodes: u64, seed: u64) -> Result<RolloutSummary, EnvError> {
    let mut env = env::make_with(id, obs, render)?;
    let spec = env.action_spec();
    let mut rng = SplitMix64::new(seed);
    let mut action = Vec::new();
    let (mut returns, mut lengths) = (Vec::new(), Vec::new());
    let mut steps = 0u64;
    let start = Instant::now();
    for _ in 0..episodes {
        let mut step = env.reset(rng.next_u64());
        let (mut ret, mut len) = (0.0f64, 0u64);
        while !step.is_last {
            random_action(&spec, &mut rng, &mut action);
            step = env.step(&action);
            ret += step.reward as f64;
            len += 1;
        }
        steps += len;
        returns.push(ret);
        lengths.push(len as f64);
    }
    let (return_mean, return_std) = mean_std(&returns);
    let (length_mean, length_std) = mean_std(&lengths);
    Ok(RolloutSummary {
        env: id.to_owned(),
        episodes,
        return_mean,
        return_std,
        length_mean,
        length_std,
        steps_per_second: steps as f64 / start.elapsed().as_secs_f64().max(1e-9),
    })
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub env: String,
    pub steps: u64,
    /// Env steps per second under a random policy (resets included as they come).
    pub env_steps_per_second: f64,
    /// The bare simulator loop of the same model, where there is one.
    pub bare_physics_steps_per_second: Option<f64>,
}

/// Measures `steps` env steps of `id` under a random policy.
pub fn bench(id: &str, obs: ObsMode, render: RenderPreset, steps: u64, seed: u64) -> Result<BenchReport, EnvError> {
    let mut env = env::make_with(id, obs, render)?;
    let spec = env.action_spec();
    let mut rng = SplitMix64::new(seed);
    let mut action = Vec::new();
    let start = Instant::now();
    let mut episode_over = true;
    for _ in 0..steps {
        if episode_over {
            env.reset(rng.next_u64());
        }
        random_action(&spec, &mut rng, &mut action);
        episode_over = env.step(&action).is_last;
    }
    let env_steps_per_second = steps as f64 / start.elapsed().as_secs_f64().max(1e-9);
    let bare_physics_steps_per_second = env.bare_physics_steps_per_second(steps as usize);
    Ok(BenchReport { env: id.to_owned(), steps, env_steps_per_second, bare_physics_steps_per_second })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn always_truncated_or_arrived_corridor_episodes_have_lengths_within_the_time_limit() {
        let s = rollout("toy/corridor", ObsMode::Proprio, RenderPreset::Fast, 200, 1).unwrap();
        assert_eq!(s.episodes, 200);
        assert!(s.length_mean >= 7.0 && s.length_mean <= 20.0, "{s:?}");
        assert!((0.0..=1.0).contains(&s.return_mean));
    }
}
