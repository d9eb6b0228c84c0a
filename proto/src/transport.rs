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

/// Set once a termination request was seen (iceoryx2 hands each signal out only once).
static TERMINATION_REQUESTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
/// The SIGINT / SIGTERM handlers installed before ours (iceoryx2's), and whether they take siginfo.
static PREVIOUS_HANDLERS: [std::sync::atomic::AtomicUsize; 2] = [std::sync::atomic::AtomicUsize::new(0), std::sync::atomic::AtomicUsize::new(0)];
static PREVIOUS_SIGINFO: [std::sync::atomic::AtomicBool; 2] = [std::sync::atomic::AtomicBool::new(false), std::sync::atomic::AtomicBool::new(false)];

extern "C" fn on_termination(signal: libc::c_int) {
    TERMINATION_REQUESTED.store(true, std::sync::atomic::Ordering::Relaxed);
    let i = usize::from(signal == libc::SIGTERM);
    let previous = PREVIOUS_HANDLERS[i].load(std::sync::atomic::Ordering::Relaxed);
    if previous != libc::SIG_DFL && previous != libc::SIG_IGN && previous != 0 {
        // SAFETY: `previous` is the handler sigaction reported for this signal, with its arity.
        unsafe {
            if PREVIOUS_SIGINFO[i].load(std::sync::atomic::Ordering::Relaxed) {
                let f: extern "C" fn(libc::c_int, *mut libc::siginfo_t, *mut libc::c_void) = std::mem::transmute(previous);
                f(signal, std::ptr::null_mut(), std::ptr::null_mut());
            } else {
                let f: extern "C" fn(libc::c_int) = std::mem::transmute(previous);
                f(signal);
            }
        }
    }
}

/// Remembers SIGINT / SIGTERM in [`TERMINATION_REQUESTED`] from the signal handler itself, then
/// calls iceoryx2's handler. iceoryx2 keeps only the last signal and hands it to whichever of its
/// calls asks first (a wait interrupted by the signal may consume it), so a loop that checks
/// [`Transport::termination_requested`] could otherwise miss a Ctrl-C.
fn install_termination_flag() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        for (i, signal) in [libc::SIGINT, libc::SIGTERM].into_iter().enumerate() {
            // SAFETY: plain sigaction calls with zeroed, then filled, structs.
            unsafe {
                let mut old: libc::sigaction = std::mem::zeroed();
                libc::sigaction(signal, std::ptr::null(), &mut old);
                PREVIOUS_HANDLERS[i].store(old.sa_sigaction, std::sync::atomic::Ordering::Relaxed);
                PREVIOUS_SIGINFO[i].store(old.sa_flags & libc::SA_SIGINFO != 0, std::sync::atomic::Ordering::Relaxed);
                let mut new: libc::sigaction = std::mem::zeroed();
                new.sa_sigaction = on_termination as extern "C" fn(libc::c_int) as usize;
                new.sa_flags = old.sa_flags & !libc::SA_SIGINFO;
                libc::sigemptyset(&mut new.sa_mask);
                libc::sigaction(signal, &new, std::ptr::null_mut());
            }
        }
    });
}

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
        // Dead nodes are cleaned below, once their unfinished tags are gone.
        config.global.node.cleanup_dead_nodes_on_creation = false;
        let node_name = NodeName::new(process).map_err(|e| setup("node name", process, e))?;
        let mode = if handle_signals { SignalHandlingMode::HandleTerminationRequests } else { SignalHandlingMode::Disabled };
        let node = NodeBuilder::new().name(&node_name).config(&config).signal_handling_mode(mode).create::<Ipc>().map_err(|e| setup("node", process, e))?;
        restrict_shm_files(namespace.as_str());
        if handle_signals {
            install_termination_flag();
        }
        remove_unfinished_tags(node.config());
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
        Ok(Self { node, namespace: namespace.clone(), process: process.to_owned(), inbox, peers: Default::default(), incarnation: random_u64(), _teardown })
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

    /// Whether SIGINT/SIGTERM was received. Sticky: iceoryx2 reports a signal once, so the answer
    /// is remembered for the whole process.
    pub fn termination_requested(&self) -> bool {
        if TERMINATION_REQUESTED.load(std::sync::atomic::Ordering::Relaxed) {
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
        remove_unfinished_tags(self.node.config());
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

/// What [`sweep_stale_namespaces`] removed.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Sweep {
    /// Namespaces whose files were removed (none of their processes is alive).
    pub namespaces: Vec<String>,
    /// Dead processes (iceoryx2 nodes) whose resources were removed with them.
    pub dead_nodes: u64,
}

/// Removes what iceoryx2 keeps of experiments none of whose processes is alive (a crash, a
/// kill -9): their dead nodes' resources and the namespace's management file. A namespace with any
/// live process is left alone. The buffer-server calls it at start; a supervisor may too.
pub fn sweep_stale_namespaces() -> Sweep {
    let mut sweep = Sweep { dead_nodes: remove_orphan_node_folders(), ..Sweep::default() };
    for ns in namespaces_on_disk() {
        let Ok(namespace) = Namespace::new(&ns) else { continue };
        let Ok(mut config) = domain_config(&namespace) else { continue };
        if alive_nodes(&config, None) > 0 {
            continue;
        }
        // A node of our own in the domain removes the dead ones as it is created.
        config.global.node.cleanup_dead_nodes_on_creation = false;
        if let Ok(node) = NodeBuilder::new().config(&config).signal_handling_mode(SignalHandlingMode::Disabled).create::<Ipc>() {
            restrict_shm_files(&ns);
            remove_unfinished_tags(&config);
            // Waits for another process (another starting server) cleaning the same dead node.
            sweep.dead_nodes += node.blocking_cleanup_dead_nodes(Duration::from_secs(2)).cleanups;
            let own = node.id().value();
            let alone = alive_nodes(&config, Some(own)) == 0;
            drop(node);
            if alone {
                sweep.dead_nodes += remove_dead_node_remnants(&config);
                remove_management_file(&config);
                remove_event_sockets(&ns);
                remove_shm_files(&ns);
                crate::control::ServerStopped::clear(&namespace);
                sweep.namespaces.push(ns);
            }
        }
    }
    sweep
}

/// Removes the tags that dead nodes of the domain of `config` were creating when they were killed.
/// iceoryx2 makes a tag (of a node's port, of a service it uses, its details) as a file in the
/// node's folder with the permissions of one being written (owner read-write), and sets them to
/// owner read-only when it is done; it lists only finished tags. A process killed in between
/// leaves a file its clean-up never lists, so that clean-up fails on the node's folder not being
/// empty, each time it is tried, and the folder stays forever. What the unfinished tag was to
/// name was never made (the tag comes first), so removing the file loses nothing, and the next
/// clean-up of the node goes through.
fn remove_unfinished_tags(config: &iceoryx2::config::Config) {
    use std::os::unix::fs::PermissionsExt;
    let prefix = config.global.prefix.to_string();
    let nodes = iceoryx_root().join("nodes");
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            use iceoryx2::node::NodeView;
            let folder = nodes.join(view.id().value().to_string());
            for entry in std::fs::read_dir(&folder).into_iter().flatten().flatten() {
                let ours = entry.file_name().to_str().is_some_and(|n| n.starts_with(&prefix));
                let Ok(meta) = entry.metadata() else { continue };
                if ours && meta.is_file() && meta.permissions().mode() & 0o777 == 0o600 {
                    let _ = std::fs::remove_file(entry.path());
                }
            }
        }
        CallbackProgression::Continue
    });
}

