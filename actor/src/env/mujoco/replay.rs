//! What `actor replay` reads and how it fails, for both MuJoCo families (`dmc::replay`,
//! `metaworld::replay`): numbers that may be JSON numbers or decimal strings, both read exactly
//! (the workspace builds serde_json with `float_roundtrip`, without which it reads about one
//! 17-digit number in ten one ulp off), the action list, and the error.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Deserializer};

use crate::env::EnvError;

/// A number as a JSON number or a decimal string (exact).
#[derive(Deserialize)]
#[serde(untagged)]
pub(crate) enum Num {
    Number(f64),
    Text(String),
}

impl Num {
    fn value<E: serde::de::Error>(self) -> Result<f64, E> {
        match self {
            Num::Number(x) => Ok(x),
            Num::Text(s) => s.trim().parse().map_err(|_| E::custom(format!("{s:?} is not a number"))),
        }
    }
}

pub(crate) fn exact<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Num::deserialize(d)?.value()
}

pub(crate) fn exact_vec<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    Vec::<Num>::deserialize(d)?.into_iter().map(Num::value).collect()
}

#[derive(Deserialize)]
pub(crate) struct Values(#[serde(deserialize_with = "exact_vec")] pub(crate) Vec<f64>);

/// Model field → element name → values.
pub type TaskFields = BTreeMap<String, BTreeMap<String, Vec<f64>>>;

pub(crate) fn exact_task<'de, D: Deserializer<'de>>(d: D) -> Result<TaskFields, D::Error> {
    let raw = BTreeMap::<String, BTreeMap<String, Values>>::deserialize(d)?;
    Ok(raw.into_iter().map(|(f, m)| (f, m.into_iter().map(|(n, v)| (n, v.0)).collect())).collect())
}

/// `A.json`: a list of actions.
#[derive(Deserialize)]
pub(crate) struct Actions(pub(crate) Vec<Values>);

/// Why a replay failed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("replay hosts dmc/<task> and metaworld/<task> envs only, not {0:?}")]
    NotDmc(String),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path} is not a valid {what}: {source}")]
    Parse { path: PathBuf, what: &'static str, source: serde_json::Error },
    #[error("the start state does not fit: {0}")]
    Start(String),
    #[error("action {index} has {got} values; the task has {want} actuators")]
    ActionLength { index: usize, got: usize, want: usize },
    #[error("cannot write the output: {0}")]
    Write(#[from] std::io::Error),
}

pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path, what: &'static str) -> Result<T, ReplayError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReplayError::Read { path: path.into(), source })?;
    serde_json::from_str(&text).map_err(|source| ReplayError::Parse { path: path.into(), what, source })
}
