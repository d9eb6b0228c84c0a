//! Batches from the buffer-server, as tensors.
//!
//! The learner opens its batch stream once (`OpenBatches`, naming the running hash to continue
//! from; again if a restarted server no longer knows it), then asks for one batch at a time
//! (`sample`, `record` into a recording, or `replay` batch i of a recording). The batch arrives as
//! one shared-memory slice laid out per key ([`proto::wire::BatchLayout`]); each key is copied once,
//! straight from the slice, into a tensor of its shape — no parsing per element:
//!
//! - `obs` → `image [B,T,H,W,C]` u8, or `vector [B,T,D]` f32 (little-endian, as stored);
//! - `action [B,T,A]` f32: the action that led to each step (zeros at `is_first`); discrete
//!   actions arrive as the index and become one-hot `[B,T,n]` (zero at `is_first`);
//! - `reward [B,T]` f32; `is_first`, `is_last`, `is_terminal [B,T]` bool.
use std::time::Duration;

use proto::control::{self, ActionSpec, BatchMode, BatchRequest, ErrorCode, ObsSpec, Reply, Request};
use proto::names::services;
use proto::regime::View;
use proto::transport::{ControlClient, StreamOptions, StreamReader, Transport, TransportError};
use proto::wire::{self, BatchView};
use tch::{Device, Kind, Tensor};

use crate::agent::TrainBatch;

const CONTROL_TIMEOUT: Duration = Duration::from_secs(30);

