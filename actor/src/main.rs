//! `actor`: hosts env slots and publishes their steps (see the library docs).
use clap::{Parser, Subcommand};
use proto::cli::ConfigArgs;

#[derive(Parser)]
#[command(version, about = "tandem actor: env slots publishing steps into shared memory")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the self-driven pipeline actor: a random policy on every slot, steps stored by the buffer-server.
    Run {
        #[command(flatten)]
        config: ConfigArgs,
        /// Actor name, unique within the experiment.
        #[arg(long, value_parser = proto::cli::name, default_value = "0")]
        id: String,
        /// Dataset the steps are stored in.
        #[arg(long, value_parser = proto::cli::name, default_value = "pipeline")]
        dataset: String,
    },
    /// Serve leases: slots step only for the learner that leases them (train steps stored into
    /// the dataset, eval steps never). Runs until SIGINT/SIGTERM; prints a JSON summary.
    Serve {
        #[command(flatten)]
        config: ConfigArgs,
        /// Actor name, unique within the experiment.
        #[arg(long, value_parser = proto::cli::name, default_value = "0")]
        id: String,
        /// Dataset train-mode steps are stored in.
        #[arg(long, value_parser = proto::cli::name, default_value = "active")]
        dataset: String,
    },
    /// Run episodes of one env under a policy in this process and print a JSON summary.
    Rollout {
        /// Env id, e.g. toy/corridor, minatar/breakout, dmc/cheetah_run.
        #[arg(long)]
        env: String,
        #[arg(long, value_enum, default_value = "proprio")]
        obs: ObsArg,
        /// Only `random` for now.
        #[arg(long, default_value = "random")]
        policy: String,
        /// Episodes to run (at least 1).
        #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
        episodes: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Render preset of vision frames: paper (dm_control's visuals) or fast.
        #[arg(long, default_value = "fast")]
        render: proto::config::RenderPreset,
    },
    /// Measure env steps per second (and, for simulated envs, the bare simulator loop) as JSON.
    Bench {
        #[arg(long)]
        env: String,
        #[arg(long, value_enum, default_value = "proprio")]
        obs: ObsArg,
        /// Env steps per round [default: 1000000 for MinAtar (tens of nanoseconds a step), 20000
        /// otherwise].
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        steps: Option<u64>,
        /// Rounds, each timing our env and then its baseline; the report gives their medians.
        #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..))]
        rounds: u64,
        /// Render preset of vision frames: paper (dm_control's visuals) or fast.
        #[arg(long, default_value = "fast")]
        render: proto::config::RenderPreset,
    },
    /// Check the native libraries: prints MuJoCo's version and a free-fall self-check as JSON.
    Doctor,
    /// Replay actions on a DMC or Metaworld task from a given start state: one JSON line per agent step.
    Replay {
        /// Env id, e.g. dmc/cheetah_run or metaworld/pick-place.
        #[arg(long)]
        env: String,
        /// Start state: qpos, qvel, act, qacc_warmstart, time and the task's random model fields
        /// (Metaworld: also the mocap pose, the last frame and the episode's constants).
        #[arg(long)]
        state: std::path::PathBuf,
        /// Actions: a JSON list of control vectors, as dm_control receives them.
        #[arg(long)]
        actions: std::path::PathBuf,
        /// Control steps (Metaworld: env steps) per action (DreamerV3's setting for both: 2).
        #[arg(long, default_value_t = actor::env::dmc::ACTION_REPEAT)]
        action_repeat: u32,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ObsArg {
    Proprio,
    Vision,
}

impl From<ObsArg> for proto::config::ObsMode {
    fn from(o: ObsArg) -> Self {
        match o {
            ObsArg::Proprio => Self::Proprio,
            ObsArg::Vision => Self::Vision,
        }
    }
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run { config, id, dataset } => {
            let config = config.load()?;
            let metrics = actor::metrics::ActorMetrics::new();
            let _telemetry = proto::telemetry::start(&config, &format!("actor-{id}"), metrics.registry.clone(), config.telemetry.actor_metrics_port)?;
            let summary = actor::pipeline::run(&config, &id, &dataset, &metrics, proto::transport::Stop::new())?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::Serve { config, id, dataset } => {
            let config = config.load()?;
            let metrics = actor::metrics::ActorMetrics::new();
            let _telemetry = proto::telemetry::start(&config, &format!("actor-{id}"), metrics.registry.clone(), config.telemetry.actor_metrics_port)?;
            let summary = actor::serve::serve(&config, &id, &dataset, &metrics, proto::transport::Stop::new())?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::Rollout { env, obs, policy, episodes, seed, render } => {
            anyhow::ensure!(policy == "random", "unknown policy {policy:?}: only `random` is available");
            let summary = actor::rollout::rollout(&env, obs.into(), render, episodes, seed)?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::Bench { env, obs, steps, rounds, render } => {
            let steps = steps.unwrap_or(if env.starts_with("minatar/") { 1_000_000 } else { 20_000 });
            let report = actor::rollout::bench(&env, obs.into(), render, steps, rounds as usize, 0)?;
            println!("{}", serde_json::to_string(&report)?);
        }
        Command::Replay { env, state, actions, action_repeat } => {
            let out = &mut std::io::stdout().lock();
            if env.starts_with("metaworld/") {
                actor::env::metaworld::replay::replay(&env, &state, &actions, action_repeat, out)?;
            } else {
                actor::env::dmc::replay::replay(&env, &state, &actions, action_repeat, out)?;
            }
        }
        Command::Doctor => {
            let fell = actor::physics::free_fall(100, 0.002).map_err(anyhow::Error::msg)?;
            let expected = actor::physics::expected_free_fall(100, 0.002);
            println!(
                "{}",
                serde_json::json!({
                    "mujoco_version": actor::physics::mujoco_version(),
                    "free_fall_m": fell,
                    "expected_m": expected,
                    "ok": (fell - expected).abs() < 1e-9,
                })
            );
        }
    }
    Ok(())
}
