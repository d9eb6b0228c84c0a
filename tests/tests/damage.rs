//! Damaged storage through the real binaries (the adversarial run's storage findings): a bad
//! chunk in the middle of a segment is corruption, not a torn tail — reported with its file and
//! offset, never truncated, the chunks after it still read — and a segment that went missing is
//! noticed; the server refuses to append to such a dataset unless told to, and then loss shows as
//! a gap, never as a clean audit.
use std::process::{Command, Output};
use std::time::Duration;

use tests::{bin, last_json, Experiment};

fn summary(exp: &Experiment) -> Output {
    Command::new(bin("buffer-server")).args(["summary", "--dataset", "pipeline", "--run-dir"]).arg(&exp.run_dir).output().unwrap()
}

fn json(out: &Output) -> serde_json::Value {
    serde_json::from_slice(out.stdout.split(|b| *b == b'\n').find(|l| l.starts_with(b"{")).unwrap()).unwrap()
}

/// Stores the pipeline's 200 steps (2 slots × 100, chunks of 64) and stops the server.
fn stored(test: &str) -> Experiment {
    let exp = Experiment::new(test);
    let server = exp.server();
    let a = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    assert_eq!(a["acknowledged"], serde_json::json!([100, 100]), "{a}");
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
    exp
}

/// The one segment of the pipeline dataset.
fn segment(exp: &Experiment) -> std::path::PathBuf {
    let mut segs: Vec<_> = std::fs::read_dir(exp.run_dir.join("datasets/pipeline"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "tds"))
        .collect();
    segs.sort();
    assert_eq!(segs.len(), 1, "{segs:?}");
    segs.remove(0)
}

#[test]
fn a_bad_chunk_mid_segment_is_reported_and_kept_and_appending_needs_a_new_segment() {
    let exp = stored("damagemid");
    let seg = segment(&exp);
    let mut bytes = std::fs::read(&seg).unwrap();
    // Chunk headers: magic, count, body_len, crc (u32 each) after the 8-byte segment magic.
    let body_len = |at: usize| u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()) as usize;
    let second = 8 + 16 + body_len(8);
    let count = u32::from_le_bytes(bytes[second + 4..second + 8].try_into().unwrap()) as u64;
    bytes[second + 16 + 100] ^= 0x01;
    std::fs::write(&seg, &bytes).unwrap();

    let out = summary(&exp);
    let s = json(&out);
    assert_eq!(out.status.code(), Some(3), "damage fails the audit: {s}");
    let name = seg.file_name().unwrap().to_string_lossy().into_owned();
    assert_eq!(s["damaged"][0]["segment"], name.as_str(), "{s}");
    assert_eq!(s["damaged"][0]["offset"].as_u64(), Some(second as u64), "{s}");
    assert_eq!((s["steps"].as_u64(), s["torn_tail_bytes"].as_u64()), (Some(200 - count), Some(0)), "the chunks after the damage still count: {s}");
    assert_eq!(s["missing_steps"].as_u64(), Some(count), "{s}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&name) && err.contains(&format!("offset {second}")), "{err}");

    // The server does not append into it, says why, and serves on; nothing is truncated.
    let server = exp.server();
    let refused = exp.pipeline_actor(&[]).finish(Duration::from_secs(60));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("damaged") && err.contains("on_damage"), "{err}");
    let other = last_json("actor", &exp.pipeline_actor(&["--dataset", "other"]).finish(Duration::from_secs(60)));
    assert_eq!(other["acknowledged"], serde_json::json!([100, 100]), "the server serves on: {other}");
    server.interrupt();
    server.finish(Duration::from_secs(30));
    assert_eq!(std::fs::read(&seg).unwrap(), bytes, "the damaged segment is kept byte for byte");

    // Told to, it appends into a new segment; sequence numbers go on from the highest stored.
    let server = exp.server_with(&["buffer.on_damage=\"new_segment\""]);
    let a = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    assert_eq!(a["acknowledged"], serde_json::json!([200, 200]), "{a}");
    server.interrupt();
    server.finish(Duration::from_secs(30));
    assert_eq!(std::fs::read(&seg).unwrap(), bytes);
    let out = summary(&exp);
    let s = json(&out);
    assert_eq!(s["steps"].as_u64(), Some(400 - count), "{s}");
    assert_eq!(s["gaps"].as_u64(), Some(count), "the lost chunk shows as a gap: {s}");
    assert_eq!((out.status.code(), s["segments"].as_u64()), (Some(3), Some(2)), "still damaged, now in two segments: {s}");
}

