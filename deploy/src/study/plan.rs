//! What a study runs: its learners as proto's types, its experiments and their budget; the
//! process group of each is planned by [`super::group`] (`Study::group` is there).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use proto::cli::ConfigArgs;
use proto::names::Namespace;
use proto::regime::{Init, Interaction, Regime, UnknownName, View};
use serde::{Deserialize, Serialize};

/// One learner of an experiment: its id and what `learner run` is told, in proto's types (so a
/// study accepts exactly what `learner run` accepts); rendered to arguments at spawn.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnerPlan {
    pub id: String,
    pub regime: Regime,
    /// `view=…` (Passive regimes); `None`: the learner's default.
    pub view: Option<View>,
    /// `interact=…` (Passive): when the learner collects, into the dataset of its id, from an actor
    /// of its own.
    pub interact: Option<Interaction>,
    /// `init=…` (offline regimes).
    pub init: Option<Init>,
    /// `seed=active`: the learner takes the Active's seed (the experiment's) instead of its own,
    /// so `init=same` replays the Active exactly (the initialisation experiment's control).
    pub active_seed: bool,
}

impl LearnerPlan {
    /// Whether it collects data of its own (an actor of its own serves it).
    pub fn collects(&self) -> bool {
        self.interact.is_some_and(|i| i != Interaction::Never)
    }

    /// Tandem regimes run beside the Active (replaying each batch as it is recorded); the others
    /// start once it is done.
    pub fn live(&self) -> bool {
        matches!(self.regime, Regime::Tandem | Regime::TandemSameWm)
    }

    /// The Active and the Tandems beside it: they run while the Active's data is collected.
    pub fn online(&self) -> bool {
        self.regime == Regime::Active || self.live()
    }

    /// Its `learner run` arguments (beyond id, seed and config).
    pub fn args(&self) -> Vec<String> {
        let mut args = vec!["--regime".to_owned(), self.regime.to_string()];
        args.extend(self.view.iter().flat_map(|v| ["--view".to_owned(), v.to_string()]));
        args.extend(self.interact.iter().flat_map(|i| ["--interact".to_owned(), i.to_string()]));
        args.extend(self.init.iter().flat_map(|i| ["--init".to_owned(), i.to_string()]));
        args
    }
}

/// A regime entry of the matrix, parsed: `passive,view=second_half,interact=ood:1.35`.
pub fn parse_regime(entry: &str) -> Result<LearnerPlan, String> {
    let mut parts = entry.split(',').map(str::trim);
    let regime: Regime = parts.next().unwrap_or_default().parse().map_err(|e: UnknownName| e.to_string())?;
    let mut plan = LearnerPlan { id: regime.to_string(), regime, view: None, interact: None, init: None, active_seed: false };
    let passive = matches!(regime, Regime::Passive | Regime::PassiveSameWm);
    for option in parts {
        let (key, value) =
            option.split_once('=').ok_or_else(|| format!("option {option:?} of {entry:?}: write key=value (view=…, interact=…, init=same|mix:α)"))?;
        match key {
            "view" if passive => {
                let view: View = value.parse().map_err(|e: UnknownName| format!("{e} (in {entry:?})"))?;
                if view.overlay().is_some() {
                    return Err(format!("view {value:?} of {entry:?}: an overlay is added by interact=, not named (as in learner run)"));
                }
                plan.view = Some(view);
            }
            "interact" if regime == Regime::Passive => {
                plan.interact = Some(value.parse().map_err(|_| {
                    format!(
                        "interact {value:?} of {entry:?}: use ood:T (T ≥ 0, e.g. ood:1.35), offline:T (the imagination OOD ratio, no env interaction), fixed:N (N ≥ 1 env steps, e.g. fixed:4000) or never"
                    )
                })?)
            }
            "init" if regime.is_offline() => {
                plan.init = Some(value.parse().map_err(|_| {
                    format!("init {value:?} of {entry:?}: use same, own, or mix:α with α in [0, 1] (the Active's update-0 weights mixed with the learner's own)")
                })?)
            }
            "seed" if regime.is_offline() => {
                if value != "active" {
                    return Err(format!("seed {value:?} of {entry:?}: use seed=active (the Active's seed; without it each learner draws its own)"));
                }
                plan.active_seed = true;
            }
            _ => {
                return Err(format!(
                    "option {option:?} does not apply to {regime}: view= (passive), interact= (passive), init=same|own|mix:α and seed=active (offline regimes)"
                ))
            }
        }
        let tag: String = value.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect();
        plan.id.push('-');
        plan.id.push_str(&tag);
    }
    Ok(plan)
}

/// `[slurm]` of a study file: the resources of each job.
#[derive(Debug, Default, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resources {
    pub partition: Option<String>,
    pub cpus_per_task: Option<usize>,
    pub mem: Option<String>,
    pub time: Option<String>,
    pub gres: Option<String>,
    #[serde(default)]
    pub extra: Vec<String>,
}

