//! What crashed experiments leave of iceoryx2's files, and how it is found and removed: dead nodes,
//! unfinished tags, orphan node folders, a dead namespace's management file, event sockets and
//! shared memory.

use super::*;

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
/// live process is left alone, and so is one with no dead node whose files changed within
/// [`QUIET_AGE`] (its processes are tearing down cleanly and remove their own files). The buffer-server calls it at start; a supervisor may too.
pub fn sweep_stale_namespaces() -> Sweep {
    let _one_at_a_time = sweep_lock();
    let mut sweep = Sweep { dead_nodes: remove_orphan_node_folders(), ..Sweep::default() };
    for ns in namespaces_on_disk() {
        let Ok(namespace) = Namespace::new(&ns) else { continue };
        let Ok(mut config) = domain_config(&namespace) else { continue };
        // Alive: in use. No dead node and fresh files: an experiment tearing down cleanly this
        // moment, whose last process removes them; what a teardown failed to remove is old soon.
        if alive_nodes(&config, None) > 0 || (dead_nodes(&config) == 0 && newest_file_age(&ns).is_some_and(|age| age < QUIET_AGE)) {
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
                remove_service_files(&ns);
                remove_shm_files(&ns);
                crate::control::ServerStopped::clear(&namespace);
                sweep.namespaces.push(ns);
            }
        }
    }
    sweep
}

/// How old the newest file of a namespace without dead nodes must be before a sweep takes it.
pub(super) const QUIET_AGE: Duration = Duration::from_secs(60);

/// The dead nodes of the domain of `config` (processes killed without cleaning up).
fn dead_nodes(config: &iceoryx2::config::Config) -> usize {
    let mut dead = 0;
    let _ = Node::<Ipc>::list(config, |state| {
        dead += usize::from(matches!(state, NodeState::Dead(_)));
        CallbackProgression::Continue
    });
    dead
}

/// How long ago the newest file of `namespace` was modified, in the shared-memory folder and in
/// iceoryx2's (services, node monitors and each node's folder); `None` if it has none there.
fn newest_file_age(namespace: &str) -> Option<Duration> {
    let prefix = format!("tandem_{namespace}_");
    let root = iceoryx_root();
    let nodes = root.join("nodes");
    let node_folders = std::fs::read_dir(&nodes).into_iter().flatten().flatten().filter(|e| e.file_type().is_ok_and(|t| t.is_dir())).map(|e| e.path());
    let dirs = [std::path::PathBuf::from("/dev/shm"), root.clone(), root.join("services"), nodes.clone()].into_iter().chain(node_folders);
    dirs.flat_map(|d| std::fs::read_dir(d).into_iter().flatten().flatten())
        .filter(|e| e.file_name().to_str().is_some_and(|n| n.starts_with(&prefix)))
        .filter_map(|e| e.metadata().and_then(|m| m.modified()).ok()?.elapsed().ok())
        .min()
}

/// Held while a sweep runs: sweeps on one machine run one at a time. Two servers starting at once
/// would otherwise clean the same dead namespace together, and one could skip it (the other's
/// node in it looks alive), or remove the node folders the other's clean-up still reads, and
/// report done before it is. `None` where the lock file cannot be opened (the sweep runs anyway).
fn sweep_lock() -> Option<std::fs::File> {
    let path = std::env::temp_dir().join("tandem-sweep.lock");
    let open = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path);
    // Another user's lock file: read-only is enough to lock it.
    let file = open.or_else(|_| std::fs::File::open(&path)).ok()?;
    file.lock().ok()?;
    Some(file)
}

