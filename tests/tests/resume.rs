//! Resumes that tell the truth (reliability round three, D1, D2, D18), through the real
//! processes on `toy/corridor` with the `tiny` agent:
//!
//! - a learner told to stop after its buffer-server died still writes its checkpoint, and the
//!   summary of such a stop is no budget for an offline learner (it says `finished: false`), and a
//!   checkpoint deleted after it is refused, not taken for a fresh start (D6);
//! - a Tandem whose checkpoint replays an Active history that is gone (the Active was killed
//!   before its first checkpoint and started over) starts over, says why, and ends on the new
//!   Active's hash;
//! - the open chunk of a dataset is written once the online learner's train lease ends, so what
//!   it trained on is on disk while its actor still serves, and a Passive reaches its budget.
use std::process::Command;
use std::time::{Duration, Instant};

use tests::{bin, last_json, Experiment, Proc};

/// Evaluations rare and small, so the tests spend their time training.
const LEARN: &[&str] =
    &["--set", "learner.eval_every_env_steps=400", "--set", "learner.eval_episodes=2", "--set", "learner.eval_slots=2", "--set", "learner.log_every_updates=5"];

static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn actor(exp: &Experiment, id: &str, dataset: &str) -> Proc {
    Proc::spawn(
        &format!("actor serve {id}"),
        Command::new(bin("actor")).args(["serve", "--id", id, "--dataset", dataset]).args(exp.args(&["--set", "actor.slots=6"])),
    )
}

fn learner(exp: &Experiment, id: &str, regime: &str, extra: &[&str]) -> Proc {
    Proc::spawn(
        &format!("learner {id}"),
        Command::new(bin("learner")).args(["run", "--regime", regime, "--id", id]).args(exp.args(tests::FAST_LEARNER)).args(LEARN).args(extra),
    )
}

fn finish(p: Proc, timeout: Duration) -> (serde_json::Value, String) {
    let name = p.name.clone();
    let out = p.finish(timeout);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{name} failed: {stderr}");
    (last_json(&name, &out), stderr)
}

fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

fn updates(exp: &Experiment, id: &str) -> u64 {
    let text = std::fs::read_to_string(exp.run_dir.join(id).join("metrics.jsonl")).unwrap_or_default();
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["kind"] == "train")
        .filter_map(|m| m["updates"].as_u64())
        .max()
        .unwrap_or(0)
}

fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + limit;
    while !done() {
        assert!(Instant::now() < deadline, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn signal(p: &Proc, sig: &str) {
    let _ = Command::new("kill").args([sig, &p.pid().to_string()]).status();
}

#[test]
fn a_learner_told_to_stop_after_its_server_died_writes_its_checkpoint_and_its_summary_is_no_budget() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("stopckpt");
    let server = exp.server();
    let a0 = actor(&exp, "a0", "active");
    // No checkpoint before the stop.
    let active = learner(&exp, "active", "active", &["--max-env-steps", "20000", "--set", "learner.checkpoint_every_updates=100000"]);
    wait_for("the Active trains", Duration::from_secs(300), || updates(&exp, "active") >= 20);
    // A whole process group told to stop: the server is gone first.
    signal(&server, "-KILL");
    let _ = server.finish(Duration::from_secs(10));
    signal(&active, "-TERM");
    let (summary, stderr) = finish(active, Duration::from_secs(60));
    assert!(exp.run_dir.join("active/checkpoint/meta.json").exists(), "the checkpoint is written whatever the peers do: {stderr}");
    assert_eq!(summary["finished"], false, "a stop by a signal is not an end: {summary}");
    assert_eq!(json(&exp.run_dir.join("active/summary.json"))["finished"], false);
    drop(a0);

    // That summary is no budget: a Passive without --max-updates refuses, naming the stop.
    let _server = exp.server();
    let out = learner(&exp, "passive", "passive", &[]).finish(Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the Passive must not take an interrupted Active's updates as its budget: {}", String::from_utf8_lossy(&out.stdout));
    assert!(err.contains("before its end") && err.contains("--max-updates"), "{err}");

    // D6: a deleted checkpoint/ beside the summary of that stop is refused, and nothing of the
    // recorded history is set aside.
    std::fs::remove_dir_all(exp.run_dir.join("active/checkpoint")).unwrap();
    let recordings = |exp: &Experiment| -> Vec<String> {
        let mut names: Vec<String> =
            std::fs::read_dir(exp.run_dir.join("recordings")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        names
    };
    let (before, hashes) = (recordings(&exp), std::fs::metadata(exp.run_dir.join("active/batch_hashes.bin")).unwrap().len());
    let _a1 = actor(&exp, "a1", "active");
    let out = learner(&exp, "active", "active", &["--max-env-steps", "20000"]).finish(Duration::from_secs(120));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "an Active whose checkpoint was deleted must not start over silently, and says a restart cannot help");
    assert!(err.contains("checkpoint") && err.contains("summary.json") && err.contains("aside"), "it says what is missing and how to start over: {err}");
    assert_eq!(recordings(&exp), before, "no recording set aside");
    assert_eq!(std::fs::metadata(exp.run_dir.join("active/batch_hashes.bin")).unwrap().len(), hashes, "the hash log is kept");
}

#[test]
fn a_tandem_whose_active_history_is_gone_starts_over_and_replays_the_new_one() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("history");
    let _server = exp.server();
    let a0 = actor(&exp, "a0", "active");
    let active = learner(&exp, "active", "active", &["--max-env-steps", "20000", "--set", "learner.checkpoint_every_updates=100000"]);
    let tandem = learner(&exp, "tandem", "tandem", &["--set", "learner.checkpoint_every_updates=10"]);
    wait_for("the Tandem's first checkpoint", Duration::from_secs(300), || updates(&exp, "tandem") >= 30);
    // The Active dies before its first checkpoint; the Tandem is stopped and keeps its own.
    signal(&active, "-KILL");
    let _ = active.finish(Duration::from_secs(10));
    tandem.interrupt();
    let (stopped, _) = finish(tandem, Duration::from_secs(60));
    assert!(stopped["updates"].as_u64().unwrap() >= 30, "{stopped}");
    let old = json(&exp.run_dir.join("active/run.json"))["history"].as_u64().unwrap();
    assert_ne!(old, 0, "an Active's run.json names its history");

    // The rerun: the Active starts over (a new history), the Tandem finds its checkpoint stale.
    let active = learner(&exp, "active", "active", &["--max-env-steps", "700"]);
    wait_for("the new Active's run.json", Duration::from_secs(120), || {
        std::fs::read(exp.run_dir.join("active/run.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .and_then(|v| v["history"].as_u64())
            .is_some_and(|h| h != old)
    });
    let tandem = learner(&exp, "tandem", "tandem", &[]);
    let (a, _) = finish(active, Duration::from_secs(600));
    let (t, stderr) = finish(tandem, Duration::from_secs(600));
    assert!(stderr.contains("starts over") && stderr.contains(&format!("{old:016x}")), "one line says why: {stderr}");
    assert_eq!((t["updates"].as_u64(), t["running_hash"].as_str()), (a["updates"].as_u64(), a["running_hash"].as_str()), "{t} vs {a}");
    assert_eq!(t["resumed"], false, "{t}");
    let aside = exp.run_dir.join(format!("tandem/checkpoint.stale-{old:016x}"));
    assert!(aside.join("meta.json").exists(), "the stale checkpoint is kept aside, not deleted");
    drop(a0);
}

#[test]
fn the_open_chunk_is_written_when_the_online_learner_ends_and_a_passive_reaches_its_budget() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // Chunks larger than the whole run: on disk only if the end of the train lease writes them.
    let exp = Experiment::new("flushend").with_sets(&["buffer.chunk_steps=256"]);
    let _server = exp.server();
    let a0 = actor(&exp, "a0", "active");
    let (a, _) = finish(learner(&exp, "active", "active", &["--max-env-steps", "700"]), Duration::from_secs(600));
    let env_steps = a["env_steps"].as_u64().unwrap();
    let mut stored = 0;
    wait_for("the Active's steps on disk while its actor serves", Duration::from_secs(10), || {
        stored = exp.stored("active")["steps"].as_u64().unwrap_or(0);
        stored >= env_steps
    });
    let (p, _) = finish(learner(&exp, "passive", "passive", &[]), Duration::from_secs(600));
    assert_eq!(p["updates"], a["updates"], "{p} vs {a}");
    assert_eq!(p["finished"], true, "{p}");
    let a0 = {
        a0.interrupt();
        finish(a0, Duration::from_secs(30)).0
    };
    assert_eq!(a0["train_steps"].as_u64(), Some(stored), "{a0}");
}
