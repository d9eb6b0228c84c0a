//! Views and capacity through the real buffer-server: `uniform_half` draws from one block of every
//! pair, `with_overlay` pools two datasets without a window crossing between them, recordings on
//! either replay byte-identically, FIFO eviction keeps old steps out of new batches but not out of
//! old recordings, and `meta.json` names its run and counts what it holds.
use std::collections::HashSet;
use std::process::{Command, Output};
use std::time::Duration;

use serde_json::Value;
use tests::{bin, last_json, Experiment, Proc};

/// `uniform_half`'s block size (`buffer_server::views::UNIFORM_HALF_BLOCK`).
const BLOCK: u64 = 1024;
/// Set in the batch's `stream` key for rows of the overlay dataset.
const OVERLAY_BIT: u64 = 1 << 31;

/// One experiment with its buffer-server running (with the test's `--set`s; stopped with Ctrl-C
/// when dropped). Derefs to the experiment.
struct Served {
    exp: Experiment,
    server_sets: Vec<String>,
    server: Option<Proc>,
}

impl Served {
    fn new(test: &str, server_sets: &[&str]) -> Self {
        let mut exp = Self { exp: Experiment::new(test), server_sets: server_sets.iter().map(|s| s.to_string()).collect(), server: None };
        exp.start_server();
        exp
    }

    fn start_server(&mut self) {
        let sets: Vec<&str> = self.server_sets.iter().map(String::as_str).collect();
        self.server = Some(self.exp.server_with(&sets));
    }

    fn restart_server(&mut self) {
        let s = self.server.take().expect("running");
        s.interrupt();
        let out = s.finish(Duration::from_secs(30));
        assert!(out.status.success(), "buffer-server: {}", String::from_utf8_lossy(&out.stderr));
        self.start_server();
    }

    /// Runs actor `id` to completion: `steps` per slot (2 slots) into `dataset`.
    fn actor(&self, id: &str, dataset: &str, steps: u64, extra: &[&str]) {
        let steps_set = format!("pipeline.steps_per_slot={steps}");
        let mut args = vec!["--id", id, "--dataset", dataset, "--set", &steps_set];
        args.extend_from_slice(extra);
        let summary = last_json("actor", &self.exp.pipeline_actor(&args).finish(Duration::from_secs(120)));
        assert_eq!(summary["acknowledged"], serde_json::json!([steps, steps]), "{summary}");
    }

    /// A minimal learner asking for `count` batches of 4×16 from `dataset` through `view`.
    fn learner(&self, name: &str, dataset: &str, view: &str, mode: &str, count: u32) -> Output {
        Proc::spawn(name, Command::new(env!("CARGO_BIN_EXE_stream-peer")).args(["batch", &self.ns, name, dataset, view, mode, &count.to_string(), "4", "16"]))
            .finish(Duration::from_secs(60))
    }

    fn batches(&self, name: &str, dataset: &str, view: &str, mode: &str, count: u32) -> Value {
        let v = last_json(name, &self.learner(name, dataset, view, mode, count));
        assert_eq!(v["batches"], count, "{name}: {v}");
        assert_eq!(v["running_hash"], v["server_hash"], "{name}: its own running hash must equal the server's");
        assert_eq!(v["rows_consecutive"], true, "{name}: every row must be 16 consecutive steps of one stream");
        v
    }

    /// A learner that must be refused: its stderr.
    fn refused(&self, name: &str, dataset: &str, view: &str) -> String {
        let out = self.learner(name, dataset, view, "sample", 1);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!out.status.success(), "{name}: view {view:?} of {dataset:?} must be refused; stdout {}", String::from_utf8_lossy(&out.stdout));
        err
    }
}

impl std::ops::Deref for Served {
    type Target = Experiment;

    fn deref(&self) -> &Experiment {
        &self.exp
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        if let Some(s) = self.server.take() {
            s.interrupt();
            let _ = s.finish(Duration::from_secs(30));
        }
    }
}

/// `[stream, first seq]` of every row a learner received.
fn windows(v: &Value) -> Vec<(u64, u64)> {
    v["windows"].as_array().unwrap().iter().map(|w| (w[0].as_u64().unwrap(), w[1].as_u64().unwrap())).collect()
}

#[test]
fn uniform_half_draws_from_one_block_of_every_pair_and_its_recording_replays_byte_identically() {
    // 2 slots × 3000 steps: per slot blocks 0 and 1 (one pair) and most of block 2.
    let exp = Served::new("uniformhalf", &[]);
    exp.actor("0", "pipeline", 3000, &[]);
    let active = exp.batches("active", "pipeline", "uniform_half", "record:mixed", 30);
    let mut touched: HashSet<(u64, u64)> = HashSet::new();
    for (stream, first) in windows(&active) {
        touched.insert((stream, first / BLOCK));
        touched.insert((stream, (first + 15) / BLOCK));
    }
    for stream in [0, 1] {
        assert!(!(touched.contains(&(stream, 0)) && touched.contains(&(stream, 1))), "stream {stream}: windows from both blocks of pair 0: {touched:?}");
    }
    let tandem = exp.batches("tandem", "pipeline", "full", "replay:mixed", 30);
    assert_eq!(active["hashes"], tandem["hashes"], "batch by batch");
    // A full-view learner with the same number of rows does reach both blocks of a pair.
    let full = exp.batches("fullview", "pipeline", "full", "sample", 30);
    let full_blocks: HashSet<(u64, u64)> = windows(&full).into_iter().map(|(s, f)| (s, f / BLOCK)).collect();
    assert!(full_blocks.iter().filter(|(_, b)| *b < 2).count() > 2, "{full_blocks:?}");
}

