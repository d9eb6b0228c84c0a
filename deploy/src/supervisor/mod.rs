//! Supervision of one experiment's process group: the buffer-server, its actors and its learners,
//! as separate processes.
//!
//! - **Start** in order (server, actors, learners), each after the one before is ready: the server
//!   answers a ping on its control service, an actor is registered with it. No sleeps.
//! - **Watch**: a process that exits on its own is started again after a backoff (1 s, 2 s, 4 s, …,
//!   at most 30 s), at most `max_restarts` times each, every restart logged and counted in
//!   `<run_dir>/supervisor.json`; one that refused what it was given (exit code
//!   [`proto::cli::EXIT_REFUSED`]) is not, and the group stops. Servers and actors are found
//!   again by the others; a learner resumes from its checkpoint. A learner that exits with
//!   success is done; when every learner is done the group is stopped.
//! - **Stop** in reverse order (learners first: they checkpoint and give their leases back; then the
//!   actors, once the server holds their steps; then the server), on Ctrl-C, SIGTERM, the end of
//!   the run or a fatal error: SIGINT, and SIGKILL after a grace period. Then the namespace's
//!   shared-memory files are swept.
//! - **No orphans**: every child runs in a session of its own (a Ctrl-C in the terminal reaches
//!   only the supervisor) with `PR_SET_PDEATHSIG` = SIGTERM, so a supervisor killed with SIGKILL
//!   still takes its group down (each child stops as on SIGTERM: learners checkpoint).
//! - Per-process output in `<run_dir>/logs/<name>.out` (stdout) and `.log` (stderr).
//!
//! One thread: children are forked from the main thread (the one `PR_SET_PDEATHSIG` watches),
//! and tokio's current-thread runtime multiplexes their exits and the signals.
use std::path::PathBuf;
use std::process::ExitStatus;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use proto::names::Namespace;
use serde::{Deserialize, Serialize};
use tokio::signal::unix::{signal, Signal, SignalKind};
use tokio::sync::mpsc;

mod host;
mod ready;
pub mod status;

pub use host::{host_name, pid_alive, process_start, repository_root, sibling, CoreClaim};
use ready::{probe_ready, CancelOnDrop};

/// What a process is to the group.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Server,
    Actor,
    Learner,
}

/// When a started process counts as ready, so the next may start.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Ready {
    /// At once.
    Started,
    /// The buffer-server answers a ping.
    ServerAnswers,
    /// The actor of this id is registered with the buffer-server.
    ActorRegistered(String),
}

/// One process of the group.
#[derive(Debug, Clone)]
pub struct ProcSpec {
    /// Unique in the group; names its log files.
    pub name: String,
    pub role: Role,
    pub program: PathBuf,
    pub args: Vec<String>,
    /// Cores it is pinned to (`OMP_NUM_THREADS` is set to their number); `None`: not pinned.
    pub cores: Option<Vec<usize>>,
    pub ready: Ready,
    /// Started only once these learners (process names) are done; empty: at the group's start.
    pub after: Vec<String>,
    /// A learner's mark of having finished: written when it exits with success on its own; a
    /// learner whose mark exists counts as done and is not started (a study run again skips it).
    pub finished_mark: Option<PathBuf>,
    /// Written into the finished mark beside the exit, `{"exit": "exit code 0", "record": …}`
    /// (a study records the budget the learner trained with); `None`: the mark is the exit alone.
    pub finished_record: Option<serde_json::Value>,
}

/// An experiment's process group, in start order.
#[derive(Debug, Clone)]
pub struct Group {
    pub namespace: Namespace,
    pub run_dir: PathBuf,
    pub procs: Vec<ProcSpec>,
    /// Restarts allowed per process before the group is stopped as failed.
    pub max_restarts: u32,
    /// How long a process may take to become ready.
    pub ready_timeout: Duration,
}

/// How a supervised run ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Every learner finished.
    Finished,
    /// Stopped by SIGINT or SIGTERM (the signal number).
    Interrupted(i32),
    /// A process failed for good (or never became ready); the text says which and how.
    Failed(String),
}

