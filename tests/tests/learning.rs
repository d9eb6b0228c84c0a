//! The Active DreamerV3 learner through the real processes: a buffer-server, an `actor serve` and
//! `learner run --regime active` over iceoryx2, with the `tiny` preset on `toy/corridor`.
//!
//! The corridor (8 cells, reward 1 for reaching the end within 20 moves) is solved in 7 moves; a
//! random policy gets there about a quarter of the time. The learning check asks the learner's
//! task policy, evaluated in `eval` mode after 2500 env steps, to score at least 0.75 and 0.3 more
//! than the random policy measured on the same actor. Settings that make it learn within that
//! budget on 2 cores (measured over 5 seeds: all at 1.0 by 1650 env steps): batches of 8×16, train
//! ratio 64, learning rate 1e-3 without warm-up (the paper's 4e-5 with 1000 warm-up updates needs
//! far more updates than a CI test can afford).
use std::collections::BTreeSet;
use std::process::Command;
use std::time::{Duration, Instant};

use tests::{bin, http_get, last_json, Experiment, Proc};

/// [`tests::FAST_LEARNER`] and this file's evaluations.
const LEARN: &[&str] = &[
    "--set",
    "learner.eval_every_env_steps=500",
    "--set",
    "learner.eval_episodes=8",
    "--set",
    "learner.eval_slots=2",
    "--set",
    "learner.log_every_updates=10",
];
/// The tests train a learner each; on 2 cores they run one after the other, so no test's
/// timing depends on another's.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Ctrl-C to the actor (it hands its last steps over), then to the server.
fn stop(actor: Proc, server: Proc) {
    actor.interrupt();
    actor.finish(Duration::from_secs(30));
    server.interrupt();
    server.finish(Duration::from_secs(30));
}

trait Learning {
    fn actor(&self) -> Proc;
    fn learner(&self, extra: &[&str]) -> Proc;
    fn metrics(&self) -> Vec<serde_json::Value>;
    fn progress(&self) -> (u64, u64);
    fn wait_for(&self, what: &str, timeout: Duration, done: impl Fn((u64, u64)) -> bool) -> (u64, u64);
}

impl Learning for Experiment {
    fn actor(&self) -> Proc {
        Proc::spawn("actor serve", Command::new(bin("actor")).args(["serve", "--id", "a0", "--dataset", "active"]).args(self.args(&["--set", "actor.slots=6"])))
    }

    fn learner(&self, extra: &[&str]) -> Proc {
        Proc::spawn(
            "learner run",
            Command::new(bin("learner")).args(["run", "--regime", "active", "--id", "active"]).args(self.args(tests::FAST_LEARNER)).args(LEARN).args(extra),
        )
    }

    fn metrics(&self) -> Vec<serde_json::Value> {
        let text = std::fs::read_to_string(self.run_dir.join("active").join("metrics.jsonl")).unwrap_or_default();
        text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
    }

    /// The latest (env steps, updates) the learner logged.
    fn progress(&self) -> (u64, u64) {
        self.metrics().iter().rev().find(|m| m["kind"] == "train").map(|m| (m["env_steps"].as_u64().unwrap(), m["updates"].as_u64().unwrap())).unwrap_or((0, 0))
    }