/// Removes by hand what is left of the dead nodes of the domain of `config` that iceoryx2's
/// clean-up did not remove: their folder and their monitor (`<root>/nodes/<prefix><id>.node_monitor`
/// and its `_context` and `_owner_lock`). A clean-up that failed once (before
/// [`remove_unfinished_tags`], or killed halfway) leaves the owner lock, and iceoryx2 takes the node
/// as being cleaned by another process from then on. Called only for a domain with no live node;
/// returns how many nodes it removed.
fn remove_dead_node_remnants(config: &iceoryx2::config::Config) -> u64 {
    let prefix = config.global.prefix.to_string();
    let nodes = iceoryx_root().join("nodes");
    let mut dead = Vec::new();
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            use iceoryx2::node::NodeView;
            dead.push(view.id().value());
        }
        CallbackProgression::Continue
    });
    let mut removed = 0;
    for id in &dead {
        let folder = nodes.join(id.to_string());
        let files: Vec<_> = std::fs::read_dir(&folder).into_iter().flatten().flatten().collect();
        // A folder holding anything not of this domain is not ours to remove.
        if !files.iter().all(|f| f.file_name().to_str().is_some_and(|n| n.starts_with(&prefix))) {
            continue;
        }
        files.iter().for_each(|f| drop(std::fs::remove_file(f.path())));
        let _ = std::fs::remove_dir(&folder);
        let monitor = format!("{prefix}{id}.node_monitor");
        for entry in std::fs::read_dir(&nodes).into_iter().flatten().flatten() {
            if entry.file_name().to_str().is_some_and(|n| n.strip_prefix(&monitor).is_some_and(|rest| ["", "_context", "_owner_lock"].contains(&rest))) {
                let _ = std::fs::remove_file(entry.path());
            }
        }
        removed += 1;
    }
    removed
}

/// How old a node's folder without a monitor must be to be taken as left by a killed process, not
/// as one being created (iceoryx2 writes the folder's details first and the monitor right after).
const ORPHAN_NODE_AGE: Duration = Duration::from_secs(60);

/// Removes node folders of tandem's domains (`<root>/nodes/<id>/tandem_…`) that no monitor names
/// and whose files are all unfinished: a process killed while iceoryx2 was writing its node's
/// details, before the monitor that iceoryx2 lists nodes by existed, so nothing of iceoryx2 ever
/// finds them. Returns how many it removed.
fn remove_orphan_node_folders() -> u64 {
    use std::os::unix::fs::PermissionsExt;
    let nodes = iceoryx_root().join("nodes");
    let entries: Vec<_> = std::fs::read_dir(&nodes).into_iter().flatten().flatten().collect();
    let monitored: std::collections::HashSet<String> = entries
        .iter()
        .filter_map(|e| Some(e.file_name().to_str()?.strip_prefix("tandem_")?.strip_suffix(".node_monitor")?.rsplit_once('_')?.1.to_owned()))
        .collect();
    let mut removed = 0;
    for folder in entries.iter().filter(|e| e.file_type().is_ok_and(|t| t.is_dir())) {
        let id = folder.file_name().to_string_lossy().into_owned();
        let old = folder.metadata().and_then(|m| m.modified()).is_ok_and(|t| t.elapsed().is_ok_and(|age| age > ORPHAN_NODE_AGE));
        if monitored.contains(&id) || !old || !id.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        let files: Vec<_> = std::fs::read_dir(folder.path()).into_iter().flatten().flatten().collect();
        let unfinished = |f: &std::fs::DirEntry| {
            let ours = f.file_name().to_str().is_some_and(|n| n.starts_with("tandem_"));
            ours && f.metadata().is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o777 == 0o600)
        };
        if files.iter().all(unfinished) {
            files.iter().for_each(|f| drop(std::fs::remove_file(f.path())));
            removed += u64::from(std::fs::remove_dir(folder.path()).is_ok());
        }
    }
    removed
}

/// The namespace of an iceoryx2 file in the shared-memory folder: its name is
/// `tandem_<ns>_<40 hex digits>_…` (the management file, data segments, …).
fn shm_namespace(name: &str) -> Option<&str> {
    let rest = name.strip_prefix("tandem_")?;
    let mut at = 0;
    for part in rest.split('_') {
        if part.len() == 40 && part.bytes().all(|b| b.is_ascii_hexdigit()) && at > 0 {
            return Some(&rest[..at - 1]);
        }
        at += part.len() + 1;
    }
    None
}

/// Takes the group and other permission bits off the shared-memory files of `namespace` that this
/// user owns. iceoryx2 (0.10, no setting for it) makes the namespace's management file, the node
/// counter `tandem_<ns>_…_node.<version>.global_mgmt`, readable and writable by every local user
/// (`enable_global_access`), while all its other files are the owner's only. Called right after a
/// node is created, which creates that file if it was not there. Symbolic links and files of other
/// users are left alone.
fn restrict_shm_files(namespace: &str) {
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt, PermissionsExt};
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    for entry in std::fs::read_dir("/dev/shm").into_iter().flatten().flatten() {
        if entry.file_name().to_str().and_then(shm_namespace) != Some(namespace) {
            continue;
        }
        // Opened without following a link, the mode changed through the descriptor: the file
        // checked is the file changed.
        let opened = std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK).open(entry.path());
        let Ok(file) = opened else { continue };
        let Ok(meta) = file.metadata() else { continue };
        let mode = meta.permissions().mode() & 0o7777;
        if !meta.is_file() || meta.uid() != me || mode & 0o077 == 0 {
            continue;
        }
        if let Err(e) = file.set_permissions(std::fs::Permissions::from_mode(mode & !0o077)) {
            tracing::warn!(file = %entry.path().display(), error = %e, "could not make a shared-memory file of the namespace private");
        }
    }
}

