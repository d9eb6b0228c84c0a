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

use std::fmt;
use std::fs;
use std::io;
use std::ops::RangeInclusive;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use toml::{Table, Value};

/// The presets that ship with `proto`: (name, TOML overlay).
pub const PRESETS: &[(&str, &str)] =
    &[("debug", include_str!("../presets/debug.toml")), ("ci", include_str!("../presets/ci.toml")), ("quickstart", include_str!("../presets/quickstart.toml"))];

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

/// Resolves the config from the defaults, the named `presets` (in order), the optional `file`
/// and the `sets` (`section.key=value`, in order), then validates it.
pub fn load(file: Option<&Path>, presets: &[String], sets: &[String]) -> Result<Config, ConfigError> {
    resolve(PRESETS, file, presets, sets)
}

/// [`load`] with the set of available presets as a parameter, so tests can bring their own.
fn resolve(available: &[(&str, &str)], file: Option<&Path>, presets: &[String], sets: &[String]) -> Result<Config, ConfigError> {
    let known = defaults_table();
    let mut merged = known.clone();
    for name in presets {
        let text = available
            .iter()
            .find(|(preset, _)| preset == name)
            .map(|(_, text)| *text)
            .ok_or_else(|| ConfigError::UnknownPreset { name: name.clone(), known: join(available.iter().map(|(preset, _)| *preset)) })?;
        merge(&mut merged, parse_layer(text, &format!("preset `{name}`"), &known)?);
    }
    if let Some(path) = file {
        let text = fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_owned(), source })?;
        merge(&mut merged, parse_layer(&text, &format!("file {}", path.display()), &known)?);
    }
    for arg in sets {
        merge(&mut merged, parse_set(arg, &known)?);
    }
    let config: Config = merged
        .try_into()
        .map_err(|error: toml::de::Error| ConfigError::Parse { origin: "(all layers merged)".to_owned(), message: error.to_string().trim_end().to_owned() })?;
    config.validate()?;
    Ok(config)
}

/// The defaults as a TOML table: the base layer, and the schema that layers are checked against
/// (every field serializes, so every known key is in it).
fn defaults_table() -> Table {
    Table::try_from(Config::default()).expect("the default Config serializes to a TOML table")
}

/// Parses one TOML layer and checks it against the schema, so an error names its origin.
fn parse_layer(text: &str, origin: &str, known: &Table) -> Result<Table, ConfigError> {
    let parse_error = |error: toml::de::Error| ConfigError::Parse { origin: origin.to_owned(), message: error.to_string().trim_end().to_owned() };
    let table: Table = text.parse().map_err(parse_error)?;
    check_keys(&table, known, "", origin)?;
    // Type errors found here still have the text, so the message points at the line.
    toml::from_str::<Config>(text).map_err(parse_error)?;
    Ok(table)
}

/// Turns `section.key=value` into a one-key layer.
fn parse_set(arg: &str, known: &Table) -> Result<Table, ConfigError> {
    let bad = |reason: &str| ConfigError::BadSet { arg: arg.to_owned(), reason: reason.to_owned() };
    let (key, raw) = arg.split_once('=').ok_or_else(|| bad("there is no `=`"))?;
    let path: Vec<&str> = key.trim().split('.').collect();
    if path.len() < 2 || path.iter().any(|part| part.is_empty()) {
        let hint = match suggest(key.trim(), known, "") {
            Some(field) => format!(" (did you mean `{field}`?)"),
            None => String::new(),
        };
        return Err(bad(&format!("the key must be a dotted path like section.key{hint}")));
    }
    let raw = raw.trim();
    let mut value = raw.parse::<Value>().unwrap_or_else(|_| Value::String(raw.to_owned()));
    // A string field takes the text as written, so `experiment.namespace=007` stays "007".
    if matches!(lookup(known, &path), Some(Value::String(_))) && !value.is_str() {
        value = Value::String(raw.to_owned());
    }
    let mut layer = Table::new();
    let (leaf, sections) = path.split_last().expect("the path has at least two parts");
    let mut table = &mut layer;
    for section in sections {
        table = table.entry(*section).or_insert_with(|| Value::Table(Table::new())).as_table_mut().expect("the entry was just inserted as a table");
    }
    table.insert((*leaf).to_owned(), value);
    let origin = format!("--set {arg}");
    check_keys(&layer, known, "", &origin)?;
    layer.clone().try_into::<Config>().map_err(|error| ConfigError::Parse { origin, message: error.to_string().trim_end().to_owned() })?;
    Ok(layer)
}