    fn wait_for(&self, what: &str, timeout: Duration, done: impl Fn((u64, u64)) -> bool) -> (u64, u64) {
        let deadline = Instant::now() + timeout;
        loop {
            let p = self.progress();
            if done(p) {
                return p;
            }
            assert!(Instant::now() < deadline, "{what}: the learner got only to {p:?} (env steps, updates) in {timeout:?}");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

#[test]
fn the_active_learner_beats_the_random_policy_on_the_corridor() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("learn");
    let server = exp.server();
    let actor = exp.actor();
    let random = Proc::spawn(
        "learner act",
        Command::new(bin("learner")).args(["act", "--id", "random", "--slots", "2", "--episodes", "25", "--mode", "eval"]).args(exp.args(&[])),
    );
    let random = last_json("learner act", &random.finish(Duration::from_secs(120)));
    let random_return = random["return_mean"].as_f64().unwrap();

    let summary = last_json("learner run", &exp.learner(&["--max-env-steps", "2500"]).finish(Duration::from_secs(600)));
    stop(actor, server);

    let final_eval = summary["final_eval"].as_f64().unwrap_or_else(|| panic!("no final evaluation: {summary}"));
    assert!(
        final_eval >= 0.75 && final_eval >= random_return + 0.3,
        "the trained policy scores {final_eval} against the random policy's {random_return}: {summary}"
    );
    assert!(random_return < 0.6, "the corridor is hard for a random policy: {random}");
    let updates = summary["updates"].as_u64().unwrap();
    let env_steps = summary["env_steps"].as_u64().unwrap();
    // Train ratio 64 with 8×16 batches: one update per 2 env steps after the first 256. A slow
    // (or busy) machine lets updates fall behind by at most the learner's acting slack, two
    // 64-step chunks' worth (2·32 + 2 = 66 updates), and one round of 4 steps (2 updates).
    let expected = 1 + (env_steps - 256) * 64 / 128;
    assert!(updates + 68 >= expected && updates <= expected, "{updates} updates for {env_steps} env steps, {expected} by the ratio");
    let evals: Vec<u64> = exp.metrics().iter().filter(|m| m["kind"] == "eval").map(|m| m["env_steps"].as_u64().unwrap()).collect();
    assert!(evals.len() >= 3, "an evaluation every 500 env steps: {evals:?}");
    // Training and the train slots pause during an evaluation, so the env-step clock moves only
    // by the steps in flight when it began (≤ 4, one per train slot); the next one is due 500 env
    // steps after the last one's start and starts within a round (≤ 3 steps) of that: the lines
    // (written at the end) lie 496..=507 apart.
    let regular = &evals[..evals.len() - 1];
    for pair in regular.windows(2) {
        assert!((496..=507).contains(&(pair[1] - pair[0])), "evaluations at {evals:?} env steps");
    }
    let recorded = std::fs::read_dir(exp.run_dir.join("recordings")).unwrap().any(|e| {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        name.starts_with("active-") && name.ends_with(".rec")
    });
    assert!(recorded, "the batches were recorded for a Tandem learner (recordings/active-<history>.rec)");
    assert!(exp.run_dir.join("active").join("checkpoint").join("meta.json").exists());
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(exp.run_dir.join("datasets").join("active").join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["regime"], "active", "the dataset names the regime that produced it: {meta}");
    // Every train step is stored; the last round's steps (≤ 4) may arrive after the learner stopped counting.
    let stored = meta["steps"].as_u64().unwrap();
    assert!((env_steps..=env_steps + 4).contains(&stored), "{stored} stored for {env_steps} env steps: {meta}");
}

#[test]
fn the_active_learner_survives_an_actor_restart_stops_on_ctrl_c_and_resumes() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("resume");
    let server = exp.server();
    let actor = exp.actor();
    let learner = exp.learner(&["--set", "learner.checkpoint_every_updates=20"]);
    exp.wait_for("first updates", Duration::from_secs(180), |(_, u)| u >= 30);

    // The actor dies and comes back: the learner's lease ends and it leases the new actor.
    drop(actor);
    let actor = exp.actor();
    let (steps_at_restart, _) = exp.progress();
    exp.wait_for("steps after the actor restart", Duration::from_secs(300), |(s, _)| s >= steps_at_restart + 300);

    learner.interrupt();
    let out = learner.finish(Duration::from_secs(60));
    assert!(out.status.success(), "Ctrl-C is a clean stop: {}", String::from_utf8_lossy(&out.stderr));
    let first = last_json("learner run", &out);
    assert_eq!(first["resumed"], false);
    let (steps, updates) = (first["env_steps"].as_u64().unwrap(), first["updates"].as_u64().unwrap());

    let second = exp.learner(&["--max-env-steps", &(steps + 100).to_string()]);
    let second = last_json("learner run (resumed)", &second.finish(Duration::from_secs(300)));
    assert_eq!(second["resumed"], true, "{second}");
    assert!(second["env_steps"].as_u64().unwrap() >= steps + 100, "the env-step clock goes on: {second}");
    assert!(second["updates"].as_u64().unwrap() > updates, "the updates go on from the checkpoint: {first} → {second}");
    stop(actor, server);
}

#[test]
fn the_active_learner_goes_on_when_the_buffer_server_is_killed_and_started_again() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("srvrestart");
    let server = exp.server();
    let actor = exp.actor();
    let learner = exp.learner(&[]);
    let (_, before) = exp.wait_for("first updates", Duration::from_secs(180), |(_, u)| u >= 30);
    let _ = Command::new("kill").args(["-KILL", &server.pid().to_string()]).status();
    let _ = server.finish(Duration::from_secs(10));
    let server = exp.server();
    // The learner leases the re-registered actor again and re-opens its batch stream.
    exp.wait_for("updates after the server restart", Duration::from_secs(300), |(_, u)| u >= before + 60);
    learner.interrupt();
    let out = learner.finish(Duration::from_secs(60));
    assert!(out.status.success(), "the learner survived the restart: {}", String::from_utf8_lossy(&out.stderr));
    let summary = last_json("learner run", &out);
    assert!(summary["updates"].as_u64().unwrap() >= before + 60, "{summary}");
    stop(actor, server);
    // The actor published its unacknowledged steps again to the new server (same per-slot seq);
    // the learner had read them already, so its env-step clock never runs ahead of the data.
    let stored = exp.stored("active")["steps"].as_u64().unwrap_or(0);
    let counted = summary["env_steps"].as_u64().unwrap();
    assert!(counted <= stored, "the learner counted {counted} env steps but the dataset holds {stored}: republished steps counted twice");
}

