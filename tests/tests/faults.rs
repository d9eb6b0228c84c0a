//! The fault matrix as code: the durability contract of docs/ARCHITECTURE.md ("Durability
//! contract (the fault matrix)") as one table, [`CASES`], of rows `(file, offset rule, action,
//! expected outcome)`, and one harness, [`check`], that runs any row through the real binaries:
//! it copies a fixture into a fresh experiment, damages the row's file, and checks what the audit
//! (`buffer-server summary`), `serve`, a replay or a resumed learner does with it. Adding a case
//! is adding a row.
//!
//! A row whose outcome the code does not give yet keeps its expected outcome and carries a
//! `known_defect`: the harness runs it and prints what happened, but does not fail on it (and says
//! so when such a row passes, so the mark can go).
//!
//! Fixtures, made once per test binary: a `toy/corridor` pipeline dataset (2 slots × 100 steps,
//! 4 KiB segments of 16-step chunks: several segments) with an 8-batch recording, the same of
//! `toy/maze` (the "other run" whose files replace ours), and a tiny Active learner run in two
//! legs, each stopped by its `--max-env-steps` (so `checkpoint/` is the second leg's end and
//! `.checkpoint.previous` the first's), with another run of another seed.
//!
//! `FAULT_ROWS=<text>` runs only the rows whose label contains `<text>`.
use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use tests::{bin, last_json, Experiment, Proc};

use Action::*;
use At::*;
use Copies::*;
use Expect::*;
use File::*;
use Seg::*;

/// Small segments (4 KiB) of small chunks (16 steps), so 200 steps span several segments.
const SETS: [&str; 2] = ["buffer.segment_kib=4", "buffer.chunk_steps=16"];
/// A recording entry of 4-row batches: index, rows, length (16 bytes), 16 bytes per row, crc.
const ENTRY: usize = 16 + 16 * 4 + 4;
/// Batches in the fixture's recording.
const BATCHES: usize = 8;

/// Which segment of the dataset.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Seg {
    /// A closed segment in the middle (neither the first, which holds the slots' first records,
    /// nor the newest).
    Closed,
    /// The newest segment (the one appended to; the only one that can have a torn tail).
    Last,
    /// A segment after the newest, as a roll cut short leaves it (only with [`Tear`]).
    New,
}

/// Which copies of a checkpoint file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Copies {
    /// `checkpoint/` only: `.checkpoint.previous` holds.
    One,
    /// `checkpoint/` and `.checkpoint.previous`: nothing to fall back to.
    Both,
}

/// The file a row damages.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum File {
    /// `datasets/pipeline/segment-NNNNNN.tds`.
    Segment(Seg),
    /// Its `segment-NNNNNN.idx`.
    SegmentIndex(Seg),
    /// `datasets/pipeline/meta.json`.
    DatasetMeta,
    /// `recordings/r1.rec`.
    Recording,
    /// `active/checkpoint/weights.safetensors`.
    Weights(Copies),
    /// `active/checkpoint/state.safetensors`.
    State(Copies),
    /// `active/checkpoint/run_state.json`: the learner's counters.
    RunState(Copies),
    /// `active/checkpoint/meta.json`: the checkpoint's settings and checksums.
    CheckpointMeta(Copies),
    /// Both checkpoint folders and `active/summary.json`: a folder whose checkpoint is lost
    /// without a trace but the mark `checkpointed.json`.
    Checkpoints,
}

/// Where in the file (the offset rule).
#[derive(Clone, Copy, Debug)]
enum At {
    /// Byte 3 of the file's 8-byte magic (a segment's header).
    Magic,
    /// The middle byte of the first chunk's body.
    FirstChunk,
    /// The middle byte of the last chunk's body.
    LastChunk,
    /// The middle byte of the first recording entry.
    FirstEntry,
    /// The middle byte of the last recording entry.
    LastEntry,
    /// The first byte of the value of a JSON key (e.g. `"steps":`).
    Value(&'static str),
    /// Byte 0.
    Start,
    /// The middle byte of the file.
    Middle,
    /// The whole file (delete, replace).
    Whole,
}

/// What is done to it.
#[derive(Clone, Copy, Debug)]
enum Action {
    /// One bit of the byte at the offset (written back: the modification time moves).
    Flip,
    /// [`Flip`] with the modification time put back: bit rot under an unchanged file.
    Rot,
    /// The file cut at the offset.
    Truncate,
    /// An append cut short, never acknowledged: after the end, the writer's placeholder header
    /// (zeros) and the first half of a copy of the body of the chunk at the offset rule; for a
    /// [`New`] segment, the file a roll creates holding the bytes of the magic before the offset.
    Tear,
    /// The file deleted.
    Delete,
    /// The same file of another run (the `toy/maze` fixture, the other Active).
    Replace,
}

/// What must happen. `names` are texts the messages must hold (`a|b`: either); `{file}` is the
/// damaged file's name, `{n}` a segment's number, `{chunk}` the offset of the chunk or entry
/// holding the damaged byte, `{next}` the name of the segment after the damaged one.
#[derive(Clone, Copy, Debug)]
enum Expect {
    /// The audit exits non-zero naming it; an actor registering is refused naming it, the server
    /// serves on (another dataset is stored), no byte of the dataset's segments or meta.json
    /// changes, and the audit fails as before.
    ServeRefuses { names: &'static [&'static str] },
    /// The audit exits non-zero naming it; `serve` takes the dataset (appending keeps every
    /// existing byte), and the audit still fails: damage only a read of every byte finds.
    AuditFails { names: &'static [&'static str] },
    /// Only for an unacknowledged tail of the newest segment: the audit is clean, `serve` cuts
    /// exactly the torn bytes (logging the segment and offset) and appends, every acknowledged
    /// byte is kept.
    TornTailCut,
    /// An index file: ignored and written anew (byte for byte the undamaged one) by `serve`,
    /// which takes the dataset; the audit is clean before and after.
    Rebuilt,
    /// A replay of the recording fails at `batch`, naming it; the batches before it replay with
    /// the recorded hashes; the server serves on; the file is kept (a torn tail only is cut).
    ReplayFails { batch: usize, names: &'static [&'static str] },
    /// A learner resumed on the folder warns naming the damaged file and resumes from
    /// `.checkpoint.previous` (its update count); nothing is deleted.
    CheckpointFallsBack,
    /// A learner resumed on the folder exits non-zero naming it; nothing is deleted.
    CheckpointRefused { names: &'static [&'static str] },
}

