//! The typed experiment configuration.
//!
//! One TOML file configures a whole experiment; every process reads and validates all of it and
//! uses its own section. A [`Config`] is resolved from layers, each later one overriding the
//! earlier ones key by key (tables merge recursively, a section is never replaced whole):
//!
//! 1. the defaults, [`Config::default`]: the paper's settings, and DreamerV3's reference settings
//!    where the paper defers to them;
//! 2. the named presets ([`PRESETS`]), in the order given;
//! 3. the user's file, if any;
//! 4. `--set section.key=value` strings, in the order given; the value is read as a TOML value
//!    (`32`, `true`, `"cuda:0"`) and, if it is not one, or the field is a string, as the text.
//!
//! Every process writes what it resolved into the run folder ([`Config::write_resolved`]); loading
//! that file again, with no presets and no `--set`, gives an equal [`Config`].
//!
//! ```toml
//! [experiment]
//! namespace = "cheetah-s1"
//! seed = 1
//!
//! [buffer]
//! batch_size = 16
//! ```

mod check;
mod load;

pub use load::load;

use std::io;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// The presets that ship with `proto`: (name, TOML overlay).
pub const PRESETS: &[(&str, &str)] = &[
    ("debug", include_str!("../../presets/debug.toml")),
    ("ci", include_str!("../../presets/ci.toml")),
    ("quickstart", include_str!("../../presets/quickstart.toml")),
];

/// The env families an actor can host, the part of `actor.env` before the `/`.
const ENV_FAMILIES: &[&str] = &["toy", "minatar", "dmc", "metaworld"];

/// The learner's model sizes, DreamerV3's names for them.
const MODEL_PRESETS: &[&str] = &["size12m", "size1m", "tiny"];

/// The behaviours the pipeline demo can act with.
const PIPELINE_POLICIES: &[&str] = &["random"];
/// `learner.behavior` values.
const BEHAVIORS: &[&str] = &["task", "plan2explore"];

/// A whole experiment's configuration, one section per concern.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// `[experiment]`: what names and seeds the run.
    pub experiment: ExperimentConfig,
    /// `[telemetry]`: logging and the Prometheus endpoints.
    pub telemetry: TelemetryConfig,
    /// `[actor]`: the env worker and its slots.
    pub actor: ActorConfig,
    /// `[buffer]`: storage and sampling in the buffer-server.
    pub buffer: BufferConfig,
    /// `[learner]`: the DreamerV3 learner.
    pub learner: LearnerConfig,
    /// `[pipeline]`: the short live demo run until the agents exist.
    pub pipeline: PipelineConfig,
}

/// `[experiment]`: the identity of one run.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ExperimentConfig {
    /// The experiment's namespace, the iceoryx2 prefix and part of every service name, so two
    /// experiments (or two tests) on one host never collide. Allowed: 1 to 32 characters of
    /// `a-z`, `0-9`, `_`, `-`, starting with a letter or digit. Default `"default"`.
    pub namespace: String,
    /// The run folder: resolved configs, metrics, checkpoints and recordings go under it.
    /// Allowed: any non-empty path. Default `"runs/default"`.
    pub run_dir: PathBuf,
    /// The seed every process derives its random streams from. Allowed: any `u64`. Default 0.
    pub seed: u64,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        Self { namespace: "default".to_owned(), run_dir: PathBuf::from("runs/default"), seed: 0 }
    }
}

/// `[telemetry]`: logs and metrics, the same for every process.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TelemetryConfig {
    /// The `tracing` filter, in `RUST_LOG` syntax (`"info"`, `"warn,learner=debug"`); `RUST_LOG`
    /// overrides it at run time. Allowed: any valid env-filter directive. Default `"info"`.
    pub log: String,
    /// The actor's Prometheus port on 127.0.0.1. Allowed: 0 (pick a free port) or a port no other
    /// process uses. Default 0.
    pub actor_metrics_port: u16,
    /// The buffer-server's Prometheus port on 127.0.0.1. Allowed as for `actor_metrics_port`.
    /// Default 0.
    pub buffer_metrics_port: u16,
    /// The learner's Prometheus port on 127.0.0.1. Allowed as for `actor_metrics_port`. Default 0.
    pub learner_metrics_port: u16,
    /// Folder where each process writes its endpoint as a Prometheus file-based service-discovery
    /// target, `<run>.<process>.json` (labels `process`, `run`: the run folder's name), removed
    /// when the process exits; `deploy/prometheus.yml` reads `runs/prometheus/*.json`. Relative
    /// paths are from the working directory; empty: no target files. Default `"runs/prometheus"`.
    pub prometheus_targets: PathBuf,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self {
            log: "info".to_owned(),
            actor_metrics_port: 0,
            buffer_metrics_port: 0,
            learner_metrics_port: 0,
            prometheus_targets: PathBuf::from("runs/prometheus"),
        }
    }
}

