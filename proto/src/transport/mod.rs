//! The thin layer over iceoryx2 that every tandem process uses.
//!
//! - One [`Transport`] per process: one iceoryx2 node, configured with the experiment's file prefix
//!   (`tandem_<namespace>_`), so experiments and tests never see each other's services. Dead nodes of
//!   earlier runs are cleaned when it opens.
//! - Each process has an **inbox**, an event service `tandem/<ns>/inbox/<process>`. Whoever sends a
//!   process something (a frame, a control request, a reply) notifies its inbox; the process waits on
//!   that one listener with a timeout ([`Transport::wait`]). Nothing busy-polls.
//! - A **stream** ([`StreamWriter`] → [`StreamReader`]s) is publish–subscribe of `[u8]` frames behind a
//!   [`FrameHeader`], with safe overflow off and retry-until-delivered: a slow reader slows the writer
//!   down and never loses a frame. Because iceoryx2 drops samples sent to a subscriber that is not yet
//!   connected, a reader counts only after a **handshake**: it connects, sends a hello (with its inbox)
//!   through the stream's request–response service, and the writer, having connected to it, answers
//!   with the first `stream_seq` it promises. Frames before that are not promised and dropped.
//! - A reader that stalls longer than [`StreamOptions::stall_timeout`] makes the writer clean up dead
//!   nodes and resend; readers drop frames whose `stream_seq` they already have, so a resend never
//!   duplicates (counted in [`ReaderStats::redelivered`]).
//! - **Control** ([`ControlServer`] / [`ControlClient`]) is request–response of msgpack bytes
//!   ([`crate::control`]), with the requester's inbox in the request so the server can wake it.

mod control;
mod identity;
mod signals;
mod stream;
mod sweep;
#[cfg(test)]
mod tests;

pub use control::{ControlCall, ControlClient, ControlServer};
pub use identity::{process_instance, random_u64};
pub use signals::Stop;
use signals::{install_termination_flag, TERMINATION_REQUESTED};
pub use stream::{Frame, PendingReader, Polled, ReaderStats, StreamHello, StreamOptions, StreamReader, StreamWelcome, StreamWriter, MAX_SPIN};
use sweep::restrict_shm_files;
pub use sweep::{sweep_stale_namespaces, Sweep};

use std::collections::HashMap;
use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::names::Namespace;
use crate::wire::{DecodeError, FrameHeader, PayloadKind};

type Ipc = ipc::Service;
type ControlFactory = iceoryx2::service::port_factory::request_response::PortFactory<Ipc, [u8], (), [u8], ()>;

/// Shortest timeout passed to a blocking inbox wait; shorter waits only check.
const MIN_WAIT: Duration = Duration::from_micros(50);

/// How long a process that knows its buffer-server waits for it to come back after it is lost
/// (a restart after a crash): an actor registers again within it, a learner's calls ride it out.
pub const SERVER_RESTART_GRACE: Duration = Duration::from_secs(120);

