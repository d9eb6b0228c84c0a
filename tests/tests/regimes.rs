//! The offline regimes through the real processes (buffer-server, `actor serve`, `learner run`),
//! `tiny` preset on `toy/corridor`: an Active run, then Tandem (later, and killed and resumed),
//! Passive, and Passive with interaction (`ood:0`, `ood:inf`, `fixed:N`, `offline:0`,
//! `offline:inf`) on its data; a Tandem
//! and a Tandem_sameWM live beside a running Active; and the bad inputs each regime must refuse
//! by name.
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use tests::{bin, last_json, Experiment, Proc};

/// [`tests::FAST_LEARNER`] and this file's evaluations, checkpoints and collections.
const LEARN: &[&str] = &[
    "--set",
    "learner.eval_every_env_steps=300",
    "--set",
    "learner.eval_episodes=4",
    "--set",
    "learner.eval_slots=2",
    "--set",
    "learner.log_every_updates=10",
    "--set",
    "learner.checkpoint_every_updates=50",
    "--set",
    "learner.collect_steps=200",
];
/// Every key an evaluation line carries (docs/ARCHITECTURE.md, "metrics.jsonl").
const EVAL_KEYS: &[&str] = &[
    "env_steps",
    "updates",
    "episodes",
    "return_mean",
    "return_std",
    "length_mean",
    "eval_seconds",
    "metric_episodes",
    "window_steps",
    "eval_wm",
    "eval_wm/vector",
    "eval_wm/rew",
    "eval_wm/con",
    "eval_wm/dyn",
    "eval_wm/rep",
    "train_wm",
    "train_wm/vector",
    "train_wm/rew",
    "train_wm/con",
    "train_wm/dyn",
    "train_wm/rep",
    "eval_policy_input",
    "train_policy_input",
    "ood_ratio",
    "value",
    "mc_return",
    "value_error",
    "self_generated_steps",
    "self_generated_actions",
    "self_generated_pct",
    "collections",
    "imag_ratio",
    "imag_ratio_full",
    "imag_ratio_replay",
    "imag_seconds",
];

static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn actor(exp: &Experiment, id: &str, dataset: &str, slots: u32) -> Proc {
    let slots = format!("actor.slots={slots}");
    Proc::spawn(&format!("actor serve {id}"), Command::new(bin("actor")).args(["serve", "--id", id, "--dataset", dataset]).args(exp.args(&["--set", &slots])))
}

fn learner(exp: &Experiment, id: &str, regime: &str, extra: &[&str]) -> Proc {
    Proc::spawn(
        &format!("learner {id}"),
        Command::new(bin("learner")).args(["run", "--regime", regime, "--id", id]).args(exp.args(tests::FAST_LEARNER)).args(LEARN).args(extra),
    )
}

fn finish(p: Proc, timeout: Duration) -> serde_json::Value {
    let name = p.name.clone();
    let out = p.finish(timeout);
    assert!(out.status.success(), "{name} failed: {}", String::from_utf8_lossy(&out.stderr));
    last_json(&name, &out)
}

