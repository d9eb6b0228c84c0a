//! The segment files of a dataset folder, in the order of their numbers, and the breaks in their
//! sequence 0, 1, 2, ….
use std::fs;
use std::path::{Path, PathBuf};

use super::damage::gap_detail;
use super::{io_err, segment_number, Damage, DamageKind, StoreError};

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
/// as damage and [`DatasetWriter::open`](super::DatasetWriter::open) refuses them); a name that looks like a segment but does
/// not parse is refused, naming the file ([`StoreError::BadSegmentName`]).
pub fn segments(dir: &Path) -> Result<Vec<PathBuf>, StoreError> {
    Ok(segment_files(dir)?.paths())
}
