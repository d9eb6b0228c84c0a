//! Control messages between processes, encoded as msgpack (rmp-serde, named fields).
//!
//! Control traffic is small and rare next to steps and batches, so it favours evolvability over
//! speed: every message travels in an [`Envelope`] with a protocol version and a request id, and
//! fields are encoded by name. [`decode`] checks size and version and returns a [`DecodeError`]
//! for anything malformed; it never panics.
use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::regime::{Regime, View};
use crate::wire::DecodeError;

pub use crate::spec::{ActionSpec, ObsSpec};

/// Bumped when a message changes incompatibly.
pub const CONTROL_VERSION: u16 = 1;
/// Control messages larger than this are rejected unread.
pub const MAX_CONTROL_BYTES: usize = 1 << 20;

/// Wraps every control message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Envelope<T> {
    /// [`CONTROL_VERSION`] of the sender.
    pub version: u16,
    /// Chosen by the requester; the reply carries the same id.
    pub id: u64,
    pub body: T,
}

/// What a client asks the buffer-server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Request {
    /// An actor announces its slots and the step stream it publishes.
    RegisterActor(ActorRegistration),
    /// An actor is leaving; `published[slot]` is one past the last sequence number it published on
    /// each slot. The reply comes once every one of them is durable.
    UnregisterActor { actor: String, published: Vec<u64> },
    /// How many of an actor's steps are durable (per slot); also what a test waits on.
    Acknowledged { actor: String },
    /// A learner asks for actor time.
    Lease(LeaseRequest),
    /// A learner gives a lease back early, or an actor reports it finished (its amount is done,
    /// or the holder stopped sending actions).
    LeaseRelease { lease_id: u64 },
    /// A learner is alive; leases of learners whose heartbeats stop are revoked. The reply lists
    /// the learner's live leases, so it learns of revoked ones.
    /// `instance`: the learner process's [`crate::transport::process_instance`] (0: unknown).
    Heartbeat {
        learner: String,
        #[serde(default)]
        instance: u64,
    },
    /// A leasable actor asks which of its slots are leased (it polls; a poll is also its sign of
    /// life: an actor that stops polling loses its leases).
    ActorPoll { actor: String },
    /// A learner asks for its batch stream; it connects to the returned service before asking for
    /// batches. `running_hash` (when given) is where the server's running hash of the learner's
    /// batches continues from: the hash of the batches the learner trained on (its checkpoint's
    /// when it resumes), so a restarted learner or a restarted server never disagree about history.
    OpenBatches {
        learner: String,
        #[serde(default)]
        running_hash: Option<u64>,
        /// The learner's run folder ([`crate::names::run_dir_identity`]): it must be the server's.
        #[serde(default)]
        run_dir: String,
    },
    /// A learner asks for a batch.
    Batch(BatchRequest),
    /// Liveness probe.
    Ping,
}

/// What the buffer-server answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Reply {
    /// The actor is registered and its step stream is being read. `next_seq[slot]` is the per-slot
    /// sequence number to continue from (0 for a new actor; more after a restart).
    Registered {
        actor: String,
        dataset: String,
        next_seq: Vec<u64>,
    },
    /// Every step the actor published is durable (`acknowledged[slot]` steps per slot).
    Unregistered {
        actor: String,
        acknowledged: Vec<u64>,
    },
    /// `acknowledged[slot]`: one past the last durable sequence number of each slot.
    Acknowledged {
        actor: String,
        acknowledged: Vec<u64>,
    },
    LeaseGrant(LeaseGrant),
    LeaseReleased {
        lease_id: u64,
    },
    /// The learner's live leases.
    HeartbeatOk {
        leases: Vec<u64>,
    },
    /// The actor's live leases.
    Assignments {
        leases: Vec<Assignment>,
    },
    /// The learner's batch stream exists; connect a stream reader to `service`.
    BatchesOpen {
        service: String,
    },
    Batch(BatchReady),
    Pong,
    Error(ErrorReply),
}

impl Reply {
    /// The error, if this is one.
    pub fn as_error(&self) -> Option<&ErrorReply> {
        match self {
            Reply::Error(e) => Some(e),
            _ => None,
        }
    }
}

/// An actor's announcement of itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActorRegistration {
    /// Unique actor name within the experiment.
    pub actor: String,
    /// Number of env slots it hosts.
    pub slots: u32,
    /// Env id, e.g. `minatar/breakout`.
    pub env: String,
    pub obs: ObsSpec,
    pub action: ActionSpec,
    /// Dataset its self-driven (lease-less) steps go to.
    pub dataset: String,
    /// Render preset of image observations (`paper` or `fast`); recorded with the data.
    pub render: String,
    /// Whether its slots serve leases (`actor serve`); a self-driven actor's do not.
    #[serde(default)]
    pub leasable: bool,
    /// The actor's run folder ([`crate::names::run_dir_identity`]): it must be the server's, or
    /// its steps would land in another experiment that happens to share the namespace.
    #[serde(default)]
    pub run_dir: String,
}

/// Whether leased steps are stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LeaseMode {
    /// Steps are stored into the named dataset.
    Train { dataset: String },
    /// Steps are never stored and never learned from.
    Eval,
}

