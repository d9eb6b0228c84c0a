//! Studies: a matrix of tasks × regimes × seeds in one TOML file, run as supervised experiments.
//!
//! ```toml
//! [study]
//! name = "corridor-cpu"          # the run folder is runs/studies/<name> unless `run_dir` says
//! max_env_steps = 1500           # the Active's budget; offline learners match its updates
//! parallel = 2                   # experiments at once (default: cores / learner_cores)
//! learner_cores = 1              # cores each experiment's learners are pinned to
//! presets = ["quickstart"]       # config presets of every process
//! sets = ["learner.eval_every_env_steps=500"]
//!
//! [matrix]
//! tasks = ["toy/corridor"]
//! obs = "proprio"
//! regimes = ["active", "tandem", "passive", "passive,interact=ood:1.35"]
//! seeds = [0, 1]
//! ```
//!
//! One experiment per (task, seed): a buffer-server, a leasing actor, and the learners of the
//! regimes one after the other (the Active first; the others train on its data). A regime is
//! `active`, `tandem`, `tandem_same_wm`, `passive` or `passive_same_wm`, with options after commas,
//! each read by the same parser as `learner run`'s flag ([`proto::regime`]):
//! `view=full|second_half|first_half|uniform_half[:seed]|with_overlay:<dataset>` (Passive regimes),
//! `interact=ood:T|offline:T|fixed:N|never` (Passive, which then gets an actor of its own; `ood:0`
//! collects at every evaluation), `init=same|own|mix:α` (offline learners: the Active's update-0
//! weights, or (1 − α) of them plus α of the learner's own), `seed=active` (offline learners: the Active's seed instead of their own; with `init=same` the
//! exact replay that controls the initialisation experiment). An experiment whose
//! learners all finished is skipped; an interrupted one resumes (its learners from their
//! checkpoints). Each experiment has its own namespace, derived from the study's folder, so two
//! studies on one machine never see each other.
//!
//! A study file is checked whole (every experiment's config resolved) before anything is written;
//! the run folder is claimed (`study.json`) only by a run that will start. Each learner's finished
//! mark records its [`Budget`]: a later run whose file gives another budget is refused, since the
//! finished learners would be skipped and the study would mix two budgets.
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use proto::names::Namespace;
use proto::regime::{Init, Interaction, Regime, UnknownName, View};
use serde::{Deserialize, Serialize};
use tokio::signal::unix::{signal, SignalKind};

use crate::supervisor::{self, sibling, Group, Outcome, ProcSpec, Ready, Role};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    study: StudySection,
    matrix: Matrix,
    #[serde(default)]
    slurm: crate::slurm::Resources,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct StudySection {
    name: String,
    run_dir: Option<PathBuf>,
    max_env_steps: u64,
    parallel: Option<usize>,
    #[serde(default = "one")]
    learner_cores: usize,
    #[serde(default)]
    presets: Vec<String>,
    #[serde(default)]
    sets: Vec<String>,
    #[serde(default = "three")]
    max_restarts: u32,
}

fn one() -> usize {
    1
}