/// What an env slot observes.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ObsMode {
    /// The low-dimensional state vector (joint positions, velocities, ...).
    Proprio,
    /// Rendered images (64×64 for DMC, 32×32 for MinAtar in the paper).
    Vision,
}

/// `[actor]`: the env worker.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// The environment, `<family>/<name>`. Allowed: family one of `toy`, `minatar`, `dmc`, `metaworld`; name
    /// non-empty, of ASCII letters, digits, `_`, `-`, `.`. Default `"toy/corridor"`.
    pub env: String,
    /// What the slots observe. Allowed: `"proprio"`, `"vision"`. Default `"proprio"`.
    pub obs: ObsMode,
    /// Env slots in this actor, stepped in lockstep. Allowed: 1..=64. Default 4, the paper's
    /// parallel envs (Appendix A, table of environment hyperparameters).
    pub slots: u32,
    /// How long a slot waits for its next action before it gives up on the lease, in ms: a
    /// backstop for a holder that is alive (its heartbeats go on) but stuck. A learner's update
    /// can take seconds on a CPU, and acting waits for it. Allowed: >= 1. Default 120000.
    pub action_timeout_ms: u64,
    /// Steps after which an episode is truncated. Allowed: any `u32`; 0 keeps the env's own limit
    /// (2500 for MinAtar in the paper). Default 0.
    pub max_episode_steps: u32,
    /// How `vision` frames of simulated envs are drawn; recorded with the data. Allowed: `"paper"`
    /// (dm_control's visual defaults, as in the paper), `"fast"` (no shadows, reflections or
    /// multisampling; ~25× faster on CPU). Default `"paper"`.
    pub render: RenderPreset,
}

/// How frames are drawn; recorded with the data, since the two give different pixels.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum RenderPreset {
    /// dm_control's visual defaults, as the suite XMLs set them: shadows (2048² shadow map), the
    /// floor's reflection, 4× multisampling. What the paper's images look like; ~40 frames/s on CPU.
    #[default]
    Paper,
    /// No shadows (`vis.quality.shadowsize = 0`), no multisampling (`offsamples = 0`), no
    /// reflections (every material's reflectance 0): about 25× faster on CPU (llvmpipe).
    Fast,
}

impl RenderPreset {
    pub fn name(self) -> &'static str {
        match self {
            RenderPreset::Paper => "paper",
            RenderPreset::Fast => "fast",
        }
    }
}

impl std::fmt::Display for RenderPreset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for RenderPreset {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(RenderPreset::Paper),
            "fast" => Ok(RenderPreset::Fast),
            _ => Err(format!("unknown render preset {s:?}; use \"paper\" or \"fast\"")),
        }
    }
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self { env: "toy/corridor".to_owned(), obs: ObsMode::Proprio, slots: 4, action_timeout_ms: 120_000, max_episode_steps: 0, render: RenderPreset::Paper }
    }
}

/// When the buffer-server fsyncs stored steps. A step is acknowledged once its chunk is written:
/// under `chunk` that includes the fsync (it survives a power loss); under the other policies the
/// chunk is in the OS page cache (it survives a crash of the server, not of the machine).
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum FsyncPolicy {
    /// After every written chunk: acknowledged steps survive a power loss.
    Chunk,
    /// Only on a clean shutdown (and when an actor unregisters): faster; a power loss may lose
    /// steps written since the last sync.
    Shutdown,
    /// Never; the OS writes back when it likes. For tests and throwaway runs.
    Never,
}

