//! The Metaworld tasks against the `metaworld` 3.1.1 package itself (the bootstrap venv's Python,
//! on MuJoCo 3.17 with the package's weld data in 3.17's layout).
//!
//! - Replay: `tests/metaworld_reference.py` resets the task in the package with a seed, writes
//!   the start state, a whole episode of actions (500 env steps: uniform in [−1.3, 1.3], so that
//!   clipping is exercised, or the package's scripted expert with noise, so that grasps, rewards
//!   of every stage and success are) and what the package returns for them; the real
//!   `actor replay` binary runs the same start and actions. Both at action repeat 2 (250 agent
//!   steps, the wrapper's setting) and 1 (500 agent steps: only there does step 1's previous
//!   frame show the start's `prev_obs`, which for lever-pull and window-open differs from the
//!   frame a forward pass recomputes). Every agent step must agree: success
//!   exactly, reward and every observation value within |a − b| ≤ 1e-12·max(1, |b|). Both sides run
//!   the same libmujoco, so the physics is bit for bit the same; what is left is the order of
//!   floating-point operations in norms and quaternions (at most 1.1e-16 measured), and 1e-12 catches any
//!   wrong constant, step or index.
//!   At t = 0 lever-pull's and window-open's current frame (hand, fingers, object) is left out:
//!   the package reads it before the reset's last forward pass, a replayed start after it
//!   (`replay.rs`); at repeat 1, line 1 checks the frame the package kept (its previous frame).
//! - Starts: the mean of each observation value over 200 resets, ours (our random stream)
//!   against the package's (numpy's), within 5 combined standard errors (plus f32 rounding, for
//!   values that do not vary).
//! - Rollouts (random policy, whole episodes): `metaworld_rollouts.rs`.
use std::path::{Path, PathBuf};
use std::process::Command;

use actor::env::{self, Observation};
use proto::config::ObsMode;

mod common;

const RESETS: u64 = 200;

/// Env steps per episode: the package refuses a step beyond.
const MAX_PATH_LENGTH: u32 = actor::env::metaworld::MAX_PATH_LENGTH;

fn manifest() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// Runs the reference script and returns its stdout.
fn reference(args: &[&str]) -> String {
    let out = Command::new(common::python("metaworld 3.1.1"))
        .arg(manifest().join("tests/metaworld_reference.py"))
        .args(args)
        .output()
        .expect("the venv's Python starts");
    assert!(out.status.success(), "metaworld_reference.py {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("UTF-8 output")
}

fn scratch(name: &str) -> PathBuf {
    common::scratch("metaworld-reference", name)
}

#[derive(Debug)]
struct Line {
    t: u64,
    reward: f64,
    success: bool,
    obs: Vec<f64>,
}

fn parse_lines(text: &str, source: &str) -> Vec<Line> {
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap_or_else(|e| panic!("{source}: bad line {l:?}: {e}"));
            Line {
                t: v["t"].as_u64().unwrap(),
                reward: v["reward"].as_f64().unwrap_or_else(|| panic!("{source}: no reward in {l:?}")),
                success: v["success"].as_bool().unwrap_or_else(|| panic!("{source}: no success in {l:?}")),
                obs: v["obs"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect(),
            }
        })
        .collect()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * b.abs().max(1.0)
}

/// Observation values of line 0 the package reads before its reset's last forward pass.
fn stale_at_reset(task: &str, i: usize) -> bool {
    matches!(task, "lever-pull" | "window-open") && i < 18
}

