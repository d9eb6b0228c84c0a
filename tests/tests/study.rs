//! `tandem study`: a study file's experiments run as supervised process groups, two at once on two
//! cores, their regimes in order (the Passive after its Active); a second run skips what is done;
//! bad study files are refused before anything starts, naming the file and what to change.
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use tests::{bin, Proc};

/// The tests that train run one after the other: each runs two learners on the two cores.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn write_study(dir: &Path, name: &str, regimes: &str, tasks: &str) -> std::path::PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let file = dir.join(format!("{name}.toml"));
    let text = format!(
        r#"[study]
name = "{name}"
run_dir = "{run}"
max_env_steps = 600
parallel = 2
learner_cores = 1
presets = ["ci", "quickstart"]
sets = ["learner.eval_every_env_steps=300", "learner.eval_episodes=2", "learner.log_every_updates=10", "telemetry.prometheus_targets=\"{run}/prometheus\""]

[matrix]
tasks = {tasks}
regimes = {regimes}
seeds = [0, 1]
"#,
        run = dir.join("run").display()
    );
    std::fs::write(&file, text).unwrap();
    file
}

fn study(args: &[&str], file: &Path, timeout: Duration) -> std::process::Output {
    Proc::spawn("tandem study", Command::new(bin("tandem")).arg("study").args(args).arg(file)).finish(timeout)
}

