//! Resolving a [`Config`] from its layers (defaults, presets, file, `--set`), with every key
//! checked against the schema, and writing the resolved config back.

use std::fs;
use std::path::{Path, PathBuf};

use toml::{Table, Value};

use super::{join, Config, ConfigError, PRESETS};

/// Resolves the config from the defaults, the named `presets` (in order), the optional `file`
/// and the `sets` (`section.key=value`, in order), then validates it.
pub fn load(file: Option<&Path>, presets: &[String], sets: &[String]) -> Result<Config, ConfigError> {
    resolve(PRESETS, file, presets, sets)
}

/// [`load`] with the set of available presets as a parameter, so tests can bring their own.
fn resolve(available: &[(&str, &str)], file: Option<&Path>, presets: &[String], sets: &[String]) -> Result<Config, ConfigError> {
    let known = defaults_table();
    let mut merged = known.clone();
    for name in presets {
        let text = available
            .iter()
            .find(|(preset, _)| preset == name)
            .map(|(_, text)| *text)
            .ok_or_else(|| ConfigError::UnknownPreset { name: name.clone(), known: join(available.iter().map(|(preset, _)| *preset)) })?;
        merge(&mut merged, parse_layer(text, &format!("preset `{name}`"), &known)?);
    }
    if let Some(path) = file {
        let text = fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.to_owned(), source })?;
        merge(&mut merged, parse_layer(&text, &format!("file {}", path.display()), &known)?);
    }
    for arg in sets {
        merge(&mut merged, parse_set(arg, &known)?);
    }
    let config: Config = merged
        .try_into()
        .map_err(|error: toml::de::Error| ConfigError::Parse { origin: "(all layers merged)".to_owned(), message: error.to_string().trim_end().to_owned() })?;
    config.validate()?;
    Ok(config)
}

/// The defaults as a TOML table: the base layer, and the schema that layers are checked against
/// (every field serializes, so every known key is in it).
fn defaults_table() -> Table {
    Table::try_from(Config::default()).expect("the default Config serializes to a TOML table")
}

/// Parses one TOML layer and checks it against the schema, so an error names its origin.
fn parse_layer(text: &str, origin: &str, known: &Table) -> Result<Table, ConfigError> {
    let parse_error = |error: toml::de::Error| ConfigError::Parse { origin: origin.to_owned(), message: error.to_string().trim_end().to_owned() };
    let table: Table = text.parse().map_err(parse_error)?;
    check_keys(&table, known, "", origin)?;
    // Type errors found here still have the text, so the message points at the line.
    toml::from_str::<Config>(text).map_err(parse_error)?;
    Ok(table)
}

/// Turns `section.key=value` into a one-key layer.
fn parse_set(arg: &str, known: &Table) -> Result<Table, ConfigError> {
    let bad = |reason: &str| ConfigError::BadSet { arg: arg.to_owned(), reason: reason.to_owned() };
    let (key, raw) = arg.split_once('=').ok_or_else(|| bad("there is no `=`"))?;
    let path: Vec<&str> = key.trim().split('.').collect();
    if path.len() < 2 || path.iter().any(|part| part.is_empty()) {
        let hint = match suggest(key.trim(), known, "") {
            Some(field) => format!(" (did you mean `{field}`?)"),
            None => String::new(),
        };
        return Err(bad(&format!("the key must be a dotted path like section.key{hint}")));
    }
    let raw = raw.trim();
    let mut value = raw.parse::<Value>().unwrap_or_else(|_| Value::String(raw.to_owned()));
    // A string field takes the text as written, so `experiment.namespace=007` stays "007".
    if matches!(lookup(known, &path), Some(Value::String(_))) && !value.is_str() {
        value = Value::String(raw.to_owned());
    }
    let mut layer = Table::new();
    let (leaf, sections) = path.split_last().expect("the path has at least two parts");
    let mut table = &mut layer;
    for section in sections {
        table = table.entry(*section).or_insert_with(|| Value::Table(Table::new())).as_table_mut().expect("the entry was just inserted as a table");
    }
    table.insert((*leaf).to_owned(), value);
    let origin = format!("--set {arg}");
    check_keys(&layer, known, "", &origin)?;
    layer.clone().try_into::<Config>().map_err(|error| ConfigError::Parse { origin, message: error.to_string().trim_end().to_owned() })?;
    Ok(layer)
}

fn lookup<'a>(table: &'a Table, path: &[&str]) -> Option<&'a Value> {
    let (first, rest) = path.split_first()?;
    let value = table.get(*first)?;
    match value {
        Value::Table(inner) if !rest.is_empty() => lookup(inner, rest),
        _ if rest.is_empty() => Some(value),
        _ => None,
    }
}

