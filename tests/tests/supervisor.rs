//! `tandem active`, the supervisor of an experiment's process group, through the real binaries:
//! it starts the buffer-server, a leasing actor and the Active learner in order, restarts each
//! process killed with SIGKILL (actor, server, learner), stops everything in reverse order at the end or on Ctrl-C, and a
//! supervisor itself killed with SIGKILL still takes its group down; no shared-memory file of the
//! experiment's namespace is left. A learner that refuses its folder is not restarted.
use std::process::Command;
use std::time::{Duration, Instant};

use tests::{bin, Experiment, Proc};

/// Both tests train a learner; on 2 cores they run one after the other.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn tandem_active(exp: &Experiment, max_env_steps: u64) -> Proc {
    let steps = max_env_steps.to_string();
    Proc::spawn(
        "tandem active",
        Command::new(bin("tandem"))
            .args(["active", "--env", "toy/corridor", "--max-env-steps", &steps, "--max-restarts", "2"])
            .args(exp.args(tests::FAST_LEARNER))
            .args(["--set", "learner.eval_every_env_steps=500", "--set", "learner.log_every_updates=10"]),
    )
}

fn status(exp: &Experiment) -> serde_json::Value {
    std::fs::read(exp.run_dir.join("supervisor.json")).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or(serde_json::Value::Null)
}

