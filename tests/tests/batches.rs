//! Batches through the real buffer-server: an Active learner records the windows of every batch it
//! trains on; a Tandem learner replays them and must see byte-identical batches in the same order
//! (invariant 2 of the design), whether it runs after the Active learner or beside it.
use std::process::Command;
use std::time::Duration;

use tests::{http_get, last_json, Experiment, Proc};

/// A running buffer-server of one experiment that holds the `pipeline` dataset of one actor run
/// (ci preset: 2 slots × 100 steps); stopped with Ctrl-C when dropped. Derefs to the experiment.
struct WithData {
    exp: Experiment,
    server: Option<Proc>,
}

impl WithData {
    fn new(test: &str) -> Self {
        Self::with_server_sets(test, &[])
    }

    fn with_server_sets(test: &str, server_sets: &[&str]) -> Self {
        let exp = Experiment::new(test);
        let server = Some(exp.server_with(server_sets));
        let summary = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
        assert_eq!(summary["acknowledged"], serde_json::json!([100, 100]), "{summary}");
        Self { exp, server }
    }

    /// A minimal learner process asking for `count` batches of 4×16.
    fn learner(&self, name: &str, view: &str, mode: &str, count: u32) -> Proc {
        Proc::spawn(
            name,
            Command::new(env!("CARGO_BIN_EXE_stream-peer")).args(["batch", &self.ns, name, "pipeline", view, mode, &count.to_string(), "4", "16"]),
        )
    }
}

impl std::ops::Deref for WithData {
    type Target = Experiment;

    fn deref(&self) -> &Experiment {
        &self.exp
    }
}

impl Drop for WithData {
    fn drop(&mut self) {
        if let Some(s) = self.server.take() {
            s.interrupt();
            let _ = s.finish(Duration::from_secs(30));
        }
    }
}

fn check_batches(name: &str, v: &serde_json::Value, count: usize) {
    assert_eq!(v["batches"], count, "{name}: {v}");
    assert_eq!(v["running_hash"], v["server_hash"], "{name}: its own running hash must equal the server's");
    assert_eq!(v["rows_consecutive"], true, "{name}: every row must be T consecutive steps of one slot");
    assert_eq!(v["first_flags_ok"], true, "{name}: is_first must mark exactly the reset observations");
}

/// A learner past its recording's end (the server stopped between delivering batches and
/// recording them) goes on: the lost batches become holes, so indices stay its update counts, and
/// a replay stops at the first hole, naming it. A learner behind the end (resumed from an older
/// checkpoint) gets the batches after its index set aside, copied first.
#[test]
fn a_recording_follows_its_learners_update_count_with_holes_ahead_and_set_aside_behind() {
    let exp = WithData::new("recholes");
    let ahead = last_json("ahead", &exp.learner("ahead", "full", "record-at:r:2", 3).finish(Duration::from_secs(60)));
    check_batches("ahead", &ahead, 3);
    let out = exp.learner("tandem", "full", "replay:r", 5).finish(Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("batch 0 of recording") && err.contains("was lost: its learner trained on it"), "{err}");
    // Behind: at batch 3 of 5 recorded; 3 and 4 are set aside and recorded anew.
    let behind = last_json("behind", &exp.learner("behind", "full", "record-at:r:3", 1).finish(Duration::from_secs(60)));
    check_batches("behind", &behind, 1);
    assert!(exp.run_dir.join("recordings/r.rec.from-3").exists());
    assert_eq!(
        std::fs::metadata(exp.run_dir.join("recordings/r.rec")).unwrap().len(),
        std::fs::metadata(exp.run_dir.join("recordings/r.rec.from-3")).unwrap().len() - (16 + 16 * 4 + 4)
    );
}

