//! The files of a run folder that more than one process (or the Python report) reads, as types:
//! every Rust writer and reader goes through these, so a field has one name and one meaning.
//!
//! ```text
//! <run_dir>/datasets/<name>/meta.json     DatasetMeta   (the buffer-server writes it)
//! <run_dir>/<learner>/run.json            RunInfo       (a learner, at its start)
//! <run_dir>/<learner>/summary.json        RunSummary    (a learner, at every stop)
//! <run_dir>/<learner>/checkpointed.json   Checkpointed  (a learner, after every checkpoint)
//! <run_dir>/<learner>/metrics.jsonl       MetricsLine   (a learner, a line per event: metrics.rs)
//! ```
use serde::{Deserialize, Serialize};

use crate::control::{ActionSpec, ObsSpec};
use crate::regime::Regime;

mod metrics;
pub use metrics::{CheckLine, Collections, EpisodeLine, EvalLine, Imagination, MetricsLine, OodDecision, TrainLine};

/// The names of those files and of the folders around them (one place for each).
pub mod layout {
    /// `<run_dir>/datasets/<name>/`: a stored dataset.
    pub const DATASETS: &str = "datasets";
    /// `<run_dir>/recordings/`: the batch recordings.
    pub const RECORDINGS: &str = "recordings";
    /// A dataset's metadata ([`super::DatasetMeta`]).
    pub const DATASET_META: &str = "meta.json";
    /// A learner's inputs ([`super::RunInfo`]).
    pub const RUN_INFO: &str = "run.json";
    /// A learner's last stop ([`super::RunSummary`]).
    pub const SUMMARY: &str = "summary.json";
    /// A learner's last checkpoint written ([`super::Checkpointed`]).
    pub const CHECKPOINTED: &str = "checkpointed.json";
    /// A learner's episode, train, eval and check lines ([`super::MetricsLine`]).
    pub const METRICS: &str = "metrics.jsonl";
    /// A learner's checkpoint folder.
    pub const CHECKPOINT: &str = "checkpoint";
}

/// What a learner trains on, written at its start (`run.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    pub learner: String,
    pub regime: Regime,
    pub env: String,
    pub obs: ObsSpec,
    pub action: ActionSpec,
    /// The dataset its batches come from (the Active's: the one it fills).
    pub dataset: String,
    /// Its recording (Active: named after the learner).
    pub recording: Option<String>,
    pub batch_size: u32,
    pub batch_length: u32,
    pub seed: u64,
    /// Active: the `tandem_same_wm` learners it streams its world model to.
    #[serde(default)]
    pub world_model_readers: u32,
    /// The Active's training history: drawn when an Active starts from update 0, kept across its
    /// resumes; a Tandem's is the history it replays. A Tandem whose checkpoint followed another
    /// history than the Active's now starts over (0: a folder of an earlier version, unknown).
    #[serde(default)]
    pub history: u64,
    /// libtorch's intra-op threads it trained with: an exact replay (`--init same` with the
    /// Active's seed) needs the same count (0: unknown).
    #[serde(default)]
    pub threads: i32,
}

/// What a dataset holds, kept in `meta.json` beside its segments.
///
/// The segments are the truth; `steps` and `episodes` are a convenience copy, rewritten at most
/// once a second while chunks are written and whenever an actor unregisters or the server stops
/// (after a `kill -9` they may lag until the next server opens the dataset and recounts).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub name: String,
    pub env: String,
    pub obs: ObsSpec,
    pub action: ActionSpec,
    /// Producers (actor ids), indexed by a record's `source`.
    pub sources: Vec<String>,
    /// Render preset of image observations (`paper` / `fast`), as the producers reported it.
    #[serde(default)]
    pub render: String,
    /// The experiment that created the dataset.
    #[serde(default)]
    pub run: ProducingRun,
    /// The training regime of the agent whose steps these are (`active`, `passive`, …), from the
    /// first train lease whose request names one (`null` for data of self-driven actors); `sources` and `run` say
    /// who produced the data.
    #[serde(default)]
    pub regime: Option<Regime>,
    /// Steps stored (every step ever written, evicted ones included).
    #[serde(default)]
    pub steps: u64,
    /// Episodes that ended (`is_last`) in the stored steps.
    #[serde(default)]
    pub episodes: u64,
    /// Per producer slot (`"<source>/<slot>"`): one past the highest sequence number stored, as
    /// of the last save. A reopened dataset continues each slot from at least this, so steps
    /// lost from the segments show as a gap, and sequence numbers are never handed out twice.
    #[serde(default)]
    pub next_seq: std::collections::BTreeMap<String, u64>,
}

