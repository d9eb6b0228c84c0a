//! The quickstart pipeline through the real binaries: an actor and a buffer-server as separate
//! processes talking over iceoryx2, with durable storage audited from disk.
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use tests::{bin, http_get, last_json, Experiment, Proc};

trait Pipeline {
    /// The audited summary of every stored dataset, read back from disk.
    fn stored_summary(&self) -> serde_json::Value;
}

impl Pipeline for Experiment {
    fn stored_summary(&self) -> serde_json::Value {
        let out = Command::new(bin("buffer-server")).args(["summary", "--run-dir"]).arg(&self.run_dir).output().expect("buffer-server summary runs");
        last_json("buffer-server summary", &out)
    }
}

fn wait_for_file(path: &Path, timeout: Duration) -> String {
    let deadline = Instant::now() + timeout;
    loop {
        if let Ok(s) = std::fs::read_to_string(path) {
            if !s.is_empty() {
                return s;
            }
        }
        assert!(Instant::now() < deadline, "{} did not appear", path.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines().find_map(|l| l.strip_prefix(name).and_then(|rest| rest.trim().parse().ok()))
}

#[test]
fn the_buffer_server_stores_every_step_the_actor_published_and_reports_it() {
    let exp = Experiment::new("pipeline");
    let server = exp.server();
    let actor = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    // ci preset: 2 slots × 100 steps.
    assert_eq!(actor["published"], serde_json::json!([100, 100]), "{actor}");
    assert_eq!(actor["acknowledged"], actor["published"]);

    let addr = wait_for_file(&exp.run_dir.join("metrics-buffer-server.addr"), Duration::from_secs(5));
    let metrics = http_get(&addr, "/metrics");
    assert!(metrics.starts_with("HTTP/1.1 200"), "{metrics}");
    assert_eq!(metric(&metrics, "buffer_server_acknowledged_steps_total"), Some(200.0), "{metrics}");
    assert_eq!(metric(&metrics, "buffer_server_gap_steps_total"), Some(0.0));

    server.interrupt();
    let out = server.finish(Duration::from_secs(30));
    assert!(out.status.success(), "buffer-server exit {:?}: {}", out.status, String::from_utf8_lossy(&out.stderr));
    let at_exit = last_json("buffer-server", &out);
    let stored = &at_exit["datasets"][0];
    assert_eq!(stored["steps"], 200, "{at_exit}");
    assert_eq!((stored["gaps"].as_u64(), stored["duplicates"].as_u64(), stored["invalid"].as_u64()), (Some(0), Some(0), Some(0)));
    assert_eq!(stored["episodes"], actor["episodes"], "episodes stored vs finished by the actor");
    assert_eq!(stored["return_mean"], actor["return_mean"]);

    let audited = exp.stored_summary();
    assert_eq!(&audited, stored, "the summary read back from disk must match the server's");
    for process in ["buffer-server", "actor-0"] {
        let resolved = exp.run_dir.join(format!("config.{process}.resolved.toml"));
        let text = std::fs::read_to_string(&resolved).unwrap_or_else(|_| panic!("{} missing", resolved.display()));
        assert!(text.contains(&exp.ns), "resolved config of {process} lacks the namespace");
    }
}

#[test]
fn an_actor_that_runs_again_continues_its_sequence_numbers_without_duplicates() {
    let exp = Experiment::new("restart");
    let server = exp.server();
    let first = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    let second = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    assert_eq!(first["published"], serde_json::json!([100, 100]));
    assert_eq!(second["published"], serde_json::json!([200, 200]), "{second}");
    assert_eq!(second["acknowledged"], second["published"]);
    server.interrupt();
    server.finish(Duration::from_secs(30));
    let stored = exp.stored_summary();
    assert_eq!(stored["steps"], 400, "{stored}");
    assert_eq!(stored["duplicates"], 0);
    assert_eq!(stored["gaps"], 0);
}

#[test]
fn a_process_of_another_run_folder_in_the_same_namespace_is_refused_and_stores_nothing() {
    let exp = Experiment::new("foreign");
    let server = exp.server();
    last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    // Experiment B, started by mistake with A's namespace.
    let other = std::env::temp_dir().join(format!("tandem-test-{}-b", exp.ns));
    let _ = std::fs::remove_dir_all(&other);
    let elsewhere = format!("experiment.run_dir=\"{}\"", other.display());
    let ours = std::fs::canonicalize(&exp.run_dir).unwrap();
    let refused = |who: &str, out: std::process::Output| {
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{who} of another run folder ran: {err}");
        for part in [other.display().to_string(), ours.display().to_string(), "experiment.namespace".to_owned()] {
            assert!(err.contains(&part), "{who}: {part:?} missing from: {err}");
        }
    };
    refused("actor", exp.pipeline_actor(&["--id", "b0", "--set", &elsewhere]).finish(Duration::from_secs(60)));
    let act =
        Command::new(bin("learner")).args(["act", "--id", "b", "--slots", "1", "--episodes", "1"]).args(exp.args(&["--set", &elsewhere])).output().unwrap();
    refused("learner act", act);
    // A's server keeps serving A.
    let again = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    assert_eq!(again["acknowledged"], serde_json::json!([200, 200]), "{again}");
    server.interrupt();
    server.finish(Duration::from_secs(30));
    let stored = exp.stored_summary();
    assert_eq!((stored["steps"].as_u64(), stored["gaps"].as_u64()), (Some(400), Some(0)), "only A's steps: {stored}");
    let _ = std::fs::remove_dir_all(&other);
}

/// The files iceoryx2 holds of namespace `ns`: in the shared-memory folder, and in its own folder
/// (event sockets, services, node monitors, each node's folder).
fn iceoryx_files(ns: &str) -> Vec<String> {
    let prefix = format!("tandem_{ns}_");
    let root = Path::new("/tmp/iceoryx2");
    let nodes = std::fs::read_dir(root.join("nodes")).into_iter().flatten().flatten().map(|e| e.path());
    let dirs = [Path::new("/dev/shm").to_owned(), root.to_owned(), root.join("services"), root.join("nodes")].into_iter().chain(nodes);
    let mut out = Vec::new();
    for dir in dirs {
        for e in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                out.push(e.path().display().to_string());
            }
        }
    }
    out
}