impl Outcome {
    /// 0 finished, 1 failed, 128 + signal when interrupted (130 for Ctrl-C, 143 for SIGTERM).
    pub fn exit_code(&self) -> i32 {
        match self {
            Outcome::Finished => 0,
            Outcome::Failed(_) => 1,
            Outcome::Interrupted(sig) => 128 + sig,
        }
    }
}

/// A child's exit, from its waiter task.
struct Exit {
    slot: usize,
    generation: u32,
    status: std::io::Result<ExitStatus>,
}

/// A process's state in the group (`supervisor.json`'s `state`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum State {
    /// Not started yet: its `after` learner is not done.
    Waiting,
    Starting,
    Running,
    Restarting,
    Done,
    Stopped,
    Failed,
}

/// A process of the group as it stands.
struct Member {
    spec: ProcSpec,
    pid: Option<u32>,
    /// Bumped at every start, so a late exit of an earlier instance is told apart.
    generation: u32,
    restarts: u32,
    state: State,
    last_exit: Option<String>,
    /// Its last exit was a refusal ([`proto::cli::EXIT_REFUSED`]): starting it again cannot help.
    refused: bool,
}

/// Grace after SIGINT before SIGKILL, by role (a learner writes its last checkpoint).
fn grace(role: Role) -> Duration {
    match role {
        Role::Learner => Duration::from_secs(60),
        Role::Actor | Role::Server => Duration::from_secs(30),
    }
}

fn backoff(restarts: u32) -> Duration {
    Duration::from_secs(1u64 << restarts.min(5)).min(Duration::from_secs(30))
}

fn describe(status: &std::io::Result<ExitStatus>) -> String {
    use std::os::unix::process::ExitStatusExt;
    match status {
        Ok(s) => match (s.code(), s.signal()) {
            (Some(code), _) => format!("exit code {code}"),
            (None, Some(sig)) => format!("killed by signal {sig}"),
            _ => format!("{s}"),
        },
        Err(e) => format!("could not be waited for: {e}"),
    }
}

struct Supervisor {
    group: Group,
    members: Vec<Member>,
    exits_tx: mpsc::UnboundedSender<Exit>,
    exits: mpsc::UnboundedReceiver<Exit>,
    sigint: Signal,
    sigterm: Signal,
    logs: PathBuf,
    /// Exits that came while another process was starting, for [`Self::watch`].
    pending: Vec<Exit>,
    /// The group is being stopped: exits from now on are ours, not a learner finishing.
    stopping: bool,
}

/// Why a started process is not ready.
enum NotReady {
    /// It exited (what happened).
    Exited(String),
    /// The group is to stop (a signal, or no readiness in time).
    Stop(Outcome),
}

/// Runs the group to its end (see the module header).
pub async fn supervise(group: Group) -> anyhow::Result<Outcome> {
    let logs = group.run_dir.join("logs");
    std::fs::create_dir_all(&logs).map_err(|e| anyhow::anyhow!("cannot create the log folder {}: {e}", logs.display()))?;
    let (exits_tx, exits) = mpsc::unbounded_channel();
    let members = group
        .procs
        .iter()
        .map(|spec| {
            let state = match &spec.finished_mark {
                Some(mark) if mark.exists() => State::Done,
                _ if !spec.after.is_empty() => State::Waiting,
                _ => State::Starting,
            };
            Member { spec: spec.clone(), pid: None, generation: 0, restarts: 0, state, last_exit: None, refused: false }
        })
        .collect();
    let (sigint, sigterm) = (signal(SignalKind::interrupt())?, signal(SignalKind::terminate())?);
    let mut s = Supervisor { group, members, exits_tx, exits, sigint, sigterm, logs, pending: Vec::new(), stopping: false };
    let outcome = match s.start_all().await {
        Ok(()) => s.watch().await,
        Err(outcome) => outcome,
    };
    s.stop_all().await;
    let sweep = proto::transport::sweep_stale_namespaces();
    tracing::info!(?sweep, "shared-memory files of stopped experiments swept");
    s.write_status(Some(&outcome));
    Ok(outcome)
}