/// Anything the transport can fail at. Messages name the service and suggest a fix.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// iceoryx2 refused to create or open something (node, service, port).
    #[error("cannot set up {what} {name:?}: {detail}")]
    Setup { what: &'static str, name: String, detail: String },
    /// Another live process of this experiment already uses the process name.
    #[error("process name {process:?} is already in use in namespace {namespace:?}: give each process its own name, or stop the other one")]
    NameInUse { process: String, namespace: String },
    /// A send failed for a reason other than backpressure.
    #[error("sending on {service:?} failed: {detail}")]
    Send { service: String, detail: String },
    /// A reader did not take a frame within the stream's `give_up_after` (the frame was not
    /// sent to it; publishing the frame again resends it, and readers that have it drop the copy).
    #[error("a reader of {service:?} has not taken a frame for {waited:?}")]
    Stalled { service: String, waited: Duration },
    /// A receive failed.
    #[error("receiving on {service:?} failed: {detail}")]
    Receive { service: String, detail: String },
    /// No process serves a control service (the server died or stopped), for longer than the
    /// client waits for one to appear ([`ControlClient::fail_without_server`]).
    #[error("no process serves {service:?} (is {process} running in namespace {namespace:?}?)")]
    NoServer { service: String, process: String, namespace: String },
    /// No answer came in time.
    #[error("timed out after {waited:?} waiting for {what} on {service:?}; is the peer process running in namespace {namespace:?}?")]
    Timeout { what: &'static str, service: String, namespace: String, waited: Duration },
    /// A peer sent a frame or message that failed validation.
    #[error("invalid data on {service:?}: {source}")]
    Invalid {
        service: String,
        #[source]
        source: DecodeError,
    },
    /// SIGINT or SIGTERM arrived.
    #[error("termination requested")]
    Terminated,
}

fn setup(what: &'static str, name: &str, e: impl std::fmt::Debug) -> TransportError {
    TransportError::Setup { what, name: name.to_owned(), detail: format!("{e:?}") }
}

fn timeout_error(what: &'static str, service: impl Into<String>, transport: &Transport, waited: Duration) -> TransportError {
    TransportError::Timeout { what, service: service.into(), namespace: transport.namespace().to_string(), waited }
}

fn service_name(name: &str) -> Result<ServiceName, TransportError> {
    ServiceName::new(name).map_err(|e| setup("service name", name, e))
}

/// One process's connection to an experiment's shared memory.
pub struct Transport {
    node: Node<Ipc>,
    namespace: Namespace,
    process: String,
    inbox: Listener<Ipc>,
    /// Notifiers to other processes' inboxes, opened on first use.
    peers: std::cell::RefCell<HashMap<String, Notifier<Ipc>>>,
    /// Random per opened transport: tells a restarted process from its dead predecessor of the
    /// same name (stream handshakes carry it).
    incarnation: u64,
    /// The caller's stop handle ([`Transport::stopped_by`]).
    stop: Stop,
    /// Last: dropped after everything that holds the node.
    _teardown: Teardown,
}

impl Transport {
    /// Opens the node of `process` in `namespace` and its inbox. SIGINT and SIGTERM become
    /// [`Transport::termination_requested`].
    pub fn open(namespace: &Namespace, process: &str) -> Result<Self, TransportError> {
        Self::open_with(namespace, process, true)
    }

    /// [`Transport::open`] that leaves the process's signal handlers alone, for a process that
    /// handles SIGINT and SIGTERM itself (the supervisor).
    pub fn open_leaving_signals(namespace: &Namespace, process: &str) -> Result<Self, TransportError> {
        Self::open_with(namespace, process, false)
    }

    fn open_with(namespace: &Namespace, process: &str, handle_signals: bool) -> Result<Self, TransportError> {
        let mut config = domain_config(namespace)?;
        config.global.node.cleanup_dead_nodes_on_creation = true;
        let node_name = NodeName::new(process).map_err(|e| setup("node name", process, e))?;
        let mode = if handle_signals { SignalHandlingMode::HandleTerminationRequests } else { SignalHandlingMode::Disabled };
        let node = NodeBuilder::new().name(&node_name).config(&config).signal_handling_mode(mode).create::<Ipc>().map_err(|e| setup("node", process, e))?;
        restrict_shm_files(namespace.as_str());
        if handle_signals {
            install_termination_flag();
        }
        let cleaned = node.try_cleanup_dead_nodes();
        if cleaned.cleanups > 0 || cleaned.failed_cleanups > 0 {
            tracing::info!(cleanups = cleaned.cleanups, failed = cleaned.failed_cleanups, "removed resources of dead iceoryx2 nodes");
        }
        // Process names are unique among live processes of an experiment.
        let mut twin = false;
        let _ = Node::<Ipc>::list(node.config(), |state| {
            if let NodeState::Alive(view) = state {
                use iceoryx2::node::NodeView;
                let same_name = view.details().as_ref().is_some_and(|d| d.name().as_str() == process);
                if same_name && view.id() != node.id() {
                    twin = true;
                    return CallbackProgression::Stop;
                }
            }
            CallbackProgression::Continue
        });
        if twin {
            return Err(TransportError::NameInUse { process: process.to_owned(), namespace: namespace.to_string() });
        }
        let inbox_name = inbox_service(namespace, process);
        // Several listener slots: a predecessor killed with SIGKILL may leave its listener behind
        // (until its node is cleaned up) while peers still hold the service open.
        let inbox_service = node
            .service_builder(&service_name(&inbox_name)?)
            .event()
            .max_listeners(8)
            .max_notifiers(64)
            .open_or_create()
            .map_err(|e| setup("inbox service", &inbox_name, e))?;
        let inbox = inbox_service.listener_builder().create().map_err(|e| setup("inbox listener", &inbox_name, e))?;
        let _teardown = Teardown { config: node.config().clone(), own: node.id().value() };
        Ok(Self {
            node,
            namespace: namespace.clone(),
            process: process.to_owned(),
            inbox,
            peers: Default::default(),
            incarnation: random_u64(),
            stop: Stop::new(),
            _teardown,
        })
    }

    pub fn namespace(&self) -> &Namespace {
        &self.namespace
    }

    pub fn process(&self) -> &str {
        &self.process
    }

    /// This process's incarnation: random per [`Transport::open`], so a process restarted under the
    /// same name is told from the one before it.
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// Waits until something notifies this process's inbox, or `timeout` passes. Returns whether it
    /// was woken. A termination request does not end the wait early by itself: loops that should stop
    /// on Ctrl-C check [`Transport::termination_requested`], so shutdown paths can still talk.
    pub fn wait(&self, timeout: Duration) -> Result<bool, TransportError> {
        // The inbox waits in a socket receive with SO_RCVTIMEO, where a timeout that rounds to
        // zero microseconds means "block until something arrives": never hand it one.
        let waited = if timeout < MIN_WAIT { self.inbox.try_wait(|_| {}) } else { self.inbox.timed_wait(|_| {}, timeout) };
        match waited {
            Ok(n) => Ok(n > 0),
            // A signal interrupts the wait; the caller's loop decides what a termination request means.
            Err(_) if self.termination_requested() => Ok(false),
            // Another signal (a debugger attaching, SIGCHLD, …) interrupted the wait: a spurious wake.
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(false),
            Err(e) => Err(TransportError::Receive { service: self.inbox_name(), detail: format!("{e:?}") }),
        }
    }

    /// This transport stops its loops when `stop` is requested, as on a signal.
    pub fn stopped_by(mut self, stop: Stop) -> Self {
        self.stop = stop;
        self
    }

    /// Whether SIGINT/SIGTERM was received, or this transport's [`Stop`] requested. Sticky:
    /// iceoryx2 reports a signal once, so the answer is remembered for the whole process.
    pub fn termination_requested(&self) -> bool {
        if self.stop.requested() || TERMINATION_REQUESTED.load(std::sync::atomic::Ordering::Relaxed) {
            return true;
        }
        let requested = self.node.wait(Duration::ZERO).is_err();
        if requested {
            TERMINATION_REQUESTED.store(true, std::sync::atomic::Ordering::Relaxed);
        }
        requested
    }

    /// Wakes the process `peer` (notifies its inbox). Unknown or dead peers are ignored.
    pub fn notify(&self, peer: &str) {
        let mut peers = self.peers.borrow_mut();
        if !peers.contains_key(peer) {
            let name = inbox_service(&self.namespace, peer);
            let Ok(sn) = ServiceName::new(&name) else { return };
            let Ok(service) = self.node.service_builder(&sn).event().open() else { return };
            let Ok(notifier) = service.notifier_builder().create() else { return };
            peers.insert(peer.to_owned(), notifier);
        }
        if let Some(n) = peers.get(peer) {
            if n.notify().is_err() {
                peers.remove(peer);
            }
        }
    }

    fn inbox_name(&self) -> String {
        inbox_service(&self.namespace, &self.process)
    }

    /// Whether a live process of this experiment is named `process`.
    pub fn process_alive(&self, process: &str) -> bool {
        use iceoryx2::node::NodeView;
        let mut alive = false;
        let _ = Node::<Ipc>::list(self.node.config(), |state| {
            if let NodeState::Alive(view) = state {
                if view.details().as_ref().is_some_and(|d| d.name().as_str() == process) {
                    alive = true;
                    return CallbackProgression::Stop;
                }
            }
            CallbackProgression::Continue
        });
        alive
    }

    /// Removes resources of dead nodes now (the writer does this when a reader stalls).
    pub fn cleanup_dead_nodes(&self) -> u64 {
        self.node.try_cleanup_dead_nodes().cleanups
    }

    pub(crate) fn node(&self) -> &Node<Ipc> {
        &self.node
    }
}

/// The last process of an experiment to close its transport removes iceoryx2's management file
/// of the namespace (a node counter, `tandem_<ns>_…_node.<version>.global_mgmt`), so a clean
/// teardown leaves nothing of the namespace behind. The last field of [`Transport`]: it runs once
/// the node and the ports above it are gone, so of two processes closing at once (a group sent
/// SIGTERM together) the one that looks last finds the other's node gone too; had each looked
/// while its own node was still there, each could have seen the other alive and neither removed
/// the file.
struct Teardown {
    config: iceoryx2::config::Config,
    own: u128,
}

impl Drop for Teardown {
    fn drop(&mut self) {
        // `own` is still listed where a stream of this process outlives its transport.
        if alive_nodes(&self.config, Some(self.own)) == 0 {
            remove_management_file(&self.config);
        }
    }
}

/// Live (or not checkable) nodes of the domain of `config`, not counting node `except`.
fn alive_nodes(config: &iceoryx2::config::Config, except: Option<u128>) -> usize {
    use iceoryx2::node::NodeView;
    let mut alive = 0;
    let listed = Node::<Ipc>::list(config, |state| {
        match state {
            NodeState::Alive(view) if Some(view.id().value()) != except => alive += 1,
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => alive += 1,
            _ => {}
        }
        CallbackProgression::Continue
    });
    // A domain that cannot be listed is taken as in use.
    if listed.is_err() {
        alive += 1;
    }
    alive
}

fn remove_management_file(config: &iceoryx2::config::Config) {
    // SAFETY: iceoryx2 asks that no other process use the domain. None is alive (checked just
    // before); one that starts this instant has already counted on the file, and losing the file
    // only restarts the counter, which iceoryx2 combines with the process id and the time to
    // make node ids, so they stay unique.
    if let Err(e) = unsafe { iceoryx2::testing::remove_global_mgmt_segment::<Ipc>(config) } {
        tracing::debug!(error = ?e, "could not remove the namespace's iceoryx2 management file");
    }
}

/// How long a process waits for a service that another process is creating. iceoryx2's default
/// (1 s) fails a stream's set-up with `HangsInCreation` when the creator is merely slow: two busy
/// cores, a dozen processes starting at once, a data segment being zeroed.
const SERVICE_CREATION_TIMEOUT: Duration = Duration::from_secs(15);

/// iceoryx2's config of the files of `namespace` (their prefix).
fn domain_config(namespace: &Namespace) -> Result<iceoryx2::config::Config, TransportError> {
    let mut config = iceoryx2::config::Config::default();
    config.global.prefix = FileName::new(namespace.iceoryx_prefix().as_bytes()).map_err(|e| setup("iceoryx2 prefix", &namespace.iceoryx_prefix(), e))?;
    config.global.creation_timeout = SERVICE_CREATION_TIMEOUT;
    Ok(config)
}

fn inbox_service(namespace: &Namespace, process: &str) -> String {
    namespace.service(&format!("inbox/{process}"))
}