/// `[buffer]`: the buffer-server's datasets and samplers.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BufferConfig {
    /// Steps a dataset holds. Allowed: >= 1. Default 1_000_000, the paper's 1M env steps per
    /// task, so the Passive agent's dataset is the Active agent's whole history.
    pub capacity_steps: u64,
    /// Steps per storage chunk, the unit of writing and fsync. Allowed: 1..=65536. Default 256.
    pub chunk_steps: u32,
    /// A segment file is closed and the next begun once it exceeds this many KiB. Allowed:
    /// 4..=4194304. Default 262144 (256 MiB).
    pub segment_kib: u64,
    /// When stored steps are made durable. Allowed: `"chunk"`, `"shutdown"`, `"never"`.
    /// Default `"chunk"`.
    pub fsync: FsyncPolicy,
    /// Sequences per training batch. Allowed: 1..=4096. Default 16 (DreamerV3).
    pub batch_size: u32,
    /// Steps per sequence in a batch. Allowed: 1..=4096. Default 64 (DreamerV3).
    pub batch_length: u32,
    /// Replayed steps per env step: one train step of `batch_size × batch_length` steps every
    /// `batch_size × batch_length / train_ratio` env steps. Allowed: a finite number > 0.
    /// Default 512, the paper's train ratio (one train step every 2 env steps).
    pub train_ratio: f64,
    /// Steps stored before the first batch is handed out. Allowed: 0..=`capacity_steps`.
    /// Default 1024.
    pub min_steps: u64,
    /// A learner whose heartbeats stop for this long, or a serving actor that stops polling for
    /// this long, loses its leases (the slots return to the pool). Allowed: >= 100. Default 5000.
    pub lease_timeout_ms: u64,
    /// What the server does with a dataset whose newest segment is damaged in the middle (a bad
    /// chunk with valid ones after it) or whose segments hold fewer steps than its `meta.json`
    /// counted: `"refuse"` to use it (the error names the files and offsets), or `"new_segment"`:
    /// keep the damaged file as it is, read every valid chunk, and append into a new segment.
    /// Nothing acknowledged is ever truncated either way. Default `"refuse"`.
    pub on_damage: String,
}

/// Allowed values of `buffer.on_damage`.
pub const ON_DAMAGE: &[&str] = &["refuse", "new_segment"];

impl Default for BufferConfig {
    fn default() -> Self {
        Self {
            capacity_steps: 1_000_000,
            chunk_steps: 256,
            segment_kib: 256 * 1024,
            fsync: FsyncPolicy::Chunk,
            batch_size: 16,
            batch_length: 64,
            train_ratio: 512.0,
            min_steps: 1024,
            lease_timeout_ms: 5000,
            on_damage: "refuse".to_owned(),
        }
    }
}

/// `[learner]`: the DreamerV3 learner.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Where the networks run. Allowed: `"cpu"`, `"cuda"`, `"cuda:N"` (N a GPU index).
    /// Default `"cpu"`.
    pub device: String,
    /// The model size, by DreamerV3's preset name. Allowed: `"size12m"`, `"size1m"`, `"tiny"`
    /// (`tiny` is ours, for tests). Default `"size12m"`.
    pub preset: String,
    /// Env steps between evaluations. Allowed: >= 1. Default 5000, the paper's 5K.
    pub eval_every_env_steps: u64,
    /// Episodes per evaluation. Allowed: 1..=1024. Default 4, as in the paper.
    pub eval_episodes: u32,
    /// Actor slots an Active learner leases for training (of one actor; batched into one policy
    /// call). Allowed: 1..=64. Default 4, the paper's parallel envs.
    pub slots: u32,
    /// Slots an evaluation leases (each runs `eval_episodes / eval_slots` episodes, rounded up);
    /// they come from any leasable actor with free slots, so give the actor `slots + eval_slots`
    /// slots or run a second actor. Allowed: 1..=64. Default 1.
    pub eval_slots: u32,
    /// Dataset the Active learner's train steps are stored into (the serving actor's
    /// `--dataset`). Allowed: 1-64 characters of a-z, A-Z, 0-9, `_`, `-`. Default `"active"`.
    pub dataset: String,
    /// Updates between checkpoints (one is also written at a clean stop). Allowed: >= 1.
    /// Default 1000.
    pub checkpoint_every_updates: u64,
    /// Updates between the training-loss lines in `metrics.jsonl`. Allowed: >= 1. Default 100.
    pub log_every_updates: u64,
    /// Learning rate of the one LaProp optimiser over all modules. Allowed: a finite number > 0.
    /// Default 4e-5, DreamerV3's (paper, Appendix A).
    pub lr: f64,
    /// Updates over which the learning rate warms up linearly from 0. Allowed: any. Default 1000,
    /// DreamerV3's.
    pub warmup_updates: u32,
    /// What collects the data. `"task"`: DreamerV3's one actor-critic on the task reward.
    /// `"plan2explore"` (paper, Sec. 5.1): an ensemble of 8 heads, and two actor-critics on one
    /// world model — an exploration policy on `(1 − w_expl)·r_task + w_expl·r_disag` collects,
    /// a task policy on the task reward is evaluated. Allowed: `"task"`, `"plan2explore"`.
    /// Default `"task"`.
    pub behavior: String,
    /// The exploration policy's weight on the disagreement reward under `"plan2explore"`
    /// (`w_task = 1 − w_expl`; 1 is the paper's pure exploration, 0.5 its mixed reward).
    /// Allowed: 0..=1. Default 1.
    pub w_expl: f64,
    /// Env actions an offline learner takes with its own policy each time its interaction
    /// schedule asks (`learner run --interact fixed:N|ood:T`; paper Sec. 5.2: 2K), spread over
    /// `slots` slots; the steps stored are these and the episode starts among them (all counted
    /// as self-generated data). Allowed: >= 1. Default 2000.
    pub collect_steps: u64,
    /// Env steps between the checks of `learner run --interact offline:T` (the imagination OOD
    /// ratio, measured without env interaction; the first check at this many). Allowed: >= 1.
    /// Default 5000, the cadence of the paper's online trigger.
    pub check_every_env_steps: u64,
    /// `tandem_same_wm` learners an Active learner streams its world model to (paper Alg. 2):
    /// it waits for that many before its first update and publishes its world-model weights
    /// after every update, waiting for a slower reader. 0: no stream. Allowed: 0..=4. Default 0.
    pub world_model_readers: u32,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            device: "cpu".to_owned(),
            preset: "size12m".to_owned(),
            eval_every_env_steps: 5000,
            eval_episodes: 4,
            slots: 4,
            eval_slots: 1,
            dataset: "active".to_owned(),
            checkpoint_every_updates: 1000,
            log_every_updates: 100,
            lr: 4e-5,
            warmup_updates: 1000,
            behavior: "task".to_owned(),
            w_expl: 1.0,
            collect_steps: 2000,
            check_every_env_steps: 5000,
            world_model_readers: 0,
        }
    }
}

