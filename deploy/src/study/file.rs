//! The study file: its TOML sections, read and checked whole into a [`Study`].

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::Deserialize;

use super::plan::budget_sets;
use super::*;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct File {
    pub(super) study: StudySection,
    pub(super) matrix: Matrix,
    #[serde(default)]
    pub(super) slurm: Resources,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct StudySection {
    pub(super) name: String,
    pub(super) run_dir: Option<PathBuf>,
    pub(super) max_env_steps: u64,
    pub(super) parallel: Option<usize>,
    #[serde(default = "one")]
    pub(super) learner_cores: usize,
    #[serde(default)]
    pub(super) presets: Vec<String>,
    #[serde(default)]
    pub(super) sets: Vec<String>,
    #[serde(default = "three")]
    pub(super) max_restarts: u32,
}

pub(super) fn one() -> usize {
    1
}

pub(super) fn three() -> u32 {
    3
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Matrix {
    pub(super) tasks: Vec<String>,
    #[serde(default = "proprio")]
    pub(super) obs: String,
    pub(super) regimes: Vec<String>,
    pub(super) seeds: Vec<u64>,
}

pub(super) fn proprio() -> String {
    "proprio".into()
}

/// Reads and checks a study file (its run folder `run_dir` if given, else the file's): every error
/// names the file and what to change, before anything starts.
pub fn load(path: &Path, run_dir: Option<PathBuf>) -> anyhow::Result<Study> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read the study file {}", path.display()))?;
    let file: File = toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let at = |what: String| anyhow::anyhow!("{}: {what}", path.display());
    let s = file.study;
    proto::names::check_name("study.name", &s.name).map_err(at)?;
    if s.max_env_steps == 0 {
        return Err(at("study.max_env_steps = 0: the Active would stop before its first step; give it the env steps to train for (e.g. 1500)".into()));
    }
    let m = file.matrix;
    if m.tasks.is_empty() || m.regimes.is_empty() || m.seeds.is_empty() {
        return Err(at("matrix.tasks, matrix.regimes and matrix.seeds each need at least one entry".into()));
    }
    // Two equal entries would be two groups in one folder.
    if let Some(task) = repeated(m.tasks.iter()) {
        return Err(at(format!("matrix.tasks: {task:?} is listed twice: list each task once")));
    }
    if let Some(seed) = repeated(m.seeds.iter()) {
        return Err(at(format!("matrix.seeds: {seed} is listed twice: list each seed once")));
    }
    for task in &m.tasks {
        proto::envs::spec(task).map_err(|e| at(format!("matrix.tasks: {e}")))?;
    }
    if !["proprio", "vision"].contains(&m.obs.as_str()) {
        return Err(at(format!("matrix.obs {:?}: use proprio or vision", m.obs)));
    }
    let learners: Vec<LearnerPlan> =
        m.regimes.iter().map(|r| parse_regime(r).map_err(|e| at(format!("matrix.regimes: {e}")))).collect::<anyhow::Result<_>>()?;
    for (i, l) in learners.iter().enumerate() {
        if let Some(first) = learners[..i].iter().position(|k| k.id == l.id) {
            let (a, b) = (&m.regimes[first], &m.regimes[i]);
            let entries = if a == b { format!("{a:?} is listed twice") } else { format!("{a:?} and {b:?} are the same learner") };
            return Err(at(format!("matrix.regimes: {entries} (learner id {}, one folder): list each regime once", l.id)));
        }
    }
    let active = |l: &LearnerPlan| l.regime == proto::regime::Regime::Active;
    if !learners.first().is_some_and(active) || learners.iter().skip(1).any(active) {
        return Err(at("matrix.regimes: the first regime is `active` (the others train on its data), and only the first".into()));
    }
    let dir = run_dir.or(s.run_dir).unwrap_or_else(|| PathBuf::from("runs/studies").join(&s.name));
    check_folder(&dir, &s.name, path)?;
    let config = proto::cli::ConfigArgs { config: None, presets: s.presets.clone(), sets: s.sets.clone() };
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let learner_cores = s.learner_cores.clamp(1, cpus);
    let parallel = s.parallel.unwrap_or(cpus / learner_cores).max(1);
    let mut experiments = Vec::new();
    for task in &m.tasks {
        for &seed in &m.seeds {
            let dir = dir.join(task.replace('/', "-")).join(format!("seed{seed}"));
            let analysis = ["dmc/point_mass_maze", "toy/maze"].contains(&task.as_str()) && m.obs == "proprio";
            experiments.push(Experiment { task: task.clone(), seed, dir, learners: learners.clone(), analysis });
        }
    }
    let file_abs = std::path::absolute(path).unwrap_or_else(|_| path.to_owned());
    file.slurm.check().map_err(|e| at(format!("slurm: {e}")))?;
    let budget = Budget { max_env_steps: s.max_env_steps, obs: m.obs.clone(), presets: s.presets.clone(), sets: budget_sets(&s.sets) };
    let study = Study {
        name: s.name,
        dir,
        experiments,
        parallel,
        learner_cores,
        max_env_steps: s.max_env_steps,
        config,
        obs: m.obs,
        max_restarts: s.max_restarts,
        file: file_abs,
        slurm: file.slurm,
        budget,
    };
    // The config of every process of every experiment must load, before anything is written.
    for e in &study.experiments {
        let (_, config) = study.common(e)?;
        config.load().map_err(|err| at(format!("study.presets / study.sets ({}): {err:#}", e.label())))?;
    }
    Ok(study)
}

/// The first entry that comes again.
pub(super) fn repeated<T: PartialEq + Copy>(entries: impl Iterator<Item = T>) -> Option<T> {
    let mut seen = Vec::new();
    for x in entries {
        if seen.contains(&x) {
            return Some(x);
        }
        seen.push(x);
    }
    None
}

/// Refuses `dir` where it holds another study (`study.json` names it). Reads only.
pub(super) fn check_folder(dir: &Path, name: &str, file: &Path) -> anyhow::Result<()> {
    let mark = dir.join("study.json");
    if let Ok(text) = std::fs::read_to_string(&mark) {
        let held: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
        if held["name"] != name {
            bail!("{}: the run folder {} holds study {} : give this study another name or study.run_dir", file.display(), dir.display(), held["name"]);
        }
    }
    Ok(())
}
