//! The corruption suite: one stored dataset (several small segments) and one recording, damaged
//! in many ways and places — bytes flipped in segment and chunk headers and bodies, files
//! truncated mid-chunk, at a chunk boundary and to nothing, deleted, chunks and segments
//! duplicated, `meta.json` broken, recording entries flipped and cut — in the first, a middle and
//! the last segment. Each time, through the real binaries:
//! - the audit (`buffer-server summary`) never comes out clean, and says where;
//! - `serve` deletes nothing: every file is kept byte for byte (a torn tail of the newest segment,
//!   the bytes after its last valid chunk, is the only thing it may cut) whether it refuses the
//!   dataset (by default) or appends to it (`buffer.on_damage = "new_segment"`);
//! - after appending, the audit still shows the loss;
//! - a replay of a damaged recording fails naming the recording and the batch.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::Duration;

use tests::{bin, last_json, Experiment, Proc};

/// Small segments (4 KiB) of small chunks (16 steps), so 200 steps span several segments.
const SETS: [&str; 2] = ["buffer.segment_kib=4", "buffer.chunk_steps=16"];

/// The undamaged run folder, made once: `datasets/pipeline` (2 slots × 100 steps) and
/// `recordings/r1.rec` (8 batches).
fn fixture() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let exp = Experiment::new("corruptfix").with_sets(&SETS);
        let server = exp.server();
        let a = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(60)));
        assert_eq!(a["acknowledged"], serde_json::json!([100, 100]), "{a}");
        let rec = Command::new(bin("stream-peer")).args(["batch", &exp.ns, "rec", "pipeline", "full", "record:r1", "8", "4", "16"]).output().unwrap();
        last_json("record", &rec);
        server.interrupt();
        assert!(server.finish(Duration::from_secs(30)).status.success());
        // Under cargo's folder for test files (one per build, replaced by the next run), not the
        // temp folder: a static is never dropped, so nothing would remove it there.
        let keep = Path::new(env!("CARGO_TARGET_TMPDIR")).join("corruption-fixture");
        let _ = std::fs::remove_dir_all(&keep);
        for sub in ["datasets", "recordings"] {
            copy_dir(&exp.run_dir.join(sub), &keep.join(sub));
        }
        assert!(segments(&keep).len() >= 4, "the fixture spans several segments: {:?}", segments(&keep));
        keep
    })
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        if e.path().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

fn dataset(run_dir: &Path) -> PathBuf {
    run_dir.join("datasets/pipeline")
}

fn segments(run_dir: &Path) -> Vec<PathBuf> {
    let mut s: Vec<_> =
        std::fs::read_dir(dataset(run_dir)).unwrap().flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "tds")).collect();
    s.sort();
    s
}

/// (offset, total length) of each chunk of a segment: 8 bytes of segment magic, then chunks of a
/// 16-byte header (magic, count, body length, crc) and a body.
fn chunks(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut at = 8;
    while at + 16 <= bytes.len() {
        let len = 16 + u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()) as usize;
        out.push((at, len));
        at += len;
    }
    out
}

/// Every file of the dataset folder with its bytes, but the segments' index files: those are a
/// cache of a scan, rewritten whenever they no longer describe their segment (a copied folder's
/// segments have new modification times).
fn files(run_dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut f: Vec<_> = std::fs::read_dir(dataset(run_dir))
        .unwrap()
        .flatten()
        .filter(|e| e.path().extension().is_none_or(|x| x != "idx"))
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect();
    f.sort();
    f
}

fn summary(run_dir: &Path) -> Output {
    Command::new(bin("buffer-server")).args(["summary", "--dataset", "pipeline", "--run-dir"]).arg(run_dir).output().unwrap()
}

/// The audit is not clean, and its report says where (a segment and offset, or meta.json's count
/// against the segments', or the gaps and duplicates in the slots' sequences).
fn assert_audit_fails(case: &str, run_dir: &Path) {
    let out = summary(run_dir);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{case}: the audit came out clean: {}", String::from_utf8_lossy(&out.stdout));
    let names_place = err.contains("segment-") || err.contains("meta.json") || err.contains("gaps");
    assert!(names_place, "{case}: the audit does not say where: {err}");
}

