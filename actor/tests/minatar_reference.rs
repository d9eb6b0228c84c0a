//! Tandem's MinAtar games against the reference package `minatar` 1.0.15, by the distributions of
//! random-policy episodes: the same policy plays each game in tandem (through the env registry, with
//! the default settings: sticky actions 0.1, ramping on, truncation at 2500) and in the package
//! (`minatar_reference.py`, run with the project venv), and the two samples must agree on
//! - the mean return and the mean episode length: |Δ| ≤ 4·√(se₁² + se₂²);
//! - the whole return and episode-length distributions: the two-sample Kolmogorov–Smirnov statistic
//!   D ≤ c(α)·√((n+m)/(nm)) with α = 0.001 (c = 1.95);
//! - per frame feature, its mean over an episode's frames (|z| ≤ 4.5). The features of a frame are,
//!   per channel, the number of active cells and the sums of their column and of their row indices
//!   (so positions count, not only numbers: a mirrored start would show);
//! - the frame-by-frame profile: for each of the first frames t, each feature's mean at frame t, and
//!   the mean reward at t, over the episodes that reach t (at least 100 on both sides; |z| ≤ 5.5:
//!   with a few thousand such tests per game, a false alarm under normal statistics has odds of
//!   about 10⁻⁴).
//!
//! The profile is what catches an off-by-one in a rule: a spawn or move timer off by one frame moves
//! the frames where objects appear or step, which the random policy hardly affects in the first
//! frames. Both sides are seeded, so a run is reproducible. Rules that random play never reaches
//! (a cleared Space Invaders wave, Seaquest's 6-diver surfacing, late Asterix ramps) are left to
//! the frame-by-frame check in `actor/src/env/minatar/trajectory_check.rs` and the unit tests;
//! this test adds the env wrapper (sticky actions, across resets too) and the time limit.
//!
//! Samples per side: asterix 3000, seaquest 8000, space_invaders 2000 episodes of the uniform
//! policy; breakout 12000 uniform and 16000 of a deterministic left-then-right policy (which shows
//! the sticky-action probability and the carry-over of the last action into the next episode);
//! freeway, whose episodes are 2501 frames, 300 uniform and 300 of an up-biased policy (up with
//! probability 2/3, else uniform), whose returns carry the car and collision rules, instead of
//! 1000 uniform ones, to keep the test short. Freeway runs without the time limit, so that its
//! episodes end on the package's own 2501st frame.
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use actor::env::minatar::{self, Freeway, MinAtar, Settings};
use actor::env::{Env, Observation};
use proto::config::ObsMode;
use proto::rng::SplitMix64;
use serde_json::Value;

/// First frames compared one by one.
const HORIZON: usize = 400;
/// Frames of the profile need this many episodes reaching them on both sides.
const MIN_ALIVE: u64 = 100;
const Z_MEAN: f64 = 4.0;
const Z_OCCUPANCY: f64 = 4.5;
const Z_PROFILE: f64 = 5.5;
/// c(α) of the two-sample Kolmogorov–Smirnov test for α = 0.001: √(−ln(α/2)/2).
const KS_C: f64 = 1.949;

#[derive(Clone, Copy, PartialEq)]
enum Policy {
    Uniform,
    /// Up with probability 2/3, else uniform.
    Up,
    /// Left as an episode's first action, right after it: a deterministic policy under which
    /// sticky actions show (a sticky first action is the previous episode's right, carried over
    /// by `reset` as in the reference; a sticky second action repeats the left).
    LeftThenRight,
}

impl Policy {
    fn name(self) -> &'static str {
        match self {
            Policy::Uniform => "uniform",
            Policy::Up => "up",
            Policy::LeftThenRight => "left_then_right",
        }
    }
}

#[derive(Default)]
struct Sample {
    returns: Vec<f64>,
    lengths: Vec<f64>,
    /// Per episode, per frame feature: its mean over the episode's frames.
    occupancy: Vec<Vec<f64>>,
    /// Per frame t < HORIZON: episodes reaching it, and per feature (+ reward) sums and squares.
    alive: Vec<u64>,
    sums: Vec<Vec<f64>>,
    squares: Vec<Vec<f64>>,
}