/// Drives one episode through the package and `actor replay`, `repeat` env steps per agent step,
/// and compares every agent step.
fn replay_matches_the_package(task: &str, policy: &str, seed: u64, repeat: u32) {
    let steps = (MAX_PATH_LENGTH / repeat) as usize;
    let dir = scratch(&format!("{task}-{policy}-x{repeat}"));
    let dir_s = dir.to_str().unwrap();
    let (seed_s, steps_s, repeat_s) = (seed.to_string(), steps.to_string(), repeat.to_string());
    reference(&["trajectory", "--task", task, "--seed", &seed_s, "--steps", &steps_s, "--policy", policy, "--action-repeat", &repeat_s, "--out", dir_s]);
    let expected = parse_lines(&std::fs::read_to_string(dir.join("expected.jsonl")).unwrap(), "metaworld");
    let out = Command::new(env!("CARGO_BIN_EXE_actor"))
        .args(["replay", "--env", &format!("metaworld/{task}")])
        .arg("--state")
        .arg(dir.join("S.json"))
        .arg("--actions")
        .arg(dir.join("A.json"))
        .args(["--action-repeat", &repeat_s])
        .output()
        .unwrap();
    assert!(out.status.success(), "actor replay failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let got = parse_lines(&String::from_utf8(out.stdout).unwrap(), "actor replay");
    assert_eq!(got.len(), steps + 1, "actor replay printed {} lines, expected the start and {steps} steps", got.len());
    assert_eq!(expected.len(), got.len());
    let (mut max_obs, mut max_reward) = (0.0f64, 0.0f64);
    for (g, e) in got.iter().zip(&expected) {
        assert_eq!(g.t, e.t);
        assert_eq!(g.obs.len(), 39, "metaworld/{task} t={}: observation length", e.t);
        assert!(close(g.reward, e.reward), "metaworld/{task} ({policy}, repeat {repeat}) t={}: reward {} vs the package's {}", e.t, g.reward, e.reward);
        assert_eq!(g.success, e.success, "metaworld/{task} ({policy}, repeat {repeat}) t={}: success", e.t);
        for (i, (a, b)) in g.obs.iter().zip(&e.obs).enumerate() {
            if e.t == 0 && stale_at_reset(task, i) {
                continue;
            }
            assert!(close(*a, *b), "metaworld/{task} ({policy}, repeat {repeat}) t={} obs[{i}]: {a} vs the package's {b}", e.t);
            max_obs = max_obs.max((a - b).abs());
        }
        max_reward = max_reward.max((g.reward - e.reward).abs());
    }
    let successes = expected.iter().filter(|e| e.success).count();
    let total: f64 = expected.iter().map(|e| e.reward).sum();
    println!(
        "metaworld/{task} ({policy}, repeat {repeat}): {steps} agent steps, return {total:.3}, {successes} successful; max |Δobs| = {max_obs:e}, max |Δreward| = {max_reward:e}"
    );
    if policy == "expert" {
        // The scripted policy must reach the stages the check is for.
        assert!(successes > 0, "metaworld/{task}: the expert never succeeded, so success was not exercised");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Our reset distribution against the package's, by the mean of every observation value.
fn starts_match_the_package(task: &str) {
    let text = reference(&["starts", "--task", task, "--seed", "0", "--resets", &RESETS.to_string()]);
    let theirs: Vec<Vec<f64>> = text
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["obs"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
        })
        .collect();
    assert_eq!(theirs.len(), RESETS as usize);
    let mut env = env::make(&format!("metaworld/{task}"), ObsMode::Proprio).unwrap();
    let ours: Vec<Vec<f64>> = (0..RESETS)
        .map(|seed| match env.reset(seed).obs {
            Observation::Vector(o) => o.into_iter().map(f64::from).collect(),
            Observation::Image(_) => unreachable!("proprio"),
        })
        .collect();
    common::assert_start_means_agree(&format!("metaworld/{task}"), "the package's", &ours, &theirs, 1e-7);
}

macro_rules! reference_checks {
    ($($name:ident: $task:literal;)*) => {
        /// The tasks this file checks, in registry order.
        const CHECKED: &[&str] = &[$(concat!("metaworld/", $task)),*];
        mod replays_random_actions_as_the_package_does {
            $(#[test] fn $name() { super::replay_matches_the_package($task, "random", 1, 2); })*
        }
        mod replays_the_scripted_expert_as_the_package_does {
            $(#[test] fn $name() { super::replay_matches_the_package($task, "expert", 2, 2); })*
        }
        mod replays_random_actions_one_env_step_each_as_the_package_does {
            $(#[test] fn $name() { super::replay_matches_the_package($task, "random", 1, 1); })*
        }
        mod replays_the_scripted_expert_one_env_step_each_as_the_package_does {
            $(#[test] fn $name() { super::replay_matches_the_package($task, "expert", 2, 1); })*
        }
        mod starts_are_distributed_as_the_package_s {
            $(#[test] fn $name() { super::starts_match_the_package($task); })*
        }
    };
}

reference_checks! {
    assembly: "assembly";
    basketball: "basketball";
    button_press: "button-press";
    lever_pull: "lever-pull";
    peg_insert_side: "peg-insert-side";
    pick_place: "pick-place";
    soccer: "soccer";
    window_open: "window-open";
}

#[test]
fn every_registered_metaworld_task_has_a_reference_check() {
    assert_eq!(actor::env::metaworld::IDS, CHECKED);
}
