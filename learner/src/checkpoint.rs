//! Agent checkpoints: one directory per checkpoint.
//!
//! ```text
//! <dir>/meta.json             format, preset (name and every field), observation and action
//!                             spaces, behaviour (dreamerv3 or plan2explore and its weights),
//!                             optimiser settings, seed, updates, policy calls
//! <dir>/weights.safetensors   the VarStore: world model, policy, critics
//! <dir>/state.safetensors     opt/laprop/{step, nu/i, mu/i}; beh/… slow critics, normalisers
//! <dir>/<side files>          what the caller saves with the agent ([`save_with`]: a learner
//!                             run's counters and batch hash, so they never pair with other weights)
//! ```
//!
//! Written atomically: everything goes into the sibling `.<name>.partial`, each file is synced,
//! then an existing `<dir>` is renamed to `.<name>.previous`, the partial one to `<dir>`, and the
//! previous one removed. A crash leaves either the old or the new complete checkpoint under
//! `<dir>`, or (between the two renames) none there and the old one as `.<name>.previous`,
//! which [`load`] then reads. Loading a checkpoint of another preset, space, behaviour or
//! optimiser setting fails naming both values; the seed and counters are taken from it.
use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::agent::{Agent, TrainStateError};
use crate::nets::ActSpace;
use crate::optim::LaPropConfig;

/// Bumped when the layout or the meaning of the weights changes. 2: the two-hot reward and value
/// heads' bins are raw values `symexp(linspace)` (format 1's heads predicted in symlog space, so
/// their weights would mean something else here).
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
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_owned(), source }
}

fn torch(path: &Path) -> impl FnOnce(tch::TchError) -> CheckpointError + '_ {
    move |source| CheckpointError::Torch { path: path.to_owned(), source }
}

/// The sibling `.<name>.<what>` of `dir`.
fn sibling(dir: &Path, what: &str) -> Result<PathBuf, CheckpointError> {
    let name = dir.file_name().ok_or_else(|| CheckpointError::Io {
        path: dir.to_owned(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "a checkpoint directory needs a name"),
    })?;
    Ok(dir.with_file_name(format!(".{}.{what}", name.to_string_lossy())))
}

fn sync_file(path: &Path) -> Result<(), CheckpointError> {
    fs::File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

fn sync_dir(path: &Path) -> Result<(), CheckpointError> {
    fs::File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

/// Writes `agent` into `dir` atomically (module header).
pub fn save(agent: &Agent, dir: &Path) -> Result<(), CheckpointError> {
    save_with(agent, dir, &[])
}

/// [`save`], with side files `(name, bytes)` written into the same atomic unit.
pub fn save_with(agent: &Agent, dir: &Path, side: &[(&str, Vec<u8>)]) -> Result<(), CheckpointError> {
    let partial = sibling(dir, "partial")?;
    let previous = sibling(dir, "previous")?;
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
    let meta_path = partial.join(META);
    let json = serde_json::to_vec_pretty(&meta_of(agent)).expect("meta serialises");
    fs::write(&meta_path, json).map_err(io(&meta_path))?;
    for f in [&weights, &state_path, &meta_path] {
        sync_file(f)?;
    }
    for (name, bytes) in side {
        let path = partial.join(name);
        fs::write(&path, bytes).map_err(io(&path))?;
        sync_file(&path)?;
    }
    sync_dir(&partial)?;

    if dir.exists() {
        if previous.exists() {
            fs::remove_dir_all(&previous).map_err(io(&previous))?;
        }
        fs::rename(dir, &previous).map_err(io(dir))?;
    }
    fs::rename(&partial, dir).map_err(io(dir))?;
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        sync_dir(parent)?;
    }
    if previous.exists() {
        fs::remove_dir_all(&previous).map_err(io(&previous))?;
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

/// The complete checkpoint saved under `dir`: `dir` itself, or after a crash between the renames
/// of [`save`] `.<name>.previous`; `None` if there is none (a fresh start).
pub fn complete(dir: &Path) -> Option<PathBuf> {
    if dir.join(META).exists() {
        return Some(dir.to_owned());
    }
    sibling(dir, "previous").ok().filter(|p| p.join(META).exists())
}

/// Restores `agent` from `dir` (or, after a crash between the renames of [`save`], from
/// `.<name>.previous`). The settings are compared before anything is overwritten; if a tensor
/// file then turns out unreadable or short, the agent may be partly loaded and should be rebuilt.
pub fn load(agent: &mut Agent, dir: &Path) -> Result<(), CheckpointError> {
    let dir = complete(dir).unwrap_or_else(|| dir.to_owned());
    let saved = read_meta(&dir)?;
    compare(&dir, &saved, &meta_of(agent))?;
    let state_path = dir.join(STATE);
    let state = Tensor::read_safetensors(&state_path).map_err(torch(&state_path))?;
    let weights = dir.join(WEIGHTS);
    agent.vs.load(&weights).map_err(torch(&weights))?;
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
        // The next save replaces both, and the pair moves together.
        save_with(&b, &ckpt, &[("run_state.json", b"second".to_vec())]).unwrap();
        assert_eq!(complete(&ckpt), Some(ckpt.clone()));
        assert_eq!(fs::read(ckpt.join("run_state.json")).unwrap(), b"second");
        assert!(!previous.exists() && !dir.join(".checkpoint.partial").exists());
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
        // Saving over an existing checkpoint replaces it whole and leaves no siblings behind.
        first.save(&ckpt).unwrap();
        let names: Vec<String> = fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        assert_eq!(names, vec!["ckpt".to_owned()]);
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
        // The next save cleans both up.
        b.save(&ckpt).unwrap();
        let names: Vec<String> = fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        assert_eq!(names, vec!["ckpt".to_owned()]);
        fs::remove_dir_all(&dir).unwrap();
    }
}