/// A learner that must refuse to start: its error text.
fn refused(exp: &Experiment, id: &str, regime: &str, extra: &[&str]) -> String {
    let out = learner(exp, id, regime, extra).finish(Duration::from_secs(60));
    assert!(!out.status.success(), "learner {id} {extra:?} should have failed: {}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn metrics(exp: &Experiment, id: &str) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(exp.run_dir.join(id).join("metrics.jsonl")).unwrap_or_default();
    text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

fn evals(exp: &Experiment, id: &str) -> Vec<serde_json::Value> {
    metrics(exp, id).into_iter().filter(|m| m["kind"] == "eval").collect()
}

fn stop(p: Proc) -> serde_json::Value {
    p.interrupt();
    finish(p, Duration::from_secs(30))
}

fn dataset_steps(exp: &Experiment, name: &str) -> Option<u64> {
    let meta = std::fs::read_to_string(exp.run_dir.join("datasets").join(name).join("meta.json")).ok()?;
    serde_json::from_str::<serde_json::Value>(&meta).unwrap()["steps"].as_u64()
}

fn datasets(exp: &Experiment) -> Vec<String> {
    let mut names: Vec<String> =
        std::fs::read_dir(exp.run_dir.join("datasets")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    names
}

fn assert_eval_lines(exp: &Experiment, id: &str) -> Vec<serde_json::Value> {
    tests::check_metrics_schema(&exp.run_dir.join(id).join("metrics.jsonl"));
    let lines = evals(exp, id);
    assert!(lines.len() >= 2, "{id}: evaluations every 300 env steps: {lines:?}");
    for line in &lines {
        for key in EVAL_KEYS {
            assert!(line.get(*key).is_some(), "{id}: eval line without {key}: {line}");
        }
        for key in ["ood_ratio", "imag_ratio"] {
            let ratio = line[key].as_f64().unwrap_or_else(|| panic!("{id}: no {key}: {line}"));
            assert!(ratio.is_finite() && ratio > 0.0, "{id}: {key}: {line}");
        }
        assert_eq!(line["episodes"], 4, "{line}");
    }
    // A resumed learner's curve goes on from its checkpoint once: what a killed run wrote after
    // it is set aside.
    assert!(lines.windows(2).all(|w| w[0]["env_steps"].as_u64() < w[1]["env_steps"].as_u64()), "{id}: one evaluation per point: {lines:?}");
    lines
}

#[test]
fn offline_regimes_train_on_the_active_runs_data_and_hold_no_train_lease() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("regimes");
    let server = exp.server();
    let a0 = actor(&exp, "a0", "active", 6);
    // The Active killed (-9) mid-run and resumed: its recording is cut back to its checkpoint (the
    // batches of the updates it lost set aside), so the Tandem below still replays every batch.
    kill_after(&exp, learner(&exp, "active", "active", &["--max-env-steps", "1000"]), 130);
    let active = finish(learner(&exp, "active", "active", &["--max-env-steps", "1000"]), Duration::from_secs(600));
    assert_eq!(active["resumed"], true, "{active}");
    let set_aside = std::fs::read_dir(exp.run_dir.join("recordings"))
        .unwrap()
        .filter(|e| {
            let name = e.as_ref().unwrap().file_name().to_string_lossy().into_owned();
            name.starts_with("active-") && name.contains(".rec.from-")
        })
        .count();
    assert_eq!(set_aside, 1, "the lost updates' batches are kept aside: {:?}", std::fs::read_dir(exp.run_dir.join("recordings")).unwrap().collect::<Vec<_>>());
    let a0 = stop(a0);
    let (updates, env_steps) = (active["updates"].as_u64().unwrap(), active["env_steps"].as_u64().unwrap());
    let stored = dataset_steps(&exp, "active").unwrap();
    assert_eq!(a0["train_steps"].as_u64().unwrap(), stored, "{a0}");
    assert_eval_lines(&exp, "active");
    assert!(exp.run_dir.join("active/init/meta.json").exists(), "the Active keeps its update-0 weights");
    assert_eq!(std::fs::metadata(exp.run_dir.join("active/batch_hashes.bin")).unwrap().len(), 8 * updates);

    // From here on an actor that serves only evaluations: its train steps must stay 0.
    let ev = actor(&exp, "ev", "evalonly", 2);

    // Tandem, later: every batch of the recording, each running hash checked against the
    // Active's at the same index; killed (-9) mid-run, it resumes at its checkpoint's index.
    kill_after(&exp, learner(&exp, "tandem", "tandem", &[]), 120);
    let t = finish(learner(&exp, "tandem", "tandem", &[]), Duration::from_secs(600));
    assert_eq!(t["resumed"], true, "{t}");
    assert_eq!(
        (t["updates"].as_u64(), t["running_hash"].as_str()),
        (Some(updates), active["running_hash"].as_str()),
        "Tandem replays the Active's batches: {t} vs {active}"
    );
    let tandem_evals = assert_eval_lines(&exp, "tandem");
    let last = tandem_evals.last().unwrap();
    // The Active may stop up to 40 updates (80 env steps) behind its ratio; the virtual clock
    // counts the updates made, 256 + 2·updates.
    assert_eq!(last["env_steps"].as_u64().unwrap(), 256 + 2 * updates, "{last}");
    assert!(last["env_steps"].as_u64().unwrap().abs_diff(env_steps) <= 84, "the virtual clock ends where the Active's did: {last} vs {active}");

    // Passive: as many updates as the Active, sampled from its finished dataset.
    let p = finish(learner(&exp, "passive", "passive", &["--view", "second_half"]), Duration::from_secs(600));
    assert_eq!(p["updates"].as_u64(), Some(updates), "{p}");
    assert_eq!((p["collections"].as_u64(), p["self_generated_steps"].as_u64()), (Some(0), Some(0)), "{p}");
    assert_eval_lines(&exp, "passive");
    for id in ["tandem", "passive"] {
        assert_eq!(dataset_steps(&exp, id), None, "offline learners store nothing: {:?}", datasets(&exp));
    }
    assert_eq!(dataset_steps(&exp, "evalonly"), Some(0), "eval steps are never stored");
    assert_eq!(dataset_steps(&exp, "active"), Some(stored), "eval steps are never stored");

    // Passive_sameWM (frozen): the Active's final world model, bit for bit, after all its updates
    // (and after a kill -9 and a resume).
    kill_after(&exp, learner(&exp, "psame", "passive_same_wm", &[]), 120);
    let same = finish(learner(&exp, "psame", "passive_same_wm", &[]), Duration::from_secs(600));
    assert_eq!(same["resumed"], true, "{same}");
    assert_eq!(same["updates"].as_u64(), Some(updates), "{same}");
    assert_eval_lines(&exp, "psame");
    let (theirs, ours) = (world_model(&exp.run_dir.join("active/checkpoint")), world_model(&exp.run_dir.join("psame/checkpoint")));
    assert!(theirs.len() >= 10, "{:?}", theirs.keys());
    assert_eq!(theirs, ours, "the frozen world model is the Active's final one");
    let (theirs, ours) = (tensors(&exp.run_dir.join("active/checkpoint"), "pol."), tensors(&exp.run_dir.join("psame/checkpoint"), "pol."));
    assert_ne!(theirs, ours, "the policy is its own");

    // Passive with interaction: ood:0 collects after every evaluation but the last, ood:inf
    // never; each collection is learner.collect_steps = 200 steps, stored in its own dataset.
    // fixed:400 is killed (-9) mid-run and resumed: what it stored counts.
    // offline:0 collects after every check (every 250 env steps, no env interaction), offline:inf
    // never.
    let checks = ["--set", "learner.check_every_env_steps=250"];
    for (id, interact) in [("pood0", "ood:0"), ("poodinf", "ood:inf"), ("pfixed", "fixed:400"), ("poff0", "offline:0"), ("poffinf", "offline:inf")] {
        let own = actor(&exp, &format!("a-{id}"), id, 4);
        let args = [&["--interact", interact][..], &checks[..]].concat();
        if id == "pfixed" {
            kill_after(&exp, learner(&exp, id, "passive", &args), 120);
        }
        let s = finish(learner(&exp, id, "passive", &args), Duration::from_secs(600));
        assert_eq!(s["resumed"], id == "pfixed", "{s}");
        let own = stop(own);
        assert_collections(&exp, id, interact, &s, &own, updates, stored);
    }
    let ev = stop(ev);
    assert_eq!(ev["train_steps"], 0, "offline learners hold no train lease outside collections: {ev}");
    assert!(ev["eval_steps"].as_u64().unwrap() > 0, "{ev}");

    // A Tandem whose Active's hashes say otherwise stops at that batch, naming it.
    let fake = exp.run_dir.join("fake");
    std::fs::create_dir_all(&fake).unwrap();
    for f in ["run.json", "summary.json"] {
        std::fs::copy(exp.run_dir.join("active").join(f), fake.join(f)).unwrap();
    }
    let mut hashes = std::fs::read(exp.run_dir.join("active/batch_hashes.bin")).unwrap();
    hashes[5 * 8] ^= 1;
    std::fs::write(fake.join("batch_hashes.bin"), hashes).unwrap();
    let ev = actor(&exp, "ev2", "evalonly", 2);
    let err = refused(&exp, "tandem2", "tandem", &["--from-run", &fake.display().to_string()]);
    assert!(err.contains("diverged") && err.contains("batch 5"), "{err}");
    bad_inputs(&exp, &exp.run_dir);
    stop(ev);
    server.interrupt();
    server.finish(Duration::from_secs(30));
}

/// What a Passive learner with interaction `interact` (summary `s`, its own actor's summary `own`)
/// collected: 200 env actions per collection, stored in its own dataset and nowhere else, as many
/// updates as the Active, and collections where its trigger says (`ood:0` after every evaluation
/// but the last, `ood:inf` never, `offline:*` see `assert_offline_checks`).
fn assert_collections(exp: &Experiment, id: &str, interact: &str, s: &serde_json::Value, own: &serde_json::Value, updates: u64, stored: u64) {
    let lines = assert_eval_lines(exp, id);
    let collections = s["collections"].as_u64().unwrap();
    // A collection is 200 env actions (50 per slot); the steps it stores add the episode
    // starts: the first of each slot and one after each episode end (a corridor episode
    // takes at least 7 actions: at most 1 + 7 per slot).
    let added = s["self_generated_steps"].as_u64().unwrap();
    // pfixed: a collection the kill cut short counts the steps it stored (and is not taken
    // again after the resume), so one collection may be short.
    let least = 204 * (collections - u64::from(id == "pfixed" && collections > 0));
    assert!((least..=232 * collections).contains(&added), "{id}: {s}");
    // Env actions: learner.collect_steps (200) per collection, the paper's 2K (the cut-short
    // one of pfixed counts the actions the resumed learner saw).
    let actions = s["self_generated_actions"].as_u64().unwrap();
    match id {
        "pfixed" => assert!(actions <= 200 * collections, "{id}: {s}"),
        _ => assert_eq!(actions, 200 * collections, "{id}: {s}"),
    }
    assert_eq!(own["train_steps"].as_u64(), Some(added), "{id}: only collections use train slots: {own}");
    assert_eq!(dataset_steps(exp, id).unwrap_or(0), added, "{id}: collections go into its own dataset");
    assert_eq!(s["updates"].as_u64(), Some(updates), "{id}: {s}");
    match interact {
        "ood:0" => {
            assert_eq!(collections as usize, lines.len() - 1, "{id}: a collection after every evaluation but the final one: {lines:?}");
            assert!(lines[..lines.len() - 1].iter().all(|l| l["collect"] == true && l["decided_by"] == "ood_ratio"), "{lines:?}");
            assert!(lines.last().unwrap().get("decided_by").is_none(), "the last evaluation decides nothing");
            let pct = lines.last().unwrap()["self_generated_pct"].as_f64().unwrap();
            assert!((pct - 100.0 * added as f64 / stored as f64).abs() < 1e-9, "{pct}");
        }
        "ood:inf" => assert_eq!(collections, 0, "{id}: {lines:?}"),
        "offline:0" | "offline:inf" => assert_offline_checks(exp, id, interact == "offline:0", collections, &lines),
        _ => assert!(collections >= 1, "{id}: {s}"),
    }
}

/// An `offline:0` (`always`) or `offline:inf` learner's checks: a check every 250 env steps, each
/// decided by the imagination ratio alone with no lease held (neither an evaluation's nor a
/// collection's) and its cost recorded; a collection per firing check; evaluations decide nothing.
fn assert_offline_checks(exp: &Experiment, id: &str, always: bool, collections: u64, lines: &[serde_json::Value]) {
    let checks: Vec<_> = metrics(exp, id).into_iter().filter(|m| m["kind"] == "check").collect();
    assert!(checks.len() >= 3, "{id}: a check every 250 env steps: {checks:?}");
    for c in &checks {
        assert!(c["imag_ratio"].as_f64().is_some_and(|r| r.is_finite() && r > 0.0), "{c}");
        assert_eq!((c["decided_by"].as_str(), c["held_leases"].as_u64()), (Some("imag_ratio"), Some(0)), "{c}");
        assert!(c["imag_seconds"].as_f64().is_some_and(|t| t > 0.0), "the check's cost: {c}");
    }
    let fired = checks.iter().filter(|c| c["collect"] == true).count() as u64;
    assert_eq!(fired, if always { checks.len() as u64 } else { 0 }, "{id}: {checks:?}");
    assert_eq!(collections, fired, "{id}: one collection per firing check");
    assert!(lines.iter().all(|l| l.get("decided_by").is_none()), "{id}: evaluations decide nothing: {lines:?}");
}

/// Kills learner `p` (-9) once its metrics show `updates` updates (its checkpoint is at a
/// multiple of 50 before that).
fn kill_after(exp: &Experiment, p: Proc, updates: u64) {
    let id = p.name.trim_start_matches("learner ").to_owned();
    let deadline = Instant::now() + Duration::from_secs(300);
    while !metrics(exp, &id).iter().any(|m| m["kind"] == "train" && m["updates"].as_u64().unwrap() >= updates) {
        assert!(Instant::now() < deadline, "learner {id} made no {updates} updates in 300 s");
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = Command::new("kill").args(["-KILL", &p.pid().to_string()]).status();
    let _ = p.finish(Duration::from_secs(10));
}

/// The bytes of every tensor whose name starts with `prefix` in a checkpoint's
/// `weights.safetensors` (8-byte header length, JSON header, data).
fn tensors(checkpoint: &Path, prefix: &str) -> std::collections::BTreeMap<String, Vec<u8>> {
    let bytes = std::fs::read(checkpoint.join("weights.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    header
        .as_object()
        .unwrap()
        .iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(k, v)| {
            let (a, b) = (v["data_offsets"][0].as_u64().unwrap() as usize, v["data_offsets"][1].as_u64().unwrap() as usize);
            (k.clone(), data[a..b].to_vec())
        })
        .collect()
}

fn world_model(checkpoint: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    ["enc.", "rssm.", "dec.", "rew.", "con."].iter().flat_map(|p| tensors(checkpoint, p)).collect()
}

/// Each a clear error naming the thing, nothing written.
fn bad_inputs(exp: &Experiment, run_dir: &Path) {
    let nowhere = run_dir.join("no-such-learner").display().to_string();
    let err = refused(exp, "bad1", "passive", &["--from-run", &nowhere]);
    assert!(err.contains("no-such-learner") && err.contains("does not exist"), "{err}");
    let err = refused(exp, "bad2", "passive", &["--dataset", "nope"]);
    assert!(err.contains("\"nope\"") && err.contains("active"), "the error lists the datasets: {err}");
    let err = refused(exp, "bad3", "passive", &["--init", "same", "--from-run", &run_dir.join("fake").display().to_string()]);
    assert!(err.contains("init") && err.contains("update-0"), "{err}");
    let err = refused(exp, "bad4", "tandem", &["--max-updates", "100000"]);
    assert!(err.contains("100000") && err.contains("holds"), "{err}");
    let err = refused(exp, "bad5", "passive", &["--view", "best_half"]);
    assert!(err.contains("best_half") && err.contains("second_half"), "{err}");
    let err = refused(exp, "bad6", "pasive", &[]);
    assert!(err.contains("pasive") && err.contains("passive"), "{err}");
    for id in ["bad1", "bad2", "bad3", "bad4", "bad5", "bad6"] {
        assert!(!run_dir.join(id).exists(), "{id} made a learner folder");
    }
}

#[test]
fn tandem_and_tandem_same_wm_beside_a_running_active_replay_every_batch_as_it_is_recorded() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("livetandem");
    let server = exp.server();
    // Train slots of the Active (4) and the evaluations of all three learners (2 each).
    let a0 = actor(&exp, "a0", "active", 10);
    let active = learner(&exp, "active", "active", &["--max-env-steps", "500", "--set", "learner.world_model_readers=1"]);
    let tandem = learner(&exp, "tandem", "tandem", &[]);
    // Tandem_sameWM killed (-9) mid-run: the Active waits for it, and the restarted twin resumes
    // at its checkpoint from the world models the Active kept.
    kill_after(&exp, learner(&exp, "tsame", "tandem_same_wm", &[]), 40);
    let same = learner(&exp, "tsame", "tandem_same_wm", &[]);
    let active = finish(active, Duration::from_secs(600));
    let tandem = finish(tandem, Duration::from_secs(600));
    let same = finish(same, Duration::from_secs(600));
    assert_eq!(same["resumed"], true, "{same}");
    for twin in [&tandem, &same] {
        assert_eq!(
            (twin["updates"].as_u64(), twin["running_hash"].as_str()),
            (active["updates"].as_u64(), active["running_hash"].as_str()),
            "{twin} vs {active}"
        );
    }
    assert_eval_lines(&exp, "tandem");
    assert_eval_lines(&exp, "tsame");
    // Tandem_sameWM holds the Active's world model of the same update, bit for bit: at the end
    // the Active's final one; its policy is its own.
    let (theirs, ours) = (world_model(&exp.run_dir.join("active/checkpoint")), world_model(&exp.run_dir.join("tsame/checkpoint")));
    assert!(theirs.len() >= 10, "{:?}", theirs.keys());
    assert_eq!(theirs, ours, "tandem_same_wm ends with the Active's final world model");
    assert_ne!(tensors(&exp.run_dir.join("active/checkpoint"), "pol."), tensors(&exp.run_dir.join("tsame/checkpoint"), "pol."), "the policy is its own");
    let train: Vec<_> = metrics(&exp, "active").into_iter().filter(|m| m["kind"] == "train").collect();
    assert!(
        !train.is_empty() && train.iter().all(|m| m["time/wm_publish"].as_f64().is_some_and(|t| t >= 0.0)),
        "the Active times its world-model publishing: {train:?}"
    );
    let err = refused(&exp, "tsame2", "tandem_same_wm", &[]);
    assert!(err.contains("has finished") && err.contains("live"), "{err}");
    stop(a0);
    server.interrupt();
    server.finish(Duration::from_secs(30));
}

/// Issue 12 item 8: an Active killed (-9) before its first checkpoint starts again from update 0
/// on its folder: its first curve and its recording are set aside (kept), one curve follows, and
/// a Tandem replays every batch of the run that finished.
#[test]
fn an_active_killed_before_its_first_checkpoint_starts_again_clean_on_its_folder() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("nockpt");
    let server = exp.server();
    let a0 = actor(&exp, "a0", "active", 6);
    let run = ["--max-env-steps", "400", "--set", "learner.checkpoint_every_updates=1000"];
    kill_after(&exp, learner(&exp, "active", "active", &run), 20);
    assert!(!exp.run_dir.join("active/checkpoint").exists());
    let active = finish(learner(&exp, "active", "active", &run), Duration::from_secs(600));
    assert_eq!(active["resumed"], false, "{active}");
    let train: Vec<u64> = metrics(&exp, "active").iter().filter(|m| m["kind"] == "train").map(|m| m["updates"].as_u64().unwrap()).collect();
    assert!(!train.is_empty() && train.windows(2).all(|w| w[0] < w[1]), "one curve: {train:?}");
    assert!(exp.run_dir.join("active/metrics.jsonl.after-0").exists(), "the first curve is kept aside");
    let recordings: Vec<String> = std::fs::read_dir(exp.run_dir.join("recordings"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("active-") && n.ends_with(".rec"))
        .collect();
    assert_eq!(recordings.len(), 2, "the first history's recording is kept beside the new one's: {recordings:?}");
    let updates = active["updates"].as_u64().unwrap();
    assert_eq!(std::fs::metadata(exp.run_dir.join("active/batch_hashes.bin")).unwrap().len(), 8 * updates);
    let ev = actor(&exp, "ev", "evalonly", 2);
    let t = finish(learner(&exp, "tandem", "tandem", &[]), Duration::from_secs(600));
    assert_eq!((t["updates"].as_u64(), t["running_hash"].as_str()), (Some(updates), active["running_hash"].as_str()), "{t} vs {active}");
    stop(ev);
    stop(a0);
    server.interrupt();
    server.finish(Duration::from_secs(30));
}
