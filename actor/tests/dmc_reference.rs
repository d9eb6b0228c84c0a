//! The DMC tasks against dm_control 1.0.50 itself (the bootstrap venv's Python).
//!
//! - Replay: `tests/dmc_reference.py` resets the task in dm_control with a seed, writes the start
//!   state, 50 random actions and what dm_control returns for them; the real `actor replay` binary
//!   runs the same start and actions, and every agent step must agree: reward and discount, and
//!   every observation value within |a − b| ≤ 1e-6·max(1, |b|). For reacher_hard and
//!   point_mass_maze, whose random starts earn no reward in 50 steps, a second start on the goal
//!   exercises the reward too.
//! - Starts: the mean of each observation value over 200 resets, ours (our random stream) against
//!   dm_control's (numpy's), within 5 combined standard errors: the initial-state distributions
//!   agree, not the draws.
//!
//! point_mass_maze has no dm_control original: its reference is the script's own port of ExORL's
//! description on tandem's XML.
use std::path::{Path, PathBuf};
use std::process::Command;

use actor::env::{self, Observation};
use proto::config::ObsMode;

mod common;

const STEPS: usize = 50;
const REPEAT: u32 = 2;
const RESETS: u64 = 200;

fn manifest() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// Runs the reference script and returns its stdout.
fn reference(args: &[&str]) -> String {
    let out = Command::new(common::python("dm_control 1.0.50"))
        .arg(manifest().join("tests/dmc_reference.py"))
        .args(args)
        .arg("--maze-xml")
        .arg(manifest().join("assets/point_mass_maze.xml"))
        .env("MUJOCO_GL", "egl")
        .output()
        .expect("the venv's Python starts");
    assert!(out.status.success(), "dmc_reference.py {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("UTF-8 output")
}

fn scratch(name: &str) -> PathBuf {
    common::scratch("dmc-reference", name)
}

#[derive(Debug)]
struct Line {
    t: u64,
    reward: f64,
    discount: f64,
    obs: Vec<f64>,
}

fn parse_lines(text: &str, source: &str) -> Vec<Line> {
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap_or_else(|e| panic!("{source}: bad line {l:?}: {e}"));
            let num = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("{source}: no {k} in {l:?}"));
            Line {
                t: v["t"].as_u64().unwrap(),
                reward: num("reward"),
                discount: num("discount"),
                obs: v["obs"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect(),
            }
        })
        .collect()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * b.abs().max(1.0)
}