/// Serves the damaged dataset to an actor: refused by default, appended to with `new_segment`;
/// either way nothing is deleted, and the audit still fails afterwards.
fn assert_serve_keeps_everything(case: &str, exp: &Experiment) {
    let before = files(&exp.run_dir);
    // Only the newest segment has a torn tail (the summary counts no other).
    let torn = last_json_or_null(&summary(&exp.run_dir))["torn_tail_bytes"].as_u64().unwrap_or(0) as usize;
    for on_damage in ["refuse", "new_segment"] {
        let set = format!("buffer.on_damage=\"{on_damage}\"");
        let server = exp.server_with(&[&set]);
        let actor = exp.pipeline_actor(&[]).finish(Duration::from_secs(60));
        server.interrupt();
        let s = server.finish(Duration::from_secs(30));
        assert!(s.status.success(), "{case}: the server survives the damaged dataset: {}", String::from_utf8_lossy(&s.stderr));
        if on_damage == "new_segment" {
            assert!(actor.status.success(), "{case}: told to go on, the server appends: {}", String::from_utf8_lossy(&actor.stderr));
        }
        let after: std::collections::HashMap<_, _> = files(&exp.run_dir).into_iter().collect();
        let last_segment = before.iter().filter(|(n, _)| n.ends_with(".tds")).map(|(n, _)| n.clone()).next_back();
        for (name, bytes) in &before {
            let now = after.get(name).unwrap_or_else(|| panic!("{case} ({on_damage}): {name} was deleted"));
            if name == "meta.json" {
                continue;
            }
            let keep = if Some(name) == last_segment.as_ref() { bytes.len().saturating_sub(torn) } else { bytes.len() };
            let kept = now.len() >= keep && now[..keep] == bytes[..keep];
            assert!(kept, "{case} ({on_damage}): {name} changed ({} bytes before, {} after, torn tail {torn})", bytes.len(), now.len());
        }
        assert_audit_fails(&format!("{case} after serving ({on_damage})"), &exp.run_dir);
    }
}

fn last_json_or_null(out: &Output) -> serde_json::Value {
    String::from_utf8_lossy(&out.stdout).lines().rev().find_map(|l| serde_json::from_str(l).ok()).unwrap_or(serde_json::Value::Null)
}

/// A fresh experiment holding a copy of the fixture, damaged by `damage`.
fn damaged(damage: impl FnOnce(&Path)) -> Experiment {
    let exp = Experiment::new("corrupt").with_sets(&SETS);
    for sub in ["datasets", "recordings"] {
        copy_dir(&fixture().join(sub), &exp.run_dir.join(sub));
    }
    damage(&exp.run_dir);
    exp
}

fn edit(path: &Path, f: impl FnOnce(&mut Vec<u8>)) {
    let mut bytes = std::fs::read(path).unwrap();
    f(&mut bytes);
    std::fs::write(path, bytes).unwrap();
}