/// Removes the tags that dead nodes of the domain of `config` were creating when they were killed.
/// iceoryx2 makes a tag (of a node's port, of a service it uses) as a file in the
/// node's folder with the permissions of one being written (owner read-write), and sets them to
/// owner read-only when it is done; it lists only finished tags. A process killed in between
/// leaves a file its clean-up never lists, so that clean-up fails on the node's folder not being
/// empty, each time it is tried, and the folder stays forever. What the unfinished tag was to
/// name was never made (the tag comes first), so removing the file loses nothing, and the next
/// clean-up of the node goes through. Called by the sweep, for namespaces with no live process,
/// before their dead nodes are cleaned.
pub(super) fn remove_unfinished_tags(config: &iceoryx2::config::Config) {
    use std::os::unix::fs::PermissionsExt;
    let prefix = config.global.prefix.to_string();
    let (port_tag, service_tag) = (config.global.node.port_tag_suffix.to_string(), config.global.node.service_tag_suffix.to_string());
    let nodes = iceoryx_root().join("nodes");
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            use iceoryx2::node::NodeView;
            let folder = nodes.join(view.id().value().to_string());
            for entry in std::fs::read_dir(&folder).into_iter().flatten().flatten() {
                // Tags only: a node's details file is iceoryx2's (its clean-up reads the node's
                // config from it).
                let tag = |n: &str| n.ends_with(port_tag.as_str()) || n.ends_with(service_tag.as_str());
                let ours = entry.file_name().to_str().is_some_and(|n| n.starts_with(&prefix) && tag(n));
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
pub(super) fn remove_dead_node_remnants(config: &iceoryx2::config::Config) -> u64 {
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
pub(super) const ORPHAN_NODE_AGE: Duration = Duration::from_secs(60);

/// Removes node folders of tandem's domains (`<root>/nodes/<id>/tandem_…`) that no monitor names
/// and whose files are all unfinished: a process killed while iceoryx2 was writing its node's
/// details, before the monitor that iceoryx2 lists nodes by existed, so nothing of iceoryx2 ever
/// finds them. Returns how many it removed.
pub(super) fn remove_orphan_node_folders() -> u64 {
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
pub(super) fn shm_namespace(name: &str) -> Option<&str> {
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
pub(super) fn restrict_shm_files(namespace: &str) {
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
pub(super) fn remove_shm_files(namespace: &str) {
    for entry in std::fs::read_dir("/dev/shm").into_iter().flatten().flatten() {
        if entry.file_name().to_str().and_then(shm_namespace) == Some(namespace) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// iceoryx2's folder of node, service and event files.
pub(super) fn iceoryx_root() -> std::path::PathBuf {
    std::path::PathBuf::from(iceoryx2::config::Config::default().global.root_path().to_string())
}

/// Whether `name` is `<digits>.event`: the event socket of a listener, which iceoryx2 leaves in
/// its folder when the listener's process is killed.
pub(super) fn is_event_socket(name: &str) -> bool {
    name.strip_suffix(".event").is_some_and(|id| !id.is_empty() && id.bytes().all(|b| b.is_ascii_digit()))
}

/// Removes the event sockets of `namespace`'s killed listeners (once no process of it is left).
pub(super) fn remove_event_sockets(namespace: &str) {
    let root = iceoryx_root();
    let prefix = format!("tandem_{namespace}_");
    for entry in std::fs::read_dir(&root).into_iter().flatten().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.strip_prefix(&prefix).is_some_and(is_event_socket) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// Removes the service files (`<root>/services/tandem_<ns>_<40 hex>.service`) of `namespace` that
/// are left once none of its processes is and its dead nodes are cleaned: a process killed while
/// it created a service, before it wrote the tag that makes it the service's owner, leaves a
/// service no clean-up counts as anyone's.
pub(super) fn remove_service_files(namespace: &str) {
    let prefix = format!("tandem_{namespace}_");
    let exact = |name: &str| {
        name.strip_prefix(&prefix).and_then(|r| r.strip_suffix(".service")).is_some_and(|h| h.len() == 40 && h.bytes().all(|b| b.is_ascii_hexdigit()))
    };
    for entry in std::fs::read_dir(iceoryx_root().join("services")).into_iter().flatten().flatten() {
        if entry.file_name().to_str().is_some_and(exact) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// Namespaces that files are held of: in the shared-memory folder, iceoryx2's
/// (`tandem_<ns>_<40 hex>_…`: the management file, data segments) and a server's stop reason;
/// in iceoryx2's folder, a killed listener's event socket or a node's details
/// (`<root>/nodes/<id>/tandem_<ns>_node.details`).
pub(super) fn namespaces_on_disk() -> Vec<String> {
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
