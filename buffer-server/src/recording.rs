//! Batch recordings: for every train step `i` of an Active learner, the windows its batch was
//! cut from, so `replay(recording, i)` can cut the byte-identical batch again, live or later.
//!
//! `<run_dir>/recordings/<name>.rec`: `b"TDREC\0v1"`, then one fixed-size entry per batch:
//! `index u64 | rows u32 | length u32 | rows × (source u16 | part u16 | slot u32 | first seq u64) | crc32 u32`
//! (CRC over the entry before it; `part` 0: the base dataset, 1: the overlay of a `with_overlay`
//! view). `<name>.json` holds the dataset, view and shape. Windows are stored by sequence number,
//! which stays valid however the dataset index is rebuilt and whatever has been evicted since.
//!
//! Each entry is written in one append and synced before the batch counts as recorded, so a write
//! that did not finish leaves only an entry cut short by the end of the file: that is the torn
//! tail, dropped (and cut) when the recording is loaded. An entry whose bytes are all there but
//! that fails its checksum is damage, the last entry included: it is reported naming the file,
//! the entry and its offset ([`Recording::damage`]), a replay of it fails with that message, and
//! the file is never cut or appended to.
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::store::StoreError;

const MAGIC: &[u8; 8] = b"TDREC\0v1";

/// What a recording is of.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordingMeta {
    pub name: String,
    pub dataset: String,
    pub view: String,
    pub batch_size: u32,
    pub batch_length: u32,
    /// The learner that recorded it.
    pub learner: String,
    /// Drawn when the recording is created; every entry's checksum covers it, so entries of
    /// another recording (a `.rec` replaced or copied from another run) fail their check. Absent
    /// in recordings written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<u64>,
}

/// One window of a recorded batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordedWindow {
    /// Whether the window lies in the overlay dataset of the recording's view.
    pub overlay: bool,
    pub source: u16,
    pub slot: u32,
    pub first_seq: u64,
}

pub struct Recording {
    pub meta: RecordingMeta,
    path: PathBuf,
    file: File,
    /// The entries before any damage.
    pub entries: Vec<Vec<RecordedWindow>>,
    /// Where the file is damaged (a whole entry that fails its check, the last one included), if
    /// it is: batches from `entries.len()` on cannot be replayed, and nothing is appended or cut.
    pub damage: Option<String>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io { path: path.to_owned(), source }
}

fn entry_bytes(rows: u32) -> usize {
    16 + 16 * rows as usize + 4
}

/// The checksum of an entry's bytes before it: over the recording's id, then the bytes.
fn entry_crc(id: Option<u64>, body: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    if let Some(id) = id {
        h.update(&id.to_le_bytes());
    }
    h.update(body);
    h.finalize()
}

impl Recording {
    /// Opens `name` under `dir`, creating it with `meta` if it does not exist. An existing
    /// recording must have the same dataset, view and shape.
    pub fn open(dir: &Path, mut meta: RecordingMeta) -> Result<Self, StoreError> {
        fs::create_dir_all(dir).map_err(io(dir))?;
        let path = dir.join(format!("{}.rec", meta.name));
        let meta_path = dir.join(format!("{}.json", meta.name));
        if let Ok(text) = fs::read(&meta_path) {
            let existing: RecordingMeta = serde_json::from_slice(&text)
                .map_err(|e| StoreError::Meta { path: meta_path.clone(), detail: format!("unreadable recording metadata: {e}") })?;
            if (existing.dataset.as_str(), existing.view.as_str(), existing.batch_size, existing.batch_length)
                != (meta.dataset.as_str(), meta.view.as_str(), meta.batch_size, meta.batch_length)
            {
                return Err(StoreError::Meta {
                    path: meta_path,
                    detail: format!("recording {:?} holds {existing:?}; the request asks for {meta:?}: use another recording name", meta.name),
                });
            }
            return Self::load(dir, &meta.name);
        }
        meta.id = Some(proto::transport::random_u64());
        fs::write(&meta_path, serde_json::to_vec_pretty(&meta).expect("meta serialises")).map_err(io(&meta_path))?;
        let mut file = File::create(&path).map_err(io(&path))?;
        file.write_all(MAGIC).and_then(|_| file.sync_all()).map_err(io(&path))?;
        Ok(Self { meta, path, file, entries: Vec::new(), damage: None })
    }