fn lookup<'a>(table: &'a Table, path: &[&str]) -> Option<&'a Value> {
    let (first, rest) = path.split_first()?;
    let value = table.get(*first)?;
    match value {
        Value::Table(inner) if !rest.is_empty() => lookup(inner, rest),
        _ if rest.is_empty() => Some(value),
        _ => None,
    }
}

/// Rejects any key of `layer` that `known` lacks, naming it by its dotted path.
fn check_keys(layer: &Table, known: &Table, prefix: &str, origin: &str) -> Result<(), ConfigError> {
    for (key, value) in layer {
        let field = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
        match known.get(key) {
            None => {
                return Err(ConfigError::UnknownField {
                    suggestion: suggest(key, known, prefix),
                    field,
                    origin: origin.to_owned(),
                    scope: if prefix.is_empty() { "the top level".to_owned() } else { format!("[{prefix}]") },
                    known: join(known.keys().map(String::as_str)),
                });
            }
            Some(Value::Table(known_inner)) => {
                // A non-table here is a type error, which serde reports with the line.
                if let Value::Table(inner) = value {
                    check_keys(inner, known_inner, &field, origin)?;
                }
            }
            Some(_) => {}
        }
    }
    Ok(())
}

/// A known field that an unknown `key` probably meant: a near spelling in the same table, or
/// the same name in another section.
fn suggest(key: &str, known: &Table, prefix: &str) -> Option<String> {
    let qualify = |name: &str| {
        if prefix.is_empty() {
            name.to_owned()
        } else {
            format!("{prefix}.{name}")
        }
    };
    let near = known.keys().map(|name| (edit_distance(key, name), name)).filter(|(distance, _)| *distance <= 2).min();
    if let Some((_, name)) = near {
        return Some(qualify(name));
    }
    defaults_table().iter().find_map(|(section, fields)| {
        let fields = fields.as_table()?;
        fields.contains_key(key).then(|| format!("{section}.{key}"))
    })
}

/// Levenshtein distance, for typo suggestions.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let substitute = diagonal + usize::from(ca != *cb);
            diagonal = row[j + 1];
            row[j + 1] = substitute.min(row[j] + 1).min(diagonal + 1);
        }
    }
    row[b.len()]
}

/// Overlays `layer` on `base`: tables merge key by key, anything else replaces.
fn merge(base: &mut Table, layer: Table) {
    for (key, value) in layer {
        match (base.get_mut(&key), value) {
            (Some(Value::Table(base_inner)), Value::Table(inner)) => merge(base_inner, inner),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

fn join<'a>(names: impl Iterator<Item = &'a str>) -> String {
    names.collect::<Vec<_>>().join(", ")
}

fn invalid(field: &str, value: impl fmt::Debug, allowed: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { field: field.to_owned(), value: format!("{value:?}"), allowed: allowed.into() }
}

fn check_range<T>(field: &str, value: T, range: RangeInclusive<T>) -> Result<(), ConfigError>
where
    T: PartialOrd + fmt::Debug,
{
    if range.contains(&value) {
        Ok(())
    } else {
        Err(invalid(field, value, format!("{:?}..={:?}", range.start(), range.end())))
    }
}

fn check_at_least<T>(field: &str, value: T, min: T) -> Result<(), ConfigError>
where
    T: PartialOrd + fmt::Debug,
{
    if value >= min {
        Ok(())
    } else {
        Err(invalid(field, value, format!(">= {min:?}")))
    }
}

fn check_one_of(field: &str, value: &str, allowed: &[&str]) -> Result<(), ConfigError> {
    if allowed.contains(&value) {
        Ok(())
    } else {
        let allowed = allowed.iter().map(|name| format!("{name:?}")).collect::<Vec<_>>();
        Err(invalid(field, value, format!("one of {}", allowed.join(", "))))
    }
}

impl Config {
    /// Checks every field against its allowed values; [`load`] calls it.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.experiment.validate()?;
        self.telemetry.validate()?;
        self.actor.validate()?;
        self.buffer.validate()?;
        self.learner.validate()?;
        self.pipeline.validate()
    }

    /// The config as TOML, every field written out; [`load`] reads it back to an equal config.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a Config serializes to TOML: it holds only tables of scalars")
    }

    /// Writes [`Config::to_toml`] to `<dir>/config.<process>.resolved.toml`, creating `dir`, and
    /// returns the file's path.
    pub fn write_resolved(&self, dir: &Path, process: &str) -> Result<PathBuf, ConfigError> {
        fs::create_dir_all(dir).map_err(|source| ConfigError::Write { path: dir.to_owned(), source })?;
        let path = dir.join(format!("config.{process}.resolved.toml"));
        let text = format!("# The configuration the {process} process ran with: defaults, presets, file and --set resolved.\n\n{}", self.to_toml());
        fs::write(&path, text).map_err(|source| ConfigError::Write { path: path.clone(), source })?;
        Ok(path)
    }
}