/// How long a lease lasts, per slot: each of its slots runs this many steps (the last marked
/// `is_last`, a truncation) or episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum LeaseAmount {
    Steps(u64),
    Episodes(u64),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LeaseRequest {
    pub learner: String,
    pub slots: u32,
    pub mode: LeaseMode,
    pub amount: LeaseAmount,
    /// Seed for the slots' resets.
    pub seed: u64,
    /// The learner's regime, recorded in the metadata of the dataset a train lease stores into
    /// (on the wire its name: `active`, `passive`, …).
    #[serde(default)]
    pub regime: Option<Regime>,
    /// A DMC start state (the JSON of an `actor replay` state file): each slot's first episode
    /// starts there instead of at a reset drawn from the seed (`learner analyze --start`).
    #[serde(default)]
    pub start: Option<String>,
    /// The learner process's [`crate::transport::process_instance`] (0: unknown): a new one under
    /// a known id is a restart, and the predecessor's leases end.
    #[serde(default)]
    pub instance: u64,
    /// The learner's run folder ([`crate::names::run_dir_identity`]): it must be the server's.
    #[serde(default)]
    pub run_dir: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LeaseGrant {
    pub lease_id: u64,
    pub actor: String,
    pub slots: Vec<u32>,
    /// What the actor hosts.
    pub env: String,
    pub obs: ObsSpec,
    pub action: ActionSpec,
    /// Train leases: the steps the dataset they store into holds at the grant (written or in the
    /// chunk being filled), so a learner that collects knows what is there.
    #[serde(default)]
    pub dataset_steps: Option<u64>,
}

/// A lease as the actor that serves it sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Assignment {
    pub lease_id: u64,
    /// The holder; the actor reads its actions from this learner's action stream.
    pub learner: String,
    pub slots: Vec<u32>,
    pub mode: LeaseMode,
    /// Per slot: each slot runs this many steps (the last one marked `is_last`) or episodes.
    pub amount: LeaseAmount,
    pub seed: u64,
    /// The lease's start state ([`LeaseRequest::start`]).
    #[serde(default)]
    pub start: Option<String>,
}

/// Where a batch comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum BatchMode {
    /// Sample uniformly; not recorded.
    Sample,
    /// Sample and append the windows to the named recording. `at`: the batch index the learner
    /// is at (its update count). A recording longer than that holds batches of updates the learner
    /// lost (killed after its checkpoint): the server sets them aside and records from `at` on; a
    /// shorter one (the server stopped between delivering and recording) gets holes up to `at`.
    Record {
        recording: String,
        #[serde(default)]
        at: Option<u64>,
    },
    /// Return batch `index` of the named recording, byte-identical.
    Replay { recording: String, index: u64 },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchRequest {
    pub learner: String,
    pub dataset: String,
    /// Which stored steps the batch is drawn from (on the wire its name: `full`, `second_half`,
    /// `uniform_half:3`, `with_overlay:<dataset>`, …).
    pub view: View,
    pub mode: BatchMode,
    pub batch_size: u32,
    pub batch_length: u32,
    pub timeout_ms: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchReady {
    /// Train-step index within the recording, when recorded or replayed.
    pub index: Option<u64>,
    /// Service carrying the batch slice.
    pub service: String,
    /// Running hash of batch contents so far (Tandem checks it against its Active twin).
    pub running_hash: u64,
}

/// Machine-readable class of an [`ErrorReply`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ErrorCode {
    Malformed,
    UnsupportedVersion,
    UnknownActor,
    UnknownDataset,
    UnknownView,
    NoCapacity,
    /// No actor has the slots free now; ask again later.
    NoSlots,
    UnknownLease,
    Timeout,
    Internal,
    /// The learner has no connected batch stream at this server (the server restarted?): send
    /// `OpenBatches` again.
    NoBatchStream,
    /// The client runs in another run folder than the server (two experiments share a namespace).
    WrongRunDir,
}

/// An error answer: a code to act on and a message for the human.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorReply {
    pub code: ErrorCode,
    pub message: String,
}

/// Why the buffer-server of an experiment stopped on an error, left for its clients at
/// [`crate::names::Namespace::server_stop_file`] as it exits and removed when a server starts: an
/// actor that loses its server says why instead of reporting a bare timeout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServerStopped {
    pub error: String,
    pub pid: u32,
    /// When it stopped, milliseconds since the Unix epoch.
    pub unix_ms: u64,
}

impl ServerStopped {
    pub fn now(error: String) -> Self {
        let unix_ms = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64);
        Self { error, pid: std::process::id(), unix_ms }
    }

    pub fn write(&self, ns: &crate::names::Namespace) -> std::io::Result<()> {
        std::fs::write(ns.server_stop_file(), serde_json::to_vec(self).map_err(std::io::Error::other)?)
    }

    /// The reason left by a server that stopped at or after `since_unix_ms`, if any.
    pub fn read(ns: &crate::names::Namespace, since_unix_ms: u64) -> Option<Self> {
        let s: Self = serde_json::from_slice(&std::fs::read(ns.server_stop_file()).ok()?).ok()?;
        (s.unix_ms >= since_unix_ms).then_some(s)
    }

    pub fn clear(ns: &crate::names::Namespace) {
        let _ = std::fs::remove_file(ns.server_stop_file());
    }
}