/// Drives one start through dm_control and `actor replay` and compares every agent step.
fn replay_matches_dm_control(task: &str, start: &str) {
    let dir = scratch(&format!("{task}-{start}"));
    let dir_s = dir.to_str().unwrap();
    reference(&["trajectory", "--task", task, "--start", start, "--seed", "0", "--steps", &STEPS.to_string(), "--repeat", &REPEAT.to_string(), "--out", dir_s]);
    let expected = parse_lines(&std::fs::read_to_string(dir.join("expected.jsonl")).unwrap(), "dm_control");
    let out = Command::new(env!("CARGO_BIN_EXE_actor"))
        .args(["replay", "--env", &format!("dmc/{task}"), "--action-repeat", &REPEAT.to_string()])
        .arg("--state")
        .arg(dir.join("state.json"))
        .arg("--actions")
        .arg(dir.join("actions.json"))
        .current_dir(&dir) // MuJoCo writes its MUJOCO_LOG.TXT (cheetah.xml's deprecated settotalmass) there
        .output()
        .unwrap();
    assert!(out.status.success(), "actor replay failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let got = parse_lines(&String::from_utf8(out.stdout).unwrap(), "actor replay");
    assert_eq!(got.len(), STEPS + 1, "actor replay printed {} lines, expected the start and {STEPS} steps", got.len());
    assert_eq!(expected.len(), got.len());
    let (mut max_obs, mut max_reward) = (0.0f64, 0.0f64);
    for (g, e) in got.iter().zip(&expected) {
        assert_eq!(g.t, e.t);
        assert_eq!(g.obs.len(), e.obs.len(), "dmc/{task} t={}: observation length", e.t);
        assert!(close(g.reward, e.reward), "dmc/{task} ({start} start) t={}: reward {} vs dm_control {}", e.t, g.reward, e.reward);
        assert_eq!(g.discount, e.discount, "dmc/{task} t={}: discount", e.t);
        for (i, (a, b)) in g.obs.iter().zip(&e.obs).enumerate() {
            assert!(close(*a, *b), "dmc/{task} ({start} start) t={} obs[{i}]: {a} vs dm_control {b}", e.t);
            max_obs = max_obs.max((a - b).abs());
        }
        max_reward = max_reward.max((g.reward - e.reward).abs());
    }
    let rewarded = expected.iter().filter(|e| e.reward != 0.0).count();
    println!("dmc/{task} ({start} start): {STEPS} agent steps, {rewarded} with reward; max |Δobs| = {max_obs:e}, max |Δreward| = {max_reward:e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Our reset distribution against dm_control's, by the mean of every observation value.
fn starts_match_dm_control(task: &str) {
    let text = reference(&["starts", "--task", task, "--seed", "0", "--resets", &RESETS.to_string()]);
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let theirs: Vec<Vec<f64>> = v["obs"].as_array().unwrap().iter().map(|o| o.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()).collect();
    let mut env = env::make(&format!("dmc/{task}"), ObsMode::Proprio).unwrap();
    let ours: Vec<Vec<f64>> = (0..RESETS)
        .map(|seed| match env.reset(seed).obs {
            Observation::Vector(o) => o.into_iter().map(f64::from).collect(),
            Observation::Image(_) => unreachable!("proprio"),
        })
        .collect();
    // f32 observations: allow their rounding where both sides hardly vary.
    common::assert_start_means_agree(&format!("dmc/{task}"), "dm_control", &ours, &theirs, 1e-6);
}

macro_rules! reference_checks {
    ($($task:ident: $replay:ident, $starts:ident;)*) => {
        /// The tasks this file checks, in registry order.
        const CHECKED: &[&str] = &[$(concat!("dmc/", stringify!($task))),*];
        $(
            #[test]
            fn $replay() {
                replay_matches_dm_control(stringify!($task), "reset");
            }

            #[test]
            fn $starts() {
                starts_match_dm_control(stringify!($task));
            }
        )*
    };
}

reference_checks! {
    cheetah_run: cheetah_run_replays_as_dm_control_does, cheetah_run_starts_are_distributed_as_dm_control_s;
    walker_walk: walker_walk_replays_as_dm_control_does, walker_walk_starts_are_distributed_as_dm_control_s;
    reacher_hard: reacher_hard_replays_as_dm_control_does, reacher_hard_starts_are_distributed_as_dm_control_s;
    cup_catch: cup_catch_replays_as_dm_control_does, cup_catch_starts_are_distributed_as_dm_control_s;
    finger_turn_hard: finger_turn_hard_replays_as_dm_control_does, finger_turn_hard_starts_are_distributed_as_dm_control_s;
    hopper_hop: hopper_hop_replays_as_dm_control_does, hopper_hop_starts_are_distributed_as_dm_control_s;
    quadruped_run: quadruped_run_replays_as_dm_control_does, quadruped_run_starts_are_distributed_as_dm_control_s;
    humanoid_walk: humanoid_walk_replays_as_dm_control_does, humanoid_walk_starts_are_distributed_as_dm_control_s;
    point_mass_maze: point_mass_maze_replays_as_the_reference_script_does, point_mass_maze_starts_are_distributed_as_the_reference_script_s;
}

#[test]
fn reacher_hard_replays_a_start_on_the_target_with_dm_control_s_rewards() {
    replay_matches_dm_control("reacher_hard", "goal");
}

#[test]
fn point_mass_maze_replays_a_start_on_the_goal_with_the_reference_rewards() {
    replay_matches_dm_control("point_mass_maze", "goal");
}

#[test]
fn every_registered_dmc_task_has_a_reference_check() {
    assert_eq!(actor::env::dmc::IDS, CHECKED);
}
