//! A learner's `metrics.jsonl`: one JSON object per line, told apart by its `kind`.
//!
//! The learner writes every line through [`MetricsLine`]; `tandem` (status, the live view, the
//! report) reads them through it, and `deploy/metrics.py` checks the same schema on the Python
//! side (`tests/tests/schema.rs` writes each kind in one language and reads it in the other).
//!
//! JSON has no NaN: `serde_json` writes a NaN as `null`, and the readers here read a `null`
//! measurement back as NaN, so a diverged run's lines stay readable.
use std::collections::BTreeMap;

use serde::{Deserialize, Deserializer, Serialize};

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MetricsLine {
    /// A train episode ended.
    Episode(EpisodeLine),
    /// The means of the updates since the last train line.
    Train(TrainLine),
    /// An evaluation's score and the measurements taken with it.
    Eval(EvalLine),
    /// An `offline:T` learner's check of its imagination OOD ratio.
    Check(CheckLine),
}

impl MetricsLine {
    /// The env steps the line was written at.
    pub fn env_steps(&self) -> u64 {
        match self {
            Self::Episode(l) => l.env_steps,
            Self::Train(l) => l.env_steps,
            Self::Eval(l) => l.env_steps,
            Self::Check(l) => l.env_steps,
        }
    }

    /// The updates the line was written at.
    pub fn updates(&self) -> u64 {
        match self {
            Self::Episode(l) => l.updates,
            Self::Train(l) => l.updates,
            Self::Eval(l) => l.updates,
            Self::Check(l) => l.updates,
        }
    }