impl ExperimentConfig {
    /// The validated namespace (validation at load guarantees it is well-formed).
    pub fn namespace(&self) -> crate::names::Namespace {
        crate::names::Namespace::new(&self.namespace).expect("validated at load")
    }

    fn validate(&self) -> Result<(), ConfigError> {
        if crate::names::Namespace::new(&self.namespace).is_err() {
            return Err(invalid("experiment.namespace", &self.namespace, "1 to 32 characters of a-z, 0-9, _ and -, starting with a letter or digit"));
        }
        match self.run_dir.to_str() {
            Some(dir) if !dir.is_empty() => Ok(()),
            _ => Err(invalid("experiment.run_dir", &self.run_dir, "a non-empty UTF-8 path")),
        }
    }
}

impl TelemetryConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if let Err(error) = tracing_subscriber::EnvFilter::try_new(&self.log) {
            return Err(invalid("telemetry.log", &self.log, format!("an env-filter directive like \"info\" or \"warn,learner=debug\" ({error})")));
        }
        let ports = [
            ("telemetry.actor_metrics_port", self.actor_metrics_port),
            ("telemetry.buffer_metrics_port", self.buffer_metrics_port),
            ("telemetry.learner_metrics_port", self.learner_metrics_port),
        ];
        for (i, (field, port)) in ports.iter().enumerate() {
            if let Some((other, _)) = ports[..i].iter().find(|(_, p)| *port != 0 && p == port) {
                return Err(invalid(field, port, format!("0 or a port other than {other}'s")));
            }
        }
        Ok(())
    }
}

impl ActorConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        let name_ok = |name: &str| !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c));
        let env_ok = self.env.split_once('/').is_some_and(|(family, name)| ENV_FAMILIES.contains(&family) && name_ok(name));
        if !env_ok {
            let families = join(ENV_FAMILIES.iter().copied());
            return Err(invalid("actor.env", &self.env, format!("<family>/<name>, family one of {families}, name of letters, digits, _, - and .")));
        }
        check_range("actor.slots", self.slots, 1..=64)?;
        check_at_least("actor.action_timeout_ms", self.action_timeout_ms, 1)
    }
}

impl BufferConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check_at_least("buffer.capacity_steps", self.capacity_steps, 1)?;
        check_range("buffer.chunk_steps", self.chunk_steps, 1..=65536)?;
        check_range("buffer.segment_kib", self.segment_kib, 4..=4 * 1024 * 1024)?;
        check_range("buffer.batch_size", self.batch_size, 1..=4096)?;
        check_range("buffer.batch_length", self.batch_length, 1..=4096)?;
        check_at_least("buffer.lease_timeout_ms", self.lease_timeout_ms, 100)?;
        check_one_of("buffer.on_damage", &self.on_damage, ON_DAMAGE)?;
        if !(self.train_ratio.is_finite() && self.train_ratio > 0.0) {
            return Err(invalid("buffer.train_ratio", self.train_ratio, "a finite number > 0"));
        }
        if self.min_steps > self.capacity_steps {
            return Err(invalid("buffer.min_steps", self.min_steps, format!("0..={} (buffer.capacity_steps)", self.capacity_steps)));
        }
        Ok(())
    }
}

