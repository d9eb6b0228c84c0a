//! `actor replay` for `metaworld/<task>`: a task from a given start state under given actions, one
//! JSON line per agent step (the DMC replay's idea, [`crate::env::dmc::replay`]).
//!
//! `S.json`: `{"qpos", "qvel", "qacc_warmstart", "time", "mocap_pos", "mocap_quat", "prev_obs",
//! "task"}` (and optionally `ctrl`), where `task` holds the model fields the task sets per episode
//! (`{"body_pos": {name: [x, y, z]}, "site_pos": {…}}`) and the episode's constants its reward
//! reads (`{"episode": {"obj_init_pos", "target_pos", "init_tcp", …}}`, plus the task's own, e.g.
//! lever-pull's `lever_pos_init`); `prev_obs` is the last frame (18 values; after a reset, the
//! frame itself). Numbers may be JSON numbers or exact decimal strings.
//! `A.json`: a list of 4-value actions. Output: line `t` = 0 is the start's observation; line
//! `t` ≥ 1 follows agent step `t` (`repeat` env steps): `{"t", "reward", "success", "obs"}`, f64.
//!
//! Setting a start runs one forward pass. lever-pull's and window-open's resets read their frame
//! (hand, fingers, object) before theirs, so their line 0 differs from the package's reset
//! observation in those 18 values; from step 1 on every value is computed the same way (the
//! previous frame comes from `prev_obs`).
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use mujoco_rs::mujoco_c::mj_resetData;
use serde::Deserialize;

use super::{Episode, Field, MetaworldEnv, OBS_DIM};
use crate::env::mujoco::replay::{exact, exact_task, exact_vec, read_json, Actions, ReplayError, Values};
use crate::env::EnvError;

/// The physics state, task fields and episode constants a replay starts from (`S.json`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartState {
    #[serde(deserialize_with = "exact_vec")]
    pub qpos: Vec<f64>,
    #[serde(deserialize_with = "exact_vec")]
    pub qvel: Vec<f64>,
    #[serde(deserialize_with = "exact_vec")]
    pub qacc_warmstart: Vec<f64>,
    #[serde(deserialize_with = "exact")]
    pub time: f64,
    #[serde(deserialize_with = "exact_vec")]
    pub mocap_pos: Vec<f64>,
    /// (w, x, y, z).
    #[serde(deserialize_with = "exact_vec")]
    pub mocap_quat: Vec<f64>,
    /// The finger controls (optional: every step sets them before it simulates).
    #[serde(default, deserialize_with = "exact_vec")]
    pub ctrl: Vec<f64>,
    /// The last frame: hand, finger opening, objects (18 values).
    #[serde(deserialize_with = "exact_vec")]
    pub prev_obs: Vec<f64>,
    /// `body_pos` / `site_pos` → element → values, and `episode` → constant → values.
    #[serde(deserialize_with = "exact_task")]
    pub task: BTreeMap<String, BTreeMap<String, Vec<f64>>>,
}

fn three(what: &str, v: &[f64]) -> Result<[f64; 3], String> {
    <[f64; 3]>::try_from(v).map_err(|_| format!("{what} needs 3 values, got {}", v.len()))
}