#[test]
fn plan2explore_collects_with_the_exploration_policy_and_evaluates_the_task_policy() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("p2e");
    let server = exp.server();
    let actor = exp.actor();
    let mixed = ["--set", "learner.behavior=\"plan2explore\"", "--set", "learner.w_expl=0.5", "--max-env-steps", "450"];
    let summary = last_json("learner run (plan2explore)", &exp.learner(&mixed).finish(Duration::from_secs(600)));
    stop(actor, server);

    assert!(summary["final_eval"].as_f64().is_some(), "the task policy was evaluated: {summary}");
    let metrics = exp.metrics();
    let train = metrics.iter().rev().find(|m| m["kind"] == "train").unwrap_or_else(|| panic!("no train line: {metrics:?}"));
    assert!(train["loss/ensemble"].as_f64().is_some_and(f64::is_finite), "the ensemble is trained: {train}");
    // The exploration policy's critics: task reward at w_task = 0.5 and disagreement at w_expl = 0.5;
    // the task policy's: the task reward alone.
    for key in ["explore/loss/policy", "explore/ret/extr", "explore/ret/expl", "task/loss/policy", "task/ret/extr"] {
        assert!(train[key].as_f64().is_some_and(f64::is_finite), "{key} missing or not finite: {train}");
    }
    assert!(train.get("task/ret/expl").is_none(), "the task policy sees no exploration reward: {train}");
}

#[test]
fn an_evaluation_longer_than_the_action_timeout_holds_the_train_slots_instead_of_losing_them() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // The train slots wait while an evaluation runs; its episodes on one eval slot take
    // seconds, beyond this action timeout of 2 s (1 s was too short for a policy answer on a
    // machine busy with other work: leases timed out while acting). 1000 corridor episodes: ~4 s
    // with the learner of 2026-12-25 on a fast part, ~10 s on the slower ones (400 became too few
    // when the policy call got faster: 1.6–1.7 s).
    let exp = Experiment::new("hold").with_sets(&["actor.action_timeout_ms=2000"]);
    let server = exp.server();
    let actor = exp.actor();
    let long_eval =
        ["--set", "learner.eval_every_env_steps=300", "--set", "learner.eval_episodes=1000", "--set", "learner.eval_slots=1", "--max-env-steps", "650"];
    let summary = last_json("learner run", &exp.learner(&long_eval).finish(Duration::from_secs(600)));
    actor.interrupt();
    let served = last_json("actor serve", &actor.finish(Duration::from_secs(30)));
    server.interrupt();
    server.finish(Duration::from_secs(30));

    let evals: Vec<serde_json::Value> = exp.metrics().into_iter().filter(|m| m["kind"] == "eval").collect();
    assert!(evals.len() >= 2 && evals.iter().all(|e| e["episodes"] == 1000), "{evals:?}");
    let longest = evals.iter().map(|e| e["eval_seconds"].as_f64().unwrap()).fold(0.0, f64::max);
    assert!(longest > 2.0, "an evaluation must outlast the action timeout (2 s) for this test to mean anything: {evals:?}");
    assert_eq!(served["leases_action_timeout"], 0, "the train lease was lost to the action timeout: {served}");
    assert!(served["action_holds"].as_u64().unwrap() > 0, "{served}");
    assert!(summary["env_steps"].as_u64().unwrap() >= 650, "{summary}");
}

/// A metric's family name: a histogram's `_bucket`, `_sum` and `_count` series are its own.
fn family(series: &str) -> &str {
    ["_bucket", "_sum", "_count"].iter().find_map(|s| series.strip_suffix(s)).unwrap_or(series)
}