/// Every kind of damage to segment `which` (an index into the sorted segments).
fn damage_segment(which: fn(usize) -> usize) {
    type Damage = (&'static str, fn(&mut Vec<u8>));
    let in_segment: [Damage; 11] = [
        ("flip segment magic", |b| b[0] ^= 0xff),
        ("flip first chunk magic", |b| b[8] ^= 0x01),
        ("flip first chunk count", |b| b[12] ^= 0x01),
        ("flip first chunk length", |b| b[16] ^= 0x01),
        ("flip first chunk crc", |b| b[20] ^= 0x01),
        ("flip first chunk body", |b| b[24 + 10] ^= 0x01),
        ("flip last chunk body", |b| {
            let (at, len) = *chunks(b).last().unwrap();
            b[at + len - 3] ^= 0x40;
        }),
        ("truncate mid last chunk", |b| {
            let n = b.len() - 10;
            b.truncate(n);
        }),
        ("truncate at the last chunk boundary", |b| {
            let (at, _) = *chunks(b).last().unwrap();
            b.truncate(at);
        }),
        ("truncate to nothing", |b| b.clear()),
        ("duplicate the first chunk", |b| {
            let (at, len) = chunks(b)[0];
            let copy = b[at..at + len].to_vec();
            b.splice(at + len..at + len, copy);
        }),
    ];
    for (what, f) in in_segment {
        let case = format!("{what} (segment {})", which(segments(fixture()).len()));
        let exp = damaged(|run| {
            let segs = segments(run);
            edit(&segs[which(segs.len())], f);
        });
        assert_audit_fails(&case, &exp.run_dir);
        assert_serve_keeps_everything(&case, &exp);
    }
    let case = format!("delete (segment {})", which(segments(fixture()).len()));
    let exp = damaged(|run| {
        let segs = segments(run);
        std::fs::remove_file(&segs[which(segs.len())]).unwrap();
    });
    assert_audit_fails(&case, &exp.run_dir);
    assert_serve_keeps_everything(&case, &exp);
}

#[test]
fn damage_to_the_first_segment_is_reported_and_nothing_is_deleted() {
    damage_segment(|_| 0);
}

#[test]
fn damage_to_a_middle_segment_is_reported_and_nothing_is_deleted() {
    damage_segment(|n| n / 2);
}

#[test]
fn damage_to_the_last_segment_is_reported_and_nothing_is_deleted() {
    damage_segment(|n| n - 1);
}

#[test]
fn a_duplicated_segment_or_a_broken_meta_json_is_reported_and_nothing_is_deleted() {
    let exp = damaged(|run| {
        let segs = segments(run);
        let next = segs.last().unwrap().with_file_name(format!("segment-{:06}.tds", segs.len()));
        std::fs::copy(segs.last().unwrap(), next).unwrap();
    });
    assert_audit_fails("duplicate the last segment", &exp.run_dir);
    assert_serve_keeps_everything("duplicate the last segment", &exp);

    type Damage = (&'static str, fn(&Path));
    let meta: [Damage; 4] = [
        ("meta.json: steps lowered", |p| edit(p, |b| *b = String::from_utf8_lossy(b).replace("\"steps\":200", "\"steps\":100").into_bytes())),
        ("meta.json: truncated", |p| edit(p, |b| b.truncate(b.len() / 2))),
        ("meta.json: garbage", |p| edit(p, |b| b[0] = b'#')),
        ("meta.json: deleted", |p| std::fs::remove_file(p).unwrap()),
    ];
    for (case, f) in meta {
        let exp = damaged(|run| f(&dataset(run).join("meta.json")));
        let out = summary(&exp.run_dir);
        let err = String::from_utf8_lossy(&out.stderr);
        if case.contains("lowered") {
            // Counts below the segments' are corrected from the segments; the high-water marks
            // still hold every slot's sequence, so nothing is lost and the audit is clean.
            assert!(out.status.success(), "{case}: {err}");
            continue;
        }
        assert!(!out.status.success() && err.contains("meta.json"), "{case}: the audit names meta.json: {err}");
        let server = exp.server();
        let actor = exp.pipeline_actor(&[]).finish(Duration::from_secs(60));
        server.interrupt();
        assert!(server.finish(Duration::from_secs(30)).status.success(), "{case}: the server survives");
        let err = String::from_utf8_lossy(&actor.stderr);
        assert!(!actor.status.success() && err.contains("meta.json"), "{case}: the server refuses the dataset naming meta.json: {err}");
        assert_eq!(segments(&exp.run_dir).len(), segments(fixture()).len(), "{case}: no segment added or removed");
        for (seg, orig) in segments(&exp.run_dir).iter().zip(segments(fixture())) {
            assert_eq!(std::fs::read(seg).unwrap(), std::fs::read(orig).unwrap(), "{case}: {} kept byte for byte", seg.display());
        }
    }
}

#[test]
fn another_envs_meta_json_is_refused_naming_both_layouts_and_nothing_is_appended() {
    let exp = damaged(|run| {
        let path = dataset(run).join("meta.json");
        let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        meta["env"] = "minatar/breakout".into();
        meta["obs"] = serde_json::json!({"Image": {"height": 10, "width": 10, "channels": 4}});
        meta["action"] = serde_json::json!({"Discrete": {"n": 3}});
        std::fs::write(&path, serde_json::to_vec(&meta).unwrap()).unwrap();
    });
    let out = summary(&exp.run_dir);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the audit of records under another env's meta.json is not clean: {}", String::from_utf8_lossy(&out.stdout));
    assert!(err.contains("minatar/breakout") && err.contains("segment-") && err.contains("Vector"), "it names meta's env and the record's layout: {err}");
    let server = exp.server();
    let actor = exp.pipeline_actor(&[]).finish(Duration::from_secs(60));
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success(), "the server survives");
    let err = String::from_utf8_lossy(&actor.stderr);
    assert!(!actor.status.success(), "the server refuses to append to it");
    assert!(err.contains("meta.json") && err.contains("minatar/breakout") && err.contains("F32Vector"), "the refusal names both: {err}");
    for (seg, orig) in segments(&exp.run_dir).iter().zip(segments(fixture())) {
        assert_eq!(std::fs::read(seg).unwrap(), std::fs::read(orig).unwrap(), "{} kept byte for byte", seg.display());
    }
    assert_eq!(segments(&exp.run_dir).len(), segments(fixture()).len(), "no segment added");
}

#[test]
fn a_damaged_recording_fails_its_replay_naming_the_recording_and_the_batch() {
    // `TDREC\0v1`, then 8 entries of 16 + 16 × 4 rows + 4 (crc) bytes. (damage, first batch that
    // cannot be replayed: the ones before it replay).
    type Damage = (&'static str, fn(&mut Vec<u8>), u32);
    const ENTRY: usize = 84;
    let cases: [Damage; 4] = [
        ("flip in the first entry", |b| b[8 + 20] ^= 0x01, 0),
        ("flip in a middle entry", |b| b[8 + 4 * ENTRY + 30] ^= 0x01, 4),
        ("flip in the last entry", |b| b[8 + 7 * ENTRY + 30] ^= 0x01, 7),
        ("truncate mid last entry", |b| b.truncate(8 + 7 * ENTRY + 40), 7),
    ];
    for (case, f, bad) in cases {
        let exp = damaged(|run| edit(&run.join("recordings/r1.rec"), f));
        assert_eq!(std::fs::metadata(fixture().join("recordings/r1.rec")).unwrap().len(), 8 + 8 * 84, "the fixture's recording holds 8 entries");
        let server = exp.server();
        let replay =
            Proc::spawn("replay", Command::new(bin("stream-peer")).args(["batch", &exp.ns, "rep", "pipeline", "full", "replay:r1", "8", "4", "16", "3000"]))
                .finish(Duration::from_secs(60));
        server.interrupt();
        let s = server.finish(Duration::from_secs(30));
        assert!(s.status.success(), "{case}: the server survives: {}", String::from_utf8_lossy(&s.stderr));
        let err = String::from_utf8_lossy(&replay.stderr);
        assert!(!replay.status.success(), "{case}: the replay of a damaged recording succeeded");
        let names = err.contains("r1") && err.contains(&format!("batch {bad}:")) && err.contains(&format!("batch {bad} of recording"));
        assert!(names, "{case}: batches before {bad} replay, and the error names the recording and batch {bad}: {err}");
    }
}

#[test]
fn a_learner_killed_while_its_batch_request_waits_does_not_stop_the_server() {
    // The recording holds 8 batches; a replay of 12 parks its 9th request (not recorded yet) for
    // its timeout. The client is killed meanwhile, so the server's answer at the deadline finds
    // nobody: the server must serve on and stop cleanly.
    let exp = damaged(|_| {});
    let server = exp.server();
    let replay =
        Proc::spawn("replay", Command::new(bin("stream-peer")).args(["batch", &exp.ns, "rep", "pipeline", "full", "replay:r1", "12", "4", "16", "4000"]));
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while !exp.run_dir.join("recordings").exists() && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(2));
    let _ = Command::new("kill").args(["-KILL", &replay.pid().to_string()]).status();
    drop(replay);
    // Past the parked request's deadline.
    std::thread::sleep(Duration::from_secs(5));
    server.interrupt();
    let s = server.finish(Duration::from_secs(30));
    assert!(s.status.success(), "the server survives a client that died before its answer: {}", String::from_utf8_lossy(&s.stderr));
}