/// Puts `env` into `start` (see the module's documentation), as if a reset had produced it. A
/// start that does not fit is refused before anything changes.
pub(super) fn apply(env: &mut MetaworldEnv, start: &StartState) -> Result<(), String> {
    let (fields, episode) = check(env, start)?;
    for (field, element, pos) in fields {
        match field {
            Field::BodyPos => env.arm.set_body_pos(element, pos),
            Field::SitePos => env.arm.set_site_pos(element, pos),
        }
    }
    env.episode = episode;
    let mocap = env.arm.mocap;
    // SAFETY: model and data belong together; mj_resetData only writes into the data.
    unsafe { mj_resetData(env.arm.data.model().ffi(), env.arm.data.ffi_mut()) };
    let d = &mut env.arm.data;
    if !start.ctrl.is_empty() {
        d.ctrl_mut().copy_from_slice(&start.ctrl);
    }
    d.qpos_mut().copy_from_slice(&start.qpos);
    d.qvel_mut().copy_from_slice(&start.qvel);
    d.qacc_warmstart_mut().copy_from_slice(&start.qacc_warmstart);
    d.mocap_pos_mut()[mocap] = three("mocap_pos", &start.mocap_pos)?;
    d.mocap_quat_mut()[mocap] = [start.mocap_quat[0], start.mocap_quat[1], start.mocap_quat[2], start.mocap_quat[3]];
    d.set_time(start.time);
    env.arm.forward();
    env.prev.copy_from_slice(&start.prev_obs);
    env.obs = env.observe();
    // `observe` made the recomputed frame the last; the next step's previous frame is the one the
    // start recorded (after lever-pull's and window-open's resets the two differ).
    env.prev.copy_from_slice(&start.prev_obs);
    env.path_length = 0;
    env.success = false;
    env.render();
    Ok(())
}

/// A task's model field to set: which, the element's id, the values.
type FieldValue = (Field, usize, [f64; 3]);

/// Checks `start` against `env`'s model and task: every length, and every field and constant
/// named (none unknown, none missing). Returns the model fields to set and the episode.
fn check(env: &MetaworldEnv, start: &StartState) -> Result<(Vec<FieldValue>, Episode), String> {
    let id = format!("metaworld/{}", env.name);
    let d = &env.arm.data;
    for (what, got, want) in [
        ("qpos", start.qpos.len(), d.qpos().len()),
        ("qvel", start.qvel.len(), d.qvel().len()),
        ("qacc_warmstart", start.qacc_warmstart.len(), d.qacc_warmstart().len()),
        ("mocap_pos", start.mocap_pos.len(), 3),
        ("mocap_quat", start.mocap_quat.len(), 4),
        ("prev_obs", start.prev_obs.len(), 18),
        ("ctrl", start.ctrl.len(), if start.ctrl.is_empty() { 0 } else { d.ctrl().len() }),
    ] {
        if got != want {
            return Err(format!("{what} has {got} values; {id} needs {want}"));
        }
    }
    let (fields, extra) = (env.task.fields(), env.task.extra());
    for (group, elements) in &start.task {
        for name in elements.keys() {
            let known = match group.as_str() {
                "episode" => {
                    ["obj_init_pos", "target_pos", "init_tcp", "init_left_pad", "init_right_pad"].contains(&name.as_str())
                        || extra.is_some_and(|(n, _)| n == name)
                }
                g => fields.iter().any(|(f, n)| f.key() == g && n == name),
            };
            if !known {
                return Err(format!(
                    "{id} does not set {group}[{name:?}]; it sets {fields:?} and the episode constants obj_init_pos, target_pos, init_tcp{}",
                    extra.map(|(n, _)| format!(", {n}")).unwrap_or_default()
                ));
            }
        }
    }
    let get = |group: &str, name: &str| {
        start.task.get(group).and_then(|m| m.get(name)).ok_or_else(|| format!("the start state's task object lacks {group}[{name:?}]"))
    };
    let values = fields
        .iter()
        .map(|&(field, name)| Ok((field, env.arm.id(field.object(), name)?, three(&format!("{}[{name:?}]", field.key()), get(field.key(), name)?)?)))
        .collect::<Result<Vec<_>, String>>()?;
    let mut episode = Episode {
        obj_init_pos: three("obj_init_pos", get("episode", "obj_init_pos")?)?,
        target_pos: three("target_pos", get("episode", "target_pos")?)?,
        init_tcp: three("init_tcp", get("episode", "init_tcp")?)?,
        extra: [0.0; 3],
    };
    if let Some((name, n)) = extra {
        let v = get("episode", name)?;
        if v.len() != n {
            return Err(format!("episode[{name:?}] needs {n} values, got {}", v.len()));
        }
        episode.extra[..n].copy_from_slice(v);
    }
    Ok((values, episode))
}