fn python() -> PathBuf {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python");
    assert!(
        python.exists(),
        "{} is missing: the MinAtar reference check runs the Python package `minatar` 1.0.15 from \
         the project venv; run deploy/bootstrap",
        python.display()
    );
    python
}

/// Starts the reference's episodes; they run while tandem plays its own.
fn start_reference(game: &str, episodes: usize, seed: u64, policy: Policy, time_limit: u32, stride: usize) -> Child {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/minatar_reference.py");
    Command::new(python())
        .arg(script)
        .args([game, &episodes.to_string(), &seed.to_string(), policy.name(), &time_limit.to_string()])
        .args([HORIZON.to_string(), stride.to_string()])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start minatar_reference.py")
}

fn finish_reference(child: Child) -> Sample {
    let out = child.wait_with_output().expect("run minatar_reference.py");
    assert!(out.status.success(), "minatar_reference.py failed (is `minatar` installed in the venv? run deploy/bootstrap)");
    let v: Value = serde_json::from_slice(&out.stdout).expect("minatar_reference.py prints JSON");
    let floats = |v: &Value| v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect::<Vec<f64>>();
    let rows = |v: &Value| v.as_array().unwrap().iter().map(floats).collect::<Vec<_>>();
    Sample {
        returns: floats(&v["returns"]),
        lengths: floats(&v["lengths"]),
        occupancy: rows(&v["occupancy"]),
        alive: v["profile"]["alive"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect(),
        sums: rows(&v["profile"]["sums"]),
        squares: rows(&v["profile"]["squares"]),
    }
}

/// Per channel c: active cells, the sum of their columns, the sum of their rows (3c, 3c+1, 3c+2).
fn features(obs: &Observation, channels: usize) -> Vec<f64> {
    let Observation::Vector(v) = obs else { panic!("proprio observations are vectors") };
    let mut f = vec![0.0; 3 * channels];
    for (i, x) in v.iter().enumerate() {
        if *x != 0.0 {
            let (cell, c) = (i / channels, i % channels);
            f[3 * c] += 1.0;
            f[3 * c + 1] += (cell % 10) as f64;
            f[3 * c + 2] += (cell / 10) as f64;
        }
    }
    f
}

fn feature_name(channels: &[&str], k: usize) -> String {
    match channels.get(k / 3) {
        Some(c) => format!("{c} {}", ["cells", "column sum", "row sum"][k % 3]),
        None => "reward".to_owned(),
    }
}

/// Plays `run` in tandem; one env for all its episodes, as one actor slot.
fn play(run: &Run, channels: usize) -> Sample {
    let mut s = Sample {
        alive: vec![0; HORIZON],
        sums: vec![vec![0.0; 3 * channels + 1]; HORIZON],
        squares: vec![vec![0.0; 3 * channels + 1]; HORIZON],
        ..Sample::default()
    };
    let mut env = (run.env)();
    let mut rng = SplitMix64::new(run.seed);
    let record = |s: &mut Sample, t: usize, reward: f64, obs: &Observation, total: &mut [f64]| {
        if t >= HORIZON && !t.is_multiple_of(run.stride) {
            return;
        }
        let f = features(obs, channels);
        if t.is_multiple_of(run.stride) {
            total.iter_mut().zip(&f).for_each(|(a, b)| *a += b);
        }
        if t < HORIZON {
            s.alive[t] += 1;
            for (k, x) in f.iter().copied().chain([reward]).enumerate() {
                s.sums[t][k] += x;
                s.squares[t][k] += x * x;
            }
        }
    };
    for episode in 0..run.episodes {
        let mut step = env.reset(run.seed.wrapping_mul(1_000_003).wrapping_add(episode as u64));
        let mut total = vec![0.0; 3 * channels];
        record(&mut s, 0, 0.0, &step.obs, &mut total);
        let (mut ret, mut t) = (0.0, 0);
        while !step.is_last {
            let action = match run.policy {
                Policy::Up if rng.unit_f32() < 2.0 / 3.0 => 2,
                Policy::LeftThenRight => {
                    if t == 0 {
                        1
                    } else {
                        3
                    }
                }
                _ => rng.below(6),
            };
            step = env.step(&[action as f32]);
            ret += step.reward as f64;
            t += 1;
            record(&mut s, t, step.reward as f64, &step.obs, &mut total);
        }
        s.returns.push(ret);
        s.lengths.push(t as f64);
        s.occupancy.push(total.iter().map(|x| x / (t / run.stride + 1) as f64).collect());
    }
    s
}

fn mean_se(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, (var / n).sqrt())
}

