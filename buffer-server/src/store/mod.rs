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
//! A chunk is whole and matching its CRC, or damaged. Every chunk's body is in the file before
//! its header's magic (written last), so a write that a crash stopped leaves only one thing behind:
//! bytes at the end of the newest segment that are *cut short by the end of the file* — a
//! placeholder header (no magic), an incomplete header, or a header whose declared length runs
//! past the end. That, and only that, is a torn tail (never acknowledged; opening the segment for
//! append truncates it, and [`ScanReport`] names the file and the offset where it starts).
//! Everything else that fails is damage, reported by offset and length and never truncated (a
//! power loss before the last chunk's sync, which lets the disk keep its header but not all of its
//! body, reads as damage too: `buffer.on_damage = "new_segment"` goes on past it):
//! - bad bytes *followed* by a valid chunk (the scan reads on from the next valid chunk);
//! - a chunk whose bytes are all there (its declared length fits in the file) but that fails its
//!   CRC, even the last one of the newest segment: it was written whole, so this is corruption,
//!   not a torn write;
//! - bad bytes at the end of a closed segment (nothing is written to a closed segment);
//! - a segment missing from the sequence (below).
//!
//! Segments are `segment-NNNNNN.tds` (the number in six or more digits), numbered 0, 1, 2, … as
//! they are written, and read in the order of their numbers (not of their names: `segment-1000000`
//! comes after `segment-999999`). A name in the dataset folder that looks like a segment but does
//! not parse is refused ([`StoreError::BadSegmentName`]). A break in the sequence (a segment
//! missing, or a stray file far from the others) is damage of the segment after it: opening the
//! dataset for append refuses it ([`StoreError::OutOfSequence`]) unless
//! `buffer.on_damage = "new_segment"`, and the dataset's index reports it ([`SegmentFiles::gaps`]).
//! `source` indexes the dataset's `meta.json` list of producers (actor ids). Records are appended
//! in arrival order.
use std::fs::{self, File, OpenOptions};
use std::io::{self, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

pub use crate::record::{FrameLoc, WrittenRecord};
use crate::segment_index::IndexFile;
use proto::config::FsyncPolicy;
use proto::wire::{FrameHeader, StepView, FRAME_HEADER_BYTES};
use serde::Serialize;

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
    /// The newest segment is damaged (anywhere, its last chunk included: module header).
    #[error("segment {path} is damaged: {detail}; its valid chunks stay readable, but nothing is appended to it: set buffer.on_damage = \"new_segment\" to append into a new segment (the damaged file is kept as it is), or restore the file from a backup")]
    Damaged { path: PathBuf, detail: String },
    /// A file of the dataset folder looks like a segment but its name does not parse.
    #[error("{path} looks like a segment file but is not named as the buffer-server names segments (segment-NNNNNN.tds: the segment's number in six or more digits), so its place among the segments is unknown: move it out of the dataset folder, or give it its segment's name")]
    BadSegmentName { path: PathBuf },
    /// The segments' numbers are not 0, 1, 2, …: a segment is missing, or a file does not belong.
    #[error("{path}: {detail}")]
    OutOfSequence { path: PathBuf, detail: String },
}

/// What a damaged stretch of a segment is, for messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DamageKind {
    /// Bytes that hold no valid chunk, with valid chunks after them.
    Unreadable,
    /// A whole chunk (its declared length fits in the file) that fails its CRC or whose records do
    /// not parse, with no valid chunk after it.
    BadChunk,
    /// Bytes at the end of a closed segment that hold no valid chunk.
    ClosedTail,
    /// The segment (offset and bytes 0) follows a break in the sequence: segments
    /// `missing_from..number` are not in the folder.
    AfterGap { missing_from: u32, number: u32 },
}

/// One damaged stretch, in words.
fn describe_one(d: &Damage) -> String {
    let (offset, bytes) = (d.offset, d.bytes);
    match d.kind {
        DamageKind::Unreadable => format!("{bytes} bytes at offset {offset} hold no valid chunk and valid chunks follow (corruption, not a torn write)"),
        DamageKind::BadChunk => format!(
            "the chunk at offset {offset} ({bytes} bytes) is whole (its declared length fits in the file) but fails its CRC check: corruption, not a torn write (a torn write is cut short by the end of the file)"
        ),
        DamageKind::ClosedTail => format!(
            "{bytes} bytes at offset {offset}, at the end of a closed segment, hold no valid chunk (written data lost, not a torn write: nothing is written to a closed segment)"
        ),
        DamageKind::AfterGap { missing_from, number } => gap_detail(missing_from, number),
    }
}

