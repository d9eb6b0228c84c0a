//! Command-line arguments every binary shares.
use std::path::PathBuf;

use crate::config::{self, Config, ConfigError};

/// The exit code of a process that refused what it was asked (its arguments, its config, or a
/// folder that needs a person): running it again unchanged fails the same way, so a supervisor
/// does not restart it. The code clap exits with on a usage error.
pub const EXIT_REFUSED: i32 = 2;

/// Where the experiment config comes from: defaults ← presets ← file ← `--set`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ConfigArgs {
    /// Experiment config (TOML). Every field is optional; defaults are the paper's settings.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Named overlay applied before the file (repeatable, in order): `debug`, `ci`.
    #[arg(long = "preset", value_name = "NAME")]
    pub presets: Vec<String>,
    /// Override applied after the file, as `section.key=value` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
}

impl ConfigArgs {
    pub fn load(&self) -> Result<Config, ConfigError> {
        config::load(self.config.as_deref(), &self.presets, &self.sets)
    }
}

/// A clap value parser for ids and dataset names: the one rule of [`crate::names::NAME_RULE`].
pub fn name(s: &str) -> Result<String, String> {
    crate::names::check_name("the name", s).map(|()| s.to_owned())
}