/// `[pipeline]`: the short live demo (actor → buffer-server → sampler) that the README's main
/// command runs until the agents exist.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Env steps each slot takes before the demo ends. Allowed: >= 1. Default 500.
    pub steps_per_slot: u64,
    /// How the demo picks actions. Allowed: `"random"`. Default `"random"`.
    pub policy: String,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self { steps_per_slot: 500, policy: "random".to_owned() }
    }
}

impl ExperimentConfig {
    /// The validated namespace (validation at load guarantees it is well-formed).
    pub fn namespace(&self) -> crate::names::Namespace {
        crate::names::Namespace::new(&self.namespace).expect("validated at load")
    }
}

/// Why a config could not be loaded, validated or written.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The config file could not be read.
    #[error("cannot read config file {}: {source}; check the path passed as the config file", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: io::Error,
    },
    /// A layer is not valid TOML, or a value has the wrong type for its field.
    #[error("config {origin} does not parse; fix it there:\n{message}")]
    Parse {
        /// Where the text came from: `file <path>`, ``preset `<name>` ``, `--set <arg>`.
        origin: String,
        /// The TOML parser's message, with the line and column where it has them.
        message: String,
    },
    /// A layer names a field or section that the schema does not have.
    #[error(
        "unknown config field `{field}` in {origin}{}; fix the name or remove it (the keys of {scope} are: {known})",
        did_you_mean(.suggestion)
    )]
    UnknownField {
        /// The dotted path of the unknown key, e.g. `buffer.batch_sise`.
        field: String,
        /// Where the key came from, as in [`ConfigError::Parse`].
        origin: String,
        /// The table the key was found in: `the top level` or `[buffer]`.
        scope: String,
        /// The keys that table does have, comma-separated.
        known: String,
        /// The dotted path of a known field that is probably what was meant.
        suggestion: Option<String>,
    },
    /// A field has a value outside its allowed set.
    #[error("config field {field} = {value} is invalid: allowed {allowed}")]
    Invalid {
        /// The dotted path, e.g. `buffer.batch_size`.
        field: String,
        /// The offending value, as TOML would write it.
        value: String,
        /// What is allowed, e.g. `1..=4096`.
        allowed: String,
    },
    /// A `--set` argument is not of the form `section.key=value`.
    #[error("bad --set `{arg}`: {reason}; write it as section.key=value, e.g. --set buffer.batch_size=32")]
    BadSet {
        /// The argument as given.
        arg: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A preset name that `proto` does not ship.
    #[error("unknown config preset `{name}`; choose from: {known}")]
    UnknownPreset {
        /// The name as given.
        name: String,
        /// The shipped presets, comma-separated.
        known: String,
    },
    /// The resolved config could not be written into the run folder.
    #[error("cannot write the resolved config to {}: {source}; check that the run folder is writable", path.display())]
    Write {
        /// The file or folder that could not be written.
        path: PathBuf,
        /// What the OS said.
        source: io::Error,
    },
}

fn did_you_mean(suggestion: &Option<String>) -> String {
    match suggestion {
        Some(field) => format!(" (did you mean `{field}`?)"),
        None => String::new(),
    }
}

fn join<'a>(names: impl Iterator<Item = &'a str>) -> String {
    names.collect::<Vec<_>>().join(", ")
}
