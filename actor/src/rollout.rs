//! `actor rollout`: episodes of one env under a policy, in process, summarised as JSON; and
//! `actor bench`: env steps per second beside the bare simulator's.
use std::time::Instant;

use proto::config::{ObsMode, RenderPreset};
use proto::rng::SplitMix64;
use serde::Serialize;

use crate::env::{self, EnvError};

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
    /// Envs with a success criterion (Metaworld): the share of episodes in which some agent step
    /// succeeded, and in which the last one did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub success_rate: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub final_success_rate: Option<f64>,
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
    let (mut successes, mut final_successes) = (0u64, 0u64);
    let mut steps = 0u64;
    let start = Instant::now();
    for _ in 0..episodes {
        let (mut step, _) = env.reset_into(rng.next_u64(), &mut scratch);
        let (mut ret, mut len, mut succeeded) = (0.0f64, 0u64, false);
        while !step.is_last {
            spec.random(&mut rng, &mut action);
            (step, _) = env.step_into(&action, &mut scratch);
            ret += step.reward as f64;
            len += 1;
            succeeded |= env.success() == Some(true);
        }
        successes += u64::from(succeeded);
        final_successes += u64::from(env.success() == Some(true));
        steps += len;
        returns.push(ret);
        lengths.push(len as f64);
    }
    let has_success = env.success().is_some();
    let rate = |n: u64| has_success.then(|| n as f64 / episodes.max(1) as f64);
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
        success_rate: rate(successes),
        final_success_rate: rate(final_successes),
    })
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub env: String,
    /// Env steps timed per round.
    pub steps: u64,
    /// Rounds: each times our env and its baseline — the bare physics loop in slices alternating
    /// with the env's, the Python package after the env — so that this host's drifting speed hits
    /// both sides of a ratio. The figures below are medians over the rounds.
    pub rounds: usize,
    /// Env steps per second under a random policy (resets included as they come), each step's
    /// observation's bytes ready for a step record (`Env::step_into`, as served).
    pub env_steps_per_second: f64,
    /// The bare simulator loop of the same model, where there is one (`mj_step`s per second).
    pub bare_physics_steps_per_second: Option<f64>,
    /// Simulator steps per env step (action repeat × sub-steps), where there is a simulator.
    pub physics_steps_per_env_step: Option<u32>,
    /// The bare loop in env steps per second: `bare_physics_steps_per_second / physics_steps_per_env_step`.
    pub bare_env_steps_per_second: Option<f64>,
    /// `env_steps_per_second / bare_env_steps_per_second` (the median of the rounds' ratios): the
    /// env against as many bare physics steps as its env steps take, so episode starts' extra
    /// physics (e.g. cheetah's 200 settling steps per reset) count against the env.
    pub env_vs_bare_physics: Option<f64>,
    /// Physics steps the env took in the timed loops (all rounds), episode starts' settling included.
    pub physics_steps_in_env: Option<u64>,
    /// The same work on both sides (the median of the rounds' ratios): the env's physics steps per
    /// second of its loop over the bare loop's physics steps per second — what reward,
    /// observation, action mapping and resets cost beyond the physics (the target for DMC
    /// proprio: ≥ 0.9).
    pub env_vs_bare_same_physics: Option<f64>,
    /// MinAtar and Metaworld `proprio`: the Python package's (`minatar`, `metaworld`)
    /// random-policy steps per second, measured in the same run after each round of ours (the
    /// bootstrap venv's Python), and our ratio to it (the median of the rounds' ratios; targets:
    /// MinAtar ≥ 50, Metaworld ≥ 5).
    pub python_steps_per_second: Option<f64>,
    pub vs_python: Option<f64>,
    /// Each round's figures, in order, to show the spread.
    pub per_round: Vec<BenchRound>,
}

/// One round of [`bench`]: our env, then its baseline.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRound {
    /// Our env's timed loop.
    pub seconds: f64,
    pub env_steps_per_second: f64,
    pub bare_physics_steps_per_second: Option<f64>,
    pub physics_steps_in_env: Option<u64>,
    pub python_steps_per_second: Option<f64>,
}

/// Slices per round, alternating our env and the bare physics loop.
const SLICES: u64 = 10;

/// Python steps per round of the MinAtar baseline, at most (a round also ends after about a second).
const PYTHON_STEPS: u64 = 200_000;