/// Replays `actions` on `env` (`metaworld/<task>`) from `state`, `repeat` env steps per action,
/// writing one JSON line per agent step to `out`.
pub fn replay(env: &str, state: &Path, actions: &Path, repeat: u32, out: &mut impl Write) -> Result<(), ReplayError> {
    let name = env.strip_prefix("metaworld/").ok_or_else(|| ReplayError::NotDmc(env.into()))?;
    if !super::IDS.contains(&env) {
        return Err(EnvError::Unknown { id: env.into(), available: super::IDS.join(", ") }.into());
    }
    let start: StartState = read_json(state, "start state (S.json)")?;
    let Actions(actions) = read_json(actions, "action list (A.json)")?;
    let mut mw = MetaworldEnv::with_repeat(name, repeat, proto::config::ObsMode::Proprio, proto::config::RenderPreset::Fast)?;
    mw.set_start(&start).map_err(ReplayError::Start)?;
    let line =
        |t: usize, reward: f64, success: bool, obs: &[f64; OBS_DIM]| serde_json::json!({"t": t, "reward": reward, "success": success, "obs": obs.as_slice()});
    writeln!(out, "{}", line(0, 0.0, false, mw.observation_f64()))?;
    for (index, Values(action)) in actions.into_iter().enumerate() {
        if action.len() != 4 {
            return Err(ReplayError::ActionLength { index, got: action.len(), want: 4 });
        }
        let (reward, _) = mw.step_f64(&action);
        writeln!(out, "{}", line(index + 1, reward, mw.succeeded(), mw.observation_f64()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use proto::config::{ObsMode, RenderPreset};

    use super::*;

    #[test]
    fn a_start_that_does_not_fit_is_refused_by_name_before_anything_changes() {
        let mut env = MetaworldEnv::new("pick-place", ObsMode::Proprio, RenderPreset::Fast).unwrap();
        let d = &env.arm.data;
        let good = serde_json::json!({
            "qpos": d.qpos(), "qvel": d.qvel(), "qacc_warmstart": d.qacc_warmstart(), "time": 0.0,
            "mocap_pos": [0.0, 0.6, 0.2], "mocap_quat": [1.0, 0.0, 1.0, 0.0], "prev_obs": vec![0.0; 18],
            "task": {"site_pos": {"goal": [0.0, 0.85, 0.1]},
                     "episode": {"obj_init_pos": [0.0, 0.6, 0.02], "target_pos": [0.0, 0.85, 0.1], "init_tcp": [0.0, 0.6, 0.2]}},
        });
        let parse = |v: &serde_json::Value| serde_json::from_value::<StartState>(v.clone()).unwrap();
        env.set_start(&parse(&good)).unwrap();
        assert_eq!(&env.observation_f64()[36..], &[0.0, 0.85, 0.1], "the goal comes from the start");
        let before = *env.observation_f64();
        let mut short = good.clone();
        short["qpos"].as_array_mut().unwrap().pop();
        let mut unknown = good.clone();
        unknown["task"]["body_pos"] = serde_json::json!({"peg": [0.0, 0.0, 0.0]});
        let mut missing = good.clone();
        missing["task"]["episode"].as_object_mut().unwrap().remove("target_pos");
        let mut wrong = good.clone();
        wrong["task"]["site_pos"]["goal"] = serde_json::json!([0.0, 0.85]);
        for (bad, says) in [
            (short, "qpos has"),
            (unknown, "does not set body_pos[\"peg\"]"),
            (missing, "lacks episode[\"target_pos\"]"),
            (wrong, "site_pos[\"goal\"] needs 3 values"),
        ] {
            let err = env.set_start(&parse(&bad)).unwrap_err();
            assert!(err.contains(says), "{err}");
            assert_eq!(env.observation_f64(), &before, "a refused start changes nothing");
        }
    }
}