/// The metric families every process of the experiment exports now, scraped through the
/// Prometheus targets they wrote (`<targets>/<run>.<process>.json`), by process.
fn scrape_targets(exp: &Experiment) -> Vec<(String, BTreeSet<String>)> {
    let run = exp.run_dir.file_name().unwrap().to_string_lossy().into_owned();
    let mut scraped = Vec::new();
    for entry in std::fs::read_dir(exp.targets_dir()).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let process = name.strip_prefix(&format!("{run}.")).and_then(|n| n.strip_suffix(".json")).unwrap_or_else(|| panic!("{name}"));
        let targets: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let target = targets[0]["targets"][0].as_str().unwrap().to_owned();
        assert_eq!(targets[0]["labels"], serde_json::json!({"process": process, "run": run}), "{name}: {targets}");
        let addr = std::fs::read_to_string(exp.run_dir.join(format!("metrics-{process}.addr"))).unwrap();
        assert_eq!(target, addr, "{name} and the .addr file name the same endpoint");
        let response = http_get(&target, "/metrics");
        assert!(response.starts_with("HTTP/1.1 200"), "{process}: {response}");
        let body = response.split_once("\r\n\r\n").unwrap().1;
        let families = body.lines().filter(|l| !l.starts_with('#') && !l.is_empty()).map(|l| family(l.split(['{', ' ']).next().unwrap()).to_owned()).collect();
        scraped.push((process.to_owned(), families));
    }
    scraped.sort();
    scraped
}

/// The metric families the Grafana dashboard's queries use.
fn dashboard_metrics() -> BTreeSet<String> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/grafana/tandem.json");
    let dashboard: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let mut exprs = Vec::new();
    for panel in dashboard["panels"].as_array().unwrap() {
        for target in panel["targets"].as_array().into_iter().flatten() {
            exprs.push(target["expr"].as_str().unwrap().to_owned());
        }
    }
    assert!(exprs.len() >= 20, "{} queries in {}", exprs.len(), path.display());
    exprs
        .iter()
        .flat_map(|e| e.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).map(str::to_owned).collect::<Vec<_>>())
        .filter(|t| ["actor_", "learner_", "buffer_server_"].iter().any(|p| t.starts_with(p)))
        .map(|t| family(&t).to_owned())
        .collect()
}

#[test]
fn every_process_is_a_prometheus_target_and_the_dashboard_plots_only_what_they_export() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("dashboard");
    let server = exp.server();
    let actor = exp.actor();
    // Long enough after the first evaluation (300 env steps) for the scrape below to find the learner running.
    let learner = exp.learner(&["--set", "learner.eval_every_env_steps=300", "--max-env-steps", "700"]);
    // After the first evaluation every labelled series has appeared (leases granted and ended).
    let deadline = Instant::now() + Duration::from_secs(300);
    while !exp.metrics().iter().any(|m| m["kind"] == "eval") {
        assert!(Instant::now() < deadline, "no evaluation within 300 s");
        std::thread::sleep(Duration::from_millis(200));
    }
    let scraped = scrape_targets(&exp);
    let processes: Vec<&str> = scraped.iter().map(|(p, _)| p.as_str()).collect();
    assert_eq!(processes, ["actor-a0", "buffer-server", "learner-active"]);
    last_json("learner run", &learner.finish(Duration::from_secs(600)));
    stop(actor, server);
    let left: Vec<_> = std::fs::read_dir(exp.targets_dir()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.is_empty(), "targets of stopped processes must go: {left:?}");

    let exported: BTreeSet<String> = scraped.into_iter().flat_map(|(_, f)| f).collect();
    let plotted = dashboard_metrics();
    let missing: Vec<&String> = plotted.difference(&exported).collect();
    assert!(missing.is_empty(), "deploy/grafana/tandem.json plots metrics no process exports: {missing:?}\nexported: {exported:?}");
    for process in ["actor_", "learner_", "buffer_server_"] {
        assert!(plotted.iter().any(|m| m.starts_with(process)), "the dashboard shows no {process}* metric");
    }
}

#[test]
fn a_learner_asked_for_a_gpu_this_machine_cannot_give_stops_before_it_writes_or_connects() {
    // No buffer-server runs: a learner that got past its device check would wait for one.
    let exp = Experiment::new("nogpu");
    for device in ["cuda", "cuda:7"] {
        let started = Instant::now();
        let out = Command::new(bin("learner"))
            .arg("run")
            .args(exp.args(&["--set", &format!("learner.device=\"{device}\""), "--id", "active"]))
            .output()
            .expect("learner runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{device}: {err}");
        assert!(started.elapsed() < Duration::from_secs(30), "{device}: it stopped at once");
        assert!(err.contains("learner.device") && err.contains(device) && err.contains("CUDA device"), "{device}: {err}");
        assert!(!err.contains("panicked"), "{device}: {err}");
        let written: Vec<_> = std::fs::read_dir(&exp.run_dir).map(|d| d.flatten().map(|e| e.file_name()).collect()).unwrap_or_default();
        assert!(written.is_empty(), "{device}: nothing is written before the check: {written:?}");
    }
}
