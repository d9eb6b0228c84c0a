//! `tandem`: starts, watches and stops an experiment's process group (see [`supervisor`]).
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use proto::cli::ConfigArgs;

mod report;
mod slurm;
mod study;
mod supervisor;
mod view;

use supervisor::{Group, Role};

#[derive(Parser)]
#[command(name = "tandem", about = "Runs tandem experiments as supervised process groups")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Trains the Active agent online: a buffer-server, one leasing actor with learner.slots +
    /// learner.eval_slots env slots and `learner run --regime active`, started in order, restarted
    /// when they crash, stopped in reverse order at the end, on Ctrl-C or on SIGTERM. Run it again
    /// with the same --run-dir to resume from the last checkpoint.
    Active {
        /// Env id, e.g. `minatar/breakout`, `dmc/walker_walk`, `toy/corridor`.
        #[arg(long, default_value = "minatar/breakout")]
        env: String,
        /// `proprio` or `vision`.
        #[arg(long, default_value = "proprio")]
        obs: String,
        /// Stop after this many env steps (after a last evaluation).
        #[arg(long)]
        max_env_steps: Option<u64>,
        /// Run folder (default `runs/active-<env>-<unix time>`); logs in its `logs/`, the state of
        /// every process in its `supervisor.json`, the curve in `active/metrics.jsonl`.
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Restarts allowed per process before the run is stopped as failed.
        #[arg(long, default_value_t = 3)]
        max_restarts: u32,
        /// Cores the learner is pinned to (its OpenMP threads): the last N of the machine. Default:
        /// all but one (the server and the actor share the rest), at least 1.
        #[arg(long)]
        learner_cores: Option<usize>,
        #[command(flatten)]
        config: ConfigArgs,
    },
    /// Tables and figures of a study's run folder: report/evals.csv (one row per evaluation),
    /// report/runs.csv (one per learner run), curves per task (score, world-model loss on the eval
    /// trajectories, OOD ratio with the 1.35 threshold, value error; mean ± 1 std over seeds, PNG and
    /// SVG), the share of self-generated data, and report/summary.md (final scores per regime and
    /// task, and their mean normalised by the Active's).
    Report {
        /// The study's run folder (`study.run_dir`, default runs/studies/<name>).
        study_dir: PathBuf,
    },
    /// Studies: tasks × regimes × seeds from a TOML file (deploy/studies/), one supervised
    /// experiment per task and seed.
    Study {
        #[command(subcommand)]
        command: StudyCommand,
    },
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Backend {
    Local,
    Slurm,
}

#[derive(Subcommand)]
enum StudyCommand {
    /// Runs the experiments not finished yet, as many at once as `study.parallel` (default: the
    /// cores over `study.learner_cores`); an interrupted one resumes from its checkpoints. Exit
    /// code 0 all finished, 1 one failed, 130 Ctrl-C.
    Run {
        /// The study file.
        file: PathBuf,
        /// Run folder instead of the file's `study.run_dir`.
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// `local`: supervised process groups on this machine. `slurm`: each experiment as Slurm
        /// jobs (its resources from the file's `[slurm]`; the offline learners `afterok` the
        /// Active), followed here until they end.
        #[arg(long, value_enum, default_value_t = Backend::Local)]
        backend: Backend,
    },
    /// One phase of one experiment, as a Slurm job runs it (`study run --backend slurm` writes
    /// the job scripts that call it).
    #[command(hide = true)]
    Job {
        file: PathBuf,
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// `task/seedS`, e.g. `toy/corridor/seed0`.
        #[arg(long)]
        experiment: String,
        #[arg(long, value_enum)]
        phase: study::Phase,
    },
    /// One line per learner of every experiment: state (pending, running, done, interrupted,
    /// failed), env steps, updates, the last evaluation's mean return, restarts.
    Status {
        /// The study file.
        file: PathBuf,
        /// Run folder instead of the file's `study.run_dir`.
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// JSON lines instead of a table.
        #[arg(long)]
        json: bool,
    },
}

fn main() {
    proto::telemetry::init_tracing_to("info", || view::LogWriter);
    let code = match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("tandem: {e:#}");
            2
        }
    };
    std::process::exit(code);
}

