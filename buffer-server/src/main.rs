//! `buffer-server`: stores the steps of an experiment (see the library docs).
use std::path::{Path, PathBuf};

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
    /// Print the summary of a stored dataset as JSON (read and audited from disk). Exits 3 when
    /// the data is damaged (a bad stretch inside a segment, or fewer steps than meta.json counted);
    /// a torn tail (a write that never finished) is reported, not an error.
    Summary {
        /// The experiment's run folder.
        #[arg(long)]
        run_dir: PathBuf,
        /// Dataset name.
        #[arg(long, value_parser = proto::cli::name, default_value = "pipeline")]
        dataset: String,
    },
    /// Export a dataset's episodes as `.npz` files with DreamerV3's replay keys, or as a Minari
    /// dataset (`--format minari`: `<out>/tandem/<env>/<dataset>-v0/`, which
    /// `minari.load_dataset` finds with `MINARI_DATASETS_PATH=<out>`).
    Export {
        #[arg(long)]
        run_dir: PathBuf,
        #[arg(long, value_parser = proto::cli::name, default_value = "pipeline")]
        dataset: String,
        /// Folder for the .npz files, or the Minari datasets root (created).
        #[arg(long)]
        out: PathBuf,
        /// Also the episodes still running at the dataset's end (`…-unfinished-len<N>.npz`;
        /// npz only: a Minari episode ends terminated or truncated).
        #[arg(long)]
        include_unfinished: bool,
        /// `npz` (one file per episode) or `minari` (HDF5, through the venv's minari 0.5.4).
        #[arg(long, default_value = "npz", value_parser = ["npz", "minari"])]
        format: String,
    },
    /// Import `.npz` episodes (DreamerV3 replay keys), or a Minari dataset (`--format minari`), as
    /// a new dataset.
    Import {
        #[arg(long)]
        run_dir: PathBuf,
        /// Name of the new dataset.
        #[arg(long, value_parser = proto::cli::name)]
        dataset: String,
        /// Folder holding the .npz files; for Minari, the dataset's folder (or its `data/`), or
        /// its id under `MINARI_DATASETS_PATH`.
        #[arg(long)]
        from: PathBuf,
        /// `npz` or `minari`.
        #[arg(long, default_value = "npz", value_parser = ["npz", "minari"])]
        format: String,
        /// Env id the episodes come from, e.g. dmc/cheetah_run: the files must hold its
        /// observations and actions.
        #[arg(long)]
        env: String,
        /// `discrete:N` or `continuous:DIM[:LOW:HIGH]` (default box [-1, 1]); optional, and if
        /// given it must be the env's action space (a check on what you expect).
        #[arg(long)]
        action: Option<String>,
    },
    /// Benchmarks: `bench ipc` compares our step stream with raw iceoryx2 and a socket;
    /// `bench ingest` compares the server's ingest of image steps with a subscriber that
    /// stores each payload; `bench store` compares cutting image batches with memcpy and
    /// sizes stored steps; `bench open` times opening a dataset of `--open-steps` image
    /// steps with and without its segment index files (1M steps: 12 GB in the temp folder);
    /// `bench` runs ingest, store and open and prints the targets together.
    Bench {
        /// What to measure: `targets` (default: ingest + store + open), `ingest`, `store`, `open` or `ipc`.
        #[arg(default_value = "targets")]
        what: String,
        /// Seconds per measurement.
        #[arg(long, default_value_t = 0.5)]
        seconds: f64,
        /// Repetitions of each measurement; medians are reported (`open`: at most 3).
        #[arg(long, default_value_t = 5)]
        rounds: usize,
        /// Image steps of the dataset `open` writes and opens.
        #[arg(long, default_value_t = 1_000_000)]
        open_steps: u64,
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Serve { config } => serve(config),
        Command::Summary { run_dir, dataset } => summary(&run_dir, &dataset),
        Command::Export { run_dir, dataset, out, include_unfinished, format } if format == "minari" => {
            export_minari(&run_dir, &dataset, &out, include_unfinished)
        }
        Command::Export { run_dir, dataset, out, include_unfinished, .. } => export_npz(&run_dir, &dataset, &out, include_unfinished),
        Command::Import { run_dir, dataset, from, env, action, format } if format == "minari" => import_minari(&run_dir, &dataset, &from, &env, action),
        Command::Import { run_dir, dataset, from, env, action, .. } => import_npz(&run_dir, &dataset, &from, &env, action),
        Command::Bench { what, seconds, rounds, open_steps } => bench(&what, seconds, rounds, open_steps),
    }
}