/// Removes the files of `namespace` left in the shared-memory folder (e.g. a data segment whose
/// creation failed half-way), once no process of it is left.
fn remove_shm_files(namespace: &str) {
    for entry in std::fs::read_dir("/dev/shm").into_iter().flatten().flatten() {
        if entry.file_name().to_str().and_then(shm_namespace) == Some(namespace) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// iceoryx2's folder of node, service and event files.
fn iceoryx_root() -> std::path::PathBuf {
    std::path::PathBuf::from(iceoryx2::config::Config::default().global.root_path().to_string())
}

/// Whether `name` is `<digits>.event`: the event socket of a listener, which iceoryx2 leaves in
/// its folder when the listener's process is killed.
fn is_event_socket(name: &str) -> bool {
    name.strip_suffix(".event").is_some_and(|id| !id.is_empty() && id.bytes().all(|b| b.is_ascii_digit()))
}

/// Removes the event sockets of `namespace`'s killed listeners (once no process of it is left).
fn remove_event_sockets(namespace: &str) {
    let root = iceoryx_root();
    let prefix = format!("tandem_{namespace}_");
    for entry in std::fs::read_dir(&root).into_iter().flatten().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.strip_prefix(&prefix).is_some_and(is_event_socket) {
            let _ = std::fs::remove_file(entry.path());
        }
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

/// Namespaces that files are held of: in the shared-memory folder, iceoryx2's
/// (`tandem_<ns>_<40 hex>_…`: the management file, data segments) and a server's stop reason;
/// in iceoryx2's folder, a killed listener's event socket or a node's details
/// (`<root>/nodes/<id>/tandem_<ns>_node.details`).
fn namespaces_on_disk() -> Vec<String> {
    let names = |dir: &std::path::Path| -> Vec<String> {
        std::fs::read_dir(dir).map(|d| d.flatten().filter_map(|e| e.file_name().into_string().ok()).collect()).unwrap_or_default()
    };
    let shm = names(std::path::Path::new("/dev/shm"));
    let mut out: Vec<String> = shm.iter().filter_map(|n| shm_namespace(n).map(str::to_owned)).collect();
    out.extend(shm.iter().filter_map(|n| Some(n.strip_prefix("tandem_")?.strip_suffix("_buffer-server.stopped")?.to_owned())));
    let root = iceoryx_root();
    out.extend(names(&root).iter().filter_map(|f| Some(f.strip_prefix("tandem_")?.rsplit_once('_').filter(|(_, id)| is_event_socket(id))?.0.to_owned())));
    let nodes = root.join("nodes");
    // A node's monitor, `<root>/nodes/tandem_<ns>_<id>.node_monitor`: what iceoryx2 lists nodes by.
    out.extend(names(&nodes).iter().filter_map(|f| Some(f.strip_prefix("tandem_")?.strip_suffix(".node_monitor")?.rsplit_once('_')?.0.to_owned())));
    for node in names(&nodes) {
        for file in names(&nodes.join(node)) {
            if let Some(ns) = file.strip_prefix("tandem_").and_then(|f| f.strip_suffix("_node.details")) {
                out.push(ns.to_owned());
            }
        }
    }
    out.sort();
    out.dedup();
    out
}

fn inbox_service(namespace: &Namespace, process: &str) -> String {
    namespace.service(&format!("inbox/{process}"))
}

/// Settings shared by the writer and readers of a stream; both sides must use the same values.
#[derive(Debug, Clone)]
pub struct StreamOptions {
    /// Largest payload a frame may carry, in bytes.
    pub max_payload: usize,
    /// Frames a reader can hold before the writer blocks.
    pub reader_buffer: usize,
    /// Most readers at once.
    pub max_readers: usize,
    /// The writer wakes readers at least every this many frames (and on [`StreamWriter::flush`]).
    /// Must not exceed `reader_buffer`, or a sleeping reader could leave the writer blocked.
    pub notify_every: u32,
    /// How long a blocked send waits on one reader before the writer checks for dead readers and resends.
    pub stall_timeout: Duration,
    /// If set, a frame that could not be delivered within this time fails with an error instead
    /// of blocking on (a server must not hang on one client). `None`: block as long as it takes.
    pub give_up_after: Option<Duration>,
    /// Let the writer's shared memory grow (power-of-two steps) when a frame exceeds `max_payload`.
    pub growable: bool,
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self {
            max_payload: 1 << 16,
            reader_buffer: 256,
            max_readers: 8,
            notify_every: 64,
            stall_timeout: Duration::from_secs(1),
            give_up_after: None,
            growable: false,
        }
    }
}

impl StreamOptions {
    /// A learner's action stream to the actors it leases: small frames, every flush wakes the
    /// actors, and the learner gives up on an actor that does not read within 10 s.
    pub fn for_actions() -> Self {
        Self { max_payload: 4096, give_up_after: Some(Duration::from_secs(10)), ..Self::default() }
    }

    /// The batch stream of one learner: large frames (memory grows with the largest batch), few in
    /// flight, every frame wakes the reader, and the server gives up on a learner that does not
    /// read within 10 s.
    pub fn for_batches() -> Self {
        Self {
            max_payload: 1 << 20,
            growable: true,
            reader_buffer: 2,
            max_readers: 2,
            notify_every: 1,
            stall_timeout: Duration::from_millis(500),
            give_up_after: Some(Duration::from_secs(10)),
        }
    }
}

impl StreamOptions {
    /// An Active learner's world-model stream to its `tandem_same_wm` twins: one frame per
    /// update (memory grows with the model), at most two in flight per reader (back-pressure, no
    /// update skipped). A send that a reader has not taken within `stall_timeout` returns
    /// [`TransportError::Stalled`], so the writer can keep its other duties while it waits and
    /// publish the frame again.
    pub fn for_world_models() -> Self {
        Self {
            max_payload: 1 << 20,
            growable: true,
            reader_buffer: 2,
            max_readers: 4,
            notify_every: 1,
            stall_timeout: Duration::from_millis(500),
            give_up_after: Some(Duration::ZERO),
        }
    }
}

/// Hello of a reader: where to wake it.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("tandem::StreamHello")]
pub struct StreamHello {
    /// The reader process's [`Transport::incarnation`].
    pub incarnation: u64,
    pub inbox_len: u32,
    pub inbox: [u8; 64],
}

/// Answer to a hello: the writer's epoch and the first frame promised to the reader.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("tandem::StreamWelcome")]
pub struct StreamWelcome {
    pub epoch: u64,
    pub first_stream_seq: u64,
    /// The writer process's [`Transport::incarnation`].
    pub writer_incarnation: u64,
}

fn stream_service(
    transport: &Transport,
    service: &str,
    opts: &StreamOptions,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>, TransportError> {
    transport
        .node()
        .service_builder(&service_name(service)?)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .payload_alignment(Alignment::new(8).expect("8 is a power of two"))
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(opts.reader_buffer)
        .subscriber_max_borrowed_samples(opts.reader_buffer.min(64))
        .max_subscribers(opts.max_readers)
        .max_publishers(2)
        .open_or_create()
        .map_err(|e| setup("stream", service, e))
}

fn hello_service(
    transport: &Transport,
    service: &str,
) -> Result<iceoryx2::service::port_factory::request_response::PortFactory<Ipc, StreamHello, (), StreamWelcome, ()>, TransportError> {
    let name = format!("{service}/hello");
    transport
        .node()
        .service_builder(&service_name(&name)?)
        .request_response::<StreamHello, StreamWelcome>()
        .max_clients(16)
        .max_servers(2)
        .open_or_create()
        .map_err(|e| setup("stream hello service", &name, e))
}

/// The single writer of a stream.
pub struct StreamWriter {
    service: String,
    opts: StreamOptions,
    publisher: Publisher<Ipc, [u8], FrameHeader>,
    hello: Server<Ipc, StreamHello, (), StreamWelcome, ()>,
    /// Inboxes of the readers that completed the handshake.
    readers: Vec<String>,
    /// The incarnation of each reader's latest handshake: a reader that died stays in `readers`
    /// until a process of its name says hello again.
    reader_incarnations: HashMap<String, u64>,
    /// This process's incarnation, sent in welcomes.
    incarnation: u64,
    epoch: u64,
    next_stream_seq: u64,
    since_notify: u32,
    /// Readers the last frame reached (0: nobody is listening any more).
    last_recipients: usize,
    /// Number of resends after a stalled reader (diagnostics).
    pub resends: u64,
    /// Whether `publish` answers pending hellos itself (see [`StreamWriter::accept_only_when_asked`]).
    auto_accept: bool,
}

impl StreamWriter {
    pub fn create(transport: &Transport, service: &str, opts: StreamOptions) -> Result<Self, TransportError> {
        assert!(opts.notify_every as usize <= opts.reader_buffer, "notify_every must not exceed reader_buffer");
        let ps = stream_service(transport, service, &opts)?;
        let stall = opts.stall_timeout;
        let publisher = ps
            .publisher_builder()
            .initial_max_slice_len(opts.max_payload)
            .allocation_strategy(if opts.growable { AllocationStrategy::PowerOfTwo } else { AllocationStrategy::Static })
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(
                move |info: &iceoryx2::port::BackpressureInfo| {
                    if info.elapsed_time > stall {
                        BackpressureAction::DiscardDataAndFail
                    } else {
                        BackpressureAction::Retry
                    }
                },
            )
            .create()
            .map_err(|e| setup("stream writer", service, e))?;
        let hello = hello_service(transport, service)?.server_builder().create().map_err(|e| setup("stream hello server", service, e))?;
        Ok(Self {
            service: service.to_owned(),
            opts,
            publisher,
            hello,
            readers: Vec::new(),
            reader_incarnations: HashMap::new(),
            incarnation: transport.incarnation(),
            epoch: random_u64(),
            next_stream_seq: 0,
            since_notify: 0,
            last_recipients: 0,
            resends: 0,
            auto_accept: true,
        })
    }

    pub fn service(&self) -> &str {
        &self.service
    }

    /// Readers that completed the handshake (by inbox).
    pub fn readers(&self) -> &[String] {
        &self.readers
    }

    /// The incarnation of the process `inbox` at its latest handshake (see
    /// [`Transport::incarnation`]): whether the reader of that name is the process now running, or
    /// a predecessor that died.
    pub fn reader_incarnation(&self, inbox: &str) -> Option<u64> {
        self.reader_incarnations.get(inbox).copied()
    }

    /// How many readers the last published frame reached. 0 after a handshake means every reader
    /// is gone (e.g. the buffer-server died): what was published since is not promised to anyone.
    pub fn last_recipients(&self) -> usize {
        self.last_recipients
    }

    /// Forgets the readers that completed a handshake, so [`StreamWriter::wait_for_readers`] waits
    /// for new ones (after the old ones died).
    pub fn forget_readers(&mut self) {
        self.readers.clear();
        self.reader_incarnations.clear();
    }

    /// Readers are accepted only by [`StreamWriter::accept_readers`], never inside `publish`: the
    /// writer then decides what a new reader gets first (the world-model stream resends its kept
    /// frames to a restarted twin before the next one).
    pub fn accept_only_when_asked(&mut self) {
        self.auto_accept = false;
    }

    /// The `stream_seq` the next frame will get.
    pub fn next_stream_seq(&self) -> u64 {
        self.next_stream_seq
    }

    /// Answers pending hellos: connects to the new readers and promises them the next frame on.
    pub fn accept_readers(&mut self, transport: &Transport) -> Result<usize, TransportError> {
        let mut accepted = 0;
        loop {
            let request = self.hello.receive().map_err(|e| TransportError::Receive { service: self.service.clone(), detail: format!("{e:?}") })?;
            let Some(request) = request else { break };
            let hello = *request.payload();
            let len = (hello.inbox_len as usize).min(hello.inbox.len());
            let Ok(inbox) = std::str::from_utf8(&hello.inbox[..len]).map(str::to_owned) else {
                tracing::warn!(service = %self.service, "ignored a hello with a non-UTF-8 inbox name");
                continue;
            };
            // Connect before promising: frames sent from here on reach the new subscriber.
            self.publisher.update_connections().map_err(|e| setup("stream connection", &self.service, e))?;
            let welcome = StreamWelcome { epoch: self.epoch, first_stream_seq: self.next_stream_seq, writer_incarnation: self.incarnation };
            if request.send_copy(welcome).is_err() {
                continue;
            }
            transport.notify(&inbox);
            self.reader_incarnations.insert(inbox.clone(), hello.incarnation);
            if !self.readers.contains(&inbox) {
                self.readers.push(inbox);
            }
            accepted += 1;
        }
        Ok(accepted)
    }

    /// Blocks until `n` readers completed the handshake, serving hellos meanwhile.
    pub fn wait_for_readers(&mut self, transport: &Transport, n: usize, timeout: Duration) -> Result<(), TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            self.accept_readers(transport)?;
            if self.readers.len() >= n {
                return Ok(());
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(timeout_error("readers", self.service.clone(), transport, timeout));
            }
            transport.wait((deadline - now).min(Duration::from_millis(100)))?;
        }
    }

    /// Publishes one frame. Blocks while a reader's buffer is full (backpressure, never overwrite).
    /// Returns the frame's `stream_seq`.
    pub fn publish(&mut self, transport: &Transport, kind: PayloadKind, seq: u64, payload: &[u8]) -> Result<u64, TransportError> {
        // SAFETY: the closure initialises all `payload.len()` bytes of the loan.
        unsafe {
            self.publish_in_place(transport, kind, seq, payload.len(), |out| {
                std::ptr::copy_nonoverlapping(payload.as_ptr(), out.as_mut_ptr().cast::<u8>(), payload.len());
            })
        }
    }

    /// Publishes one frame of `len` bytes that `fill` writes directly into shared memory (no copy).
    /// `fill` may be called again if the frame has to be resent after a stalled reader.
    ///
    /// # Safety
    /// `fill` must initialise every one of the `len` bytes it is given.
    pub unsafe fn publish_in_place(
        &mut self,
        transport: &Transport,
        kind: PayloadKind,
        seq: u64,
        len: usize,
        mut fill: impl FnMut(&mut [std::mem::MaybeUninit<u8>]),
    ) -> Result<u64, TransportError> {
        if len > self.opts.max_payload && !self.opts.growable {
            return Err(TransportError::Send {
                service: self.service.clone(),
                detail: format!("payload of {len} bytes exceeds the stream's max_payload {}", self.opts.max_payload),
            });
        }
        if self.since_notify == 0 && self.auto_accept {
            self.accept_readers(transport)?;
        }
        let mut header = FrameHeader::new(kind, len as u32);
        header.epoch = self.epoch;
        header.stream_seq = self.next_stream_seq;
        header.seq = seq;
        // Set at the first failed delivery only: the common path reads no clock.
        let mut stalled_since: Option<Instant> = None;
        loop {
            let mut sample =
                self.publisher.loan_slice_uninit(len).map_err(|e| TransportError::Send { service: self.service.clone(), detail: format!("loan: {e:?}") })?;
            *sample.user_header_mut() = header;
            fill(sample.payload_mut());
            // SAFETY: the caller's contract: `fill` initialised all `len` bytes.
            let sample = unsafe { sample.assume_init() };
            match sample.send() {
                Ok(n) => {
                    self.last_recipients = n;
                    break;
                }
                Err(iceoryx2::port::SendError::UnableToDeliver) => {
                    // A reader stalled past stall_timeout: maybe it died. Clean up and resend; readers
                    // that already have this frame drop the copy by its stream_seq.
                    self.resends += 1;
                    let cleaned = transport.cleanup_dead_nodes();
                    self.notify_readers(transport);
                    if transport.termination_requested() {
                        return Err(TransportError::Terminated);
                    }
                    // The first failure came after one stall_timeout already.
                    let since = *stalled_since.get_or_insert_with(|| Instant::now() - self.opts.stall_timeout);
                    if self.opts.give_up_after.is_some_and(|limit| since.elapsed() > limit) {
                        return Err(TransportError::Stalled { service: self.service.clone(), waited: since.elapsed() });
                    }
                    tracing::debug!(service = %self.service, cleaned, "reader stalled; resending");
                }
                Err(e) => return Err(TransportError::Send { service: self.service.clone(), detail: format!("{e:?}") }),
            }
        }
        self.next_stream_seq += 1;
        self.since_notify += 1;
        if self.since_notify >= self.opts.notify_every {
            self.notify_readers(transport);
        }
        Ok(header.stream_seq)
    }

    /// Wakes all readers now (call after the last frame of a burst).
    pub fn flush(&mut self, transport: &Transport) {
        self.notify_readers(transport);
    }

    fn notify_readers(&mut self, transport: &Transport) {
        for r in &self.readers {
            transport.notify(r);
        }
        self.since_notify = 0;
    }
}

/// Counters of a [`StreamReader`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReaderStats {
    /// Frames handed to the caller.
    pub delivered: u64,
    /// Frames dropped because their `stream_seq` was already delivered (resends).
    pub redelivered: u64,
    /// Frames missing between two delivered ones (should stay 0).
    pub gaps: u64,
    /// Frames dropped because they preceded the promise of the handshake.
    pub unpromised: u64,
    /// Frames that failed header validation.
    pub invalid: u64,
    /// Times the writer restarted (a new epoch).
    pub writer_restarts: u64,
}