#[test]
fn a_tandem_learner_sees_the_same_batches_as_active() {
    let exp = WithData::new("tandemafter");
    let active = last_json("active", &exp.learner("active", "full", "record:run1", 6).finish(Duration::from_secs(60)));
    let tandem = last_json("tandem", &exp.learner("tandem", "full", "replay:run1", 6).finish(Duration::from_secs(60)));
    check_batches("active", &active, 6);
    check_batches("tandem", &tandem, 6);
    assert_eq!(active["hashes"], tandem["hashes"], "batch by batch");
    assert_eq!(active["running_hash"], tandem["running_hash"]);
    let distinct: std::collections::HashSet<_> = active["hashes"].as_array().unwrap().iter().collect();
    assert!(distinct.len() > 1, "sampled batches should differ from one another: {active}");
    assert!(exp.run_dir.join("recordings/run1.rec").exists());
    let addr = std::fs::read_to_string(exp.run_dir.join("metrics-buffer-server.addr")).unwrap();
    let metrics = http_get(&addr, "/metrics");
    assert!(metrics.contains("buffer_server_served_batches_total 12"), "{metrics}");
    assert!(metrics.contains("buffer_server_recording_batches{recording=\"run1\"} 6"), "{metrics}");
    assert!(metrics.contains("buffer_server_dataset_steps{dataset=\"pipeline\"} 200"), "{metrics}");
    assert!(metrics.contains("buffer_server_batch_seconds_count 12"), "{metrics}");
}

#[test]
fn a_tandem_learner_started_first_waits_for_each_batch_to_be_recorded() {
    let exp = WithData::new("tandemlive");
    let tandem = exp.learner("tandem", "full", "replay:live", 4);
    std::thread::sleep(Duration::from_millis(300));
    let active = last_json("active", &exp.learner("active", "full", "record:live", 4).finish(Duration::from_secs(60)));
    let tandem = last_json("tandem", &tandem.finish(Duration::from_secs(60)));
    check_batches("active", &active, 4);
    assert_eq!(active["hashes"], tandem["hashes"]);
}

#[test]
fn two_learners_sampling_the_same_data_get_different_but_valid_batches() {
    let exp = WithData::new("sampling");
    let a = last_json("a", &exp.learner("a", "second_half", "sample", 3).finish(Duration::from_secs(60)));
    let b = last_json("b", &exp.learner("b", "first_half", "sample", 3).finish(Duration::from_secs(60)));
    check_batches("a", &a, 3);
    check_batches("b", &b, 3);
    assert_ne!(a["hashes"], b["hashes"]);
}

