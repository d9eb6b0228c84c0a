//! The process group of one experiment, planned once for both callers: a study's experiment and
//! `tandem active` (a study of one experiment with the Active alone, whose namespace and folder the
//! user may name and whose budget may be open-ended).
//!
//! Every process gets the experiment's config as arguments, rendered once here: its own head
//! (`serve …`, `run --id …`), the config ([`ConfigArgs::to_args`]), then what the plan itself
//! fixes (an actor's slot count, the Tandem_sameWM readers), so a study's `sets` cannot undo those.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use proto::cli::ConfigArgs;
use proto::config::Config;
use proto::names::Namespace;
use proto::regime::Regime;

use super::plan::{Budget, Experiment, Phase, Study, ANALYSIS};
use crate::supervisor::{sibling, Group, ProcSpec, Ready, Role};

/// One experiment's group, before it is rendered to processes.
pub struct GroupPlan {
    /// Its task, seed, folder (the config's `experiment.run_dir`) and learners.
    pub experiment: Experiment,
    /// What every process of it loads; its `experiment.namespace` and `experiment.run_dir` are the
    /// group's.
    pub config: ConfigArgs,
    /// The Active's env steps (it stops after a last evaluation there); `None`: until stopped.
    pub max_env_steps: Option<u64>,
    /// The cores its learners are pinned to.
    pub cores: Vec<usize>,
    pub max_restarts: u32,
    /// A study's budget, recorded in each learner's finished mark; `None`: no marks.
    pub record: Option<Budget>,
}

/// A process's arguments: its head, the config, then what the plan fixes.
struct Args {
    config: Vec<String>,
}

impl Args {
    fn of(&self, head: &[&str], fixed: Vec<String>) -> Vec<String> {
        head.iter().map(|s| s.to_string()).chain(self.config.iter().cloned()).chain(fixed).collect()
    }
}

impl GroupPlan {
    /// The supervised group of the learners of `phase`: the buffer-server, actor `a0` (and one
    /// per collecting Passive), the learners. The offline phase starts only once the online one
    /// finished (it trains on the Active's data).
    pub fn group(&self, phase: Phase) -> anyhow::Result<Group> {
        let e = &self.experiment;
        if phase == Phase::Offline && !e.phase_done(Phase::Online) {
            bail!("{}: the offline learners need the Active (and its Tandems) finished first; run the online phase", e.label());
        }
        let loaded = self.config.load()?;
        let namespace = Namespace::new(&loaded.experiment.namespace)?;
        let args = Args { config: self.config.to_args() };
        let mut procs = vec![ProcSpec {
            name: "buffer-server".into(),
            role: Role::Server,
            program: sibling("buffer-server")?,
            args: args.of(&["serve"], Vec::new()),
            cores: None,
            ready: Ready::ServerAnswers,
            after: Vec::new(),
            finished_mark: None,
            finished_record: None,
        }];
        procs.extend(self.actors(&loaded, phase, &args)?);
        procs.extend(self.learners(phase, &args)?);
        Ok(Group { namespace, run_dir: e.dir.clone(), procs, max_restarts: self.max_restarts, ready_timeout: Duration::from_secs(120) })
    }

    /// Actor `a0` (the Active's dataset; train and eval slots) and one per collecting Passive.
    fn actors(&self, loaded: &Config, phase: Phase, args: &Args) -> anyhow::Result<Vec<ProcSpec>> {
        let e = &self.experiment;
        let mut actors = vec![("a0".to_owned(), loaded.learner.dataset.clone(), loaded.learner.slots + loaded.learner.eval_slots)];
        actors.extend(e.learners_of(phase).filter(|l| l.collects()).map(|l| (format!("a-{}", l.id), l.id.clone(), loaded.learner.slots)));
        actors
            .into_iter()
            .map(|(id, dataset, slots)| {
                Ok(ProcSpec {
                    name: format!("actor-{id}"),
                    role: Role::Actor,
                    program: sibling("actor")?,
                    args: args.of(&["serve", "--id", &id, "--dataset", &dataset], vec!["--set".to_owned(), format!("actor.slots={slots}")]),
                    cores: None,
                    ready: Ready::ActorRegistered(id),
                    after: Vec::new(),
                    finished_mark: None,
                    finished_record: None,
                })
            })
            .collect()
    }