#[test]
fn a_study_runs_two_experiments_at_once_in_regime_order_and_a_second_run_skips_them() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = std::env::temp_dir().join(tests::unique_namespace("study"));
    let _ = std::fs::remove_dir_all(&dir);
    let file = write_study(&dir, "twoseeds", r#"["active", "passive"]"#, r#"["toy/corridor"]"#);
    let out = study(&["run"], &file, Duration::from_secs(900));
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{log}");
    // Both experiments started before either ended: two groups, two learners, at once.
    let lines: Vec<&str> = log.lines().collect();
    let first_end = lines.iter().position(|l| l.contains(" ended")).expect("an experiment ended");
    let starts = lines[..first_end].iter().filter(|l| l.contains(" started") && l.contains("experiment=toy/corridor/seed")).count();
    assert_eq!(starts, 2, "both experiments ran at once: {log}");
    for seed in [0, 1] {
        let exp = dir.join(format!("run/toy-corridor/seed{seed}"));
        for learner in ["active", "passive"] {
            assert!(exp.join(learner).join("finished").exists(), "seed {seed}: {learner} finished: {log}");
            assert!(exp.join(learner).join("summary.json").exists());
        }
        let sup: serde_json::Value = serde_json::from_slice(&std::fs::read(exp.join("supervisor.json")).unwrap()).unwrap();
        assert_eq!(sup["outcome"]["finished"], true, "{sup}");
        let ns = sup["namespace"].as_str().unwrap();
        let left: Vec<_> =
            std::fs::read_dir("/dev/shm").unwrap().flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&format!("tandem_{ns}_"))).collect();
        assert!(left.is_empty(), "no shared-memory file of {ns} left: {left:?}");
        let passive: serde_json::Value = serde_json::from_slice(&std::fs::read(exp.join("passive/summary.json")).unwrap()).unwrap();
        let active: serde_json::Value = serde_json::from_slice(&std::fs::read(exp.join("active/summary.json")).unwrap()).unwrap();
        assert_eq!(passive["updates"], active["updates"], "the Passive trained as many updates as its Active: {passive} {active}");
    }
    let status = study(&["status", "--json"], &file, Duration::from_secs(30));
    let rows: Vec<serde_json::Value> = String::from_utf8_lossy(&status.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 4, "{rows:?}");
    assert!(rows.iter().all(|r| r["state"] == "done"), "{rows:?}");

    // The report: one CSV row per eval line of every learner, one per run, the figures.
    let run_dir = dir.join("run");
    let report = Command::new(bin("tandem")).arg("report").arg(&run_dir).output().unwrap();
    assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
    let table = String::from_utf8_lossy(&report.stdout);
    assert!(table.contains("| Active |") && table.contains("| Passive |"), "the summary table: {table}");
    let mut eval_lines = 0;
    for seed in [0, 1] {
        for learner in ["active", "passive"] {
            let m = std::fs::read_to_string(run_dir.join(format!("toy-corridor/seed{seed}/{learner}/metrics.jsonl"))).unwrap();
            eval_lines += m.lines().filter(|l| l.contains("\"kind\":\"eval\"")).count();
        }
    }
    let csv = std::fs::read_to_string(run_dir.join("report/evals.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    assert!(
        ["study", "task", "seed", "learner", "regime", "env_steps", "return_mean", "eval_wm", "ood_ratio", "value_error"].iter().all(|k| header.contains(k)),
        "{header:?}"
    );
    assert!(eval_lines > 0 && csv.lines().count() == 1 + eval_lines, "one row per eval line ({eval_lines}): {csv}");
    assert_eq!(std::fs::read_to_string(run_dir.join("report/runs.csv")).unwrap().lines().count(), 1 + 4);
    for (f, least) in [("curves-toy-corridor.png", 10_000), ("curves-toy-corridor.svg", 10_000), ("summary.md", 200)] {
        assert!(std::fs::metadata(run_dir.join("report").join(f)).is_ok_and(|m| m.len() > least), "{f} written");
    }

    // Run again: nothing to do, nothing started.
    let again = study(&["run"], &file, Duration::from_secs(60));
    let log = String::from_utf8_lossy(&again.stderr);
    assert_eq!(again.status.code(), Some(0), "{log}");
    assert_eq!(log.matches("finished before; skipped").count(), 2, "{log}");
    assert!(!log.contains(" started"), "{log}");

    // Another budget: refused (the finished learners would be skipped), naming both values.
    let text = std::fs::read_to_string(&file).unwrap().replace("max_env_steps = 600", "max_env_steps = 700");
    std::fs::write(&file, text).unwrap();
    let changed = study(&["run"], &file, Duration::from_secs(60));
    let log = String::from_utf8_lossy(&changed.stderr);
    assert_eq!(changed.status.code(), Some(2), "{log}");
    assert!(log.contains("study.max_env_steps was 600, is now 700") && log.contains("--run-dir"), "{log}");
    assert!(!log.contains(" started") && !log.contains("skipped"), "{log}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_study_file_is_refused_before_anything_starts_naming_the_file_and_the_allowed_values() {
    let dir = std::env::temp_dir().join(tests::unique_namespace("badstudy"));
    let _ = std::fs::remove_dir_all(&dir);
    let same = |t: String| t;
    type Case<'a> = (&'a str, &'a str, &'a str, &'a dyn Fn(String) -> String, Vec<&'a str>);
    let cases: [Case; 9] = [
        ("regime", r#"["active", "pasive"]"#, r#"["toy/corridor"]"#, &same, vec!["pasive", "active, passive, tandem, passive_same_wm, tandem_same_wm"]),
        ("task", r#"["active"]"#, r#"["dmc/cheetah_fly"]"#, &same, vec!["dmc/cheetah_fly", "dmc/cheetah_run"]),
        ("option", r#"["active", "passive,interact=ood:x"]"#, r#"["toy/corridor"]"#, &same, vec!["ood:x", "ood:T"]),
        ("order", r#"["passive", "active"]"#, r#"["toy/corridor"]"#, &same, vec!["first regime is `active`"]),
        // Two groups in one folder.
        (
            "seeds",
            r#"["active"]"#,
            r#"["toy/corridor"]"#,
            &|t: String| t.replace("seeds = [0, 1]", "seeds = [0, 0]"),
            vec!["matrix.seeds", "0 is listed twice"],
        ),
        ("tasks", r#"["active"]"#, r#"["toy/corridor", "toy/corridor"]"#, &same, vec!["matrix.tasks", "\"toy/corridor\" is listed twice"]),
        ("twice", r#"["active", "passive", "passive"]"#, r#"["toy/corridor"]"#, &same, vec!["matrix.regimes", "\"passive\" is listed twice"]),
        ("zero", r#"["active"]"#, r#"["toy/corridor"]"#, &|t: String| t.replace("max_env_steps = 600", "max_env_steps = 0"), vec!["study.max_env_steps = 0"]),
        // A set that does not load: refused before the run folder is claimed.
        (
            "set",
            r#"["active"]"#,
            r#"["toy/corridor"]"#,
            &|t: String| t.replace("learner.eval_episodes=2", "learner.eval_episodez=2"),
            vec!["study.sets", "eval_episodez"],
        ),
    ];
    for (name, regimes, tasks, edit, expect) in cases {
        let file = write_study(&dir, name, regimes, tasks);
        std::fs::write(&file, edit(std::fs::read_to_string(&file).unwrap())).unwrap();
        let out = study(&["run"], &file, Duration::from_secs(30));
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{name}: {err}");
        assert!(err.contains(&file.display().to_string()) && expect.iter().all(|e| err.contains(e)), "{name}: {err}");
        assert!(!dir.join("run").exists(), "{name}: nothing started, nothing written");
    }
    // The status of a study not run yet: its learners pending, and no folder made.
    let first = write_study(&dir, "first", r#"["active"]"#, r#"["toy/corridor"]"#);
    let out = study(&["status", "--json"], &first, Duration::from_secs(30));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && err.contains("has not run yet"), "{err}");
    let rows: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert!(rows.len() == 2 && rows.iter().all(|r| r["state"] == "pending"), "{rows:?}");
    assert!(!dir.join("run").exists(), "status writes nothing");
    // A folder that holds another study (as a run of `first` claims it).
    std::fs::create_dir_all(dir.join("run")).unwrap();
    std::fs::write(dir.join("run/study.json"), serde_json::json!({ "name": "first", "file": first }).to_string()).unwrap();
    let second = write_study(&dir, "second", r#"["active"]"#, r#"["toy/corridor"]"#);
    for command in ["run", "status"] {
        let out = study(&[command], &second, Duration::from_secs(30));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.code() == Some(2) && err.contains("holds study") && err.contains("first"), "{command}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn supervisor_json(exp: &Path) -> serde_json::Value {
    std::fs::read(exp.join("supervisor.json")).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default()
}

fn pids_of(sup: &serde_json::Value) -> Vec<u64> {
    sup["processes"].as_array().into_iter().flatten().filter_map(|p| p["pid"].as_u64()).collect()
}

fn running(pid: u64) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| !s.rsplit(')').next().is_some_and(|rest| rest.trim_start().starts_with('Z')))
}

#[test]
fn ctrl_c_stops_every_experiment_of_a_study_and_the_next_run_resumes_them() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = std::env::temp_dir().join(tests::unique_namespace("studyint"));
    let _ = std::fs::remove_dir_all(&dir);
    let file = write_study(&dir, "interrupted", r#"["active"]"#, r#"["toy/corridor"]"#);
    let text = std::fs::read_to_string(&file).unwrap().replace("max_env_steps = 600", "max_env_steps = 100000");
    std::fs::write(&file, text).unwrap();
    let exps: Vec<_> = [0, 1].map(|s| dir.join(format!("run/toy-corridor/seed{s}"))).into();
    let run = Proc::spawn("tandem study run", Command::new(bin("tandem")).args(["study", "run"]).arg(&file));
    let deadline = std::time::Instant::now() + Duration::from_secs(180);
    let learning = |e: &Path| std::fs::read_to_string(e.join("active/metrics.jsonl")).unwrap_or_default().contains("\"train\"");
    while !exps.iter().all(|e| learning(e)) {
        assert!(std::time::Instant::now() < deadline, "both experiments train: {:?}", exps.iter().map(|e| supervisor_json(e)).collect::<Vec<_>>());
        std::thread::sleep(Duration::from_millis(200));
    }
    let sups: Vec<_> = exps.iter().map(|e| supervisor_json(e)).collect();
    let pids: Vec<u64> = sups.iter().flat_map(pids_of).collect();
    assert_eq!(pids.len(), 6, "two groups of three: {sups:?}");
    run.interrupt();
    let out = run.finish(Duration::from_secs(120));
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{log}");
    assert!(pids.iter().all(|&p| !running(p)), "every process stopped: {log}");
    for sup in &sups {
        let ns = sup["namespace"].as_str().unwrap();
        let left = std::fs::read_dir("/dev/shm").unwrap().flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&format!("tandem_{ns}_"))).count();
        assert_eq!(left, 0, "shared-memory files of {ns} left");
    }
    let status = study(&["status", "--json"], &file, Duration::from_secs(30));
    let rows: Vec<serde_json::Value> = String::from_utf8_lossy(&status.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert!(rows.iter().all(|r| r["state"] == "interrupted"), "{rows:?}");

    // The next run resumes both from their checkpoints.
    let text = std::fs::read_to_string(&file).unwrap().replace("max_env_steps = 100000", "max_env_steps = 600");
    std::fs::write(&file, text).unwrap();
    let out = study(&["run"], &file, Duration::from_secs(600));
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    for e in &exps {
        let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(e.join("active/summary.json")).unwrap()).unwrap();
        assert_eq!(summary["resumed"], true, "{summary}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_learners_of_a_study_whose_supervisor_was_killed_show_as_interrupted_not_running() {
    use std::os::unix::process::ExitStatusExt;
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = std::env::temp_dir().join(tests::unique_namespace("studykill"));
    let _ = std::fs::remove_dir_all(&dir);
    let file = write_study(&dir, "killed", r#"["active", "passive"]"#, r#"["toy/corridor"]"#);
    let text = std::fs::read_to_string(&file).unwrap().replace("seeds = [0, 1]", "seeds = [0]").replace("max_env_steps = 600", "max_env_steps = 100000");
    std::fs::write(&file, text).unwrap();
    let exp = dir.join("run/toy-corridor/seed0");
    let run = Proc::spawn("tandem study run", Command::new(bin("tandem")).args(["study", "run"]).arg(&file));
    let deadline = std::time::Instant::now() + Duration::from_secs(180);
    let active_running =
        |sup: &serde_json::Value| sup["processes"].as_array().is_some_and(|p| p.iter().any(|p| p["name"] == "learner-active" && p["state"] == "running"));
    while !active_running(&supervisor_json(&exp)) {
        assert!(std::time::Instant::now() < deadline, "the Active runs: {}", supervisor_json(&exp));
        std::thread::sleep(Duration::from_millis(200));
    }
    let sup = supervisor_json(&exp);
    assert_eq!(sup["supervisor_pid"].as_u64(), Some(run.pid() as u64), "the supervisor records itself: {sup}");
    let states = |file: &Path| -> Vec<String> {
        let out = study(&["status", "--json"], file, Duration::from_secs(30));
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["state"].as_str().unwrap().to_owned())
            .collect()
    };
    assert_eq!(states(&file), ["running", "waiting"], "while the supervisor runs");

    // SIGKILL: the supervisor writes no outcome; its children stop on their own.
    let _ = Command::new("kill").args(["-KILL", &run.pid().to_string()]).status();
    let out = run.finish(Duration::from_secs(30));
    assert_eq!(out.status.signal(), Some(libc::SIGKILL), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(supervisor_json(&exp)["outcome"].is_null(), "no outcome written");
    assert_eq!(states(&file), ["interrupted", "interrupted"], "the supervisor is gone");

    // Its children stop on the SIGTERM of its death (killed here if they do not).
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while pids_of(&sup).iter().any(|&p| running(p)) && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
    }
    for p in pids_of(&sup).into_iter().filter(|&p| running(p)) {
        let _ = Command::new("kill").args(["-KILL", &p.to_string()]).status();
    }
    tests::remove_namespace_files(sup["namespace"].as_str().unwrap());
    let _ = std::fs::remove_dir_all(&dir);
}

fn cores_of(pid: u64) -> String {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:")).unwrap_or_default().trim().to_owned()
}

#[test]
fn two_studies_side_by_side_do_not_see_each_other() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = std::env::temp_dir().join(tests::unique_namespace("sidebyside"));
    let _ = std::fs::remove_dir_all(&dir);
    // The same task and seed in both: only their folders tell them apart.
    let one_seed = |name: &str, steps: u64| {
        let file = write_study(&dir.join(name), name, r#"["active"]"#, r#"["toy/corridor"]"#);
        let text = std::fs::read_to_string(&file)
            .unwrap()
            .replace("seeds = [0, 1]", "seeds = [0]")
            .replace("max_env_steps = 600", &format!("max_env_steps = {steps}"));
        std::fs::write(&file, text).unwrap();
        (file, dir.join(name).join("run/toy-corridor/seed0"))
    };
    let (left, left_exp) = one_seed("left", 100_000);
    let (right, right_exp) = one_seed("right", 600);
    let run_left = Proc::spawn("tandem study run left", Command::new(bin("tandem")).args(["study", "run"]).arg(&left));
    let deadline = std::time::Instant::now() + Duration::from_secs(180);
    while !std::fs::read_to_string(left_exp.join("active/metrics.jsonl")).unwrap_or_default().contains("\"train\"") {
        assert!(std::time::Instant::now() < deadline, "the left study trains: {}", supervisor_json(&left_exp));
        std::thread::sleep(Duration::from_millis(200));
    }
    let left_sup = supervisor_json(&left_exp);
    let left_learner = left_sup["processes"].as_array().unwrap().iter().find(|p| p["name"] == "learner-active").unwrap()["pid"].as_u64().unwrap();

    // The right study runs to its end while the left one trains on.
    let out = study(&["run"], &right, Duration::from_secs(600));
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{log}");
    assert!(pids_of(&left_sup).iter().all(|&p| running(p)), "the left study's processes kept running: {left_sup}");
    let right_sup = supervisor_json(&right_exp);
    let (ns_left, ns_right) = (left_sup["namespace"].as_str().unwrap(), right_sup["namespace"].as_str().unwrap());
    assert_ne!(ns_left, ns_right);
    // Each took cores the other did not hold: the right's learner was pinned elsewhere.
    let right_cores = log.lines().find(|l| l.contains(" started")).and_then(|l| l.split("cores=").nth(1)).unwrap_or_default().to_owned();
    let left_cores = cores_of(left_learner);
    assert!(!left_cores.is_empty() && !right_cores.contains(&left_cores), "left learner on {left_cores}, right on {right_cores}");
    // The right's dataset is its own: every step its Active took, stored once, no other's.
    let audit = Command::new(bin("buffer-server")).args(["summary", "--dataset", "active", "--run-dir"]).arg(&right_exp).output().unwrap();
    assert!(audit.status.success(), "{}", String::from_utf8_lossy(&audit.stderr));
    let audit: serde_json::Value = serde_json::from_slice(&audit.stdout).unwrap();
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(right_exp.join("active/summary.json")).unwrap()).unwrap();
    assert_eq!((audit["gaps"].as_u64(), audit["duplicates"].as_u64(), audit["sources"].clone()), (Some(0), Some(0), serde_json::json!(["a0"])), "{audit}");
    assert_eq!(audit["steps"], summary["env_steps"], "{audit} {summary}");
    let shm =
        |ns: &str| std::fs::read_dir("/dev/shm").unwrap().flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&format!("tandem_{ns}_"))).count();
    assert_eq!(shm(ns_right), 0, "the right study left no shared-memory file");
    assert!(shm(ns_left) > 0, "the left study's services are still there");

    // Ctrl-C to the left study stops it alone.
    run_left.interrupt();
    let out = run_left.finish(Duration::from_secs(120));
    assert_eq!(out.status.code(), Some(130), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(pids_of(&left_sup).iter().all(|&p| !running(p)));
    assert_eq!(shm(ns_left), 0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_point_mass_maze_study_ends_with_the_analysis_and_its_report_draws_the_paths_over_the_replay_visits() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = std::env::temp_dir().join(tests::unique_namespace("mazestudy"));
    let _ = std::fs::remove_dir_all(&dir);
    let file = write_study(&dir, "maze", r#"["active", "passive"]"#, r#"["dmc/point_mass_maze"]"#);
    let text = std::fs::read_to_string(&file).unwrap().replace("seeds = [0, 1]", "seeds = [3]").replace("max_env_steps = 600", "max_env_steps = 300");
    std::fs::write(&file, text.replace("parallel = 2\nlearner_cores = 1", "parallel = 1\nlearner_cores = 2")).unwrap();
    let out = study(&["run"], &file, Duration::from_secs(900));
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{log}");
    let exp = dir.join("run/dmc-point_mass_maze/seed3");
    assert!(exp.join("analysis/finished").exists(), "the analysis ran after the learners: {log}");
    let rows: Vec<serde_json::Value> =
        std::fs::read_to_string(exp.join("analysis/trajectories.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    for learner in ["active", "passive"] {
        let mine: Vec<_> = rows.iter().filter(|r| r["learner"] == learner).collect();
        assert!(mine.len() > 10 && mine.iter().all(|r| r["position"].as_array().map(Vec::len) == Some(2)), "{learner}: {} steps", mine.len());
    }
    // The same start for both: the lease seed is the experiment's.
    let first = |l: &str| rows.iter().find(|r| r["learner"] == l).unwrap()["position"].clone();
    assert_eq!(first("active"), first("passive"));

    let report = Command::new(bin("tandem")).arg("report").arg(dir.join("run")).output().unwrap();
    assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
    let figures = dir.join("run/report");
    for f in ["maze-dmc-point_mass_maze-seed3.png", "maze-dmc-point_mass_maze-seed3.svg", "curves-dmc-point_mass_maze.png"] {
        assert!(std::fs::metadata(figures.join(f)).is_ok_and(|m| m.len() > 10_000), "{f} written");
    }
    // The heatmap's data is the Active's whole replay buffer.
    let exported: u64 = std::fs::read_dir(figures.join("maze/dmc-point_mass_maze-seed3/replay"))
        .unwrap()
        .flatten()
        .filter_map(|e| e.file_name().to_string_lossy().rsplit_once("-len").and_then(|(_, n)| n.trim_end_matches(".npz").parse::<u64>().ok()))
        .sum();
    let audit = Command::new(bin("buffer-server")).args(["summary", "--dataset", "active", "--run-dir"]).arg(&exp).output().unwrap();
    let audit: serde_json::Value = serde_json::from_slice(&audit.stdout).unwrap();
    assert_eq!(Some(exported), audit["steps"].as_u64(), "every stored step, unfinished episodes too: {audit}");
    let _ = std::fs::remove_dir_all(&dir);
}
