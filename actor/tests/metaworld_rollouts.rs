//! Random-policy episodes of the Metaworld tasks against the `metaworld` package's, in
//! distribution: whole episodes (250 agent steps) under uniform random actions in [−1, 1], ours
//! through `actor::rollout::rollout` (what `actor rollout` prints) and the package's through
//! `tests/metaworld_reference.py rollouts`, 200 episodes each. The mean return, the share of
//! episodes with a success and the share ending in one must agree within 5 combined standard
//! errors (plus 1e-9, for tasks where neither side ever succeeds). The replays in
//! `metaworld_reference.rs` check the same physics step by step; this checks that nothing of an
//! episode's course, resets included, is left out of them.
use std::path::Path;
use std::process::Command;

use proto::config::{ObsMode, RenderPreset};

mod common;

const EPISODES: u64 = 200;

fn manifest() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The package's episodes: (return, any success, final success) each.
fn package_episodes(task: &str) -> Vec<(f64, bool, bool)> {
    let out = Command::new(common::python("metaworld 3.1.1"))
        .arg(manifest().join("tests/metaworld_reference.py"))
        .args(["rollouts", "--task", task, "--seed", "0", "--episodes", &EPISODES.to_string()])
        .output()
        .expect("the venv's Python starts");
    assert!(out.status.success(), "metaworld_reference.py rollouts failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["return"].as_f64().unwrap(), v["success"].as_bool().unwrap(), v["final_success"].as_bool().unwrap())
        })
        .collect()
}

fn mean_se(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

/// Asserts |a − b| within 5 combined standard errors (plus `floor`); returns the distance in them.
fn agree(task: &str, what: &str, (a, sa): (f64, f64), (b, sb): (f64, f64)) -> f64 {
    let se = (sa * sa + sb * sb).sqrt();
    assert!((a - b).abs() <= 5.0 * se + 1e-9, "metaworld/{task}: {what} {a:.4} (±{sa:.4}) vs the package's {b:.4} (±{sb:.4})");
    if se > 0.0 {
        (a - b).abs() / se
    } else {
        0.0
    }
}

fn rate_se(p: f64, n: f64) -> (f64, f64) {
    (p, (p * (1.0 - p) / n).sqrt())
}

fn rollouts_match_the_package(task: &str) {
    let theirs = package_episodes(task);
    assert_eq!(theirs.len(), EPISODES as usize);
    let ours = actor::rollout::rollout(&format!("metaworld/{task}"), ObsMode::Proprio, RenderPreset::Fast, EPISODES, 7).unwrap();
    assert_eq!(ours.length_mean, 250.0, "metaworld/{task}: every episode has 250 agent steps");
    let n = EPISODES as f64;
    let returns: Vec<f64> = theirs.iter().map(|e| e.0).collect();
    let rate = |f: fn(&(f64, bool, bool)) -> bool| theirs.iter().filter(|e| f(e)).count() as f64 / n;
    let (their_success, their_final) = (rate(|e| e.1), rate(|e| e.2));
    let (our_success, our_final) = (ours.success_rate.expect("Metaworld reports success"), ours.final_success_rate.expect("and the final one"));
    let d_return = agree(task, "mean return", (ours.return_mean, ours.return_std / (n - 1.0).sqrt()), mean_se(&returns));
    let d_success = agree(task, "success rate", rate_se(our_success, n), rate_se(their_success, n));
    let d_final = agree(task, "final success rate", rate_se(our_final, n), rate_se(their_final, n));
    let (their_mean, _) = mean_se(&returns);
    println!(
        "metaworld/{task}: {EPISODES} random episodes each; return {:.2} vs the package's {their_mean:.2} ({d_return:.2} SE), success {our_success:.3} vs {their_success:.3} ({d_success:.2} SE), final {our_final:.3} vs {their_final:.3} ({d_final:.2} SE)",
        ours.return_mean
    );
}

macro_rules! rollout_checks {
    ($($name:ident: $task:literal;)*) => {
        mod random_episodes_are_distributed_as_the_package_s {
            $(#[test] fn $name() { super::rollouts_match_the_package($task); })*
        }
    };
}

rollout_checks! {
    assembly: "assembly";
    basketball: "basketball";
    button_press: "button-press";
    lever_pull: "lever-pull";
    peg_insert_side: "peg-insert-side";
    pick_place: "pick-place";
    soccer: "soccer";
    window_open: "window-open";
}