#[test]
fn with_overlay_pools_two_datasets_without_crossing_and_unfit_overlays_or_views_are_named() {
    let exp = Served::new("overlay", &[]);
    exp.actor("0", "pipeline", 100, &[]);
    exp.actor("1", "passive", 100, &[]);
    exp.actor("2", "other", 100, &["--set", "actor.env=\"minatar/breakout\""]);
    let active = exp.batches("active", "pipeline", "with_overlay:passive", "record:auto", 8);
    let streams: HashSet<u64> = active["streams"].as_array().unwrap().iter().map(|s| s.as_u64().unwrap()).collect();
    assert!(streams.iter().any(|s| s & OVERLAY_BIT == 0), "rows from the base: {streams:?}");
    assert!(streams.iter().any(|s| s & OVERLAY_BIT != 0), "rows from the overlay: {streams:?}");
    let tandem = exp.batches("tandem", "pipeline", "full", "replay:auto", 8);
    assert_eq!(active["hashes"], tandem["hashes"], "batch by batch");

    let err = exp.refused("a", "pipeline", "with_overlay:ghost");
    assert!(err.contains("UnknownDataset") && err.contains("ghost") && err.contains("passive"), "{err}");
    let err = exp.refused("b", "pipeline", "with_overlay:other");
    assert!(err.contains("UnknownDataset") && err.contains("other") && err.contains("minatar/breakout") && err.contains("passive"), "{err}");
    let err = exp.refused("c", "pipeline", "no_such_view");
    assert!(err.contains("is not known") && err.contains("no_such_view") && err.contains("uniform_half") && err.contains("with_overlay"), "{err}");
    // The server keeps serving everyone else.
    exp.batches("d", "passive", "with_overlay:pipeline", "sample", 2);
}

#[test]
fn beyond_capacity_batches_come_from_the_newest_steps_and_an_older_recording_still_replays() {
    // Capacity 100 steps. Actor 0 stores 2 × 40; a recording is made; actor 1 then stores 2 × 100
    // more (280 in all), so only insertions 180..280 are held: actor 1's seqs 50..99 (streams 2, 3).
    let mut exp = Served::new("capacity", &["buffer.capacity_steps=100"]);
    exp.actor("0", "pipeline", 40, &[]);
    let early = exp.batches("active", "pipeline", "full", "record:early", 3);
    exp.actor("1", "pipeline", 100, &[]);
    let late = exp.batches("late", "pipeline", "full", "sample", 10);
    let streams: HashSet<u64> = late["streams"].as_array().unwrap().iter().map(|s| s.as_u64().unwrap()).collect();
    assert!(streams.is_subset(&HashSet::from([2, 3])), "only actor 1's slots are held: {late}");
    assert!(late["min_seq"].as_u64().unwrap() >= 50, "only the newest 100 steps are sampled: {late}");
    let replay = exp.batches("tandem", "pipeline", "full", "replay:early", 3);
    assert_eq!(early["hashes"], replay["hashes"], "a recording made before eviction replays identically");
    exp.restart_server();
    let again = exp.batches("tandem2", "pipeline", "full", "replay:early", 3);
    assert_eq!(early["hashes"], again["hashes"], "and again after a restart rebuilt the index");
}

#[test]
fn meta_json_names_the_producing_run_and_counts_steps_and_episodes() {
    let exp = Served::new("metajson", &[]);
    exp.actor("0", "pipeline", 100, &[]);
    exp.actor("1", "pipeline", 50, &[]);
    let meta: Value = serde_json::from_slice(&std::fs::read(exp.run_dir.join("datasets/pipeline/meta.json")).unwrap()).unwrap();
    let out = Command::new(bin("buffer-server")).args(["summary", "--run-dir"]).arg(&exp.run_dir).output().unwrap();
    let summary = last_json("buffer-server summary", &out);
    assert_eq!(meta["steps"], 300, "{meta}");
    assert_eq!(meta["episodes"], summary["episodes"], "{meta} vs {summary}");
    assert!(summary["episodes"].as_u64().unwrap() > 0, "{summary}");
    assert_eq!(meta["sources"], serde_json::json!(["0", "1"]), "{meta}");
    assert_eq!(meta["run"]["namespace"], exp.ns.as_str(), "{meta}");
    assert_eq!(meta["run"]["run_dir"], exp.run_dir.display().to_string(), "{meta}");
    assert_eq!(meta["regime"], Value::Null, "{meta}");
}