#[derive(Debug, thiserror::Error)]
pub enum BatchError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("the buffer-server sent an unreadable message: {0}")]
    Protocol(#[from] wire::DecodeError),
    #[error("the buffer-server refused the batch request: {code:?}: {message}")]
    Refused { code: ErrorCode, message: String },
    #[error("batch {0}: {1}")]
    Layout(String, String),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// What a run's batches share: their B × T (a request may ask for another, as the evaluation's
/// windows do), the layouts of their keys, and the device their tensors go to.
#[derive(Debug, Clone)]
pub struct BatchShape {
    pub batch_size: u32,
    pub batch_length: u32,
    pub obs: ObsSpec,
    pub action: ActionSpec,
    pub device: Device,
}

impl BatchShape {
    /// The batches of the learner `info` describes, on `device`.
    pub fn of(info: &proto::files::RunInfo, device: Device) -> Self {
        Self { batch_size: info.batch_size, batch_length: info.batch_length, obs: info.obs.clone(), action: info.action.clone(), device }
    }
}

/// One batch: its tensors and what the server said about it.
pub struct Fetched {
    pub batch: TrainBatch,
    /// Train-step index within the recording (record and replay modes).
    pub index: Option<u64>,
    /// Running hash of the batch contents so far, as the server computed it; also checked here.
    pub running_hash: u64,
}

/// The learner's batch stream.
pub struct BatchClient {
    learner: String,
    client: ControlClient,
    reader: StreamReader,
    next_id: u64,
    /// Running hash over the batches this learner received (from its checkpoint's on resume),
    /// compared with the server's at every batch.
    running_hash: u64,
    /// [`proto::names::run_dir_identity`] of the learner's run folder.
    run_dir: String,
    last_not_ready: String,
    shape: BatchShape,
}

impl BatchClient {
    /// Opens the batch stream of `learner` (the transport's process must be
    /// [`services::learner_process`]`(learner)`); the running hash continues from `running_hash`
    /// (`wire::HASH_START` for a fresh learner, its checkpoint's when it resumes), at the server
    /// too. `run_dir` is the learner's run folder (the server refuses another experiment's);
    /// `shape` is what every batch of it is.
    pub fn open(transport: &Transport, learner: &str, running_hash: u64, run_dir: &std::path::Path, shape: BatchShape) -> Result<Self, BatchError> {
        let ns = transport.namespace().clone();
        let client = ControlClient::create(transport, &ns.service(services::BUFFER_CONTROL), services::BUFFER_SERVER_PROCESS)?;
        let run_dir = proto::names::run_dir_identity(run_dir);
        let reader = Self::connect(transport, &client, learner, running_hash, &run_dir)?;
        // From here on the server is known: a restart of it is ridden out, not an error.
        let client = client.fail_without_server(proto::transport::SERVER_RESTART_GRACE);
        Ok(Self { learner: learner.to_owned(), client, reader, next_id: 1, running_hash, run_dir, last_not_ready: String::new(), shape })
    }

    /// `OpenBatches` and a reader of the stream it names.
    fn connect(transport: &Transport, client: &ControlClient, learner: &str, running_hash: u64, run_dir: &str) -> Result<StreamReader, BatchError> {
        let request = Request::OpenBatches { learner: learner.to_owned(), running_hash: Some(running_hash), run_dir: run_dir.to_owned() };
        let reply = client.call(transport, &control::encode(0, &request), CONTROL_TIMEOUT)?;
        let service = match control::decode::<Reply>(&reply)?.body {
            Reply::BatchesOpen { service } => service,
            Reply::Error(e) => return Err(BatchError::Refused { code: e.code, message: e.message }),
            other => return Err(BatchError::Layout("open".into(), format!("unexpected reply {other:?}"))),
        };
        Ok(StreamReader::connect(transport, &service, services::BUFFER_SERVER_PROCESS, &StreamOptions::for_batches(), CONTROL_TIMEOUT)?)
    }

    /// Why the server had no batch at the last request that got none.
    pub fn last_not_ready(&self) -> &str {
        &self.last_not_ready
    }

    /// The running hash of the batches received so far.
    pub fn running_hash(&self) -> u64 {
        self.running_hash
    }

    /// Asks for one batch of the client's shape; `Ok(None)` when the server has none for us
    /// within `timeout_ms` (the train-ratio limiter waits for more env steps, or a replayed batch
    /// is not recorded yet).
    pub fn fetch(&mut self, transport: &Transport, dataset: &str, view: &View, mode: BatchMode, timeout_ms: u64) -> Result<Option<Fetched>, BatchError> {
        let rows = (self.shape.batch_size, self.shape.batch_length);
        self.fetch_rows(transport, dataset, view, mode, rows, timeout_ms)
    }

    /// [`BatchClient::fetch`] of `batch_size` rows of `batch_length` steps.
    pub fn fetch_rows(
        &mut self,
        transport: &Transport,
        dataset: &str,
        view: &View,
        mode: BatchMode,
        (batch_size, batch_length): (u32, u32),
        timeout_ms: u64,
    ) -> Result<Option<Fetched>, BatchError> {
        self.next_id += 1;
        let request = Request::Batch(BatchRequest {
            learner: self.learner.clone(),
            dataset: dataset.to_owned(),
            view: view.clone(),
            mode,
            batch_size,
            batch_length,
            timeout_ms,
        });
        let wait = CONTROL_TIMEOUT + Duration::from_millis(timeout_ms);
        let mut reopened = false;
        let ready = loop {
            let reply = self.client.call(transport, &control::encode(self.next_id, &request), wait)?;
            match control::decode::<Reply>(&reply)?.body {
                Reply::Batch(r) => break r,
                Reply::Error(e) if e.code == ErrorCode::Timeout => {
                    self.last_not_ready = e.message;
                    return Ok(None);
                }
                // A restarted server knows no stream of ours: open it again, continuing our hash.
                Reply::Error(e) if e.code == ErrorCode::NoBatchStream && !reopened => {
                    tracing::warn!(learner = %self.learner, "the buffer-server has no batch stream of ours (it restarted?); opening it again");
                    self.reader = Self::connect(transport, &self.client, &self.learner, self.running_hash, &self.run_dir)?;
                    reopened = true;
                }
                Reply::Error(e) => return Err(BatchError::Refused { code: e.code, message: e.message }),
                other => return Err(BatchError::Layout("reply".into(), format!("unexpected {other:?}"))),
            }
        };
        let frame = self
            .reader
            .recv(transport, CONTROL_TIMEOUT)?
            .ok_or_else(|| BatchError::Layout(format!("{:?}", ready.index), "announced but did not arrive on the batch stream".into()))?;
        let view = BatchView::decode(frame.payload())?;
        self.running_hash = wire::batch_hash(self.running_hash, &view.bytes[wire::BATCH_META_BYTES..]);
        if view.meta.running_hash != ready.running_hash || self.running_hash != ready.running_hash {
            return Err(BatchError::Layout(
                format!("{:?}", ready.index),
                format!("running hash {:016x} here, {:016x} at the server: batches were lost or reordered", self.running_hash, ready.running_hash),
            ));
        }
        let batch = to_tensors(&view, &self.shape.obs, &self.shape.action, self.shape.device)?;
        Ok(Some(Fetched { batch, index: ready.index, running_hash: ready.running_hash }))
    }
}

/// Copies the keys of a batch slice into tensors of their shapes on `device`.
pub fn to_tensors(view: &BatchView<'_>, obs: &ObsSpec, action: &ActionSpec, device: Device) -> Result<TrainBatch, BatchError> {
    let (b, t) = (view.meta.batch_size as i64, view.meta.length as i64);
    let bad = |what: String| BatchError::Layout(format!("{:?}", view.meta.index), what);
    let key = |r: &std::ops::Range<usize>| &view.bytes[r.clone()];
    let (image, vector) = match *obs {
        ObsSpec::Image { height, width, channels } => {
            if view.meta.obs_bytes != height * width * channels {
                return Err(bad(format!(
                    "{} observation bytes per step; the env's {height}×{width}×{channels} image has {}",
                    view.meta.obs_bytes,
                    height * width * channels
                )));
            }
            let shape = [b, t, height as i64, width as i64, channels as i64];
            (Some(Tensor::f_from_data_size(key(&view.layout.obs), &shape, Kind::Uint8)?.to_device(device)), None)
        }
        ObsSpec::Vector { dim } => {
            if view.meta.obs_bytes != 4 * dim {
                return Err(bad(format!("{} observation bytes per step; the env's {dim}-vector has {}", view.meta.obs_bytes, 4 * dim)));
            }
            (None, Some(Tensor::f_from_data_size(key(&view.layout.obs), &[b, t, dim as i64], Kind::Float)?.to_device(device)))
        }
    };
    let flag = |r: &std::ops::Range<usize>| -> Result<Tensor, BatchError> {
        Ok(Tensor::f_from_data_size(key(r), &[b, t], Kind::Uint8)?.to_kind(Kind::Bool).to_device(device))
    };
    let is_first = flag(&view.layout.is_first)?;
    let is_last = flag(&view.layout.is_last)?;
    let is_terminal = flag(&view.layout.is_terminal)?;
    let reward = Tensor::f_from_data_size(key(&view.layout.reward), &[b, t], Kind::Float)?.to_device(device);
    let a = view.meta.action_len as i64;
    let raw = Tensor::f_from_data_size(key(&view.layout.action), &[b, t, a], Kind::Float)?.to_device(device);
    let keep = is_first.logical_not().to_kind(Kind::Float).unsqueeze(-1);
    let prev_action = match *action {
        ActionSpec::Discrete { n } => {
            if a != 1 {
                return Err(bad(format!("{a} action values per step for a discrete env")));
            }
            let index = raw.squeeze_dim(-1).to_kind(Kind::Int64).clamp(0, n as i64 - 1);
            index.one_hot(n as i64).to_kind(Kind::Float) * keep
        }
        ActionSpec::Continuous { dim, .. } => {
            if a != dim as i64 {
                return Err(bad(format!("{a} action values per step; the env has {dim}")));
            }
            raw * keep
        }
    };
    Ok(TrainBatch { image, vector, prev_action, reward, is_first, is_last, is_terminal })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::wire::{ActionKind, BatchLayout, BatchMeta, ObsKind};

    /// A 1×3 batch of a 2-vector env with 3 discrete actions, written by hand.
    #[test]
    fn a_batch_slice_becomes_tensors_with_one_hot_previous_actions_zero_at_is_first() {
        let meta = BatchMeta {
            batch_size: 1,
            length: 3,
            obs_kind: ObsKind::F32Vector,
            action_kind: ActionKind::Discrete,
            obs_bytes: 8,
            action_len: 1,
            index: 0,
            running_hash: 0,
        };
        let layout = BatchLayout::of(&meta).unwrap();
        let mut bytes = vec![0u8; layout.total];
        wire::encode_batch_meta(&meta, &mut bytes).unwrap();
        let put_f32 = |bytes: &mut Vec<u8>, at: usize, xs: &[f32]| {
            for (i, x) in xs.iter().enumerate() {
                bytes[at + 4 * i..at + 4 * i + 4].copy_from_slice(&x.to_le_bytes());
            }
        };
        put_f32(&mut bytes, layout.obs.start, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        // Step 0 is a reset (stored action 0), steps 1 and 2 were reached by actions 2 and 1.
        put_f32(&mut bytes, layout.action.start, &[0.0, 2.0, 1.0]);
        put_f32(&mut bytes, layout.reward.start, &[0.0, 0.5, 1.0]);
        bytes[layout.is_first.start] = 1;
        bytes[layout.is_last.start + 2] = 1;
        bytes[layout.is_terminal.start + 2] = 1;
        let view = BatchView::decode(&bytes).unwrap();
        let b = to_tensors(&view, &ObsSpec::Vector { dim: 2 }, &ActionSpec::Discrete { n: 3 }, Device::Cpu).unwrap();
        let v: Vec<f32> = Vec::try_from(b.vector.unwrap().reshape([-1])).unwrap();
        assert_eq!(v, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let a: Vec<f32> = Vec::try_from(b.prev_action.reshape([-1])).unwrap();
        assert_eq!(a, vec![0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0]);
        let r: Vec<f32> = Vec::try_from(b.reward.reshape([-1])).unwrap();
        assert_eq!(r, vec![0.0, 0.5, 1.0]);
        let flags = |t: &Tensor| -> Vec<bool> { Vec::try_from(t.reshape([-1])).unwrap() };
        assert_eq!(flags(&b.is_first), vec![true, false, false]);
        assert_eq!(flags(&b.is_last), vec![false, false, true]);
        assert_eq!(flags(&b.is_terminal), vec![false, false, true]);
        // A wrong spec is named.
        assert!(to_tensors(&view, &ObsSpec::Vector { dim: 3 }, &ActionSpec::Discrete { n: 3 }, Device::Cpu).is_err());
    }
}
