//! deploy/gpu-check, the one command the GPU machine runs, dry-run end to end on this CPU host:
//! the same script, the same steps (libraries, doctor, bench, a real Active run through the real
//! processes), `--device cpu` and a tiny budget, so it is known to work before a GPU is there.
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use tests::Proc;

#[test]
fn the_gpu_check_runs_end_to_end_on_the_cpu_and_reports_every_step() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let out = std::env::temp_dir().join(format!("tandem-test-gpucheck-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let bin = tests::bin("learner").parent().unwrap().to_path_buf();
    let mut cmd = Command::new("python3");
    cmd.arg(root.join("deploy/gpu-check")).arg(&out).args(["--device", "cpu", "--bin"]).arg(&bin);
    cmd.args(["--presets", "tiny", "--bench-steps", "1", "--active-preset", "tiny", "--active-seconds", "45"]);
    // Small batches and a train line every 2 updates, so 45 s on a busy CPU give a rate.
    for set in ["buffer.batch_size=8", "buffer.batch_length=16", "buffer.train_ratio=64", "buffer.min_steps=256", "learner.log_every_updates=2"] {
        cmd.args(["--set", set]);
    }
    let run = Proc::spawn("deploy/gpu-check", &mut cmd).finish(Duration::from_secs(600));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("gpu-check.json")).expect("gpu-check.json is written")).unwrap();
    let log = std::fs::read_to_string(out.join("gpu-check.log")).unwrap_or_default();
    assert!(run.status.success(), "gpu-check failed: {}\n{report:#}\n{log}", String::from_utf8_lossy(&run.stderr));
    let steps = &report["steps"];
    assert_eq!(report["ok"], true, "{report:#}");
    assert_eq!(steps["libraries"]["missing"], serde_json::json!({}), "{report:#}");
    assert_eq!(steps["doctor"]["report"]["ok"], true, "{report:#}");
    let ours = &steps["bench"]["tiny"]["ours"];
    assert!(ours["train_update_s"].as_f64().unwrap() > 0.0, "{report:#}");
    // No checkout of the anchor in a clean clone: the step says so and what to run, never a figure.
    let anchor = &steps["bench"]["tiny"]["anchor"];
    assert!(anchor["skipped"].is_string() || anchor["train_step_s"].as_f64().is_some_and(|s| s > 0.0), "{report:#}");
    let active = &steps["active"];
    assert_eq!(active["stopped_cleanly"], true, "the Active stops cleanly on SIGINT: {report:#}");
    assert!(active["rc"] == 130 || active["rc"] == 0, "{report:#}");
    assert!(active["updates_per_s"].as_f64().unwrap() > 0.0 && active["env_steps_per_s"].as_f64().unwrap() > 0.0, "{report:#}");
    let hours = active["projected_hours_1m_env_steps"].as_f64().unwrap();
    let expected = 1e6 / active["env_steps_per_s"].as_f64().unwrap() / 3600.0;
    assert!((hours - expected).abs() < 1e-9 * expected, "the projection is 1M env steps at the measured rate: {report:#}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn the_gpu_check_names_the_binary_and_the_library_a_bundle_lacks() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let out = std::env::temp_dir().join(format!("tandem-test-gpucheck-missing-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    // A bundle of the learner alone, copied out of the target folder: its rpath no longer reaches
    // .deps/libtorch, and with --device cpu nothing else puts libtorch on the path.
    let bin = out.join("bundle/bin");
    std::fs::create_dir_all(&bin).unwrap();
    std::fs::copy(tests::bin("learner"), bin.join("learner")).unwrap();
    let mut cmd = Command::new("python3");
    cmd.arg(root.join("deploy/gpu-check")).arg(out.join("check")).args(["--device", "cpu", "--bin"]).arg(&bin);
    let run = Proc::spawn("deploy/gpu-check", &mut cmd).finish(Duration::from_secs(120));
    assert!(!run.status.success(), "a bundle without its binaries passed");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("check/gpu-check.json")).unwrap()).unwrap();
    let missing = &report["steps"]["libraries"]["missing"];
    for b in ["tandem", "buffer-server", "actor"] {
        assert!(missing[b][0].as_str().unwrap().contains("does not exist"), "{report:#}");
    }
    let learner: Vec<&str> = missing["learner"].as_array().unwrap().iter().filter_map(|l| l.as_str()).collect();
    assert!(learner.iter().any(|l| l.starts_with("libtorch")), "the library is named: {report:#}");
    assert!(report["steps"]["libraries"]["what_to_do"].is_string(), "{report:#}");
    assert!(report["steps"]["doctor"].is_null(), "nothing runs after the library check fails: {report:#}");
    let _ = std::fs::remove_dir_all(&out);
}
