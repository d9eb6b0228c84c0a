//! Durable, append-only storage of step records: one folder per dataset, segment files of
//! checksummed chunks.
//!
//! ```text
//! segment file : b"TDSEG\0v1" | chunk*
//! chunk        : magic u32 "TDCK" | count u32 | body_len u32 | crc32(body) u32 | body
//! body         : record*  (count of them)
//! record       : source u16 | reserved u16 | frame_len u32 | FrameHeader (40 B) | payload
//! ```
//!
//! A chunk is whole and matching its CRC, or damaged. Bad bytes with no valid chunk after them
//! are a torn tail (a write that did not finish; opening the segment for append truncates it);
//! bad bytes *followed* by a valid chunk are damage: the scan reports them (offset, length) and
//! reads on from the next valid chunk, and nothing there is truncated. `source` indexes the
//! dataset's `meta.json` list of producers (actor ids). Records are appended in arrival order.
use std::fs::{self, File, OpenOptions};
use std::io::{self, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::segment_index::IndexFile;
use proto::config::FsyncPolicy;
use proto::wire::{FrameHeader, StepView, FRAME_HEADER_BYTES};
use serde::{Deserialize, Serialize};

const SEGMENT_MAGIC: &[u8; 8] = b"TDSEG\0v1";
const CHUNK_MAGIC: u32 = u32::from_le_bytes(*b"TDCK");
const CHUNK_HEADER_BYTES: usize = 16;
const RECORD_PREFIX_BYTES: usize = 8;
/// Segments roll over at this size.
const SEGMENT_BYTES: u64 = 256 << 20;
/// Chunks larger than this are treated as corrupt when scanning.
const MAX_CHUNK_BYTES: usize = 1 << 30;

/// A storage failure, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{path} is not a tandem segment file (bad magic); move it out of the dataset folder")]
    NotASegment { path: PathBuf },
    #[error("{path}: {detail}")]
    Meta { path: PathBuf, detail: String },
    /// The newest segment has damage in the middle (valid chunks after it).
    #[error("segment {path} is damaged: {detail}; its valid chunks stay readable, but nothing is appended to it: set buffer.on_damage = \"new_segment\" to append into a new segment (the damaged file is kept as it is), or restore the file from a backup")]
    Damaged { path: PathBuf, detail: String },
}

/// `offset +bytes, …` of damaged stretches, for messages.
pub fn describe_damage(damage: &[Damage]) -> String {
    let parts: Vec<String> = damage.iter().map(|d| format!("{} bytes at offset {}", d.bytes, d.offset)).collect();
    format!("{} hold no valid chunk and valid chunks follow (corruption, not a torn write)", parts.join(", "))
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> StoreError + '_ {
    move |source| StoreError::Io { path: path.to_owned(), source }
}

/// What a dataset holds, kept in `meta.json` beside its segments.
///
/// The segments are the truth; `steps` and `episodes` are a convenience copy, rewritten at most
/// once a second while chunks are written and whenever an actor unregisters or the server stops
/// (after a `kill -9` they may lag until the next server opens the dataset and recounts).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub name: String,
    pub env: String,
    pub obs: proto::control::ObsSpec,
    pub action: proto::control::ActionSpec,
    /// Producers (actor ids), indexed by a record's `source`.
    pub sources: Vec<String>,
    /// Render preset of image observations (`paper` / `fast`), as the producers reported it.
    #[serde(default)]
    pub render: String,
    /// The experiment that created the dataset.
    #[serde(default)]
    pub run: ProducingRun,
    /// The training regime of the agent whose steps these are (`active`, `passive`, …), from the
    /// first train lease whose request names one (`null` for data of self-driven actors); `sources` and `run` say
    /// who produced the data.
    #[serde(default)]
    pub regime: Option<String>,
    /// Steps stored (every step ever written, evicted ones included).
    #[serde(default)]
    pub steps: u64,
    /// Episodes that ended (`is_last`) in the stored steps.
    #[serde(default)]
    pub episodes: u64,
    /// Per producer slot (`"<source>/<slot>"`): one past the highest sequence number stored, as
    /// of the last save. A reopened dataset continues each slot from at least this, so steps
    /// lost from the segments show as a gap, and sequence numbers are never handed out twice.
    #[serde(default)]
    pub next_seq: std::collections::BTreeMap<String, u64>,
}

/// The key of a producer slot in [`DatasetMeta::next_seq`].
pub fn slot_key(source: u16, slot: u32) -> String {
    format!("{source}/{slot}")
}

/// The `(source, slot)` of a [`slot_key`]; `None` for any other text.
pub fn parse_slot_key(key: &str) -> Option<(u16, u32)> {
    let (source, slot) = key.split_once('/')?;
    Some((source.parse().ok()?, slot.parse().ok()?))
}

/// Which experiment produced a dataset.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ProducingRun {
    /// The experiment namespace (`[experiment] namespace`); `import` for `buffer-server import`.
    pub namespace: String,
    /// Its run folder (for an import: the folder the `.npz` files came from).
    pub run_dir: String,
}

