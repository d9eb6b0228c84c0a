//! A learner's `metrics.jsonl` in both languages: each line kind written through the Rust types
//! (`proto::files::MetricsLine`) is checked and rewritten by `deploy/metrics.py` and reads back
//! equal in Rust; each kind the Python side writes reads in Rust; a line off the schema is refused
//! by both.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use proto::files::{CheckLine, Collections, EpisodeLine, EvalLine, Imagination, MetricsLine, OodDecision, TrainLine};
use tests::python;

fn metrics_py(args: &[&Path]) -> Output {
    Command::new(python()).arg(tests::metrics_py()).args(args).output().unwrap()
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "metrics.py failed: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn folder(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tandem-schema-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn imagination() -> Imagination {
    Imagination {
        imag_ratio: Some(1.5),
        imag_ratio_full: Some(1.25),
        imag_ratio_replay: None,
        imag_pae_h_policy: 0.75,
        imag_pae_policy: 1.0,
        imag_pae_h_open_loop: 0.5,
        imag_pae_open_loop: 0.8,
        imag_pae_h_replay: 0.25,
        imag_pae_replay: 0.5,
        imag_starts: 128,
        imag_seconds: 0.125,
    }
}

fn eval() -> EvalLine {
    EvalLine {
        env_steps: 4000,
        updates: 250,
        episodes: 10,
        return_mean: 0.9,
        return_std: 0.3,
        length_mean: 7.5,
        success_rate: None,
        seconds: 60.25,
        eval_seconds: 1.75,
        metric_episodes: 10,
        window_steps: 8,
        ood_ratio: None,
        value: 0.8,
        mc_return: 0.85,
        value_error: -0.05,
        collections: Collections { self_generated_steps: 0, self_generated_actions: 0, collections: 0, self_generated_pct: None },
        imagination: None,
        decision: None,
        losses: [("eval_wm", 2.5), ("eval_wm/image", 1.5), ("train_wm", 2.0), ("train_policy_input", 0.25)].map(|(k, v)| (k.to_owned(), v)).into(),
    }
}

/// Every kind, each optional group present and absent, as the learner writes them.
fn lines() -> Vec<MetricsLine> {
    let collections = Collections { self_generated_steps: 204, self_generated_actions: 200, collections: 1, self_generated_pct: Some(8.5) };
    vec![
        MetricsLine::Episode(EpisodeLine { env_steps: 9, updates: 0, ret: 1.0, length: 9 }),
        MetricsLine::Train(TrainLine {
            env_steps: 640,
            updates: 40,
            seconds: 12.5,
            means: [("loss/model", 4.25), ("opt/lr", 4e-5), ("time/train", 0.0625), ("ret/extr", 0.5)].map(|(k, v)| (k.to_owned(), v)).into(),
        }),
        MetricsLine::Eval(eval()),
        MetricsLine::Eval(EvalLine {
            success_rate: Some(0.4),
            ood_ratio: Some(1.25),
            collections: collections.clone(),
            imagination: Some(imagination()),
            decision: Some(OodDecision { ood_threshold: Some(1.35), collect: false, decided_by: Some("ood_ratio".into()) }),
            ..eval()
        }),
        // The last evaluation of an `ood:inf` learner: no threshold, and it decides nothing.
        MetricsLine::Eval(EvalLine { decision: Some(OodDecision { ood_threshold: None, collect: false, decided_by: None }), ..eval() }),
        MetricsLine::Check(CheckLine {
            env_steps: 1250,
            updates: 78,
            seconds: 20.0,
            decided_by: "imag_ratio".into(),
            offline_threshold: None,
            collect: false,
            held_leases: 0,
            collections,
            imagination: Some(imagination()),
        }),
    ]
}

#[test]
fn every_kind_the_learner_writes_passes_the_python_schema_and_reads_back_equal_after_python_rewrites_it() {
    let dir = folder("rust");
    let written = dir.join("metrics.jsonl");
    let text: String = lines().iter().map(|l| l.to_json() + "\n").collect();
    std::fs::write(&written, text).unwrap();
    let summary: serde_json::Value = serde_json::from_str(ok(&metrics_py(&[Path::new("check"), &written])).trim()).unwrap();
    assert_eq!(summary["lines"], 6, "{summary}");
    assert_eq!(summary["kinds"], serde_json::json!(["check", "episode", "eval", "train"]), "{summary}");
    let copied = dir.join("copied.jsonl");
    ok(&metrics_py(&[Path::new("copy"), &written, &copied]));
    let back = MetricsLine::parse_all(&std::fs::read_to_string(&copied).unwrap());
    assert_eq!(back, lines(), "what Python wrote back reads as what Rust wrote");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn every_kind_the_python_side_writes_reads_in_rust() {
    let dir = folder("python");
    let sample = dir.join("sample.jsonl");
    ok(&metrics_py(&[Path::new("sample"), &sample]));
    let text = std::fs::read_to_string(&sample).unwrap();
    let parsed: Vec<MetricsLine> = text.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}"))).collect();
    let kinds: Vec<&str> = parsed.iter().map(MetricsLine::kind).collect();
    assert_eq!(kinds, ["episode", "train", "eval", "eval", "check"]);
    let full = parsed[3].as_eval().unwrap();
    assert_eq!(full.success_rate, Some(0.3));
    assert_eq!(full.imagination.as_ref().map(|i| (i.imag_ratio, i.imag_ratio_full, i.imag_starts)), Some((Some(1.25), None, 64)));
    assert_eq!(full.decision, Some(OodDecision { ood_threshold: None, collect: true, decided_by: Some("ood_ratio".into()) }));
    assert_eq!(full.losses.get("eval_wm/rew"), Some(&0.5));
    assert!(parsed[2].as_eval().unwrap().imagination.is_none() && parsed[2].as_eval().unwrap().decision.is_none());
    assert_eq!(parsed[1].as_train().unwrap().means.get("opt/grad_norm"), Some(&12.0));
    // Rust writes what it read as Python wrote it (the same keys and values).
    for (line, json) in parsed.iter().zip(text.lines()) {
        let a: serde_json::Value = serde_json::from_str(&line.to_json()).unwrap();
        let b: serde_json::Value = serde_json::from_str(json).unwrap();
        assert_eq!(a, b);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Makes a good line bad.
type Breaker = fn(&mut serde_json::Value);

#[test]
fn a_line_off_the_schema_is_refused_by_both_naming_the_key() {
    let dir = folder("bad");
    let good = serde_json::to_value(&lines()[3]).unwrap();
    let cases: [(&str, Breaker); 4] = [
        ("lacks 'updates'", |l| drop(l.as_object_mut().unwrap().remove("updates"))),
        ("'episodes' is 'ten'; the schema wants integer", |l| l["episodes"] = "ten".into()),
        ("part of the imagination keys", |l| drop(l.as_object_mut().unwrap().remove("imag_starts"))),
        ("kind 'evaluation' is none of", |l| l["kind"] = "evaluation".into()),
    ];
    for (i, (message, break_it)) in cases.iter().enumerate() {
        let mut line = good.clone();
        break_it(&mut line);
        let file = dir.join(format!("bad-{i}.jsonl"));
        std::fs::write(&file, format!("{line}\n")).unwrap();
        let out = metrics_py(&[Path::new("check"), &file]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "case {i}: Python accepted {line}");
        assert!(err.contains(message) && err.contains(":1:"), "case {i}: {err}");
        // A missing group key makes the Rust line lose the group, not fail: Python is the strict one there.
        if i != 2 {
            assert!(serde_json::from_value::<MetricsLine>(line.clone()).is_err(), "case {i}: Rust accepted {line}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
