use std::path::{Path, PathBuf};

use proto::regime::View;

use super::file::*;
use super::plan::*;
use super::status::*;
use crate::supervisor;
use crate::supervisor::status::{ProcessLine, StatusFile};

#[test]
fn every_study_file_that_ships_loads_and_names_hosted_tasks() {
    let studies = Path::new(env!("CARGO_MANIFEST_DIR")).join("studies");
    let mut files: Vec<PathBuf> =
        std::fs::read_dir(&studies).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|x| x == "toml")).collect();
    files.sort();
    assert!(files.iter().any(|f| f.ends_with("paper-metaworld.toml")), "{files:?}");
    for file in files {
        let dir = std::env::temp_dir().join(format!("tandem-study-files-{}-{}", std::process::id(), file.file_stem().unwrap().to_string_lossy()));
        let study = load(&file, Some(dir.clone())).unwrap_or_else(|e| panic!("{}: {e:#}", file.display()));
        assert!(!study.experiments.is_empty(), "{}", file.display());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[test]
fn regimes_parse_into_learner_ids_and_arguments_and_bad_ones_say_what_is_allowed() {
    let p = parse_regime("passive,view=second_half,interact=ood:1.35").unwrap();
    assert_eq!(p.id, "passive-second_half-ood_1_35");
    assert_eq!(p.args(), ["--regime", "passive", "--view", "second_half", "--interact", "ood:1.35"]);
    assert!(p.collects() && !p.live());
    let off = parse_regime("passive,interact=offline:1.02").unwrap();
    assert_eq!((off.id.as_str(), off.collects()), ("passive-offline_1_02", true));
    assert_eq!(off.args(), ["--regime", "passive", "--interact", "offline:1.02"]);
    let t = parse_regime("tandem,init=same").unwrap();
    assert_eq!((t.id.as_str(), t.live(), t.collects()), ("tandem-same", true, false));
    let m = parse_regime("passive,init=mix:0.1").unwrap();
    assert_eq!(m.id, "passive-mix_0_1");
    let c = parse_regime("tandem,init=mix:0,seed=active").unwrap();
    assert_eq!((c.id.as_str(), c.active_seed, m.active_seed), ("tandem-mix_0-active", true, false));
    for bad in ["tandem,seed=7", "active,seed=active"] {
        assert!(parse_regime(bad).unwrap_err().contains("seed"), "{bad}");
    }
    assert_eq!(m.args(), ["--regime", "passive", "--init", "mix:0.1"]);
    assert_eq!(parse_regime("active").unwrap().args(), ["--regime", "active"]);
    // What `learner run` accepts, a study accepts: ood:0 (a collection at every evaluation),
    // a seeded uniform half, never.
    let every = parse_regime("passive,interact=ood:0").unwrap();
    assert_eq!((every.id.as_str(), every.collects()), ("passive-ood_0", true));
    assert_eq!(every.args(), ["--regime", "passive", "--interact", "ood:0"]);
    let seeded = parse_regime("passive,view=uniform_half:3").unwrap();
    assert_eq!((seeded.id.as_str(), seeded.view.clone()), ("passive-uniform_half_3", Some(View::UniformHalf { seed: Some(3) })));
    assert_eq!(seeded.args(), ["--regime", "passive", "--view", "uniform_half:3"]);
    assert!(!parse_regime("passive,interact=never").unwrap().collects());
    for (bad, says) in [
        ("pasive", "active, passive, tandem"),
        ("active,init=same", "does not apply to active"),
        ("tandem,view=full", "does not apply to tandem"),
        ("passive,interact=fixed:0", "fixed:N"),
        ("passive,interact=offline:x", "offline:T"),
        ("passive,interact=ood:-1", "T ≥ 0"),
        ("passive,view=uniform_half:x", "uniform_half[:<seed>]"),
        ("passive_same_wm,view=with_overlay:x", "not named"),
        ("passive,view=half", "second_half"),
        ("passive,view", "key=value"),
        ("passive,init=mix:2", "mix:α"),
        ("tandem,init=half", "mix:α"),
    ] {
        let err = parse_regime(bad).unwrap_err();
        assert!(err.contains(says), "{bad}: {err}");
    }
}

#[test]
fn experiments_of_two_study_folders_never_share_a_namespace() {
    let e = |task: &str, seed| Experiment { task: task.into(), seed, dir: PathBuf::new(), learners: Vec::new(), analysis: false };
    let a = namespace(Path::new("/tmp/study-a"), &e("toy/corridor", 0)).unwrap();
    assert_eq!(a, namespace(Path::new("/tmp/study-a"), &e("toy/corridor", 0)).unwrap(), "stable: a resumed study finds its own");
    for other in [
        namespace(Path::new("/tmp/study-b"), &e("toy/corridor", 0)).unwrap(),
        namespace(Path::new("/tmp/study-a"), &e("toy/corridor", 1)).unwrap(),
        namespace(Path::new("/tmp/study-a"), &e("dmc/cheetah_run", 0)).unwrap(),
    ] {
        assert_ne!(a, other);
    }
}

/// A study file in a fresh folder of its own (`tag`), its run folder `<folder>/run`; `edit`
/// changes its text.
fn study_file(tag: &str, edit: impl Fn(String) -> String) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("tandem-study-unit-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let text = r#"[study]
name = "unit"
max_env_steps = 600
presets = ["ci"]
sets = ["learner.eval_every_env_steps=300", "telemetry.log=\"info\""]

[matrix]
tasks = ["toy/corridor"]
regimes = ["active", "passive"]
seeds = [0, 1]
"#;
    let file = dir.join("study.toml");
    std::fs::write(&file, edit(text.to_owned())).unwrap();
    (file, dir.join("run"))
}

fn load_err(tag: &str, edit: impl Fn(String) -> String) -> String {
    let (file, run) = study_file(tag, edit);
    let err = format!("{:#}", load(&file, Some(run.clone())).unwrap_err());
    assert!(err.contains(&file.display().to_string()), "{err}");
    assert!(!run.exists(), "{tag}: a refused study makes no folder");
    let _ = std::fs::remove_dir_all(file.parent().unwrap());
    err
}

#[test]
fn a_study_file_takes_what_learner_run_takes_ood_0_and_a_seeded_uniform_half_included() {
    let (file, run) = study_file("typed", |t| t.replace(r#"["active", "passive"]"#, r#"["active", "passive,interact=ood:0", "passive,view=uniform_half:3"]"#));
    let study = load(&file, Some(run)).unwrap();
    let ids: Vec<&str> = study.experiments[0].learners.iter().map(|l| l.id.as_str()).collect();
    assert_eq!(ids, ["active", "passive-ood_0", "passive-uniform_half_3"]);
    let _ = std::fs::remove_dir_all(file.parent().unwrap());
}

#[test]
fn a_seed_task_or_regime_listed_twice_is_refused_naming_the_field_and_the_entry() {
    let err = load_err("seeds", |t| t.replace("seeds = [0, 1]", "seeds = [0, 0]"));
    assert!(err.contains("matrix.seeds: 0 is listed twice"), "{err}");
    let err = load_err("seeds3", |t| t.replace("seeds = [0, 1]", "seeds = [4, 1, 4]"));
    assert!(err.contains("matrix.seeds: 4 is listed twice"), "{err}");
    let err = load_err("tasks", |t| t.replace(r#"tasks = ["toy/corridor"]"#, r#"tasks = ["toy/corridor", "toy/corridor"]"#));
    assert!(err.contains(r#"matrix.tasks: "toy/corridor" is listed twice"#), "{err}");
    let err = load_err("regimes", |t| t.replace(r#"["active", "passive"]"#, r#"["active", "passive", "passive"]"#));
    assert!(err.contains(r#"matrix.regimes: "passive" is listed twice (learner id passive"#), "{err}");
    let err = load_err("regimes-same-id", |t| t.replace(r#"["active", "passive"]"#, r#"["active", "passive,view=full", "passive, view=full"]"#));
    assert!(err.contains(r#"matrix.regimes: "passive,view=full" and "passive, view=full" are the same learner (learner id passive-full"#), "{err}");
    let err = load_err("actives", |t| t.replace(r#"["active", "passive"]"#, r#"["active", "active"]"#));
    assert!(err.contains(r#"matrix.regimes: "active" is listed twice"#), "{err}");
}

#[test]
fn max_env_steps_zero_is_refused_naming_the_field() {
    let err = load_err("zero", |t| t.replace("max_env_steps = 600", "max_env_steps = 0"));
    assert!(err.contains("study.max_env_steps = 0"), "{err}");
}

#[test]
fn loading_writes_nothing_and_a_bad_set_is_refused_before_any_folder_is_made() {
    let err = load_err("badset", |t| t.replace("learner.eval_every_env_steps=300", "learner.eval_every_env_stepz=300"));
    assert!(err.contains("study.presets / study.sets (toy/corridor/seed0)") && err.contains("eval_every_env_stepz"), "{err}");
    let (file, run) = study_file("good", |t| t);
    let study = load(&file, Some(run.clone())).unwrap();
    assert!(!run.exists(), "loading alone (as `status` does) makes no folder");
    study.claim().unwrap();
    assert!(run.join("study.json").exists(), "a run claims the folder");
    let _ = std::fs::remove_dir_all(file.parent().unwrap());
}

#[test]
fn budget_changes_name_each_field_with_its_old_and_new_value() {
    let old = Budget { max_env_steps: 0, obs: "proprio".into(), presets: vec!["ci".into()], sets: vec!["learner.lr=0.001".into()] };
    assert!(budget_changes(&old, &old.clone()).is_empty());
    let new = Budget { max_env_steps: 1500, ..old.clone() };
    assert_eq!(budget_changes(&old, &new), ["study.max_env_steps was 0, is now 1500"]);
    let new = Budget { obs: "vision".into(), presets: vec![], sets: vec!["learner.lr=0.002".into()], ..old.clone() };
    let changes = budget_changes(&old, &new);
    assert_eq!(changes.len(), 3, "{changes:?}");
    assert!(changes[0].contains(r#"matrix.obs was "proprio", is now "vision""#), "{changes:?}");
    assert!(changes[1].contains(r#"study.presets was ["ci"], is now []"#), "{changes:?}");
    assert!(changes[2].contains(r#"study.sets was ["learner.lr=0.001"], is now ["learner.lr=0.002"]"#), "{changes:?}");
    // Where logs go is no part of a budget.
    assert_eq!(budget_sets(&[" telemetry.log=\"debug\"".into(), "learner.lr=0.001 ".into()]), ["learner.lr=0.001"]);
}

#[test]
fn a_run_whose_budget_differs_from_its_finished_learners_is_refused_naming_both_values() {
    let (file, run) = study_file("budget", |t| t);
    let study = load(&file, Some(run.clone())).unwrap();
    let e = &study.experiments[1];
    std::fs::create_dir_all(e.dir.join("active")).unwrap();
    // A mark from before budgets were recorded is not compared.
    std::fs::write(e.finished_mark("active"), "exit code 0\n").unwrap();
    study.check_budget().unwrap();
    // The mark the supervisor writes, with the budget it trained with.
    let mark = |b: &Budget| format!("{}\n", serde_json::json!({ "exit": "exit code 0", "record": b }));
    std::fs::write(e.finished_mark("active"), mark(&study.budget)).unwrap();
    study.check_budget().unwrap();
    study.claim().unwrap();
    let zero = Budget { max_env_steps: 0, ..study.budget.clone() };
    std::fs::write(e.finished_mark("active"), mark(&zero)).unwrap();
    let err = format!("{:#}", study.claim().unwrap_err());
    assert!(err.contains("toy/corridor/seed1/active") && err.contains("study.max_env_steps was 0, is now 600"), "{err}");
    assert!(err.contains("--run-dir") && err.contains(&file.display().to_string()), "{err}");
    // Where telemetry goes may change.
    let moved = study_file("budget-telemetry", |t| t.replace(r#""telemetry.log=\"info\"""#, r#""telemetry.log=\"debug\"""#)).0;
    let moved = load(&moved, Some(run.clone())).unwrap();
    std::fs::write(e.finished_mark("active"), mark(&study.budget)).unwrap();
    moved.check_budget().unwrap();
    let _ = std::fs::remove_dir_all(file.parent().unwrap());
    let _ = std::fs::remove_dir_all(moved.file.parent().unwrap());
}

#[test]
fn a_learner_of_a_supervisor_that_is_gone_is_interrupted_not_running() {
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let dead = child.id();
    child.wait().unwrap();
    assert!(!supervisor::pid_alive(dead));
    let me = std::process::id();
    assert!(supervisor::pid_alive(me));
    // Read as the supervisor's files are: through the typed file, older versions included.
    let file = |v: serde_json::Value| -> StatusFile { serde_json::from_value(v).unwrap() };
    let sup = |pid: u32, start: Option<u64>, host: String| {
        file(serde_json::json!({ "supervisor_pid": pid, "supervisor_start": start, "host": host, "processes": [], "outcome": null }))
    };
    let running: ProcessLine = serde_json::from_value(serde_json::json!({ "name": "learner-active", "pid": me, "state": "running" })).unwrap();
    let running = Some(&running);
    let here = supervisor::host_name();
    let start = supervisor::process_start(me);
    assert!(start.is_some());
    assert_eq!(learner_state(false, &sup(me, start, here.clone()), running), "running");
    assert_eq!(learner_state(false, &sup(dead, None, here.clone()), running), "interrupted", "a supervisor killed before it wrote its outcome");
    assert_eq!(learner_state(false, &sup(me, start.map(|s| s + 1), here.clone()), running), "interrupted", "its pid given to another process");
    assert_eq!(learner_state(false, &sup(dead, None, format!("{here}-elsewhere")), running), "running", "another host's record is trusted");
    assert_eq!(learner_state(true, &sup(dead, None, here.clone()), running), "done");
    assert_eq!(learner_state(false, &StatusFile::default(), None), "pending");
    // An outcome from before outcomes carried the exit code.
    let ended = file(serde_json::json!({ "supervisor_pid": me, "outcome": { "interrupted_by_signal": 2 } }));
    assert_eq!(learner_state(false, &ended, running), "interrupted");
    // A file from before the supervisor recorded itself: its processes tell.
    let old = |pid: u32| file(serde_json::json!({ "processes": [{ "name": "learner-active", "pid": pid, "state": "running" }], "outcome": null }));
    assert_eq!(learner_state(false, &old(me), running), "running");
    assert_eq!(learner_state(false, &old(dead), running), "interrupted");
}

#[test]
fn the_supervisor_s_status_file_reads_back_what_it_wrote() {
    let dir = std::env::temp_dir().join(format!("tandem-status-file-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let line = ProcessLine {
        name: "learner-active".into(),
        role: Some(supervisor::Role::Learner),
        pid: Some(7),
        state: supervisor::State::Restarting,
        restarts: 2,
        last_exit: Some("exit code 1".into()),
    };
    let written = StatusFile {
        namespace: "ns".into(),
        run_dir: dir.clone(),
        supervisor_pid: Some(1),
        supervisor_start: Some(2),
        host: Some("h".into()),
        processes: vec![line],
        outcome: Some((&supervisor::Outcome::Failed("learner-active exited".into())).into()),
    };
    written.write(&dir).unwrap();
    assert_eq!(StatusFile::read(&dir), Some(written.clone()));
    let text: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join(supervisor::status::FILE)).unwrap()).unwrap();
    assert_eq!(text["processes"][0]["state"], "restarting", "{text}");
    assert_eq!(text["outcome"], serde_json::json!({ "failed": "learner-active exited", "exit_code": 1 }));
    let _ = std::fs::remove_dir_all(&dir);
}
