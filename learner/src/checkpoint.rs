//! Agent checkpoints: one directory per checkpoint.
//!
//! ```text
//! <dir>/meta.json             format, preset (name and every field), observation and action
//!                             spaces, behaviour (dreamerv3 or plan2explore and its weights),
//!                             optimiser settings, seed, updates, policy calls; the size and
//!                             CRC-32 of every other file; the CRC-32 of meta.json itself
//! <dir>/weights.safetensors   the VarStore: world model, policy, critics
//! <dir>/state.safetensors     opt/laprop/{step, nu/i, mu/i}; beh/… slow critics, normalisers
//! <dir>/<side files>          what the caller saves with the agent ([`save_with`]: a learner
//!                             run's counters and batch hash, so they never pair with other weights)
//! ```
//!
//! Written atomically: everything goes into the sibling `.<name>.partial`, each file is synced,
//! then an existing `<dir>` is renamed to `.<name>.previous` (replacing the one before), and the
//! partial one to `<dir>`. The previous checkpoint is kept as the fallback: a crash leaves either
//! the old or the new complete checkpoint under `<dir>`, or (between the two renames) none there
//! and the old one as `.<name>.previous`; and a checkpoint whose files no longer match their
//! checksums (a flipped bit, a truncated copy) gives way to `.<name>.previous` if that one holds.
//! [`complete`] names the checkpoint to read, [`load`] reads it. With neither usable, loading
//! fails naming the damaged file, the recorded and the found checksum and what to do. Weights or
//! state that are not finite (a run that had diverged) are refused too, naming the tensor.
//!
//! Loading a checkpoint of another preset, space, behaviour or optimiser setting fails naming both
//! values; the seed and counters are taken from it. Format 2 checkpoints of builds before the
//! checksums (no `files` in `meta.json`) still load, unchecked, with a warning.
use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::agent::{Agent, TrainStateError};
use crate::nets::ActSpace;
use crate::optim::LaPropConfig;

/// Bumped when the layout or the meaning of the weights changes. 2: the two-hot reward and value
/// heads' bins are raw values `symexp(linspace)` (format 1's heads predicted in symlog space, so
/// their weights would mean something else here). The checksums came within format 2: they are
/// optional fields, so older format 2 checkpoints load (unchecked).
const FORMAT: u32 = 2;
const META: &str = "meta.json";
const WEIGHTS: &str = "weights.safetensors";
const STATE: &str = "state.safetensors";

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file system operation failed.
    #[error("checkpoint {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// `meta.json` is missing fields or not JSON.
    #[error("checkpoint {path}: meta.json is unreadable: {source}")]
    Meta { path: PathBuf, source: serde_json::Error },
    /// The checkpoint is of another layout version.
    #[error("checkpoint {path} has format {found}, this build reads format {FORMAT}")]
    Format { path: PathBuf, found: u32 },
    /// The checkpoint belongs to an agent built differently.
    #[error("checkpoint {path} was saved with {field} {saved}, but this agent has {field} {agent}; build the agent with the checkpoint's settings")]
    Mismatch { path: PathBuf, field: &'static str, saved: String, agent: String },
    /// The tensors could not be written or read.
    #[error("checkpoint {path}: libtorch failed: {source}")]
    Torch { path: PathBuf, source: tch::TchError },
    /// The optimiser or behaviour state does not fit the agent.
    #[error("checkpoint {path}: {source}")]
    State { path: PathBuf, source: TrainStateError },
    /// A file of the checkpoint is not what was written: its checksum differs from the one
    /// `meta.json` recorded (and the previous checkpoint could not stand in).
    #[error(transparent)]
    Damaged(Box<Damaged>),
    /// A tensor holds NaN or infinite values: the run that saved it had diverged.
    #[error(transparent)]
    NonFinite(Box<NonFinite>),
}

/// [`CheckpointError::Damaged`].
#[derive(Debug, thiserror::Error)]
#[error(
    "checkpoint file {} is damaged: meta.json recorded {expected}, the file has {actual}{previous}; restore the file (or the whole checkpoint folder {}) from a copy, or move {} aside to start over",
    file.display(),
    checkpoint.display(),
    owner.display()
)]
pub struct Damaged {
    /// The damaged file.
    pub file: PathBuf,
    /// What `meta.json` recorded: `crc32 <8 hex digits> over <n> bytes`.
    pub expected: String,
    /// What the file has now.
    pub actual: String,
    /// The checkpoint folder the file is in.
    pub checkpoint: PathBuf,
    /// The folder holding the checkpoint (a learner's folder).
    pub owner: PathBuf,
    /// Why `.<name>.previous` could not be used instead (empty when not tried).
    pub previous: String,
}

