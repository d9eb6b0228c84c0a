//! The contract between tandem's processes.
//!
//! - [`wire`]: the `#[repr(C)]` layouts that travel through shared memory, each behind a
//!   [`wire::FrameHeader`], and their validating decoders.
//! - [`control`]: control messages (leases, batch requests, errors) in msgpack.
//! - [`spec`]: an env's observation and action layouts.
//! - [`names`]: experiment namespaces and the service names derived from them.
//! - [`regime`]: regimes, interaction schedules, view names and the train-ratio rule.
//! - [`transport`]: the thin layer over iceoryx2 that every process uses (signals, the sweep of
//!   crashed experiments' files, streams, control, process identity).
//! - [`cli`]: the config arguments every binary shares.
//! - [`rng`]: a small seedable generator.
//! - [`config`]: the typed experiment configuration, its presets and validation.
//! - [`files`]: the run folder's shared files (`meta.json`, `run.json`, `summary.json`,
//!   `checkpointed.json`) as types, and [`files::layout`] naming them.
//! - [`fuzz`]: random and mutated inputs for every decoder (property test and long fuzz run).
//! - [`telemetry`]: tracing set-up and the Prometheus `/metrics` endpoint.
pub mod cli;
pub mod config;
pub mod control;
pub mod envs;
pub mod files;
pub mod fuzz;
pub mod names;
pub mod regime;
pub mod rng;
pub mod spec;
pub mod telemetry;
pub mod transport;
pub mod wire;