/// Steps per second of the Python `minatar` package on `game` under a random policy, timed in
/// Python (up to `steps` steps or about a second, whichever comes first; each step reads the
/// observation `state()` as our step builds it; resets included as they come), with the bootstrap
/// venv's interpreter.
fn python_minatar_steps_per_second(game: &str, steps: u64, seed: u64) -> Option<f64> {
    let script = format!(
        "import time, numpy as np\nfrom minatar import Environment\nenv = Environment('{game}')\nenv.seed({seed})\nrng = np.random.default_rng({seed})\nenv.reset()\nacts = rng.integers(0, 6, size={steps}).tolist()\nn = 0\nt = time.perf_counter()\nwhile n < {steps}:\n    for a in acts[n:n + 1000]:\n        r, done = env.act(a)\n        obs = env.state()\n        if done:\n            env.reset()\n    n += len(acts[n:n + 1000])\n    if time.perf_counter() - t > 1.0:\n        break\nprint(n / (time.perf_counter() - t))\n"
    );
    python_rate(&script, "minatar")
}

/// Runs `script` with the bootstrap venv's interpreter (found above the executable) and reads the
/// rate it prints; `None`, with a warning naming the `package` baseline, if it fails.
fn python_rate(script: &str, package: &str) -> Option<f64> {
    let exe = std::env::current_exe().ok()?;
    let python = exe.ancestors().map(|d| d.join(".deps/venv/bin/python")).find(|p| p.exists())?;
    let out = std::process::Command::new(python).args(["-c", script]).output().ok()?;
    if !out.status.success() {
        tracing::warn!(stderr = %String::from_utf8_lossy(&out.stderr), "the Python {package} baseline failed");
        return None;
    }
    String::from_utf8_lossy(&out.stdout).trim().parse().ok()
}

/// Agent steps per second of the `metaworld` package's env for `task` (`<task>-v3`, goal
/// observable, a fresh random goal per reset, 2 env steps per agent step, the package's 500-step
/// truncation) under uniform random actions drawn before the clock starts, timed in Python for up
/// to `steps` agent steps or about a second, resets included as they come; with the bootstrap
/// venv's interpreter and the package's weld data written in MuJoCo 3.17's 12-entry layout
/// (`env::metaworld::WELD_DATA`).
fn python_metaworld_steps_per_second(task: &str, steps: u64, seed: u64) -> Option<f64> {
    let weld = format!("{:?}", crate::env::metaworld::WELD_DATA);
    let script = format!(
        "import time, mujoco, numpy as np\nfrom metaworld.sawyer_xyz_env import SawyerMocapBase\ndef welds(self):\n    for i in range(self.model.neq):\n        if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:\n            self.model.eq_data[i] = {weld}\nSawyerMocapBase.reset_mocap_welds = welds\nfrom metaworld.env_dict import ALL_V3_ENVIRONMENTS\nnp.random.seed({seed})\nenv = ALL_V3_ENVIRONMENTS['{task}-v3']()\nenv._partially_observable = False\nenv._freeze_rand_vec = False\nenv._set_task_called = True\ndel env.sawyer_observation_space\nacts = np.random.default_rng({seed}).uniform(-1, 1, size=({steps}, 4))\nt = time.perf_counter()\nenv.reset()\nn = 0\nwhile n < {steps}:\n    for _ in range(2):\n        obs, r, term, trunc, info = env.step(acts[n])\n    n += 1\n    if trunc:\n        env.reset()\n    if n % 100 == 0 and time.perf_counter() - t > 1.0:\n        break\nprint(n / (time.perf_counter() - t))\n"
    );
    python_rate(&script, "metaworld")
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 })
}