impl LearnerConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        let device_ok = match self.device.as_str() {
            "cpu" | "cuda" => true,
            device => device.strip_prefix("cuda:").is_some_and(|index| !index.is_empty() && index.chars().all(|c| c.is_ascii_digit())),
        };
        if !device_ok {
            return Err(invalid("learner.device", &self.device, "\"cpu\", \"cuda\" or \"cuda:N\""));
        }
        check_one_of("learner.preset", &self.preset, MODEL_PRESETS)?;
        check_at_least("learner.eval_every_env_steps", self.eval_every_env_steps, 1)?;
        check_at_least("learner.check_every_env_steps", self.check_every_env_steps, 1)?;
        check_range("learner.eval_episodes", self.eval_episodes, 1..=1024)?;
        check_range("learner.slots", self.slots, 1..=64)?;
        check_range("learner.eval_slots", self.eval_slots, 1..=64)?;
        if !crate::names::valid_name(&self.dataset) {
            return Err(invalid("learner.dataset", &self.dataset, crate::names::NAME_RULE));
        }
        check_at_least("learner.checkpoint_every_updates", self.checkpoint_every_updates, 1)?;
        check_at_least("learner.log_every_updates", self.log_every_updates, 1)?;
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(invalid("learner.lr", self.lr, "a finite number > 0"));
        }
        check_one_of("learner.behavior", &self.behavior, BEHAVIORS)?;
        if !(0.0..=1.0).contains(&self.w_expl) {
            return Err(invalid("learner.w_expl", self.w_expl, "a number in 0..=1 (w_task = 1 - w_expl)"));
        }
        if self.collect_steps == 0 {
            return Err(invalid("learner.collect_steps", self.collect_steps, ">= 1"));
        }
        check_range("learner.world_model_readers", self.world_model_readers, 0..=4)?;
        Ok(())
    }
}

