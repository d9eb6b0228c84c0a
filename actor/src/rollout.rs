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
    let mut scratch = Vec::new();
    let (mut returns, mut lengths) = (Vec::new(), Vec::new());
    let mut steps = 0u64;
    let start = Instant::now();
    for _ in 0..episodes {
        let (mut step, _) = env.reset_into(rng.next_u64(), &mut scratch);
        let (mut ret, mut len) = (0.0f64, 0u64);
        while !step.is_last {
            random_action(&spec, &mut rng, &mut action);
            (step, _) = env.step_into(&action, &mut scratch);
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
    /// Env steps per second under a random policy (resets included as they come), each step's
    /// observation's bytes ready for a step record (`Env::step_into`, as served).
    pub env_steps_per_second: f64,
    /// The bare simulator loop of the same model, where there is one (`mj_step`s per second).
    pub bare_physics_steps_per_second: Option<f64>,
    /// Simulator steps per env step (action repeat × sub-steps), where there is a simulator.
    pub physics_steps_per_env_step: Option<u32>,
    /// The bare loop in env steps per second: `bare_physics_steps_per_second / physics_steps_per_env_step`.
    pub bare_env_steps_per_second: Option<f64>,
    /// `env_steps_per_second / bare_env_steps_per_second`: the env against as many bare physics
    /// steps as its env steps take, so episode starts' extra physics (e.g. cheetah's 200 settling
    /// steps per reset) count against the env.
    pub env_vs_bare_physics: Option<f64>,
    /// Physics steps the env took in the timed loop, episode starts' settling included.
    pub physics_steps_in_env: Option<u64>,
    /// The same work on both sides: `physics_steps_in_env` per second of the env loop over the
    /// bare loop's physics steps per second — what reward, observation, action mapping and resets
    /// cost beyond the physics (the target for DMC proprio: ≥ 0.9).
    pub env_vs_bare_same_physics: Option<f64>,
    /// MinAtar: the Python `minatar` package's random-policy steps per second, measured in the
    /// same run (the bootstrap venv's Python), and our ratio to it (target ≥ 50).
    pub python_steps_per_second: Option<f64>,
    pub vs_python: Option<f64>,
}

/// Steps per second of the Python `minatar` package on `game` under a random policy, timed in
/// Python (`steps` steps, each reading the observation `state()` as our step builds it; resets
/// included as they come), with the bootstrap venv's interpreter.
fn python_minatar_steps_per_second(game: &str, steps: u64, seed: u64) -> Option<f64> {
    let exe = std::env::current_exe().ok()?;
    let python = exe.ancestors().map(|d| d.join(".deps/venv/bin/python")).find(|p| p.exists())?;
    let script = format!(
        "import time, numpy as np\nfrom minatar import Environment\nenv = Environment('{game}')\nenv.seed({seed})\nrng = np.random.default_rng({seed})\nenv.reset()\nacts = rng.integers(0, 6, size={steps})\nt = time.perf_counter()\nfor a in acts:\n    r, done = env.act(int(a))\n    obs = env.state()\n    if done:\n        env.reset()\nprint({steps} / (time.perf_counter() - t))\n"
    );
    let out = std::process::Command::new(python).args(["-c", &script]).output().ok()?;
    if !out.status.success() {
        tracing::warn!(stderr = %String::from_utf8_lossy(&out.stderr), "the Python minatar baseline failed");
        return None;
    }
    String::from_utf8_lossy(&out.stdout).trim().parse().ok()
}

/// Measures `steps` env steps of `id` under a random policy.
pub fn bench(id: &str, obs: ObsMode, render: RenderPreset, steps: u64, seed: u64) -> Result<BenchReport, EnvError> {
    let mut env = env::make_with(id, obs, render)?;
    let spec = env.action_spec();
    let mut rng = SplitMix64::new(seed);
    // The actions are drawn before the clock starts, as the Python baseline draws its own.
    let mut action = Vec::new();
    let mut actions = Vec::new();
    for _ in 0..steps {
        random_action(&spec, &mut rng, &mut action);
        actions.extend_from_slice(&action);
    }
    let dim = action.len().max(1);
    // Each step's observation bytes come as the actor gets them for its step record (`serve`,
    // `pipeline`): the env's own, or written into this scratch buffer. Each is read (its length
    // summed) so that the work of making it cannot be left out.
    let mut scratch = Vec::new();
    let mut obs_bytes = 0usize;
    let physics_before = env.physics_steps_taken();
    let start = Instant::now();
    let mut episode_over = true;
    for action in actions.chunks_exact(dim) {
        if episode_over {
            obs_bytes += env.reset_into(rng.next_u64(), &mut scratch).1.len();
        }
        let (step, obs) = env.step_into(action, &mut scratch);
        obs_bytes += obs.len();
        episode_over = step.is_last;
    }
    let seconds = start.elapsed().as_secs_f64().max(1e-9);
    std::hint::black_box(obs_bytes);
    let env_steps_per_second = steps as f64 / seconds;
    let physics_steps_in_env = env.physics_steps_taken().zip(physics_before).map(|(after, before)| after - before);
    let physics_steps_per_env_step = env.physics_steps_per_env_step();
    // The bare loop runs as many simulator steps as the env steps above took.
    let bare_physics_steps_per_second =
        env.bare_physics_steps_per_second(steps as usize * physics_steps_per_env_step.unwrap_or(1) as usize);
    let bare_env_steps_per_second = bare_physics_steps_per_second.zip(physics_steps_per_env_step).map(|(b, p)| b / p as f64);
    let python_steps_per_second = id.strip_prefix("minatar/").and_then(|game| python_minatar_steps_per_second(game, steps.min(200_000), seed));
    Ok(BenchReport {
        env: id.to_owned(),
        steps,
        env_steps_per_second,
        bare_physics_steps_per_second,
        physics_steps_per_env_step,
        env_vs_bare_physics: bare_env_steps_per_second.map(|b| env_steps_per_second / b),
        physics_steps_in_env,
        env_vs_bare_same_physics: physics_steps_in_env.zip(bare_physics_steps_per_second).map(|(p, b)| p as f64 / seconds / b),
        bare_env_steps_per_second,
        vs_python: python_steps_per_second.map(|p| env_steps_per_second / p),
        python_steps_per_second,
    })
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
