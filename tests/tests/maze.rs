//! `toy/maze` end to end through the real processes (buffer-server, `actor serve`, `learner run`,
//! preset `tiny`, a short budget), and the paper's initialisation control on it: a Tandem with
//! `--init same` and the Active's seed, replaying the Active's recording on as many libtorch
//! threads, ends on the Active's final weights bit for bit; `--init mix:0.5` (its own seed) does not.
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use tests::{bin, last_json, Experiment, Proc};

const LEARN: &[&str] = &["--set", "learner.eval_every_env_steps=250", "--set", "learner.eval_episodes=2", "--set", "learner.eval_slots=2"];

fn learner(exp: &Experiment, id: &str, regime: &str, extra: &[&str]) -> Proc {
    Proc::spawn(
        &format!("learner {id}"),
        Command::new(bin("learner"))
            .args(["run", "--regime", regime, "--id", id])
            .args(exp.args(tests::FAST_LEARNER))
            .args(LEARN)
            .args(extra)
            // One thread each: an exact replay needs the Active's count (run.json records it).
            .env("OMP_NUM_THREADS", "1"),
    )
}

fn finish(p: Proc) -> serde_json::Value {
    let name = p.name.clone();
    let out = p.finish(Duration::from_secs(900));
    assert!(out.status.success(), "{name} failed: {}", String::from_utf8_lossy(&out.stderr));
    last_json(&name, &out)
}

/// Every tensor of a checkpoint's `weights.safetensors` (8-byte header length, JSON header, data).
fn tensors(checkpoint: &Path) -> BTreeMap<String, Vec<u8>> {
    let bytes = std::fs::read(checkpoint.join("weights.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    header
        .as_object()
        .unwrap()
        .iter()
        .filter(|(k, _)| *k != "__metadata__")
        .map(|(k, v)| {
            let (a, b) = (v["data_offsets"][0].as_u64().unwrap() as usize, v["data_offsets"][1].as_u64().unwrap() as usize);
            (k.clone(), data[a..b].to_vec())
        })
        .collect()
}

#[test]
fn the_maze_runs_end_to_end_and_a_tandem_of_the_actives_seed_and_weights_ends_on_its_weights_bit_for_bit() {
    let exp = Experiment::new("maze").with_sets(&["actor.env=\"toy/maze\""]);
    let _server = exp.server();
    let a0 = Proc::spawn(
        "actor serve a0",
        Command::new(bin("actor")).args(["serve", "--id", "a0", "--dataset", "active"]).args(exp.args(&["--set", "actor.slots=6"])),
    );
    let active = finish(learner(&exp, "active", "active", &["--max-env-steps", "600"]));
    assert_eq!((active["env"].as_str(), active["finished"].as_bool()), (Some("toy/maze"), Some(true)), "{active}");
    let updates = active["updates"].as_u64().unwrap();
    assert!(updates > 100, "{active}");
    // The open chunk is written a moment (the server's FLUSH_AFTER) after the train leases end,
    // which on busy cores can be after the learner has exited: read the disk until it is there.
    let trained = active["env_steps"].as_u64().unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    let mut stored = exp.stored("active");
    while stored["steps"].as_u64().unwrap_or(0) < trained && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
        stored = exp.stored("active");
    }
    assert_eq!((stored["env"].as_str(), stored["gaps"].as_u64(), stored["duplicates"].as_u64()), (Some("toy/maze"), Some(0), Some(0)), "{stored}");
    assert!(stored["steps"].as_u64().unwrap() >= trained, "every step it trained on is stored: {stored} {active}");
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(exp.run_dir.join("active/run.json")).unwrap()).unwrap();
    assert_eq!(run["threads"], 1, "run.json records the thread count: {run}");
    let evals: Vec<serde_json::Value> = std::fs::read_to_string(exp.run_dir.join("active/metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["kind"] == "eval")
        .collect();
    assert!(evals.len() >= 2 && evals.iter().all(|e| e["length_mean"].as_f64().unwrap() <= 50.0), "evaluations of ≤ 50-step episodes: {evals:?}");

    // The control: the Active's update-0 weights, its seed, its batches, its thread count.
    let same = finish(learner(&exp, "tsame", "tandem", &["--init", "same", "--seed", &active["seed"].to_string()]));
    assert_eq!((same["updates"].as_u64(), same["running_hash"].as_str()), (Some(updates), active["running_hash"].as_str()), "{same}");
    let (theirs, ours) = (tensors(&exp.run_dir.join("active/checkpoint")), tensors(&exp.run_dir.join("tsame/checkpoint")));
    assert!(theirs.len() >= 10, "{:?}", theirs.keys());
    let differ: Vec<&String> = theirs.keys().filter(|k| theirs.get(*k) != ours.get(*k)).collect();
    assert!(differ.is_empty(), "the Tandem of the Active's seed and weights ends on its weights bit for bit; differing: {differ:?}");

    // Half its own weights (its own seed): the same batches, another end.
    let mixed = finish(learner(&exp, "tmix", "tandem", &["--init", "mix:0.5"]));
    assert_eq!(mixed["updates"].as_u64(), Some(updates), "{mixed}");
    assert_ne!(tensors(&exp.run_dir.join("tmix/checkpoint")), theirs, "mix:0.5 starts elsewhere and ends elsewhere");
    drop(a0);
}
