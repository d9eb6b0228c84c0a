//! `learner`: DreamerV3 agents (see the library docs).
use clap::{Parser, Subcommand};
use proto::cli::ConfigArgs;

#[derive(Parser)]
#[command(version, about = "tandem learner: DreamerV3 on libtorch")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Check libtorch: runs a small matrix product on the device and prints a JSON report.
    Doctor {
        /// cpu, cuda or cuda:N.
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// Train an agent in a regime (paper Sec. 2.2, 5.2). `active`: lease actor slots, act, train
    /// on recorded batches at the train ratio. `passive`: train from scratch on a finished dataset
    /// of an Active run (as many updates as the Active made). `tandem`: replay the Active's
    /// recorded batches one by one, live beside it or later. `passive_same_wm`: Passive with the
    /// Active's final world model, frozen. `tandem_same_wm`: Tandem, live beside an Active started
    /// with `--set learner.world_model_readers=1`, taking its world model before every update.
    /// Every regime evaluates on `eval`
    /// leases, checkpoints and resumes from its folder; prints a JSON summary at the end or on
    /// SIGINT/SIGTERM.
    Run {
        #[command(flatten)]
        config: ConfigArgs,
        /// Learner name, unique within the experiment (also its recording's name and folder).
        #[arg(long, value_parser = proto::cli::name, default_value = "active")]
        id: String,
        /// active, passive, tandem, passive_same_wm or tandem_same_wm.
        #[arg(long, default_value = "active")]
        regime: proto::regime::Regime,
        /// Active: stop after this many env steps (default: run until interrupted).
        #[arg(long)]
        max_env_steps: Option<u64>,
        /// Offline: the Active learner's folder (default `<run_dir>/active`): its dataset,
        /// update count, recording, batch hashes and update-0 weights.
        #[arg(long)]
        from_run: Option<std::path::PathBuf>,
        /// Passive: the dataset to train on (default: the Active's `learner.dataset`).
        #[arg(long, value_parser = proto::cli::name)]
        dataset: Option<String>,
        /// Passive: its view: full, second_half ("expert"), first_half ("suboptimal"),
        /// uniform_half[:<seed>] ("mixed").
        #[arg(long, default_value = "full")]
        view: proto::regime::View,
        /// Offline: updates to run (default: as many as the Active made).
        #[arg(long)]
        max_updates: Option<u64>,
        /// Offline: `own` initial weights (own seed), `same` as the Active's update-0 weights, or
        /// `mix:α`, the paper's (1 − α)·Active + α·own (`mix:0` = `same`, `mix:1` = `own`).
        #[arg(long, default_value = "own")]
        init: learner::regime::Init,
        /// Passive: collect `learner.collect_steps` steps of its own policy into dataset `<id>`:
        /// never, fixed:<every N env steps>, ood:<OOD-ratio threshold> (checked at each evaluation;
        /// ood:0 collects at every one), offline:<imagination OOD-ratio threshold> (checked every
        /// `learner.check_every_env_steps` without env interaction).
        #[arg(long, default_value = "never")]
        interact: proto::regime::Interaction,
        /// The agent's seed (default: the experiment's for the Active; offline learners mix it
        /// with their name, so they are initialised independently).
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Time one train step of a preset on the bench input (16×64 batch of a 64×64×3 image and a
    /// 7-dim vector, 6-dim continuous action) and print the breakdown as JSON.
    Bench {
        #[arg(long, default_value = "size1m")]
        preset: String,
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Timed train steps (after one warm-up step).
        #[arg(long, default_value_t = 3)]
        steps: usize,
        /// The batch: `reference` (16×64, 64×64×3 image + 7-dim vector, 6 continuous actions) or
        /// `corridor` (8×16 of toy/corridor: a 9-dim vector, 2 discrete actions).
        #[arg(long, default_value = "reference")]
        input: String,
        /// Leave glibc malloc at its defaults (every other command keeps freed tensor memory in
        /// the process; see `learner::alloc`), to measure what that setting is worth.
        #[arg(long)]
        default_malloc: bool,
    },
    /// Lease actor slots and run episodes under the random policy (the baseline of every curve);
    /// prints a JSON summary. `--mode eval` steps are never stored; `train` ones go into `--dataset`.
    Act {
        #[command(flatten)]
        config: ConfigArgs,
        /// Learner name, unique within the experiment.
        #[arg(long, value_parser = proto::cli::name, default_value = "random")]
        id: String,
        /// Slots to lease (of one actor).
        #[arg(long, default_value_t = 1)]
        slots: u32,
        /// Episodes per slot.
        #[arg(long, default_value_t = 10)]
        episodes: u64,
        #[arg(long, value_parser = ["eval", "train"], default_value = "eval")]
        mode: String,
        /// Dataset of `train` steps (the serving actor's).
        #[arg(long, value_parser = proto::cli::name, default_value = "active")]
        dataset: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 300)]
        timeout_s: u64,
    },
    /// Per-step analysis from identical starts (paper App. B.2): the final policy of each learner
    /// plays one eval episode from the same start (a one-slot lease of seed `--seed`); writes per
    /// step the reward, the world-model loss (total and per term), the policy-input
    /// reconstruction loss and (dmc/point_mass_maze) the position as JSON lines; prints a summary.
    Analyze {
        #[command(flatten)]
        config: ConfigArgs,
        /// The learners (folders in the run folder), comma-separated, e.g. `active,tandem,passive`.
        #[arg(long, value_delimiter = ',', value_parser = proto::cli::name, required = true)]
        learners: Vec<String>,
        /// The lease seed every episode starts from.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The per-step lines (default `<run_dir>/analyze-seed<seed>.jsonl`).
        #[arg(long)]
        out: Option<std::path::PathBuf>,
        /// DMC or Metaworld: start every episode at this state (an `actor replay` state file;
        /// Metaworld's adds the mocap pose, the last frame and the episode's constants) instead of
        /// the start the seed draws.
        #[arg(long)]
        start: Option<std::path::PathBuf>,
        /// This process's learner name.
        #[arg(long, value_parser = proto::cli::name, default_value = "analyze")]
        id: String,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Bench { default_malloc: true, .. }) {
        learner::alloc::keep_freed_memory();
    }
    match cli.command {
        Command::Run { config, id, regime, max_env_steps, from_run, dataset, view, max_updates, init, interact, seed } => {
            let config = config.load()?;
            // A device this machine cannot give stops the learner before it writes or connects.
            learner::check_device(&config.learner.device).map_err(|e| anyhow::anyhow!("learner.device: {e}"))?;
            let metrics = learner::run::LearnerMetrics::new();
            let _telemetry = proto::telemetry::start(&config, &format!("learner-{id}"), metrics.registry.clone(), config.telemetry.learner_metrics_port)?;
            let opts = learner::regime::Options { regime, from_run, dataset, view, max_updates, init, interact, seed, max_env_steps };
            match learner::regime::run(&config, &id, opts, &metrics, proto::transport::Stop::new()) {
                Ok(summary) => println!("{}", serde_json::to_string(&summary)?),
                Err(learner::regime::RunError::Failed(e)) => return Err(e),
                Err(refused) => {
                    eprintln!("learner run: {refused}");
                    std::process::exit(refused.exit_code());
                }
            }
        }
        Command::Bench { preset, device, steps, input, default_malloc: _ } => {
            proto::telemetry::init_tracing("warn");
            let report = learner::bench::run(&preset, learner::check_device(&device)?, steps, &input)?;
            println!("{}", serde_json::to_string(&report)?);
        }
        Command::Analyze { config, learners, seed, out, start, id } => {
            let config = config.load()?;
            learner::check_device(&config.learner.device).map_err(|e| anyhow::anyhow!("learner.device: {e}"))?;
            proto::telemetry::init_tracing(&config.telemetry.log);
            let report = learner::analyze::run(&config, &learner::analyze::Options { id, learners, seed, out, start })?;
            println!("{}", serde_json::to_string(&report)?);
        }
        Command::Act { config, id, slots, episodes, mode, dataset, seed, timeout_s } => {
            let config = config.load()?;
            proto::telemetry::init_tracing(&config.telemetry.log);
            let ns = config.experiment.namespace();
            let transport = proto::transport::Transport::open(&ns, &proto::names::services::learner_process(&id))?;
            let mut client = learner::leasing::LeaseClient::new(&transport, &id, &config.experiment.run_dir)?;
            let mode = match mode.as_str() {
                "train" => proto::control::LeaseMode::Train { dataset },
                _ => proto::control::LeaseMode::Eval,
            };
            let mut policy = learner::episodes::RandomPolicy(proto::rng::SplitMix64::new(seed));
            let summary =
                learner::episodes::run_episodes(&transport, &mut client, &mut policy, slots, mode, episodes, seed, std::time::Duration::from_secs(timeout_s))?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::Doctor { device } => {
            proto::telemetry::init_tracing("info");
            let report = learner::doctor(&device)?;
            println!("{}", serde_json::to_string(&report)?);
            anyhow::ensure!(report.ok, "libtorch computed a wrong matrix product: {:?}", report.matmul);
        }
    }
    Ok(())
}