/// Longest time [`StreamReader::recv`] keeps checking (yielding the CPU) before it sleeps.
pub const MAX_SPIN: Duration = Duration::from_micros(100);
const MIN_SPIN: Duration = Duration::from_micros(1);

/// One received frame, read in place from shared memory until dropped.
pub struct Frame {
    sample: Sample<Ipc, [u8], FrameHeader>,
}

impl Frame {
    pub fn header(&self) -> &FrameHeader {
        self.sample.user_header()
    }
    /// The payload bytes (exactly `payload_len`, validated).
    pub fn payload(&self) -> &[u8] {
        &self.sample.payload()[..self.header().payload_len as usize]
    }
}

/// A reader of a stream. Everything from [`StreamReader::first_promised`] on arrives once, in order.
pub struct StreamReader {
    service: String,
    subscriber: Subscriber<Ipc, [u8], FrameHeader>,
    epoch: u64,
    /// The writer process's incarnation at the handshake.
    writer_incarnation: u64,
    first_promised: u64,
    next_expected: u64,
    stats: ReaderStats,
    /// Current spin budget of [`StreamReader::recv`].
    spin: Duration,
}

impl StreamReader {
    /// Connects to the stream `service` whose writer runs in process `writer_process`, and completes
    /// the handshake within `timeout` (the writer may start later, within that time).
    pub fn connect(transport: &Transport, service: &str, writer_process: &str, opts: &StreamOptions, timeout: Duration) -> Result<Self, TransportError> {
        let mut pending = PendingReader::start(transport, service, writer_process, opts, timeout)?;
        loop {
            pending = match pending.poll(transport)? {
                Polled::Ready(reader) => return Ok(reader),
                Polled::Pending(p) => p,
            };
            transport.wait(pending.next_wake())?;
        }
    }

