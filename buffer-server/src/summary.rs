//! A dataset's summary, computed from what is on disk (not from what the server remembers), so it
//! doubles as an audit: per-slot sequence numbers must run 0, 1, 2, … without gaps or repeats.
use std::collections::HashMap;
use std::path::Path;

use proto::wire::{ActionKind, ObsKind, PayloadKind, StepMeta, StepView};
use serde::Serialize;

use crate::store::{self, DatasetMeta, MetaFile, StoreError, StoredRecord};

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DatasetSummary {
    pub dataset: String,
    pub env: String,
    /// Render preset of image observations (empty for vectors or unknown).
    pub render: String,
    pub sources: Vec<String>,
    pub steps: u64,
    /// Episodes that ended (`is_last`) in the data.
    pub episodes: u64,
    /// Mean return of the episodes stored from `is_first` to `is_last`.
    pub return_mean: f64,
    pub terminal_steps: u64,
    pub segments: usize,
    pub chunks: u64,
    pub bytes_on_disk: u64,
    /// Steps whose per-slot sequence number skipped ahead (missing steps), summed.
    pub gaps: u64,
    /// Steps whose per-slot sequence number repeated or went back.
    pub duplicates: u64,
    /// Records that were not valid steps.
    pub invalid: u64,
    pub torn_tail_bytes: u64,
    /// Damaged stretches inside segments (valid chunks after them): corruption, by file.
    pub damaged: Vec<SegmentDamage>,
    /// Steps `meta.json` counted (saved from time to time while serving: never more than the
    /// segments held then).
    pub meta_steps: u64,
    /// `meta_steps − steps` when positive: steps the segments lost (deleted, emptied, damaged).
    pub missing_steps: u64,
    /// Valid steps whose layout is not the one `meta.json` names (observation kind and bytes,
    /// action kind and values): a `meta.json` of another dataset.
    pub foreign_steps: u64,
    /// The first of them: where it lies and what it holds.
    pub foreign_first: Option<String>,
}

/// One damaged stretch of one segment file.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SegmentDamage {
    pub segment: String,
    pub offset: u64,
    pub bytes: u64,
}

impl DatasetSummary {
    /// Whether anything was lost, damaged or stored twice (a torn tail is not: it was never
    /// acknowledged). The server stores each step once and in order, so a gap or a duplicate in
    /// the segments is a loss or a tampered file, never a clean dataset.
    pub fn damaged(&self) -> bool {
        !self.damaged.is_empty() || self.missing_steps > 0 || self.gaps > 0 || self.duplicates > 0 || self.foreign_steps > 0
    }
}

/// Scans the dataset folder `dir`.
pub fn summarize(dir: &Path) -> Result<DatasetSummary, StoreError> {
    let meta = load_meta(dir)?;
    let mut s = empty_summary(&meta);
    let mut audit = Audit::new(&meta);
    let segments = store::segments(dir)?;
    // A break in the segments' numbering (one missing, or a stray far from the others) is damage
    // of the segment after it, as the server's open path counts it.
    for gap in store::segment_files(dir)?.gaps() {
        s.damaged.push(SegmentDamage { segment: file_name(&gap.path), offset: 0, bytes: 0 });
    }
    for (i, seg) in segments.iter().enumerate() {
        scan_into(&mut s, &mut audit, &meta, seg, i + 1 < segments.len())?;
    }
    finish(&mut s, &audit, &meta);
    Ok(s)
}

/// The dataset's `meta.json`; a folder without one is not a dataset.
fn load_meta(dir: &Path) -> Result<DatasetMeta, StoreError> {
    DatasetMeta::load(dir)?.ok_or_else(|| StoreError::Meta {
        path: dir.join("meta.json"),
        detail: "missing: this folder is not a tandem dataset (run the buffer-server to create one)".into(),
    })
}

/// The summary of `meta` before any segment is read: its names, and nothing counted yet.
fn empty_summary(meta: &DatasetMeta) -> DatasetSummary {
    DatasetSummary {
        dataset: meta.name.clone(),
        env: meta.env.clone(),
        render: meta.render.clone(),
        sources: meta.sources.clone(),
        steps: 0,
        episodes: 0,
        return_mean: 0.0,
        terminal_steps: 0,
        segments: 0,
        chunks: 0,
        bytes_on_disk: 0,
        gaps: 0,
        duplicates: 0,
        invalid: 0,
        torn_tail_bytes: 0,
        damaged: Vec::new(),
        meta_steps: meta.steps,
        missing_steps: 0,
        foreign_steps: 0,
        foreign_first: None,
    }
}