    /// Loads an existing recording (for replay), dropping a torn tail: an incomplete last entry
    /// (cut short by the end of the file), which is all a write that did not finish leaves. An
    /// entry whose bytes are all there but that fails its checksum (or holds another index) is
    /// damage, wherever it is, the last one included (each entry is synced as it is appended):
    /// [`Recording::damage`] names the file, the entry and its offset, the entries before it
    /// replay, and nothing is truncated or appended.
    pub fn load(dir: &Path, name: &str) -> Result<Self, StoreError> {
        let path = dir.join(format!("{name}.rec"));
        let meta_path = dir.join(format!("{name}.json"));
        let text = fs::read(&meta_path).map_err(io(&meta_path))?;
        let meta: RecordingMeta =
            serde_json::from_slice(&text).map_err(|e| StoreError::Meta { path: meta_path.clone(), detail: format!("unreadable recording metadata: {e}") })?;
        let bytes = fs::read(&path).map_err(io(&path))?;
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            return Err(StoreError::Meta { path, detail: "not a tandem recording (bad magic)".into() });
        }
        let size = entry_bytes(meta.batch_size);
        let mut entries = Vec::new();
        let mut pos = MAGIC.len();
        // What is wrong with the whole entry at `at` if it is not entry `i`.
        let fault = |at: usize, i: usize| {
            let e = &bytes[at..at + size];
            let crc = u32::from_le_bytes(e[size - 4..].try_into().expect("4 bytes"));
            let index = u64::from_le_bytes(e[0..8].try_into().expect("8 bytes"));
            if entry_crc(meta.id, &e[..size - 4]) != crc {
                Some("fails its checksum".to_owned())
            } else {
                (index != i as u64).then(|| format!("holds index {index}"))
            }
        };
        while pos + size <= bytes.len() {
            if let Some(why) = fault(pos, entries.len()) {
                let at = entries.len();
                let after =
                    (pos + size..).step_by(size).take_while(|a| a + size <= bytes.len()).enumerate().filter(|&(k, a)| fault(a, at + 1 + k).is_none()).count();
                let whole = (bytes.len() - MAGIC.len()) / size;
                let follow = if after > 0 {
                    format!("and {after} valid entries follow")
                } else if at == 0 && whole > 1 && meta.id.is_some() {
                    format!(
                        "and so do all {whole} entries: none is of this recording ({} has id {:016x}), so the file is most likely another run's \
                         (replaced or copied)",
                        meta_path.display(),
                        meta.id.unwrap_or_default()
                    )
                } else {
                    "though all its bytes are there (each entry is synced as it is appended, so this is damage, not a torn write)".to_owned()
                };
                let detail = format!(
                    "recording {}: entry {at} at offset {pos} (bytes {pos}..{}) {why} {follow}: batches 0..{at} replay, batch {at} and later cannot; \
                     restore the file from a backup, or record anew under another name (the file is kept as it is)",
                    path.display(),
                    pos + size,
                );
                tracing::error!(recording = name, %detail, "damaged recording");
                let file = OpenOptions::new().write(true).open(&path).map_err(io(&path))?;
                return Ok(Self { meta, path, file, entries, damage: Some(detail) });
            }
            let e = &bytes[pos..pos + size];
            // A hole (row count 0): a batch the learner got whose entry the server lost.
            let rows = if u32::from_le_bytes(e[8..12].try_into().expect("4 bytes")) == 0 { 0 } else { meta.batch_size as usize };
            let windows = (0..rows)
                .map(|r| {
                    let w = &e[16 + 16 * r..32 + 16 * r];
                    RecordedWindow {
                        overlay: u16::from_le_bytes([w[2], w[3]]) == 1,
                        source: u16::from_le_bytes([w[0], w[1]]),
                        slot: u32::from_le_bytes(w[4..8].try_into().expect("4 bytes")),
                        first_seq: u64::from_le_bytes(w[8..16].try_into().expect("8 bytes")),
                    }
                })
                .collect();
            entries.push(windows);
            pos += size;
        }
        let file = OpenOptions::new().write(true).open(&path).map_err(io(&path))?;
        if pos < bytes.len() {
            // Less than an entry is left: an append that did not finish.
            tracing::warn!(recording = %path.display(), entry = entries.len(), offset = pos, bytes = bytes.len() - pos, "truncating a torn recording tail (an entry cut short by the end of the file)");
            file.set_len(pos as u64).map_err(io(&path))?;
        }
        Ok(Self { meta, path, file, entries, damage: None })
    }

    /// Keeps batches `..at` only: the file as it was is copied to `<name>.rec.from-<at>` first
    /// (nothing recorded is deleted), then cut to `at` entries. Returns the copy's path.
    pub fn set_aside_from(&mut self, at: u64) -> Result<PathBuf, StoreError> {
        if let Some(detail) = &self.damage {
            return Err(StoreError::Meta { path: self.path.clone(), detail: format!("nothing is cut from a damaged recording: {detail}") });
        }
        let name = self.path.file_name().expect("a recording file").to_string_lossy().into_owned();
        let copy = self.path.with_file_name(format!("{name}.from-{at}"));
        fs::copy(&self.path, &copy).map_err(io(&copy))?;
        File::open(&copy).and_then(|f| f.sync_all()).map_err(io(&copy))?;
        let len = MAGIC.len() + at as usize * entry_bytes(self.meta.batch_size);
        self.file.set_len(len as u64).and_then(|_| self.file.sync_data()).map_err(io(&self.path))?;
        self.entries.truncate(at as usize);
        Ok(copy)
    }

    /// Appends a *hole* at batch `entries.len()`: a batch the learner trained on whose entry was
    /// lost (the server stopped between delivering and recording it). Replaying it is an error
    /// that says so; the indices after it stay the learner's update counts.
    pub fn append_hole(&mut self) -> Result<u64, StoreError> {
        self.append(Vec::new())
    }

    /// Appends batch `entries.len()` (empty `windows`: a hole) and makes it durable. Returns its
    /// index.
    pub fn append(&mut self, windows: Vec<RecordedWindow>) -> Result<u64, StoreError> {
        if let Some(detail) = &self.damage {
            return Err(StoreError::Meta { path: self.path.clone(), detail: format!("nothing is appended to a damaged recording: {detail}") });
        }
        let index = self.entries.len() as u64;
        let mut e = Vec::with_capacity(entry_bytes(self.meta.batch_size));
        e.extend_from_slice(&index.to_le_bytes());
        e.extend_from_slice(&(windows.len() as u32).to_le_bytes());
        e.extend_from_slice(&self.meta.batch_length.to_le_bytes());
        for w in &windows {
            e.extend_from_slice(&w.source.to_le_bytes());
            e.extend_from_slice(&(w.overlay as u16).to_le_bytes());
            e.extend_from_slice(&w.slot.to_le_bytes());
            e.extend_from_slice(&w.first_seq.to_le_bytes());
        }
        // Entries are all of one size: a hole is padded.
        e.resize(entry_bytes(self.meta.batch_size) - 4, 0);
        let crc = entry_crc(self.meta.id, &e);
        e.extend_from_slice(&crc.to_le_bytes());
        use std::io::Seek;
        self.file.seek(std::io::SeekFrom::End(0)).map_err(io(&self.path))?;
        self.file.write_all(&e).and_then(|_| self.file.sync_data()).map_err(io(&self.path))?;
        self.entries.push(windows);
        Ok(index)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_survives_reopening_and_a_torn_entry_is_dropped() {
        let dir = std::env::temp_dir().join(format!("tandem-rec-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let meta = RecordingMeta { name: "r".into(), dataset: "d".into(), view: "full".into(), batch_size: 2, batch_length: 4, learner: "a".into(), id: None };
        let w = |s: u64| {
            vec![RecordedWindow { overlay: false, source: 0, slot: 1, first_seq: s }, RecordedWindow { overlay: true, source: 1, slot: 0, first_seq: s + 1 }]
        };
        let mut rec = Recording::open(&dir, meta.clone()).unwrap();
        assert_eq!(rec.append(w(10)).unwrap(), 0);
        assert_eq!(rec.append(w(20)).unwrap(), 1);
        drop(rec);
        let mut f = OpenOptions::new().append(true).open(dir.join("r.rec")).unwrap();
        f.write_all(&[1, 2, 3]).unwrap();
        drop(f);
        let mut rec = Recording::open(&dir, meta.clone()).unwrap();
        assert_eq!(rec.entries, vec![w(10), w(20)]);
        assert_eq!(rec.append(w(30)).unwrap(), 2);
        assert_eq!(Recording::load(&dir, "r").unwrap().entries.len(), 3);
        let other = RecordingMeta { view: "first_half".into(), ..meta };
        assert!(Recording::open(&dir, other).is_err(), "a recording of another view must not be reused");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn another_recordings_file_of_the_same_shape_is_refused_not_replayed() {
        let root = std::env::temp_dir().join(format!("tandem-rec-foreign-{}", std::process::id()));
        let _ = fs::remove_dir_all(&root);
        let meta = RecordingMeta { name: "r".into(), dataset: "d".into(), view: "full".into(), batch_size: 2, batch_length: 4, learner: "a".into(), id: None };
        let w = |s: u64| vec![RecordedWindow { overlay: false, source: 0, slot: 0, first_seq: s }; 2];
        let (ours, theirs) = (root.join("ours"), root.join("theirs"));
        for (dir, from) in [(&ours, 0), (&theirs, 100)] {
            let mut rec = Recording::open(dir, meta.clone()).unwrap();
            for i in 0..4 {
                rec.append(w(from + i)).unwrap();
            }
        }
        assert_ne!(Recording::load(&ours, "r").unwrap().meta.id, Recording::load(&theirs, "r").unwrap().meta.id, "each recording draws its id");
        fs::copy(theirs.join("r.rec"), ours.join("r.rec")).unwrap();
        let rec = Recording::load(&ours, "r").unwrap();
        let damage = rec.damage.clone().expect("refused");
        assert!(rec.entries.is_empty(), "no batch of theirs replays: {:?}", rec.entries);
        assert!(damage.contains("r.rec") && damage.contains("entry 0") && damage.contains("all 4 entries") && damage.contains("another run's"), "{damage}");
        // A recording written before ids existed (no id in its .json) still loads.
        let old = root.join("old");
        let mut rec = Recording::open(&old, meta.clone()).unwrap();
        rec.append(w(1)).unwrap();
        drop(rec);
        let mut json: serde_json::Value = serde_json::from_slice(&fs::read(old.join("r.json")).unwrap()).unwrap();
        json.as_object_mut().unwrap().remove("id");
        fs::write(old.join("r.json"), serde_json::to_vec(&json).unwrap()).unwrap();
        let body = fs::read(old.join("r.rec")).unwrap();
        let size = entry_bytes(2);
        let mut v1 = body[..MAGIC.len() + size - 4].to_vec();
        v1.extend_from_slice(&crc32fast::hash(&body[MAGIC.len()..MAGIC.len() + size - 4]).to_le_bytes());
        fs::write(old.join("r.rec"), &v1).unwrap();
        let rec = Recording::load(&old, "r").unwrap();
        assert_eq!((rec.entries, rec.damage, rec.meta.id), (vec![w(1)], None, None));
        let _ = fs::remove_dir_all(&root);
    }

    #[test]
    fn a_bad_entry_with_valid_ones_after_it_ends_the_replayable_part_naming_it_and_nothing_is_cut() {
        let dir = std::env::temp_dir().join(format!("tandem-rec-bad-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let meta = RecordingMeta { name: "r".into(), dataset: "d".into(), view: "full".into(), batch_size: 2, batch_length: 4, learner: "a".into(), id: None };
        let mut rec = Recording::open(&dir, meta).unwrap();
        for i in 0..5 {
            rec.append(vec![RecordedWindow { overlay: false, source: 0, slot: 0, first_seq: i }; 2]).unwrap();
        }
        drop(rec);
        let path = dir.join("r.rec");
        let good = fs::read(&path).unwrap();
        let size = entry_bytes(2);
        let mut bad = good.clone();
        bad[MAGIC.len() + 2 * size + 20] ^= 1;
        fs::write(&path, &bad).unwrap();
        let mut rec = Recording::load(&dir, "r").unwrap();
        assert_eq!(rec.entries.len(), 2, "the entries before the damage replay");
        let damage = rec.damage.clone().expect("damage is reported");
        assert!(damage.contains("entry 2") && damage.contains("r.rec"), "{damage}");
        let err = rec.append(vec![]).unwrap_err().to_string();
        assert!(err.contains("damaged recording") && err.contains("entry 2"), "{err}");
        drop(rec);
        assert_eq!(fs::read(&path).unwrap(), bad, "nothing cut, nothing appended");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_whole_last_entry_that_fails_its_checksum_is_damage_not_a_torn_tail() {
        let dir = std::env::temp_dir().join(format!("tandem-rec-badlast-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let meta = RecordingMeta { name: "r".into(), dataset: "d".into(), view: "full".into(), batch_size: 2, batch_length: 4, learner: "a".into(), id: None };
        let w = |s: u64| vec![RecordedWindow { overlay: false, source: 0, slot: 0, first_seq: s }; 2];
        let mut rec = Recording::open(&dir, meta.clone()).unwrap();
        for i in 0..5 {
            rec.append(w(i)).unwrap();
        }
        drop(rec);
        let path = dir.join("r.rec");
        let good = fs::read(&path).unwrap();
        let size = entry_bytes(2);
        let at = MAGIC.len() + 4 * size;
        // A flip in the last entry, and the same entry followed by an append cut short.
        let mut flipped = good.clone();
        flipped[at + 20] ^= 1;
        let mut flipped_then_torn = flipped.clone();
        flipped_then_torn.extend_from_slice(&good[at..at + 7]);
        for bad in [flipped, flipped_then_torn] {
            fs::write(&path, &bad).unwrap();
            for mut rec in [Recording::load(&dir, "r").unwrap(), Recording::open(&dir, meta.clone()).unwrap()] {
                assert_eq!(rec.entries, (0..4).map(w).collect::<Vec<_>>(), "the entries before it replay");
                let damage = rec.damage.clone().expect("damage, not a torn tail");
                assert!(damage.contains("r.rec") && damage.contains("entry 4") && damage.contains(&format!("offset {at}")), "{damage}");
                assert!(damage.contains("not a torn write") && damage.contains("batch 4 and later cannot"), "{damage}");
                let err = rec.append(w(5)).unwrap_err().to_string();
                assert!(err.contains("damaged recording") && err.contains("entry 4"), "{err}");
                let err = rec.set_aside_from(2).unwrap_err().to_string();
                assert!(err.contains("damaged recording") && err.contains("entry 4"), "{err}");
            }
            assert_eq!(fs::read(&path).unwrap(), bad, "nothing cut, nothing appended");
            assert!(!dir.join("r.rec.from-2").exists(), "nothing set aside");
        }
        // An entry that holds another index (e.g. one written twice) is damage too.
        let mut twice = good.clone();
        twice.extend_from_slice(&good[at..at + size]);
        fs::write(&path, &twice).unwrap();
        let rec = Recording::load(&dir, "r").unwrap();
        let damage = rec.damage.clone().expect("damage");
        assert!(rec.entries.len() == 5 && damage.contains("entry 5") && damage.contains("holds index 4"), "{damage}");
        // Only an entry cut short by the end of the file is a torn tail: dropped and cut.
        let mut torn = good.clone();
        torn.truncate(at + size - 3);
        fs::write(&path, &torn).unwrap();
        let mut rec = Recording::load(&dir, "r").unwrap();
        assert_eq!((rec.entries.len(), rec.damage.clone()), (4, None));
        assert_eq!(fs::metadata(&path).unwrap().len() as usize, at, "the torn entry is cut");
        assert_eq!(rec.append(w(40)).unwrap(), 4);
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn batches_set_aside_from_an_index_are_copied_first_and_recording_goes_on_from_there() {
        let dir = std::env::temp_dir().join(format!("tandem-rec-aside-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let meta = RecordingMeta { name: "r".into(), dataset: "d".into(), view: "full".into(), batch_size: 1, batch_length: 4, learner: "a".into(), id: None };
        let w = |s: u64| vec![RecordedWindow { overlay: false, source: 0, slot: 0, first_seq: s }];
        let mut rec = Recording::open(&dir, meta).unwrap();
        for i in 0..5 {
            rec.append(w(i)).unwrap();
        }
        let before = fs::read(dir.join("r.rec")).unwrap();
        let copy = rec.set_aside_from(3).unwrap();
        assert_eq!(copy, dir.join("r.rec.from-3"));
        assert_eq!(fs::read(&copy).unwrap(), before, "the copy is the file as it was");
        assert_eq!(rec.entries, vec![w(0), w(1), w(2)]);
        assert_eq!(rec.append(w(30)).unwrap(), 3);
        assert_eq!(Recording::load(&dir, "r").unwrap().entries, vec![w(0), w(1), w(2), w(30)], "on disk too");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_hole_keeps_the_indices_and_reads_back_as_an_empty_entry() {
        let dir = std::env::temp_dir().join(format!("tandem-rec-hole-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let meta = RecordingMeta { name: "r".into(), dataset: "d".into(), view: "full".into(), batch_size: 2, batch_length: 4, learner: "a".into(), id: None };
        let w = |s: u64| vec![RecordedWindow { overlay: false, source: 0, slot: 0, first_seq: s }; 2];
        let mut rec = Recording::open(&dir, meta).unwrap();
        rec.append(w(0)).unwrap();
        assert_eq!(rec.append_hole().unwrap(), 1);
        assert_eq!(rec.append(w(2)).unwrap(), 2);
        assert_eq!(fs::metadata(dir.join("r.rec")).unwrap().len() as usize, MAGIC.len() + 3 * entry_bytes(2), "entries are of one size");
        assert_eq!(Recording::load(&dir, "r").unwrap().entries, vec![w(0), vec![], w(2)]);
        let _ = fs::remove_dir_all(&dir);
    }
}