impl Resources {
    pub fn check(&self) -> Result<(), String> {
        if self.cpus_per_task == Some(0) {
            return Err("cpus_per_task is at least 1".into());
        }
        if let Some(bad) = self.extra.iter().find(|a| !a.starts_with("--")) {
            return Err(format!("extra entry {bad:?}: give whole sbatch options, e.g. \"--account=rl\""));
        }
        Ok(())
    }
}

/// A study, loaded and checked.
#[derive(Debug)]
pub struct Study {
    pub name: String,
    pub dir: PathBuf,
    pub experiments: Vec<Experiment>,
    pub parallel: usize,
    pub(super) learner_cores: usize,
    pub(super) max_env_steps: u64,
    /// `study.presets` and `study.sets`.
    pub(super) config: ConfigArgs,
    pub(super) obs: String,
    pub(super) max_restarts: u32,
    /// The study file, absolute (a Slurm job reads it again).
    pub file: PathBuf,
    /// `[slurm]`: each job's resources under `--backend slurm`.
    pub slurm: Resources,
    /// Recorded in every finished mark.
    pub(super) budget: Budget,
}

/// Which learners of an experiment a group runs. Locally an experiment is one group (`All`);
/// under Slurm it is two jobs, the second `afterok` the first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Phase {
    /// Every learner: the Active and its Tandems, then the offline learners.
    All,
    /// The Active and the Tandems that run beside it.
    Online,
    /// The learners that train on the Active's data once it is done (Passive, …).
    Offline,
}

/// One (task, seed) of a study.
#[derive(Debug, Clone)]
pub struct Experiment {
    pub task: String,
    pub seed: u64,
    pub dir: PathBuf,
    pub learners: Vec<LearnerPlan>,
    /// `dmc/point_mass_maze` and `toy/maze` (proprio): once every learner is done, `learner analyze` plays each
    /// final policy from the same start, for the report's trajectory figure (the paper's toy
    /// figure).
    pub analysis: bool,
}

/// The analysis's folder in an experiment: `trajectories.jsonl` and its `finished` mark.
pub const ANALYSIS: &str = "analysis";

impl Experiment {
    pub fn label(&self) -> String {
        format!("{}/seed{}", self.task, self.seed)
    }

    pub(super) fn finished_mark(&self, learner: &str) -> PathBuf {
        self.dir.join(learner).join("finished")
    }

    /// Whether every learner finished (a study run again skips the experiment).
    pub fn done(&self) -> bool {
        self.learners.iter().all(|l| self.finished_mark(&l.id).exists()) && (!self.analysis || self.finished_mark(ANALYSIS).exists())
    }

    /// The phase the analysis runs in: the last one that has learners.
    pub(super) fn analysis_in(&self, phase: Phase) -> bool {
        let last = if self.learners.iter().any(|l| !l.online()) { Phase::Offline } else { Phase::Online };
        self.analysis && (phase == Phase::All || phase == last)
    }

    /// The learners of `phase`.
    pub fn learners_of(&self, phase: Phase) -> impl Iterator<Item = &LearnerPlan> {
        self.learners.iter().filter(move |l| match phase {
            Phase::All => true,
            Phase::Online => l.online(),
            Phase::Offline => !l.online(),
        })
    }

    /// Whether every learner of `phase` finished.
    pub fn phase_done(&self, phase: Phase) -> bool {
        self.learners_of(phase).all(|l| self.finished_mark(&l.id).exists()) && (!self.analysis_in(phase) || self.finished_mark(ANALYSIS).exists())
    }
}

/// What defines how much the learners train, beyond their regime, task and seed: recorded in each
/// finished mark, and compared when the study runs again (a finished learner is not trained again,
/// so a run under another budget would mix two budgets in one study).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    /// `study.max_env_steps`: the Active's env steps (the offline learners match its updates).
    pub max_env_steps: u64,
    /// `matrix.obs`.
    pub obs: String,
    /// `study.presets`, in order.
    pub presets: Vec<String>,
    /// `study.sets`, in order, less `telemetry.*` (where logs and metrics go changes no result).
    pub sets: Vec<String>,
}

/// The `sets` a budget holds: all but the `telemetry.` ones, trimmed.
pub(super) fn budget_sets(sets: &[String]) -> Vec<String> {
    sets.iter().map(|s| s.trim().to_owned()).filter(|s| !s.starts_with("telemetry.")).collect()
}