fn run(cli: Cli) -> anyhow::Result<i32> {
    let mut held = None;
    let group = match cli.command {
        Command::Active { env, obs, max_env_steps, run_dir, max_restarts, learner_cores, config } => {
            active_group(&env, &obs, max_env_steps, run_dir, max_restarts, learner_cores, config)?
        }
        Command::Study { command: StudyCommand::Run { file, run_dir, backend } } => {
            let study = study::load(&file, run_dir)?;
            study.claim()?;
            let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
            let code = match backend {
                Backend::Local => runtime.block_on(study::run(study)),
                Backend::Slurm => runtime.block_on(slurm::run(study)),
            };
            runtime.shutdown_timeout(Duration::from_secs(2));
            return code;
        }
        Command::Study { command: StudyCommand::Job { file, run_dir, experiment, phase } } => {
            let study = study::load(&file, run_dir)?;
            study.claim()?;
            let e = study.experiments.iter().find(|e| e.label() == experiment).with_context(|| {
                let all: Vec<String> = study.experiments.iter().map(|e| e.label()).collect();
                format!("{}: no experiment {experiment}; it has {}", file.display(), all.join(", "))
            })?;
            // Held while the group runs: a second job on the node picks other cores.
            let claim = held.insert(supervisor::CoreClaim::take(study.learner_cores()));
            study.group(e, claim.cores.clone(), phase)?
        }
        Command::Report { study_dir } => {
            for path in report::report(&study_dir)? {
                println!("{}", path.display());
            }
            return Ok(0);
        }
        Command::Study { command: StudyCommand::Status { file, run_dir, json } } => {
            // Reads only: a study not run yet shows its learners pending, and no folder is made.
            let study = study::load(&file, run_dir)?;
            if !study.dir.exists() {
                eprintln!("tandem: study {} has not run yet (no run folder {}): every learner is pending", study.name, study.dir.display());
            } else if let Err(e) = study.check_budget() {
                eprintln!("tandem: note: {e:#}");
            }
            print_status(&study::status(&study), json);
            return Ok(0);
        }
    };
    let logs = group.run_dir.join("logs");
    let learners: Vec<String> = group.procs.iter().filter(|p| p.role == Role::Learner).map(|p| p.name.clone()).collect();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let outcome = runtime.block_on(supervisor::supervise(group));
    runtime.shutdown_timeout(Duration::from_secs(2));
    let outcome = outcome?;
    match &outcome {
        supervisor::Outcome::Finished => {
            // Each learner's summary (the last JSON line it printed), as running it alone shows it.
            for name in &learners {
                let out = std::fs::read_to_string(logs.join(format!("{name}.out"))).unwrap_or_default();
                if let Some(line) = out.lines().rev().find(|l| serde_json::from_str::<proto::files::RunSummary>(l).is_ok()) {
                    println!("{line}");
                }
            }
            tracing::info!("finished")
        }
        supervisor::Outcome::Interrupted(sig) => tracing::info!(signal = sig, "stopped by a signal"),
        supervisor::Outcome::Failed(why) => eprintln!("tandem: {why}"),
    }
    Ok(outcome.exit_code())
}

/// `tandem active`: a study of one experiment, the Active alone (one group builder for both:
/// [`study::GroupPlan`]). A namespace or run folder given with `--set` is kept; the run may be
/// open-ended (no `--max-env-steps`).
fn active_group(
    env: &str,
    obs: &str,
    max_env_steps: Option<u64>,
    run_dir: Option<PathBuf>,
    max_restarts: u32,
    learner_cores: Option<usize>,
    mut config: ConfigArgs,
) -> anyhow::Result<Group> {
    if !config.sets_key("experiment.namespace") {
        config.set_string("experiment.namespace", &format!("active-{}", std::process::id()));
    }
    if !config.sets_key("experiment.run_dir") || run_dir.is_some() {
        let unix = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
        let dir = run_dir.unwrap_or_else(|| PathBuf::from(format!("runs/active-{}-{unix}", env.replace('/', "-"))));
        config.set_string("experiment.run_dir", &dir.display().to_string());
    }
    config.set_string("actor.env", env);
    config.set_string("actor.obs", obs);
    // Checked here, before anything starts: a wrong key or value is an error naming it.
    let loaded = config.load()?;
    let run_dir = loaded.experiment.run_dir.clone();
    std::fs::create_dir_all(&run_dir).map_err(|e| anyhow::anyhow!("cannot create the run folder {}: {e}", run_dir.display()))?;
    let active = study::parse_regime(proto::regime::Regime::Active.as_str()).map_err(anyhow::Error::msg)?;
    let experiment = study::Experiment { task: env.to_owned(), seed: loaded.experiment.seed, dir: run_dir.clone(), learners: vec![active], analysis: false };
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let n = learner_cores.unwrap_or(cpus.saturating_sub(1)).clamp(1, cpus);
    let plan = study::GroupPlan { experiment, config, max_env_steps, cores: (cpus - n..cpus).collect(), max_restarts, record: None };
    let group = plan.group(study::Phase::All)?;
    tracing::info!(%env, %obs, run_dir = %run_dir.display(), namespace = %group.namespace, learner_cores = n, "active run; curve in {}/active/metrics.jsonl", run_dir.display());
    Ok(group)
}

fn print_status(rows: &[serde_json::Value], json: bool) {
    if json {
        for r in rows {
            println!("{r}");
        }
        return;
    }
    let cell = |v: &serde_json::Value| match v {
        serde_json::Value::Null => "-".to_owned(),
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Number(n) if n.is_f64() => format!("{:.3}", n.as_f64().unwrap_or(f64::NAN)),
        serde_json::Value::Number(n) => n.to_string(),
        other => other.to_string(),
    };
    // The Slurm column only for a study that was submitted to Slurm.
    let slurm = rows.iter().any(|r| !r["slurm_job"].is_null());
    let job = |r: &serde_json::Value| if slurm { format!("  {}", cell(&r["slurm_job"])) } else { String::new() };
    let head = serde_json::json!({ "slurm_job": "slurm job" });
    println!("{:<28} {:<24} {:<12} {:>10} {:>8} {:>9} {:>8}{}", "experiment", "learner", "state", "env_steps", "updates", "last_eval", "restarts", job(&head));
    for r in rows {
        println!(
            "{:<28} {:<24} {:<12} {:>10} {:>8} {:>9} {:>8}{}",
            cell(&r["experiment"]),
            cell(&r["learner"]),
            cell(&r["state"]),
            cell(&r["env_steps"]),
            cell(&r["updates"]),
            cell(&r["last_eval"]),
            cell(&r["restarts"]),
            job(r)
        );
    }
}