/// Waits until `done` holds for the supervisor's status file.
fn wait_status(exp: &Experiment, what: &str, timeout: Duration, done: impl Fn(&serde_json::Value) -> bool) -> serde_json::Value {
    let deadline = Instant::now() + timeout;
    loop {
        let s = status(exp);
        if done(&s) {
            return s;
        }
        assert!(Instant::now() < deadline, "{what}: not within {timeout:?}; supervisor.json: {s}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn process<'a>(s: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    s["processes"].as_array().and_then(|p| p.iter().find(|p| p["name"] == name)).unwrap_or(&serde_json::Value::Null)
}

fn all_running(s: &serde_json::Value) -> bool {
    s["processes"].as_array().is_some_and(|p| p.len() == 3 && p.iter().all(|p| p["state"] == "running"))
}

fn pids(s: &serde_json::Value) -> Vec<u32> {
    s["processes"].as_array().into_iter().flatten().filter_map(|p| p["pid"].as_u64()).map(|p| p as u32).collect()
}

/// Whether `pid` is gone (or a zombie nobody reaped yet: it runs no more).
fn gone(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).map_or(true, |s| s.rsplit(')').next().is_some_and(|rest| rest.trim_start().starts_with('Z')))
}

fn namespace_files(exp: &Experiment) -> Vec<String> {
    let prefix = format!("tandem_{}_", exp.ns);
    std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect()
}

fn wait_gone(exp: &Experiment, pids: &[u32], timeout: Duration) {
    let deadline = Instant::now() + timeout;
    while !(pids.iter().all(|&p| gone(p)) && namespace_files(exp).is_empty()) {
        let alive: Vec<_> = pids.iter().filter(|&&p| !gone(p)).collect();
        let files = namespace_files(exp);
        assert!(
            Instant::now() < deadline,
            "within {timeout:?}: processes {alive:?} still run, {} shared-memory files left (e.g. {:?})",
            files.len(),
            files.first()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn a_supervised_active_run_restarts_a_killed_actor_server_and_learner_and_ends_with_every_process_stopped_and_nothing_lost() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("supactive");
    let tandem = tandem_active(&exp, 2000);
    let s = wait_status(&exp, "the group started", Duration::from_secs(120), all_running);
    let names: Vec<_> = s["processes"].as_array().unwrap().iter().map(|p| p["name"].as_str().unwrap().to_owned()).collect();
    assert_eq!(names, ["buffer-server", "actor-a0", "learner-active"], "started in order: {s}");
    let started = pids(&s);

    // The actor killed mid-lease: started again, found again by the learner.
    let actor = process(&s, "actor-a0")["pid"].as_u64().unwrap();
    let _ = Command::new("kill").args(["-KILL", &actor.to_string()]).status();
    let s = wait_status(&exp, "the actor restarted", Duration::from_secs(60), |s| process(s, "actor-a0")["restarts"] == 1 && all_running(s));
    assert_ne!(process(&s, "actor-a0")["pid"].as_u64(), Some(actor));
    assert!(process(&s, "actor-a0")["last_exit"].as_str().unwrap_or_default().contains("signal 9"), "{s}");

    // The buffer-server, then the learner: each started again, the others reconnect, the learner
    // resumes on its folder.
    for name in ["buffer-server", "learner-active"] {
        let pid = process(&s, name)["pid"].as_u64().unwrap();
        let _ = Command::new("kill").args(["-KILL", &pid.to_string()]).status();
        let restarted =
            |s: &serde_json::Value| process(s, name)["restarts"] == 1 && process(s, name)["pid"].as_u64().is_some_and(|p| p != pid) && all_running(s);
        wait_status(&exp, &format!("{name} restarted"), Duration::from_secs(60), restarted);
    }

    let out = tandem.finish(Duration::from_secs(600));
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "the run finished: {log}");
    let s = status(&exp);
    assert_eq!(s["outcome"]["finished"], true, "{s}");
    assert_eq!(process(&s, "learner-active")["state"], "done", "{s}");
    assert!(["actor-a0", "buffer-server"].iter().all(|n| process(&s, n)["state"] == "stopped"), "{s}");
    wait_gone(&exp, &started, Duration::from_secs(10));
    for f in ["buffer-server.log", "actor-a0.log", "learner-active.log", "learner-active.out"] {
        assert!(exp.run_dir.join("logs").join(f).exists(), "per-process log {f}");
    }
    let learner = String::from_utf8_lossy(&std::fs::read(exp.run_dir.join("logs/learner-active.out")).unwrap()).into_owned();
    let summary: serde_json::Value = learner.lines().rev().find_map(|l| serde_json::from_str(l).ok()).expect("the learner's summary line");
    assert!(summary["env_steps"].as_u64().is_some_and(|n| n >= 2000), "{summary}");
    // The restarts lost and duplicated nothing.
    let stored = exp.stored("active");
    assert_eq!((stored["gaps"].as_u64(), stored["duplicates"].as_u64()), (Some(0), Some(0)), "{stored}");
}

#[test]
fn ctrl_c_stops_the_group_in_reverse_order_and_a_killed_supervisor_leaves_no_process_behind() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("supstop");
    let tandem = tandem_active(&exp, 100_000);
    let s = wait_status(&exp, "the group started", Duration::from_secs(120), all_running);
    let started = pids(&s);
    let metrics = exp.run_dir.join("active/metrics.jsonl");
    let deadline = Instant::now() + Duration::from_secs(180);
    while !std::fs::read_to_string(&metrics).unwrap_or_default().contains("\"train\"") {
        assert!(Instant::now() < deadline, "the learner never trained: {}", status(&exp));
        std::thread::sleep(Duration::from_millis(200));
    }
    tandem.interrupt();
    let out = tandem.finish(Duration::from_secs(90));
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "Ctrl-C: {log}");
    wait_gone(&exp, &started, Duration::from_secs(5));
    // Learner first (its checkpoint), then the actor, then the server.
    let stopping =
        |n: &str| log.lines().position(|l| l.contains("stopping") && l.contains(&format!("process={n}"))).unwrap_or_else(|| panic!("{n} not stopped: {log}"));
    let order = ["learner-active", "actor-a0", "buffer-server"].map(stopping);
    assert!(order.windows(2).all(|w| w[0] < w[1]), "stopped in reverse order: {log}");
    assert!(exp.run_dir.join("active/checkpoint").exists(), "the learner checkpointed: {log}");

    // Again (it resumes), and the supervisor killed outright: its children follow it.
    let tandem = tandem_active(&exp, 100_000);
    let s = wait_status(&exp, "the group started again", Duration::from_secs(120), |s| all_running(s) && pids(s).iter().all(|p| !started.contains(p)));
    let started = pids(&s);
    let _ = Command::new("kill").args(["-KILL", &tandem.pid().to_string()]).status();
    let _ = tandem.finish(Duration::from_secs(10));
    wait_gone(&exp, &started, Duration::from_secs(90));
}

#[test]
fn a_learner_that_refuses_its_folder_is_not_restarted_and_the_group_stops_saying_why() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let exp = Experiment::new("suprefuse");
    // A stop's summary without the checkpoint every stop writes first: a person must restore it
    // or move the folder aside, so a restart would fail the same way.
    let folder = exp.run_dir.join("active");
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::write(folder.join("summary.json"), r#"{"updates": 40, "finished": false}"#).unwrap();
    let out = tandem_active(&exp, 100_000).finish(Duration::from_secs(120));
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "the group failed: {log}");
    assert!(log.contains("learner-active") && log.contains("exit code 2") && log.contains("not restarted"), "it says which and why: {log}");
    let learner = process(&status(&exp), "learner-active").clone();
    assert_eq!((learner["restarts"].as_u64(), learner["last_exit"].as_str()), (Some(0), Some("exit code 2")), "{learner}");
    let own = std::fs::read_to_string(exp.run_dir.join("logs/learner-active.log")).unwrap();
    assert!(own.contains("refused:") && own.contains("summary.json") && own.contains("aside"), "the learner's log names the folder's problem: {own}");
    assert!(!folder.join("checkpoint").exists(), "nothing trained: {log}");
}
