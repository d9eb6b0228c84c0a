//! The buffer-server: the hub that stores every step actors publish.
//!
//! - [`server`]: the event loop (control, handshakes, ingest, acknowledgement).
//! - [`leases`]: the lease book (which actor slots serve which learner, in which mode).
//! - [`index`]: where every stored step lies; reading steps back through memory maps.
//! - [`batch`]: cutting a batch straight into its shared-memory slice.
//! - [`recording`]: batch recordings for Tandem replay.
//! - [`store`]: append-only segment files of checksummed chunks.
//! - [`record`]: where a stored record lies (`FrameLoc`, `WrittenRecord`).
//! - [`segment_index`]: the persisted index of each closed segment, so opening reads no segment twice.
//! - [`sampler`]: uniform windows over the stored streams, and the train-ratio limiter.
//! - [`views`]: which stored steps a view (full, halves, uniform_half, with_overlay) and the capacity let batches use.
//! - [`npz`]: episodes to and from `.npz` files with DreamerV3's replay keys.
//! - [`summary`]: a dataset's summary and audit, read back from disk.
//! - [`bench`]: `buffer-server bench ipc`, our stream against raw iceoryx2 and a socket.
//! - [`metrics`]: Prometheus metrics.
pub mod batch;
pub mod bench;
pub mod index;
pub mod leases;
pub mod metrics;
pub mod minari;
pub mod npz;
pub mod record;
pub mod recording;
pub mod sampler;
pub mod segment_index;
pub mod server;
pub mod store;
pub mod summary;
pub mod views;