    /// The kind, as the line names it.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Episode(_) => "episode",
            Self::Train(_) => "train",
            Self::Eval(_) => "eval",
            Self::Check(_) => "check",
        }
    }

    /// The line as JSON text (no newline).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a metrics line always serializes")
    }

    /// Every line of `text` that is a metrics line, in order (a line cut short by a crash, or of
    /// a kind this version does not know, is skipped).
    pub fn parse_all(text: &str) -> Vec<MetricsLine> {
        text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
    }

    /// The lines of `<dir>/metrics.jsonl` (none when it is not there).
    pub fn read_all(dir: &std::path::Path) -> Vec<MetricsLine> {
        Self::parse_all(&std::fs::read_to_string(dir.join(super::layout::METRICS)).unwrap_or_default())
    }

    pub fn as_train(&self) -> Option<&TrainLine> {
        if let Self::Train(l) = self {
            Some(l)
        } else {
            None
        }
    }

    pub fn as_eval(&self) -> Option<&EvalLine> {
        if let Self::Eval(l) = self {
            Some(l)
        } else {
            None
        }
    }

    pub fn as_check(&self) -> Option<&CheckLine> {
        if let Self::Check(l) = self {
            Some(l)
        } else {
            None
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLine {
    pub env_steps: u64,
    pub updates: u64,
    #[serde(rename = "return", deserialize_with = "number")]
    pub ret: f64,
    pub length: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainLine {
    pub env_steps: u64,
    pub updates: u64,
    /// Wall time since the learner started.
    #[serde(deserialize_with = "number")]
    pub seconds: f64,
    /// The update's means since the last line: `loss/*`, `opt/*`, `time/*`, the actor-critic's.
    #[serde(flatten, deserialize_with = "numbers")]
    pub means: BTreeMap<String, f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalLine {
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: u64,
    #[serde(deserialize_with = "number")]
    pub return_mean: f64,
    #[serde(deserialize_with = "number")]
    pub return_std: f64,
    #[serde(deserialize_with = "number")]
    pub length_mean: f64,
    /// Envs that define success (Metaworld): the share of episodes with a successful step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success_rate: Option<f64>,
    #[serde(deserialize_with = "number")]
    pub seconds: f64,
    #[serde(deserialize_with = "number")]
    pub eval_seconds: f64,
    /// Episodes, and mean steps per window, the world-model measurements used.
    pub metric_episodes: u64,
    pub window_steps: u64,
    /// `eval_wm / train_wm`; `null` when either is missing.
    pub ood_ratio: Option<f64>,
    #[serde(deserialize_with = "number")]
    pub value: f64,
    #[serde(deserialize_with = "number")]
    pub mc_return: f64,
    #[serde(deserialize_with = "number")]
    pub value_error: f64,
    #[serde(flatten, default)]
    pub collections: Collections,
    #[serde(flatten, default, skip_serializing_if = "Option::is_none")]
    pub imagination: Option<Imagination>,
    /// `ood:T` learners: the trigger's decision at this evaluation.
    #[serde(flatten, default, skip_serializing_if = "Option::is_none")]
    pub decision: Option<OodDecision>,
    /// The world-model losses: `eval_wm`, `eval_wm/<term>`, `train_wm`, `train_wm/<term>`,
    /// `eval_policy_input`, `train_policy_input` (every other numeric key lands here too).
    #[serde(flatten, deserialize_with = "numbers")]
    pub losses: BTreeMap<String, f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckLine {
    pub env_steps: u64,
    pub updates: u64,
    #[serde(deserialize_with = "number")]
    pub seconds: f64,
    /// `imag_ratio`: the number that decided.
    pub decided_by: String,
    /// `null` for an infinite threshold (never collect).
    pub offline_threshold: Option<f64>,
    pub collect: bool,
    /// Train leases held at the check (0: decided with none).
    pub held_leases: u64,
    #[serde(flatten, default)]
    pub collections: Collections,
    #[serde(flatten, default, skip_serializing_if = "Option::is_none")]
    pub imagination: Option<Imagination>,
}

/// An offline learner's collections of its own data so far (a line of a learner from before
/// they were counted reads as none).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Collections {
    pub self_generated_steps: u64,
    /// Those steps less episode starts.
    pub self_generated_actions: u64,
    pub collections: u64,
    /// Of the steps the dataset it started from holds; `null` when that is unknown or empty.
    pub self_generated_pct: Option<f64>,
}

/// The imagination OOD ratio on a replay batch (`learner/src/imagination.rs`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Imagination {
    /// Deterministic state, policy vs open loop: the offline trigger's signal.
    pub imag_ratio: Option<f64>,
    /// Whole state, policy vs open loop.
    pub imag_ratio_full: Option<f64>,
    /// Whole state, policy vs the replay posteriors.
    pub imag_ratio_replay: Option<f64>,
    #[serde(deserialize_with = "number")]
    pub imag_pae_h_policy: f64,
    #[serde(deserialize_with = "number")]
    pub imag_pae_policy: f64,
    #[serde(deserialize_with = "number")]
    pub imag_pae_h_open_loop: f64,
    #[serde(deserialize_with = "number")]
    pub imag_pae_open_loop: f64,
    #[serde(deserialize_with = "number")]
    pub imag_pae_h_replay: f64,
    #[serde(deserialize_with = "number")]
    pub imag_pae_replay: f64,
    pub imag_starts: u64,
    /// Its cost, the batch's fetch included.
    #[serde(deserialize_with = "number")]
    pub imag_seconds: f64,
}

/// What an `ood:T` learner's evaluation decided.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OodDecision {
    /// `null` for an infinite threshold.
    pub ood_threshold: Option<f64>,
    pub collect: bool,
    /// `ood_ratio` when the evaluation decided; absent at the last one, which decides nothing.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decided_by: Option<String>,
}

/// A measurement: a number, or `null` for the NaN it was written as.
fn number<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The numeric keys of a flattened group (`null` read as NaN); keys of other types are left out.
fn numbers<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<String, f64>, D::Error> {
    let all = BTreeMap::<String, serde_json::Value>::deserialize(d)?;
    Ok(all
        .into_iter()
        .filter_map(|(k, v)| match v {
            serde_json::Value::Null => Some((k, f64::NAN)),
            serde_json::Value::Number(n) => n.as_f64().map(|x| (k, x)),
            _ => None,
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn imagination() -> Imagination {
        Imagination {
            imag_ratio: Some(1.2),
            imag_ratio_full: None,
            imag_ratio_replay: Some(0.9),
            imag_pae_h_policy: 0.3,
            imag_pae_policy: 0.4,
            imag_pae_h_open_loop: 0.25,
            imag_pae_open_loop: 0.5,
            imag_pae_h_replay: 0.1,
            imag_pae_replay: 0.2,
            imag_starts: 64,
            imag_seconds: 0.05,
        }
    }

    pub(crate) fn eval(decision: Option<OodDecision>, imagination: Option<Imagination>) -> EvalLine {
        EvalLine {
            env_steps: 5000,
            updates: 320,
            episodes: 10,
            return_mean: 0.8,
            return_std: 0.1,
            length_mean: 12.5,
            success_rate: None,
            seconds: 31.0,
            eval_seconds: 2.5,
            metric_episodes: 10,
            window_steps: 16,
            ood_ratio: Some(1.1),
            value: 0.7,
            mc_return: 0.75,
            value_error: -0.05,
            collections: Collections { self_generated_pct: None, ..Default::default() },
            imagination,
            decision,
            losses: [("eval_wm".to_owned(), 2.0), ("eval_wm/rew".to_owned(), 0.1), ("train_wm".to_owned(), 1.8)].into(),
        }
    }

    fn round_trip(line: &MetricsLine) -> MetricsLine {
        serde_json::from_str(&line.to_json()).unwrap_or_else(|e| panic!("{e}: {}", line.to_json()))
    }

    #[test]
    fn every_kind_reads_back_as_written_with_its_optional_groups_present_or_absent() {
        let decision = OodDecision { ood_threshold: None, collect: false, decided_by: Some("ood_ratio".into()) };
        let lines = [
            MetricsLine::Episode(EpisodeLine { env_steps: 12, updates: 0, ret: 1.0, length: 12 }),
            MetricsLine::Train(TrainLine { env_steps: 300, updates: 20, seconds: 4.5, means: [("loss/model".to_owned(), 3.25)].into() }),
            MetricsLine::Eval(eval(None, None)),
            MetricsLine::Eval(EvalLine { success_rate: Some(0.5), ..eval(Some(decision), Some(imagination())) }),
            MetricsLine::Check(CheckLine {
                env_steps: 900,
                updates: 60,
                seconds: 9.0,
                decided_by: "imag_ratio".into(),
                offline_threshold: Some(1.3),
                collect: true,
                held_leases: 0,
                collections: Collections { self_generated_steps: 100, self_generated_actions: 96, collections: 1, self_generated_pct: Some(4.0) },
                imagination: Some(imagination()),
            }),
        ];
        for line in &lines {
            assert_eq!(&round_trip(line), line, "{}", line.to_json());
        }
        // The groups' keys sit on the line itself, as the documented schema lists them.
        let text = lines[3].to_json();
        for key in
            ["\"kind\":\"eval\"", "\"imag_ratio\":1.2", "\"ood_threshold\":null", "\"decided_by\":\"ood_ratio\"", "\"eval_wm/rew\":0.1", "\"success_rate\":0.5"]
        {
            assert!(text.contains(key), "{key} in {text}");
        }
        let plain = lines[2].to_json();
        assert!(!plain.contains("imag_") && !plain.contains("ood_threshold") && !plain.contains("success_rate"), "{plain}");
    }

    #[test]
    fn a_nan_is_written_as_null_and_read_back_as_nan() {
        let line = MetricsLine::Train(TrainLine { env_steps: 1, updates: 1, seconds: 1.0, means: [("loss/model".to_owned(), f64::NAN)].into() });
        assert!(line.to_json().contains("\"loss/model\":null"), "{}", line.to_json());
        let MetricsLine::Train(back) = round_trip(&line) else { panic!("a train line") };
        assert!(back.means["loss/model"].is_nan());
        let mut e = eval(None, None);
        e.value = f64::NAN;
        let MetricsLine::Eval(back) = round_trip(&MetricsLine::Eval(e)) else { panic!("an eval line") };
        assert!(back.value.is_nan());
    }

    #[test]
    fn a_cut_line_and_an_unknown_kind_are_skipped_and_the_rest_read() {
        let good = MetricsLine::Episode(EpisodeLine { env_steps: 3, updates: 0, ret: 0.0, length: 3 }).to_json();
        let text = format!("{good}\n{{\"kind\":\"future\",\"env_steps\":4}}\n{}\n", &good[..good.len() / 2]);
        let lines = MetricsLine::parse_all(&text);
        assert_eq!(lines.len(), 1);
        assert_eq!((lines[0].kind(), lines[0].env_steps()), ("episode", 3));
    }

    #[test]
    fn an_eval_line_of_a_learner_from_before_the_collection_counts_reads_as_none_collected() {
        let mut v = serde_json::to_value(MetricsLine::Eval(eval(None, None))).unwrap();
        for k in ["self_generated_steps", "self_generated_actions", "collections", "self_generated_pct"] {
            v.as_object_mut().unwrap().remove(k);
        }
        let back: MetricsLine = serde_json::from_value(v).unwrap();
        assert_eq!(back.as_eval().map(|e| &e.collections), Some(&Collections::default()));
    }

    #[test]
    fn an_eval_line_of_an_older_learner_with_a_string_key_still_reads() {
        let mut v = serde_json::to_value(MetricsLine::Eval(eval(None, None))).unwrap();
        v["note"] = serde_json::json!("a key this version does not know");
        let back: MetricsLine = serde_json::from_value(v).unwrap();
        assert_eq!(back.as_eval().map(|e| e.losses.contains_key("note")), Some(false));
    }
}
