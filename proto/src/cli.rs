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

    /// The same config as another process's arguments: `--config FILE`, then each `--preset`, then
    /// each `--set`, in order.
    pub fn to_args(&self) -> Vec<String> {
        let file = self.config.iter().flat_map(|f| ["--config".to_owned(), f.display().to_string()]);
        let presets = self.presets.iter().flat_map(|p| ["--preset".to_owned(), p.clone()]);
        file.chain(presets).chain(self.sets.iter().flat_map(|s| ["--set".to_owned(), s.clone()])).collect()
    }

    /// Appends `--set key=value` with `value` written as a TOML string (quoted and escaped).
    pub fn set_string(&mut self, key: &str, value: &str) {
        self.sets.push(format!("{key}={}", toml::Value::String(value.to_owned())));
    }

    /// Whether a `--set` of `key` was given.
    pub fn sets_key(&self, key: &str) -> bool {
        self.sets.iter().any(|s| s.split_once('=').is_some_and(|(k, _)| k.trim() == key))
    }
}

/// A clap value parser for ids and dataset names: the one rule of [`crate::names::NAME_RULE`].
pub fn name(s: &str) -> Result<String, String> {
    crate::names::check_name("the name", s).map(|()| s.to_owned())
}
