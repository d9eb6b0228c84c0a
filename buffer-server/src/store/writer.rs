//! Appending records to a dataset: chunks written as their records come, segments rolled over,
//! and opening for append (a torn tail cut, damage refused or passed over into a new segment).
use std::fs::{self, File, OpenOptions};
use std::io::{self, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use proto::config::FsyncPolicy;
use proto::wire::{FrameHeader, StepView, FRAME_HEADER_BYTES};

use super::damage::gap_detail;
use super::{describe_damage, io_err, scan_segment, segment_files, segment_path, sync_dir, ScanReport, SegmentFiles, SegmentGap, StoreError};
use super::{CHUNK_HEADER_BYTES, CHUNK_MAGIC, RECORD_PREFIX_BYTES, SEGMENT_MAGIC};
use crate::record::{FrameLoc, WrittenRecord};
use crate::segment_index::IndexFile;

/// Segments roll over at this size.
const SEGMENT_BYTES: u64 = 256 << 20;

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

/// The breaks in the segments' sequence ([`SegmentFiles::gaps`]): the first refused, or with
/// `new_segment_on_damage` each logged and passed over.
fn check_gaps(listed: &SegmentFiles, new_segment_on_damage: bool) -> Result<Vec<SegmentGap>, StoreError> {
    let gaps = listed.gaps();
    if let Some(gap) = gaps.first() {
        if !new_segment_on_damage {
            return Err(gap.error());
        }
        for gap in &gaps {
            tracing::error!(segment = %gap.path.display(), detail = %gap_detail(gap.missing_from, gap.number), "reading on past a break in the segments' sequence (buffer.on_damage = new_segment)");
        }
    }
    Ok(gaps)
}

/// The newest segment's number, its scan and the records it holds (segment 0, empty, when there is
/// none); a break in the sequence just before it is the first of its damage.
fn scan_newest(listed: &SegmentFiles, gaps: &[SegmentGap]) -> Result<(u32, ScanReport, Vec<WrittenRecord>), StoreError> {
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
    Ok((index, report, records))
}

/// The number of the segment to append into when the newest, `index`, is damaged (`report`):
/// refused unless `new_segment_on_damage`, else the next number (the damaged file is kept as it is).
fn past_damage(dir: &Path, index: u32, report: &ScanReport, new_segment_on_damage: bool) -> Result<u32, StoreError> {
    let damaged = segment_path(dir, index);
    if !new_segment_on_damage {
        return Err(StoreError::Damaged { path: damaged, detail: describe_damage(&report.damaged) });
    }
    tracing::warn!(segment = %damaged.display(), damage = %describe_damage(&report.damaged), "damaged segment kept as it is; appending into a new segment");
    index
        .checked_add(1)
        .ok_or_else(|| StoreError::OutOfSequence { path: damaged.clone(), detail: "the last segment number there is: no new segment can follow it".into() })
}

/// Opens the segment `path` for appending after the valid chunks its scan (`report`) found: a torn
/// tail is truncated (and the truncation synced), an empty segment gets its magic; returns the
/// file, positioned at its end, and its length.
fn open_for_append(path: &Path, report: &ScanReport) -> Result<(File, u64), StoreError> {
    let mut file = OpenOptions::new().create(true).read(true).write(true).truncate(false).open(path).map_err(io_err(path))?;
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
        file.set_len(0).map_err(io_err(path))?;
        file.write_all(SEGMENT_MAGIC).map_err(io_err(path))?;
        file_len = SEGMENT_MAGIC.len() as u64;
    } else if report.torn_tail_bytes > 0 {
        file.set_len(file_len).map_err(io_err(path))?;
        file.sync_all().map_err(io_err(path))?;
    }
    file.seek(SeekFrom::Start(file_len)).map_err(io_err(path))?;
    Ok((file, file_len))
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
        let gaps = check_gaps(&listed, new_segment_on_damage)?;
        let (index, report, records) = scan_newest(&listed, &gaps)?;
        let (index, report, records) = if report.damaged.is_empty() {
            (index, report, records)
        } else {
            (past_damage(dir, index, &report, new_segment_on_damage)?, ScanReport::default(), Vec::new())
        };
        let path = segment_path(dir, index);
        let (file, file_len) = open_for_append(&path, &report)?;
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