#[test]
fn a_deleted_segment_is_noticed_by_the_audit_and_the_server() {
    let exp = stored("damagegone");
    std::fs::remove_file(segment(&exp)).unwrap();
    let out = summary(&exp);
    let s = json(&out);
    assert_eq!((out.status.code(), s["steps"].as_u64(), s["missing_steps"].as_u64()), (Some(3), Some(0), Some(200)), "{s}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("200"), "{}", String::from_utf8_lossy(&out.stderr));
    let server = exp.server();
    let refused = exp.pipeline_actor(&[]).finish(Duration::from_secs(60));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("meta.json counted 200") && err.contains("on_damage"), "{err}");
    server.interrupt();
    server.finish(Duration::from_secs(30));
    assert!(
        std::fs::read_dir(exp.run_dir.join("datasets/pipeline")).unwrap().all(|e| e.unwrap().path().extension().is_none_or(|x| x != "tds")),
        "a refused dataset gets no new segment"
    );

    // Told to go on, sequence numbers continue from the highest ever stored, so the loss stays a gap.
    let server = exp.server_with(&["buffer.on_damage=\"new_segment\""]);
    let a = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    assert_eq!(a["published"], serde_json::json!([200, 200]), "{a}");
    server.interrupt();
    server.finish(Duration::from_secs(30));
    let s = json(&summary(&exp));
    assert_eq!((s["steps"].as_u64(), s["gaps"].as_u64(), s["duplicates"].as_u64()), (Some(200), Some(200), Some(0)), "{s}");
}

#[test]
fn closed_segments_are_opened_from_their_index_files_and_one_damaged_after_it_was_indexed_is_still_refused() {
    let exp = Experiment::new("damageidx").with_sets(&["buffer.segment_kib=4", "buffer.chunk_steps=16"]);
    let server = exp.server();
    last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
    let dir = exp.run_dir.join("datasets/pipeline");
    let mut segs: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "tds")).collect();
    segs.sort();
    assert!(segs.len() >= 4, "{segs:?}");
    assert!(segs.iter().all(|s| s.with_extension("idx").exists()), "the server leaves an index file beside every segment");

    // The next server reads the closed segments' files and scans only the newest segment.
    let server = exp.server();
    let a = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    assert_eq!(a["acknowledged"], serde_json::json!([200, 200]), "{a}");
    server.interrupt();
    let out = server.finish(Duration::from_secs(30));
    let log = String::from_utf8_lossy(&out.stderr);
    let opened = log.lines().find(|l| l.contains("opened dataset")).unwrap_or_default();
    assert!(opened.contains(&format!("index_files_read={}", segs.len() - 1)) && opened.contains("segments_scanned=1"), "{log}");

    // A byte flipped in place in a closed, indexed segment: its modification time moved on, so the
    // index file no longer describes it; the server scans it, finds the damage and refuses.
    std::thread::sleep(Duration::from_millis(20));
    let mid = &segs[1];
    let mut bytes = std::fs::read(mid).unwrap();
    bytes[8 + 16 + 60] ^= 0x01;
    std::fs::write(mid, &bytes).unwrap();
    let server = exp.server();
    let refused = exp.pipeline_actor(&[]).finish(Duration::from_secs(60));
    let err = String::from_utf8_lossy(&refused.stderr);
    let name = mid.file_name().unwrap().to_string_lossy().into_owned();
    assert!(!refused.status.success() && err.contains("damaged") && err.contains(&name), "{err}");
    server.interrupt();
    server.finish(Duration::from_secs(30));
    assert_eq!(std::fs::read(mid).unwrap(), bytes, "kept byte for byte");
}