/// One row of the fault matrix.
#[derive(Clone, Copy, Debug)]
struct Case {
    file: File,
    at: At,
    action: Action,
    expect: Expect,
    /// Where the code does not do what the contract says (what it does instead): the row is run
    /// and reported, not asserted.
    known_defect: Option<&'static str>,
}

const fn row(file: File, at: At, action: Action, expect: Expect) -> Case {
    Case { file, at, action, expect, known_defect: None }
}

impl Case {
    /// Marks a row as a known defect (none is today): kept so that marking one takes a line.
    #[allow(dead_code)]
    const fn defect(self, what: &'static str) -> Case {
        Case { known_defect: Some(what), ..self }
    }

    fn label(&self) -> String {
        format!("{:?} {:?} {:?}", self.file, self.at, self.action)
    }
}

/// Steps meta.json counted that the segments do not hold.
const MISSING: &[&str] = &["meta.json counted", "missing"];
const SEGMENT_AT: &[&str] = &["{file}", "offset {chunk}"];
/// Records of another layout: the audit names the segment file, the server its number.
const FOREIGN: &[&str] = &["{file}|segment {n} offset", "toy/corridor"];

/// THE FAULT MATRIX: one row per (file, offset rule, action), with the outcome the durability
/// contract promises.
const CASES: &[Case] = &[
    // A closed segment: every damage is named by file (and offset) and refused; bit rot under an
    // unchanged length and modification time is the audit's to find (the sealed index is trusted
    // once its spot checks find the steps it names).
    row(Segment(Closed), Magic, Flip, ServeRefuses { names: &["{file}"] }),
    row(Segment(Closed), Magic, Truncate, ServeRefuses { names: &["{file}"] }),
    row(Segment(Closed), FirstChunk, Flip, ServeRefuses { names: SEGMENT_AT }),
    row(Segment(Closed), LastChunk, Truncate, ServeRefuses { names: SEGMENT_AT }),
    row(Segment(Closed), FirstChunk, Rot, AuditFails { names: SEGMENT_AT }),
    row(Segment(Closed), Whole, Delete, ServeRefuses { names: &["{next}"] }),
    row(Segment(Closed), Whole, Replace, ServeRefuses { names: FOREIGN }),
    // The newest segment: only bytes after the acknowledged ones are a torn tail.
    row(Segment(Last), Magic, Flip, ServeRefuses { names: &["{file}"] }),
    // Cut inside its magic, the newest segment looks like a roll cut short: its steps are missed
    // against meta.json's count, as when the file is deleted.
    row(Segment(Last), Magic, Truncate, ServeRefuses { names: MISSING }),
    row(Segment(Last), LastChunk, Flip, ServeRefuses { names: SEGMENT_AT }),
    row(Segment(Last), LastChunk, Truncate, ServeRefuses { names: MISSING }),
    row(Segment(Last), LastChunk, Tear, TornTailCut),
    row(Segment(Last), Whole, Delete, ServeRefuses { names: MISSING }),
    row(Segment(Last), Whole, Replace, ServeRefuses { names: FOREIGN }),
    // A roll cut short: the new segment empty, or holding part of its magic.
    row(Segment(New), Start, Tear, TornTailCut),
    row(Segment(New), Magic, Tear, TornTailCut),
    // Index files are a cache.
    row(SegmentIndex(Closed), Middle, Flip, Rebuilt),
    row(SegmentIndex(Closed), Middle, Truncate, Rebuilt),
    row(SegmentIndex(Closed), Whole, Delete, Rebuilt),
    row(SegmentIndex(Closed), Whole, Replace, Rebuilt),
    row(SegmentIndex(Last), Whole, Delete, Rebuilt),
    // The dataset's meta.json.
    row(DatasetMeta, Start, Flip, ServeRefuses { names: &["meta.json"] }),
    row(DatasetMeta, Value("\"steps\":"), Flip, ServeRefuses { names: MISSING }),
    row(DatasetMeta, Middle, Truncate, ServeRefuses { names: &["meta.json"] }),
    row(DatasetMeta, Whole, Delete, ServeRefuses { names: &["meta.json"] }),
    row(DatasetMeta, Whole, Replace, ServeRefuses { names: &["meta.json", "toy/maze"] }),
    // A recording (8 batches).
    row(Recording, FirstEntry, Flip, ReplayFails { batch: 0, names: &["{file}", "entry 0", "offset {chunk}"] }),
    row(Recording, LastEntry, Flip, ReplayFails { batch: 7, names: &["{file}", "entry 7", "offset {chunk}"] }),
    row(Recording, FirstEntry, Truncate, ReplayFails { batch: 0, names: &["batch 0 of recording", "not recorded"] }),
    row(Recording, LastEntry, Truncate, ReplayFails { batch: 7, names: &["batch 7 of recording", "not recorded"] }),
    row(Recording, Whole, Delete, ReplayFails { batch: 0, names: &["r1", "does not exist"] }),
    row(Recording, Whole, Replace, ReplayFails { batch: 0, names: &["r1.rec", "entry 0", "another run's"] }),
    // A learner's checkpoint: a damaged file gives way to .checkpoint.previous; with both damaged
    // the learner refuses, naming the file.
    row(Weights(One), Middle, Flip, CheckpointFallsBack),
    row(Weights(One), Middle, Truncate, CheckpointFallsBack),
    row(Weights(One), Whole, Delete, CheckpointFallsBack),
    row(Weights(One), Whole, Replace, CheckpointFallsBack),
    row(State(One), Middle, Flip, CheckpointFallsBack),
    row(State(One), Middle, Truncate, CheckpointFallsBack),
    row(State(One), Whole, Delete, CheckpointFallsBack),
    row(State(One), Whole, Replace, CheckpointFallsBack),
    row(RunState(One), Middle, Flip, CheckpointFallsBack),
    row(RunState(One), Middle, Truncate, CheckpointFallsBack),
    row(RunState(One), Whole, Delete, CheckpointFallsBack),
    row(RunState(One), Whole, Replace, CheckpointFallsBack),
    row(CheckpointMeta(One), Value("\"updates\":"), Flip, CheckpointFallsBack),
    row(CheckpointMeta(One), Whole, Delete, CheckpointFallsBack),
    row(Weights(Both), Middle, Flip, CheckpointRefused { names: &["weights.safetensors", "damaged"] }),
    row(State(Both), Whole, Delete, CheckpointRefused { names: &["state.safetensors"] }),
    row(RunState(Both), Whole, Replace, CheckpointRefused { names: &["run_state.json", "damaged"] }),
    // Every checkpoint and the summary gone: the learner does not start over on its old data.
    row(Checkpoints, Whole, Delete, CheckpointRefused { names: &["checkpointed.json", "update", "aside"] }),
];

