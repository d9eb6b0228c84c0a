//! Storage faults at the end of the files, through the real binaries: a whole last chunk or
//! recording entry that fails its checksum is damage (it was written whole), not a torn tail —
//! named by file and offset, never cut, and a replay of that batch fails at once rather than
//! waiting for it; only bytes cut short by the end of the file are a torn tail, and the server
//! says where it cut. Segments go by their numbers, and a stray far from them is refused.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use tests::{bin, last_json, Experiment, Proc};

/// Stores the pipeline's 200 steps (2 slots × 100) and stops the server.
fn stored(test: &str) -> Experiment {
    let exp = Experiment::new(test);
    let server = exp.server();
    let a = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    assert_eq!(a["acknowledged"], serde_json::json!([100, 100]), "{a}");
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
    exp
}

fn dataset(exp: &Experiment) -> PathBuf {
    exp.run_dir.join("datasets/pipeline")
}

/// The segment files of the pipeline dataset, by name.
fn segments(exp: &Experiment) -> Vec<PathBuf> {
    let mut s: Vec<_> = std::fs::read_dir(dataset(exp)).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|x| x == "tds")).collect();
    s.sort();
    s
}

/// (offset, length) of the last chunk of a segment: 8 bytes of magic, then chunks of a 16-byte
/// header (magic, count, body length, crc) and a body.
fn last_chunk(bytes: &[u8]) -> (usize, usize) {
    let mut at = 8;
    let mut last = None;
    while at + 16 <= bytes.len() {
        let len = 16 + u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()) as usize;
        last = Some((at, len));
        at += len;
    }
    last.expect("a chunk")
}

fn summary(exp: &Experiment) -> Output {
    Command::new(bin("buffer-server")).args(["summary", "--dataset", "pipeline", "--run-dir"]).arg(&exp.run_dir).output().unwrap()
}

fn name(path: &Path) -> String {
    path.file_name().unwrap().to_string_lossy().into_owned()
}

#[test]
fn a_flipped_byte_in_the_last_recording_entry_fails_its_replay_at_once_naming_the_entry() {
    let exp = stored("faultrec");
    let server = exp.server();
    let rec = Command::new(bin("stream-peer")).args(["batch", &exp.ns, "rec", "pipeline", "full", "record:r1", "4", "4", "16"]).output().unwrap();
    last_json("record", &rec);
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
    // `TDREC\0v1`, then entries of 16 + 16 × 4 rows + 4 (crc) bytes.
    const ENTRY: usize = 84;
    let path = exp.run_dir.join("recordings/r1.rec");
    let mut bytes = std::fs::read(&path).unwrap();
    assert_eq!(bytes.len(), 8 + 4 * ENTRY, "4 entries");
    let at = 8 + 3 * ENTRY;
    bytes[at + 30] ^= 0x01;
    std::fs::write(&path, &bytes).unwrap();

    let server = exp.server();
    let started = Instant::now();
    // A request timeout of a minute: a batch taken for not recorded yet would wait that long.
    let replay =
        Proc::spawn("replay", Command::new(bin("stream-peer")).args(["batch", &exp.ns, "rep", "pipeline", "full", "replay:r1", "4", "4", "16", "60000"]))
            .finish(Duration::from_secs(45));
    let took = started.elapsed();
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success(), "the server survives");
    let err = String::from_utf8_lossy(&replay.stderr);
    assert!(!replay.status.success(), "the replay of a damaged recording succeeded");
    assert!(took < Duration::from_secs(30), "batch 3 is not waited for ({took:?}): it is damaged, not unrecorded: {err}");
    let names = err.contains("batch 3 of recording") && err.contains("cannot be replayed") && err.contains("r1.rec") && err.contains("entry 3");
    assert!(names && err.contains(&format!("offset {at}")), "the error names the recording, the entry and its offset: {err}");
    assert_eq!(std::fs::read(&path).unwrap(), bytes, "the recording is kept byte for byte");
}

