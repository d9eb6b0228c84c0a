//! `buffer-server`: stores the steps of an experiment (see the library docs).
use std::path::PathBuf;

use clap::{Parser, Subcommand};
use proto::cli::ConfigArgs;

#[derive(Parser)]
#[command(version, about = "tandem buffer-server: durable replay for an experiment")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the experiment until Ctrl-C; then print what is stored, as JSON.
    Serve {
        #[command(flatten)]
        config: ConfigArgs,
    },
    /// Print the summary of a stored dataset as JSON (read and audited from disk).
    Summary {
        /// The experiment's run folder.
        #[arg(long)]
        run_dir: PathBuf,
        /// Dataset name.
        #[arg(long, default_value = "pipeline")]
        dataset: String,
    },
    /// Benchmarks; `bench ipc --json` compares our step stream with raw iceoryx2 and a socket.
    Bench {
        /// What to measure: `ipc`.
        what: String,
        /// Print JSON (the only format).
        #[arg(long)]
        json: bool,
        /// Seconds per measurement.
        #[arg(long, default_value_t = 0.5)]
        seconds: f64,
        /// Repetitions of each measurement; medians are reported.
        #[arg(long, default_value_t = 5)]
        rounds: usize,
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Serve { config } => {
            let config = config.load()?;
            proto::telemetry::init_tracing(&config.telemetry.log);
            config.write_resolved(&config.experiment.run_dir, "buffer-server")?;
            let metrics = buffer_server::metrics::BufferMetrics::new();
            let server = proto::telemetry::serve_metrics(metrics.registry.clone(), config.telemetry.buffer_metrics_port, "buffer-server")?;
            server.write_address(&config.experiment.run_dir, "buffer-server")?;
            let summaries = buffer_server::server::BufferServer::open(config, metrics)?.serve()?;
            println!("{}", serde_json::json!({ "datasets": summaries }));
        }
        Command::Summary { run_dir, dataset } => {
            let s = buffer_server::summary::summarize(&run_dir.join("datasets").join(&dataset))?;
            println!("{}", serde_json::to_string(&s)?);
        }
        Command::Bench { what, json: _, seconds, rounds } => match what.as_str() {
            "ipc" => {
                proto::telemetry::init_tracing("warn");
                let report = buffer_server::bench::ipc(std::time::Duration::from_secs_f64(seconds), rounds)?;
                println!("{}", serde_json::to_string_pretty(&report)?);
            }
            other => anyhow::bail!("unknown benchmark {other:?}: available: ipc"),
        },
    }
    Ok(())
}
