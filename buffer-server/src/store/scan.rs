//! Reading a segment back: every record of every valid chunk in file order, damaged stretches
//! reported and read past, a torn tail told apart from damage (the module header of [`crate::store`]).
use std::fs::File;
use std::path::{Path, PathBuf};

use proto::wire::{FrameHeader, StepView, FRAME_HEADER_BYTES};
use serde::Serialize;

use super::{io_err, Damage, DamageKind, StoreError, CHUNK_HEADER_BYTES, CHUNK_MAGIC, MAX_CHUNK_BYTES, RECORD_PREFIX_BYTES, SEGMENT_MAGIC};
use crate::record::{FrameLoc, WrittenRecord};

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
    /// file: the module header of [`crate::store`]), from `torn_tail_offset` on.
    pub torn_tail_bytes: u64,
    /// Byte offset where the torn tail starts (the file's length when there is none).
    pub torn_tail_offset: u64,
    /// Byte offset where the good data ends (the end of the last valid chunk).
    pub valid_end: u64,
    /// Damaged stretches (corruption, not a torn tail), in file order.
    pub damaged: Vec<Damage>,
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
/// torn tail (the module header of [`crate::store`]).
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