#[test]
fn a_whole_last_chunk_that_fails_its_crc_is_refused_naming_its_offset_and_kept_when_appending_goes_to_a_new_segment() {
    let exp = stored("faultlastchunk");
    let segs = segments(&exp);
    assert_eq!(segs.len(), 1, "{segs:?}");
    let seg = &segs[0];
    let mut bytes = std::fs::read(seg).unwrap();
    let (at, len) = last_chunk(&bytes);
    assert_eq!(at + len, bytes.len(), "the last chunk ends the file");
    bytes[at + len - 3] ^= 0x40;
    std::fs::write(seg, &bytes).unwrap();

    let out = summary(&exp);
    let s: serde_json::Value = serde_json::from_slice(out.stdout.split(|b| *b == b'\n').find(|l| l.starts_with(b"{")).unwrap()).unwrap();
    assert_eq!(out.status.code(), Some(3), "damage fails the audit: {s}");
    assert_eq!((s["damaged"][0]["segment"].as_str(), s["damaged"][0]["offset"].as_u64()), (Some(name(seg).as_str()), Some(at as u64)), "{s}");
    assert_eq!(s["torn_tail_bytes"].as_u64(), Some(0), "not a torn tail: {s}");

    // By default the dataset is refused, naming the segment and the offset; nothing is cut.
    let server = exp.server();
    let refused = exp.pipeline_actor(&[]).finish(Duration::from_secs(60));
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success(), "the server serves on");
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success(), "the damaged dataset is refused");
    assert!(err.contains(&name(seg)) && err.contains(&format!("offset {at}")) && err.contains("not a torn write") && err.contains("on_damage"), "{err}");
    assert_eq!(std::fs::read(seg).unwrap(), bytes, "kept byte for byte");
    assert_eq!(segments(&exp).len(), 1, "a refused dataset gets no new segment");

    // Told to go on, the server appends into a new segment; the damaged one stays as it is.
    let server = exp.server_with(&["buffer.on_damage=\"new_segment\""]);
    let a = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
    assert_eq!(a["acknowledged"], serde_json::json!([200, 200]), "{a}");
    assert_eq!(std::fs::read(seg).unwrap(), bytes, "the damaged segment is kept byte for byte");
    assert_eq!(segments(&exp).iter().map(|p| name(p)).collect::<Vec<_>>(), ["segment-000000.tds", "segment-000001.tds"]);
    assert_eq!(summary(&exp).status.code(), Some(3), "the audit still shows the damage");
}

#[test]
fn the_server_names_the_segment_and_offset_where_it_cuts_a_torn_tail() {
    let exp = stored("faulttorn");
    let seg = segments(&exp).remove(0);
    let mut bytes = std::fs::read(&seg).unwrap();
    let (at, len) = last_chunk(&bytes);
    // An append cut short: the last chunk's header declares more than the file holds.
    bytes.truncate(at + len - 10);
    std::fs::write(&seg, &bytes).unwrap();
    let server = exp.server_with(&["buffer.on_damage=\"new_segment\""]);
    let a = exp.pipeline_actor(&["--dataset", "pipeline"]).finish(Duration::from_secs(60));
    server.interrupt();
    let out = server.finish(Duration::from_secs(30));
    assert!(out.status.success() && a.status.success(), "{}", String::from_utf8_lossy(&a.stderr));
    let log = String::from_utf8_lossy(&out.stderr);
    let line = log.lines().find(|l| l.contains("truncating a torn tail")).unwrap_or_else(|| panic!("the cut is logged: {log}"));
    assert!(line.contains(&name(&seg)) && line.contains(&format!("offset={at}")) && line.contains(&format!("bytes={}", len - 10)), "{line}");
    assert_eq!(std::fs::read(&seg).unwrap()[..at], bytes[..at], "only the torn tail is cut");
}

#[test]
fn a_stray_segment_far_from_the_others_is_refused_naming_it_and_passed_over_when_told() {
    let exp = stored("faultstray");
    let seg = segments(&exp).remove(0);
    let original = std::fs::read(&seg).unwrap();
    let stray = dataset(&exp).join("segment-999999.tds");
    std::fs::write(&stray, b"").unwrap();
    // The audit sees the break in the numbering too.
    let audit = summary(&exp);
    let err = String::from_utf8_lossy(&audit.stderr);
    assert!(!audit.status.success() && err.contains("segment-999999.tds"), "the audit fails naming the stray: {err}");

    let server = exp.server();
    let refused = exp.pipeline_actor(&[]).finish(Duration::from_secs(60));
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success(), "the server serves on");
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("segment-999999.tds") && err.contains("missing") && err.contains("move it out"), "{err}");
    assert_eq!(std::fs::metadata(&stray).unwrap().len(), 0, "nothing written into the stray");
    assert_eq!(segments(&exp).len(), 2, "no segment added");

    // Told to go on, appending goes into a segment after the stray (segment-1000000, which comes
    // after segment-999999 by number), and every earlier file is kept.
    let server = exp.server_with(&["buffer.on_damage=\"new_segment\""]);
    let a = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
    assert_eq!(a["acknowledged"], serde_json::json!([200, 200]), "{a}");
    assert_eq!((std::fs::read(&seg).unwrap(), std::fs::metadata(&stray).unwrap().len()), (original, 0));
    assert!(dataset(&exp).join("segment-1000000.tds").exists(), "{:?}", segments(&exp));
    // And the next server reads the segments in that order: the new steps come after the old.
    let server = exp.server_with(&["buffer.on_damage=\"new_segment\""]);
    let a = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
    assert_eq!(a["acknowledged"], serde_json::json!([300, 300]), "sequences go on from the highest stored: {a}");
    assert_eq!(segments(&exp).len(), 3, "appended into segment-1000000: {:?}", segments(&exp));
}
