//! `tandem report STUDY_DIR`: a study's results as tidy tables and paper-style figures.
//!
//! - `report/evals.csv`: one row per evaluation of every learner: study, task, seed, learner,
//!   regime, then every key of the learner's `eval` lines (score, world-model losses on the eval
//!   trajectories, OOD ratio, value and its error, …), one column per key.
//! - `report/runs.csv`: one row per learner run: its summary (env steps, updates, final score,
//!   collections and the share of self-generated data in what it trained on) and, for a learner
//!   with a trigger, its decisions: how many, the env steps of actor time they took (`ood:T`: the
//!   deciding evaluations' episodes; `offline:T`: none) and an offline check's mean seconds.
//! - `report/calibration.{png,svg,md}` (from `deploy/report.py`): the imagination OOD ratio
//!   against the OOD ratio at every evaluation, and the offline threshold matched to `ood:1.35`.
//! - `report/maze-<task>-seed<S>.{png,svg}` (from `deploy/report.py`), for each `dmc/point_mass_maze`
//!   (proprio) or `toy/maze` experiment: each final learner's path from the same start over the
//!   Active's replay visits, and the world model's loss along it (the paper's toy figures).
//! - Figures and the Markdown summary come from `deploy/report.py` (matplotlib, the project's venv).
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::Context;
use proto::files::{MetricsLine, RunInfo, RunSummary};
use proto::regime::Regime;

/// One learner's folder in a study: `<study>/<task>/seed<S>/<learner>/`.
struct Run {
    task: String,
    seed: String,
    learner: String,
    regime: Regime,
    dir: PathBuf,
}

fn runs(study_dir: &Path) -> anyhow::Result<Vec<Run>> {
    let mut out = Vec::new();
    let read = |d: &Path| -> anyhow::Result<Vec<PathBuf>> {
        let mut v: Vec<PathBuf> =
            std::fs::read_dir(d).with_context(|| format!("cannot read {}", d.display()))?.flatten().map(|e| e.path()).filter(|p| p.is_dir()).collect();
        v.sort();
        Ok(v)
    };
    for task_dir in read(study_dir)? {
        for seed_dir in read(&task_dir)?.into_iter().filter(|d| d.file_name().is_some_and(|n| n.to_string_lossy().starts_with("seed"))) {
            for dir in read(&seed_dir)? {
                let Some(info) = RunInfo::read(&dir).map_err(anyhow::Error::msg)? else { continue };
                let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                out.push(Run { task: info.env, seed: name(&seed_dir).trim_start_matches("seed").to_owned(), learner: name(&dir), regime: info.regime, dir });
            }
        }
    }
    Ok(out)
}