#[test]
fn an_unknown_view_or_dataset_is_refused_by_name_and_the_server_keeps_serving() {
    let exp = WithData::new("badbatch");
    // A view that is none is refused before it is sent by our clients (the view is a type on the
    // wire), and by the server, naming it, when a client in another language sends one.
    let out = exp.learner("x", "no_such_view", "sample", 1).finish(Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("no_such_view") && err.contains("is not known"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_stream-peer")).args(["control", &exp.ns, "bad-view"]).output().unwrap();
    let reply = last_json("bad-view", &out)["reply"].as_str().unwrap().to_owned();
    assert!(reply.contains("Malformed") && reply.contains("no_such_view") && reply.contains("uniform_half"), "{reply}");
    let out =
        Command::new(env!("CARGO_BIN_EXE_stream-peer")).args(["batch", &exp.ns, "y", "no_such_dataset", "full", "sample", "1", "4", "16"]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("UnknownDataset") && err.contains("no_such_dataset"), "{err}");
    let ok = last_json("z", &exp.learner("z", "full", "sample", 2).finish(Duration::from_secs(60)));
    check_batches("z", &ok, 2);
}

#[test]
fn a_learner_ahead_of_its_train_ratio_waits_and_is_told_why() {
    // Train ratio 0.5 replayed steps per env step, 4×16 batches, min_steps 64 (ci): after the 200
    // stored steps, 1 + ⌊(200 − 64)·0.5 / 64⌋ = 2 batches are allowed; the third must wait.
    let exp = WithData::with_server_sets("ratio", &["buffer.train_ratio=0.5"]);
    let two = exp.learner("paced", "full", "sample", 2);
    check_batches("paced", &last_json("paced", &two.finish(Duration::from_secs(60))), 2);
    let out = Proc::spawn(
        "eager",
        Command::new(env!("CARGO_BIN_EXE_stream-peer")).args(["batch", &exp.ns, "eager", "pipeline", "full", "sample", "3", "4", "16", "500"]),
    )
    .finish(Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the third batch must not be served");
    assert!(err.contains("batch 2") && err.contains("train ratio 0.5") && err.contains("allows 2 after 200 env steps"), "{err}");
}

#[test]
fn nothing_is_recorded_for_a_learner_that_cannot_receive_the_batch() {
    let exp = WithData::new("recnostream");
    let out = exp.learner("lonely", "full", "unopened-record:lonely", 1).finish(Duration::from_secs(60));
    let v = last_json("lonely", &out);
    assert!(v["reply"].as_str().unwrap().contains("NoBatchStream"), "{v}");
    assert!(!exp.run_dir.join("recordings/lonely.rec").exists(), "a batch nobody received was recorded");
}

#[test]
fn a_stored_step_of_other_sizes_than_the_datasets_meta_is_an_error_not_a_zero_filled_batch() {
    // The pipeline dataset, its meta.json changed to claim one more observation value per step.
    let mut exp = WithData::new("sizemismatch");
    let first = exp.server.take().unwrap();
    first.interrupt();
    first.finish(Duration::from_secs(30));
    let meta_path = exp.run_dir.join("datasets/pipeline/meta.json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&meta_path).unwrap()).unwrap();
    let dim = meta["obs"]["Vector"]["dim"].as_u64().expect("a vector dataset");
    meta["obs"]["Vector"]["dim"] = serde_json::json!(dim + 1);
    std::fs::write(&meta_path, serde_json::to_vec(&meta).unwrap()).unwrap();
    let server = exp.server();
    let out = exp.learner("reader", "full", "record:r1", 1).finish(Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a batch came back: {}", String::from_utf8_lossy(&out.stdout));
    assert!(err.contains("pipeline") && err.contains("meta.json"), "the error names the dataset and what disagrees: {err}");
    let rec = exp.run_dir.join("recordings/r1.rec");
    assert!(std::fs::metadata(&rec).map_or(0, |m| m.len()) <= 8, "a withheld batch was recorded");
    // The server serves on.
    let err = String::from_utf8_lossy(&exp.learner("other", "nope", "sample", 1).finish(Duration::from_secs(60)).stderr).into_owned();
    assert!(err.contains("nope"), "{err}");
    server.interrupt();
    server.finish(Duration::from_secs(30));
}

#[test]
fn a_damaged_recording_entry_is_an_error_naming_it_and_the_server_serves_on() {
    let mut exp = WithData::new("recdamage");
    let active = last_json("active", &exp.learner("active", "full", "record:run1", 6).finish(Duration::from_secs(60)));
    check_batches("active", &active, 6);
    let first = exp.server.take().unwrap();
    first.interrupt();
    first.finish(Duration::from_secs(30));
    // Entry 2 of 6 (8-byte magic, then 16 + 16·B + 4 bytes per entry, B = 4).
    let path = exp.run_dir.join("recordings/run1.rec");
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[8 + 2 * (16 + 16 * 4 + 4) + 20] ^= 1;
    std::fs::write(&path, &bytes).unwrap();
    exp.server = Some(exp.server());
    let out = exp.learner("tandem", "full", "replay:run1", 3).finish(Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("entry 2") && err.contains("run1.rec"), "{err}");
    assert_eq!(std::fs::read(&path).unwrap(), bytes, "the recording is not cut");
    let other = last_json("sampler", &exp.learner("sampler", "full", "sample", 2).finish(Duration::from_secs(60)));
    check_batches("sampler", &other, 2);
}