/// Which experiment produced a dataset.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ProducingRun {
    /// The experiment namespace (`[experiment] namespace`); `import` for `buffer-server import`.
    pub namespace: String,
    /// Its run folder (for an import: the folder the `.npz` files came from).
    pub run_dir: String,
}

/// What `learner run` prints when it stops.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RunSummary {
    pub learner: String,
    pub regime: Regime,
    pub env: String,
    /// The dataset its batches came from.
    pub dataset: String,
    pub seed: u64,
    /// Env steps: received (Active) or virtual (offline regimes).
    pub env_steps: u64,
    pub updates: u64,
    pub train_episodes: u64,
    /// (env steps, mean return) of every evaluation of this run.
    pub evals: Vec<(u64, f64)>,
    /// Mean return of the evaluation at `--max-env-steps`, if it ran.
    pub final_eval: Option<f64>,
    pub train_return_mean_last_20: f64,
    pub running_hash: String,
    /// Collections of its own data (Passive with `--interact`) and the steps they stored.
    pub collections: u64,
    pub self_generated_steps: u64,
    /// The env actions of those collections (stored steps less episode starts).
    pub self_generated_actions: u64,
    pub resumed: bool,
    pub seconds: f64,
    /// True only when the run reached its end (its budget and the last evaluation); a stop by a
    /// signal or an error writes `false`. Offline learners take their budget from an Active's
    /// summary only when this is true, so a summary left by an interrupted Active is never a budget.
    #[serde(default)]
    pub finished: bool,
}

/// Written after every checkpoint (`checkpointed.json`), outside the checkpoint: a folder whose
/// checkpoint is gone while this mark is there lost it, and is not started over silently.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Checkpointed {
    pub updates: u64,
    pub env_steps: u64,
}

impl Default for RunSummary {
    /// What a summary of an earlier version lacks reads as zero, false or empty.
    fn default() -> Self {
        Self {
            learner: String::new(),
            regime: Regime::Active,
            env: String::new(),
            dataset: String::new(),
            seed: 0,
            env_steps: 0,
            updates: 0,
            train_episodes: 0,
            evals: Vec::new(),
            final_eval: None,
            train_return_mean_last_20: 0.0,
            running_hash: String::new(),
            collections: 0,
            self_generated_steps: 0,
            self_generated_actions: 0,
            resumed: false,
            seconds: 0.0,
            finished: false,
        }
    }
}

/// `dir/<name>` read as `T`: `Ok(None)` when the file is not there, an error naming it when it
/// is not a `T`.
pub fn read_json<T: serde::de::DeserializeOwned>(dir: &std::path::Path, name: &str) -> Result<Option<T>, String> {
    let path = dir.join(name);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map(Some).map_err(|e| format!("{} is not a learner's {name}: {e}", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(format!("cannot read {}: {e}", path.display())),
    }
}

impl RunSummary {
    /// The `summary.json` of the learner folder `dir`, if there is a readable one.
    pub fn read(dir: &std::path::Path) -> Option<Self> {
        read_json(dir, layout::SUMMARY).ok().flatten()
    }
}

impl RunInfo {
    /// The `run.json` of the learner folder `dir` (`Ok(None)`: not there).
    pub fn read(dir: &std::path::Path) -> Result<Option<Self>, String> {
        read_json(dir, layout::RUN_INFO)
    }
}