fn three() -> u32 {
    3
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Matrix {
    tasks: Vec<String>,
    #[serde(default = "proprio")]
    obs: String,
    regimes: Vec<String>,
    seeds: Vec<u64>,
}

fn proprio() -> String {
    "proprio".into()
}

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

/// A study, loaded and checked.
#[derive(Debug)]
pub struct Study {
    pub name: String,
    pub dir: PathBuf,
    pub experiments: Vec<Experiment>,
    pub parallel: usize,
    learner_cores: usize,
    max_env_steps: u64,
    config: Vec<String>,
    obs: String,
    max_restarts: u32,
    /// The study file, absolute (a Slurm job reads it again).
    pub file: PathBuf,
    /// `[slurm]`: each job's resources under `--backend slurm`.
    pub slurm: crate::slurm::Resources,
    /// Recorded in every finished mark.
    budget: Budget,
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

    fn finished_mark(&self, learner: &str) -> PathBuf {
        self.dir.join(learner).join("finished")
    }

    /// Whether every learner finished (a study run again skips the experiment).
    pub fn done(&self) -> bool {
        self.learners.iter().all(|l| self.finished_mark(&l.id).exists()) && (!self.analysis || self.finished_mark(ANALYSIS).exists())
    }

    /// The phase the analysis runs in: the last one that has learners.
    fn analysis_in(&self, phase: Phase) -> bool {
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
    if learners.first().is_none_or(|l| l.id != "active") || learners.iter().skip(1).any(|l| l.id == "active") {
        return Err(at("matrix.regimes: the first regime is `active` (the others train on its data), and only the first".into()));
    }
    let dir = run_dir.or(s.run_dir).unwrap_or_else(|| PathBuf::from("runs/studies").join(&s.name));
    check_folder(&dir, &s.name, path)?;
    let mut config = Vec::new();
    for p in &s.presets {
        config.extend(["--preset".to_owned(), p.clone()]);
    }
    for set in &s.sets {
        config.extend(["--set".to_owned(), set.clone()]);
    }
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
        let (_, common) = study.common(e)?;
        load_config(&common).map_err(|err| at(format!("study.presets / study.sets ({}): {err:#}", e.label())))?;
    }
    Ok(study)
}

/// The first entry that comes again.
fn repeated<T: PartialEq + Copy>(entries: impl Iterator<Item = T>) -> Option<T> {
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
fn check_folder(dir: &Path, name: &str, file: &Path) -> anyhow::Result<()> {
    let mark = dir.join("study.json");
    if let Ok(text) = std::fs::read_to_string(&mark) {
        let held: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
        if held["name"] != name {
            bail!("{}: the run folder {} holds study {} : give this study another name or study.run_dir", file.display(), dir.display(), held["name"]);
        }
    }
    Ok(())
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
fn budget_sets(sets: &[String]) -> Vec<String> {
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
fn recorded_budget(mark: &Path) -> Option<Budget> {
    let text = std::fs::read_to_string(mark).ok()?;
    let doc: serde_json::Value = serde_json::from_str(text.trim()).ok()?;
    serde_json::from_value(doc.get("record")?.clone()).ok()
}

/// The namespace of an experiment: a hash of the study folder's absolute path, the task and seed.
fn namespace(study_dir: &Path, e: &Experiment) -> anyhow::Result<Namespace> {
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

    /// The namespace of experiment `e` and the config arguments every process of it gets.
    fn common(&self, e: &Experiment) -> anyhow::Result<(Namespace, Vec<String>)> {
        let ns = namespace(&self.dir, e)?;
        let mut common = self.config.clone();
        for set in [
            format!("experiment.namespace=\"{ns}\""),
            format!("experiment.run_dir=\"{}\"", e.dir.display()),
            format!("experiment.seed={}", e.seed),
            format!("actor.env=\"{}\"", e.task),
            format!("actor.obs=\"{}\"", self.obs),
        ] {
            common.extend(["--set".to_owned(), set]);
        }
        Ok((ns, common))
    }

    /// The cores each experiment's learners get.
    pub fn learner_cores(&self) -> usize {
        self.learner_cores
    }

    /// The supervised group of experiment `e`'s learners of `phase`, pinned to `cores`. The
    /// offline phase starts only once the online one finished (it trains on the Active's data).
    pub fn group(&self, e: &Experiment, cores: Vec<usize>, phase: Phase) -> anyhow::Result<Group> {
        if phase == Phase::Offline && !e.phase_done(Phase::Online) {
            bail!("{}: the offline learners need the Active (and its Tandems) finished first; run the online phase", e.label());
        }
        let (ns, common) = self.common(e)?;
        let loaded = load_config(&common)?;
        let with = |head: Vec<String>| -> Vec<String> { head.into_iter().chain(common.iter().cloned()).collect() };
        let server = ProcSpec {
            name: "buffer-server".into(),
            role: Role::Server,
            program: sibling("buffer-server")?,
            args: with(strings(&["serve"])),
            cores: None,
            ready: Ready::ServerAnswers,
            after: Vec::new(),
            finished_mark: None,
            finished_record: None,
        };
        let mut procs = vec![server];
        procs.extend(actors(e, &loaded, phase, &with)?);
        procs.extend(self.learners(e, &cores, phase, &with)?);
        Ok(Group { namespace: ns, run_dir: e.dir.clone(), procs, max_restarts: self.max_restarts, ready_timeout: Duration::from_secs(120) })
    }

    /// The Active, the Tandems beside it, then the offline learners one after the other.
    /// Learners that train at the same time (the Active and its Tandems) split `cores`; the
    /// offline learners after them get them all (libtorch's OpenMP threads spin: two learners on
    /// the same cores slow each other down many times over).
    fn learners(&self, e: &Experiment, cores: &[usize], phase: Phase, with: &dyn Fn(Vec<String>) -> Vec<String>) -> anyhow::Result<Vec<ProcSpec>> {
        let readers = e.learners.iter().filter(|l| l.regime == Regime::TandemSameWm).count();
        let together = 1 + e.learners.iter().filter(|l| l.live()).count();
        let share = cores.len().div_ceil(together).max(1);
        let (mut previous, mut next_share, mut out) = (None::<String>, 0, Vec::new());
        // In the offline phase the online learners are done: the supervisor skips them.
        let phase = if phase == Phase::Offline { Phase::All } else { phase };
        let ordered = e.learners_of(phase).filter(|l| l.online()).chain(e.learners_of(phase).filter(|l| !l.online()));
        for l in ordered {
            let mut head = strings(&["run", "--id", &l.id]);
            head.extend(l.args());
            let beside = l.online();
            if l.active_seed {
                // The Active's seed is the experiment's (it is given none of its own).
                head.extend(["--seed".to_owned(), e.seed.to_string()]);
            }
            if l.regime == Regime::Active {
                head.extend(["--max-env-steps".to_owned(), self.max_env_steps.to_string()]);
                if readers > 0 {
                    // Tandem_sameWM takes the Active's world model after every update.
                    head.extend(["--set".to_owned(), format!("learner.world_model_readers={readers}")]);
                }
            }
            let mine: Vec<usize> = if beside {
                next_share += 1;
                cores.iter().cycle().skip(((next_share - 1) * share) % cores.len()).take(share).copied().collect()
            } else {
                cores.to_vec()
            };
            let name = format!("learner-{}", l.id);
            std::fs::create_dir_all(e.dir.join(&l.id)).with_context(|| format!("cannot create {}", e.dir.join(&l.id).display()))?;
            out.push(ProcSpec {
                name: name.clone(),
                role: Role::Learner,
                program: sibling("learner")?,
                args: with(head),
                cores: Some(mine),
                ready: Ready::Started,
                after: if l.live() { Vec::new() } else { previous.replace(name).into_iter().collect() },
                finished_mark: Some(e.finished_mark(&l.id)),
                finished_record: Some(serde_json::to_value(&self.budget)?),
            });
        }
        if e.analysis_in(phase) {
            out.push(analysis(e, cores, out.iter().map(|p| p.name.clone()).collect(), with, serde_json::to_value(&self.budget)?)?);
        }
        Ok(out)
    }
}

/// `learner analyze` of every learner's final policy, after all of them (`after`), from the lease
/// seed of the experiment: one episode each from the same start.
fn analysis(
    e: &Experiment,
    cores: &[usize],
    after: Vec<String>,
    with: &dyn Fn(Vec<String>) -> Vec<String>,
    budget: serde_json::Value,
) -> anyhow::Result<ProcSpec> {
    let dir = e.dir.join(ANALYSIS);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let ids: Vec<&str> = e.learners.iter().map(|l| l.id.as_str()).collect();
    let out = dir.join("trajectories.jsonl").display().to_string();
    let head = strings(&["analyze", "--learners", &ids.join(","), "--seed", &e.seed.to_string(), "--out", &out]);
    Ok(ProcSpec {
        name: "analysis".into(),
        role: Role::Learner,
        program: sibling("learner")?,
        args: with(head),
        cores: Some(cores.to_vec()),
        ready: Ready::Started,
        after,
        finished_mark: Some(e.finished_mark(ANALYSIS)),
        finished_record: Some(budget),
    })
}

/// Actor `a0` (the Active's dataset; train and eval slots) and one per collecting Passive.
fn actors(e: &Experiment, loaded: &proto::config::Config, phase: Phase, with: &dyn Fn(Vec<String>) -> Vec<String>) -> anyhow::Result<Vec<ProcSpec>> {
    let mut actors = vec![("a0".to_owned(), loaded.learner.dataset.clone(), loaded.learner.slots + loaded.learner.eval_slots)];
    actors.extend(e.learners_of(phase).filter(|l| l.collects()).map(|l| (format!("a-{}", l.id), l.id.clone(), loaded.learner.slots)));
    actors
        .into_iter()
        .map(|(id, dataset, slots)| {
            Ok(ProcSpec {
                name: format!("actor-{id}"),
                role: Role::Actor,
                program: sibling("actor")?,
                args: with(strings(&["serve", "--id", &id, "--dataset", &dataset, "--set", &format!("actor.slots={slots}")])),
                cores: None,
                ready: Ready::ActorRegistered(id),
                after: Vec::new(),
                finished_mark: None,
                finished_record: None,
            })
        })
        .collect()
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

fn load_config(args: &[String]) -> anyhow::Result<proto::config::Config> {
    let (mut presets, mut sets) = (Vec::new(), Vec::new());
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match (a.as_str(), it.next()) {
            ("--preset", Some(p)) => presets.push(p.clone()),
            ("--set", Some(s)) => sets.push(s.clone()),
            _ => {}
        }
    }
    Ok(proto::cli::ConfigArgs { config: None, presets, sets }.load()?)
}

/// Runs every experiment not done yet, `parallel` at once, each on cores of its own. Returns the
/// exit code: 0 all done, 1 one failed (the others ran to their end), 130/143 interrupted.
pub async fn run(study: Study) -> anyhow::Result<i32> {
    let total = study.experiments.len();
    let todo: Vec<Experiment> = study.experiments.iter().filter(|e| !e.done()).cloned().collect();
    for e in study.experiments.iter().filter(|e| e.done()) {
        tracing::info!(experiment = %e.label(), "finished before; skipped");
    }
    tracing::info!(study = %study.name, experiments = total, to_run = todo.len(), parallel = study.parallel, folder = %study.dir.display(), "study");
    let (mut sigint, mut sigterm) = (signal(SignalKind::interrupt())?, signal(SignalKind::terminate())?);
    let mut tally = Tally { total, done: total - todo.len(), failed: 0, interrupted: None, spent: Vec::new(), started: Instant::now() };
    let mut queue = todo.into_iter();
    let mut running = tokio::task::JoinSet::new();
    // The experiments now running, for the progress lines.
    let mut active: Vec<Experiment> = Vec::new();
    let mut shown = crate::view::Shown::new(total, study.max_env_steps);
    let mut progress = tokio::time::interval(shown.every());
    progress.tick().await;
    loop {
        while tally.interrupted.is_none() && running.len() < study.parallel {
            let Some(e) = queue.next() else { break };
            // Cores no other experiment holds, of this study or another on the machine.
            let claim = supervisor::CoreClaim::take(study.learner_cores);
            let group = study.group(&e, claim.cores.clone(), Phase::All)?;
            tracing::info!(experiment = %e.label(), folder = %e.dir.display(), cores = ?claim.cores, "started");
            let t0 = Instant::now();
            active.push(e.clone());
            running.spawn(async move {
                let outcome = supervisor::supervise(group).await;
                drop(claim);
                (e, t0, outcome)
            });
        }
        // A Ctrl-C reaches every running experiment's supervisor too; here it stops new starts.
        let joined = tokio::select! {
            joined = running.join_next() => match joined {
                Some(joined) => joined,
                None => break,
            },
            _ = sigint.recv() => {
                tally.interrupted.get_or_insert(libc::SIGINT);
                continue;
            }
            _ = sigterm.recv() => {
                tally.interrupted.get_or_insert(libc::SIGTERM);
                continue;
            }
            _ = progress.tick() => {
                let eta = eta(&tally.spent, queue.len() + running.len(), study.parallel);
                shown.show(&active, tally.done, tally.failed, tally.started.elapsed().as_secs(), eta);
                continue;
            }
        };
        let (e, t0, outcome) = joined.context("an experiment's task failed")?;
        active.retain(|a| a.dir != e.dir);
        tally.record(&e, t0, outcome, queue.len() + running.len(), study.parallel);
    }
    shown.show(&[], tally.done, tally.failed, tally.started.elapsed().as_secs(), Some(0));
    shown.finish();
    Ok(tally.exit_code())
}

/// What a study run has come to so far.
struct Tally {
    total: usize,
    done: usize,
    failed: usize,
    interrupted: Option<i32>,
    /// Seconds of each experiment this run finished, for the ETA.
    spent: Vec<f64>,
    started: Instant,
}

impl Tally {
    /// Counts how experiment `e` (started at `t0`) ended and logs it, with an ETA for the `left`.
    fn record(&mut self, e: &Experiment, t0: Instant, outcome: anyhow::Result<Outcome>, left: usize, parallel: usize) {
        match outcome {
            Ok(Outcome::Finished) => {
                self.done += 1;
                self.spent.push(t0.elapsed().as_secs_f64());
            }
            Ok(Outcome::Interrupted(sig)) => self.interrupted = Some(sig),
            Ok(Outcome::Failed(why)) => {
                self.failed += 1;
                tracing::error!(experiment = %e.label(), %why, "failed");
            }
            Err(err) => {
                self.failed += 1;
                tracing::error!(experiment = %e.label(), error = %err, "could not run");
            }
        }
        let eta = eta(&self.spent, left, parallel).map_or("unknown".to_owned(), |s| format!("{s}s"));
        let (done, failed, of, elapsed_s) = (self.done, self.failed, self.total, self.started.elapsed().as_secs());
        tracing::info!(experiment = %e.label(), seconds = t0.elapsed().as_secs(), done, failed, of, %eta, elapsed_s, "ended");
    }

    /// 0 all done, 1 one failed (the others ran to their end), 128 + signal when interrupted.
    fn exit_code(&self) -> i32 {
        match (self.interrupted, self.failed) {
            (Some(sig), _) => 128 + sig,
            (None, 0) => 0,
            _ => 1,
        }
    }
}

/// Seconds left: the mean time of the experiments this run finished, times the rounds of
/// `parallel` the `left` ones take; `None` before one finished.
fn eta(spent: &[f64], left: usize, parallel: usize) -> Option<u64> {
    let mean = spent.iter().sum::<f64>() / spent.len() as f64;
    (!spent.is_empty()).then(|| (mean * left.div_ceil(parallel.max(1)) as f64) as u64)
}

/// One line per learner of every experiment: its state and progress, from the run folders.
pub fn status(study: &Study) -> Vec<serde_json::Value> {
    let mut rows = Vec::new();
    let jobs = crate::slurm::latest_jobs(study);
    for e in &study.experiments {
        let sup: serde_json::Value = std::fs::read(e.dir.join("supervisor.json")).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default();
        for l in &e.learners {
            let proc = sup["processes"].as_array().and_then(|p| p.iter().find(|p| p["name"] == format!("learner-{}", l.id)).cloned()).unwrap_or_default();
            let metrics = std::fs::read_to_string(e.dir.join(&l.id).join("metrics.jsonl")).unwrap_or_default();
            let last_train =
                metrics.lines().rev().filter_map(|m| serde_json::from_str::<serde_json::Value>(m).ok()).find(|m| m["kind"] == "train").unwrap_or_default();
            let last_eval =
                metrics.lines().rev().filter_map(|m| serde_json::from_str::<serde_json::Value>(m).ok()).find(|m| m["kind"] == "eval").unwrap_or_default();
            // A finished learner's own summary has the final counts (train lines come every
            // log_every_updates updates).
            let (env_steps, updates) = match proto::files::RunSummary::read(&e.dir.join(&l.id)) {
                Some(s) => (serde_json::json!(s.env_steps), serde_json::json!(s.updates)),
                None => (last_train["env_steps"].clone(), last_train["updates"].clone()),
            };
            let state = learner_state(e.finished_mark(&l.id).exists(), &sup, &proc);
            rows.push(serde_json::json!({
                "experiment": e.label(),
                "task": e.task,
                "seed": e.seed,
                "learner": l.id,
                "state": state,
                "env_steps": env_steps,
                "updates": updates,
                "last_eval": last_eval["return_mean"].clone(),
                "restarts": proc["restarts"],
                "slurm_job": jobs.get(&(e.label(), crate::slurm::phase_name(if l.online() { Phase::Online } else { Phase::Offline }).to_owned())),
            }));
        }
    }
    rows
}

/// A learner's state for `study status`, from its finished mark, its group's `supervisor.json`
/// (`sup`) and its line there (`proc`): `done` once it finished; `pending` where no group ran it;
/// the state its supervisor recorded while that supervisor runs; `interrupted` once it ended
/// without finishing the learner, or died before it could record its end (killed with SIGKILL,
/// the machine rebooted): see [`supervisor_alive`].
fn learner_state(finished: bool, sup: &serde_json::Value, proc: &serde_json::Value) -> String {
    if finished {
        return "done".to_owned();
    }
    match (proc["state"].as_str(), sup["outcome"].is_null()) {
        (Some(s), true) if supervisor_alive(sup) => s.to_owned(),
        (Some(_), _) | (None, false) => "interrupted".to_owned(),
        (None, true) => "pending".to_owned(),
    }
}

/// Whether the supervisor that wrote `sup` still runs: its recorded pid is alive and (where
/// recorded) started when it did, so a later process given the same pid does not count. A
/// supervisor on another host (a Slurm job's node) cannot be checked from here: its record is
/// trusted. A file from before the supervisor recorded itself: alive while one of its recorded
/// processes is (they stop with their supervisor).
fn supervisor_alive(sup: &serde_json::Value) -> bool {
    if sup["host"].as_str().is_some_and(|h| h != supervisor::host_name()) {
        return true;
    }
    let alive = |pid: u64| u32::try_from(pid).is_ok_and(supervisor::pid_alive);
    match sup["supervisor_pid"].as_u64() {
        Some(pid) => {
            alive(pid) && sup["supervisor_start"].as_u64().is_none_or(|start| u32::try_from(pid).ok().and_then(supervisor::process_start) == Some(start))
        }
        None => sup["processes"].as_array().into_iter().flatten().filter_map(|p| p["pid"].as_u64()).any(alive),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let (file, run) =
            study_file("typed", |t| t.replace(r#"["active", "passive"]"#, r#"["active", "passive,interact=ood:0", "passive,view=uniform_half:3"]"#));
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
        let sup = |pid: u32, start: Option<u64>, host: String| serde_json::json!({ "supervisor_pid": pid, "supervisor_start": start, "host": host, "processes": [], "outcome": null });
        let running = serde_json::json!({ "name": "learner-active", "pid": me, "state": "running" });
        let here = supervisor::host_name();
        let start = supervisor::process_start(me);
        assert!(start.is_some());
        assert_eq!(learner_state(false, &sup(me, start, here.clone()), &running), "running");
        assert_eq!(learner_state(false, &sup(dead, None, here.clone()), &running), "interrupted", "a supervisor killed before it wrote its outcome");
        assert_eq!(learner_state(false, &sup(me, start.map(|s| s + 1), here.clone()), &running), "interrupted", "its pid given to another process");
        assert_eq!(learner_state(false, &sup(dead, None, format!("{here}-elsewhere")), &running), "running", "another host's record is trusted");
        assert_eq!(learner_state(true, &sup(dead, None, here.clone()), &running), "done");
        assert_eq!(learner_state(false, &serde_json::Value::Null, &serde_json::Value::Null), "pending");
        let ended = serde_json::json!({ "supervisor_pid": me, "outcome": { "interrupted_by_signal": 2 } });
        assert_eq!(learner_state(false, &ended, &running), "interrupted");
        // A file from before the supervisor recorded itself: its processes tell.
        let old = |pid: u32| serde_json::json!({ "processes": [{ "name": "learner-active", "pid": pid, "state": "running" }], "outcome": null });
        assert_eq!(learner_state(false, &old(me), &running), "running");
        assert_eq!(learner_state(false, &old(dead), &running), "interrupted");
    }
}