fn csv_cell(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::Null => String::new(),
        serde_json::Value::String(s) if s.contains([',', '"', '\n']) => format!("\"{}\"", s.replace('"', "\"\"")),
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

fn write_csv(path: &Path, header: &[String], rows: &[Vec<String>]) -> anyhow::Result<()> {
    let mut text = header.join(",");
    text.push('\n');
    for r in rows {
        text.push_str(&r.join(","));
        text.push('\n');
    }
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

/// What a triggered learner's decisions cost: their number, the env steps of actor time they took
/// (`ood:T`: every episode of each deciding evaluation; `offline:T`: none) and the mean seconds of
/// an offline check. Empty cells for a learner without a trigger.
fn decisions(dir: &Path) -> [String; 3] {
    let lines = MetricsLine::read_all(dir);
    // The last evaluation decides nothing (the learner stops after it; older learners tagged it).
    let last_eval = lines.iter().rposition(|l| l.as_eval().is_some());
    let deciding = |i: usize, l: &MetricsLine| match l {
        MetricsLine::Eval(e) => e.decision.as_ref().is_some_and(|d| d.decided_by.is_some()) && Some(i) != last_eval,
        MetricsLine::Check(_) => true,
        _ => false,
    };
    let deciding: Vec<&MetricsLine> = lines.iter().enumerate().filter(|(i, l)| deciding(*i, l)).map(|(_, l)| l).collect();
    if deciding.is_empty() {
        return Default::default();
    }
    let steps: f64 = deciding.iter().filter_map(|l| l.as_eval()).map(|e| e.episodes as f64 * e.length_mean).sum();
    let checks: Vec<f64> = deciding.iter().filter_map(|l| l.as_check()?.imagination.as_ref().map(|i| i.imag_seconds)).collect();
    let mean = if checks.is_empty() { String::new() } else { format!("{:.4}", checks.iter().sum::<f64>() / checks.len() as f64) };
    [deciding.len().to_string(), format!("{}", steps.round() as u64), mean]
}

/// For each experiment with an analysis (`dmc/point_mass_maze` proprio, `toy/maze`): its
/// trajectories and the Active's replay buffer as `.npz` episodes (`buffer-server export`), in
/// `report/maze/<task>-seed<S>/`, for the figure of each final agent's path over the buffer's
/// visitation counts (report.py tells the two envs apart by the trajectories' `position` or
/// `cell` key).
fn maze_inputs(study_dir: &Path, out: &Path) -> anyhow::Result<()> {
    let server = crate::supervisor::sibling("buffer-server")?;
    for seed_dir in
        std::fs::read_dir(study_dir)?.flatten().filter(|t| t.path().is_dir()).flat_map(|t| std::fs::read_dir(t.path()).into_iter().flatten().flatten())
    {
        let trajectories = seed_dir.path().join(crate::study::ANALYSIS).join("trajectories.jsonl");
        if !trajectories.exists() || !seed_dir.path().join(crate::study::ANALYSIS).join("finished").exists() {
            continue;
        }
        let task_dir = seed_dir.path().parent().map(Path::to_owned).unwrap_or_default();
        let name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let dest = out.join("maze").join(format!("{}-{}", name(&task_dir), name(&seed_dir.path())));
        let replay = dest.join("replay");
        let _ = std::fs::remove_dir_all(&replay);
        std::fs::create_dir_all(&replay).with_context(|| format!("cannot create {}", replay.display()))?;
        std::fs::copy(&trajectories, dest.join("trajectories.jsonl")).with_context(|| format!("cannot copy {}", trajectories.display()))?;
        // The Active's dataset, as the experiment's server resolved its config.
        let resolved = seed_dir.path().join("config.buffer-server.resolved.toml");
        let dataset = proto::config::load(Some(&resolved), &[], &[]).map_or_else(|_| proto::config::LearnerConfig::default().dataset, |c| c.learner.dataset);
        let export = std::process::Command::new(&server)
            .args(["export", "--include-unfinished", "--dataset", dataset.as_str(), "--run-dir"])
            .arg(seed_dir.path())
            .arg("--out")
            .arg(&replay)
            .output()
            .with_context(|| format!("cannot run {}", server.display()))?;
        anyhow::ensure!(
            export.status.success(),
            "buffer-server export of {}'s Active dataset failed: {}",
            seed_dir.path().display(),
            String::from_utf8_lossy(&export.stderr).trim()
        );
    }
    Ok(())
}

/// Writes the tables, then runs `deploy/report.py` for the figures and the summary. Returns the
/// paths written.
pub fn report(study_dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let study: serde_json::Value = std::fs::read(study_dir.join("study.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .with_context(|| format!("{} holds no study.json: give the run folder of a study (`tandem study run` writes it)", study_dir.display()))?;
    let name = study["name"].as_str().unwrap_or_default().to_owned();
    let runs = runs(study_dir)?;
    anyhow::ensure!(!runs.is_empty(), "{}: no learner has run in this study yet", study_dir.display());
    let out = study_dir.join("report");
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;

    let mut evals = Vec::new();
    let mut keys = BTreeSet::new();
    for r in &runs {
        for line in MetricsLine::read_all(&r.dir).into_iter().filter(|l| l.as_eval().is_some()) {
            // The typed line's own keys, one column each (`kind` is the same in every row).
            let line = serde_json::to_value(&line)?;
            keys.extend(line.as_object().into_iter().flat_map(|o| o.keys().filter(|k| *k != "kind").cloned()));
            evals.push((r, line));
        }
    }
    let keys: Vec<String> = keys.into_iter().collect();
    let fixed = ["study", "task", "seed", "learner", "regime"].map(String::from);
    let header: Vec<String> = fixed.iter().cloned().chain(keys.iter().cloned()).collect();
    let rows: Vec<Vec<String>> = evals
        .iter()
        .map(|(r, line)| {
            [name.clone(), r.task.clone(), r.seed.clone(), r.learner.clone(), r.regime.to_string()]
                .into_iter()
                .chain(keys.iter().map(|k| csv_cell(&line[k])))
                .collect()
        })
        .collect();
    let evals_csv = out.join("evals.csv");
    write_csv(&evals_csv, &header, &rows)?;

    // The Active's stored steps per (task, seed): the data every offline learner starts from.
    let active_steps = |task: &str, seed: &str| {
        runs.iter().find(|r| r.task == task && r.seed == seed && r.regime == Regime::Active).and_then(|r| RunSummary::read(&r.dir)).map(|s| s.env_steps)
    };
    let summary_keys = ["env_steps", "updates", "final_eval", "collections", "self_generated_steps", "resumed", "seconds"];
    let decision_keys = ["decisions", "decision_env_steps", "check_seconds_mean"];
    let header: Vec<String> = fixed
        .iter()
        .cloned()
        .chain(summary_keys.iter().map(|k| k.to_string()))
        .chain(["self_generated_pct".to_owned()])
        .chain(decision_keys.iter().map(|k| k.to_string()))
        .collect();
    let mut rows = Vec::new();
    for r in &runs {
        let Some(summary) = RunSummary::read(&r.dir) else { continue };
        let own = summary.self_generated_steps;
        let s = serde_json::to_value(&summary)?;
        let pct = active_steps(&r.task, &r.seed).filter(|_| r.regime != Regime::Active).map(|a| 100.0 * own as f64 / (a + own).max(1) as f64);
        let mut row: Vec<String> = vec![name.clone(), r.task.clone(), r.seed.clone(), r.learner.clone(), r.regime.to_string()];
        row.extend(summary_keys.iter().map(|k| csv_cell(&s[*k])));
        row.push(pct.map_or(String::new(), |p| format!("{p:.2}")));
        row.extend(decisions(&r.dir));
        rows.push(row);
    }
    let runs_csv = out.join("runs.csv");
    write_csv(&runs_csv, &header, &rows)?;

    maze_inputs(study_dir, &out)?;

    let root = crate::supervisor::repository_root()?;
    let python = root.join(".deps/venv/bin/python");
    anyhow::ensure!(python.exists(), "{} is missing: run deploy/bootstrap (it installs the venv the figures are drawn with)", python.display());
    let status = std::process::Command::new(&python)
        .arg(root.join("deploy/report.py"))
        .arg(&out)
        .status()
        .with_context(|| format!("cannot run {}", python.display()))?;
    anyhow::ensure!(status.success(), "deploy/report.py failed ({status}) on {}", out.display());
    let mut written: Vec<PathBuf> = std::fs::read_dir(&out)?.flatten().map(|e| e.path()).collect();
    written.sort();
    Ok(written)
}
