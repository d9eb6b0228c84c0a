//! A learner's run folder `<run_dir>/<id>/` and what other learners read from it.
//!
//! ```text
//! metrics.jsonl       episode, train and eval lines (keys in docs/ARCHITECTURE.md)
//! checkpoint/         the agent and run_state.json, the counters a resumed run continues from
//!                     (one atomic unit, see checkpoint.rs)
//! run.json            what this learner trains on: regime, env specs, dataset, recording, shape
//! init/               the Active's update-0 weights (`--init same` of offline learners)
//! batch_hashes.bin    the Active's running batch hash after each update (u64 LE; Tandem checks)
//! summary.json        written at every stop, removed at start; `finished` is true only at a real
//!                     end (offline learners take a budget only from a finished Active)
//! checkpointed.json   the update and env step of the last checkpoint written: a folder that has
//!                     it but no checkpoint lost its checkpoint (refused, not started over)
//! ```
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use proto::files::{layout, MetricsLine, RunSummary};
pub use proto::files::{Checkpointed, RunInfo};
use serde::Serialize;

/// The paths of one learner folder.
#[derive(Debug, Clone)]
pub struct Folder {
    pub dir: PathBuf,
}

impl Folder {
    pub fn new(dir: PathBuf) -> Self {
        Self { dir }
    }

    pub fn metrics(&self) -> PathBuf {
        self.dir.join(layout::METRICS)
    }
    pub fn checkpoint(&self) -> PathBuf {
        self.dir.join(layout::CHECKPOINT)
    }
    /// Where folders of earlier versions kept the run's counters (now `checkpoint/run_state.json`).
    pub fn state(&self) -> PathBuf {
        self.dir.join("state.json")
    }
    pub fn init(&self) -> PathBuf {
        self.dir.join("init")
    }
    pub fn hashes(&self) -> PathBuf {
        self.dir.join("batch_hashes.bin")
    }
    pub fn summary(&self) -> PathBuf {
        self.dir.join(layout::SUMMARY)
    }
    pub fn run_info(&self) -> PathBuf {
        self.dir.join(layout::RUN_INFO)
    }
    /// The mark of the last checkpoint written ([`Checkpointed`]).
    pub fn checkpointed(&self) -> PathBuf {
        self.dir.join(layout::CHECKPOINTED)
    }

    /// What the mark of the last checkpoint written says, if there is one.
    pub fn last_checkpointed(&self) -> anyhow::Result<Option<Checkpointed>> {
        self.read(layout::CHECKPOINTED)
    }

    /// The JSON file `name` of this folder through its proto type, `None` if there is none.
    fn read<T: serde::de::DeserializeOwned>(&self, name: &str) -> anyhow::Result<Option<T>> {
        proto::files::read_json(&self.dir, name).map_err(anyhow::Error::msg)
    }

    /// The learner's name: the folder's.
    pub fn learner(&self) -> String {
        self.dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
    }