    pub fn service(&self) -> &str {
        &self.service
    }

    /// The writer process's [`Transport::incarnation`] at the handshake.
    pub fn writer_incarnation(&self) -> u64 {
        self.writer_incarnation
    }

    /// The first `stream_seq` the writer promised to this reader.
    pub fn first_promised(&self) -> u64 {
        self.first_promised
    }

    pub fn stats(&self) -> ReaderStats {
        self.stats
    }

    /// Returns the next frame if one is there (never blocks). Invalid, unpromised and resent frames
    /// are dropped and counted; gaps are counted and logged.
    pub fn try_recv(&mut self) -> Result<Option<Frame>, TransportError> {
        loop {
            let sample = self.subscriber.receive().map_err(|e| TransportError::Receive { service: self.service.clone(), detail: format!("{e:?}") })?;
            let Some(sample) = sample else { return Ok(None) };
            let header = *sample.user_header();
            if let Err(e) = header.validate(sample.payload().len()) {
                self.stats.invalid += 1;
                tracing::warn!(service = %self.service, error = %e, "dropped an invalid frame");
                continue;
            }
            if header.epoch != self.epoch {
                // The writer restarted: it promised us nothing yet, but a restarted writer starts at 0.
                self.stats.writer_restarts += 1;
                tracing::warn!(service = %self.service, old = self.epoch, new = header.epoch, "stream writer restarted");
                self.epoch = header.epoch;
                self.next_expected = 0;
            }
            let s = header.stream_seq;
            if s < self.next_expected {
                if s < self.first_promised && self.stats.delivered == 0 {
                    self.stats.unpromised += 1;
                } else {
                    self.stats.redelivered += 1;
                }
                continue;
            }
            if s > self.next_expected {
                let missing = s - self.next_expected;
                self.stats.gaps += missing;
                tracing::error!(service = %self.service, expected = self.next_expected, got = s, missing, "gap in stream");
            }
            self.next_expected = s + 1;
            self.stats.delivered += 1;
            return Ok(Some(Frame { sample }));
        }
    }