impl DatasetMeta {
    pub fn load(dir: &Path) -> Result<Option<Self>, StoreError> {
        let path = dir.join("meta.json");
        match fs::read(&path) {
            Ok(bytes) => serde_json::from_slice(&bytes).map(Some).map_err(|e| StoreError::Meta { path, detail: format!("unreadable dataset metadata: {e}") }),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(StoreError::Io { path, source: e }),
        }
    }

    /// Writes `meta.json` atomically (temporary file, fsync, rename).
    pub fn save(&self, dir: &Path) -> Result<(), StoreError> {
        let tmp = dir.join("meta.json.tmp");
        let path = dir.join("meta.json");
        let text = serde_json::to_vec_pretty(self).expect("metadata serialises");
        let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(&text).and_then(|_| f.sync_all()).map_err(io_err(&tmp))?;
        fs::rename(&tmp, &path).map_err(io_err(&path))?;
        Ok(())
    }
}

/// Creates the dataset folder `dir` with `meta` and an empty first segment as one step: both are
/// written into a hidden sibling folder (`.<name>.creating`), synced, and renamed into place, so a
/// crash at any point leaves either no dataset or a whole one (never a folder without metadata).
/// A leftover hidden folder of an earlier crash is removed first (it never held acknowledged data).
pub fn create_dataset(dir: &Path, meta: &DatasetMeta) -> Result<(), StoreError> {
    let parent = dir.parent().ok_or_else(|| StoreError::Meta { path: dir.to_owned(), detail: "a dataset folder needs a parent folder".into() })?;
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    fs::create_dir_all(parent).map_err(io_err(parent))?;
    let tmp = parent.join(format!(".{name}.creating"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    fs::create_dir(&tmp).map_err(io_err(&tmp))?;
    meta.save(&tmp)?;
    let segment = segment_path(&tmp, 0);
    let mut file = File::create(&segment).map_err(io_err(&segment))?;
    file.write_all(SEGMENT_MAGIC).and_then(|_| file.sync_all()).map_err(io_err(&segment))?;
    sync_dir(&tmp)?;
    fs::rename(&tmp, dir).map_err(io_err(dir))?;
    sync_dir(parent)
}

/// `Some(records)` if `dir` exists but holds no `meta.json`: with 0 records an unfinished creation
/// of an older version (safe to create anew), damage otherwise.
pub fn orphaned_segments(dir: &Path) -> Result<Option<u64>, StoreError> {
    if !dir.exists() || dir.join("meta.json").exists() {
        return Ok(None);
    }
    let mut records = 0u64;
    for seg in segments(dir)? {
        // A segment that cannot be read, or holds bytes past its magic, counts as holding data.
        records += scan_segment(&seg, |_| {}).map(|r| r.records + (r.torn_tail_bytes > 0) as u64).unwrap_or(1);
    }
    Ok(Some(records))
}

fn sync_dir(dir: &Path) -> Result<(), StoreError> {
    File::open(dir).and_then(|f| f.sync_all()).map_err(io_err(dir))
}

fn segment_path(dir: &Path, index: u32) -> PathBuf {
    dir.join(format!("segment-{index:06}.tds"))
}

/// Segment files of a dataset folder, in order.
pub fn segments(dir: &Path) -> Result<Vec<PathBuf>, StoreError> {
    let mut out: Vec<PathBuf> =
        fs::read_dir(dir).map_err(io_err(dir))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|x| x == "tds")).collect();
    out.sort();
    Ok(out)
}

/// One stored record, borrowed from a scanned chunk.
pub struct StoredRecord<'a> {
    pub source: u16,
    pub header: FrameHeader,
    pub payload: &'a [u8],
    /// File offset of the record's frame (its FrameHeader), and the frame's length.
    pub frame_offset: u64,
    pub frame_len: u32,
}

impl StoredRecord<'_> {
    /// The record as a dataset's index holds it; `None` for a record that is not a step (the
    /// index skips those, the audit counts them).
    pub fn as_written(&self, segment: u32) -> Option<WrittenRecord> {
        let step = StepView::decode(self.payload).ok()?;
        Some(WrittenRecord {
            source: self.source,
            slot: step.meta.slot,
            seq: self.header.seq,
            loc: FrameLoc { segment, offset: self.frame_offset, len: self.frame_len },
            is_last: step.meta.is_last(),
        })
    }
}

/// Where a stored frame (FrameHeader + payload) lies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLoc {
    pub segment: u32,
    pub offset: u64,
    pub len: u32,
}

/// A record that a chunk write made durable, with its location.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WrittenRecord {
    pub source: u16,
    pub slot: u32,
    pub seq: u64,
    pub loc: FrameLoc,
    /// Whether the step ends an episode, for the dataset's episode count.
    pub is_last: bool,
}