    pub fn write_json(path: &Path, value: &impl Serialize) -> anyhow::Result<()> {
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_vec_pretty(value)?).with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
    }

    /// `run.json` of this folder, waiting up to `wait` for it (an Active started beside this
    /// learner writes it once it has its lease); with no wait, a missing folder is an error at once.
    pub fn wait_run_info(&self, wait: Duration, stop: impl Fn() -> bool) -> anyhow::Result<RunInfo> {
        let path = self.run_info();
        let started = Instant::now();
        if !path.exists() && !wait.is_zero() {
            tracing::info!(path = %path.display(), "waiting for the Active learner to start");
        }
        while !path.exists() {
            anyhow::ensure!(
                self.dir.is_dir() || !wait.is_zero(),
                "{} does not exist: --from-run names the Active learner's folder (<run_dir>/<learner id>)",
                self.dir.display()
            );
            anyhow::ensure!(
                started.elapsed() < wait && !stop(),
                "{} did not appear within {wait:?}: is {} the folder of an Active learner that ran (or runs) with this version?",
                path.display(),
                self.dir.display()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        self.read(layout::RUN_INFO)?.with_context(|| format!("{} went away while it was read", path.display()))
    }

    /// The updates of a learner that reached its end (`summary.json` with `finished`), or `None`
    /// while it runs or after a stop short of its end (a signal, a crash): such a summary is stale
    /// the moment the learner is resumed, so it is never a budget.
    pub fn finished_updates(&self) -> anyhow::Result<Option<u64>> {
        Ok(self.stopped()?.filter(|s| s.finished).map(|s| s.updates))
    }

    /// What `summary.json` says of the last stop, if there is one (a summary of an earlier
    /// version, which wrote one at every stop and no `finished`, reads as not finished).
    pub fn stopped(&self) -> anyhow::Result<Option<RunSummary>> {
        self.read(layout::SUMMARY)
    }
}

/// The Active's running batch hashes, one u64 per update, appended as it trains.
pub struct HashLog {
    file: std::fs::File,
    path: PathBuf,
}

impl HashLog {
    /// Opens the log for appending after `updates` entries (a resumed learner drops entries of
    /// updates its checkpoint does not hold).
    pub fn append_after(path: PathBuf, updates: u64) -> anyhow::Result<Self> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .read(true)
            .write(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        let len = file.metadata()?.len();
        if len > updates * 8 {
            file.set_len(updates * 8)?;
        } else if len < updates * 8 {
            tracing::warn!(path = %path.display(), entries = len / 8, updates, "the batch-hash log is shorter than the checkpoint's updates; a Tandem twin cannot check the missing ones");
            file.set_len(updates * 8)?;
        }
        let mut log = Self { file, path };
        log.file.seek(SeekFrom::End(0))?;
        Ok(log)
    }

    pub fn push(&mut self, hash: u64) -> anyhow::Result<()> {
        self.file.write_all(&hash.to_le_bytes()).with_context(|| format!("cannot append to {}", self.path.display()))
    }

    /// Entry `index` of the log at `path`, if written.
    pub fn read(path: &Path, index: u64) -> anyhow::Result<Option<u64>> {
        let mut f = match std::fs::File::open(path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        if f.metadata()?.len() < (index + 1) * 8 {
            return Ok(None);
        }
        f.seek(SeekFrom::Start(index * 8))?;
        let mut b = [0u8; 8];
        f.read_exact(&mut b)?;
        Ok(Some(u64::from_le_bytes(b)).filter(|&h| h != 0))
    }
}

/// Keeps the metrics lines of `path` that `keep` accepts (and any line that is not one): the file
/// as it was is copied to `<path>.<suffix>` first, when any line goes. Returns how many lines went.
pub fn keep_jsonl(path: &Path, suffix: &str, keep: impl Fn(&MetricsLine) -> bool) -> anyhow::Result<usize> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(0) };
    let (kept, gone): (Vec<&str>, Vec<&str>) = text.lines().filter(|l| !l.trim().is_empty()).partition(|l| serde_json::from_str(l).map_or(true, |v| keep(&v)));
    if gone.is_empty() {
        return Ok(0);
    }
    let copy = path.with_file_name(format!("{}.{suffix}", path.file_name().expect("a file").to_string_lossy()));
    std::fs::copy(path, &copy).with_context(|| format!("cannot copy {} to {}", path.display(), copy.display()))?;
    let tmp = path.with_extension("jsonl.tmp");
    std::fs::write(&tmp, kept.iter().map(|l| format!("{l}\n")).collect::<String>()).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))?;
    Ok(gone.len())
}

/// Appends one line to `metrics.jsonl`.
pub fn append_jsonl(path: &Path, line: &MetricsLine) -> anyhow::Result<()> {
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("cannot append to {}", path.display()))?;
    writeln!(f, "{}", line.to_json())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_that_go_are_kept_in_a_copy_and_the_rest_stays_in_order() {
        let dir = std::env::temp_dir().join(format!("tandem-keep-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.jsonl");
        for i in 0..6 {
            let line = proto::files::TrainLine { env_steps: i, updates: i, seconds: 0.0, means: Default::default() };
            append_jsonl(&path, &MetricsLine::Train(line)).unwrap();
        }
        let before = std::fs::read_to_string(&path).unwrap();
        assert_eq!(keep_jsonl(&path, "after-9", |_| true).unwrap(), 0);
        assert!(!dir.join("metrics.jsonl.after-9").exists(), "nothing goes: no copy");
        assert_eq!(keep_jsonl(&path, "after-3", |l| l.env_steps() <= 3).unwrap(), 2);
        assert_eq!(std::fs::read_to_string(dir.join("metrics.jsonl.after-3")).unwrap(), before);
        let kept: Vec<u64> = MetricsLine::parse_all(&std::fs::read_to_string(&path).unwrap()).iter().map(MetricsLine::env_steps).collect();
        assert_eq!(kept, [0, 1, 2, 3]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