    /// Waits up to `timeout` for the next frame. It first checks again for a short, adaptive time,
    /// yielding the CPU between checks, and then sleeps on the process inbox until the writer's next
    /// wake-up. The spin budget doubles (up to [`MAX_SPIN`]) each time a frame arrives within it and
    /// halves each time the reader has to sleep: a writer mid-burst costs no event round trip, and
    /// a sparse stream costs next to no spinning.
    pub fn recv(&mut self, transport: &Transport, timeout: Duration) -> Result<Option<Frame>, TransportError> {
        // The common case, a frame waiting, reads no clock.
        if let Some(f) = self.try_recv()? {
            self.spin = (self.spin * 2).clamp(MIN_SPIN, MAX_SPIN);
            return Ok(Some(f));
        }
        let start = Instant::now();
        let deadline = start + timeout;
        let mut slept = false;
        loop {
            if let Some(f) = self.try_recv()? {
                if !slept {
                    self.spin = (self.spin * 2).clamp(MIN_SPIN, MAX_SPIN);
                }
                return Ok(Some(f));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            if !slept && now - start < self.spin {
                std::thread::yield_now();
                continue;
            }
            if !slept {
                self.spin /= 2;
                slept = true;
            }
            transport.wait(deadline - now)?;
        }
    }
}

/// A reader whose handshake is under way; [`PendingReader::poll`] it from an event loop, so that a
/// process serving others never blocks on one slow writer.
pub struct PendingReader {
    service: String,
    writer_process: String,
    subscriber: Subscriber<Ipc, [u8], FrameHeader>,
    client: Client<Ipc, StreamHello, (), StreamWelcome, ()>,
    hello: StreamHello,
    pending: Option<iceoryx2::pending_response::PendingResponse<Ipc, StreamHello, (), StreamWelcome, ()>>,
    retry_at: Instant,
    deadline: Instant,
    timeout: Duration,
}

/// Result of polling a [`PendingReader`].
pub enum Polled {
    Ready(StreamReader),
    Pending(PendingReader),
}

impl PendingReader {
    /// Creates the reader's ports; the first [`PendingReader::poll`] sends the hello (and later polls
    /// resend it while no writer answers).
    pub fn start(transport: &Transport, service: &str, writer_process: &str, opts: &StreamOptions, timeout: Duration) -> Result<Self, TransportError> {
        let ps = stream_service(transport, service, opts)?;
        let subscriber = ps.subscriber_builder().buffer_size(opts.reader_buffer).create().map_err(|e| setup("stream reader", service, e))?;
        let client = hello_service(transport, service)?.client_builder().create().map_err(|e| setup("stream hello client", service, e))?;
        let mut hello = StreamHello { incarnation: transport.incarnation(), inbox_len: 0, inbox: [0; 64] };
        let name = transport.process().as_bytes();
        if name.len() > hello.inbox.len() {
            return Err(setup("stream reader", service, format!("process name {:?} is longer than 64 bytes", transport.process())));
        }
        hello.inbox[..name.len()].copy_from_slice(name);
        hello.inbox_len = name.len() as u32;
        let now = Instant::now();
        Ok(Self {
            service: service.to_owned(),
            writer_process: writer_process.to_owned(),
            subscriber,
            client,
            hello,
            pending: None,
            retry_at: now,
            deadline: now + timeout,
            timeout,
        })
    }

    /// How long a caller may sleep before polling again.
    pub fn next_wake(&self) -> Duration {
        let now = Instant::now();
        (self.retry_at.min(self.deadline).saturating_duration_since(now)).max(Duration::from_millis(1))
    }

