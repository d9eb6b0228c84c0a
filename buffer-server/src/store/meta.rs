//! A dataset's `meta.json`: loaded and saved atomically, and the keys of its producer slots.
use std::fs::{self, File};
use std::io::{self, Write};
use std::path::Path;

use super::{io_err, StoreError};

pub use proto::files::{DatasetMeta, ProducingRun};

/// The key of a producer slot in [`DatasetMeta::next_seq`].
pub fn slot_key(source: u16, slot: u32) -> String {
    format!("{source}/{slot}")
}

/// The `(source, slot)` of a [`slot_key`]; `None` for any other text.
pub fn parse_slot_key(key: &str) -> Option<(u16, u32)> {
    let (source, slot) = key.split_once('/')?;
    Some((source.parse().ok()?, slot.parse().ok()?))
}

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