    /// The Active, the Tandems beside it, then the offline learners one after the other.
    /// Learners that train at the same time (the Active and its Tandems) split the cores; the
    /// offline learners after them get them all (libtorch's OpenMP threads spin: two learners on
    /// the same cores slow each other down many times over).
    fn learners(&self, phase: Phase, args: &Args) -> anyhow::Result<Vec<ProcSpec>> {
        let (e, cores) = (&self.experiment, &self.cores);
        let readers = e.learners.iter().filter(|l| l.regime == Regime::TandemSameWm).count();
        let together = 1 + e.learners.iter().filter(|l| l.live()).count();
        let share = cores.len().div_ceil(together).max(1);
        let record = self.record.as_ref().map(serde_json::to_value).transpose()?;
        let (mut previous, mut next_share, mut out) = (None::<String>, 0, Vec::new());
        // In the offline phase the online learners are done: the supervisor skips them.
        let phase = if phase == Phase::Offline { Phase::All } else { phase };
        let ordered = e.learners_of(phase).filter(|l| l.online()).chain(e.learners_of(phase).filter(|l| !l.online()));
        for l in ordered {
            let mut head = vec!["run".to_owned(), "--id".to_owned(), l.id.clone()];
            head.extend(l.args());
            let mut fixed = Vec::new();
            if l.active_seed {
                // The Active's seed is the experiment's (it is given none of its own).
                head.extend(["--seed".to_owned(), e.seed.to_string()]);
            }
            if l.regime == Regime::Active {
                head.extend(self.max_env_steps.iter().flat_map(|n| ["--max-env-steps".to_owned(), n.to_string()]));
                if readers > 0 {
                    // Tandem_sameWM takes the Active's world model after every update.
                    fixed.extend(["--set".to_owned(), format!("learner.world_model_readers={readers}")]);
                }
            }
            let mine: Vec<usize> = if l.online() {
                next_share += 1;
                cores.iter().cycle().skip(((next_share - 1) * share) % cores.len()).take(share).copied().collect()
            } else {
                cores.to_vec()
            };
            let name = format!("learner-{}", l.id);
            std::fs::create_dir_all(e.dir.join(&l.id)).with_context(|| format!("cannot create {}", e.dir.join(&l.id).display()))?;
            let head: Vec<&str> = head.iter().map(String::as_str).collect();
            out.push(ProcSpec {
                name: name.clone(),
                role: Role::Learner,
                program: sibling("learner")?,
                args: args.of(&head, fixed),
                cores: Some(mine),
                ready: Ready::Started,
                after: if l.live() { Vec::new() } else { previous.replace(name).into_iter().collect() },
                finished_mark: record.as_ref().map(|_| e.finished_mark(&l.id)),
                finished_record: record.clone(),
            });
        }
        if e.analysis_in(phase) {
            out.push(self.analysis(out.iter().map(|p| p.name.clone()).collect(), args, record)?);
        }
        Ok(out)
    }

    /// `learner analyze` of every learner's final policy, after all of them (`after`), from the
    /// lease seed of the experiment: one episode each from the same start.
    fn analysis(&self, after: Vec<String>, args: &Args, record: Option<serde_json::Value>) -> anyhow::Result<ProcSpec> {
        let e = &self.experiment;
        let dir = e.dir.join(ANALYSIS);
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let ids: Vec<&str> = e.learners.iter().map(|l| l.id.as_str()).collect();
        let out: PathBuf = dir.join("trajectories.jsonl");
        let (ids, seed, out) = (ids.join(","), e.seed.to_string(), out.display().to_string());
        Ok(ProcSpec {
            name: "analysis".into(),
            role: Role::Learner,
            program: sibling("learner")?,
            args: args.of(&["analyze", "--learners", &ids, "--seed", &seed, "--out", &out], Vec::new()),
            cores: Some(self.cores.clone()),
            ready: Ready::Started,
            after,
            finished_mark: record.as_ref().map(|_| e.finished_mark(ANALYSIS)),
            finished_record: record,
        })
    }
}

impl Study {
    /// The supervised group of experiment `e`'s learners of `phase`, pinned to `cores`. The
    /// offline phase starts only once the online one finished (it trains on the Active's data).
    pub fn group(&self, e: &Experiment, cores: Vec<usize>, phase: Phase) -> anyhow::Result<Group> {
        let (_, config) = self.common(e)?;
        let plan = GroupPlan {
            experiment: e.clone(),
            config,
            max_env_steps: Some(self.max_env_steps),
            cores,
            max_restarts: self.max_restarts,
            record: Some(self.budget.clone()),
        };
        plan.group(phase)
    }
}