#[test]
fn a_clean_teardown_leaves_no_iceoryx2_file_of_the_namespace_and_the_next_start_removes_a_crashed_ones() {
    let exp = Experiment::new("teardown");
    let server = exp.server();
    last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    assert!(!iceoryx_files(&exp.ns).is_empty(), "a running experiment has iceoryx2 files");
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
    // Another server starting this moment (a test beside this one) may find a node of ours in the
    // instant it is gone but its files are not, and clean it up with us: a few seconds, not forever.
    let deadline = Instant::now() + Duration::from_secs(10);
    while !iceoryx_files(&exp.ns).is_empty() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(iceoryx_files(&exp.ns), Vec::<String>::new(), "left after a clean teardown");

    // kill -9 every process of an experiment: what they held stays (until something removes it).
    let crashed = Experiment::new("crashed");
    let server = crashed.server();
    let actor = Proc::spawn("actor serve", Command::new(bin("actor")).args(["serve", "--id", "a0"]).args(crashed.args(&[])));
    let deadline = Instant::now() + Duration::from_secs(30);
    // Both nodes whole: a node's details are written before its monitor, and a process killed in
    // between leaves a folder the sweep takes as a dead node's only once it is a minute old.
    let whole = |files: &[String]| ["_node.details", ".node_monitor"].iter().all(|end| files.iter().filter(|f| f.ends_with(end)).count() >= 2);
    while !whole(&iceoryx_files(&crashed.ns)) {
        assert!(Instant::now() < deadline, "server and actor nodes did not appear: {:?}", iceoryx_files(&crashed.ns));
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(actor);
    drop(server);
    // A process killed while iceoryx2 was writing a tag of a port leaves the tag unfinished (owner
    // read-write, where a finished one is read-only), which iceoryx2's clean-up does not list and
    // so fails on; as one was, now and then, in CI.
    let details = iceoryx_files(&crashed.ns).into_iter().find(|f| f.ends_with("_node.details")).unwrap();
    let unfinished = Path::new(&details).with_file_name(format!("tandem_{}_1234567890123456789.port_tag", crashed.ns));
    std::fs::write(&unfinished, b"").unwrap();
    std::fs::set_permissions(&unfinished, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
    // One killed while iceoryx2 was writing its node's details, before the node's monitor existed,
    // leaves a folder nothing of iceoryx2 lists; one older than a minute is taken as such.
    let orphan = Path::new("/tmp/iceoryx2/nodes").join(format!("{}", u64::MAX - u64::from(std::process::id())));
    std::fs::create_dir_all(&orphan).unwrap();
    let orphan_details = orphan.join(format!("tandem_{}_node.details", crashed.ns));
    std::fs::write(&orphan_details, b"{}").unwrap();
    std::fs::set_permissions(&orphan_details, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
    let before = std::time::SystemTime::now() - Duration::from_secs(120);
    std::fs::File::open(&orphan).unwrap().set_modified(before).unwrap();
    // The next buffer-server to start, of any experiment, removes them.
    let next = Experiment::new("next");
    let _server = next.server();
    wait_for_file(&next.run_dir.join("metrics-buffer-server.addr"), Duration::from_secs(20));
    assert_eq!(iceoryx_files(&crashed.ns), Vec::<String>::new(), "left of a crashed experiment after the next start");
    assert!(!orphan.exists(), "{} is left", orphan.display());
}

#[test]
fn ctrl_c_stops_the_actor_cleanly_with_everything_it_published_stored() {
    let exp = Experiment::new("ctrlc");
    let server = exp.server();
    let actor = exp.pipeline_actor(&["--set", "pipeline.steps_per_slot=1000000000"]);
    wait_for_file(&exp.run_dir.join("metrics-actor-0.addr"), Duration::from_secs(10));
    std::thread::sleep(Duration::from_millis(500));
    actor.interrupt();
    let out = actor.finish(Duration::from_secs(30));
    assert!(out.status.success(), "actor exit {:?}: {}", out.status, String::from_utf8_lossy(&out.stderr));
    let summary = last_json("actor", &out);
    let published: u64 = summary["published"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).sum();
    assert!(published > 0 && published < 2_000_000_000, "{summary}");
    assert_eq!(summary["acknowledged"], summary["published"]);
    server.interrupt();
    server.finish(Duration::from_secs(30));
    let stored = exp.stored_summary();
    assert_eq!(stored["steps"].as_u64(), Some(published), "{stored}");
    assert_eq!(stored["gaps"], 0);
}

#[test]
fn a_malformed_control_request_gets_an_error_and_the_server_keeps_serving() {
    let exp = Experiment::new("badcontrol");
    let server = exp.server();
    let peer = |case: &str| {
        let out = Command::new(env!("CARGO_BIN_EXE_stream-peer")).args(["control", &exp.ns, case]).output().unwrap();
        last_json(case, &out)["reply"].as_str().unwrap().to_owned()
    };
    let garbage = peer("garbage");
    assert!(garbage.contains("Malformed") && garbage.contains("could not decode"), "{garbage}");
    let old = peer("old-version");
    assert!(old.contains("Malformed") && old.contains("version 0"), "{old}");
    assert_eq!(peer("ping"), "Pong");
    let actor = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    assert_eq!(actor["acknowledged"], serde_json::json!([100, 100]));
    let addr = wait_for_file(&exp.run_dir.join("metrics-buffer-server.addr"), Duration::from_secs(5));
    assert_eq!(metric(&http_get(&addr, "/metrics"), "buffer_server_control_error_requests_total"), Some(2.0));
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
}

/// A request taken by a server that then dies unanswered is lost with it: the caller must send it
/// again to the server started in its place, not wait out its timeout (30 s here) and fail — seen
/// as a learner that exited after its buffer-server was killed and started again.
#[test]
fn a_control_request_held_by_a_killed_server_is_answered_by_the_server_started_in_its_place() {
    let exp = Experiment::new("heldcall");
    let held = exp.run_dir.join("held");
    std::fs::create_dir_all(&exp.run_dir).unwrap();
    let holder = tests::Proc::spawn("holder", Command::new(env!("CARGO_BIN_EXE_stream-peer")).args(["hold", &exp.ns]).arg(&held));
    let client = tests::Proc::spawn("ping", Command::new(env!("CARGO_BIN_EXE_stream-peer")).args(["control", &exp.ns, "ping"]));
    assert_eq!(wait_for_file(&held, Duration::from_secs(20)), "1", "the holder took the ping");
    let _ = Command::new("kill").args(["-KILL", &holder.pid().to_string()]).status();
    let _ = holder.finish(Duration::from_secs(10));
    let server = exp.server();
    let out = client.finish(Duration::from_secs(60));
    assert!(out.status.success(), "the ping failed: {}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(last_json("ping", &out)["reply"], "Pong");
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
}

#[test]
fn a_config_with_an_unknown_field_or_a_bad_value_is_rejected_naming_it() {
    let exp = Experiment::new("badconfig");
    std::fs::create_dir_all(&exp.run_dir).unwrap();
    let file = exp.run_dir.join("bad.toml");
    std::fs::write(&file, "[buffer]\nbatch_sise = 16\n").unwrap();
    let out = Command::new(bin("actor")).args(["run", "--config"]).arg(&file).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("buffer.batch_sise"), "{err}");
    assert!(err.contains("batch_size"), "the error should suggest the right name: {err}");

    let out = Command::new(bin("buffer-server")).args(["serve", "--set", "buffer.batch_size=0"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("buffer.batch_size = 0") && err.contains("allowed"), "{err}");
}

#[test]
fn the_binaries_find_libtorch_and_libmujoco_without_ld_library_path() {
    let out = Command::new(bin("actor")).arg("doctor").env_remove("LD_LIBRARY_PATH").output().unwrap();
    let actor = last_json("actor doctor", &out);
    assert_eq!(actor["mujoco_version"], "3.17.0");
    assert_eq!(actor["ok"], true, "{actor}");
    let out = Command::new(bin("learner")).arg("doctor").env_remove("LD_LIBRARY_PATH").output().unwrap();
    let learner = last_json("learner doctor", &out);
    assert_eq!(learner["matmul"], serde_json::json!([19.0, 22.0, 43.0, 50.0]), "{learner}");
}

#[test]
fn bench_ipc_measures_ours_and_every_baseline_in_one_run() {
    let out = Command::new(bin("buffer-server")).args(["bench", "ipc", "--seconds", "0.1", "--rounds", "1"]).output().unwrap();
    let report = last_json_object(&out);
    for key in ["ours", "raw_iceoryx2"] {
        let runs = report[key].as_array().unwrap_or_else(|| panic!("{key} missing: {report}"));
        let configs: Vec<(u64, u64)> = runs.iter().map(|r| (r["payload_bytes"].as_u64().unwrap(), r["readers"].as_u64().unwrap())).collect();
        assert_eq!(configs, vec![(12288, 1), (12288, 2), (256, 1), (256, 2)], "{key}");
        assert!(runs.iter().all(|r| r["records_per_s"].as_f64().unwrap() > 0.0), "{key}: {report}");
    }
    assert_eq!(report["unix_socket_rmp_serde"].as_array().unwrap().len(), 2);
    assert!(report["ping_pong_ours"][0]["p50_us"].as_f64().unwrap() > 0.0);
    for ratio in ["ours_vs_raw_iceoryx2_12k_1_reader", "ours_vs_raw_iceoryx2_12k_2_readers", "ours_vs_socket_12k"] {
        assert!(report["ratios"][ratio].as_f64().is_some_and(f64::is_finite), "{ratio}: {report}");
    }
}

#[test]
fn bench_store_measures_batch_cutting_against_memcpy_and_the_bytes_per_stored_step() {
    let out = Command::new(bin("buffer-server")).args(["bench", "store", "--rounds", "1"]).output().unwrap();
    let report = last_json_object(&out);
    for key in
        ["sampling_gb_per_s", "gather_gb_per_s", "sampling_vs_gather", "memcpy_gb_per_s", "sampling_vs_memcpy", "storage_vs_raw", "running_hash_gb_per_s"]
    {
        assert!(report[key].as_f64().is_some_and(|v| v.is_finite() && v > 0.0), "{key}: {report}");
    }
    assert_eq!(report["raw_bytes_per_step"], 64 * 64 * 3 + 4 * 6 + 4 + 3);
    assert_eq!(report["stored_steps"], 8192);
}

/// The bench prints one pretty JSON object over several lines.
fn last_json_object(out: &std::process::Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("bench printed no JSON ({e}): {}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

#[test]
fn ids_and_dataset_names_follow_one_rule_in_every_binary() {
    let runs = [
        ("actor", vec!["run", "--id", "a/b"]),
        ("actor", vec!["serve", "--id", ""]),
        ("actor", vec!["serve", "--dataset", "bad name!"]),
        ("learner", vec!["run", "--id", "x y"]),
        ("learner", vec!["run", "--regime", "passive", "--dataset", "../d"]),
        (
            "buffer-server",
            vec!["import", "--run-dir", "/tmp", "--dataset", "../../escape", "--from", "/tmp", "--env", "toy/corridor", "--action", "discrete:2"],
        ),
        ("buffer-server", vec!["summary", "--run-dir", "/tmp", "--dataset", "a/b"]),
    ];
    for (binary, args) in runs {
        let out = Command::new(bin(binary)).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("is not a valid name") && err.contains("a-z, A-Z, 0-9"), "{binary} {args:?}: {err}");
    }
}

#[test]
fn ctrl_c_ends_a_wait_for_a_missing_server_within_seconds() {
    let exp = Experiment::new("nosrvctrlc");
    for (name, args) in [("actor", vec!["run"]), ("learner", vec!["act", "--episodes", "1"]), ("learner", vec!["run"])] {
        let p = tests::Proc::spawn(name, Command::new(bin(name)).args(&args).args(exp.args(&[])));
        std::thread::sleep(Duration::from_millis(1500));
        p.interrupt();
        let started = Instant::now();
        let out = p.finish(Duration::from_secs(20));
        let took = started.elapsed();
        assert!(took < Duration::from_secs(3), "{name} {args:?} took {took:?} to stop after SIGINT: {}", String::from_utf8_lossy(&out.stderr));
    }
}
