//! The actor: hosts env slots and publishes every step once into shared memory.
//!
//! - [`env`]: the env interface and the env ids this build hosts.
//! - [`link`]: env slots and the link to the buffer-server (step stream, control, recovery), shared by both actors.
//! - [`pipeline`]: the self-driven random-policy actor of the quickstart pipeline.
//! - [`serve`]: `actor serve`, slots that step under leases from learners.
//! - [`physics`]: MuJoCo, linked at run time through rpath, with a self-check.
//! - [`rollout`]: `actor rollout` and `actor bench`, in process.
//! - [`metrics`]: the actor's Prometheus metrics.
pub mod env;
pub mod link;
pub mod metrics;
pub mod physics;
pub mod pipeline;
pub mod rollout;
pub mod serve;