// ---------------------------------------------------------------------------------------------
// Fixtures

/// The dataset fixture: `<dir>/datasets/pipeline`, `<dir>/recordings/r1.{rec,json}`, and the
/// hashes of the recording's batches.
struct Data {
    dir: PathBuf,
    hashes: Vec<String>,
}

/// The corridor dataset and recording (ours) and the maze one (another run's).
fn data() -> &'static (Data, Data) {
    static DATA: OnceLock<(Data, Data)> = OnceLock::new();
    DATA.get_or_init(|| {
        let ours = pipeline_run("faultcorridor", &[], "faults-corridor");
        let other = pipeline_run("faultmaze", &["actor.env=\"toy/maze\"", "experiment.seed=7"], "faults-maze");
        let n = segments(&ours.dir).len();
        assert!(n >= 4, "the fixture spans several segments: {:?}", segments(&ours.dir));
        (ours, other)
    })
}

/// A pipeline dataset of 2 × 100 steps and an 8-batch recording of it, kept under cargo's
/// folder for test files as `keep` (a static is never dropped, so nothing would remove it from
/// the temp folder; the next build's run replaces it).
fn pipeline_run(test: &str, sets: &[&str], keep: &str) -> Data {
    let mut all: Vec<&str> = SETS.to_vec();
    all.extend_from_slice(sets);
    let exp = Experiment::new(test).with_sets(&all);
    let server = exp.server();
    let a = last_json("actor", &exp.pipeline_actor(&[]).finish(Duration::from_secs(120)));
    assert_eq!(a["acknowledged"], serde_json::json!([100, 100]), "{a}");
    let rec = Command::new(bin("stream-peer")).args(["batch", &exp.ns, "rec", "pipeline", "full", "record:r1", "8", "4", "16"]).output().unwrap();
    let rec = last_json("record", &rec);
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(keep);
    let _ = fs::remove_dir_all(&dir);
    for sub in ["datasets", "recordings"] {
        copy_dir(&exp.run_dir.join(sub), &dir.join(sub));
    }
    let hashes: Vec<String> = rec["hashes"].as_array().expect("hashes").iter().map(|h| h.as_str().unwrap().to_owned()).collect();
    assert_eq!(hashes.len(), BATCHES, "{rec}");
    assert_eq!(fs::metadata(dir.join("recordings/r1.rec")).unwrap().len() as usize, 8 + BATCHES * ENTRY, "the recording holds 8 entries");
    Data { dir, hashes }
}

/// Every process of a learner experiment: training starts after 64 stored env steps (16 per
/// slot of the actor's 4: one window), written in chunks of 16, on batches of 4 × 16: the
/// fixture run is short.
const LEARNER_SETS: [&str; 3] = ["buffer.min_steps=64", "buffer.chunk_steps=16", "buffer.batch_size=4"];
/// The learner's own: evaluations rare and small, and no checkpoint but the one every stop
/// writes (so two legs of a run leave two checkpoints of different update counts).
const LEARN: &[&str] = &[
    "--set",
    "learner.eval_every_env_steps=400",
    "--set",
    "learner.eval_episodes=2",
    "--set",
    "learner.eval_slots=2",
    "--set",
    "learner.log_every_updates=5",
    "--set",
    "learner.checkpoint_every_updates=100000",
];
/// The fixture run's two legs (env steps): `.checkpoint.previous` is the first's end,
/// `checkpoint/` the second's; a resumed learner gets the second's budget.
const LEGS: [&str; 2] = ["80", "96"];
/// The other run's.
const OTHER_LEGS: [&str; 1] = ["72"];

/// The learner fixture: `<dir>/{datasets,recordings,active}` of a finished Active run, and the
/// update count of its `.checkpoint.previous`.
struct Learned {
    dir: PathBuf,
    previous_updates: Option<u64>,
}

/// Ours and another run's (another seed, a smaller budget), made side by side.
fn learned() -> &'static (Learned, Learned) {
    static LEARNED: OnceLock<(Learned, Learned)> = OnceLock::new();
    LEARNED.get_or_init(|| {
        let other = std::thread::spawn(|| active_run("faultother", &["experiment.seed=7"], &OTHER_LEGS, "faults-other-active"));
        let ours = active_run("faultactive", &[], &LEGS, "faults-active");
        assert!(ours.previous_updates.is_some(), "the fixture run has a .checkpoint.previous");
        (ours, other.join().expect("the other Active run"))
    })
}

