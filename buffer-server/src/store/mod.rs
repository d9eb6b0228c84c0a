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
//!
//! - `meta`: a dataset's `meta.json` ([`MetaFile`]) and the keys of its producer slots.
//! - `damage`: what a damaged stretch of a segment is ([`Damage`]), in words.
//! - `segments`: the segment files of a dataset folder, and breaks in their sequence ([`SegmentFiles`]).
//! - `scan`: reading a segment back, chunk by chunk, damage told apart from a torn tail ([`scan_segment`]).
//! - `writer`: appending records to a dataset ([`DatasetWriter`]).
use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

mod damage;
mod meta;
mod scan;
mod segments;
#[cfg(test)]
mod tests;
mod writer;

pub use crate::record::{FrameLoc, WrittenRecord};
pub use damage::{describe_damage, Damage, DamageKind};
pub use meta::{parse_slot_key, slot_key, DatasetMeta, MetaFile, ProducingRun};
pub use scan::{scan_segment, ScanReport, StoredRecord};
pub use segments::{segment_files, segments, SegmentFiles, SegmentGap};
pub use writer::DatasetWriter;

const SEGMENT_MAGIC: &[u8; 8] = b"TDSEG\0v1";
const CHUNK_MAGIC: u32 = u32::from_le_bytes(*b"TDCK");
const CHUNK_HEADER_BYTES: usize = 16;
const RECORD_PREFIX_BYTES: usize = 8;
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

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> StoreError + '_ {
    move |source| StoreError::Io { path: path.to_owned(), source }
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