/// How `new` differs from `old`, one entry per field, naming the study file's key and both values;
/// empty when they are the same.
pub fn budget_changes(old: &Budget, new: &Budget) -> Vec<String> {
    let mut changes = Vec::new();
    let list = |v: &[String]| format!("{v:?}");
    if old.max_env_steps != new.max_env_steps {
        changes.push(format!("study.max_env_steps was {}, is now {}", old.max_env_steps, new.max_env_steps));
    }
    if old.obs != new.obs {
        changes.push(format!("matrix.obs was {:?}, is now {:?}", old.obs, new.obs));
    }
    if old.presets != new.presets {
        changes.push(format!("study.presets was {}, is now {}", list(&old.presets), list(&new.presets)));
    }
    if old.sets != new.sets {
        changes.push(format!("study.sets was {}, is now {} (telemetry.* aside)", list(&old.sets), list(&new.sets)));
    }
    changes
}

/// What a finished mark says of its budget: `None` for a mark from before budgets were recorded
/// (its text is the exit alone) or one that cannot be read.
pub(super) fn recorded_budget(mark: &Path) -> Option<Budget> {
    let text = std::fs::read_to_string(mark).ok()?;
    let doc: serde_json::Value = serde_json::from_str(text.trim()).ok()?;
    serde_json::from_value(doc.get("record")?.clone()).ok()
}

/// The namespace of an experiment: a hash of the study folder's absolute path, the task and seed.
pub(super) fn namespace(study_dir: &Path, e: &Experiment) -> anyhow::Result<Namespace> {
    let abs = std::path::absolute(study_dir).unwrap_or_else(|_| study_dir.to_owned());
    let key = format!("{}\n{}\n{}", abs.display(), e.task, e.seed);
    let h = proto::rng::SplitMix64::nth(key.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x1000_0000_01b3)), 1);
    Ok(Namespace::new(&format!("st-{h:016x}"))?)
}

impl Study {
    /// The Active's budget of env steps.
    pub fn max_env_steps(&self) -> u64 {
        self.max_env_steps
    }

    /// Refuses a study whose budget differs from the one its finished learners trained with: they
    /// would be skipped as finished, and the study would hold two budgets. Marks from before
    /// budgets were recorded are not compared (logged). Reads only.
    pub fn check_budget(&self) -> anyhow::Result<()> {
        let (mut differ, mut unknown) = (Vec::new(), 0);
        for e in &self.experiments {
            for id in e.learners.iter().map(|l| l.id.as_str()).chain(e.analysis.then_some(ANALYSIS)) {
                let mark = e.finished_mark(id);
                if !mark.exists() {
                    continue;
                }
                match recorded_budget(&mark) {
                    Some(old) if old != self.budget => differ.push((format!("{}/{id}", e.label()), old)),
                    Some(_) => {}
                    None => unknown += 1,
                }
            }
        }
        if unknown > 0 {
            tracing::warn!(learners = unknown, folder = %self.dir.display(), "finished before budgets were recorded in the marks: their budget is not compared");
        }
        let Some((first, old)) = differ.first() else { return Ok(()) };
        let others = match differ.len() {
            1 => String::new(),
            n => format!(" and {} other finished learner(s)", n - 1),
        };
        bail!(
            "{}: the budget differs from the one {first}{others} in {} finished with: {}. Finished learners are not trained again, so this run would mix two budgets: to train with the new budget, give the study a new run folder (`--run-dir DIR` or study.run_dir); to go on in this folder, put the old values back in the study file",
            self.file.display(),
            self.dir.display(),
            budget_changes(old, &self.budget).join("; ")
        )
    }

    /// Makes the run folder this study's, for a run that starts now: its budget checked against
    /// the finished learners' ([`Self::check_budget`]), `study.json` written if it is not there.
    pub fn claim(&self) -> anyhow::Result<()> {
        self.check_budget()?;
        let mark = self.dir.join("study.json");
        if mark.exists() {
            return Ok(());
        }
        std::fs::create_dir_all(&self.dir).with_context(|| format!("cannot create the study folder {}", self.dir.display()))?;
        std::fs::write(&mark, serde_json::to_vec_pretty(&serde_json::json!({ "name": self.name, "file": self.file }))?)
            .with_context(|| format!("cannot write {}", mark.display()))
    }

    /// The namespace of experiment `e` and the config every process of it gets: the study's
    /// presets and sets, then the experiment's own (namespace, folder, seed, task, obs).
    pub(super) fn common(&self, e: &Experiment) -> anyhow::Result<(Namespace, ConfigArgs)> {
        let ns = namespace(&self.dir, e)?;
        let mut config = self.config.clone();
        config.set_string("experiment.namespace", ns.as_str());
        config.set_string("experiment.run_dir", &e.dir.display().to_string());
        config.sets.push(format!("experiment.seed={}", e.seed));
        config.set_string("actor.env", &e.task);
        config.set_string("actor.obs", &self.obs);
        Ok((ns, config))
    }

    /// The cores each experiment's learners get.
    pub fn learner_cores(&self) -> usize {
        self.learner_cores
    }
}
