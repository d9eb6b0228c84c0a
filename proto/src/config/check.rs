//! Validation: every field of a [`Config`] against its allowed values.

use std::fmt;
use std::ops::RangeInclusive;

use super::{join, BEHAVIORS, ENV_FAMILIES, MODEL_PRESETS, ON_DAMAGE, PIPELINE_POLICIES};
use super::{ActorConfig, BufferConfig, Config, ConfigError, ExperimentConfig, LearnerConfig, PipelineConfig, TelemetryConfig};

impl Config {
    /// Checks every field against its allowed values; [`load`](super::load) calls it.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.experiment.validate()?;
        self.telemetry.validate()?;
        self.actor.validate()?;
        self.buffer.validate()?;
        self.learner.validate()?;
        self.pipeline.validate()
    }
}

impl ExperimentConfig {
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