/// |Δ| / √(se₁² + se₂²); infinite for a difference between two constant samples.
fn z(m1: f64, se1: f64, m2: f64, se2: f64) -> f64 {
    let se = (se1 * se1 + se2 * se2).sqrt();
    if se == 0.0 {
        if m1 == m2 {
            0.0
        } else {
            f64::INFINITY
        }
    } else {
        (m1 - m2).abs() / se
    }
}

/// Two-sample Kolmogorov–Smirnov statistic.
fn ks(a: &[f64], b: &[f64]) -> f64 {
    let sorted = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        v
    };
    let (a, b) = (sorted(a), sorted(b));
    let (mut i, mut j, mut d) = (0, 0, 0.0f64);
    while i < a.len() && j < b.len() {
        let x = a[i].min(b[j]);
        while i < a.len() && a[i] <= x {
            i += 1;
        }
        while j < b.len() && b[j] <= x {
            j += 1;
        }
        d = d.max((i as f64 / a.len() as f64 - j as f64 / b.len() as f64).abs());
    }
    d
}

/// Compares the samples; returns the report line and the statistics out of tolerance.
fn compare(label: &str, channels: &[&str], ours: &Sample, theirs: &Sample) -> (String, Vec<String>) {
    let mut failures = Vec::new();
    let (n, m) = (ours.returns.len() as f64, theirs.returns.len() as f64);
    let ks_crit = KS_C * ((n + m) / (n * m)).sqrt();
    let mut report = format!("{label}: n = {n} / {m}");
    for (name, a, b) in [("return", &ours.returns, &theirs.returns), ("length", &ours.lengths, &theirs.lengths)] {
        let ((m1, se1), (m2, se2)) = (mean_se(a), mean_se(b));
        let zv = z(m1, se1, m2, se2);
        let d = ks(a, b);
        report += &format!("; {name} {m1:.3}±{se1:.3} vs {m2:.3}±{se2:.3} (z {zv:.2}, KS {d:.4} ≤ {ks_crit:.4})");
        if zv > Z_MEAN {
            failures.push(format!("mean {name}: tandem {m1:.4}±{se1:.4}, reference {m2:.4}±{se2:.4}, z = {zv:.2}"));
        }
        if d > ks_crit {
            failures.push(format!("{name} distribution: KS D = {d:.4} > {ks_crit:.4}"));
        }
    }
    let zero = |v: &[f64]| v.iter().filter(|&&r| r == 0.0).count() as f64 / v.len() as f64;
    report += &format!("; P(return 0) {:.3} vs {:.3}", zero(&ours.returns), zero(&theirs.returns));
    let mut worst_occupancy = 0.0f64;
    for k in 0..3 * channels.len() {
        let name = feature_name(channels, k);
        let column = |s: &Sample| s.occupancy.iter().map(|o| o[k]).collect::<Vec<_>>();
        let ((m1, se1), (m2, se2)) = (mean_se(&column(ours)), mean_se(&column(theirs)));
        let zv = z(m1, se1, m2, se2);
        worst_occupancy = worst_occupancy.max(zv);
        if zv > Z_OCCUPANCY {
            failures.push(format!("per-frame mean of {name}: tandem {m1:.4}±{se1:.4}, reference {m2:.4}±{se2:.4}, z = {zv:.2}"));
        }
    }
    let (mut tests, mut worst_profile, mut profile_failures) = (0, 0.0f64, 0);
    for t in 0..HORIZON {
        let (n1, n2) = (ours.alive[t], theirs.alive[t]);
        if n1 < MIN_ALIVE || n2 < MIN_ALIVE {
            break;
        }
        for k in 0..=3 * channels.len() {
            let stats = |s: &Sample, n: u64| {
                let mean = s.sums[t][k] / n as f64;
                let var = (s.squares[t][k] / n as f64 - mean * mean).max(0.0);
                (mean, (var / n as f64).sqrt())
            };
            let ((m1, se1), (m2, se2)) = (stats(ours, n1), stats(theirs, n2));
            let zv = z(m1, se1, m2, se2);
            tests += 1;
            worst_profile = worst_profile.max(zv);
            if zv > Z_PROFILE {
                profile_failures += 1;
                if profile_failures <= 8 {
                    let name = feature_name(channels, k);
                    failures.push(format!("frame {t}, {name}: tandem {m1:.4}±{se1:.4}, reference {m2:.4}±{se2:.4}, z = {zv:.2}"));
                }
            }
        }
    }
    if profile_failures > 8 {
        failures.push(format!("… {} more frame profile differences", profile_failures - 8));
    }
    report += &format!("; worst occupancy z {worst_occupancy:.2}; profile: {tests} tests, worst z {worst_profile:.2}, {profile_failures} over {Z_PROFILE}");
    (report, failures)
}

