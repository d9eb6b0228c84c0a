//! `buffer-server bench ingest` and `bench` (the targets and the open time) run their path and baseline in one
//! run and print both with the ratio. Only the report's shape is checked, never its numbers.
use std::process::Command;

use tests::bin;

fn report(args: &[&str]) -> serde_json::Value {
    let out = Command::new(bin("buffer-server")).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("bench printed no JSON ({e}): {}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

fn positive(v: &serde_json::Value, key: &str) {
    assert!(v[key].as_f64().is_some_and(|x| x.is_finite() && x > 0.0), "{key}: {v}");
}

#[test]
fn bench_ingest_measures_the_server_ingest_path_against_a_storing_subscriber_in_one_run() {
    let r = report(&["bench", "ingest", "--rounds", "1", "--seconds", "0.2"]);
    for key in ["ours_steps_per_s", "storing_subscriber_steps_per_s", "raw_iceoryx2_steps_per_s", "ingest_vs_storing_subscriber", "ours_gb_per_s"] {
        positive(&r, key);
    }
    assert_eq!(r["payload_bytes"], 56 + 64 * 64 * 3 + 4 * 6, "StepMeta + image + 6 f32 actions: {r}");
    assert_eq!(r["fsync"], "never");
    assert_eq!(r["targets"]["ingest_vs_storing_subscriber_at_least"], 0.7, "{r}");
}

#[test]
fn bench_without_a_subcommand_prints_all_three_targets() {
    let r = report(&["bench", "--rounds", "1", "--seconds", "0.2", "--open-steps", "30000"]);
    for key in ["ingest_vs_storing_subscriber", "sampling_vs_gather", "sampling_vs_memcpy", "storage_vs_raw"] {
        positive(&r["targets"][key], "value");
    }
    assert!(r["targets"]["met"].is_boolean(), "{r}");
    assert_eq!(r["ingest"]["bench"], "ingest");
    assert_eq!(r["store"]["bench"], "store");
    assert_eq!((r["open"]["steps"].as_u64(), r["open"]["segments"].as_u64()), (Some(30000), Some(2)), "30000 image steps fill two segments: {r}");
    for key in ["with_index_files", "scanning_every_segment"] {
        positive(&r["open_s"], key);
    }
}