/// The file name of `path`, for the report.
fn file_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// What the audit carries from record to record.
struct Audit {
    /// The step layout `meta.json` names: observation kind and bytes, action kind and values.
    want: (ObsKind, u32, ActionKind, u32),
    /// Each slot's next sequence number (one past the highest seen).
    next_seq: HashMap<(u16, u32), u64>,
    /// Each slot's return so far in its running episode (NaN when its start was not seen).
    episode_return: HashMap<(u16, u32), f64>,
    /// The returns of the episodes stored from `is_first` to `is_last`.
    returns: Vec<f64>,
}

impl Audit {
    fn new(meta: &DatasetMeta) -> Self {
        let want = (meta.obs.kind(), meta.obs.bytes(), meta.action.kind(), meta.action.values());
        Self { want, next_seq: HashMap::new(), episode_return: HashMap::new(), returns: Vec::new() }
    }
}

/// Scans one segment into the summary (`closed`: not the newest, so bad bytes at its end are
/// damage, not a torn tail).
fn scan_into(s: &mut DatasetSummary, audit: &mut Audit, meta: &DatasetMeta, seg: &Path, closed: bool) -> Result<(), StoreError> {
    s.segments += 1;
    s.bytes_on_disk += std::fs::metadata(seg).map(|m| m.len()).unwrap_or(0);
    let report = store::scan_segment(seg, |r| audit_record(s, audit, meta, seg, &r))?;
    let report = if closed { report.of_closed_segment() } else { report };
    s.chunks += report.chunks;
    s.torn_tail_bytes += report.torn_tail_bytes;
    let name = file_name(seg);
    s.damaged.extend(report.damaged.iter().map(|d| SegmentDamage { segment: name.clone(), offset: d.offset, bytes: d.bytes }));
    Ok(())
}

/// Counts one stored record: not a step (invalid), a step of another layout or producer
/// (foreign), out of its slot's sequence (a gap or a duplicate), and its episode's return.
fn audit_record(s: &mut DatasetSummary, audit: &mut Audit, meta: &DatasetMeta, seg: &Path, r: &StoredRecord<'_>) {
    let step = match (r.header.validate(r.payload.len()), StepView::decode(r.payload)) {
        (Ok(PayloadKind::Step), Ok(step)) => step,
        _ => {
            s.invalid += 1;
            return;
        }
    };
    let m = &step.meta;
    if (m.obs_kind, m.obs_len, m.action_kind, m.action_len) != audit.want || r.source as usize >= meta.sources.len() {
        s.foreign_steps += 1;
        s.foreign_first.get_or_insert_with(|| describe_foreign(meta, seg, r, m));
    }
    let key = (r.source, step.meta.slot);
    let expected = audit.next_seq.entry(key).or_insert(0);
    let seq = r.header.seq;
    if seq < *expected {
        s.duplicates += 1;
        return;
    }
    s.gaps += seq - *expected;
    *expected = seq + 1;
    s.steps += 1;
    let ret = audit.episode_return.entry(key).or_insert(f64::NAN);
    if step.meta.is_first() {
        *ret = 0.0;
    }
    *ret += step.meta.reward as f64;
    if step.meta.is_terminal() {
        s.terminal_steps += 1;
    }
    if step.meta.is_last() {
        s.episodes += 1;
        if ret.is_finite() {
            audit.returns.push(*ret);
        }
        *ret = f64::NAN;
    }
}

/// Where a foreign step lies and what it holds, against what `meta.json` says.
fn describe_foreign(meta: &DatasetMeta, seg: &Path, r: &StoredRecord<'_>, m: &StepMeta) -> String {
    format!(
        "{} offset {}: producer {} of {}, {:?} observation of {} bytes, {:?} action of {} values (meta.json: {:?}, {:?})",
        file_name(seg),
        r.frame_offset,
        r.source,
        meta.sources.len(),
        m.obs_kind,
        m.obs_len,
        m.action_kind,
        m.action_len,
        meta.obs,
        meta.action
    )
}

/// What the whole dataset shows: each slot's steps lost up to its high-water mark in `meta.json`,
/// steps missing against its count, and the mean return.
fn finish(s: &mut DatasetSummary, audit: &Audit, meta: &DatasetMeta) {
    // A slot's last steps lost (nothing after them shows the gap): meta.json keeps each slot's
    // high-water mark.
    for (key, &high) in &meta.next_seq {
        let Some((source, slot)) = crate::store::parse_slot_key(key) else { continue };
        let reached = audit.next_seq.get(&(source, slot)).copied().unwrap_or(0);
        s.gaps += high.saturating_sub(reached);
    }
    s.missing_steps = s.meta_steps.saturating_sub(s.steps);
    if !audit.returns.is_empty() {
        s.return_mean = audit.returns.iter().sum::<f64>() / audit.returns.len() as f64;
    }
}