    /// Advances the handshake without blocking.
    pub fn poll(mut self, transport: &Transport) -> Result<Polled, TransportError> {
        if let Some(pending) = &self.pending {
            if let Some(resp) = pending.receive().map_err(|e| TransportError::Receive { service: self.service.clone(), detail: format!("{e:?}") })? {
                let welcome = *resp.payload();
                return Ok(Polled::Ready(StreamReader {
                    service: self.service,
                    subscriber: self.subscriber,
                    epoch: welcome.epoch,
                    writer_incarnation: welcome.writer_incarnation,
                    first_promised: welcome.first_stream_seq,
                    next_expected: welcome.first_stream_seq,
                    stats: ReaderStats::default(),
                    spin: MAX_SPIN,
                }));
            }
        }
        let now = Instant::now();
        if now >= self.deadline {
            return Err(timeout_error("the writer's answer to the handshake", self.service, transport, self.timeout));
        }
        if now >= self.retry_at {
            // First hello, or the writer may not have existed yet: connect again and resend.
            self.subscriber.update_connections().map_err(|e| setup("stream reader connection", &self.service, e))?;
            self.pending = Some(send_hello(&self.client, self.hello, &self.service)?);
            transport.notify(&self.writer_process);
            self.retry_at = now + Duration::from_millis(200);
        }
        Ok(Polled::Pending(self))
    }
}

fn send_hello(
    client: &Client<Ipc, StreamHello, (), StreamWelcome, ()>,
    hello: StreamHello,
    service: &str,
) -> Result<iceoryx2::pending_response::PendingResponse<Ipc, StreamHello, (), StreamWelcome, ()>, TransportError> {
    client.send_copy(hello).map_err(|e| TransportError::Send { service: format!("{service}/hello"), detail: format!("{e:?}") })
}

/// Serves msgpack control requests ([`crate::control`]) on one service.
pub struct ControlServer {
    service: String,
    server: Server<Ipc, [u8], (), [u8], ()>,
}

/// A request being handled: its bytes, and where to answer.
pub struct ControlCall {
    service: String,
    request: iceoryx2::active_request::ActiveRequest<Ipc, [u8], (), [u8], ()>,
}

fn control_service(transport: &Transport, service: &str) -> Result<ControlFactory, TransportError> {
    transport
        .node()
        .service_builder(&service_name(service)?)
        .request_response::<[u8], [u8]>()
        .max_clients(64)
        .max_servers(1)
        .max_active_requests_per_client(4)
        .open_or_create()
        .map_err(|e| setup("control service", service, e))
}

/// Requests carry `inbox name (1 byte length + bytes)` in front of the msgpack body.
fn split_inbox(bytes: &[u8]) -> Option<(&str, &[u8])> {
    let (&len, rest) = bytes.split_first()?;
    let len = len as usize;
    if rest.len() < len {
        return None;
    }
    let inbox = std::str::from_utf8(&rest[..len]).ok()?;
    Some((inbox, &rest[len..]))
}

impl ControlServer {
    pub fn create(transport: &Transport, service: &str) -> Result<Self, TransportError> {
        let server = control_service(transport, service)?
            .server_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| {
                setup("control server", service, format!("{e:?} (only one server may serve it: is another buffer-server running in this namespace?)"))
            })?;
        Ok(Self { service: service.to_owned(), server })
    }

    /// The next pending request, if any (never blocks).
    pub fn try_recv(&self) -> Result<Option<ControlCall>, TransportError> {
        let request = self.server.receive().map_err(|e| TransportError::Receive { service: self.service.clone(), detail: format!("{e:?}") })?;
        Ok(request.map(|request| ControlCall { service: self.service.clone(), request }))
    }
}

impl ControlCall {
    /// The msgpack body of the request (`None` if the framing itself is broken).
    pub fn body(&self) -> Option<&[u8]> {
        split_inbox(self.request.payload()).map(|(_, b)| b)
    }

    /// Sends the reply bytes and wakes the requester.
    pub fn reply(self, transport: &Transport, bytes: &[u8]) -> Result<(), TransportError> {
        let inbox = split_inbox(self.request.payload()).map(|(i, _)| i.to_owned());
        let service = &self.service;
        let loan =
            self.request.loan_slice_uninit(bytes.len()).map_err(|e| TransportError::Send { service: service.clone(), detail: format!("loan: {e:?}") })?;
        loan.write_from_slice(bytes).send().map_err(|e| TransportError::Send { service: service.clone(), detail: format!("{e:?}") })?;
        if let Some(inbox) = inbox {
            transport.notify(&inbox);
        }
        Ok(())
    }
}

/// Sends msgpack control requests and waits for the answers.
pub struct ControlClient {
    service: String,
    server_process: String,
    client: Client<Ipc, [u8], (), [u8], ()>,
    /// How long a call waits for a server to appear before it fails with
    /// [`TransportError::NoServer`] (`None`: until its timeout).
    fail_without_server: Option<Duration>,
}

impl ControlClient {
    /// Opens the control service `service`, served by process `server_process`.
    pub fn create(transport: &Transport, service: &str, server_process: &str) -> Result<Self, TransportError> {
        let client = control_service(transport, service)?
            .client_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| setup("control client", service, e))?;
        Ok(Self { service: service.to_owned(), server_process: server_process.to_owned(), client, fail_without_server: None })
    }

    /// For a client that already knows the server: a call rides out an outage of the server
    /// (its timeout does not run while no live server is there; a request the dead server took is
    /// sent again to the one that replaces it) and fails with [`TransportError::NoServer`] once no
    /// live server has been there for `after` (at least 200 ms). An actor uses a second (a server
    /// that is gone is news to act on at once), a learner the time a restart may take.
    pub fn fail_without_server(mut self, after: Duration) -> Self {
        self.fail_without_server = Some(after);
        self
    }

    /// Sends `body` (msgpack) and waits up to `timeout` for the reply bytes. The request is resent
    /// while no server is connected yet (the server may still be starting) and when the server
    /// that took it died without replying.
    pub fn call(&self, transport: &Transport, body: &[u8], timeout: Duration) -> Result<Vec<u8>, TransportError> {
        let inbox = transport.process().as_bytes();
        let mut framed = Vec::with_capacity(1 + inbox.len() + body.len());
        framed.push(inbox.len() as u8);
        framed.extend_from_slice(inbox);
        framed.extend_from_slice(body);
        let mut deadline = Instant::now() + timeout;
        let mut no_server_since: Option<Instant> = None;
        'send: loop {
            self.client.update_connections().map_err(|e| setup("control connection", &self.service, e))?;
            let pending = self
                .client
                .loan_slice_uninit(framed.len())
                .map_err(|e| TransportError::Send { service: self.service.clone(), detail: format!("loan: {e:?}") })?
                .write_from_slice(&framed)
                .send()
                .map_err(|e| TransportError::Send { service: self.service.clone(), detail: format!("{e:?}") })?;
            transport.notify(&self.server_process);
            let mut check_at = Instant::now() + Duration::from_millis(200);
            loop {
                let check = Instant::now() >= check_at;
                if check {
                    check_at = Instant::now() + Duration::from_millis(200);
                    // A server that died holds our request until its node is cleaned up and the
                    // client lets go of its connection; then the request is lost (a restarted
                    // server never saw it) and goes out again.
                    transport.cleanup_dead_nodes();
                    self.client.update_connections().map_err(|e| setup("control connection", &self.service, e))?;
                }
                // Read before the reply: a server lets go of a request once it has replied.
                let connected = pending.is_connected();
                if let Some(resp) = pending.receive().map_err(|e| TransportError::Receive { service: self.service.clone(), detail: format!("{e:?}") })? {
                    return Ok(resp.payload().to_vec());
                }
                let now = Instant::now();
                if now >= deadline {
                    return Err(timeout_error("a control reply", self.service.clone(), transport, timeout));
                }
                if check {
                    let served = connected && (self.fail_without_server.is_none() || transport.process_alive(&self.server_process));
                    if served {
                        no_server_since = None;
                    } else {
                        // Waiting for a server that is not there: Ctrl-C ends the wait at once
                        // (a call to a live server, e.g. a lease given back at shutdown, goes on).
                        if transport.termination_requested() {
                            return Err(TransportError::Terminated);
                        }
                        let since = *no_server_since.get_or_insert(now);
                        if let Some(after) = self.fail_without_server {
                            if now - since >= after {
                                return Err(TransportError::NoServer {
                                    service: self.service.clone(),
                                    process: self.server_process.clone(),
                                    namespace: transport.namespace().to_string(),
                                });
                            }
                            // The server's time to answer starts when one is back.
                            deadline = deadline.max(now + timeout);
                        }
                        if !connected {
                            continue 'send;
                        }
                    }
                }
                transport.wait((deadline - now).min(Duration::from_millis(50)))?;
            }
        }
    }
}