/// `serve`: until Ctrl-C, then prints what is stored.
fn serve(config: ConfigArgs) -> anyhow::Result<()> {
    let config = config.load()?;
    proto::telemetry::init_tracing(&config.telemetry.log);
    // What crashed experiments left in shared memory (theirs have no live process). Swept
    // before the metrics address is written, so whoever sees the address finds it done.
    let swept = proto::transport::sweep_stale_namespaces();
    if !swept.namespaces.is_empty() {
        tracing::info!(namespaces = ?swept.namespaces, dead_processes = swept.dead_nodes, "removed the iceoryx2 files of experiments with no live process");
    }
    let metrics = buffer_server::metrics::BufferMetrics::new();
    let _telemetry = proto::telemetry::start(&config, "buffer-server", metrics.registry.clone(), config.telemetry.buffer_metrics_port)?;
    let summaries = buffer_server::server::BufferServer::open(config, metrics, proto::transport::Stop::new())?.serve()?;
    println!("{}", serde_json::json!({ "datasets": summaries }));
    Ok(())
}

/// `summary`: prints the audited summary; exits 3 when the data is damaged, saying what is.
fn summary(run_dir: &Path, dataset: &str) -> anyhow::Result<()> {
    let s = buffer_server::summary::summarize(&run_dir.join("datasets").join(dataset))?;
    println!("{}", serde_json::to_string(&s)?);
    if s.damaged() {
        // The JSON above says where; the exit code says that the audit failed.
        for d in &s.damaged {
            eprintln!(
                "buffer-server summary: dataset {dataset:?}: segment {} is damaged: {} bytes at offset {} (a chunk that fails its checksum, bad bytes, or — 0 bytes at offset 0 — a break in the segments' numbering before it)",
                d.segment, d.bytes, d.offset
            );
        }
        if s.missing_steps > 0 {
            eprintln!(
                "buffer-server summary: dataset {dataset:?}: meta.json counted {} steps, the segments hold {} ({} missing)",
                s.meta_steps, s.steps, s.missing_steps
            );
        }
        if let Some(first) = &s.foreign_first {
            eprintln!(
                "buffer-server summary: dataset {dataset:?}: meta.json says env {}, but {} stored steps have another layout, the first at {first}: this meta.json is not this dataset's; restore its own",
                s.env, s.foreign_steps
            );
        }
        if s.gaps > 0 || s.duplicates > 0 {
            eprintln!("buffer-server summary: dataset {dataset:?}: {} steps missing from the slots' sequences (gaps, up to each slot's high-water mark in meta.json), {} stored twice (duplicates)", s.gaps, s.duplicates);
        }
        std::process::exit(3);
    }
    Ok(())
}

/// `export --format minari`.
fn export_minari(run_dir: &Path, dataset: &str, out: &Path, include_unfinished: bool) -> anyhow::Result<()> {
    anyhow::ensure!(!include_unfinished, "--include-unfinished is for --format npz: a Minari episode ends terminated or truncated");
    let summary = buffer_server::minari::export(&run_dir.join("datasets").join(dataset), out)?;
    println!("{}", serde_json::json!({ "dataset": dataset, "format": "minari", "minari": summary }));
    Ok(())
}