/// Damaged stretches, in words (each with its offset), for messages.
pub fn describe_damage(damage: &[Damage]) -> String {
    damage.iter().map(describe_one).collect::<Vec<_>>().join("; ")
}

/// Why segment `number` after a break in the sequence is refused, and what to do.
fn gap_detail(missing_from: u32, number: u32) -> String {
    let missing = if missing_from + 1 == number {
        format!("{} is", segment_name(missing_from))
    } else {
        format!("{} to {} ({} segments) are", segment_name(missing_from), segment_name(number - 1), number - missing_from)
    };
    format!(
        "it is segment {number}, but {missing} missing before it: segments are numbered 0, 1, 2, … as they are written, so either segments were lost \
         (deleted or moved: restore them from a backup) or this file does not belong to the dataset (a stray, e.g. copied in: move it out of the dataset folder)"
    )
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> StoreError + '_ {
    move |source| StoreError::Io { path: path.to_owned(), source }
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

pub use proto::files::{DatasetMeta, ProducingRun};

/// Reading and writing a dataset's `meta.json` (the type is proto's, the file handling ours).
pub trait MetaFile: Sized {
    /// The metadata in `dir`, `None` where there is none.
    fn load(dir: &Path) -> Result<Option<Self>, StoreError>;
    /// Writes it atomically into `dir`.
    fn save(&self, dir: &Path) -> Result<(), StoreError>;
}

impl MetaFile for DatasetMeta {
    fn load(dir: &Path) -> Result<Option<Self>, StoreError> {
        let path = dir.join("meta.json");
        match fs::read(&path) {
            Ok(bytes) => serde_json::from_slice(&bytes).map(Some).map_err(|e| StoreError::Meta { path, detail: format!("unreadable dataset metadata: {e}") }),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(StoreError::Io { path, source: e }),
        }
    }

    /// Writes `meta.json` atomically (temporary file, fsync, rename).
    fn save(&self, dir: &Path) -> Result<(), StoreError> {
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

fn segment_name(index: u32) -> String {
    format!("segment-{index:06}.tds")
}

fn segment_path(dir: &Path, index: u32) -> PathBuf {
    dir.join(segment_name(index))
}

/// The number of a segment file named as the writer names them (`segment-NNNNNN.tds`, six or more
/// digits, no other leading zeros); `None` for any other name.
pub fn segment_number(name: &str) -> Option<u32> {
    let digits = name.strip_prefix("segment-")?.strip_suffix(".tds")?;
    let n: u32 = digits.bytes().all(|b| b.is_ascii_digit()).then(|| digits.parse().ok()).flatten()?;
    (segment_name(n) == name).then_some(n)
}

/// Whether a name in a dataset folder looks like a segment file (so it must parse as one): a
/// `.tds` extension in any case, or `segment-…` with any extension but the index files' (`.idx`,
/// `.idx.tmp`).
fn looks_like_a_segment(name: &str) -> bool {
    let lower = name.to_ascii_lowercase();
    lower.ends_with(".tds") || (lower.starts_with("segment-") && !lower.ends_with(".idx") && !lower.ends_with(".idx.tmp"))
}

/// The segment files of a dataset folder, in the order of their numbers.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SegmentFiles {
    /// `(number, path)`, numbers ascending.
    pub files: Vec<(u32, PathBuf)>,
}

/// A break in the segments' sequence 0, 1, 2, …: segment `number` (file `path`) follows segments
/// `missing_from..number` that are not there.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SegmentGap {
    pub path: PathBuf,
    pub number: u32,
    pub missing_from: u32,
}

impl SegmentGap {
    /// The break as damage of the segment after it.
    pub fn as_damage(&self) -> Damage {
        Damage { offset: 0, bytes: 0, kind: DamageKind::AfterGap { missing_from: self.missing_from, number: self.number } }
    }

    /// The break as an error naming the file after it and what to do.
    pub fn error(&self) -> StoreError {
        StoreError::OutOfSequence { path: self.path.clone(), detail: gap_detail(self.missing_from, self.number) }
    }
}

impl SegmentFiles {
    /// The breaks in the sequence 0, 1, 2, … (a missing first segment included), in order.
    pub fn gaps(&self) -> Vec<SegmentGap> {
        let mut expected = 0u32;
        let mut out = Vec::new();
        for (n, path) in &self.files {
            if *n != expected {
                out.push(SegmentGap { path: path.clone(), number: *n, missing_from: expected });
            }
            expected = n.saturating_add(1);
        }
        out
    }

    pub fn paths(&self) -> Vec<PathBuf> {
        self.files.iter().map(|(_, p)| p.clone()).collect()
    }
}

/// The segment files of a dataset folder in the order of their numbers, breaks in the sequence
/// included ([`SegmentFiles::gaps`]); a name that looks like a segment but does not parse is
/// refused ([`StoreError::BadSegmentName`]).
pub fn segment_files(dir: &Path) -> Result<SegmentFiles, StoreError> {
    let mut files = Vec::new();
    for entry in fs::read_dir(dir).map_err(io_err(dir))? {
        let path = entry.map_err(io_err(dir))?.path();
        let Some(name) = path.file_name().map(|n| n.to_string_lossy().into_owned()) else { continue };
        match segment_number(&name) {
            Some(n) => files.push((n, path)),
            None if looks_like_a_segment(&name) => return Err(StoreError::BadSegmentName { path }),
            None => {}
        }
    }
    files.sort();
    Ok(SegmentFiles { files })
}

/// Segment files of a dataset folder, in the order of their numbers (breaks in the sequence
/// passed over: [`segment_files`] lists them; [`crate::index::Index::load_checked`] reports them
/// as damage and [`DatasetWriter::open`] refuses them); a name that looks like a segment but does
/// not parse is refused, naming the file ([`StoreError::BadSegmentName`]).
pub fn segments(dir: &Path) -> Result<Vec<PathBuf>, StoreError> {
    Ok(segment_files(dir)?.paths())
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

/// What a scan of one segment found.
#[derive(Debug, Default, Clone, PartialEq, Eq, Serialize)]
pub struct ScanReport {
    /// The segment file scanned.
    pub segment: PathBuf,
    pub chunks: u64,
    pub records: u64,
    /// Bytes at the end of the file that a write did not finish (cut short by the end of the
    /// file: module header), from `torn_tail_offset` on.
    pub torn_tail_bytes: u64,
    /// Byte offset where the torn tail starts (the file's length when there is none).
    pub torn_tail_offset: u64,
    /// Byte offset where the good data ends (the end of the last valid chunk).
    pub valid_end: u64,
    /// Damaged stretches (corruption, not a torn tail), in file order.
    pub damaged: Vec<Damage>,
}

/// A damaged stretch of a segment: bytes that hold no valid chunk and are not a torn tail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Damage {
    pub offset: u64,
    pub bytes: u64,
    pub kind: DamageKind,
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

/// The length of the chunk at `pos` if its bytes are all in `data` (a chunk header with its magic,
/// whose declared body fits before the end), valid or not; `None` for anything cut short by the
/// end (a torn write) or without a chunk's magic.
fn whole_chunk_len(data: &[u8], pos: usize) -> Option<usize> {
    let h = data.get(pos..pos.checked_add(CHUNK_HEADER_BYTES)?)?;
    let magic = u32::from_le_bytes([h[0], h[1], h[2], h[3]]);
    let body_len = u32::from_le_bytes([h[8], h[9], h[10], h[11]]) as usize;
    let len = CHUNK_HEADER_BYTES + body_len;
    (magic == CHUNK_MAGIC && body_len <= MAX_CHUNK_BYTES && pos + len <= data.len()).then_some(len)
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
            self.damaged.push(Damage { offset: self.torn_tail_offset, bytes: self.torn_tail_bytes, kind: DamageKind::ClosedTail });
            self.torn_tail_offset += self.torn_tail_bytes;
            self.torn_tail_bytes = 0;
        }
        self
    }

    /// The torn tail in words, naming the file and the offset where it starts; `None` if there is
    /// none.
    pub fn describe_torn_tail(&self) -> Option<String> {
        (self.torn_tail_bytes > 0).then(|| {
            format!(
                "{}: {} bytes from offset {} are a torn tail (a chunk cut short by the end of the file: a write that did not finish, never acknowledged)",
                self.segment.display(),
                self.torn_tail_bytes,
                self.torn_tail_offset
            )
        })
    }
}