/// Rejects any key of `layer` that `known` lacks, naming it by its dotted path.
fn check_keys(layer: &Table, known: &Table, prefix: &str, origin: &str) -> Result<(), ConfigError> {
    for (key, value) in layer {
        let field = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
        match known.get(key) {
            None => {
                return Err(ConfigError::UnknownField {
                    suggestion: suggest(key, known, prefix),
                    field,
                    origin: origin.to_owned(),
                    scope: if prefix.is_empty() { "the top level".to_owned() } else { format!("[{prefix}]") },
                    known: join(known.keys().map(String::as_str)),
                });
            }
            Some(Value::Table(known_inner)) => {
                // A non-table here is a type error, which serde reports with the line.
                if let Value::Table(inner) = value {
                    check_keys(inner, known_inner, &field, origin)?;
                }
            }
            Some(_) => {}
        }
    }
    Ok(())
}

/// A known field that an unknown `key` probably meant: a near spelling in the same table, or
/// the same name in another section.
fn suggest(key: &str, known: &Table, prefix: &str) -> Option<String> {
    let qualify = |name: &str| {
        if prefix.is_empty() {
            name.to_owned()
        } else {
            format!("{prefix}.{name}")
        }
    };
    let near = known.keys().map(|name| (edit_distance(key, name), name)).filter(|(distance, _)| *distance <= 2).min();
    if let Some((_, name)) = near {
        return Some(qualify(name));
    }
    defaults_table().iter().find_map(|(section, fields)| {
        let fields = fields.as_table()?;
        fields.contains_key(key).then(|| format!("{section}.{key}"))
    })
}

/// Levenshtein distance, for typo suggestions.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let substitute = diagonal + usize::from(ca != *cb);
            diagonal = row[j + 1];
            row[j + 1] = substitute.min(row[j] + 1).min(diagonal + 1);
        }
    }
    row[b.len()]
}