/// `export` as `.npz` files.
fn export_npz(run_dir: &Path, dataset: &str, out: &Path, include_unfinished: bool) -> anyhow::Result<()> {
    let files = buffer_server::npz::export_with(&run_dir.join("datasets").join(dataset), out, include_unfinished)?;
    println!("{}", serde_json::json!({ "dataset": dataset, "episodes": files, "out": out }));
    Ok(())
}

/// `import --format minari`.
fn import_minari(run_dir: &Path, dataset: &str, from: &Path, env: &str, action: Option<String>) -> anyhow::Result<()> {
    anyhow::ensure!(action.is_none(), "--action is for --format npz: a Minari dataset names its action space, checked against --env's");
    let (episodes, steps, id) = buffer_server::minari::import(from, &run_dir.join("datasets").join(dataset), dataset, env)?;
    println!("{}", serde_json::json!({ "dataset": dataset, "format": "minari", "minari_id": id, "episodes": episodes, "steps": steps }));
    Ok(())
}

/// `import` of `.npz` files.
fn import_npz(run_dir: &Path, dataset: &str, from: &Path, env: &str, action: Option<String>) -> anyhow::Result<()> {
    let spec = action.as_deref().map(parse_action).transpose()?;
    let (episodes, steps) = buffer_server::npz::import(from, &run_dir.join("datasets").join(dataset), dataset, env, spec)?;
    println!("{}", serde_json::json!({ "dataset": dataset, "episodes": episodes, "steps": steps }));
    Ok(())
}

/// `bench WHAT`: runs one benchmark and prints its report.
fn bench(what: &str, seconds: f64, rounds: usize, open_steps: u64) -> anyhow::Result<()> {
    match what {
        "ipc" => {
            proto::telemetry::init_tracing("warn");
            let report = buffer_server::bench::ipc(std::time::Duration::from_secs_f64(seconds), rounds)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
        }
        "store" => {
            let report = buffer_server::bench::store(rounds)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
        }
        "ingest" => {
            proto::telemetry::init_tracing("warn");
            let report = buffer_server::bench::ingest(std::time::Duration::from_secs_f64(seconds), rounds)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
        }
        "targets" => {
            proto::telemetry::init_tracing("warn");
            let report = buffer_server::bench::targets(std::time::Duration::from_secs_f64(seconds), rounds, open_steps)?;
            println!("{}", serde_json::to_string_pretty(&report)?);
        }
        "open" => {
            let report = buffer_server::bench::open(open_steps, rounds.min(3))?;
            println!("{}", serde_json::to_string_pretty(&report)?);
        }
        other => anyhow::bail!("unknown benchmark {other:?}: available: targets (ingest + store), ingest, store, ipc, open"),
    }
    Ok(())
}

fn parse_action(s: &str) -> anyhow::Result<proto::control::ActionSpec> {
    let parts: Vec<&str> = s.split(':').collect();
    let bad = || anyhow::anyhow!("--action {s:?}: use discrete:N or continuous:DIM[:LOW:HIGH]");
    Ok(match parts.as_slice() {
        ["discrete", n] => match n.parse() {
            Ok(n) if n >= 1 => proto::control::ActionSpec::Discrete { n },
            _ => return Err(anyhow::anyhow!("--action {s:?}: N must be a whole number of actions >= 1")),
        },
        ["continuous", dim] => continuous(dim, "-1", "1").ok_or_else(bad)?,
        ["continuous", dim, low, high] => {
            continuous(dim, low, high).ok_or_else(|| anyhow::anyhow!("--action {s:?}: DIM must be >= 1 and LOW < HIGH, both finite"))?
        }
        _ => return Err(bad()),
    })
}

fn continuous(dim: &str, low: &str, high: &str) -> Option<proto::control::ActionSpec> {
    let (dim, low, high) = (dim.parse::<u32>().ok()?, low.parse::<f32>().ok()?, high.parse::<f32>().ok()?);
    (dim >= 1 && low.is_finite() && high.is_finite() && low < high).then_some(proto::control::ActionSpec::Continuous { dim, low, high })
}
