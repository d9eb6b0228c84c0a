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
        #[arg(long, default_value = "0")]
        id: String,
        /// Dataset the steps are stored in.
        #[arg(long, default_value = "pipeline")]
        dataset: String,
    },
    /// Check the native libraries: prints MuJoCo's version and a free-fall self-check as JSON.
    Doctor,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run { config, id, dataset } => {
            let config = config.load()?;
            proto::telemetry::init_tracing(&config.telemetry.log);
            config.write_resolved(&config.experiment.run_dir, &format!("actor-{id}"))?;
            let metrics = actor::metrics::ActorMetrics::new();
            let server = proto::telemetry::serve_metrics(metrics.registry.clone(), config.telemetry.actor_metrics_port, "actor")?;
            server.write_address(&config.experiment.run_dir, &format!("actor-{id}"))?;
            let summary = actor::pipeline::run(&config, &id, &dataset, &metrics)?;
            println!("{}", serde_json::to_string(&summary)?);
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
