//! `learner analyze` through the real processes (paper App. B.2): the final policies of an Active
//! and a Passive learner on `dmc/point_mass_maze` (tiny preset), one episode each from the same
//! start, scored per step.
use std::process::Command;
use std::time::Duration;

use tests::{bin, last_json, Experiment, Proc};

const LEARN: &[&str] = &["--set", "learner.eval_every_env_steps=100000", "--set", "learner.eval_episodes=1", "--set", "learner.eval_slots=1"];

fn run(exp: &Experiment, name: &str, args: &[&str]) -> std::process::Output {
    Proc::spawn(name, Command::new(bin("learner")).args(args).args(exp.args(tests::FAST_LEARNER)).args(LEARN)).finish(Duration::from_secs(600))
}

fn ok(name: &str, out: &std::process::Output) -> serde_json::Value {
    assert!(out.status.success(), "{name} failed: {}", String::from_utf8_lossy(&out.stderr));
    last_json(name, out)
}

#[test]
fn final_policies_play_from_the_same_start_and_every_step_is_scored() {
    let exp = Experiment::new("analyze").with_sets(&["actor.env=\"dmc/point_mass_maze\""]);
    let server = exp.server();
    let a0 =
        Proc::spawn("actor a0", Command::new(bin("actor")).args(["serve", "--id", "a0", "--dataset", "active"]).args(exp.args(&["--set", "actor.slots=5"])));
    ok("active", &run(&exp, "active", &["run", "--regime", "active", "--id", "active", "--max-env-steps", "300"]));
    ok("passive", &run(&exp, "passive", &["run", "--regime", "passive", "--id", "passive", "--max-updates", "5"]));

    let out = exp.run_dir.join("seed7.jsonl");
    let out_s = out.display().to_string();
    let v = ok("analyze", &run(&exp, "analyze", &["analyze", "--learners", "active,passive", "--seed", "7", "--out", &out_s]));
    let learners = v["learners"].as_array().unwrap();
    assert_eq!(learners.len(), 2, "{v}");
    assert_eq!(learners[0]["start_obs_hash"], learners[1]["start_obs_hash"], "the same start for both: {v}");
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(&out).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    for l in learners {
        let id = l["learner"].as_str().unwrap();
        let mine: Vec<_> = rows.iter().filter(|r| r["learner"] == id).collect();
        // The first (reset) step and one per action.
        assert_eq!(mine.len() as u64, l["length"].as_u64().unwrap() + 1, "{id}: {l}");
        assert!(mine[0]["is_first"] == true && mine.iter().skip(1).all(|r| r["is_first"] == false), "{id}");
        for (t, r) in mine.iter().enumerate() {
            assert_eq!(r["t"].as_u64(), Some(t as u64));
            for key in ["reward", "wm", "wm/vector", "wm/rew", "wm/con", "wm/dyn", "wm/rep", "policy_input"] {
                assert!(r[key].as_f64().is_some_and(f64::is_finite), "{id} step {t} without {key}: {r}");
            }
            assert_eq!(r["position"].as_array().map(Vec::len), Some(2), "{r}");
        }
        let ret: f64 = mine.iter().map(|r| r["reward"].as_f64().unwrap()).sum();
        assert!((ret - l["return"].as_f64().unwrap()).abs() < 1e-3, "{id}: the rewards add up to the return: {ret} vs {l}");
        let mean = mine.iter().map(|r| r["wm"].as_f64().unwrap()).sum::<f64>() / mine.len() as f64;
        assert!((mean - l["wm_mean"].as_f64().unwrap()).abs() < 1e-9, "{l}");
    }
    let first = |id: &str| rows.iter().find(|r| r["learner"] == id).unwrap()["position"].clone();
    assert_eq!(first("active"), first("passive"), "the same start position");

    // Another seed, another start.
    let v8 = ok(
        "analyze",
        &run(&exp, "analyze", &["analyze", "--learners", "active", "--seed", "8", "--out", &exp.run_dir.join("seed8.jsonl").display().to_string()]),
    );
    assert_ne!(v8["learners"][0]["start_obs_hash"], learners[0]["start_obs_hash"], "{v8}");

    // From a state file (`actor replay`'s S.json): every learner starts exactly there, whatever
    // the seed; the position the first step shows is the file's qpos (as f32).
    let state = exp.run_dir.join("start.json");
    std::fs::write(&state, r#"{"qpos": [0.21, -0.17], "qvel": [0.5, 0.0], "act": [], "qacc_warmstart": [0.0, 0.0], "time": 0.0, "task": {}}"#).unwrap();
    let state_s = state.display().to_string();
    let from = exp.run_dir.join("from-state.jsonl");
    let vs = ok(
        "analyze",
        &run(&exp, "analyze", &["analyze", "--learners", "active,passive", "--seed", "7", "--start", &state_s, "--out", &from.display().to_string()]),
    );
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(&from).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    for id in ["active", "passive"] {
        let first = rows.iter().find(|r| r["learner"] == id).unwrap();
        assert_eq!(first["t"], 0);
        let pos: Vec<f32> = first["position"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
        assert_eq!(pos, [0.21f32, -0.17f32], "{id} starts at the file's qpos: {first}");
    }
    assert_eq!(vs["learners"][0]["start_obs_hash"], vs["learners"][1]["start_obs_hash"], "{vs}");
    assert_ne!(vs["learners"][0]["start_obs_hash"], learners[0]["start_obs_hash"], "not the seed's start: {vs}");
    // A state that does not fit the env (3 qpos values) is named, by the actor and in the error.
    std::fs::write(&state, r#"{"qpos": [0.1, 0.1, 0.1], "qvel": [0.0, 0.0], "act": [], "qacc_warmstart": [0.0, 0.0], "time": 0.0}"#).unwrap();
    let bad = run(&exp, "analyze", &["analyze", "--learners", "active", "--start", &state_s]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("start.json") && err.contains("dmc/point_mass_maze"), "{err}");

    // A learner that does not exist is named, and nothing is leased for the others.
    let bad = run(&exp, "analyze", &["analyze", "--learners", "active,nosuch"]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("nosuch"), "{err}");

    a0.interrupt();
    let log = a0.finish(Duration::from_secs(30));
    let log = String::from_utf8_lossy(&log.stderr);
    assert!(log.contains("start state does not fit") && log.contains("qpos has 3 values"), "the actor says why: {log}");
    server.interrupt();
    server.finish(Duration::from_secs(30));
}