/// [`CheckpointError::NonFinite`].
#[derive(Debug, thiserror::Error)]
#[error(
    "checkpoint file {}: tensor {tensor} holds {bad} non-finite values (NaN or infinite) of {numel}{others}: the run that saved it had diverged; resume from an earlier checkpoint (put it in place of {}), or move {} aside to start over",
    file.display(),
    checkpoint.display(),
    owner.display()
)]
pub struct NonFinite {
    /// The tensor file.
    pub file: PathBuf,
    /// The first such tensor (by name).
    pub tensor: String,
    /// Its values that are NaN or infinite, and all its values.
    pub bad: i64,
    pub numel: i64,
    /// `, and N other tensors do` when there are more.
    pub others: String,
    /// The checkpoint folder, and the folder holding it.
    pub checkpoint: PathBuf,
    pub owner: PathBuf,
}

/// `ObsSpace` as it is written to `meta.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObsMeta {
    image: Option<(i64, i64, i64)>,
    vector: Option<i64>,
}

/// `ActSpace` as it is written to `meta.json`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
enum ActMeta {
    Discrete(i64),
    Continuous(i64),
}

/// The size and CRC-32 (IEEE, the one zlib and `crc32` compute) of one file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSum {
    bytes: u64,
    /// 8 lowercase hex digits.
    crc32: String,
}

impl std::fmt::Display for FileSum {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "crc32 {} over {} bytes", self.crc32, self.bytes)
    }
}

/// The contents of `meta.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Meta {
    format: u32,
    preset: String,
    /// Every preset field, so a preset whose definition changed is caught too.
    preset_config: serde_json::Value,
    obs: ObsMeta,
    act: ActMeta,
    /// `null` for DreamerV3, `[w_task, w_expl]` for Plan2Explore.
    explore: Option<(f64, f64)>,
    optimizer: LaPropConfig,
    seed: u64,
    updates: u64,
    policy_calls: u64,
    /// Every other file of the checkpoint (weights, state, side files) by name; absent in
    /// checkpoints of builds before the checksums.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    files: Option<BTreeMap<String, FileSum>>,
    /// CRC-32 of this struct as compact JSON without this field ([`meta_crc`]), so a damaged
    /// counter or setting in `meta.json` shows too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    meta_crc32: Option<String>,
}

fn meta_of(agent: &Agent) -> Meta {
    let cfg = agent.config();
    Meta {
        format: FORMAT,
        preset: cfg.preset.name.clone(),
        preset_config: serde_json::to_value(&cfg.preset).expect("a preset serialises"),
        obs: ObsMeta { image: cfg.obs.image, vector: cfg.obs.vector },
        act: match cfg.act {
            ActSpace::Discrete(n) => ActMeta::Discrete(n),
            ActSpace::Continuous(n) => ActMeta::Continuous(n),
        },
        explore: cfg.explore,
        optimizer: agent.opt_cfg,
        seed: cfg.seed,
        updates: agent.updates,
        policy_calls: agent.policy_calls,
        files: None,
        meta_crc32: None,
    }
}

/// The CRC-32 of `meta` without its own checksum, as compact JSON (floats round-trip, so the
/// parsed file renders to the same bytes).
fn meta_crc(meta: &Meta) -> String {
    let bare = Meta { meta_crc32: None, ..meta.clone() };
    format!("{:08x}", crc32fast::hash(&serde_json::to_vec(&bare).expect("meta serialises")))
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_owned(), source }
}

fn torch(path: &Path) -> impl FnOnce(tch::TchError) -> CheckpointError + '_ {
    move |source| CheckpointError::Torch { path: path.to_owned(), source }
}

fn invalid(path: &Path, what: String) -> CheckpointError {
    CheckpointError::Io { path: path.to_owned(), source: std::io::Error::new(std::io::ErrorKind::InvalidData, what) }
}

/// The sibling `.<name>.<what>` of `dir`.
fn sibling(dir: &Path, what: &str) -> Result<PathBuf, CheckpointError> {
    let name = dir.file_name().ok_or_else(|| CheckpointError::Io {
        path: dir.to_owned(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "a checkpoint directory needs a name"),
    })?;
    Ok(dir.with_file_name(format!(".{}.{what}", name.to_string_lossy())))
}

/// The folder holding checkpoint `dir` (what to move aside to start over).
fn owner(dir: &Path) -> PathBuf {
    dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")).to_owned()
}

