//! The deploy scripts as a user runs them.
use std::process::Command;
use std::time::Duration;

use tests::{last_json, Proc};

#[test]
fn deploy_active_stores_into_the_dataset_the_learner_trains_on() {
    let ns = tests::unique_namespace("deployactive");
    let run_dir = std::env::temp_dir().join(format!("tandem-test-{ns}"));
    let _ = std::fs::remove_dir_all(&run_dir);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let mut cmd = Command::new(root.join("deploy/active"));
    cmd.args(["--env", "toy/corridor", "--max-env-steps", "300", "--run-dir"]).arg(&run_dir);
    cmd.args(tests::FAST_LEARNER);
    cmd.args(["--set", "learner.dataset=\"mine\"", "--set", &format!("experiment.namespace=\"{ns}\""), "--set", "learner.eval_every_env_steps=100000"]);
    let out = Proc::spawn("deploy/active", &mut cmd).finish(Duration::from_secs(900));
    assert!(out.status.success(), "deploy/active failed: {}", String::from_utf8_lossy(&out.stderr));
    let summary = last_json("deploy/active", &out);
    assert_eq!(summary["dataset"], "mine", "{summary}");
    assert!(summary["env_steps"].as_u64().unwrap() >= 300, "{summary}");
    let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(run_dir.join("datasets/mine/meta.json")).unwrap()).unwrap();
    assert!(meta["steps"].as_u64().unwrap() >= 300, "the actor stored into `mine`: {meta}");
    assert!(!run_dir.join("datasets/active").exists(), "nothing went into the default dataset");
    tests::remove_namespace_files(&ns);
    let _ = std::fs::remove_dir_all(&run_dir);
}