/// Reads a segment, calling `each` for every record of every valid chunk in file order. A bad
/// stretch followed by a valid chunk is reported as damage and skipped; one at the end is the
/// torn tail (module header).
pub fn scan_segment(path: &Path, mut each: impl FnMut(StoredRecord<'_>)) -> Result<ScanReport, StoreError> {
    let f = File::open(path).map_err(io_err(path))?;
    let len = f.metadata().map_err(io_err(path))?.len();
    if len == 0 {
        return Ok(ScanReport { segment: path.to_owned(), ..Default::default() });
    }
    // SAFETY: segments are only appended to (by this process's writer, after the scan) or
    // truncated past what was scanned; the map is read-only and dropped before we return.
    let data = unsafe { memmap2::Mmap::map(&f) }.map_err(io_err(path))?;
    if len < 8 && SEGMENT_MAGIC.starts_with(&data[..]) {
        // A roll cut short inside its 8-byte magic: nothing was ever stored here, a torn tail.
        return Ok(ScanReport { segment: path.to_owned(), torn_tail_bytes: len, ..Default::default() });
    }
    let mut report = ScanReport { segment: path.to_owned(), valid_end: 8, ..Default::default() };
    let mut pos = 8usize;
    if len < 8 || &data[..8] != SEGMENT_MAGIC {
        // A damaged magic with our chunks after it is damage like any other; a file with none is
        // not ours.
        let Some(first) = (len >= 8).then(|| next_chunk(&data, 8)).flatten() else {
            return Err(StoreError::NotASegment { path: path.to_owned() });
        };
        tracing::error!(segment = %path.display(), bytes = first, "damaged segment magic; reading on from the first valid chunk");
        report.damaged.push(Damage { offset: 0, bytes: first as u64, kind: DamageKind::Unreadable });
        pos = first;
    }
    while pos < data.len() {
        let Some((count, end)) = chunk_at(&data, pos) else {
            match next_chunk(&data, pos + 1) {
                Some(next) => {
                    tracing::error!(segment = %path.display(), offset = pos, bytes = next - pos, "damaged bytes inside a segment; reading on from the next valid chunk");
                    report.damaged.push(Damage { offset: pos as u64, bytes: (next - pos) as u64, kind: DamageKind::Unreadable });
                    pos = next;
                    continue;
                }
                None => match whole_chunk_len(&data, pos) {
                    // Written whole (and its header's magic last), so not a torn write.
                    Some(bytes) => {
                        tracing::error!(segment = %path.display(), offset = pos, bytes, "a whole chunk fails its CRC check with no valid chunk after it: damage, not a torn tail");
                        report.damaged.push(Damage { offset: pos as u64, bytes: bytes as u64, kind: DamageKind::BadChunk });
                        pos += bytes;
                        continue;
                    }
                    // Cut short by the end of the file: the torn tail.
                    None => break,
                },
            }
        };
        let body_offset = pos + CHUNK_HEADER_BYTES;
        parse_chunk_records(&data[body_offset..end], body_offset as u64, count, &mut each);
        report.chunks += 1;
        report.records += count as u64;
        pos = end;
        report.valid_end = pos as u64;
    }
    report.torn_tail_offset = pos.min(data.len()) as u64;
    report.torn_tail_bytes = len - report.torn_tail_offset;
    Ok(report)
}

/// Appends records to a dataset's newest segment.
///
/// A chunk is written as its records come: its place in the file starts with a placeholder header
/// (zeros, never a valid chunk), the records follow (gathered into writes of about a MiB), and [`DatasetWriter::write_chunk`] puts the real
/// header (count, length, CRC) in the placeholder's place, its magic last. Until then the chunk
/// reads as a torn tail (no magic), which the next open truncates: a record counts as stored only
/// once its chunk is whole.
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
    /// Opens the dataset folder for appending, truncating a torn tail of its last segment (a chunk
    /// cut short by the end of the file); a last segment with damage anywhere (a whole last chunk
    /// that fails its CRC included) is refused ([`StoreError::Damaged`]), and so is a break in the
    /// segments' sequence ([`StoreError::OutOfSequence`]).
    pub fn open(dir: &Path, chunk_records: u32, fsync: FsyncPolicy) -> Result<(Self, ScanReport), StoreError> {
        Self::open_with(dir, chunk_records, fsync, false)
    }

    /// [`DatasetWriter::open`]; with `new_segment_on_damage` a damaged last segment, or one that
    /// follows a break in the sequence, is left as it is and appending goes into a new segment
    /// (numbered after it); a break earlier in the sequence is logged and passed over.
    pub fn open_with(dir: &Path, chunk_records: u32, fsync: FsyncPolicy, new_segment_on_damage: bool) -> Result<(Self, ScanReport), StoreError> {
        fs::create_dir_all(dir).map_err(io_err(dir))?;
        let listed = segment_files(dir)?;
        let gaps = listed.gaps();
        if let Some(gap) = gaps.first() {
            if !new_segment_on_damage {
                return Err(gap.error());
            }
            for gap in &gaps {
                tracing::error!(segment = %gap.path.display(), detail = %gap_detail(gap.missing_from, gap.number), "reading on past a break in the segments' sequence (buffer.on_damage = new_segment)");
            }
        }
        let (index, mut report, records) = match listed.files.last() {
            Some((index, last)) => {
                let mut records = Vec::new();
                let report = scan_segment(last, |r| records.extend(r.as_written(*index)))?;
                (*index, report, records)
            }
            None => (0, ScanReport::default(), Vec::new()),
        };
        if let Some(gap) = gaps.last().filter(|g| g.number == index) {
            report.damaged.insert(0, gap.as_damage());
        }
        let (index, report, records) = if report.damaged.is_empty() {
            (index, report, records)
        } else {
            let damaged = segment_path(dir, index);
            if !new_segment_on_damage {
                return Err(StoreError::Damaged { path: damaged, detail: describe_damage(&report.damaged) });
            }
            tracing::warn!(segment = %damaged.display(), damage = %describe_damage(&report.damaged), "damaged segment kept as it is; appending into a new segment");
            let next = index.checked_add(1).ok_or_else(|| StoreError::OutOfSequence {
                path: damaged.clone(),
                detail: "the last segment number there is: no new segment can follow it".into(),
            })?;
            (next, ScanReport::default(), Vec::new())
        };
        let path = segment_path(dir, index);
        let mut file = OpenOptions::new().create(true).read(true).write(true).truncate(false).open(&path).map_err(io_err(&path))?;
        let mut file_len = report.valid_end;
        if report.torn_tail_bytes > 0 {
            debug_assert_eq!(report.torn_tail_offset, file_len, "no damage: the torn tail starts where the valid chunks end");
            tracing::warn!(
                segment = %path.display(),
                offset = report.torn_tail_offset,
                bytes = report.torn_tail_bytes,
                "truncating a torn tail (a chunk cut short by the end of the file: a write that did not finish, never acknowledged)"
            );
        }
        if file_len == 0 {
            // Empty, or a roll cut short inside the magic: the magic is written anew.
            file.set_len(0).map_err(io_err(&path))?;
            file.write_all(SEGMENT_MAGIC).map_err(io_err(&path))?;
            file_len = SEGMENT_MAGIC.len() as u64;
        } else if report.torn_tail_bytes > 0 {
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
            // Nothing of the chunk reached the file yet: header and records go in one write (one
            // that stops part way leaves a header whose declared length runs past the end: torn).
            self.gathered[..CHUNK_HEADER_BYTES].copy_from_slice(&header);
            self.write_gathered()?;
        } else {
            self.write_gathered()?;
            // The body is in the file: the header goes over the placeholder, its magic last, so a
            // write that stops part way (a kill between two pages) leaves no magic, a torn tail,
            // never a whole chunk that fails its CRC (which is damage).
            use std::os::unix::fs::FileExt;
            let written = self.file.write_all_at(&header[4..], start + 4).and_then(|_| self.file.write_all_at(&header[..4], start));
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
        assert_eq!(report.damaged, vec![Damage { offset: at, bytes: 16 + 8 + 40 + 4, kind: DamageKind::Unreadable }]);
        let _ = fs::remove_dir_all(&dir);
    }

    const ONE_RECORD_CHUNK: u64 = 16 + 8 + 40 + 4;

    #[test]
    fn a_whole_last_chunk_that_fails_its_crc_is_damage_refused_or_passed_over_into_a_new_segment_and_never_cut() {
        let (dir, seg, at) = three_chunks_one_flipped("crclast", 2);
        let before = fs::read(&seg).unwrap();
        assert_eq!(before.len() as u64, at + ONE_RECORD_CHUNK, "the bad chunk is the last, and all its bytes are there");
        let mut seqs = Vec::new();
        let report = scan_segment(&seg, |r| seqs.push(r.header.seq)).unwrap();
        assert_eq!((seqs, report.chunks, report.valid_end), (vec![0, 1], 2, at));
        assert_eq!(report.damaged, vec![Damage { offset: at, bytes: ONE_RECORD_CHUNK, kind: DamageKind::BadChunk }]);
        assert_eq!((report.torn_tail_bytes, report.torn_tail_offset, report.describe_torn_tail()), (0, before.len() as u64, None), "not a torn tail");
        // The index of the dataset sees it too (the server refuses a dataset with damage).
        let (_, damaged, _) = crate::index::Index::load_checked(&dir).unwrap();
        assert_eq!(damaged, vec![(seg.clone(), report.damaged.clone())]);
        // By default the dataset is refused, naming the file and the offset; nothing is cut.
        let err = DatasetWriter::open(&dir, 1, FsyncPolicy::Chunk).err().expect("refused");
        assert!(matches!(err, StoreError::Damaged { .. }), "{err}");
        let err = err.to_string();
        assert!(
            err.contains(&seg.display().to_string()) && err.contains(&format!("offset {at}")) && err.contains("not a torn write") && err.contains("on_damage"),
            "{err}"
        );
        assert_eq!(fs::read(&seg).unwrap(), before, "nothing truncated");
        // Told to, the writer appends into a new segment and keeps the damaged one byte for byte.
        let (mut w, report) = DatasetWriter::open_with(&dir, 1, FsyncPolicy::Chunk, true).unwrap();
        assert_eq!(report.torn_tail_bytes, 0);
        w.append(0, 0, &header(3, 4), &[1, 2, 3, 4]).unwrap();
        w.write_chunk(true).unwrap();
        drop(w);
        assert_eq!(fs::read(&seg).unwrap(), before, "the damaged file is kept as it is");
        assert_eq!(segments(&dir).unwrap().len(), 2);
        assert_eq!(read_all(&dir).iter().map(|r| r.1).collect::<Vec<_>>(), vec![0, 1, 3]);
        // A closed segment now: still damage, at the same place.
        let (_, damaged, _) = crate::index::Index::load_checked(&dir).unwrap();
        assert_eq!(damaged, vec![(seg.clone(), vec![Damage { offset: at, bytes: ONE_RECORD_CHUNK, kind: DamageKind::BadChunk }])]);
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn only_a_chunk_cut_short_by_the_end_of_the_file_is_a_torn_tail_named_by_file_and_offset() {
        type Cut = (&'static str, fn(&mut Vec<u8>, usize));
        let cuts: [Cut; 4] = [
            ("the body cut short", |b, _| b.truncate(b.len() - 3)),
            ("the header cut short", |b, at| b.truncate(at + 10)),
            ("the declared length past the end", |b, at| b[at + 8] = b[at + 8].wrapping_add(1)),
            // The writer writes a header over the placeholder magic last: a write that stopped
            // between the two left the rest of the header but no magic.
            ("no magic yet", |b, at| b[at..at + 4].fill(0)),
        ];
        for (what, cut) in cuts {
            let (dir, seg, at) = three_chunks_one_flipped("cut", 0);
            // Chunk 0's flip undone: the file is clean but for what `cut` does to the last chunk.
            let mut bytes = fs::read(&seg).unwrap();
            bytes[8 + 16 + 10] ^= 0x10;
            let last = at as usize + 2 * ONE_RECORD_CHUNK as usize;
            cut(&mut bytes, last);
            fs::write(&seg, &bytes).unwrap();
            let report = scan_segment(&seg, |_| {}).unwrap();
            assert!(report.damaged.is_empty(), "{what}: {report:?}");
            assert_eq!((report.records, report.torn_tail_offset, report.torn_tail_bytes), (2, last as u64, (bytes.len() - last) as u64), "{what}");
            let said = report.describe_torn_tail().expect("a torn tail");
            assert!(said.contains(&seg.display().to_string()) && said.contains(&format!("offset {last}")), "{what}: {said}");
            // Opening for append cuts it, and appending goes on in the same segment.
            let (mut w, opened) = DatasetWriter::open(&dir, 1, FsyncPolicy::Chunk).unwrap();
            assert_eq!((opened.segment.clone(), opened.torn_tail_offset), (seg.clone(), last as u64), "{what}");
            assert_eq!(fs::metadata(&seg).unwrap().len(), last as u64, "{what}: cut where the torn tail starts");
            w.append(0, 0, &header(2, 4), &[1, 2, 3, 4]).unwrap();
            w.write_chunk(true).unwrap();
            drop(w);
            assert_eq!(read_all(&dir).iter().map(|r| r.1).collect::<Vec<_>>(), vec![0, 1, 2], "{what}");
            assert_eq!(segments(&dir).unwrap().len(), 1, "{what}");
            let _ = fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn a_torn_tail_of_a_closed_segment_is_damage_at_the_offset_where_it_starts() {
        let (dir, seg, at) = three_chunks_one_flipped("closedtail", 2);
        let mut bytes = fs::read(&seg).unwrap();
        bytes.truncate(bytes.len() - 5);
        fs::write(&seg, &bytes).unwrap();
        let report = scan_segment(&seg, |_| {}).unwrap();
        assert_eq!((report.torn_tail_offset, report.torn_tail_bytes), (at, ONE_RECORD_CHUNK - 5));
        let closed = report.of_closed_segment();
        assert_eq!((closed.torn_tail_bytes, closed.describe_torn_tail()), (0, None));
        assert_eq!(closed.damaged, vec![Damage { offset: at, bytes: ONE_RECORD_CHUNK - 5, kind: DamageKind::ClosedTail }]);
        assert!(describe_damage(&closed.damaged).contains(&format!("offset {at}")));
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn segment_names_parse_only_as_the_writer_writes_them() {
        assert_eq!(segment_number("segment-000000.tds"), Some(0));
        assert_eq!(segment_number("segment-999999.tds"), Some(999_999));
        assert_eq!(segment_number("segment-1000000.tds"), Some(1_000_000));
        assert_eq!(segment_number(&segment_name(u32::MAX)), Some(u32::MAX));
        for bad in
            ["segment-12.tds", "segment-0000001.tds", "segment-+00001.tds", "segment-abcdef.tds", "segment-4294967296.tds", "segment-000001.TDS", "x.tds"]
        {
            assert_eq!(segment_number(bad), None, "{bad}");
        }
    }

    /// A step of slot 0 (the index skips records that are not steps).
    fn step() -> Vec<u8> {
        use proto::wire::{encode_step, ActionKind, ObsKind, StepMeta};
        let meta = StepMeta {
            lease_id: 0,
            episode: 0,
            step_in_episode: 0,
            slot: 0,
            reward: 0.0,
            discount: 1.0,
            flags: 0,
            obs_kind: ObsKind::F32Vector,
            action_kind: ActionKind::Discrete,
            obs_len: 4,
            action_len: 1,
        };
        let mut payload = vec![0u8; meta.payload_len()];
        encode_step(&meta, &[0u8; 4], &[1.0], &mut payload).unwrap();
        payload
    }

    /// Appends steps `seqs` one per chunk, one chunk per segment.
    fn append_one_per_segment(w: &mut DatasetWriter, seqs: std::ops::Range<u64>) {
        w.set_segment_bytes(8);
        let payload = step();
        for i in seqs {
            w.append(0, 0, &header(i, payload.len()), &payload).unwrap();
            w.write_chunk(false).unwrap();
        }
    }

    /// Writes steps `0..n`, one chunk per segment.
    fn one_chunk_segments(dir: &Path, n: u64) {
        let (mut w, _) = DatasetWriter::open(dir, 1, FsyncPolicy::Never).unwrap();
        append_one_per_segment(&mut w, 0..n);
    }

    #[test]
    fn segments_are_read_in_the_order_of_their_numbers_and_a_stray_far_from_them_is_refused() {
        let dir = tmpdir("stray");
        one_chunk_segments(&dir, 3);
        assert_eq!(segments(&dir).unwrap(), (0..3).map(|i| segment_path(&dir, i)).collect::<Vec<_>>());
        // A stray empty segment far from the others.
        let stray = segment_path(&dir, 999_999);
        fs::write(&stray, b"").unwrap();
        let listing =
            |dir: &Path| fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect::<std::collections::BTreeSet<_>>();
        let before = listing(&dir);
        let gaps = segment_files(&dir).unwrap().gaps();
        assert_eq!(gaps, vec![SegmentGap { path: stray.clone(), number: 999_999, missing_from: 3 }]);
        for err in [gaps[0].error(), DatasetWriter::open(&dir, 1, FsyncPolicy::Never).err().expect("refused")] {
            assert!(matches!(err, StoreError::OutOfSequence { .. }), "{err}");
            let err = err.to_string();
            assert!(
                err.contains(&stray.display().to_string()) && err.contains("segment-000003.tds to segment-999998.tds") && err.contains("move it out"),
                "{err}"
            );
        }
        assert_eq!((listing(&dir), fs::metadata(&stray).unwrap().len()), (before, 0), "nothing written");
        // The server's index reads on past it, as damage of the stray (refused by default).
        let (index, damaged, _) = crate::index::Index::load_checked(&dir).unwrap();
        assert_eq!(index.len, 3);
        assert_eq!(damaged, vec![(stray.clone(), vec![Damage { offset: 0, bytes: 0, kind: DamageKind::AfterGap { missing_from: 3, number: 999_999 } }])]);
        // Told to go on, the writer appends into a new segment after the stray, which is kept;
        // segment-1000000 sorts before segment-999999 as a name, not as a number.
        let (mut w, _) = DatasetWriter::open_with(&dir, 1, FsyncPolicy::Never, true).unwrap();
        append_one_per_segment(&mut w, 3..5);
        drop(w);
        assert_eq!(fs::metadata(&stray).unwrap().len(), 0, "the stray is kept as it is");
        let numbers: Vec<u32> = segment_files(&dir).unwrap().files.iter().map(|f| f.0).collect();
        assert_eq!(numbers, vec![0, 1, 2, 999_999, 1_000_000, 1_000_001]);
        let mut seqs = Vec::new();
        for (_, seg) in segment_files(&dir).unwrap().files {
            scan_segment(&seg, |r| seqs.push(r.header.seq)).unwrap();
        }
        assert_eq!(seqs, vec![0, 1, 2, 3, 4], "read in the order they were written");
        let (index, damaged, _) = crate::index::Index::load_checked(&dir).unwrap();
        assert_eq!((index.len, damaged.len()), (5, 1));
        assert_eq!((0..index.stream_len(0)).map(|p| index.seq(0, p)).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
        // The newest segment no longer follows the break: the next writer goes on in it.
        let (mut w, _) = DatasetWriter::open_with(&dir, 1, FsyncPolicy::Never, true).unwrap();
        w.append(0, 0, &header(5, 1), &[5]).unwrap();
        w.write_chunk(true).unwrap();
        drop(w);
        assert_eq!(fs::metadata(&stray).unwrap().len(), 0);
        assert_eq!(segment_files(&dir).unwrap().files.len(), 6, "no segment added");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_missing_segment_is_a_break_in_the_sequence_named_by_the_segment_after_it() {
        for gone in [0u32, 1] {
            let dir = tmpdir(&format!("gone{gone}"));
            one_chunk_segments(&dir, 4);
            fs::remove_file(segment_path(&dir, gone)).unwrap();
            let after = segment_path(&dir, gone + 1);
            let err = DatasetWriter::open(&dir, 1, FsyncPolicy::Never).err().expect("refused").to_string();
            assert!(err.contains(&after.display().to_string()) && err.contains(&format!("segment-{gone:06}.tds is missing")), "{err}");
            assert_eq!(segments(&dir).unwrap().len(), 3, "listed in order, the break passed over");
            let (index, damaged, _) = crate::index::Index::load_checked(&dir).unwrap();
            assert_eq!(index.len, 3);
            assert_eq!(damaged, vec![(after, vec![Damage { offset: 0, bytes: 0, kind: DamageKind::AfterGap { missing_from: gone, number: gone + 1 } }])]);
            // Told to go on, appending continues in the newest segment (it does not follow the break).
            let (mut w, _) = DatasetWriter::open_with(&dir, 1, FsyncPolicy::Never, true).unwrap();
            w.append(0, 0, &header(4, 1), &[4]).unwrap();
            w.write_chunk(true).unwrap();
            drop(w);
            assert_eq!(segment_files(&dir).unwrap().files.last().map(|f| f.0), Some(3));
            let _ = fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn a_roll_cut_inside_the_new_segments_magic_is_a_torn_tail_and_other_short_bytes_are_not_a_segment() {
        for cut in 1..SEGMENT_MAGIC.len() {
            let dir = tmpdir("magiccut");
            one_chunk_segments(&dir, 2);
            let new = segment_path(&dir, 2);
            fs::write(&new, &SEGMENT_MAGIC[..cut]).unwrap();
            let (mut w, report) = DatasetWriter::open(&dir, 1, FsyncPolicy::Never).unwrap();
            assert_eq!((report.torn_tail_bytes, report.valid_end, report.damaged.len()), (cut as u64, 0, 0), "{cut} bytes of the magic");
            let payload = step();
            w.append(0, 0, &header(2, payload.len()), &payload).unwrap();
            w.write_chunk(true).unwrap();
            drop(w);
            assert_eq!(&fs::read(&new).unwrap()[..8], SEGMENT_MAGIC, "the magic written anew");
            assert_eq!(crate::index::Index::load(&dir).unwrap().len, 3, "nothing stored is lost");
            let _ = fs::remove_dir_all(&dir);
        }
        let dir = tmpdir("shortjunk");
        one_chunk_segments(&dir, 2);
        fs::write(segment_path(&dir, 2), b"TDX").unwrap();
        assert!(matches!(DatasetWriter::open(&dir, 1, FsyncPolicy::Never).err(), Some(StoreError::NotASegment { .. })));
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn names_that_look_like_segments_but_do_not_parse_are_refused_naming_them() {
        for bad in ["segment-12.tds", "segment-0000001.tds", "segment-abc.tds", "notes.TDS", "segment-000001.tds.bak", "segment-000001"] {
            let dir = tmpdir("badname");
            one_chunk_segments(&dir, 2);
            let path = dir.join(bad);
            fs::write(&path, SEGMENT_MAGIC).unwrap();
            let errors = [
                segments(&dir).unwrap_err(),
                DatasetWriter::open_with(&dir, 1, FsyncPolicy::Never, true).err().expect("refused"),
                crate::index::Index::load_checked(&dir).expect_err("refused"),
            ];
            for err in errors {
                assert!(matches!(err, StoreError::BadSegmentName { .. }), "{bad}: {err}");
                let err = err.to_string();
                assert!(err.contains(&path.display().to_string()) && err.contains("move it out"), "{bad}: {err}");
            }
            let _ = fs::remove_dir_all(&dir);
        }
        // What else a dataset folder holds is no segment and is left alone.
        let dir = tmpdir("goodnames");
        one_chunk_segments(&dir, 2);
        for other in ["segment-000000.idx", "segment-000001.idx.tmp", "meta.json.tmp", "notes.txt"] {
            fs::write(dir.join(other), b"x").unwrap();
        }
        assert_eq!(segments(&dir).unwrap().len(), 2);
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