/// Overlays `layer` on `base`: tables merge key by key, anything else replaces.
fn merge(base: &mut Table, layer: Table) {
    for (key, value) in layer {
        match (base.get_mut(&key), value) {
            (Some(Value::Table(base_inner)), Value::Table(inner)) => merge(base_inner, inner),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

impl Config {
    /// The config as TOML, every field written out; [`load`] reads it back to an equal config.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a Config serializes to TOML: it holds only tables of scalars")
    }

    /// Writes [`Config::to_toml`] to `<dir>/config.<process>.resolved.toml`, creating `dir`, and
    /// returns the file's path.
    pub fn write_resolved(&self, dir: &Path, process: &str) -> Result<PathBuf, ConfigError> {
        fs::create_dir_all(dir).map_err(|source| ConfigError::Write { path: dir.to_owned(), source })?;
        let path = dir.join(format!("config.{process}.resolved.toml"));
        let text = format!("# The configuration the {process} process ran with: defaults, presets, file and --set resolved.\n\n{}", self.to_toml());
        fs::write(&path, text).map_err(|source| ConfigError::Write { path: path.clone(), source })?;
        Ok(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ActorConfig, BufferConfig, ExperimentConfig, FsyncPolicy, ObsMode};

    fn strings(items: &[&str]) -> Vec<String> {
        items.iter().map(|item| (*item).to_owned()).collect()
    }

    /// A fresh folder under the system temp dir, unique to this process and test.
    fn scratch_dir(test: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("tandem-proto-config-{}-{test}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn defaults_equal_the_documented_paper_values() {
        let config = Config::default();
        assert_eq!(config.experiment.namespace, "default");
        assert_eq!(config.experiment.run_dir, PathBuf::from("runs/default"));
        assert_eq!(config.experiment.seed, 0);
        assert_eq!(config.telemetry.log, "info");
        assert_eq!(config.telemetry.actor_metrics_port, 0);
        assert_eq!(config.telemetry.buffer_metrics_port, 0);
        assert_eq!(config.telemetry.learner_metrics_port, 0);
        assert_eq!(config.actor.env, "toy/corridor");
        assert_eq!(config.actor.obs, ObsMode::Proprio);
        // Paper, Appendix A, environment hyperparameters: 4 parallel envs, train ratio 512.
        assert_eq!(config.actor.slots, 4);
        assert_eq!(config.buffer.train_ratio, 512.0);
        assert_eq!(config.actor.action_timeout_ms, 120_000);
        assert_eq!(config.actor.max_episode_steps, 0);
        // Paper, Environment Setup: 1M env steps per task, all of them kept.
        assert_eq!(config.buffer.capacity_steps, 1_000_000);
        assert_eq!(config.buffer.chunk_steps, 256);
        assert_eq!(config.buffer.fsync, FsyncPolicy::Chunk);
        // DreamerV3 defaults, which the paper follows: batch 16 sequences of 64 steps.
        assert_eq!(config.buffer.batch_size, 16);
        assert_eq!(config.buffer.batch_length, 64);
        assert_eq!(config.buffer.min_steps, 1024);
        assert_eq!(config.learner.device, "cpu");
        assert_eq!(config.learner.preset, "size12m");
        // Paper, Metrics for Analysis: every 5K env steps, 4 episodes.
        assert_eq!(config.learner.eval_every_env_steps, 5000);
        assert_eq!(config.learner.eval_episodes, 4);
        assert_eq!(config.pipeline.steps_per_slot, 500);
        assert_eq!(config.pipeline.policy, "random");
        config.validate().unwrap();
        assert_eq!(load(None, &[], &[]).unwrap(), config);
    }

    #[test]
    fn an_unknown_field_is_rejected_naming_it() {
        let dir = scratch_dir("unknown-field");
        let file = dir.join("experiment.toml");
        fs::write(&file, "[buffer]\nbatch_sise = 32\n").unwrap();
        let error = load(Some(&file), &[], &[]).unwrap_err();
        assert!(matches!(&error, ConfigError::UnknownField { field, .. } if field == "buffer.batch_sise"));
        let message = error.to_string();
        assert!(message.contains("`buffer.batch_sise`"), "{message}");
        assert!(message.contains("did you mean `buffer.batch_size`"), "{message}");
        assert!(message.contains(&file.display().to_string()), "{message}");

        fs::write(&file, "seed = 3\n").unwrap();
        let error = load(Some(&file), &[], &[]).unwrap_err();
        assert!(matches!(&error, ConfigError::UnknownField { field, .. } if field == "seed"), "{error}");
        assert!(error.to_string().contains("did you mean `experiment.seed`"), "{error}");
        let error = load(None, &[], &strings(&["buffr.batch_size=3"])).unwrap_err();
        assert!(matches!(&error, ConfigError::UnknownField { field, .. } if field == "buffr"), "{error}");
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn an_out_of_range_value_names_field_value_and_allowed_range() {
        let error = load(None, &[], &strings(&["buffer.batch_size=0"])).unwrap_err();
        assert_eq!(error.to_string(), "config field buffer.batch_size = 0 is invalid: allowed 1..=4096");

        let error = load(None, &[], &strings(&["experiment.namespace=Bad Name"])).unwrap_err();
        let message = error.to_string();
        assert!(message.starts_with("config field experiment.namespace = \"Bad Name\" is invalid"), "{message}");

        let error = load(None, &[], &strings(&["actor.env=atari/pong"])).unwrap_err();
        assert!(matches!(&error, ConfigError::Invalid { field, .. } if field == "actor.env"), "{error}");
        let error = load(None, &[], &strings(&["learner.device=gpu"])).unwrap_err();
        assert!(matches!(&error, ConfigError::Invalid { field, .. } if field == "learner.device"), "{error}");
        for bad in ["learner.w_expl=1.5", "learner.w_expl=-0.1", "learner.behavior=\"p2e\""] {
            let error = load(None, &[], &strings(&[bad])).unwrap_err();
            let field = bad.split('=').next().unwrap();
            assert!(matches!(&error, ConfigError::Invalid { field: f, .. } if f == field), "{bad}: {error}");
        }
        let ok = load(None, &[], &strings(&["learner.behavior=\"plan2explore\"", "learner.w_expl=0.5"])).unwrap();
        assert_eq!((ok.learner.behavior.as_str(), ok.learner.w_expl), ("plan2explore", 0.5));
    }

    #[test]
    fn a_wrongly_typed_value_in_a_file_is_reported_with_its_line() {
        let dir = scratch_dir("wrong-type");
        let file = dir.join("experiment.toml");
        fs::write(&file, "[buffer]\nbatch_length = 8\nbatch_size = \"many\"\n").unwrap();
        let message = load(Some(&file), &[], &[]).unwrap_err().to_string();
        assert!(message.contains("line 3"), "{message}");
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn presets_overlay_key_by_key() {
        let available = [("big-batch", "[buffer]\nbatch_size = 32\n")];
        let config = resolve(&available, None, &strings(&["big-batch"]), &[]).unwrap();
        assert_eq!(config.buffer.batch_size, 32);
        assert_eq!(config.buffer.batch_length, BufferConfig::default().batch_length);
        assert_eq!(config.actor, ActorConfig::default());
    }

    #[test]
    fn later_presets_override_earlier_ones() {
        let config = load(None, &strings(&["debug", "ci"]), &[]).unwrap();
        assert_eq!(config.pipeline.steps_per_slot, 100);
        let config = load(None, &strings(&["ci", "debug"]), &[]).unwrap();
        assert_eq!(config.pipeline.steps_per_slot, 200);
    }

    #[test]
    fn shipped_presets_load_and_keep_what_they_do_not_set() {
        let debug = load(None, &strings(&["debug"]), &[]).unwrap();
        assert_eq!(debug.actor.slots, 2);
        assert_eq!(debug.buffer.capacity_steps, 10_000);
        assert_eq!(debug.buffer.chunk_steps, 64);
        assert_eq!(debug.buffer.min_steps, 64);
        assert_eq!(debug.buffer.batch_size, 4);
        assert_eq!(debug.buffer.batch_length, 16);
        assert_eq!(debug.learner.preset, "tiny");
        assert_eq!(debug.pipeline.steps_per_slot, 200);
        assert_eq!(debug.buffer.train_ratio, 512.0);
        assert_eq!(debug.experiment, ExperimentConfig::default());

        let ci = load(None, &strings(&["ci"]), &[]).unwrap();
        assert_eq!(ci.buffer.fsync, FsyncPolicy::Chunk);
        assert_eq!(ci.pipeline.steps_per_slot, 100);
        assert_eq!(ci.actor, debug.actor);
        assert_eq!(ci.buffer, debug.buffer);
        assert_eq!(ci.learner, debug.learner);

        let quick = load(None, &strings(&["ci", "quickstart"]), &[]).unwrap();
        assert_eq!((quick.buffer.batch_size, quick.buffer.batch_length, quick.buffer.min_steps), (8, 16, 256));
        assert_eq!((quick.buffer.train_ratio, quick.learner.lr, quick.learner.warmup_updates), (64.0, 1e-3, 0));
        assert_eq!(quick.buffer.capacity_steps, ci.buffer.capacity_steps, "the rest stays ci's");
    }

    #[test]
    fn an_unknown_preset_is_rejected_listing_the_known_ones() {
        let message = load(None, &strings(&["fast"]), &[]).unwrap_err().to_string();
        assert!(message.contains("`fast`"), "{message}");
        assert!(message.contains("debug, ci"), "{message}");
    }

    #[test]
    fn file_overrides_preset() {
        let dir = scratch_dir("file-over-preset");
        let file = dir.join("experiment.toml");
        fs::write(&file, "[buffer]\nbatch_size = 8\n").unwrap();
        let config = load(Some(&file), &strings(&["debug"]), &[]).unwrap();
        assert_eq!(config.buffer.batch_size, 8);
        assert_eq!(config.buffer.batch_length, 16, "the preset's other keys survive");
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn set_overrides_file() {
        let dir = scratch_dir("set-over-file");
        let file = dir.join("experiment.toml");
        fs::write(&file, "[buffer]\nbatch_size = 8\nbatch_length = 32\n[learner]\ndevice = \"cuda\"\n").unwrap();
        let sets = strings(&["buffer.batch_size=12", "learner.device=cuda:1", "experiment.namespace=007"]);
        let config = load(Some(&file), &[], &sets).unwrap();
        assert_eq!(config.buffer.batch_size, 12);
        assert_eq!(config.buffer.batch_length, 32);
        assert_eq!(config.learner.device, "cuda:1");
        assert_eq!(config.experiment.namespace, "007");
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn a_set_without_section_or_equals_sign_is_rejected() {
        for arg in ["batch_size=3", "buffer.batch_size", ".batch_size=3"] {
            let error = load(None, &[], &strings(&[arg])).unwrap_err();
            assert!(matches!(error, ConfigError::BadSet { .. }), "{arg}: {error}");
        }
        let error = load(None, &[], &strings(&["seed=3"])).unwrap_err();
        assert!(error.to_string().contains("did you mean `experiment.seed`"), "{error}");
        let error = load(None, &[], &strings(&["buffer.batch_size=many"])).unwrap_err();
        assert!(matches!(error, ConfigError::Parse { .. }), "{error}");
    }

    #[test]
    fn resolved_config_round_trips_through_to_toml_and_load() {
        let sets = strings(&["actor.obs=vision", "buffer.fsync=never", "buffer.train_ratio=256", "experiment.seed=9"]);
        let config = load(None, &strings(&["debug"]), &sets).unwrap();
        let dir = scratch_dir("round-trip");
        let file = dir.join("resolved.toml");
        fs::write(&file, config.to_toml()).unwrap();
        assert_eq!(load(Some(&file), &[], &[]).unwrap(), config);
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn write_resolved_writes_the_file() {
        let dir = scratch_dir("write-resolved");
        let run_dir = dir.join("runs").join("a");
        let config = load(None, &strings(&["ci"]), &[]).unwrap();
        let path = config.write_resolved(&run_dir, "buffer-server").unwrap();
        assert_eq!(path, run_dir.join("config.buffer-server.resolved.toml"));
        assert_eq!(load(Some(&path), &[], &[]).unwrap(), config);
        fs::remove_dir_all(dir).unwrap();
    }
}