/// Encodes a message in an envelope.
pub fn encode<T: Serialize>(id: u64, body: &T) -> Vec<u8> {
    #[derive(Serialize)]
    struct Out<'a, T> {
        version: u16,
        id: u64,
        body: &'a T,
    }
    // Serialising our own plain data types cannot fail.
    rmp_serde::to_vec_named(&Out { version: CONTROL_VERSION, id, body }).expect("control messages serialise")
}

/// Decodes and checks an envelope.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<Envelope<T>, DecodeError> {
    if bytes.len() > MAX_CONTROL_BYTES {
        return Err(DecodeError::LengthMismatch { what: "control message (limit)", declared: bytes.len(), available: MAX_CONTROL_BYTES });
    }
    // Peek at the version first so an old peer gets a version error, not a field error.
    #[derive(Deserialize)]
    struct VersionOnly {
        version: u16,
    }
    let v: VersionOnly = rmp_serde::from_slice(bytes).map_err(|e| DecodeError::Msgpack(e.to_string()))?;
    if v.version != CONTROL_VERSION {
        return Err(DecodeError::UnsupportedVersion { found: v.version, supported: CONTROL_VERSION });
    }
    rmp_serde::from_slice(bytes).map_err(|e| DecodeError::Msgpack(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lease_request_round_trips() {
        let req = Request::Lease(LeaseRequest {
            learner: "active-0".into(),
            slots: 4,
            mode: LeaseMode::Train { dataset: "active".into() },
            amount: LeaseAmount::Steps(5000),
            seed: 3,
            regime: Some(Regime::Active),
            start: None,
            instance: 9,
            run_dir: "/runs/a".into(),
        });
        let env: Envelope<Request> = decode(&encode(17, &req)).unwrap();
        assert_eq!((env.version, env.id, env.body), (CONTROL_VERSION, 17, req));
    }

    #[test]
    fn a_message_from_another_protocol_version_is_rejected_as_such() {
        #[derive(Serialize)]
        struct Old {
            version: u16,
            id: u64,
            body: Request,
        }
        let bytes = rmp_serde::to_vec_named(&Old { version: 0, id: 1, body: Request::Ping }).unwrap();
        let err = decode::<Request>(&bytes).unwrap_err();
        assert!(matches!(err, DecodeError::UnsupportedVersion { found: 0, .. }), "{err}");
    }

    /// A batch request as a client of another language sends it: the view is a string.
    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    enum ForeignRequest {
        Batch { learner: String, dataset: String, view: String, mode: BatchMode, batch_size: u32, batch_length: u32, timeout_ms: u64 },
    }

    #[test]
    fn a_view_and_a_regime_travel_as_their_names_and_a_name_that_is_neither_fails_to_decode_naming_it() {
        let batch = |view: View| {
            Request::Batch(BatchRequest {
                learner: "l".into(),
                dataset: "d".into(),
                view,
                mode: BatchMode::Sample,
                batch_size: 2,
                batch_length: 4,
                timeout_ms: 0,
            })
        };
        let foreign: Envelope<ForeignRequest> = decode(&encode(1, &batch(View::UniformHalf { seed: Some(3) }))).unwrap();
        let ForeignRequest::Batch { view, .. } = &foreign.body;
        assert_eq!(view, "uniform_half:3");
        let back: Envelope<Request> = decode(&encode(1, &foreign.body)).unwrap();
        assert_eq!(back.body, batch(View::UniformHalf { seed: Some(3) }));

        let bad = ForeignRequest::Batch {
            learner: "l".into(),
            dataset: "d".into(),
            view: "no_such_view".into(),
            mode: BatchMode::Sample,
            batch_size: 2,
            batch_length: 4,
            timeout_ms: 0,
        };
        let err = decode::<Request>(&encode(1, &bad)).unwrap_err().to_string();
        assert!(err.contains("no_such_view") && err.contains("uniform_half") && err.contains("with_overlay"), "{err}");

        #[derive(Serialize)]
        struct ForeignRegime {
            regime: &'static str,
        }
        #[derive(Debug, Deserialize)]
        struct Typed {
            regime: Regime,
        }
        let typed: Typed = rmp_serde::from_slice(&rmp_serde::to_vec_named(&ForeignRegime { regime: "tandem_same_wm" }).unwrap()).unwrap();
        assert_eq!(typed.regime, Regime::TandemSameWm);
        assert!(rmp_serde::from_slice::<Typed>(&rmp_serde::to_vec_named(&ForeignRegime { regime: "pasive" }).unwrap()).is_err());
    }

    #[test]
    fn garbage_is_a_msgpack_error() {
        assert!(matches!(decode::<Reply>(&[0xc1, 0x00]), Err(DecodeError::Msgpack(_))));
        assert!(matches!(decode::<Reply>(&[]), Err(DecodeError::Msgpack(_))));
    }
}