/// Measures `rounds` rounds of `steps` env steps of `id` under a random policy, each followed by
/// its baseline.
pub fn bench(id: &str, obs: ObsMode, render: RenderPreset, steps: u64, rounds: usize, seed: u64) -> Result<BenchReport, EnvError> {
    let mut env = env::make_with(id, obs, render)?;
    let spec = env.action_spec();
    let mut rng = SplitMix64::new(seed);
    let (mut action, mut actions) = (Vec::new(), Vec::new());
    // Each step's observation bytes come as the actor gets them for its step record (`serve`,
    // `pipeline`): the env's own, or written into this scratch buffer. Each is read (its length
    // summed) so that the work of making it cannot be left out.
    let mut scratch = Vec::new();
    let mut obs_bytes = 0usize;
    let mut episode_over = true;
    let physics_steps_per_env_step = env.physics_steps_per_env_step();
    // The package has no image observation: the baseline is for `proprio` (its `state()`) only.
    let python_game = id.strip_prefix("minatar/").filter(|_| obs == ObsMode::Proprio);
    let python_task = id.strip_prefix("metaworld/").filter(|_| obs == ObsMode::Proprio);
    let mut per_round = Vec::new();
    for round in 0..rounds.max(1) {
        // The actions are drawn before the clock starts, as the Python baseline draws its own.
        actions.clear();
        for _ in 0..steps {
            spec.random(&mut rng, &mut action);
            actions.extend_from_slice(&action);
        }
        let dim = action.len().max(1);
        // The round alternates slices of our env with slices of the bare loop (as many physics
        // steps as the env slice would take without episode starts' settling), so that the two
        // sides of the DMC ratio share the host's moments of speed and slowness.
        let slice_steps = steps.div_ceil(SLICES).max(1) as usize;
        let (mut seconds, mut bare_seconds, mut bare_steps) = (0.0, Some(0.0), 0usize);
        let physics_before = env.physics_steps_taken();
        for slice in actions.chunks(dim * slice_steps) {
            let start = Instant::now();
            for action in slice.chunks_exact(dim) {
                if episode_over {
                    obs_bytes += env.reset_into(rng.next_u64(), &mut scratch).1.len();
                }
                let (step, obs) = env.step_into(action, &mut scratch);
                obs_bytes += obs.len();
                episode_over = step.is_last;
            }
            seconds += start.elapsed().as_secs_f64();
            let physics = slice.len() / dim * physics_steps_per_env_step.unwrap_or(1) as usize;
            bare_seconds = bare_seconds.zip(env.bare_physics_steps_per_second(physics)).map(|(t, rate)| t + physics as f64 / rate);
            bare_steps += physics;
        }
        let seconds = f64::max(seconds, 1e-9);
        let physics_steps_in_env = env.physics_steps_taken().zip(physics_before).map(|(after, before)| after - before);
        let bare = bare_seconds.map(|t| bare_steps as f64 / t.max(1e-9));
        let python = match (python_game, python_task) {
            (Some(game), _) => python_minatar_steps_per_second(game, steps.min(PYTHON_STEPS), seed + round as u64),
            (_, Some(task)) => python_metaworld_steps_per_second(task, steps.min(PYTHON_STEPS), seed + round as u64),
            _ => None,
        };
        per_round.push(BenchRound {
            seconds,
            env_steps_per_second: steps as f64 / seconds,
            bare_physics_steps_per_second: bare,
            physics_steps_in_env,
            python_steps_per_second: python,
        });
    }
    std::hint::black_box(obs_bytes);
    // A median over the rounds of `f(round)`, if every round has it.
    let over_rounds = |f: &dyn Fn(&BenchRound) -> Option<f64>| -> Option<f64> { per_round.iter().map(f).collect::<Option<Vec<f64>>>().and_then(median) };
    let per_env_step = physics_steps_per_env_step.map(f64::from);
    Ok(BenchReport {
        env: id.to_owned(),
        steps,
        rounds: per_round.len(),
        env_steps_per_second: over_rounds(&|r| Some(r.env_steps_per_second)).unwrap_or(0.0),
        bare_physics_steps_per_second: over_rounds(&|r| r.bare_physics_steps_per_second),
        physics_steps_per_env_step,
        bare_env_steps_per_second: over_rounds(&|r| Some(r.bare_physics_steps_per_second? / per_env_step?)),
        env_vs_bare_physics: over_rounds(&|r| Some(r.env_steps_per_second * per_env_step? / r.bare_physics_steps_per_second?)),
        physics_steps_in_env: per_round.iter().map(|r| r.physics_steps_in_env).sum(),
        env_vs_bare_same_physics: over_rounds(&|r| Some(r.physics_steps_in_env? as f64 / r.seconds / r.bare_physics_steps_per_second?)),
        python_steps_per_second: over_rounds(&|r| r.python_steps_per_second),
        vs_python: over_rounds(&|r| Some(r.env_steps_per_second / r.python_steps_per_second?)),
        per_round,
    })
}
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_median_is_the_middle_value_or_the_mean_of_the_middle_two() {
        assert_eq!(median(vec![]), None);
        assert_eq!(median(vec![3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(vec![5.0, 5.0, 1.0, 9.0, 9.0]), Some(5.0));
    }

    #[test]
    fn the_bench_reports_every_round_and_the_median_of_their_rates() {
        let r = bench("toy/corridor", ObsMode::Proprio, RenderPreset::Fast, 5000, 3, 0).unwrap();
        assert_eq!((r.rounds, r.per_round.len(), r.steps), (3, 3, 5000));
        let rates: Vec<f64> = r.per_round.iter().map(|round| round.env_steps_per_second).collect();
        assert!(rates.iter().all(|&rate| rate > 0.0));
        assert_eq!(Some(r.env_steps_per_second), median(rates));
        // No simulator and no Python package behind the corridor: no baseline, no ratio.
        assert!(r.bare_physics_steps_per_second.is_none() && r.env_vs_bare_physics.is_none());
        assert!(r.python_steps_per_second.is_none() && r.vs_python.is_none());
    }

    #[test]
    fn always_truncated_or_arrived_corridor_episodes_have_lengths_within_the_time_limit() {
        let s = rollout("toy/corridor", ObsMode::Proprio, RenderPreset::Fast, 200, 1).unwrap();
        assert_eq!(s.episodes, 200);
        assert!(s.length_mean >= 7.0 && s.length_mean <= 20.0, "{s:?}");
        assert!((0.0..=1.0).contains(&s.return_mean));
    }
}
