//! `bridge`: carries an experiment's actors on another host to its buffer-server (see the library
//! docs).
use std::path::PathBuf;
use std::time::Duration;

use bridge::home::{Home, HomeOptions};
use bridge::remote::{Remote, RemoteOptions};
use bridge::BridgeError;
use clap::{Parser, Subcommand};
use proto::cli::ConfigArgs;

#[derive(Parser)]
#[command(version, about = "tandem bridge: actors on another host reach the buffer-server and learners over Zenoh")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// On the buffer-server's host: accept remote hosts' links and stand in for their actors.
    Listen {
        #[command(flatten)]
        config: ConfigArgs,
        /// Where to listen, tcp/<address>:<port>: an address of this host (no wildcard by default).
        #[arg(long, value_name = "ENDPOINT")]
        listen: String,
        /// Allow a wildcard listen address (tcp/0.0.0.0:…, tcp/[::]:…).
        #[arg(long)]
        allow_any_address: bool,
        #[command(flatten)]
        link: LinkArgs,
    },
    /// On the actors' host: link to `bridge listen` and stand in for the buffer-server here.
    Connect {
        #[command(flatten)]
        config: ConfigArgs,
        /// The home bridge, tcp/<address>:<port>.
        #[arg(long, value_name = "ENDPOINT")]
        connect: String,
        /// This host's name in the link (the rule of actor ids).
        #[arg(long, value_parser = proto::cli::name)]
        host: String,
        /// Stop when no link could be made for this long.
        #[arg(long, default_value_t = 120.0)]
        give_up_after_s: f64,
        #[command(flatten)]
        link: LinkArgs,
    },
    /// Benchmarks between two hosts (see `deploy/bridge-bench`).
    Bench {
        #[command(subcommand)]
        what: bridge::bench::BenchCommand,
    },
}

#[derive(clap::Args)]
struct LinkArgs {
    /// A file whose first line is the shared key (at least 16 characters); both halves need the
    /// same. Without it, any host that reaches the address can link.
    #[arg(long, value_name = "FILE")]
    key_file: Option<PathBuf>,
    /// A half silent this long is taken for gone (the link is closed and made again).
    #[arg(long, default_value_t = 3000)]
    link_timeout_ms: u64,
    /// Prometheus port on 127.0.0.1 (0: any free one; the address is written to the run folder).
    #[arg(long, default_value_t = 0)]
    metrics_port: u16,
}

impl LinkArgs {
    fn key(&self) -> Result<Option<String>, BridgeError> {
        Ok(self.key_file.as_deref().map(bridge::session::read_key).transpose()?)
    }
}

fn main() {
    proto::telemetry::init_tracing("info");
    let cli = Cli::parse();
    if let Err(e) = run(cli.command) {
        tracing::error!("{e:#}");
        eprintln!("bridge: {e:#}");
        let refused = e.downcast_ref::<BridgeError>().is_some_and(|e| matches!(e, BridgeError::Refused(_) | BridgeError::Session(_)));
        std::process::exit(if refused { proto::cli::EXIT_REFUSED } else { 1 });
    }
}

fn run(command: Command) -> anyhow::Result<()> {
    let stop = proto::transport::Stop::new();
    match command {
        Command::Listen { config, listen, allow_any_address, link } => {
            let config = config.load()?;
            let opts = HomeOptions { listen, allow_any_address, key: link.key()?, link_timeout: Duration::from_millis(link.link_timeout_ms) };
            let mut home = Home::open(&config, &opts, stop)?;
            let _telemetry = proto::telemetry::start(&config, "bridge-home", home.metrics.registry.clone(), link.metrics_port)?;
            let result = home.run();
            println!("{}", serde_json::to_string(&home.metrics.summary())?);
            Ok(result?)
        }
        Command::Connect { config, connect, host, give_up_after_s, link } => {
            let config = config.load()?;
            let opts = RemoteOptions {
                connect,
                host,
                key: link.key()?,
                link_timeout: Duration::from_millis(link.link_timeout_ms),
                give_up_after: Duration::from_secs_f64(give_up_after_s),
            };
            let mut remote = Remote::new(&config, opts, stop)?;
            let process = format!("bridge-{}", remote.host());
            let _telemetry = proto::telemetry::start(&config, &process, remote.metrics.registry.clone(), link.metrics_port)?;
            let result = remote.run();
            println!("{}", serde_json::to_string(&remote.metrics.summary())?);
            Ok(result?)
        }
        Command::Bench { what } => bridge::bench::run(what),
    }
}
