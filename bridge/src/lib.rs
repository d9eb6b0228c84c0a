//! The cross-host bridge: an experiment's actors on one host serve the buffer-server and the
//! learners of another, over Zenoh.
//!
//! Two halves, one process on each host:
//! - [`home`] (`bridge listen`), beside the buffer-server, stands in for each remote actor.
//! - [`remote`] (`bridge connect`), beside the actors, stands in for the buffer-server and for the
//!   lease holders.
//!
//! Actors, the buffer-server and learners run unchanged and talk iceoryx2 shared memory on their
//! own host; only the bridge crosses hosts. Frames cross as proto encoded them ([`protocol`]), and
//! control requests as the actor encoded them. A link that breaks (silence, a lost frame) is
//! closed on both sides: to the actors it looks like a buffer-server that restarted, which they
//! already survive without losing or repeating an acknowledged step.
pub mod bench;
pub mod home;
mod incoming;
pub mod metrics;
pub mod protocol;
pub mod remote;
pub mod session;

/// Why a bridge stopped.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error(transparent)]
    Session(#[from] session::SessionError),
    #[error(transparent)]
    Transport(#[from] proto::transport::TransportError),
    #[error("Zenoh: {0}")]
    Zenoh(String),
    /// The peer refused us, or we refuse what was asked: running again unchanged fails the same way.
    #[error("{0}")]
    Refused(String),
    #[error("no link to the home bridge at {endpoint} for {waited:?}: start `bridge listen` there (same namespace, same --key-file), check the address, then run this again")]
    NoLink { endpoint: String, waited: std::time::Duration },
}

impl BridgeError {
    /// A Zenoh call that failed: what it was for, and Zenoh's reason.
    pub fn zenoh(what: &str, e: impl std::fmt::Display) -> Self {
        BridgeError::Zenoh(format!("{what}: {e}"))
    }
}
