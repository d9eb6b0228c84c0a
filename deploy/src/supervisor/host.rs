//! Facts of this machine and its processes the supervisor and the study read: a process's start
//! time and liveness, the host name, where the binaries are, and the cores an experiment holds.
use std::path::{Path, PathBuf};

/// When process `pid` started, in clock ticks after boot (`/proc/<pid>/stat`'s 22nd field): with
/// the pid it names one process, not a later one that was given the same pid. `None` where it is
/// not running or `/proc` cannot tell.
pub fn process_start(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The fields after the command name, which is in parentheses and may hold anything.
    let rest = stat.rsplit_once(')')?.1;
    rest.split_whitespace().nth(19)?.parse().ok()
}

/// Whether process `pid` is alive: it exists and is no zombie (a killed process its parent has not
/// waited for yet is a zombie, and dead).
pub fn pid_alive(pid: u32) -> bool {
    let Ok(pid_t) = libc::pid_t::try_from(pid) else { return false };
    if pid_t <= 0 {
        return false;
    }
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().next()).is_some_and(|state| state != "Z" && state != "X"),
        Err(_) if Path::new("/proc/self/stat").exists() => false,
        // SAFETY: signal 0 sends nothing; it only asks whether the process exists.
        Err(_) => unsafe { libc::kill(pid_t, 0) == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM) },
    }
}

/// This machine's host name (empty if it cannot be read).
pub fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most `buf.len()` bytes into `buf`.
    if unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } != 0 {
        return String::new();
    }
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

/// The repository this executable was built in: the first folder above it holding `deploy/`.
pub fn repository_root() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    exe.ancestors()
        .find(|d| d.join("deploy/report.py").exists())
        .map(Path::to_path_buf)
        .ok_or_else(|| anyhow::anyhow!("no repository above {} (its deploy/ folder): run the tandem built in the repository", exe.display()))
}

/// Where the workspace's binaries are: beside this executable.
pub fn sibling(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let path = exe.parent().map(Path::to_path_buf).unwrap_or_default().join(name);
    anyhow::ensure!(path.exists(), "{} is missing: build the workspace (cargo build --release --workspace --bins)", path.display());
    Ok(path)
}

/// Cores an experiment's learners hold while it runs, machine-wide: one lock file per core in
/// `<temp>/tandem-cores/`, held with `flock`. Another experiment, of this study or of another
/// `tandem` on the machine, picks cores nobody holds; the locks go with the process that held them,
/// however it ends.
pub struct CoreClaim {
    pub cores: Vec<usize>,
    _locks: Vec<std::fs::File>,
}

impl CoreClaim {
    /// `n` of the cores this process may run on, free ones first. When fewer than `n` are free,
    /// the rest are shared with whoever holds them (logged: learners on shared cores slow each
    /// other down).
    pub fn take(n: usize) -> CoreClaim {
        let allowed = allowed_cores();
        let n = n.clamp(1, allowed.len().max(1));
        let dir = std::env::temp_dir().join("tandem-cores");
        let _ = std::fs::create_dir_all(&dir);
        let (mut cores, mut locks) = (Vec::new(), Vec::new());
        for &c in &allowed {
            if cores.len() == n {
                break;
            }
            let path = dir.join(format!("cpu{c}.lock"));
            let file = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).or_else(|_| std::fs::File::open(&path));
            let Ok(file) = file else { continue };
            use std::os::fd::AsRawFd;
            // SAFETY: flock on a descriptor this function owns.
            if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0 {
                cores.push(c);
                locks.push(file);
            }
        }
        if cores.len() < n {
            let shared: Vec<usize> = allowed.iter().copied().filter(|c| !cores.contains(c)).take(n - cores.len()).collect();
            tracing::warn!(free = ?cores, shared = ?shared, "fewer free cores than study.learner_cores: sharing cores another experiment's learners use");
            cores.extend(shared);
        }
        CoreClaim { cores, _locks: locks }
    }
}

/// The cores this process may run on (a Slurm job's allocation where the cluster binds tasks).
pub fn allowed_cores() -> Vec<usize> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; sched_getaffinity writes at most its size.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    if unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) } != 0 {
        return (0..std::thread::available_parallelism().map_or(1, |n| n.get())).collect();
    }
    (0..libc::CPU_SETSIZE as usize).filter(|&c| unsafe { libc::CPU_ISSET(c, &set) }).collect()
}