/// What a scan of one segment found.
#[derive(Debug, Default, Clone, PartialEq, Eq, Serialize)]
pub struct ScanReport {
    pub chunks: u64,
    pub records: u64,
    /// Bytes after the last good chunk, with no valid chunk after them (a torn write).
    pub torn_tail_bytes: u64,
    /// Byte offset where the good data ends.
    pub valid_end: u64,
    /// Damaged stretches with valid chunks after them (corruption, not a torn tail).
    pub damaged: Vec<Damage>,
}

/// Bytes of a segment that hold no valid chunk, with valid chunks after them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Damage {
    pub offset: u64,
    pub bytes: u64,
}

/// `body_offset` is the file offset of the chunk body, so records know where their frames lie.
fn parse_chunk_records<'a>(body: &'a [u8], body_offset: u64, count: u32, mut each: impl FnMut(StoredRecord<'a>)) -> bool {
    let mut pos = 0usize;
    for _ in 0..count {
        let Some(prefix) = body.get(pos..pos + RECORD_PREFIX_BYTES) else { return false };
        let source = u16::from_le_bytes([prefix[0], prefix[1]]);
        let frame_len = u32::from_le_bytes([prefix[4], prefix[5], prefix[6], prefix[7]]) as usize;
        let start = pos + RECORD_PREFIX_BYTES;
        let Some(frame) = body.get(start..start.saturating_add(frame_len)) else { return false };
        let Ok(header) = FrameHeader::from_bytes(frame) else { return false };
        let payload = &frame[FRAME_HEADER_BYTES..];
        if header.payload_len as usize != payload.len() {
            return false;
        }
        each(StoredRecord { source, header, payload, frame_offset: body_offset + start as u64, frame_len: frame_len as u32 });
        pos = start + frame_len;
    }
    pos == body.len()
}

/// The valid chunk at `pos` of `data`: its record count and where it ends.
fn chunk_at(data: &[u8], pos: usize) -> Option<(u32, usize)> {
    let h = data.get(pos..pos.checked_add(CHUNK_HEADER_BYTES)?)?;
    let word = |i: usize| u32::from_le_bytes([h[i], h[i + 1], h[i + 2], h[i + 3]]);
    let (magic, count, body_len, crc) = (word(0), word(4), word(8) as usize, word(12));
    if magic != CHUNK_MAGIC || body_len > MAX_CHUNK_BYTES {
        return None;
    }
    let start = pos + CHUNK_HEADER_BYTES;
    let body = data.get(start..start + body_len)?;
    // The whole chunk is checked before any of its records is handed out.
    (crc32fast::hash(body) == crc && parse_chunk_records(body, start as u64, count, |_| {})).then_some((count, start + body_len))
}

/// The first valid chunk at or after `from`.
fn next_chunk(data: &[u8], from: usize) -> Option<usize> {
    let magic = CHUNK_MAGIC.to_le_bytes();
    let mut at = from;
    while at + CHUNK_HEADER_BYTES <= data.len() {
        let found = data[at..].windows(4).position(|w| w == magic)?;
        at += found;
        if chunk_at(data, at).is_some() {
            return Some(at);
        }
        at += 1;
    }
    None
}

impl ScanReport {
    /// The report of a segment that is not the newest: nothing was being written to it, so bad
    /// bytes at its end are acknowledged data lost, not a torn tail.
    pub fn of_closed_segment(mut self) -> Self {
        if self.torn_tail_bytes > 0 {
            self.damaged.push(Damage { offset: self.valid_end, bytes: self.torn_tail_bytes });
            self.torn_tail_bytes = 0;
        }
        self
    }
}

