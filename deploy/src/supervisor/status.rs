//! `<run_dir>/supervisor.json`: the group as its supervisor last wrote it (rewritten at every
//! change), read by `tandem study status`. Every field has a default, so a file of an earlier
//! version (without the supervisor's own pid, or without an exit code) still reads.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{Outcome, Role, State};

/// The file's name in a run folder.
pub const FILE: &str = "supervisor.json";

/// The whole file.
#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusFile {
    #[serde(default)]
    pub namespace: String,
    #[serde(default)]
    pub run_dir: PathBuf,
    /// The supervisor that wrote it, when that process started (`/proc/<pid>/stat`) and on which
    /// host: a reader tells a group still running from one whose supervisor was killed before it
    /// could write an outcome.
    #[serde(default)]
    pub supervisor_pid: Option<u32>,
    #[serde(default)]
    pub supervisor_start: Option<u64>,
    #[serde(default)]
    pub host: Option<String>,
    #[serde(default)]
    pub processes: Vec<ProcessLine>,
    /// `None` while the group runs.
    #[serde(default)]
    pub outcome: Option<OutcomeLine>,
}

/// One process of the group.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcessLine {
    pub name: String,
    #[serde(default)]
    pub role: Option<Role>,
    #[serde(default)]
    pub pid: Option<u32>,
    pub state: State,
    #[serde(default)]
    pub restarts: u32,
    #[serde(default)]
    pub last_exit: Option<String>,
}

/// How the group ended: one of `finished`, `interrupted_by_signal`, `failed`, and the exit code.
#[derive(Debug, Default, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutcomeLine {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub finished: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interrupted_by_signal: Option<i32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failed: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exit_code: Option<i32>,
}

impl From<&Outcome> for OutcomeLine {
    fn from(o: &Outcome) -> Self {
        let exit_code = Some(o.exit_code());
        match o {
            Outcome::Finished => Self { finished: Some(true), exit_code, ..Self::default() },
            Outcome::Interrupted(sig) => Self { interrupted_by_signal: Some(*sig), exit_code, ..Self::default() },
            Outcome::Failed(why) => Self { failed: Some(why.clone()), exit_code, ..Self::default() },
        }
    }
}

impl StatusFile {
    /// The file of run folder `dir`; `None` where there is none or it cannot be read (a group
    /// never started there, or a file cut short).
    pub fn read(dir: &Path) -> Option<Self> {
        serde_json::from_slice(&std::fs::read(dir.join(FILE)).ok()?).ok()
    }

    /// Writes it into `dir` whole (a temporary file renamed over the old one).
    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        let path = dir.join(FILE);
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_vec_pretty(self).map_err(std::io::Error::other)?)?;
        std::fs::rename(&tmp, &path)
    }

    /// The line of process `name`.
    pub fn process(&self, name: &str) -> Option<&ProcessLine> {
        self.processes.iter().find(|p| p.name == name)
    }
}
