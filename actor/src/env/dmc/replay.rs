//! `actor replay`: a DMC task from a given start state under given actions, one JSON line per
//! agent step. Identical starts across agents are what the paper's per-step analysis needs, and
//! the same files drive dm_control in Python for the reference check (`tests/dmc_reference.rs`).
//!
//! `S.json`: `{"qpos", "qvel", "act", "qacc_warmstart", "time", "task"}`, where `task` maps the model
//! fields the task randomises to element names to values, e.g. reacher's
//! `{"geom_pos": {"target": [x, y, z]}, "geom_size": {"target": [r, 0, 0]}}`. Numbers may be
//! JSON numbers or decimal strings, both read exactly ([`crate::env::mujoco::replay`]).
//! `A.json`: a list of actions, each the task's control vector as dm_control receives it.
//! Output: line `t` = 0 is the start state's observation (reward 0); line `t` ≥ 1 follows agent
//! step `t` (`repeat` control steps): `{"t", "reward", "discount", "obs"}`, in f64 (the env hands the
//! same values to agents as f32).
use std::io::Write;
use std::path::Path;

use serde::Deserialize;

use super::DmcEnv;
pub use crate::env::mujoco::replay::ReplayError;
use crate::env::mujoco::replay::{exact, exact_task, exact_vec, read_json, Actions, TaskFields, Values};
use crate::env::EnvError;

/// The physics state and task parameters a replay starts from (`S.json`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartState {
    #[serde(deserialize_with = "exact_vec")]
    pub qpos: Vec<f64>,
    #[serde(deserialize_with = "exact_vec")]
    pub qvel: Vec<f64>,
    /// Actuator activations (empty for tasks without stateful actuators).
    #[serde(default, deserialize_with = "exact_vec")]
    pub act: Vec<f64>,
    /// The constraint solver's warm start: part of the state that decides the next step.
    #[serde(deserialize_with = "exact_vec")]
    pub qacc_warmstart: Vec<f64>,
    #[serde(deserialize_with = "exact")]
    pub time: f64,
    /// The model fields the task randomises, by element name.
    #[serde(default, deserialize_with = "exact_task")]
    pub task: TaskFields,
}

/// Replays `actions` on `env` (`dmc/<task>`) from `state`, `repeat` control steps per action,
/// writing one JSON line per agent step to `out`.
pub fn replay(env: &str, state: &Path, actions: &Path, repeat: u32, out: &mut impl Write) -> Result<(), ReplayError> {
    let name = env.strip_prefix("dmc/").ok_or_else(|| ReplayError::NotDmc(env.into()))?;
    if !super::IDS.contains(&env) {
        return Err(EnvError::Unknown { id: env.into(), available: super::IDS.join(", ") }.into());
    }
    let start: StartState = read_json(state, "start state (S.json)")?;
    let Actions(actions) = read_json(actions, "action list (A.json)")?;
    let mut dmc = DmcEnv::with_repeat(name, repeat)?;
    dmc.set_start(&start).map_err(ReplayError::Start)?;
    let nu = dmc.ctrl.len();
    let line = |t: usize, reward: f64, obs: &[f64]| serde_json::json!({"t": t, "reward": reward, "discount": 1.0, "obs": obs});
    writeln!(out, "{}", line(0, 0.0, dmc.observation_f64()))?;
    for (index, Values(action)) in actions.into_iter().enumerate() {
        if action.len() != nu {
            return Err(ReplayError::ActionLength { index, got: action.len(), want: nu });
        }
        let (reward, _) = dmc.step_f64(&action);
        writeln!(out, "{}", line(index + 1, reward, dmc.observation_f64()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn start_state_numbers_with_17_digits_are_read_exactly_as_json_numbers() {
        // Without serde_json's `float_roundtrip`, about one in ten of these came back one ulp off.
        let mut rng = proto::rng::SplitMix64::new(9);
        let values: Vec<f64> = (0..2000).map(|_| f64::from_bits(rng.next_u64() >> 2 | 0x3f00_0000_0000_0000)).collect();
        let text: Vec<String> = values.iter().map(|x| format!("{x:.16e}")).collect();
        let json = format!(r#"{{"qpos": [{}], "qvel": [], "qacc_warmstart": [], "time": 0}}"#, text.join(", "));
        let start: StartState = serde_json::from_str(&json).unwrap();
        for (got, t) in start.qpos.iter().zip(&text) {
            assert_eq!(got.to_bits(), t.parse::<f64>().unwrap().to_bits(), "{t}");
        }
    }
}