impl Supervisor {
    /// Starts every process in order, each once the one before is ready.
    async fn start_all(&mut self) -> Result<(), Outcome> {
        for slot in 0..self.members.len() {
            if self.members[slot].state != State::Starting {
                continue;
            }
            self.start(slot).map_err(Outcome::Failed)?;
            match self.until_ready(slot).await {
                Ok(()) => {}
                Err(NotReady::Stop(outcome)) => return Err(outcome),
                Err(NotReady::Exited(failed)) => return Err(Outcome::Failed(format!("{failed} while starting; see {}", self.log_of(slot).display()))),
            }
        }
        Ok(())
    }

    /// Forks the process of `slot` (from this thread), its output into the log folder.
    fn start(&mut self, slot: usize) -> Result<(), String> {
        let m = &mut self.members[slot];
        let spec = &m.spec;
        let open = |ext: &str| {
            let path = self.logs.join(format!("{}.{ext}", spec.name));
            std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(|e| format!("cannot open {}: {e}", path.display()))
        };
        let mut cmd = tokio::process::Command::new(&spec.program);
        cmd.args(&spec.args).stdin(std::process::Stdio::null()).stdout(open("out")?).stderr(open("log")?).kill_on_drop(false);
        if let Some(cores) = &spec.cores {
            cmd.env("OMP_NUM_THREADS", cores.len().to_string());
        }
        let parent = std::process::id() as libc::pid_t;
        let cores = spec.cores.clone();
        // SAFETY: only async-signal-safe calls (setsid, prctl, getppid, raise, sched_setaffinity)
        // between fork and exec.
        unsafe {
            cmd.pre_exec(move || {
                libc::setsid();
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                if libc::getppid() != parent {
                    // The supervisor died before the line above: stop as its death would have.
                    libc::raise(libc::SIGTERM);
                }
                if let Some(cores) = &cores {
                    let mut set: libc::cpu_set_t = std::mem::zeroed();
                    for &c in cores {
                        libc::CPU_SET(c, &mut set);
                    }
                    if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                        return Err(std::io::Error::last_os_error());
                    }
                }
                Ok(())
            });
        }
        let mut child = cmd.spawn().map_err(|e| format!("cannot start {} ({}): {e}", spec.name, spec.program.display()))?;
        m.generation += 1;
        m.pid = child.id();
        m.state = State::Starting;
        tracing::info!(process = %spec.name, pid = m.pid.unwrap_or_default(), restarts = m.restarts, "started");
        let (tx, generation) = (self.exits_tx.clone(), m.generation);
        tokio::spawn(async move {
            let status = child.wait().await;
            let _ = tx.send(Exit { slot, generation, status });
        });
        self.write_status(None);
        Ok(())
    }

    /// Waits until `slot` is ready. Exits of other processes meanwhile are kept for [`Self::watch`].
    async fn until_ready(&mut self, slot: usize) -> Result<(), NotReady> {
        let (ready, name) = (self.members[slot].spec.ready.clone(), self.members[slot].spec.name.clone());
        let (ns, timeout, started) = (self.group.namespace.clone(), self.group.ready_timeout, Instant::now());
        // The probe blocks (the transport is synchronous) in a thread of its own; it gives up
        // within a second once this wait ends, however it ends.
        let cancel = Arc::new(AtomicBool::new(false));
        let _stop_probe = CancelOnDrop(cancel.clone());
        let mut probe = tokio::task::spawn_blocking(move || probe_ready(&ns, &ready, timeout, &cancel));
        loop {
            tokio::select! {
                done = &mut probe => {
                    return match done.unwrap_or_else(|e| Err(format!("readiness check panicked: {e}"))) {
                        Ok(()) => {
                            self.members[slot].state = State::Running;
                            tracing::info!(process = %name, seconds = started.elapsed().as_secs_f64(), "ready");
                            self.write_status(None);
                            Ok(())
                        }
                        Err(e) => Err(NotReady::Stop(Outcome::Failed(format!("{name} did not become ready: {e}; see {}", self.log_of(slot).display())))),
                    };
                }
                Some(exit) = self.exits.recv() => {
                    if exit.slot != slot {
                        self.pending.push(exit);
                    } else if let Some(failed) = self.note_exit(&exit) {
                        // The probe gives up on its own: it polls a server that may never answer.
                        return Err(NotReady::Exited(failed));
                    }
                }
                _ = self.sigint.recv() => return Err(NotReady::Stop(Outcome::Interrupted(libc::SIGINT))),
                _ = self.sigterm.recv() => return Err(NotReady::Stop(Outcome::Interrupted(libc::SIGTERM))),
            }
        }
    }

    /// Records an exit of the current instance of a process; returns what happened unless the
    /// process finished (a learner exiting with success). Exits of earlier instances are ignored.
    fn note_exit(&mut self, exit: &Exit) -> Option<String> {
        let m = &mut self.members[exit.slot];
        if exit.generation != m.generation || m.pid.is_none() {
            return None;
        }
        m.pid = None;
        let what = describe(&exit.status);
        m.last_exit = Some(what.clone());
        m.refused = exit.status.as_ref().is_ok_and(|s| s.code() == Some(proto::cli::EXIT_REFUSED));
        // A learner exits 0 on the SIGINT of a stop too: only an exit of its own is a finish.
        let finished = !self.stopping && m.spec.role == Role::Learner && exit.status.as_ref().is_ok_and(|s| s.success());
        m.state = if finished { State::Done } else { State::Failed };
        if let Some(mark) = m.spec.finished_mark.as_ref().filter(|_| finished) {
            let text = match &m.spec.finished_record {
                Some(record) => format!("{}\n", serde_json::json!({ "exit": what, "record": record })),
                None => format!("{what}\n"),
            };
            if let Err(e) = std::fs::write(mark, text) {
                tracing::warn!(file = %mark.display(), error = %e, "cannot mark the learner finished; a study run again starts it again");
            }
        }
        tracing::info!(process = %m.spec.name, exit = %what, "exited");
        self.write_status(None);
        (!finished).then(|| format!("{} exited ({what})", self.members[exit.slot].spec.name))
    }

    /// Watches the running group until every learner is done, a process fails for good, or a signal.
    async fn watch(&mut self) -> Outcome {
        loop {
            if let Err(outcome) = self.start_unblocked().await {
                return outcome;
            }
            if self.members.iter().filter(|m| m.role() == Role::Learner).all(|m| m.state == State::Done) {
                return Outcome::Finished;
            }
            let exit = match self.pending.pop() {
                Some(exit) => exit,
                None => tokio::select! {
                    Some(exit) = self.exits.recv() => exit,
                    _ = self.sigint.recv() => return Outcome::Interrupted(libc::SIGINT),
                    _ = self.sigterm.recv() => return Outcome::Interrupted(libc::SIGTERM),
                },
            };
            let slot = exit.slot;
            let Some(failed) = self.note_exit(&exit) else { continue };
            if let Err(outcome) = self.restart(slot, failed).await {
                return outcome;
            }
        }
    }

    /// Starts every waiting process whose `after` learner is done.
    async fn start_unblocked(&mut self) -> Result<(), Outcome> {
        for slot in 0..self.members.len() {
            let after_done = |after: &String| self.members.iter().any(|m| &m.spec.name == after && m.state == State::Done);
            let unblocked = self.members[slot].state == State::Waiting && self.members[slot].spec.after.iter().all(after_done);
            if !unblocked {
                continue;
            }
            self.start(slot).map_err(Outcome::Failed)?;
            match self.until_ready(slot).await {
                Ok(()) => {}
                Err(NotReady::Stop(outcome)) => return Err(outcome),
                Err(NotReady::Exited(failed)) => self.restart(slot, failed).await?,
            }
        }
        Ok(())
    }

    /// Starts `slot` again after a backoff, as often as its restarts allow (a process that exits
    /// again before it is ready uses up another).
    async fn restart(&mut self, slot: usize, mut failed: String) -> Result<(), Outcome> {
        loop {
            let (name, restarts, log) = (self.members[slot].spec.name.clone(), self.members[slot].restarts, self.log_of(slot));
            if self.members[slot].refused {
                tracing::error!(process = %name, "refused what it was given; not restarting it, stopping the group");
                return Err(Outcome::Failed(format!("{failed}: it refused its arguments, config or folder, so it is not restarted; see {}", log.display())));
            }
            if restarts >= self.group.max_restarts {
                tracing::error!(process = %name, restarts, "restarts used up; stopping the group");
                return Err(Outcome::Failed(format!("{failed}, after {restarts} restarts; see {}", log.display())));
            }
            let wait = backoff(restarts);
            tracing::warn!(process = %name, %failed, restart = restarts + 1, of = self.group.max_restarts, wait_s = wait.as_secs(), "restarting");
            self.members[slot].state = State::Restarting;
            self.members[slot].restarts += 1;
            self.write_status(None);
            tokio::select! {
                _ = tokio::time::sleep(wait) => {}
                _ = self.sigint.recv() => return Err(Outcome::Interrupted(libc::SIGINT)),
                _ = self.sigterm.recv() => return Err(Outcome::Interrupted(libc::SIGTERM)),
            }
            self.start(slot).map_err(Outcome::Failed)?;
            match self.until_ready(slot).await {
                Ok(()) => return Ok(()),
                Err(NotReady::Stop(outcome)) => return Err(outcome),
                Err(NotReady::Exited(again)) => failed = again,
            }
        }
    }

    /// Stops every live process in reverse start order: SIGINT, then SIGKILL after its grace.
    async fn stop_all(&mut self) {
        // Exits that came before the stop are the processes' own.
        for exit in std::mem::take(&mut self.pending) {
            self.note_exit(&exit);
        }
        self.stopping = true;
        for slot in (0..self.members.len()).rev() {
            let Some(pid) = self.members[slot].pid else { continue };
            let (name, role) = (self.members[slot].spec.name.clone(), self.members[slot].role());
            tracing::info!(process = %name, pid, "stopping");
            // SAFETY: plain kill(2) of our own child.
            unsafe { libc::kill(pid as libc::pid_t, libc::SIGINT) };
            let deadline = tokio::time::Instant::now() + grace(role);
            while self.members[slot].pid.is_some() {
                match tokio::time::timeout_at(deadline, self.exits.recv()).await {
                    Ok(Some(exit)) => {
                        self.note_exit(&exit);
                    }
                    Ok(None) => break,
                    Err(_) => {
                        tracing::error!(process = %name, pid, grace_s = grace(role).as_secs(), "did not stop in time; killing it");
                        unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) };
                    }
                }
            }
            // Stopped by us, whatever its exit code said (a learner exits 0 on SIGINT too).
            self.members[slot].state = State::Stopped;
        }
        self.write_status(None);
    }

    fn log_of(&self, slot: usize) -> PathBuf {
        self.logs.join(format!("{}.log", self.members[slot].spec.name))
    }

    /// Rewrites `<run_dir>/supervisor.json` ([`status::StatusFile`]): every process, its state and
    /// restarts, the outcome, and the supervisor itself (pid, start, host).
    fn write_status(&self, outcome: Option<&Outcome>) {
        let processes = self
            .members
            .iter()
            .map(|m| status::ProcessLine {
                name: m.spec.name.clone(),
                role: Some(m.spec.role),
                pid: m.pid,
                state: m.state,
                restarts: m.restarts,
                last_exit: m.last_exit.clone(),
            })
            .collect();
        let me = std::process::id();
        let file = status::StatusFile {
            namespace: self.group.namespace.as_str().to_owned(),
            run_dir: self.group.run_dir.clone(),
            supervisor_pid: Some(me),
            supervisor_start: process_start(me),
            host: Some(host_name()),
            processes,
            outcome: outcome.map(status::OutcomeLine::from),
        };
        if let Err(e) = file.write(&self.group.run_dir) {
            tracing::warn!(file = %self.group.run_dir.join(status::FILE).display(), error = %e, "cannot write the supervisor's status file");
        }
    }
}

impl Member {
    fn role(&self) -> Role {
        self.spec.role
    }
}
