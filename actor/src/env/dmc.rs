//! `dmc/<name>` envs (registry of this family).
use proto::config::ObsMode;

use super::{Env, EnvError};

/// Env ids of this family that this build hosts.
pub const IDS: &[&str] = &[];

/// Makes `dmc/<name>`; `None` if this family has no env of that name.
pub fn make(_name: &str, _obs: ObsMode) -> Option<Result<Box<dyn Env>, EnvError>> {
    None
}
