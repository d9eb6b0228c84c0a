//! `learner`: DreamerV3 agents (see the library docs).
use clap::{Parser, Subcommand};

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
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    proto::telemetry::init_tracing("info");
    match cli.command {
        Command::Doctor { device } => {
            let report = learner::doctor(&device)?;
            println!("{}", serde_json::to_string(&report)?);
            anyhow::ensure!(report.ok, "libtorch computed a wrong matrix product: {:?}", report.matmul);
        }
    }
    Ok(())
}
