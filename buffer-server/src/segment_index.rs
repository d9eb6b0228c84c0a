//! The persisted index of a closed segment: `segment-NNNNNN.idx` beside `segment-NNNNNN.tds`,
//! so opening a dataset reads a few bytes per step instead of every stored byte.
//!
//! ```text
//! file    : b"TDIDX\0v1" | entry* | trailer
//! entry   : source u16 | is_last u8 | 0 u8 | slot u32 | seq u64 | offset u64 | len u32   (28 B)
//! trailer : b"TDIDXEND" | entries u64 | segment_len u64 | segment_mtime_ns u64 | crc32 u32
//! ```
//!
//! The crc covers every byte before it. An index file is a cache of what a scan of its segment
//! finds: it is used only when it is whole (trailer, count and crc agree) and describes the
//! segment as it is now (same length, same modification time); otherwise the segment is scanned
//! and, if the scan finds no damage, the file is written anew. The writer fills the file of the
//! segment it appends to chunk by chunk and seals it (writes the trailer) when it rolls to the
//! next segment, so a long run leaves every closed segment indexed. Nothing here is ever the
//! only copy of anything: losing an index file costs one scan.
use std::fs::{self, File};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use crate::record::{FrameLoc, WrittenRecord};

const MAGIC: &[u8; 8] = b"TDIDX\0v1";
const TRAILER_MAGIC: &[u8; 8] = b"TDIDXEND";
const ENTRY_BYTES: usize = 28;
const TRAILER_BYTES: usize = 8 + 8 + 8 + 8 + 4;

/// The index file of the segment file `segment`.
pub fn path_of(segment: &Path) -> PathBuf {
    segment.with_extension("idx")
}

/// What an index file records of its segment, to tell whether it still describes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Stamp {
    len: u64,
    mtime_ns: u64,
}

fn stamp(segment: &Path) -> io::Result<Stamp> {
    let m = fs::metadata(segment)?;
    let mtime_ns = m.modified()?.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    Ok(Stamp { len: m.len(), mtime_ns })
}

fn encode_entry(r: &WrittenRecord) -> [u8; ENTRY_BYTES] {
    let mut e = [0u8; ENTRY_BYTES];
    e[0..2].copy_from_slice(&r.source.to_le_bytes());
    e[2] = r.is_last as u8;
    e[4..8].copy_from_slice(&r.slot.to_le_bytes());
    e[8..16].copy_from_slice(&r.seq.to_le_bytes());
    e[16..24].copy_from_slice(&r.loc.offset.to_le_bytes());
    e[24..28].copy_from_slice(&r.loc.len.to_le_bytes());
    e
}

fn decode_entry(e: &[u8], segment: u32) -> WrittenRecord {
    let u32_at = |i: usize| u32::from_le_bytes(e[i..i + 4].try_into().expect("4 bytes"));
    let u64_at = |i: usize| u64::from_le_bytes(e[i..i + 8].try_into().expect("8 bytes"));
    WrittenRecord {
        source: u16::from_le_bytes([e[0], e[1]]),
        is_last: e[2] != 0,
        slot: u32_at(4),
        seq: u64_at(8),
        loc: FrameLoc { segment, offset: u64_at(16), len: u32_at(24) },
    }
}

/// The records of segment number `number` (file `segment`), in file order, from its index file;
/// `None` if there is none, or it is torn, damaged or describes another state of the segment.
pub fn read(segment: &Path, number: u32) -> Option<Vec<WrittenRecord>> {
    let bytes = fs::read(path_of(segment)).ok()?;
    let body_end = bytes.len().checked_sub(TRAILER_BYTES)?;
    if bytes.len() < MAGIC.len() + TRAILER_BYTES || &bytes[..MAGIC.len()] != MAGIC || &bytes[body_end..body_end + 8] != TRAILER_MAGIC {
        return None;
    }
    let t = &bytes[body_end..];
    let u64_at = |i: usize| u64::from_le_bytes(t[i..i + 8].try_into().expect("8 bytes"));
    let (entries, recorded) = (u64_at(8), Stamp { len: u64_at(16), mtime_ns: u64_at(24) });
    let crc = u32::from_le_bytes(t[32..36].try_into().expect("4 bytes"));
    let whole = (body_end - MAGIC.len()) as u64 == entries.checked_mul(ENTRY_BYTES as u64)? && crc32fast::hash(&bytes[..bytes.len() - 4]) == crc;
    if !whole || stamp(segment).ok()? != recorded {
        return None;
    }
    Some(bytes[MAGIC.len()..body_end].chunks_exact(ENTRY_BYTES).map(|e| decode_entry(e, number)).collect())
}