fn channels_of(game: &str) -> &'static [&'static str] {
    minatar::CHANNELS.iter().find(|(g, _)| *g == game).expect("a MinAtar game").1
}

/// One sample to compare: `episodes` episodes of `game` under `policy`, on both sides.
struct Run {
    game: &'static str,
    env: fn() -> Box<dyn Env>,
    episodes: usize,
    policy: Policy,
    /// The reference's episodes are cut after this many actions, as tandem's env (0: never).
    time_limit: u32,
    seed: u64,
    /// The per-episode feature means use every `stride`-th frame.
    stride: usize,
}

impl Run {
    /// The uniform policy, with the paper's time limit.
    fn new(game: &'static str, env: fn() -> Box<dyn Env>, episodes: usize, seed: u64) -> Self {
        Self { game, env, episodes, policy: Policy::Uniform, time_limit: 2500, seed, stride: 1 }
    }
}

/// Runs the samples (the reference's side by side in their own processes) and compares each.
fn check(runs: &[Run]) {
    let children: Vec<Child> = runs.iter().map(|r| start_reference(r.game, r.episodes, r.seed, r.policy, r.time_limit, r.stride)).collect();
    let ours: Vec<Sample> = runs.iter().map(|r| play(r, channels_of(r.game).len())).collect();
    let mut failed = Vec::new();
    for ((run, child), ours) in runs.iter().zip(children).zip(&ours) {
        let theirs = finish_reference(child);
        let label = format!("{} ({} policy)", run.game, run.policy.name());
        let (report, failures) = compare(&label, channels_of(run.game), ours, &theirs);
        eprintln!("{report}");
        if !failures.is_empty() {
            failed.push(format!("{label} differs from the reference:\n  {}\n{report}", failures.join("\n  ")));
        }
    }
    assert!(failed.is_empty(), "{}", failed.join("\n"));
}

/// The env as the actor makes it: the registry's defaults.
fn registry(game: &str) -> Box<dyn Env> {
    actor::env::make(&format!("minatar/{game}"), ObsMode::Proprio).expect("registered")
}

#[test]
fn asterix_matches_the_reference_random_policy_distributions() {
    check(&[Run::new("asterix", || registry("asterix"), 3000, 11)]);
}

#[test]
fn breakout_matches_the_reference_random_policy_distributions() {
    check(&[
        Run::new("breakout", || registry("breakout"), 12000, 12),
        Run { policy: Policy::LeftThenRight, ..Run::new("breakout", || registry("breakout"), 16000, 17) },
    ]);
}

#[test]
fn freeway_matches_the_reference_random_policy_distributions_over_its_2501_frames() {
    let untruncated = || -> Box<dyn Env> { Box::new(MinAtar::<Freeway>::new(Settings { time_limit: None, ..Settings::default() }, ObsMode::Proprio)) };
    let run = |policy, seed| Run { policy, time_limit: 0, stride: 10, ..Run::new("freeway", untruncated, 300, seed) };
    check(&[run(Policy::Uniform, 13), run(Policy::Up, 14)]);
}

#[test]
fn seaquest_matches_the_reference_random_policy_distributions() {
    check(&[Run::new("seaquest", || registry("seaquest"), 8000, 15)]);
}

#[test]
fn space_invaders_matches_the_reference_random_policy_distributions() {
    check(&[Run::new("space_invaders", || registry("space_invaders"), 2000, 16)]);
}
