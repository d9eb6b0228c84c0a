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

mod file;
mod group;
mod plan;
mod run;
mod status;
#[cfg(test)]
mod tests;

pub use file::load;
pub use group::GroupPlan;
pub use plan::{parse_regime, Budget, Experiment, LearnerPlan, Phase, Resources, Study, ANALYSIS};
pub use run::run;
pub use status::status;
