//! Where a regime's batches come from (paper App. A.5, Alg. 1):
//!
//! - Active: sampled uniformly from its own dataset and recorded (`record` into the recording
//!   named after the learner);
//! - Passive: sampled from a view of a finished dataset (and, once it collected data of its
//!   own, from `with_overlay:<its dataset>`);
//! - Tandem: batch `i` of the Active's recording at update `i`, byte-identical; its running hash
//!   must equal the Active's after the same update (`batch_hashes.bin`), or the run stops.
use std::path::PathBuf;
use std::time::Duration;

use proto::control::BatchMode;
use proto::regime::View;
use proto::transport::Transport;

use crate::batch::{BatchClient, Fetched};
use crate::folder::HashLog;

/// How long a Tandem learner waits for the Active's hash of a batch it already replayed (the
/// Active writes it right after receiving the batch).
const HASH_WAIT: Duration = Duration::from_secs(60);

pub enum BatchSource {
    Record { dataset: String, recording: String },
    Sample { dataset: String, view: View, overlay: Option<String> },
    Replay { recording: String, dataset: String, hashes: PathBuf },
}

/// A replayed batch whose running hash is not the Active's of that update.
#[derive(Debug, thiserror::Error)]
#[error(
    "Tandem diverged from its Active twin at batch {update} of recording {recording:?}: running batch hash {here:016x} here, {active:016x} in {}; \
     the recording and the Active's training no longer match (was the Active resumed after a crash, or the recording damaged?)",
    hashes.display()
)]
pub struct Diverged {
    pub update: u64,
    pub recording: String,
    pub here: u64,
    pub active: u64,
    pub hashes: std::path::PathBuf,
}

impl BatchSource {
    /// The dataset and view the agent samples from now, as the server names them (also the
    /// training data of the OOD ratio's reference loss).
    pub fn view(&self) -> (String, View) {
        match self {
            BatchSource::Record { dataset, .. } | BatchSource::Replay { dataset, .. } => (dataset.clone(), View::Full),
            BatchSource::Sample { dataset, view, overlay: None } => (dataset.clone(), view.clone()),
            BatchSource::Sample { dataset, overlay: Some(o), .. } => (dataset.clone(), View::WithOverlay { overlay: o.clone() }),
        }
    }

    /// The batch of update `update`; `None` when the server has none yet (train-ratio limiter,
    /// or a Tandem's batch the Active has not recorded yet).
    pub fn fetch(&self, client: &mut BatchClient, transport: &Transport, update: u64, stop: &dyn Fn() -> bool) -> anyhow::Result<Option<Fetched>> {
        let (dataset, view) = self.view();
        let (mode, timeout_ms) = match self {
            BatchSource::Record { recording, .. } => (BatchMode::Record { recording: recording.clone(), at: Some(update) }, 0),
            BatchSource::Sample { .. } => (BatchMode::Sample, 0),
            BatchSource::Replay { recording, .. } => (BatchMode::Replay { recording: recording.clone(), index: update }, 500),
        };
        let Some(fetched) = client.fetch(transport, &dataset, &view, mode, timeout_ms)? else {
            return Ok(None);
        };
        if let BatchSource::Replay { hashes, recording, .. } = self {
            anyhow::ensure!(fetched.index == Some(update), "replay of batch {update} of recording {recording:?} came back as batch {:?}", fetched.index);
            let started = std::time::Instant::now();
            let active = loop {
                if let Some(h) = HashLog::read(hashes, update)? {
                    break h;
                }
                anyhow::ensure!(
                    started.elapsed() < HASH_WAIT && !stop(),
                    "the Active's hash of batch {update} is not in {} after {HASH_WAIT:?}: the Active did not train on the batch it recorded (it crashed after recording it?)",
                    hashes.display()
                );
                std::thread::sleep(Duration::from_millis(5));
            };
            if active != client.running_hash() {
                return Err(Diverged { update, recording: recording.clone(), here: client.running_hash(), active, hashes: hashes.clone() }.into());
            }
        }
        Ok(Some(fetched))
    }
}
