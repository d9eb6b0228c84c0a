//! Experiment namespaces and the names derived from them.
//!
//! Every service is called `tandem/<namespace>/<service>`, and every iceoryx2 file of an experiment
//! carries the prefix `tandem_<namespace>_`: two experiments (or two tests) with different
//! namespaces share nothing, not even iceoryx2's management files.
use std::fmt;

/// The rule for every name of an experiment's parts — actor and learner ids, dataset and
/// recording names: 1–64 characters of `a-z A-Z 0-9 _ -`. They become file and folder names and
/// parts of service names, so nothing else (no `/`, no `..`, no space) may pass.
pub const NAME_RULE: &str = "1-64 characters of a-z, A-Z, 0-9, '_' or '-'";

/// Whether `s` follows [`NAME_RULE`].
pub fn valid_name(s: &str) -> bool {
    !s.is_empty() && s.len() <= 64 && s.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// `Ok` if `s` follows [`NAME_RULE`], else an error naming `what` and the value.
pub fn check_name(what: &str, s: &str) -> Result<(), String> {
    if valid_name(s) {
        Ok(())
    } else {
        Err(format!("{what} {s:?} is not a valid name: use {NAME_RULE}"))
    }
}

/// A validated experiment namespace: 1–32 characters of `[a-z0-9_-]`, starting with a letter or digit.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Namespace(String);

/// The namespace is not usable as part of a service name and a file prefix.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("namespace {value:?} is invalid: use 1-32 characters of a-z, 0-9, '_' or '-', starting with a letter or digit")]
pub struct NamespaceError {
    pub value: String,
}

impl Namespace {
    pub fn new(value: &str) -> Result<Self, NamespaceError> {
        let ok = !value.is_empty()
            && value.len() <= 32
            && value.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
            && value.as_bytes()[0].is_ascii_alphanumeric();
        if ok {
            Ok(Self(value.to_owned()))
        } else {
            Err(NamespaceError { value: value.to_owned() })
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// `tandem/<namespace>/<service>`.
    pub fn service(&self, service: &str) -> String {
        format!("tandem/{}/{}", self.0, service)
    }

    /// Where a buffer-server of this experiment that stops on an error leaves the reason for its
    /// clients ([`crate::control::ServerStopped`]): in the shared-memory folder, which stays
    /// writable when the run folder's disk is full (one reason to stop).
    pub fn server_stop_file(&self) -> std::path::PathBuf {
        std::path::PathBuf::from(format!("/dev/shm/{}buffer-server.stopped", self.iceoryx_prefix()))
    }

    /// The iceoryx2 file prefix of this experiment.
    pub fn iceoryx_prefix(&self) -> String {
        format!("tandem_{}_", self.0)
    }
}

/// How the processes of one experiment name its run folder to each other (registrations, lease
/// and batch requests carry it, and the buffer-server refuses a process of another run folder that
/// shares its namespace): the canonical path where the folder exists, else the absolute one.
pub fn run_dir_identity(run_dir: &std::path::Path) -> String {
    std::fs::canonicalize(run_dir).or_else(|_| std::path::absolute(run_dir)).unwrap_or_else(|_| run_dir.to_owned()).display().to_string()
}

impl fmt::Display for Namespace {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// Service names used by the processes, relative to the namespace.
pub mod services {
    /// Process (and inbox) name of the buffer-server.
    pub const BUFFER_SERVER_PROCESS: &str = "buffer-server";

    /// Process (and inbox) name of actor `id`.
    pub fn actor_process(id: &str) -> String {
        format!("actor-{id}")
    }

    /// Control requests to the buffer-server (registration, leases, batches).
    pub const BUFFER_CONTROL: &str = "buffer/control";

    /// The step stream an actor publishes (one writer, many readers).
    pub fn actor_steps(actor: &str) -> String {
        format!("actor/{actor}/steps")
    }

    /// The batches the buffer-server cuts for one learner.
    pub fn learner_batches(learner: &str) -> String {
        format!("buffer/batches/{learner}")
    }

    /// The action stream a learner publishes for the actors whose slots it leases (one writer,
    /// one reader per serving actor; actions carry the lease id and slot).
    pub fn learner_actions(learner: &str) -> String {
        format!("learner/{learner}/actions")
    }

    /// The world-model weights an Active learner publishes after each update for its
    /// `tandem_same_wm` twins (one writer, `learner.world_model_readers` readers).
    pub fn learner_world_model(learner: &str) -> String {
        format!("learner/{learner}/world_model")
    }

    /// Process (and inbox) name of learner `id`.
    pub fn learner_process(id: &str) -> String {
        format!("learner-{id}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_namespaces_give_different_services_and_prefixes() {
        let a = Namespace::new("exp-a").unwrap();
        let b = Namespace::new("exp_b").unwrap();
        assert_eq!(a.service("buffer/control"), "tandem/exp-a/buffer/control");
        assert_ne!(a.service("x"), b.service("x"));
        assert_ne!(a.iceoryx_prefix(), b.iceoryx_prefix());
    }

    #[test]
    fn namespaces_with_slashes_capitals_or_too_long_are_rejected() {
        for bad in ["", "a/b", "Exp", "-x", &"x".repeat(33), "a b"] {
            assert!(Namespace::new(bad).is_err(), "{bad:?} accepted");
        }
        assert!(Namespace::new(&"x".repeat(32)).is_ok());
    }
}