impl PipelineConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check_at_least("pipeline.steps_per_slot", self.steps_per_slot, 1)?;
        check_one_of("pipeline.policy", &self.policy, PIPELINE_POLICIES)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn strings(items: &[&str]) -> Vec<String> {
        items.iter().map(|item| (*item).to_owned()).collect()
    }

    /// A fresh folder under the system temp dir, unique to this process and test.
    fn scratch_dir(test: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("tandem-proto-config-{}-{test}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn defaults_equal_the_documented_paper_values() {
        let config = Config::default();
        assert_eq!(config.experiment.namespace, "default");
        assert_eq!(config.experiment.run_dir, PathBuf::from("runs/default"));
        assert_eq!(config.experiment.seed, 0);
        assert_eq!(config.telemetry.log, "info");
        assert_eq!(config.telemetry.actor_metrics_port, 0);
        assert_eq!(config.telemetry.buffer_metrics_port, 0);
        assert_eq!(config.telemetry.learner_metrics_port, 0);
        assert_eq!(config.actor.env, "toy/corridor");
        assert_eq!(config.actor.obs, ObsMode::Proprio);
        // Paper, Appendix A, environment hyperparameters: 4 parallel envs, train ratio 512.
        assert_eq!(config.actor.slots, 4);
        assert_eq!(config.buffer.train_ratio, 512.0);
        assert_eq!(config.actor.action_timeout_ms, 120_000);
        assert_eq!(config.actor.max_episode_steps, 0);
        // Paper, Environment Setup: 1M env steps per task, all of them kept.
        assert_eq!(config.buffer.capacity_steps, 1_000_000);
        assert_eq!(config.buffer.chunk_steps, 256);
        assert_eq!(config.buffer.fsync, FsyncPolicy::Chunk);
        // DreamerV3 defaults, which the paper follows: batch 16 sequences of 64 steps.
        assert_eq!(config.buffer.batch_size, 16);
        assert_eq!(config.buffer.batch_length, 64);
        assert_eq!(config.buffer.min_steps, 1024);
        assert_eq!(config.learner.device, "cpu");
        assert_eq!(config.learner.preset, "size12m");
        // Paper, Metrics for Analysis: every 5K env steps, 4 episodes.
        assert_eq!(config.learner.eval_every_env_steps, 5000);
        assert_eq!(config.learner.eval_episodes, 4);
        assert_eq!(config.pipeline.steps_per_slot, 500);
        assert_eq!(config.pipeline.policy, "random");
        config.validate().unwrap();
        assert_eq!(load(None, &[], &[]).unwrap(), config);
    }

    #[test]
    fn an_unknown_field_is_rejected_naming_it() {
        let dir = scratch_dir("unknown-field");
        let file = dir.join("experiment.toml");
        fs::write(&file, "[buffer]\nbatch_sise = 32\n").unwrap();
        let error = load(Some(&file), &[], &[]).unwrap_err();
        assert!(matches!(&error, ConfigError::UnknownField { field, .. } if field == "buffer.batch_sise"));
        let message = error.to_string();
        assert!(message.contains("`buffer.batch_sise`"), "{message}");
        assert!(message.contains("did you mean `buffer.batch_size`"), "{message}");
        assert!(message.contains(&file.display().to_string()), "{message}");

        fs::write(&file, "seed = 3\n").unwrap();
        let error = load(Some(&file), &[], &[]).unwrap_err();
        assert!(matches!(&error, ConfigError::UnknownField { field, .. } if field == "seed"), "{error}");
        assert!(error.to_string().contains("did you mean `experiment.seed`"), "{error}");
        let error = load(None, &[], &strings(&["buffr.batch_size=3"])).unwrap_err();
        assert!(matches!(&error, ConfigError::UnknownField { field, .. } if field == "buffr"), "{error}");
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn an_out_of_range_value_names_field_value_and_allowed_range() {
        let error = load(None, &[], &strings(&["buffer.batch_size=0"])).unwrap_err();
        assert_eq!(error.to_string(), "config field buffer.batch_size = 0 is invalid: allowed 1..=4096");

        let error = load(None, &[], &strings(&["experiment.namespace=Bad Name"])).unwrap_err();
        let message = error.to_string();
        assert!(message.starts_with("config field experiment.namespace = \"Bad Name\" is invalid"), "{message}");

        let error = load(None, &[], &strings(&["actor.env=atari/pong"])).unwrap_err();
        assert!(matches!(&error, ConfigError::Invalid { field, .. } if field == "actor.env"), "{error}");
        let error = load(None, &[], &strings(&["learner.device=gpu"])).unwrap_err();
        assert!(matches!(&error, ConfigError::Invalid { field, .. } if field == "learner.device"), "{error}");
        for bad in ["learner.w_expl=1.5", "learner.w_expl=-0.1", "learner.behavior=\"p2e\""] {
            let error = load(None, &[], &strings(&[bad])).unwrap_err();
            let field = bad.split('=').next().unwrap();
            assert!(matches!(&error, ConfigError::Invalid { field: f, .. } if f == field), "{bad}: {error}");
        }
        let ok = load(None, &[], &strings(&["learner.behavior=\"plan2explore\"", "learner.w_expl=0.5"])).unwrap();
        assert_eq!((ok.learner.behavior.as_str(), ok.learner.w_expl), ("plan2explore", 0.5));
    }

    #[test]
    fn a_wrongly_typed_value_in_a_file_is_reported_with_its_line() {
        let dir = scratch_dir("wrong-type");
        let file = dir.join("experiment.toml");
        fs::write(&file, "[buffer]\nbatch_length = 8\nbatch_size = \"many\"\n").unwrap();
        let message = load(Some(&file), &[], &[]).unwrap_err().to_string();
        assert!(message.contains("line 3"), "{message}");
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn presets_overlay_key_by_key() {
        let available = [("big-batch", "[buffer]\nbatch_size = 32\n")];
        let config = resolve(&available, None, &strings(&["big-batch"]), &[]).unwrap();
        assert_eq!(config.buffer.batch_size, 32);
        assert_eq!(config.buffer.batch_length, BufferConfig::default().batch_length);
        assert_eq!(config.actor, ActorConfig::default());
    }

    #[test]
    fn later_presets_override_earlier_ones() {
        let config = load(None, &strings(&["debug", "ci"]), &[]).unwrap();
        assert_eq!(config.pipeline.steps_per_slot, 100);
        let config = load(None, &strings(&["ci", "debug"]), &[]).unwrap();
        assert_eq!(config.pipeline.steps_per_slot, 200);
    }

    #[test]
    fn shipped_presets_load_and_keep_what_they_do_not_set() {
        let debug = load(None, &strings(&["debug"]), &[]).unwrap();
        assert_eq!(debug.actor.slots, 2);
        assert_eq!(debug.buffer.capacity_steps, 10_000);
        assert_eq!(debug.buffer.chunk_steps, 64);
        assert_eq!(debug.buffer.min_steps, 64);
        assert_eq!(debug.buffer.batch_size, 4);
        assert_eq!(debug.buffer.batch_length, 16);
        assert_eq!(debug.learner.preset, "tiny");
        assert_eq!(debug.pipeline.steps_per_slot, 200);
        assert_eq!(debug.buffer.train_ratio, 512.0);
        assert_eq!(debug.experiment, ExperimentConfig::default());

        let ci = load(None, &strings(&["ci"]), &[]).unwrap();
        assert_eq!(ci.buffer.fsync, FsyncPolicy::Chunk);
        assert_eq!(ci.pipeline.steps_per_slot, 100);
        assert_eq!(ci.actor, debug.actor);
        assert_eq!(ci.buffer, debug.buffer);
        assert_eq!(ci.learner, debug.learner);

        let quick = load(None, &strings(&["ci", "quickstart"]), &[]).unwrap();
        assert_eq!((quick.buffer.batch_size, quick.buffer.batch_length, quick.buffer.min_steps), (8, 16, 256));
        assert_eq!((quick.buffer.train_ratio, quick.learner.lr, quick.learner.warmup_updates), (64.0, 1e-3, 0));
        assert_eq!(quick.buffer.capacity_steps, ci.buffer.capacity_steps, "the rest stays ci's");
    }

    #[test]
    fn an_unknown_preset_is_rejected_listing_the_known_ones() {
        let message = load(None, &strings(&["fast"]), &[]).unwrap_err().to_string();
        assert!(message.contains("`fast`"), "{message}");
        assert!(message.contains("debug, ci"), "{message}");
    }

    #[test]
    fn file_overrides_preset() {
        let dir = scratch_dir("file-over-preset");
        let file = dir.join("experiment.toml");
        fs::write(&file, "[buffer]\nbatch_size = 8\n").unwrap();
        let config = load(Some(&file), &strings(&["debug"]), &[]).unwrap();
        assert_eq!(config.buffer.batch_size, 8);
        assert_eq!(config.buffer.batch_length, 16, "the preset's other keys survive");
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn set_overrides_file() {
        let dir = scratch_dir("set-over-file");
        let file = dir.join("experiment.toml");
        fs::write(&file, "[buffer]\nbatch_size = 8\nbatch_length = 32\n[learner]\ndevice = \"cuda\"\n").unwrap();
        let sets = strings(&["buffer.batch_size=12", "learner.device=cuda:1", "experiment.namespace=007"]);
        let config = load(Some(&file), &[], &sets).unwrap();
        assert_eq!(config.buffer.batch_size, 12);
        assert_eq!(config.buffer.batch_length, 32);
        assert_eq!(config.learner.device, "cuda:1");
        assert_eq!(config.experiment.namespace, "007");
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_set_without_section_or_equals_sign_is_rejected() {
        for arg in ["batch_size=3", "buffer.batch_size", ".batch_size=3"] {
            let error = load(None, &[], &strings(&[arg])).unwrap_err();
            assert!(matches!(error, ConfigError::BadSet { .. }), "{arg}: {error}");
        }
        let error = load(None, &[], &strings(&["seed=3"])).unwrap_err();
        assert!(error.to_string().contains("did you mean `experiment.seed`"), "{error}");
        let error = load(None, &[], &strings(&["buffer.batch_size=many"])).unwrap_err();
        assert!(matches!(error, ConfigError::Parse { .. }), "{error}");
    }

    #[test]
    fn resolved_config_round_trips_through_to_toml_and_load() {
        let sets = strings(&["actor.obs=vision", "buffer.fsync=never", "buffer.train_ratio=256", "experiment.seed=9"]);
        let config = load(None, &strings(&["debug"]), &sets).unwrap();
        let dir = scratch_dir("round-trip");
        let file = dir.join("resolved.toml");
        fs::write(&file, config.to_toml()).unwrap();
        assert_eq!(load(Some(&file), &[], &[]).unwrap(), config);
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn write_resolved_writes_the_file() {
        let dir = scratch_dir("write-resolved");
        let run_dir = dir.join("runs").join("a");
        let config = load(None, &strings(&["ci"]), &[]).unwrap();
        let path = config.write_resolved(&run_dir, "buffer-server").unwrap();
        assert_eq!(path, run_dir.join("config.buffer-server.resolved.toml"));
        assert_eq!(load(Some(&path), &[], &[]).unwrap(), config);
        fs::remove_dir_all(dir).unwrap();
    }
}