/// Writes the whole index file of `segment` (a temporary file renamed into place).
pub fn write(segment: &Path, records: &[WrittenRecord]) -> io::Result<()> {
    let tmp = path_of(segment).with_extension("idx.tmp");
    let mut w = IndexFile::create_at(&tmp)?;
    w.add(records)?;
    w.seal(segment)?;
    fs::rename(&tmp, path_of(segment))
}

/// An index file being filled while its segment is written.
pub struct IndexFile {
    out: BufWriter<File>,
    crc: crc32fast::Hasher,
    entries: u64,
}

impl IndexFile {
    /// Begins the index file of `segment` (replacing any), holding `records` so far.
    pub fn create(segment: &Path, records: &[WrittenRecord]) -> io::Result<Self> {
        let mut w = Self::create_at(&path_of(segment))?;
        w.add(records)?;
        Ok(w)
    }

    fn create_at(path: &Path) -> io::Result<Self> {
        let mut w = Self { out: BufWriter::with_capacity(64 << 10, File::create(path)?), crc: crc32fast::Hasher::new(), entries: 0 };
        w.put(MAGIC)?;
        Ok(w)
    }

    fn put(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.crc.update(bytes);
        self.out.write_all(bytes)
    }

    /// Adds records just written to the segment, in file order.
    pub fn add(&mut self, records: &[WrittenRecord]) -> io::Result<()> {
        for r in records {
            self.put(&encode_entry(r))?;
        }
        self.entries += records.len() as u64;
        // Written out at once: a later reader of the folder finds the file as far as it goes.
        self.out.flush()
    }

    /// Finishes the file for `segment`, which is complete now (no byte is appended later).
    pub fn seal(mut self, segment: &Path) -> io::Result<()> {
        let s = stamp(segment)?;
        let mut t = Vec::with_capacity(TRAILER_BYTES);
        t.extend_from_slice(TRAILER_MAGIC);
        t.extend_from_slice(&self.entries.to_le_bytes());
        t.extend_from_slice(&s.len.to_le_bytes());
        t.extend_from_slice(&s.mtime_ns.to_le_bytes());
        self.put(&t)?;
        let crc = std::mem::take(&mut self.crc).finalize();
        self.out.write_all(&crc.to_le_bytes())?;
        self.out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(seq: u64) -> WrittenRecord {
        WrittenRecord { source: 1, slot: 2, seq, loc: FrameLoc { segment: 3, offset: 8 + seq * 100, len: 90 }, is_last: seq % 2 == 1 }
    }

    #[test]
    fn an_index_file_is_used_only_while_whole_and_describing_its_segment_as_it_is() {
        let dir = std::env::temp_dir().join(format!("tandem-segidx-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        let seg = dir.join("segment-000003.tds");
        fs::write(&seg, vec![1u8; 500]).unwrap();
        let records: Vec<_> = (0..5).map(rec).collect();
        assert_eq!(read(&seg, 3), None, "no file");
        let mut w = IndexFile::create(&seg, &records[..2]).unwrap();
        w.add(&records[2..]).unwrap();
        assert_eq!(read(&seg, 3), None, "not sealed");
        w.seal(&seg).unwrap();
        assert_eq!(read(&seg, 3), Some(records.clone()));
        // A flipped byte anywhere makes it unusable.
        let good = fs::read(path_of(&seg)).unwrap();
        for at in [0, 9, good.len() / 2, good.len() - 20, good.len() - 1] {
            let mut bad = good.clone();
            bad[at] ^= 1;
            fs::write(path_of(&seg), &bad).unwrap();
            assert_eq!(read(&seg, 3), None, "byte {at} flipped");
        }
        fs::write(path_of(&seg), &good[..good.len() - 3]).unwrap();
        assert_eq!(read(&seg, 3), None, "torn");
        fs::write(path_of(&seg), &good).unwrap();
        assert_eq!(read(&seg, 3), Some(records.clone()));
        // The segment changed after it was indexed: same length, new contents.
        std::thread::sleep(std::time::Duration::from_millis(20));
        fs::write(&seg, vec![2u8; 500]).unwrap();
        assert_eq!(read(&seg, 3), None, "stale");
        write(&seg, &records).unwrap();
        assert_eq!(read(&seg, 3), Some(records));
        assert!(!path_of(&seg).with_extension("idx.tmp").exists());
        let _ = fs::remove_dir_all(&dir);
    }
}