fn actor_serve(exp: &Experiment) -> Proc {
    Proc::spawn("actor serve a0", Command::new(bin("actor")).args(["serve", "--id", "a0", "--dataset", "active"]).args(exp.args(&["--set", "actor.slots=4"])))
}

fn learner(exp: &Experiment, max_env_steps: &str) -> Command {
    let mut c = Command::new(bin("learner"));
    c.args(["run", "--regime", "active", "--id", "active", "--max-env-steps", max_env_steps]).args(exp.args(tests::FAST_LEARNER)).args(LEARN);
    c
}

/// A tiny Active run, stopped by its budget after each leg (`max_env_steps`): after two legs,
/// `checkpoint/` and `.checkpoint.previous` exist.
fn active_run(test: &str, sets: &[&str], legs: &[&str], keep: &str) -> Learned {
    let mut all: Vec<&str> = LEARNER_SETS.to_vec();
    all.extend_from_slice(sets);
    let exp = Experiment::new(test).with_sets(&all);
    let server = exp.server();
    let actor = actor_serve(&exp);
    for max_env_steps in legs {
        let out = Proc::spawn("learner active", &mut learner(&exp, max_env_steps)).finish(Duration::from_secs(600));
        assert!(out.status.success(), "the fixture's Active run failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    actor.interrupt();
    let _ = actor.finish(Duration::from_secs(30));
    server.interrupt();
    assert!(server.finish(Duration::from_secs(30)).status.success());
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(keep);
    let _ = fs::remove_dir_all(&dir);
    for sub in ["datasets", "recordings", "active"] {
        copy_dir(&exp.run_dir.join(sub), &dir.join(sub));
    }
    let updates = |d: &str| {
        let meta = dir.join("active").join(d).join("meta.json");
        meta.exists().then(|| json(&meta)["updates"].as_u64().unwrap())
    };
    let (now, previous_updates) = (updates("checkpoint").expect("a checkpoint"), updates(".checkpoint.previous"));
    assert!(previous_updates.is_none_or(|p| p < now), "two checkpoints: previous at {previous_updates:?} updates, the last at {now}");
    Learned { dir, previous_updates }
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

/// Copies a folder (hidden entries too), keeping every file's modification time, so a sealed
/// index file still describes its copied segment.
fn copy_dir(from: &Path, to: &Path) {
    if !from.exists() {
        return;
    }
    fs::create_dir_all(to).unwrap();
    for e in fs::read_dir(from).unwrap().flatten() {
        let (src, dst) = (e.path(), to.join(e.file_name()));
        if src.is_dir() {
            copy_dir(&src, &dst);
        } else {
            fs::copy(&src, &dst).unwrap();
            let mtime = fs::metadata(&src).unwrap().modified().unwrap();
            fs::File::options().write(true).open(&dst).unwrap().set_modified(mtime).unwrap();
        }
    }
}

fn segments(run_dir: &Path) -> Vec<PathBuf> {
    let mut s: Vec<_> =
        fs::read_dir(run_dir.join("datasets/pipeline")).unwrap().flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "tds")).collect();
    s.sort();
    s
}

fn name(path: &Path) -> String {
    path.file_name().unwrap().to_string_lossy().into_owned()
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

// ---------------------------------------------------------------------------------------------
// The harness

/// What was damaged.
struct Damage {
    /// The files (the first is the row's; a second is `.checkpoint.previous`'s).
    paths: Vec<PathBuf>,
    /// The first file's bytes before and after.
    before: Vec<u8>,
    after: Option<Vec<u8>>,
    /// Offset of the chunk or entry holding the damaged byte.
    chunk: usize,
    /// The name of the segment after a damaged one.
    next: String,
    /// The damaged segment's number.
    number: usize,
}

impl Damage {
    fn names(&self, names: &[&str]) -> Vec<String> {
        let file = name(&self.paths[0]);
        names
            .iter()
            .map(|n| {
                n.replace("{file}", &file).replace("{chunk}", &self.chunk.to_string()).replace("{next}", &self.next).replace("{n}", &self.number.to_string())
            })
            .collect()
    }
}

/// Runs one row: copies its fixture into a fresh experiment, damages the file, checks the
/// outcome. `Err` says what happened instead.
fn check(case: &Case) -> Result<(), String> {
    let of_learner = matches!(case.file, Weights(_) | State(_) | RunState(_) | CheckpointMeta(_) | Checkpoints);
    let (exp, fixture, other, subs): (_, &Path, &Path, &[&str]) = if of_learner {
        (Experiment::new("faultckpt").with_sets(&LEARNER_SETS), &learned().0.dir, &learned().1.dir, &["datasets", "recordings", "active"])
    } else {
        (Experiment::new("fault").with_sets(&SETS), &data().0.dir, &data().1.dir, &["datasets", "recordings"])
    };
    for sub in subs {
        copy_dir(&fixture.join(sub), &exp.run_dir.join(sub));
    }
    let damage = damage(case, &exp.run_dir, other)?;
    match case.expect {
        ServeRefuses { names } => serve_refuses(&exp, &damage.names(names)),
        AuditFails { names } => audit_only(&exp, &damage.names(names)),
        TornTailCut => torn_tail_cut(&exp, &damage),
        Rebuilt => rebuilt(&exp, &damage, (case.file == SegmentIndex(Closed)).then_some(fixture)),
        ReplayFails { batch, names } => replay_fails(&exp, &damage, batch, &damage.names(names)),
        CheckpointFallsBack => falls_back(&exp, &damage),
        CheckpointRefused { names } => refused(&exp, &damage, &damage.names(names)),
    }
}

/// The row's files under `run` (`other`: the other run's fixture).
fn damage(case: &Case, run: &Path, other: &Path) -> Result<Damage, String> {
    let ckpt = |file: &str, copies: Copies| {
        let mut p = vec![run.join("active/checkpoint").join(file)];
        if copies == Both {
            p.push(run.join("active/.checkpoint.previous").join(file));
        }
        p
    };
    let (mut next, mut number) = (String::new(), 0);
    let paths = match case.file {
        Segment(s) | SegmentIndex(s) => {
            let segs = segments(run);
            let i = match s {
                Closed => segs.len() / 2,
                Last => segs.len() - 1,
                New => segs.len(),
            };
            number = i;
            let seg = run.join(format!("datasets/pipeline/segment-{i:06}.tds"));
            next = segs.get(i + 1).map(|p| name(p)).unwrap_or_default();
            vec![if matches!(case.file, SegmentIndex(_)) { seg.with_extension("idx") } else { seg }]
        }
        DatasetMeta => vec![run.join("datasets/pipeline/meta.json")],
        Recording => vec![run.join("recordings/r1.rec")],
        Weights(c) => ckpt("weights.safetensors", c),
        State(c) => ckpt("state.safetensors", c),
        RunState(c) => ckpt("run_state.json", c),
        CheckpointMeta(c) => ckpt("meta.json", c),
        Checkpoints => ["checkpoint", ".checkpoint.previous", "summary.json"].iter().map(|f| run.join("active").join(f)).collect(),
    };
    if case.file == Segment(New) {
        // The bytes of the magic (any segment's) a cut-short roll wrote.
        let (at, _) = offset(case.at, &[])?;
        fs::write(&paths[0], &fs::read(run.join("datasets/pipeline/segment-000000.tds")).unwrap()[..at]).unwrap();
        return Ok(Damage { before: Vec::new(), after: fs::read(&paths[0]).ok(), paths, chunk: 0, next, number });
    }
    if let (Delete, true) = (case.action, paths[0].is_dir()) {
        for path in &paths {
            match path.is_dir() {
                true => fs::remove_dir_all(path),
                false => fs::remove_file(path),
            }
            .map_err(|e| format!("{}: {e}", path.display()))?;
        }
        return Ok(Damage { paths, before: Vec::new(), after: None, chunk: 0, next, number });
    }
    let before = fs::read(&paths[0]).map_err(|e| format!("{}: {e}", paths[0].display()))?;
    let mut chunk = 0;
    for path in &paths {
        let mut bytes = fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let (at, unit) = offset(case.at, &bytes)?;
        chunk = unit;
        match case.action {
            Flip | Rot => {
                let mtime = fs::metadata(path).unwrap().modified().unwrap();
                bytes[at] ^= 0x01;
                fs::write(path, &bytes).unwrap();
                if matches!(case.action, Rot) {
                    fs::File::options().write(true).open(path).unwrap().set_modified(mtime).unwrap();
                }
            }
            Truncate => {
                bytes.truncate(at);
                fs::write(path, &bytes).unwrap();
            }
            Tear => {
                let (c, len) = *chunks(&bytes).iter().find(|(c, _)| *c == unit).ok_or("Tear needs a chunk")?;
                let body = bytes[c + 16..c + len].to_vec();
                bytes.extend_from_slice(&[0u8; 16]);
                bytes.extend_from_slice(&body[..body.len() / 2]);
                fs::write(path, &bytes).unwrap();
            }
            Delete => fs::remove_file(path).unwrap(),
            Replace => {
                let theirs = other.join(path.strip_prefix(run).unwrap());
                let theirs = if theirs.exists() { theirs } else { other.join(paths[0].strip_prefix(run).unwrap()) };
                let bytes = fs::read(&theirs).map_err(|e| format!("the other run's {}: {e}", theirs.display()))?;
                if bytes == fs::read(path).unwrap() {
                    return Err(format!("{} is the same in the other run: the row tests nothing", theirs.display()));
                }
                fs::write(path, bytes).unwrap();
            }
        }
    }
    let after = fs::read(&paths[0]).ok();
    Ok(Damage { paths, before, after, chunk, next, number })
}

/// (the byte the rule names, the offset of the chunk or entry holding it).
fn offset(at: At, bytes: &[u8]) -> Result<(usize, usize), String> {
    let body_middle = |(c, len): (usize, usize)| (c + 16 + (len - 16) / 2, c);
    let entries = bytes.len().saturating_sub(8) / ENTRY;
    let entry = |i: usize| (8 + i * ENTRY + ENTRY / 2, 8 + i * ENTRY);
    Ok(match at {
        Magic => (3, 0),
        FirstChunk => body_middle(*chunks(bytes).first().ok_or("no chunk")?),
        LastChunk => body_middle(*chunks(bytes).last().ok_or("no chunk")?),
        FirstEntry => entry(0),
        LastEntry => entry(entries.checked_sub(1).ok_or("no entry")?),
        Value(key) => {
            let text = String::from_utf8_lossy(bytes);
            let at = text.find(key).ok_or_else(|| format!("no {key} in the file"))? + key.len();
            let at = at + bytes[at..].iter().take_while(|b| b.is_ascii_whitespace()).count();
            (at, 0)
        }
        Start | Whole => (0, 0),
        Middle => (bytes.len() / 2, 0),
    })
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

/// `Err` unless `out` holds every name (and no panic).
fn names_in(what: &str, out: &str, names: &[String]) -> Result<(), String> {
    if out.contains("panicked") {
        return Err(format!("{what} panicked: {out}"));
    }
    match names.iter().find(|n| !n.split('|').any(|alt| out.contains(alt))) {
        Some(n) => Err(format!("{what} does not name {n:?}: {out}")),
        None => Ok(()),
    }
}

fn summary(exp: &Experiment) -> Output {
    Command::new(bin("buffer-server")).args(["summary", "--dataset", "pipeline", "--run-dir"]).arg(&exp.run_dir).output().unwrap()
}

fn summary_json(out: &Output) -> serde_json::Value {
    String::from_utf8_lossy(&out.stdout).lines().rev().find_map(|l| serde_json::from_str(l).ok()).unwrap_or(serde_json::Value::Null)
}

fn audit_fails(exp: &Experiment, names: &[String], when: &str) -> Result<(), String> {
    let out = summary(exp);
    if out.status.success() {
        return Err(format!("the audit {when} came out clean: {}", text(&out)));
    }
    if out.status.code().is_none() {
        return Err(format!("the audit {when} was killed by a signal: {}", text(&out)));
    }
    names_in(&format!("the audit {when}"), &text(&out), names)
}

fn audit_clean(exp: &Experiment, when: &str) -> Result<serde_json::Value, String> {
    let out = summary(exp);
    if !out.status.success() {
        return Err(format!("the audit {when} failed: {}", text(&out)));
    }
    Ok(summary_json(&out))
}

/// The dataset's segments and meta.json, by name.
fn dataset_files(exp: &Experiment) -> Vec<(String, Vec<u8>)> {
    let mut f: Vec<_> = fs::read_dir(exp.run_dir.join("datasets/pipeline"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "tds") || name(p) == "meta.json")
        .map(|p| (name(&p), fs::read(&p).unwrap()))
        .collect();
    f.sort();
    f
}

/// Every file of `before` is still there, starting with its old bytes (`exact`: only them).
fn kept(before: &[(String, Vec<u8>)], exp: &Experiment, exact: bool) -> Result<(), String> {
    let after: std::collections::HashMap<_, _> = dataset_files(exp).into_iter().collect();
    for (file, bytes) in before {
        if file == "meta.json" && !exact {
            continue;
        }
        let now = after.get(file).ok_or_else(|| format!("{file} was deleted"))?;
        let same = if exact { now == bytes } else { now.len() >= bytes.len() && now[..bytes.len()] == bytes[..] };
        if !same {
            return Err(format!("{file} changed ({} bytes before, {} after)", bytes.len(), now.len()));
        }
    }
    Ok(())
}

/// What serving the dataset to a pipeline actor gave.
struct Served {
    /// The actor's JSON summary, or its failure.
    actor: Result<serde_json::Value, String>,
    /// A pipeline actor of another dataset after it, if asked for.
    probe: Option<Output>,
    /// The server's output.
    log: String,
}

/// Serves the dataset to a pipeline actor (then, with `probe`, another dataset); `Err` if the
/// server did not exit cleanly when told to.
fn serve_once(exp: &Experiment, probe: bool) -> Result<Served, String> {
    let server = exp.server();
    let actor = exp.pipeline_actor(&[]).finish(Duration::from_secs(120));
    let actor = if actor.status.success() { Ok(last_json("actor", &actor)) } else { Err(text(&actor)) };
    let probe = probe.then(|| exp.pipeline_actor(&["--dataset", "probe", "--set", "pipeline.steps_per_slot=10"]).finish(Duration::from_secs(120)));
    server.interrupt();
    let s = server.finish(Duration::from_secs(30));
    let log = text(&s);
    if !s.status.success() {
        return Err(format!("the server did not survive: {log}"));
    }
    Ok(Served { actor, probe, log })
}

fn serve_refuses(exp: &Experiment, names: &[String]) -> Result<(), String> {
    audit_fails(exp, names, "")?;
    let before = dataset_files(exp);
    let Served { actor, probe, .. } = serve_once(exp, true)?;
    match actor {
        Ok(a) => return Err(format!("the server took the damaged dataset: {a}")),
        Err(e) => names_in("the refusal", &e, names)?,
    }
    let probe = probe.expect("probed");
    if !probe.status.success() || last_json("probe", &probe)["acknowledged"] != serde_json::json!([10, 10]) {
        return Err(format!("after refusing, the server does not store another dataset: {}", text(&probe)));
    }
    kept(&before, exp, true)?;
    audit_fails(exp, names, "after serving")
}

fn audit_only(exp: &Experiment, names: &[String]) -> Result<(), String> {
    audit_fails(exp, names, "")?;
    let before = dataset_files(exp);
    let actor = serve_once(exp, false)?.actor;
    let a = actor.map_err(|e| format!("the server refused the dataset: {e}"))?;
    if a["acknowledged"] != serde_json::json!([200, 200]) {
        return Err(format!("appending went wrong: {a}"));
    }
    kept(&before, exp, false)?;
    audit_fails(exp, names, "after appending")
}

fn torn_tail_cut(exp: &Experiment, d: &Damage) -> Result<(), String> {
    let torn = d.after.as_ref().map_or(0, |a| a.len()) - d.before.len();
    let s = audit_clean(exp, "of a torn tail")?;
    if s["torn_tail_bytes"].as_u64() != Some(torn as u64) {
        return Err(format!("the audit counts {} torn bytes, not {torn}: {s}", s["torn_tail_bytes"]));
    }
    let Served { actor, log, .. } = serve_once(exp, false)?;
    let a = actor.map_err(|e| format!("the server refused a dataset with a torn tail: {e}"))?;
    if a["acknowledged"] != serde_json::json!([200, 200]) {
        return Err(format!("appending went wrong: {a}"));
    }
    let file = name(&d.paths[0]);
    if torn > 0 {
        let line = log.lines().find(|l| l.contains("truncating a torn tail")).ok_or_else(|| format!("the cut is not logged: {log}"))?;
        if !(line.contains(&file) && line.contains(&format!("offset={}", d.before.len())) && line.contains(&format!("bytes={torn}"))) {
            return Err(format!("the log line does not name {file}, offset {} and {torn} bytes: {line}", d.before.len()));
        }
    }
    let now = fs::read(&d.paths[0]).unwrap();
    if now.len() < d.before.len() || now[..d.before.len()] != d.before[..] {
        return Err(format!("acknowledged bytes of {file} were cut ({} before the tear, {} now)", d.before.len(), now.len()));
    }
    audit_clean(exp, "after appending").map(|_| ())
}

/// `fixture`: compare the rewritten file with the undamaged one there (a closed segment's).
fn rebuilt(exp: &Experiment, d: &Damage, fixture: Option<&Path>) -> Result<(), String> {
    audit_clean(exp, "with a damaged index file")?;
    let before = dataset_files(exp);
    let Served { actor, log, .. } = serve_once(exp, false)?;
    let a = actor.map_err(|e| format!("the server refused the dataset: {e}"))?;
    if a["acknowledged"] != serde_json::json!([200, 200]) {
        return Err(format!("appending went wrong: {a}"));
    }
    // The other closed segments' index files were read (the copies kept them valid): only the
    // damaged one's segment and the newest (always) were scanned.
    let scanned = format!("segments_scanned={}", 1 + fixture.is_some() as usize);
    let opened = log.lines().find(|l| l.contains("opened dataset") && l.contains("pipeline")).unwrap_or_default();
    if !opened.contains(&scanned) {
        return Err(format!("not only the damaged index file was passed over ({scanned} expected): {opened}"));
    }
    let idx = &d.paths[0];
    let now = fs::read(idx).map_err(|e| format!("{} was not written anew: {e}", name(idx)))?;
    if d.after.as_ref() == Some(&now) {
        return Err(format!("{} was kept as damaged", name(idx)));
    }
    if let Some(fixture) = fixture {
        let original = fs::read(fixture.join("datasets/pipeline").join(name(idx))).unwrap();
        if now != original {
            return Err(format!("{} was written anew, but not as the undamaged one ({} bytes, {} before)", name(idx), now.len(), original.len()));
        }
    }
    kept(&before, exp, false)?;
    audit_clean(exp, "after appending").map(|_| ())
}

fn replay(exp: &Experiment, learner: &str, count: usize) -> Output {
    let args = ["batch", &exp.ns, learner, "pipeline", "full", "replay:r1", &count.to_string(), "4", "16", "3000"];
    Proc::spawn("replay", Command::new(bin("stream-peer")).args(args)).finish(Duration::from_secs(60))
}

fn replay_fails(exp: &Experiment, d: &Damage, batch: usize, names: &[String]) -> Result<(), String> {
    let server = exp.server();
    let all = replay(exp, "rep", BATCHES);
    let first = (batch > 0).then(|| replay(exp, "rep2", batch));
    server.interrupt();
    let s = server.finish(Duration::from_secs(30));
    if !s.status.success() {
        return Err(format!("the server did not survive: {}", text(&s)));
    }
    if all.status.success() {
        let hashes = last_json("replay", &all)["hashes"].clone();
        let same = hashes == serde_json::json!(data().0.hashes);
        return Err(format!("the replay succeeded ({}): {hashes}", if same { "the recorded batches" } else { "batches other than the recorded ones" }));
    }
    let err = text(&all);
    names_in("the replay's error", &err, names)?;
    if !err.contains(&format!("batch {batch}:")) {
        return Err(format!("the replay did not fail at batch {batch}: {err}"));
    }
    if let Some(first) = first {
        let ok = first.status.success() && last_json("replay", &first)["hashes"] == serde_json::json!(data().0.hashes[..batch]);
        if !ok {
            return Err(format!("batches 0..{batch} do not replay as recorded: {}", text(&first)));
        }
    }
    // The file is kept; a torn tail (less than an entry at the end) only is cut.
    let now = fs::read(&d.paths[0]).ok();
    let want = d.after.as_ref().map(|a| a[..8.min(a.len()) + a.len().saturating_sub(8) / ENTRY * ENTRY].to_vec());
    if now != want {
        return Err(format!("the recording changed: {:?} bytes after the damage, {:?} now", d.after.as_ref().map(Vec::len), now.as_ref().map(Vec::len)));
    }
    Ok(())
}

/// A child whose output goes to files, killed when dropped.
struct Logged {
    child: Child,
    log: PathBuf,
}

impl Drop for Logged {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Resumes the Active on the damaged folder (beside a server and its actor) until it has loaded
/// its checkpoint or exited: (its exit status if it exited, its log).
fn resume(exp: &Experiment) -> Result<(Option<std::process::ExitStatus>, String), String> {
    let _server = exp.server();
    let _actor = actor_serve(exp);
    let log = exp.run_dir.join("learner.log");
    let child = learner(exp, LEGS[1]).stdout(Stdio::null()).stderr(fs::File::create(&log).unwrap()).spawn().map_err(|e| e.to_string())?;
    let mut l = Logged { child, log };
    let deadline = Instant::now() + Duration::from_secs(240);
    loop {
        let text = fs::read_to_string(&l.log).unwrap_or_default();
        if text.contains("resumed from the checkpoint") {
            return Ok((None, text));
        }
        if let Some(status) = l.child.try_wait().unwrap() {
            return Ok((Some(status), fs::read_to_string(&l.log).unwrap_or_default()));
        }
        if Instant::now() > deadline {
            return Err(format!("the learner neither resumed nor exited within 240 s: {text}"));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Every file of both checkpoints but the row's deleted ones is still there.
fn nothing_deleted(exp: &Experiment, d: &Damage) -> Result<(), String> {
    for dir in ["checkpoint", ".checkpoint.previous"] {
        for f in ["meta.json", "weights.safetensors", "state.safetensors", "run_state.json"] {
            let p = exp.run_dir.join("active").join(dir).join(f);
            if !p.exists() && !d.paths.iter().any(|gone| p.starts_with(gone)) {
                return Err(format!("{} was deleted", p.display()));
            }
        }
    }
    Ok(())
}

fn falls_back(exp: &Experiment, d: &Damage) -> Result<(), String> {
    let (exited, log) = resume(exp)?;
    let file = name(&d.paths[0]);
    let warn = log.lines().find(|l| l.contains("using the previous checkpoint")).ok_or_else(|| format!("no fallback (exit {exited:?}): {log}"))?;
    if !warn.contains(&file) {
        return Err(format!("the fallback warning does not name {file}: {warn}"));
    }
    let prev = learned().0.previous_updates.expect("a previous checkpoint");
    let line = log.lines().find(|l| l.contains("resumed from the checkpoint")).ok_or_else(|| format!("it did not resume (exit {exited:?}): {log}"))?;
    if !line.contains(&format!("updates={prev} ")) {
        return Err(format!("it did not resume from .checkpoint.previous (updates={prev}): {line}"));
    }
    nothing_deleted(exp, d)
}

fn refused(exp: &Experiment, d: &Damage, names: &[String]) -> Result<(), String> {
    let (exited, log) = resume(exp)?;
    match exited {
        None => return Err(format!("the learner resumed from a damaged checkpoint: {log}")),
        Some(s) if s.success() => return Err(format!("the learner exited 0: {log}")),
        Some(_) => {}
    }
    names_in("the learner's error", &log, names)?;
    nothing_deleted(exp, d)
}

/// Runs the rows `pick` chooses (and `FAULT_ROWS` lets through), printing each, and fails naming
/// every row that did not hold; known defects are reported, not failed.
fn run_rows(group: &str, fixture: impl FnOnce(), pick: impl Fn(&Case) -> bool) {
    let only = std::env::var("FAULT_ROWS").unwrap_or_default();
    let started = Instant::now();
    if CASES.iter().any(|c| pick(c) && c.label().contains(only.as_str())) {
        // Made outside the rows: a fixture that cannot be made fails the test once.
        fixture();
        println!("{group}: fixture ready in {:.0} s", started.elapsed().as_secs_f64());
    }
    let (mut failed, mut defects) = (Vec::new(), Vec::new());
    for case in CASES.iter().filter(|c| pick(c) && c.label().contains(only.as_str())) {
        let t = Instant::now();
        let result = std::panic::catch_unwind(|| check(case)).unwrap_or_else(|p| {
            Err(p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_else(|| "panicked".into()))
        });
        let took = t.elapsed().as_secs_f64();
        let label = case.label();
        match (result, case.known_defect) {
            (Ok(()), None) => println!("ok      {label} → {:?} ({took:.1} s)", case.expect),
            (Err(e), None) => {
                println!("FAILED  {label} → {:?} ({took:.1} s): {e}", case.expect);
                failed.push(format!("{label} → {:?}: {e}", case.expect));
            }
            (Err(e), Some(why)) => {
                println!("DEFECT  {label} → {:?} ({took:.1} s): known defect: {why}; what happened: {e}", case.expect);
                defects.push(label);
            }
            (Ok(()), Some(why)) => println!("FIXED?  {label} → {:?} ({took:.1} s): marked as a known defect ({why}) but holds now: drop the mark", case.expect),
        }
    }
    println!("{group}: {} rows failed, {} known defects, {:.0} s", failed.len(), defects.len(), started.elapsed().as_secs_f64());
    assert!(failed.is_empty(), "{group}: {} rows of the fault matrix do not hold:\n{}", failed.len(), failed.join("\n"));
}

#[test]
fn every_dataset_row_of_the_fault_matrix_holds() {
    run_rows(
        "dataset rows",
        || {
            data();
        },
        |c| matches!(c.file, Segment(_) | SegmentIndex(_) | DatasetMeta),
    );
}

#[test]
fn every_recording_row_of_the_fault_matrix_holds() {
    run_rows(
        "recording rows",
        || {
            data();
        },
        |c| matches!(c.file, Recording),
    );
}

#[test]
fn every_checkpoint_row_of_the_fault_matrix_holds() {
    run_rows(
        "checkpoint rows",
        || {
            learned();
        },
        |c| matches!(c.file, Weights(_) | State(_) | RunState(_) | CheckpointMeta(_) | Checkpoints),
    );
}

#[test]
fn the_matrix_covers_every_file_and_action() {
    let has = |f: &dyn Fn(&Case) -> bool| CASES.iter().any(f);
    for file in [Segment(Closed), Segment(Last), SegmentIndex(Closed), DatasetMeta, Recording, Weights(One), State(One), RunState(One)] {
        for action in ["Flip", "Truncate", "Delete", "Replace"] {
            assert!(has(&|c| c.file == file && format!("{:?}", c.action) == action), "no row for {file:?} {action}");
        }
    }
    for (file, at) in [
        (Segment(Closed), "Magic"),
        (Segment(Last), "Magic"),
        (Segment(Closed), "Chunk"),
        (Segment(Last), "Chunk"),
        (Recording, "FirstEntry"),
        (Recording, "LastEntry"),
    ] {
        assert!(has(&|c| c.file == file && format!("{:?}", c.at).contains(at)), "no row for {file:?} at {at}");
    }
    let torn = |c: &Case| matches!(c.file, Segment(Last) | Segment(New)) && matches!(c.action, Tear);
    assert!(CASES.iter().all(|c| !matches!(c.expect, TornTailCut) || torn(c)), "a torn tail is only the newest segment's");
    assert!(CASES.iter().all(|c| c.file != Segment(New) || torn(c)), "a new segment is only torn");
}