/// This process's instance: random, drawn once per process. A learner sends it with its lease
/// requests and heartbeats, so the buffer-server tells a learner restarted under its id from the
/// one before it (and ends the predecessor's leases at once).
pub fn process_instance() -> u64 {
    static INSTANCE: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *INSTANCE.get_or_init(|| random_u64().max(1))
}

/// A random u64 from the OS, for writer epochs and file identities.
pub fn random_u64() -> u64 {
    let mut buf = [0u8; 8];
    if std::fs::File::open("/dev/urandom").and_then(|mut f| std::io::Read::read_exact(&mut f, &mut buf)).is_ok() {
        return u64::from_le_bytes(buf);
    }
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    t.as_nanos() as u64 ^ ((std::process::id() as u64) << 32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shared_memory_file_of_an_opened_namespace_is_private_to_its_user() {
        use std::os::unix::fs::PermissionsExt;
        let ns = Namespace::new(&format!("t{}perm", std::process::id())).unwrap();
        let transport = Transport::open_leaving_signals(&ns, "perm").unwrap();
        let files: Vec<(String, u32)> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_str().and_then(shm_namespace) == Some(ns.as_str()))
            .map(|e| (e.file_name().into_string().unwrap(), e.metadata().unwrap().permissions().mode() & 0o777))
            .collect();
        assert!(files.iter().any(|(name, _)| name.ends_with("global_mgmt")), "the management file is there: {files:?}");
        let open: Vec<String> = files.iter().filter(|(_, mode)| mode & 0o077 != 0).map(|(name, mode)| format!("{name} {mode:o}")).collect();
        assert!(open.is_empty(), "files others can read or write: {open:?}");
        drop(transport);
    }

    #[test]
    fn shared_memory_file_names_give_their_namespace() {
        let hash = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";
        assert_eq!(shm_namespace(&format!("tandem_a_b-1_{hash}_node.0_10_0.global_mgmt")), Some("a_b-1"));
        assert_eq!(shm_namespace(&format!("tandem_x_{hash}_3169132__0.data")), Some("x"));
        assert_eq!(shm_namespace(&format!("tandem_{hash}_1.data")), None, "no namespace before the hash");
        assert_eq!(shm_namespace("tandem_x_buffer-server.stopped"), None);
        assert_eq!(shm_namespace("other_x_1.data"), None);
    }

    /// A zero (or sub-microsecond) wait used to mean "block until woken" in the socket below the
    /// inbox; an idle process then slept until its next notification (seen as an actor that stopped
    /// polling for 12 s). It must return at once instead.
    #[test]
    fn waits_shorter_than_a_microsecond_do_not_block() {
        let ns = Namespace::new(&format!("t{}w", std::process::id())).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let ns2 = ns.clone();
        std::thread::spawn(move || {
            let transport = Transport::open(&ns2, "waiter").unwrap();
            for d in [Duration::ZERO, Duration::from_nanos(500), Duration::from_micros(1), Duration::from_millis(1)] {
                transport.wait(d).unwrap();
                tx.send(d).unwrap();
            }
        });
        for _ in 0..4 {
            let d = rx.recv_timeout(Duration::from_secs(20)).expect("a short wait blocked");
            assert!(d <= Duration::from_millis(1));
        }
    }

    fn handshake(writer: &mut StreamWriter, w: &Transport, r: &Transport) -> StreamReader {
        let mut pending = PendingReader::start(r, "t/s", "w", &StreamOptions::default(), Duration::from_secs(10)).unwrap();
        loop {
            pending = match pending.poll(r).unwrap() {
                Polled::Ready(reader) => return reader,
                Polled::Pending(p) => p,
            };
            writer.accept_readers(w).unwrap();
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// A reader process killed and started again under its name is a new incarnation: the writer
    /// tells the two apart (the actor starts a lease only for the holder that reads it now).
    #[test]
    fn handshakes_name_each_sides_incarnation_and_a_restarted_reader_replaces_its_predecessor() {
        let ns = Namespace::new(&format!("t{}i", std::process::id())).unwrap();
        let w = Transport::open(&ns, "w").unwrap();
        let mut writer = StreamWriter::create(&w, "t/s", StreamOptions::default()).unwrap();
        let first = Transport::open(&ns, "r").unwrap();
        let reader = handshake(&mut writer, &w, &first);
        assert_eq!(reader.writer_incarnation(), w.incarnation());
        assert_eq!(writer.reader_incarnation("r"), Some(first.incarnation()));
        let old = first.incarnation();
        drop(reader);
        drop(first);
        assert_eq!(writer.readers(), ["r"], "a dead reader stays listed until its name says hello again");
        let again = Transport::open(&ns, "r").unwrap();
        assert_ne!(again.incarnation(), old);
        assert_eq!(writer.reader_incarnation("r"), Some(old), "no hello yet: still the predecessor's");
        let _reader = handshake(&mut writer, &w, &again);
        assert_eq!(writer.reader_incarnation("r"), Some(again.incarnation()));
        assert_eq!(writer.readers(), ["r"]);
    }
}