fn sync_file(path: &Path) -> Result<(), CheckpointError> {
    fs::File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

fn sync_dir(path: &Path) -> Result<(), CheckpointError> {
    fs::File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

/// A CRC-32 and byte count taking what is written to it.
struct Summer(crc32fast::Hasher, u64);

impl Write for Summer {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.update(buf);
        self.1 += buf.len() as u64;
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// The size and CRC-32 of the file at `path`, read in pieces.
fn sum_file(path: &Path) -> Result<FileSum, CheckpointError> {
    let mut file = fs::File::open(path).map_err(io(path))?;
    let mut sum = Summer(crc32fast::Hasher::new(), 0);
    std::io::copy(&mut file, &mut sum).map_err(io(path))?;
    Ok(FileSum { bytes: sum.1, crc32: format!("{:08x}", sum.0.finalize()) })
}

/// A name that stays inside the checkpoint folder: no separator, not `.` or `..`.
fn plain_name(name: &str) -> bool {
    !name.is_empty() && name != "." && name != ".." && !name.contains(['/', '\\', '\0'])
}

/// Writes `agent` into `dir` atomically (module header).
pub fn save(agent: &Agent, dir: &Path) -> Result<(), CheckpointError> {
    save_with(agent, dir, &[])
}

/// [`save`], with side files `(name, bytes)` written into the same atomic unit (and covered by
/// the checksums).
pub fn save_with(agent: &Agent, dir: &Path, side: &[(&str, Vec<u8>)]) -> Result<(), CheckpointError> {
    let partial = sibling(dir, "partial")?;
    let previous = sibling(dir, "previous")?;
    for (name, _) in side {
        if !plain_name(name) || [META, WEIGHTS, STATE].contains(name) {
            return Err(CheckpointError::Io {
                path: dir.join(name),
                source: std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("{name:?} cannot be a side file of a checkpoint")),
            });
        }
    }
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        fs::create_dir_all(parent).map_err(io(parent))?;
    }
    if partial.exists() {
        fs::remove_dir_all(&partial).map_err(io(&partial))?;
    }
    fs::create_dir(&partial).map_err(io(&partial))?;

    // Host copies, so a CUDA agent writes the same file as a CPU one.
    let mut vars: Vec<(String, Tensor)> = agent.vs.variables().into_iter().map(|(k, v)| (k, v.detach().to_device(Device::Cpu).contiguous())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let weights = partial.join(WEIGHTS);
    Tensor::write_safetensors(&vars, &weights).map_err(torch(&weights))?;
    let mut state: Vec<(String, Tensor)> = agent.opt.state().into_iter().map(|(k, v)| (format!("opt/{k}"), v)).collect();
    state.extend(agent.behavior_state());
    let state: Vec<(String, Tensor)> = state.into_iter().map(|(k, v)| (k, v.to_device(Device::Cpu).contiguous())).collect();
    let state_path = partial.join(STATE);
    Tensor::write_safetensors(&state, &state_path).map_err(torch(&state_path))?;
    let mut files = BTreeMap::new();
    for (name, path) in [(WEIGHTS, &weights), (STATE, &state_path)] {
        sync_file(path)?;
        files.insert(name.to_owned(), sum_file(path)?);
    }
    for (name, bytes) in side {
        let path = partial.join(name);
        fs::write(&path, bytes).map_err(io(&path))?;
        sync_file(&path)?;
        let mut h = crc32fast::Hasher::new();
        h.update(bytes);
        files.insert((*name).to_owned(), FileSum { bytes: bytes.len() as u64, crc32: format!("{:08x}", h.finalize()) });
    }
    let mut meta = Meta { files: Some(files), ..meta_of(agent) };
    meta.meta_crc32 = Some(meta_crc(&meta));
    let meta_path = partial.join(META);
    let json = serde_json::to_vec_pretty(&meta).expect("meta serialises");
    fs::write(&meta_path, json).map_err(io(&meta_path))?;
    sync_file(&meta_path)?;
    sync_dir(&partial)?;

    if dir.exists() {
        // The checkpoint being replaced becomes the fallback, unless it is damaged and the one
        // before it holds: then that one stays the fallback.
        let keep_previous = previous.exists() && verify(dir).is_err() && verify(&previous).is_ok();
        if keep_previous {
            tracing::warn!(damaged = %dir.display(), kept = %previous.display(), "the checkpoint being replaced does not match its checksums: removing it and keeping the previous one as the fallback");
            fs::remove_dir_all(dir).map_err(io(dir))?;
        } else {
            if previous.exists() {
                fs::remove_dir_all(&previous).map_err(io(&previous))?;
            }
            fs::rename(dir, &previous).map_err(io(dir))?;
        }
    }
    fs::rename(&partial, dir).map_err(io(dir))?;
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        sync_dir(parent)?;
    }
    Ok(())
}

fn read_meta(dir: &Path) -> Result<Meta, CheckpointError> {
    let path = dir.join(META);
    let bytes = fs::read(&path).map_err(io(&path))?;
    let value: serde_json::Value = serde_json::from_slice(&bytes).map_err(|source| CheckpointError::Meta { path: path.clone(), source })?;
    let found = value.get("format").and_then(|f| f.as_u64()).unwrap_or(0) as u32;
    if found != FORMAT {
        return Err(CheckpointError::Format { path: dir.to_owned(), found });
    }
    serde_json::from_value(value).map_err(|source| CheckpointError::Meta { path, source })
}

/// Reads `dir`'s `meta.json` and checks it and every file it lists against their checksums.
fn verify(dir: &Path) -> Result<Meta, CheckpointError> {
    let meta = read_meta(dir)?;
    let damaged = |file: PathBuf, expected: String, actual: String| {
        CheckpointError::Damaged(Box::new(Damaged { file, expected, actual, checkpoint: dir.to_owned(), owner: owner(dir), previous: String::new() }))
    };
    if let Some(want) = &meta.meta_crc32 {
        let got = meta_crc(&meta);
        if &got != want {
            return Err(damaged(dir.join(META), format!("crc32 {want} for its own contents"), format!("crc32 {got}")));
        }
    }
    for (name, want) in meta.files.iter().flatten() {
        let path = dir.join(name);
        if !plain_name(name) {
            return Err(invalid(&dir.join(META), format!("lists {name:?}, which is not a file name")));
        }
        let got = sum_file(&path)?;
        if &got != want {
            return Err(damaged(path, want.to_string(), got.to_string()));
        }
    }
    Ok(meta)
}

/// A short account of why a checkpoint cannot be used, for another checkpoint's error.
fn short(e: &CheckpointError) -> String {
    match e {
        CheckpointError::Damaged(d) => format!("{} is damaged too ({}, not {})", d.file.display(), d.actual, d.expected),
        e => e.to_string(),
    }
}

/// The checkpoint to read for `dir` and its verified meta: `dir` if its files match their
/// checksums, else `.<name>.previous` if that one's do (a warning says which file failed), else
/// `dir`'s error (naming `.previous`'s too).
fn resolve(dir: &Path) -> Result<(PathBuf, Meta), CheckpointError> {
    let err = match verify(dir) {
        Ok(meta) => return Ok((dir.to_owned(), meta)),
        Err(e) => e,
    };
    let previous = sibling(dir, "previous")?;
    let fallback = if previous.join(META).exists() { Some(verify(&previous)) } else { None };
    match fallback {
        Some(Ok(meta)) => {
            if dir.exists() {
                tracing::warn!(checkpoint = %dir.display(), error = %err, previous = %previous.display(), "the checkpoint is unusable: using the previous checkpoint, whose files match their checksums");
            } else {
                tracing::info!(previous = %previous.display(), "no checkpoint under {} (a save was cut off between its renames): using the previous one", dir.display());
            }
            Ok((previous, meta))
        }
        // Only the previous checkpoint is there (a crash between the renames): its error.
        Some(Err(e)) if !dir.exists() => Err(e),
        fallback => Err(match err {
            CheckpointError::Damaged(mut d) => {
                d.previous = match fallback {
                    Some(Err(e)) => format!("; the previous checkpoint {} cannot stand in: {}", previous.display(), short(&e)),
                    _ => format!("; there is no previous checkpoint ({}) to fall back to", previous.display()),
                };
                CheckpointError::Damaged(d)
            }
            e => e,
        }),
    }
}

/// Fails on the first field where the checkpoint and the agent differ.
fn compare(dir: &Path, saved: &Meta, agent: &Meta) -> Result<(), CheckpointError> {
    let fields: [(&'static str, String, String); 6] = [
        ("preset", json(&saved.preset), json(&agent.preset)),
        ("preset settings", json(&saved.preset_config), json(&agent.preset_config)),
        ("observation space", json(&saved.obs), json(&agent.obs)),
        ("action space", json(&saved.act), json(&agent.act)),
        ("explore weights", json(&saved.explore), json(&agent.explore)),
        ("optimizer", json(&saved.optimizer), json(&agent.optimizer)),
    ];
    for (field, s, a) in fields {
        if s != a {
            return Err(CheckpointError::Mismatch { path: dir.to_owned(), field, saved: s, agent: a });
        }
    }
    Ok(())
}

/// The JSON rendering of a meta field, for comparing and for the mismatch message.
fn json<T: Serialize>(value: &T) -> String {
    serde_json::to_string(value).unwrap_or_else(|e| format!("<{e}>"))
}

/// Fails naming the first tensor of `file` (by name) that holds NaN or infinite values.
fn finite(dir: &Path, file: &Path, tensors: &[(String, Tensor)]) -> Result<(), CheckpointError> {
    let mut bad = Vec::new();
    for (name, t) in tensors {
        if matches!(t.kind(), Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16) {
            let n =
                t.f_isfinite().and_then(|f| f.f_logical_not()).and_then(|f| f.f_sum(Kind::Int64)).and_then(|f| f.f_int64_value(&[])).map_err(torch(file))?;
            if n > 0 {
                bad.push((name, n, t.numel() as i64));
            }
        }
    }
    bad.sort();
    match bad.first() {
        None => Ok(()),
        Some(&(tensor, bad_n, numel)) => Err(CheckpointError::NonFinite(Box::new(NonFinite {
            file: file.to_owned(),
            tensor: tensor.clone(),
            bad: bad_n,
            numel,
            others: match bad.len() - 1 {
                0 => String::new(),
                1 => ", and 1 other tensor does".to_owned(),
                n => format!(", and {n} other tensors do"),
            },
            checkpoint: dir.to_owned(),
            owner: owner(dir),
        }))),
    }
}

/// The complete checkpoint saved under `dir` that [`load`] reads: `dir` itself if its files match
/// their checksums; else `.<name>.previous` if that one's do (after a crash between the renames
/// of [`save`], or when `dir` is damaged; a warning names the failed file); else `dir` (or the
/// previous one if only it is there), which [`load`] then refuses saying why; `None` if there is
/// no checkpoint at all (a fresh start).
pub fn complete(dir: &Path) -> Option<PathBuf> {
    let previous = sibling(dir, "previous").ok().filter(|p| p.join(META).exists());
    if !dir.join(META).exists() && previous.is_none() {
        return None;
    }
    Some(match resolve(dir) {
        Ok((found, _)) => found,
        Err(_) if dir.join(META).exists() => dir.to_owned(),
        Err(_) => previous.unwrap_or_else(|| dir.to_owned()),
    })
}

/// Restores `agent` from `dir` (or from `.<name>.previous`, as [`complete`] picks). The files are
/// checked against their checksums, the settings compared and the tensors checked to be finite
/// and to fit before anything is overwritten.
pub fn load(agent: &mut Agent, dir: &Path) -> Result<(), CheckpointError> {
    let (dir, saved) = resolve(dir)?;
    if saved.files.is_none() {
        tracing::warn!(checkpoint = %dir.display(), "the checkpoint has no checksums (written by an older build): loading it unchecked; the next one written has them");
    }
    compare(&dir, &saved, &meta_of(agent))?;
    let weights_path = dir.join(WEIGHTS);
    let weights = Tensor::read_safetensors(&weights_path).map_err(torch(&weights_path))?;
    finite(&dir, &weights_path, &weights)?;
    let state_path = dir.join(STATE);
    let state = Tensor::read_safetensors(&state_path).map_err(torch(&state_path))?;
    finite(&dir, &state_path, &state)?;
    // Every variable is found and fits before any is overwritten.
    let weights: BTreeMap<String, Tensor> = weights.into_iter().collect();
    let mut pairs = Vec::new();
    for (name, var) in agent.vs.variables() {
        let src = weights.get(&name).ok_or_else(|| CheckpointError::Torch {
            path: weights_path.clone(),
            source: tch::TchError::TensorNameNotFound(name.clone(), weights_path.display().to_string()),
        })?;
        if src.size() != var.size() {
            return Err(CheckpointError::Torch {
                path: weights_path.clone(),
                source: tch::TchError::Shape(format!("{name} is {:?} in the file, {:?} in the agent", src.size(), var.size())),
            });
        }
        pairs.push((var, src));
    }
    tch::no_grad(|| pairs.into_iter().try_for_each(|(mut var, src)| var.f_copy_(src).map(|_| ()))).map_err(torch(&weights_path))?;
    agent.load_train_state(&state).map_err(|source| CheckpointError::State { path: dir.clone(), source })?;
    agent.cfg.seed = saved.seed;
    agent.updates = saved.updates;
    agent.policy_calls = saved.policy_calls;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::{synthetic_batch, AgentConfig, AgentError};
    use crate::nets::ObsSpace;
    use crate::preset::Preset;

    const OBS: ObsSpace = ObsSpace { image: None, vector: Some(5) };
    const ACT: ActSpace = ActSpace::Discrete(3);

    fn agent(preset: Preset, obs: ObsSpace, act: ActSpace, seed: u64) -> Agent {
        let cfg = AgentConfig { preset, obs, act, device: Device::Cpu, seed, explore: None };
        Agent::with_optimizer(cfg, LaPropConfig { lr: 1e-3, warmup: 5, ..LaPropConfig::default() }).unwrap()
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("learner-ckpt-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// The names in `dir`, sorted.
    fn names(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        names.sort();
        names
    }

    /// Flips the lowest bit of the byte in the middle of `path`.
    fn flip_a_byte(path: &Path) {
        let mut bytes = fs::read(path).unwrap();
        let at = bytes.len() / 2;
        bytes[at] ^= 1;
        fs::write(path, bytes).unwrap();
    }

    /// Two checkpoints under `<scratch>/checkpoint`: seed 1's (now `.checkpoint.previous`) and,
    /// in place, seed 2's, each with its `run_state.json`.
    fn two_checkpoints(name: &str) -> (PathBuf, PathBuf, PathBuf) {
        let dir = scratch(name);
        let ckpt = dir.join("checkpoint");
        save_with(&agent(Preset::tiny(), OBS, ACT, 1), &ckpt, &[("run_state.json", b"{\"first\": 1}".to_vec())]).unwrap();
        save_with(&agent(Preset::tiny(), OBS, ACT, 2), &ckpt, &[("run_state.json", b"{\"second\": 2}".to_vec())]).unwrap();
        let previous = dir.join(".checkpoint.previous");
        assert_eq!(read_meta(&previous).unwrap().seed, 1);
        (dir, ckpt, previous)
    }

    #[test]
    fn a_flipped_byte_in_any_file_of_a_checkpoint_falls_back_to_the_previous_one() {
        for file in [WEIGHTS, STATE, "run_state.json", META] {
            let (dir, ckpt, previous) = two_checkpoints(&format!("flip-{file}"));
            flip_a_byte(&ckpt.join(file));
            // What the learner does: the checkpoint to resume from, then the agent loaded from it.
            assert_eq!(complete(&ckpt), Some(previous.clone()), "{file}: the previous checkpoint is the one to resume from");
            let mut b = agent(Preset::tiny(), OBS, ACT, 9);
            b.load(&complete(&ckpt).unwrap()).unwrap();
            assert_eq!(b.config().seed, 1, "{file}: loaded from the previous checkpoint");
            // Loading the damaged folder itself falls back the same way.
            let mut c = agent(Preset::tiny(), OBS, ACT, 9);
            c.load(&ckpt).unwrap();
            assert_eq!(c.config().seed, 1, "{file}");
            // The next save does not make the damaged checkpoint the fallback.
            save_with(&b, &ckpt, &[("run_state.json", b"{\"third\": 3}".to_vec())]).unwrap();
            assert_eq!(names(&dir), vec![".checkpoint.previous".to_owned(), "checkpoint".to_owned()]);
            assert_eq!(verify(&previous).unwrap().seed, 1, "{file}: the previous checkpoint stays the fallback");
            assert_eq!(verify(&ckpt).unwrap().seed, 1, "{file}: the new one is in place");
            fs::remove_dir_all(&dir).unwrap();
        }
    }

    #[test]
    fn a_damaged_checkpoint_without_a_sound_previous_one_is_refused_naming_the_file_and_both_checksums() {
        let (dir, ckpt, previous) = two_checkpoints("both");
        let weights = ckpt.join(WEIGHTS);
        let want = verify(&ckpt).unwrap().files.unwrap()[WEIGHTS].crc32.clone();
        flip_a_byte(&weights);
        flip_a_byte(&previous.join(STATE));
        let got = format!("{:08x}", crc32fast::hash(&fs::read(&weights).unwrap()));
        assert_ne!(want, got);
        // The damaged checkpoint is the one to resume from, so that loading it says why not.
        assert_eq!(complete(&ckpt), Some(ckpt.clone()));
        let mut b = agent(Preset::tiny(), OBS, ACT, 9);
        let err = b.load(&ckpt).unwrap_err();
        assert!(matches!(err, AgentError::Checkpoint(CheckpointError::Damaged(_))), "{err:?}");
        let msg = err.to_string();
        for part in [
            weights.display().to_string(),
            want,
            got,
            previous.join(STATE).display().to_string(),
            "restore".to_owned(),
            format!("move {} aside", dir.display()),
        ] {
            assert!(msg.contains(&part), "{part:?} in: {msg}");
        }
        // Without any previous checkpoint, the same.
        fs::remove_dir_all(&previous).unwrap();
        let msg = b.load(&ckpt).unwrap_err().to_string();
        assert!(msg.contains(&weights.display().to_string()) && msg.contains("no previous checkpoint"), "{msg}");
        assert_eq!(b.config().seed, 9, "nothing was loaded");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_checkpoint_with_a_non_finite_weight_is_refused_naming_the_tensor_and_the_file() {
        let dir = scratch("nan");
        let ckpt = dir.join("ckpt");
        let a = agent(Preset::tiny(), OBS, ACT, 1);
        let mut vars: Vec<(String, Tensor)> = a.vs.variables().into_iter().collect();
        vars.sort_by(|x, y| x.0.cmp(&y.0));
        let (name, var) = &vars[vars.len() / 2];
        let _ = tch::no_grad(|| var.flatten(0, -1).get(0).fill_(f64::NAN));
        // Its checksums hold: it was saved so.
        a.save(&ckpt).unwrap();
        assert_eq!(complete(&ckpt), Some(ckpt.clone()));
        let mut b = agent(Preset::tiny(), OBS, ACT, 9);
        let err = b.load(&ckpt).unwrap_err();
        assert!(matches!(err, AgentError::Checkpoint(CheckpointError::NonFinite(_))), "{err:?}");
        let msg = err.to_string();
        assert!(msg.contains(&format!("tensor {name} ")) && msg.contains(&ckpt.join(WEIGHTS).display().to_string()), "{msg}");
        assert_eq!(b.config().seed, 9, "nothing was loaded");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_checkpoint_of_a_build_before_the_checksums_still_loads() {
        let dir = scratch("old");
        let ckpt = dir.join("ckpt");
        save_with(&agent(Preset::tiny(), OBS, ACT, 5), &ckpt, &[("run_state.json", b"{}".to_vec())]).unwrap();
        let meta = ckpt.join(META);
        let mut value: serde_json::Value = serde_json::from_slice(&fs::read(&meta).unwrap()).unwrap();
        let fields = value.as_object_mut().unwrap();
        assert!(fields.remove("files").is_some() && fields.remove("meta_crc32").is_some());
        fs::write(&meta, serde_json::to_vec_pretty(&value).unwrap()).unwrap();
        assert_eq!(complete(&ckpt), Some(ckpt.clone()));
        let mut b = agent(Preset::tiny(), OBS, ACT, 9);
        b.load(&ckpt).unwrap();
        assert_eq!(b.config().seed, 5);
        // The next save over it writes the checksums.
        b.save(&ckpt).unwrap();
        assert!(verify(&ckpt).unwrap().files.is_some());
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn side_files_stay_with_their_weights_and_a_crash_between_the_renames_leaves_the_previous_pair() {
        let dir = scratch("side");
        let ckpt = dir.join("checkpoint");
        assert_eq!(complete(&ckpt), None, "nothing saved yet");
        let a = agent(Preset::tiny(), OBS, ACT, 1);
        save_with(&a, &ckpt, &[("run_state.json", b"first".to_vec())]).unwrap();
        assert_eq!(complete(&ckpt), Some(ckpt.clone()));
        assert_eq!(fs::read(ckpt.join("run_state.json")).unwrap(), b"first");
        // A crash after the old checkpoint was moved aside and before the new one took its place.
        let previous = dir.join(".checkpoint.previous");
        fs::rename(&ckpt, &previous).unwrap();
        fs::create_dir(dir.join(".checkpoint.partial")).unwrap();
        let found = complete(&ckpt).expect("the previous checkpoint is found");
        assert_eq!(found, previous);
        assert_eq!(fs::read(found.join("run_state.json")).unwrap(), b"first", "its own side file");
        let mut b = agent(Preset::tiny(), OBS, ACT, 2);
        b.load(&ckpt).unwrap();
        assert_eq!(b.config().seed, 1, "loaded from the previous checkpoint");
        // The next save puts the pair in place and keeps the previous one as the fallback.
        save_with(&b, &ckpt, &[("run_state.json", b"second".to_vec())]).unwrap();
        assert_eq!(complete(&ckpt), Some(ckpt.clone()));
        assert_eq!(fs::read(ckpt.join("run_state.json")).unwrap(), b"second");
        assert_eq!(fs::read(previous.join("run_state.json")).unwrap(), b"first");
        assert!(!dir.join(".checkpoint.partial").exists());
    }

    #[test]
    fn resuming_from_a_checkpoint_reproduces_the_next_losses_bit_for_bit() {
        // libtorch's generator is process-wide: a test running beside this one in another
        // thread would draw from it between our re-seeds. So the check runs alone, in a child
        // process of this test binary.
        if crate::testing::ran_alone_in_child("checkpoint::tests::resuming_from_a_checkpoint_reproduces_the_next_losses_bit_for_bit") {
            return;
        }
        // Expected: the two losses after the save, as the uninterrupted agent computed them;
        // warm-up 5 makes the learning rate change across the save, so a lost step counter shows.
        let dir = scratch("resume");
        let ckpt = dir.join("ckpt");
        let batch = synthetic_batch(3, 8, &OBS, &ACT, Device::Cpu);
        let keys = ["loss/total", "loss/model", "loss/policy", "loss/value", "loss/repval", "opt/grad_norm"];
        let record = |a: &mut Agent| -> Vec<Vec<f64>> {
            (0..2)
                .map(|_| {
                    let m = a.train(&batch).unwrap();
                    keys.iter().map(|k| m[*k]).collect()
                })
                .collect()
        };
        let mut first = agent(Preset::tiny(), OBS, ACT, 11);
        for _ in 0..3 {
            first.train(&batch).unwrap();
        }
        first.save(&ckpt).unwrap();
        let want = record(&mut first);
        // A fresh agent built with another seed: the checkpoint's seed and counters take over.
        let mut resumed = agent(Preset::tiny(), OBS, ACT, 99);
        resumed.load(&ckpt).unwrap();
        assert_eq!(resumed.updates(), 3);
        let got = record(&mut resumed);
        assert_eq!(got, want, "losses after resuming ({keys:?})");
        // Saving over an existing checkpoint replaces it whole; the one it replaces is kept as
        // the fallback, and nothing else is left behind.
        first.save(&ckpt).unwrap();
        assert_eq!(names(&dir), vec![".ckpt.previous".to_owned(), "ckpt".to_owned()]);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn loading_a_checkpoint_of_another_preset_or_space_names_both() {
        let dir = scratch("mismatch");
        let ckpt = dir.join("ckpt");
        agent(Preset::tiny(), OBS, ACT, 1).save(&ckpt).unwrap();
        let cases = [
            (agent(Preset::size1m(), OBS, ACT, 1), "preset", "\"tiny\"", "\"size1m\""),
            (agent(Preset::tiny(), ObsSpace { image: None, vector: Some(6) }, ACT, 1), "observation space", "\"vector\":5", "\"vector\":6"),
            (agent(Preset::tiny(), OBS, ActSpace::Continuous(3), 1), "action space", "{\"discrete\":3}", "{\"continuous\":3}"),
        ];
        for (mut other, field, saved, theirs) in cases {
            let err = other.load(&ckpt).unwrap_err();
            assert!(matches!(err, AgentError::Checkpoint(CheckpointError::Mismatch { .. })), "{err:?}");
            let msg = err.to_string();
            assert!(msg.contains(field) && msg.contains(saved) && msg.contains(theirs), "{msg}");
        }
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_crash_between_the_renames_leaves_the_previous_checkpoint_loadable() {
        let dir = scratch("crash");
        let ckpt = dir.join("ckpt");
        let a = agent(Preset::tiny(), OBS, ACT, 3);
        a.save(&ckpt).unwrap();
        // What save leaves after renaming the old checkpoint away and before moving the new in.
        fs::rename(&ckpt, dir.join(".ckpt.previous")).unwrap();
        fs::create_dir(dir.join(".ckpt.partial")).unwrap();
        let mut b = agent(Preset::tiny(), OBS, ACT, 4);
        b.load(&ckpt).unwrap();
        assert_eq!(b.config().seed, 3);
        // The next save takes the partial one away; the previous one stays the fallback.
        b.save(&ckpt).unwrap();
        assert_eq!(names(&dir), vec![".ckpt.previous".to_owned(), "ckpt".to_owned()]);
        assert_eq!(read_meta(&dir.join(".ckpt.previous")).unwrap().seed, 3);
        fs::remove_dir_all(&dir).unwrap();
    }
}
