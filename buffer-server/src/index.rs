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

use crate::segment_index;
use crate::store::{self, FrameLoc, StoreError, WrittenRecord};

#[derive(Debug, Default, Clone, PartialEq)]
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

    /// [`Index::load`], also returning the damaged stretches found, by segment file, and the closed
    /// segments that had to be scanned for want of a usable index file (write theirs with
    /// [`Unindexed::write`] once the dataset is accepted). Segments are read in the order of their
    /// numbers; a break in their sequence is damage of the segment after it
    /// ([`store::DamageKind::AfterGap`]), and the segments on both sides are read. A closed
    /// segment's records come from its index file when that is whole and describes the segment as
    /// it is ([`segment_index`]); the newest segment is always scanned.
    pub fn load_checked(dir: &Path) -> Result<(Self, Vec<SegmentDamage>, Unindexed), StoreError> {
        let mut index = Self::default();
        let mut damaged = Vec::new();
        let mut unindexed = Unindexed::default();
        let listed = store::segment_files(dir)?;
        let gaps = listed.gaps();
        let segments = &listed.files;
        for (i, (segment, seg)) in segments.iter().enumerate() {
            let segment = *segment;
            let mut found: Vec<store::Damage> = gaps.iter().filter(|g| g.number == segment).map(|g| g.as_damage()).collect();
            if !found.is_empty() {
                tracing::error!(segment = %seg.display(), damage = %store::describe_damage(&found), "a break in the segments' sequence");
            }
            let closed = i + 1 < segments.len();
            let indexed = closed.then(|| segment_index::read(seg, segment)).flatten().filter(|records| {
                let matches = matches_segment(seg, records);
                if !matches {
                    tracing::warn!(index = %segment_index::path_of(seg).display(), "the index file does not describe its segment (another dataset's?): scanning the segment instead");
                }
                matches
            });
            if let Some(records) = indexed {
                index.add(&records);
                unindexed.read += 1;
            } else {
                let mut records = Vec::new();
                let report = store::scan_segment(seg, |r| records.extend(r.as_written(segment)))?;
                let report = if closed { report.of_closed_segment() } else { report };
                index.add(&records);
                if !report.damaged.is_empty() {
                    found.extend(report.damaged);
                } else if closed {
                    unindexed.scanned.push((seg.clone(), records));
                }
            }
            if !found.is_empty() {
                damaged.push((seg.clone(), found));
            }
        }
        Ok((index, damaged, unindexed))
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

    /// The first and last stored record of every segment (by offset), over all streams: what a
    /// layout check reads so that every segment file is checked, a replaced one included.
    pub fn segment_ends(&self) -> Vec<(FrameLoc, FrameLoc)> {
        let mut ends: std::collections::BTreeMap<u32, (FrameLoc, FrameLoc)> = std::collections::BTreeMap::new();
        for loc in self.locs.iter().flatten() {
            let e = ends.entry(loc.segment).or_insert((*loc, *loc));
            if loc.offset < e.0.offset {
                e.0 = *loc;
            }
            if loc.offset > e.1.offset {
                e.1 = *loc;
            }
        }
        ends.into_values().collect()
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

/// Closed segments that were scanned because their index file was missing or stale, with their
/// records; and how many index files were read instead.
#[derive(Debug, Default)]
pub struct Unindexed {
    scanned: Vec<(PathBuf, Vec<WrittenRecord>)>,
    pub read: usize,
}

impl Unindexed {
    /// Closed segments scanned for want of an index file.
    pub fn scanned(&self) -> usize {
        self.scanned.len()
    }

    /// Writes the missing index files, so the next open reads them. A file that cannot be written
    /// is logged and skipped: the next open scans its segment again.
    pub fn write(self) {
        for (seg, records) in &self.scanned {
            if let Err(e) = segment_index::write(seg, records) {
                tracing::warn!(segment = %seg.display(), error = %e, "cannot write the segment's index file; the next open scans the segment again");
            }
        }
    }
}

/// Index entries checked against their segment when an index file is used.
const SPOT_CHECKS: usize = 16;

/// Whether the steps at evenly spread entries of an index file (the first and last among them)
/// are the steps the entries name: their slot and per-slot sequence number. An index file copied
/// from another dataset's segment of the same length, with its modification time, fails here.
fn matches_segment(segment: &Path, records: &[WrittenRecord]) -> bool {
    use std::os::unix::fs::FileExt;
    let Ok(file) = File::open(segment) else { return false };
    let n = records.len();
    let picks = (0..SPOT_CHECKS.min(n)).map(|k| if SPOT_CHECKS.min(n) == 1 { 0 } else { k * (n - 1) / (SPOT_CHECKS.min(n) - 1) });
    let mut buf = Vec::new();
    for i in picks {
        let r = &records[i];
        buf.resize(r.loc.len as usize, 0);
        if file.read_exact_at(&mut buf, r.loc.offset).is_err() {
            return false;
        }
        let Ok((header, _, payload)) = decode_frame(&buf) else { return false };
        match StepView::decode(payload) {
            Ok(step) if header.seq == r.seq && step.meta.slot == r.slot => {}
            _ => return false,
        }
    }
    true
}

#[cfg(test)]
fn segment_number(path: &Path) -> Option<u32> {
    store::segment_number(path.file_name()?.to_str()?)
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
    #[error(
        "stored frame at {segment}:{offset} is step {found_seq} of slot {found_slot}, but the dataset's index says step {seq} of slot {slot}: \
         segment-{segment:06}.idx does not describe its segment; delete that file and start the server again (the segment is scanned)"
    )]
    NotIndexed { segment: u32, offset: u64, slot: u32, seq: u64, found_slot: u32, found_seq: u64 },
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

#[cfg(test)]
mod tests {
    use std::fs;

    use super::*;
    use crate::store::DatasetWriter;
    use proto::config::FsyncPolicy;
    use proto::wire::{encode_step, step_flags, ActionKind, FrameHeader, ObsKind, PayloadKind, StepMeta};

    /// A dataset of 2 slots × 40 small steps over several segments, written as the server writes.
    fn dataset(name: &str) -> PathBuf {
        dataset_in_slot_order(name, [0, 1])
    }

    /// [`dataset`] with the slots' steps of each sequence number stored in `order`: another
    /// dataset of the same shape, whose segments have the same lengths.
    fn dataset_in_slot_order(name: &str, order: [u32; 2]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("tandem-index-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let (mut w, _) = DatasetWriter::open(&dir, 4, FsyncPolicy::Never).unwrap();
        w.set_segment_bytes(2000);
        for seq in 0..40u64 {
            for slot in order {
                let meta = StepMeta {
                    lease_id: 0,
                    episode: 0,
                    step_in_episode: seq as u32,
                    slot,
                    reward: 1.0,
                    discount: 1.0,
                    flags: if seq % 10 == 9 { step_flags::IS_LAST } else { 0 },
                    obs_kind: ObsKind::F32Vector,
                    action_kind: ActionKind::Discrete,
                    obs_len: 8,
                    action_len: 1,
                };
                let mut payload = vec![0u8; meta.payload_len()];
                encode_step(&meta, &[0u8; 8], &[1.0], &mut payload).unwrap();
                let mut h = FrameHeader::new(PayloadKind::Step, payload.len() as u32);
                h.seq = seq;
                if w.append(0, slot, &h, &payload).unwrap() {
                    w.write_chunk(false).unwrap();
                }
            }
        }
        w.write_chunk(true).unwrap();
        dir
    }

    /// The index a scan of every segment gives.
    fn scanned(dir: &Path) -> Index {
        let mut index = Index::default();
        for seg in store::segments(dir).unwrap() {
            let n = segment_number(&seg).unwrap();
            let mut records = Vec::new();
            store::scan_segment(&seg, |r| records.extend(r.as_written(n))).unwrap();
            index.add(&records);
        }
        index
    }

    #[test]
    fn closed_segments_are_read_from_their_index_files_and_scanned_when_those_are_missing_or_stale() {
        let dir = dataset("files");
        let segs = store::segments(&dir).unwrap();
        assert!(segs.len() >= 4, "{segs:?}");
        let truth = scanned(&dir);
        assert_eq!((truth.len, truth.episodes), (80, 8));
        let (index, damaged, unindexed) = Index::load_checked(&dir).unwrap();
        assert!(damaged.is_empty());
        assert_eq!((unindexed.read, unindexed.scanned()), (segs.len() - 1, 0), "the writer sealed every closed segment's file");
        assert_eq!(index, truth);

        // A closed segment garbled behind an unchanged length and modification time: the index
        // file's spot checks do not find their steps, so the segment is scanned and its damage found.
        let mid = &segs[1];
        let (bytes, mtime) = (fs::read(mid).unwrap(), fs::metadata(mid).unwrap().modified().unwrap());
        let garbled = [&bytes[..8], &vec![0u8; bytes.len() - 8][..]].concat();
        fs::write(mid, &garbled).unwrap();
        fs::File::options().write(true).open(mid).unwrap().set_modified(mtime).unwrap();
        let (_, damaged, unindexed) = Index::load_checked(&dir).unwrap();
        assert_eq!((damaged.len(), unindexed.scanned()), (1, 0), "garbled under its old stamp: {damaged:?}");

        // Changed for real (new modification time): the index file is stale, the damage is found.
        std::thread::sleep(std::time::Duration::from_millis(20));
        fs::write(mid, &garbled).unwrap();
        let (_, damaged, unindexed) = Index::load_checked(&dir).unwrap();
        assert_eq!((damaged.len(), unindexed.scanned()), (1, 0), "a damaged segment gets no index file");

        // Put back and its index file removed: scanned once, written, read from then on.
        fs::write(mid, &bytes).unwrap();
        fs::remove_file(segment_index::path_of(&segs[2])).unwrap();
        let (index, damaged, unindexed) = Index::load_checked(&dir).unwrap();
        assert!(damaged.is_empty());
        assert_eq!((unindexed.scanned(), index), (2, truth.clone()), "the stale one and the missing one");
        unindexed.write();
        let (index, _, unindexed) = Index::load_checked(&dir).unwrap();
        assert_eq!((unindexed.read, unindexed.scanned(), index), (segs.len() - 1, 0, truth));
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn another_datasets_index_file_under_a_copied_stamp_is_not_trusted_and_a_read_step_is_checked_against_its_entry() {
        let (ours, theirs) = (dataset("ours"), dataset_in_slot_order("theirs", [1, 0]));
        let truth = scanned(&ours);
        let (seg, foreign) = (&store::segments(&ours).unwrap()[1], &store::segments(&theirs).unwrap()[1]);
        assert_eq!(fs::metadata(seg).unwrap().len(), fs::metadata(foreign).unwrap().len(), "the same shape");
        // Their index file over ours, and our segment given their segment's modification time:
        // length and stamp agree, the entries name other slots at every offset.
        fs::copy(segment_index::path_of(foreign), segment_index::path_of(seg)).unwrap();
        let their_mtime = fs::metadata(foreign).unwrap().modified().unwrap();
        fs::File::options().write(true).open(seg).unwrap().set_modified(their_mtime).unwrap();
        assert!(segment_index::read(seg, segment_number(seg).unwrap()).is_some(), "the file itself is whole and its stamp matches");
        let (index, damaged, unindexed) = Index::load_checked(&ours).unwrap();
        assert!(damaged.is_empty());
        assert_eq!((unindexed.scanned(), &index), (1, &truth), "the foreign index file is set aside and the segment scanned");

        // An index that does not describe the segments (here: theirs, read against ours) fails the
        // read of the first step whose slot or sequence number differs, naming the file to delete.
        let wrong = scanned(&theirs);
        let mut maps = SegmentMaps::new(&ours);
        let mut pool = crate::batch::Pool { base: (&wrong, &mut maps), overlay: None };
        let w = crate::sampler::WindowStart { overlay: false, stream: 0, start: 0 };
        let err = pool.step(&w, 0).map(|_| ()).unwrap_err();
        assert!(matches!(err, ReadError::NotIndexed { slot: 1, found_slot: 0, .. }), "{err:?}");
        assert!(err.to_string().contains("segment-000000.idx does not describe its segment; delete that file"), "{err}");
        let mut maps = SegmentMaps::new(&ours);
        let mut pool = crate::batch::Pool { base: (&truth, &mut maps), overlay: None };
        assert!(pool.step(&w, 0).is_ok());
        let _ = fs::remove_dir_all(&ours);
        let _ = fs::remove_dir_all(&theirs);
    }

    #[test]
    fn a_reopened_writer_indexes_the_segment_it_goes_on_with_from_its_first_record() {
        let dir = dataset("reopen");
        let truth = scanned(&dir);
        let last = store::segments(&dir).unwrap().pop().unwrap();
        // The writer goes on in the newest segment and then rolls it: its sealed file must hold
        // the records of the earlier run too.
        let (mut w, _) = DatasetWriter::open(&dir, 4, FsyncPolicy::Never).unwrap();
        w.set_segment_bytes(1);
        let (h, payload) = {
            let (_, mut step) = SegmentMaps::new(&dir).step(truth.loc(0, 0)).map(|(s, v)| (s, v.meta)).unwrap();
            step.slot = 0;
            let mut payload = vec![0u8; step.payload_len()];
            encode_step(&step, &[0u8; 8], &[1.0], &mut payload).unwrap();
            let mut h = FrameHeader::new(PayloadKind::Step, payload.len() as u32);
            h.seq = 40;
            (h, payload)
        };
        w.append(0, 0, &h, &payload).unwrap();
        w.write_chunk(false).unwrap();
        w.append(0, 0, &FrameHeader { seq: 41, ..h }, &payload).unwrap();
        w.write_chunk(true).unwrap();
        drop(w);
        assert!(segment_index::read(&last, segment_number(&last).unwrap()).is_some(), "sealed at the roll");
        let (index, _, unindexed) = Index::load_checked(&dir).unwrap();
        assert_eq!(unindexed.scanned(), 0);
        assert_eq!(index, scanned(&dir));
        assert_eq!(index.len, 82);
        let _ = fs::remove_dir_all(&dir);
    }
}