/// Reads a segment, calling `each` for every record of every valid chunk in file order. A bad
/// stretch followed by a valid chunk is reported as damage and skipped; one at the end is the
/// torn tail (module header).
pub fn scan_segment(path: &Path, mut each: impl FnMut(StoredRecord<'_>)) -> Result<ScanReport, StoreError> {
    let f = File::open(path).map_err(io_err(path))?;
    let len = f.metadata().map_err(io_err(path))?.len();
    if len == 0 {
        return Ok(ScanReport::default());
    }
    // SAFETY: segments are only appended to (by this process's writer, after the scan) or
    // truncated past what was scanned; the map is read-only and dropped before we return.
    let data = unsafe { memmap2::Mmap::map(&f) }.map_err(io_err(path))?;
    let mut report = ScanReport { valid_end: 8, ..Default::default() };
    let mut pos = 8usize;
    if len < 8 || &data[..8] != SEGMENT_MAGIC {
        // A damaged magic with our chunks after it is damage like any other; a file with none is
        // not ours.
        let Some(first) = (len >= 8).then(|| next_chunk(&data, 8)).flatten() else {
            return Err(StoreError::NotASegment { path: path.to_owned() });
        };
        tracing::error!(segment = %path.display(), bytes = first, "damaged segment magic; reading on from the first valid chunk");
        report.damaged.push(Damage { offset: 0, bytes: first as u64 });
        pos = first;
    }
    while pos < data.len() {
        let Some((count, end)) = chunk_at(&data, pos) else {
            match next_chunk(&data, pos + 1) {
                Some(next) => {
                    tracing::error!(segment = %path.display(), offset = pos, bytes = next - pos, "damaged bytes inside a segment; reading on from the next valid chunk");
                    report.damaged.push(Damage { offset: pos as u64, bytes: (next - pos) as u64 });
                    pos = next;
                    continue;
                }
                None => break,
            }
        };
        let body_offset = pos + CHUNK_HEADER_BYTES;
        parse_chunk_records(&data[body_offset..end], body_offset as u64, count, &mut each);
        report.chunks += 1;
        report.records += count as u64;
        pos = end;
        report.valid_end = pos as u64;
    }
    report.torn_tail_bytes = len - report.valid_end;
    Ok(report)
}

/// Appends records to a dataset's newest segment.
///
/// A chunk is written as its records come: its place in the file starts with a placeholder header
/// (zeros, never a valid chunk), the records follow (gathered into writes of about a MiB), and [`DatasetWriter::write_chunk`] puts the real
/// header (count, length, CRC) in the placeholder's place. Until then the chunk reads as a torn
/// tail, which the next open truncates: a record counts as stored only once its chunk is whole.
pub struct DatasetWriter {
    dir: PathBuf,
    segment_index: u32,
    file: File,
    /// Bytes in the segment file, the open chunk's written part included.
    file_len: u64,
    fsync: FsyncPolicy,
    chunk_records: u32,
    /// File offset of the open chunk's header; `None` between chunks.
    chunk_start: Option<u64>,
    /// Bytes of the open chunk not written yet.
    gathered: Vec<u8>,
    /// Bytes of the open chunk's body so far (written and gathered).
    body_len: usize,
    crc: crc32fast::Hasher,
    count: u32,
    /// (source, slot, seq, offset of the frame within the chunk body, frame length, is_last) of
    /// the open chunk's records.
    pending: Vec<(u16, u32, u64, u32, u32, bool)>,
    /// A segment past this size is closed and the next begun.
    segment_bytes: u64,
    /// A write of the open chunk failed: the chunk is incomplete and nothing more is appended.
    failed: Option<String>,
    /// The index file of the segment being written, sealed when the segment is closed; `None`
    /// once writing it failed (the next open scans that segment instead).
    index_file: Option<IndexFile>,
}

/// Gathered records are written once they reach this many bytes: large writes into the page cache
/// cost far less per byte than one per record (`bench ingest`: ~2x a subscriber writing each step
/// on its own), and the gather buffer stays small whatever the chunk size.
const GATHER_BYTES: usize = 1 << 20;

/// The index file of the segment the writer appends to, holding `records` so far; `None` (logged)
/// if it cannot be written: it is a cache, and ingest goes on without it.
fn begin_index_file(segment: &Path, records: &[WrittenRecord]) -> Option<IndexFile> {
    IndexFile::create(segment, records)
        .inspect_err(
            |e| tracing::warn!(segment = %segment.display(), error = %e, "cannot write the segment's index file; the next open scans the segment instead"),
        )
        .ok()
}

fn chunk_header(count: u32, body_len: usize, crc: u32) -> [u8; CHUNK_HEADER_BYTES] {
    let mut header = [0u8; CHUNK_HEADER_BYTES];
    header[0..4].copy_from_slice(&CHUNK_MAGIC.to_le_bytes());
    header[4..8].copy_from_slice(&count.to_le_bytes());
    header[8..12].copy_from_slice(&(body_len as u32).to_le_bytes());
    header[12..16].copy_from_slice(&crc.to_le_bytes());
    header
}

impl DatasetWriter {
    /// Opens the dataset folder for appending, truncating a torn tail of its last segment; a last
    /// segment damaged in the middle is refused ([`StoreError::Damaged`]).
    pub fn open(dir: &Path, chunk_records: u32, fsync: FsyncPolicy) -> Result<(Self, ScanReport), StoreError> {
        Self::open_with(dir, chunk_records, fsync, false)
    }

    /// [`DatasetWriter::open`]; with `new_segment_on_damage` a last segment damaged in the middle
    /// is left as it is and appending goes into a new segment.
    pub fn open_with(dir: &Path, chunk_records: u32, fsync: FsyncPolicy, new_segment_on_damage: bool) -> Result<(Self, ScanReport), StoreError> {
        fs::create_dir_all(dir).map_err(io_err(dir))?;
        let existing = segments(dir)?;
        let (index, report, records) = match existing.last() {
            Some(last) => {
                let index = last
                    .file_stem()
                    .and_then(|s| s.to_str())
                    .and_then(|s| s.strip_prefix("segment-"))
                    .and_then(|s| s.parse().ok())
                    .unwrap_or(existing.len() as u32 - 1);
                let mut records = Vec::new();
                let report = scan_segment(last, |r| records.extend(r.as_written(index)))?;
                (index, report, records)
            }
            None => (0, ScanReport::default(), Vec::new()),
        };
        let (index, report, records) = if report.damaged.is_empty() {
            (index, report, records)
        } else {
            let damaged = segment_path(dir, index);
            if !new_segment_on_damage {
                return Err(StoreError::Damaged { path: damaged, detail: describe_damage(&report.damaged) });
            }
            tracing::warn!(segment = %damaged.display(), damage = %describe_damage(&report.damaged), "damaged segment kept as it is; appending into a new segment");
            (index + 1, ScanReport::default(), Vec::new())
        };
        let path = segment_path(dir, index);
        let mut file = OpenOptions::new().create(true).read(true).write(true).truncate(false).open(&path).map_err(io_err(&path))?;
        let mut file_len = report.valid_end;
        if file_len == 0 {
            file.set_len(0).map_err(io_err(&path))?;
            file.write_all(SEGMENT_MAGIC).map_err(io_err(&path))?;
            file_len = SEGMENT_MAGIC.len() as u64;
        } else if report.torn_tail_bytes > 0 {
            tracing::warn!(segment = %path.display(), bytes = report.torn_tail_bytes, "truncating a torn tail");
            file.set_len(file_len).map_err(io_err(&path))?;
            file.sync_all().map_err(io_err(&path))?;
        }
        file.seek(SeekFrom::Start(file_len)).map_err(io_err(&path))?;
        let index_file = begin_index_file(&path, &records);
        Ok((
            Self {
                dir: dir.to_owned(),
                segment_index: index,
                file,
                file_len,
                fsync,
                chunk_records: chunk_records.max(1),
                chunk_start: None,
                gathered: Vec::new(),
                body_len: 0,
                crc: crc32fast::Hasher::new(),
                count: 0,
                pending: Vec::new(),
                segment_bytes: SEGMENT_BYTES,
                failed: None,
                index_file,
            },
            report,
        ))
    }

    /// Closes a segment once it exceeds `bytes` (default 256 MiB), beginning the next.
    pub fn set_segment_bytes(&mut self, bytes: u64) {
        self.segment_bytes = bytes.max(SEGMENT_MAGIC.len() as u64);
    }

    /// Appends one record of `slot` to the open chunk (beginning one if none is open); returns true
    /// when the chunk is full and should be finished with [`DatasetWriter::write_chunk`].
    pub fn append(&mut self, source: u16, slot: u32, header: &FrameHeader, payload: &[u8]) -> Result<bool, StoreError> {
        self.check_failed()?;
        if self.chunk_start.is_none() {
            self.begin_chunk()?;
        }
        let frame_len = FRAME_HEADER_BYTES + payload.len();
        let is_last = StepView::decode(payload).is_ok_and(|s| s.meta.is_last());
        self.pending.push((source, slot, header.seq, (self.body_len + RECORD_PREFIX_BYTES) as u32, frame_len as u32, is_last));
        let mut prefix = [0u8; RECORD_PREFIX_BYTES + FRAME_HEADER_BYTES];
        prefix[0..2].copy_from_slice(&source.to_le_bytes());
        prefix[4..8].copy_from_slice(&(frame_len as u32).to_le_bytes());
        prefix[RECORD_PREFIX_BYTES..].copy_from_slice(&header.to_bytes());
        self.crc.update(&prefix);
        self.crc.update(payload);
        self.body_len += prefix.len() + payload.len();
        self.gathered.extend_from_slice(&prefix);
        self.gathered.extend_from_slice(payload);
        if self.gathered.len() >= GATHER_BYTES {
            self.write_gathered()?;
        }
        self.count += 1;
        Ok(self.count >= self.chunk_records)
    }

    /// Records of the open chunk (not stored until it is written).
    pub fn buffered(&self) -> u32 {
        self.count
    }

    /// Finishes the open chunk: writes what is gathered and the chunk's header; with `durable` (or
    /// the `chunk` policy) fsyncs it. Returns the records it stored, with their locations.
    pub fn write_chunk(&mut self, durable: bool) -> Result<Vec<WrittenRecord>, StoreError> {
        self.check_failed()?;
        let Some(start) = self.chunk_start.filter(|_| self.count > 0) else {
            if durable {
                self.sync()?;
            }
            return Ok(Vec::new());
        };
        let header = chunk_header(self.count, self.body_len, std::mem::take(&mut self.crc).finalize());
        if start == self.file_len {
            // Nothing of the chunk reached the file yet: header and records go in one write.
            self.gathered[..CHUNK_HEADER_BYTES].copy_from_slice(&header);
            self.write_gathered()?;
        } else {
            self.write_gathered()?;
            use std::os::unix::fs::FileExt;
            let written = self.file.write_all_at(&header, start);
            written.map_err(|e| self.fail(e))?;
        }
        if durable || self.fsync == FsyncPolicy::Chunk {
            self.sync()?;
        }
        let segment = self.segment_index;
        let body_offset = start + CHUNK_HEADER_BYTES as u64;
        let written: Vec<WrittenRecord> = self
            .pending
            .drain(..)
            .map(|(source, slot, seq, rel, len, is_last)| WrittenRecord {
                source,
                slot,
                seq,
                loc: FrameLoc { segment, offset: body_offset + rel as u64, len },
                is_last,
            })
            .collect();
        self.chunk_start = None;
        self.body_len = 0;
        self.count = 0;
        if let Some(Err(e)) = self.index_file.as_mut().map(|f| f.add(&written)) {
            self.give_up_index_file(e);
        }
        Ok(written)
    }

    /// Opens a chunk at the end of the segment (rolling to a new segment if this one is full): its
    /// placeholder header is the first gathered bytes.
    fn begin_chunk(&mut self) -> Result<(), StoreError> {
        if self.file_len > self.segment_bytes {
            self.roll()?;
        }
        self.chunk_start = Some(self.file_len);
        self.gathered.clear();
        self.gathered.extend_from_slice(&[0u8; CHUNK_HEADER_BYTES]);
        self.body_len = 0;
        self.crc = crc32fast::Hasher::new();
        Ok(())
    }

    /// Writes the gathered bytes at the end of the segment.
    fn write_gathered(&mut self) -> Result<(), StoreError> {
        let written = self.file.write_all(&self.gathered);
        written.map_err(|e| self.fail(e))?;
        self.file_len += self.gathered.len() as u64;
        self.gathered.clear();
        Ok(())
    }

    fn give_up_index_file(&mut self, e: io::Error) {
        let path = crate::segment_index::path_of(&segment_path(&self.dir, self.segment_index));
        tracing::warn!(file = %path.display(), error = %e, "cannot write the segment's index file; the next open scans the segment instead");
        self.index_file = None;
    }

    /// Marks the writer failed after a write error of the open chunk, and names the file.
    fn fail(&mut self, source: io::Error) -> StoreError {
        let path = segment_path(&self.dir, self.segment_index);
        self.failed = Some(format!("{}: {source}", path.display()));
        StoreError::Io { path, source }
    }

    fn check_failed(&self) -> Result<(), StoreError> {
        match &self.failed {
            None => Ok(()),
            Some(what) => Err(StoreError::Meta {
                path: segment_path(&self.dir, self.segment_index),
                detail: format!(
                    "an earlier write failed ({what}); its chunk is incomplete and is cut off when the dataset is next opened: restart the buffer-server"
                ),
            }),
        }
    }

    fn sync(&mut self) -> Result<(), StoreError> {
        let path = segment_path(&self.dir, self.segment_index);
        self.file.sync_data().map_err(io_err(&path))
    }

    /// Closes the segment and begins the next. Unless the policy is `never`, the closed segment is
    /// synced (a clean shutdown syncs only the newest) and so is the folder's entry of the new one.
    fn roll(&mut self) -> Result<(), StoreError> {
        let durable = self.fsync != FsyncPolicy::Never;
        if durable {
            self.sync()?;
        }
        let closed = segment_path(&self.dir, self.segment_index);
        if let Some(Err(e)) = self.index_file.take().map(|f| f.seal(&closed)) {
            self.give_up_index_file(e);
        }
        self.segment_index += 1;
        let path = segment_path(&self.dir, self.segment_index);
        let mut file = OpenOptions::new().create_new(true).write(true).open(&path).map_err(io_err(&path))?;
        file.write_all(SEGMENT_MAGIC).map_err(io_err(&path))?;
        if durable {
            sync_dir(&self.dir)?;
        }
        self.index_file = begin_index_file(&path, &[]);
        self.file = file;
        self.file_len = SEGMENT_MAGIC.len() as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::wire::PayloadKind;

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tandem-store-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    fn header(seq: u64, len: usize) -> FrameHeader {
        let mut h = FrameHeader::new(PayloadKind::Step, len as u32);
        h.seq = seq;
        h
    }

    fn read_all(dir: &Path) -> Vec<(u16, u64, Vec<u8>)> {
        let mut out = Vec::new();
        for s in segments(dir).unwrap() {
            scan_segment(&s, |r| out.push((r.source, r.header.seq, r.payload.to_vec()))).unwrap();
        }
        out
    }

    #[test]
    fn records_come_back_in_order_after_reopening() {
        let dir = tmpdir("order");
        let (mut w, _) = DatasetWriter::open(&dir, 3, FsyncPolicy::Chunk).unwrap();
        for i in 0..7u64 {
            if w.append((i % 2) as u16, 0, &header(i, 2), &[i as u8, 1]).unwrap() {
                assert_eq!(w.write_chunk(false).unwrap().len(), 3);
            }
        }
        let last = w.write_chunk(true).unwrap();
        assert_eq!(last.len(), 1);
        assert_eq!((last[0].source, last[0].seq), (0, 6));
        drop(w);
        let got = read_all(&dir);
        assert_eq!(got.len(), 7);
        for (i, (source, seq, payload)) in got.into_iter().enumerate() {
            assert_eq!((source, seq, payload), ((i % 2) as u16, i as u64, vec![i as u8, 1]));
        }
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn written_locations_point_at_the_frames_in_the_file() {
        let dir = tmpdir("locs");
        let (mut w, _) = DatasetWriter::open(&dir, 2, FsyncPolicy::Never).unwrap();
        w.append(3, 1, &header(10, 3), &[7, 8, 9]).unwrap();
        w.append(3, 2, &header(11, 1), &[5]).unwrap();
        let written = w.write_chunk(false).unwrap();
        let bytes = fs::read(segments(&dir).unwrap().pop().unwrap()).unwrap();
        for (r, payload) in written.iter().zip([&[7u8, 8, 9][..], &[5]]) {
            let frame = &bytes[r.loc.offset as usize..(r.loc.offset + r.loc.len as u64) as usize];
            let (h, _, p) = proto::wire::decode_frame(frame).unwrap();
            assert_eq!((h.seq, p), (r.seq, payload));
        }
        assert_eq!((written[0].slot, written[1].slot), (1, 2));
        let mut scanned = Vec::new();
        scan_segment(&segments(&dir).unwrap()[0], |r| scanned.push((r.frame_offset, r.frame_len))).unwrap();
        assert_eq!(scanned, written.iter().map(|r| (r.loc.offset, r.loc.len)).collect::<Vec<_>>());
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_torn_tail_is_truncated_and_appending_continues_after_the_last_good_chunk() {
        let dir = tmpdir("torn");
        let (mut w, _) = DatasetWriter::open(&dir, 2, FsyncPolicy::Chunk).unwrap();
        for i in 0..4u64 {
            if w.append(0, 0, &header(i, 1), &[i as u8]).unwrap() {
                w.write_chunk(false).unwrap();
            }
        }
        drop(w);
        let seg = segments(&dir).unwrap().pop().unwrap();
        let good = fs::metadata(&seg).unwrap().len();
        // Half a chunk, as a crash in the middle of a write leaves it.
        let mut f = OpenOptions::new().append(true).open(&seg).unwrap();
        f.write_all(&CHUNK_MAGIC.to_le_bytes()).unwrap();
        f.write_all(&[2, 0, 0, 0, 99]).unwrap();
        drop(f);
        let (mut w, report) = DatasetWriter::open(&dir, 2, FsyncPolicy::Chunk).unwrap();
        assert_eq!((report.records, report.torn_tail_bytes), (4, 9));
        assert_eq!(fs::metadata(&seg).unwrap().len(), good);
        w.append(0, 0, &header(4, 1), &[4]).unwrap();
        w.write_chunk(true).unwrap();
        assert_eq!(read_all(&dir).iter().map(|r| r.1).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_chunk_still_open_when_the_writer_dies_reads_as_a_torn_tail_and_only_whole_chunks_come_back() {
        let dir = tmpdir("open-chunk");
        let (mut w, _) = DatasetWriter::open(&dir, 8, FsyncPolicy::Never).unwrap();
        // Four of these pass the gather size: each chunk reaches the file before it is finished.
        let big = vec![5u8; 300 << 10];
        for i in 0..4u64 {
            assert!(!w.append(0, 0, &header(i, big.len()), &big).unwrap());
        }
        let seg = segments(&dir).unwrap().pop().unwrap();
        assert!(fs::metadata(&seg).unwrap().len() > 1 << 20, "the open chunk is partly written");
        assert_eq!(scan_segment(&seg, |_| {}).unwrap().records, 0, "an unfinished chunk holds no record");
        assert_eq!(w.write_chunk(false).unwrap().len(), 4);
        let whole = fs::metadata(&seg).unwrap().len();
        for i in 4..8u64 {
            w.append(0, 0, &header(i, big.len()), &big).unwrap();
        }
        assert!(fs::metadata(&seg).unwrap().len() > whole);
        // As a kill -9 leaves it: the second chunk has its placeholder header only.
        drop(w);
        let report = scan_segment(&seg, |_| {}).unwrap();
        assert_eq!((report.records, report.valid_end), (4, whole));
        assert!(report.damaged.is_empty() && report.torn_tail_bytes > 0, "{report:?}");
        let (mut w, _) = DatasetWriter::open(&dir, 8, FsyncPolicy::Never).unwrap();
        assert_eq!(fs::metadata(&seg).unwrap().len(), whole, "the torn tail is cut");
        w.append(0, 0, &header(4, 1), &[9]).unwrap();
        w.write_chunk(true).unwrap();
        let got = read_all(&dir);
        assert_eq!(got.iter().map(|r| r.1).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
        assert!(got[..4].iter().all(|r| r.2 == big) && got[4].2 == [9]);
        let _ = fs::remove_dir_all(&dir);
    }

    /// A segment of three one-record chunks (payload 4 bytes each), seqs 0, 1, 2, with one bit
    /// flipped in the body of chunk `bad`; returns the dataset folder, the segment and the
    /// offset where chunk `bad` starts.
    fn three_chunks_one_flipped(name: &str, bad: usize) -> (PathBuf, PathBuf, u64) {
        let dir = tmpdir(name);
        let (mut w, _) = DatasetWriter::open(&dir, 1, FsyncPolicy::Never).unwrap();
        for i in 0..3u64 {
            w.append(0, 0, &header(i, 4), &[1, 2, 3, 4]).unwrap();
            w.write_chunk(false).unwrap();
        }
        drop(w);
        let seg = segments(&dir).unwrap().pop().unwrap();
        let mut bytes = fs::read(&seg).unwrap();
        let chunk = 16 + 8 + 40 + 4;
        let start = 8 + bad * chunk;
        bytes[start + 16 + 10] ^= 0x10;
        fs::write(&seg, &bytes).unwrap();
        (dir, seg, start as u64)
    }

    #[test]
    fn a_bad_chunk_in_the_middle_is_damage_and_the_chunks_after_it_stay_readable() {
        let (dir, seg, at) = three_chunks_one_flipped("crcmid", 1);
        let mut seqs = Vec::new();
        let report = scan_segment(&seg, |r| seqs.push(r.header.seq)).unwrap();
        assert_eq!(seqs, vec![0, 2], "the chunk after the damage is read");
        assert_eq!((report.chunks, report.torn_tail_bytes), (2, 0));
        assert_eq!(report.damaged, vec![Damage { offset: at, bytes: 16 + 8 + 40 + 4 }]);
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_bad_last_chunk_is_a_torn_tail() {
        let (dir, seg, _) = three_chunks_one_flipped("crclast", 2);
        let report = scan_segment(&seg, |_| {}).unwrap();
        assert_eq!((report.chunks, report.records), (2, 2));
        assert!(report.damaged.is_empty() && report.torn_tail_bytes == 16 + 8 + 40 + 4, "{report:?}");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_damaged_segment_is_never_truncated_and_is_appended_to_only_in_a_new_segment_when_told() {
        let (dir, seg, at) = three_chunks_one_flipped("crcopen", 1);
        let before = fs::read(&seg).unwrap();
        let err = DatasetWriter::open(&dir, 1, FsyncPolicy::Chunk).err().expect("refused").to_string();
        assert!(err.contains(&seg.display().to_string()) && err.contains(&format!("offset {at}")) && err.contains("on_damage"), "{err}");
        assert_eq!(fs::read(&seg).unwrap(), before, "nothing truncated");
        let (mut w, _) = DatasetWriter::open_with(&dir, 1, FsyncPolicy::Chunk, true).unwrap();
        w.append(0, 0, &header(3, 4), &[1, 2, 3, 4]).unwrap();
        w.write_chunk(true).unwrap();
        drop(w);
        assert_eq!(fs::read(&seg).unwrap(), before, "the damaged file is kept as it is");
        assert_eq!(segments(&dir).unwrap().len(), 2);
        assert_eq!(read_all(&dir).iter().map(|r| r.1).collect::<Vec<_>>(), vec![0, 2, 3]);
        let _ = fs::remove_dir_all(&dir);
    }

    fn meta(name: &str) -> DatasetMeta {
        DatasetMeta {
            name: name.into(),
            env: "toy/corridor".into(),
            obs: proto::control::ObsSpec::Vector { dim: 2 },
            action: proto::control::ActionSpec::Discrete { n: 2 },
            sources: vec![],
            render: String::new(),
            run: ProducingRun::default(),
            regime: None,
            steps: 0,
            episodes: 0,
            next_seq: Default::default(),
        }
    }

    #[test]
    fn a_dataset_is_created_whole_and_a_crashed_creation_leaves_no_dataset_folder() {
        let root = tmpdir("create");
        let dir = root.join("d");
        // A creation that crashed half-way left only its hidden folder behind.
        fs::create_dir_all(root.join(".d.creating")).unwrap();
        fs::write(root.join(".d.creating").join("segment-000000.tds"), SEGMENT_MAGIC).unwrap();
        assert!(!dir.exists());
        create_dataset(&dir, &meta("d")).unwrap();
        assert_eq!(DatasetMeta::load(&dir).unwrap(), Some(meta("d")));
        assert_eq!(segments(&dir).unwrap().len(), 1);
        assert!(!root.join(".d.creating").exists());
        assert_eq!(orphaned_segments(&dir).unwrap(), None, "a whole dataset has its metadata");
        let _ = fs::remove_dir_all(&root);
    }

    #[test]
    fn segments_without_metadata_are_told_apart_from_an_empty_leftover_folder() {
        let dir = tmpdir("orphan");
        let (mut w, _) = DatasetWriter::open(&dir, 1, FsyncPolicy::Never).unwrap();
        assert_eq!(orphaned_segments(&dir).unwrap(), Some(0), "only the segment magic: nothing stored");
        w.append(0, 0, &header(0, 1), &[1]).unwrap();
        w.write_chunk(false).unwrap();
        assert_eq!(orphaned_segments(&dir).unwrap(), Some(1));
        meta("orphan").save(&dir).unwrap();
        assert_eq!(orphaned_segments(&dir).unwrap(), None);
        let _ = fs::remove_dir_all(&dir);
    }
}
