//! The in-memory index of a dataset: where every stored step lies, per stream, and reading
//! steps back through memory maps of the segment files.
//!
//! A stream is one producer slot `(source, slot)`; its steps are kept in the order they were stored.
//! `global[s][p]` is the insertion index of stream `s`'s `p`-th step in the whole dataset, so views
//! split "by env step" (first/second half) are a binary search per stream. 24 bytes per step.
use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use proto::wire::{decode_frame, DecodeError, StepView};

use crate::store::{self, FrameLoc, StoreError, WrittenRecord};

#[derive(Debug, Default)]
pub struct Index {
    /// `(source, slot)` of each stream.
    pub streams: Vec<(u16, u32)>,
    stream_of: HashMap<(u16, u32), usize>,
    locs: Vec<Vec<FrameLoc>>,
    seqs: Vec<Vec<u64>>,
    global: Vec<Vec<u64>>,
    /// Steps in the dataset.
    pub len: u64,
    /// Steps that end an episode (`is_last`).
    pub episodes: u64,
}

/// A segment file and its damaged stretches.
pub type SegmentDamage = (std::path::PathBuf, Vec<store::Damage>);

impl Index {
    /// Builds the index of the dataset folder `dir` from its segments.
    pub fn load(dir: &Path) -> Result<Self, StoreError> {
        Ok(Self::load_checked(dir)?.0)
    }

    /// [`Index::load`], also returning the damaged stretches found, by segment file.
    pub fn load_checked(dir: &Path) -> Result<(Self, Vec<SegmentDamage>), StoreError> {
        let mut index = Self::default();
        let mut damaged = Vec::new();
        let segments = store::segments(dir)?;
        for (i, seg) in segments.iter().enumerate() {
            let segment = segment_number(seg).unwrap_or(i as u32);
            let mut records = Vec::new();
            let report = store::scan_segment(seg, |r| {
                if let Ok(step) = StepView::decode(r.payload) {
                    records.push(WrittenRecord {
                        source: r.source,
                        slot: step.meta.slot,
                        seq: r.header.seq,
                        loc: FrameLoc { segment, offset: r.frame_offset, len: r.frame_len },
                        is_last: step.meta.is_last(),
                    });
                }
            })?;
            let report = if i + 1 < segments.len() { report.of_closed_segment() } else { report };
            index.add(&records);
            if !report.damaged.is_empty() {
                damaged.push((seg.clone(), report.damaged));
            }
        }
        Ok((index, damaged))
    }

    /// Adds records in the order they were stored.
    pub fn add(&mut self, records: &[WrittenRecord]) {
        for r in records {
            let s = *self.stream_of.entry((r.source, r.slot)).or_insert_with(|| {
                self.streams.push((r.source, r.slot));
                self.locs.push(Vec::new());
                self.seqs.push(Vec::new());
                self.global.push(Vec::new());
                self.streams.len() - 1
            });
            self.locs[s].push(r.loc);
            self.seqs[s].push(r.seq);
            self.global[s].push(self.len);
            self.len += 1;
            self.episodes += r.is_last as u64;
        }
    }

    pub fn stream_len(&self, stream: usize) -> u64 {
        self.locs[stream].len() as u64
    }

    /// Position range of `stream` holding the dataset's insertion indices `[from, to)`.
    pub fn positions_between(&self, stream: usize, from: u64, to: u64) -> (u64, u64) {
        let g = &self.global[stream];
        (g.partition_point(|&x| x < from) as u64, g.partition_point(|&x| x < to) as u64)
    }

    pub fn loc(&self, stream: usize, position: u64) -> FrameLoc {
        self.locs[stream][position as usize]
    }

    pub fn seq(&self, stream: usize, position: u64) -> u64 {
        self.seqs[stream][position as usize]
    }

    /// Position of the step with sequence number `seq` in `stream` (sequence numbers increase).
    pub fn position_of_seq(&self, stream: usize, seq: u64) -> Option<u64> {
        self.seqs[stream].binary_search(&seq).ok().map(|p| p as u64)
    }
}

fn segment_number(path: &Path) -> Option<u32> {
    path.file_stem()?.to_str()?.strip_prefix("segment-")?.parse().ok()
}

/// Memory maps of a dataset's segments, remapped when a segment grew.
#[derive(Debug)]
pub struct SegmentMaps {
    dir: PathBuf,
    maps: HashMap<u32, Mmap>,
}

/// A stored frame could not be read back.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("stored frame at {segment}:{offset} is corrupt: {source}")]
    Corrupt {
        segment: u32,
        offset: u64,
        #[source]
        source: DecodeError,
    },
}

impl SegmentMaps {
    pub fn new(dir: &Path) -> Self {
        Self { dir: dir.to_owned(), maps: HashMap::new() }
    }

    /// The frame bytes (FrameHeader + payload) at `loc`.
    pub fn frame(&mut self, loc: FrameLoc) -> Result<&[u8], ReadError> {
        let end = loc.offset + loc.len as u64;
        let stale = self.maps.get(&loc.segment).is_none_or(|m| (m.len() as u64) < end);
        if stale {
            let path = self.dir.join(format!("segment-{:06}.tds", loc.segment));
            let file = File::open(&path).map_err(|source| StoreError::Io { path: path.clone(), source })?;
            // SAFETY: segments are append-only and never truncated below an indexed frame while the
            // server runs (a torn tail is cut only at open, before indexing), so mapped bytes stay valid.
            let map = unsafe { Mmap::map(&file) }.map_err(|source| StoreError::Io { path, source })?;
            self.maps.insert(loc.segment, map);
        }
        let map = &self.maps[&loc.segment];
        map.get(loc.offset as usize..end as usize).ok_or(ReadError::Corrupt {
            segment: loc.segment,
            offset: loc.offset,
            source: DecodeError::Truncated { what: "stored frame", needed: end as usize, available: map.len() },
        })
    }

    /// The step at `loc`, validated.
    pub fn step(&mut self, loc: FrameLoc) -> Result<(u64, StepView<'_>), ReadError> {
        let bytes = self.frame(loc)?;
        let corrupt = |source| ReadError::Corrupt { segment: loc.segment, offset: loc.offset, source };
        let (header, _, payload) = decode_frame(bytes).map_err(corrupt)?;
        Ok((header.seq, StepView::decode(payload).map_err(corrupt)?))
    }
}
