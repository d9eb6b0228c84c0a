//! Helpers for integration tests that start tandem's real binaries as separate processes.
use std::path::PathBuf;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Learner settings that make the `tiny` agent solve `toy/corridor` within a CI test's budget on
/// 2 cores: the `quickstart` preset (`proto/presets/quickstart.toml`), the one `deploy/quickstart`
/// uses.
pub const FAST_LEARNER: &[&str] = &["--preset", "quickstart"];

/// A unique namespace per test, so parallel tests never share iceoryx2 services.
pub fn unique_namespace(test: &str) -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().subsec_nanos();
    let mut ns: String = test.chars().filter(|c| c.is_ascii_alphanumeric()).take(12).collect::<String>().to_lowercase();
    ns.push_str(&format!("-{}-{:x}", std::process::id(), nanos));
    ns.truncate(32);
    ns
}

/// Removes what iceoryx2 leaves behind for a namespace (its 16-byte management file).
pub fn remove_namespace_files(ns: &str) {
    let prefix = format!("tandem_{ns}_");
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// Path of a workspace binary, built by `cargo build --release --bins` next to the test executable.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let dir = exe.parent().and_then(|d| d.parent()).expect("target/<profile> folder");
    let path = dir.join(name);
    assert!(path.exists(), "{} is missing: build the binaries first (cargo build --release --workspace --bins), or run deploy/test", path.display());
    path
}

/// A child process that is killed when dropped, so a failing test leaves no orphans. Its stdout
/// and stderr are read while it runs (by one thread each), so a chatty child (`RUST_LOG=debug`)
/// never blocks on a full pipe.
pub struct Proc {
    pub name: String,
    child: Option<Child>,
    stdout: Option<std::thread::JoinHandle<Vec<u8>>>,
    stderr: Option<std::thread::JoinHandle<Vec<u8>>>,
}

fn drain(mut pipe: impl std::io::Read + Send + 'static) -> std::thread::JoinHandle<Vec<u8>> {
    std::thread::spawn(move || {
        let mut out = Vec::new();
        let _ = pipe.read_to_end(&mut out);
        out
    })
}

impl Proc {
    pub fn spawn(name: &str, cmd: &mut Command) -> Self {
        let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        let stdout = child.stdout.take().map(drain);
        let stderr = child.stderr.take().map(drain);
        Self { name: name.to_owned(), child: Some(child), stdout, stderr }
    }

    pub fn pid(&self) -> u32 {
        self.child.as_ref().expect("running").id()
    }

    /// The output read so far is complete once the child exited and closed its pipes.
    fn output(&mut self, status: std::process::ExitStatus) -> Output {
        let take = |h: Option<std::thread::JoinHandle<Vec<u8>>>| h.map(|h| h.join().unwrap_or_default()).unwrap_or_default();
        Output { status, stdout: take(self.stdout.take()), stderr: take(self.stderr.take()) }
    }

    /// Waits for exit (killing it after `timeout`) and returns its output.
    pub fn finish(mut self, timeout: Duration) -> Output {
        let mut child = self.child.take().expect("running");
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Some(status) = child.try_wait().expect("try_wait") {
                return self.output(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        let status = child.wait().expect("wait");
        let out = self.output(status);
        panic!("{} did not exit within {timeout:?}; stderr:\n{}", self.name, String::from_utf8_lossy(&out.stderr));
    }

    /// Sends SIGINT (a user's Ctrl-C).
    pub fn interrupt(&self) {
        let pid = self.pid() as i32;
        let _ = Command::new("kill").args(["-INT", &pid.to_string()]).status();
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `GET path` from `addr` (HTTP/1.1, connection closed by the server): the whole response.
pub fn http_get(addr: &str, path: &str) -> String {
    use std::io::{Read, Write};
    let addr = addr.trim();
    let mut s = std::net::TcpStream::connect(addr).unwrap_or_else(|e| panic!("{addr} accepts connections: {e}"));
    write!(s, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

/// The project venv's Python (`deploy/bootstrap` makes it).
pub fn python() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python");
    assert!(p.exists(), "{} is missing: run deploy/bootstrap", p.display());
    p
}

/// `deploy/metrics.py`, the Python side of the metrics lines' schema.
pub fn metrics_py() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy/metrics.py")
}

/// `deploy/metrics.py check FILE`: every line of a learner's `metrics.jsonl` against the Python
/// side's schema. Panics with what it printed when a line breaks it.
pub fn check_metrics_schema(file: &std::path::Path) {
    let out = Command::new(python()).arg(metrics_py()).arg("check").arg(file).output().unwrap();
    assert!(
        out.status.success(),
        "{} breaks the schema of deploy/metrics.py: {}{}",
        file.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Parses the last non-empty stdout line of a finished process as JSON, with its stderr on failure.
pub fn last_json(name: &str, out: &Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("");
    serde_json::from_str(line).unwrap_or_else(|e| {
        panic!("{name} (exit {:?}) printed no JSON ({e}); stdout:\n{stdout}\nstderr:\n{}", out.status, String::from_utf8_lossy(&out.stderr))
    })
}

/// One experiment of a test: a unique namespace and a fresh run folder (both removed on drop),
/// and the config arguments every process of it gets (`--preset ci`, the namespace, the run
/// folder, then the test's own `--set`s).
pub struct Experiment {
    pub ns: String,
    pub run_dir: PathBuf,
    sets: Vec<String>,
}

impl Experiment {
    pub fn new(test: &str) -> Self {
        let ns = unique_namespace(test);
        let run_dir = std::env::temp_dir().join(format!("tandem-test-{ns}"));
        let _ = std::fs::remove_dir_all(&run_dir);
        Self { ns, run_dir, sets: Vec::new() }
    }

    /// Adds `--set` overrides (`section.key=value`) that every process of the experiment gets.
    pub fn with_sets(mut self, sets: &[&str]) -> Self {
        for s in sets {
            self.sets.extend(["--set".to_owned(), s.to_string()]);
        }
        self
    }

    /// The config arguments, followed by `extra`.
    pub fn args(&self, extra: &[&str]) -> Vec<String> {
        let mut a = vec![
            "--preset".to_owned(),
            "ci".to_owned(),
            "--set".to_owned(),
            format!("experiment.namespace=\"{}\"", self.ns),
            "--set".to_owned(),
            format!("experiment.run_dir=\"{}\"", self.run_dir.display()),
            // Prometheus targets inside the run folder, not in the shared `runs/prometheus`.
            "--set".to_owned(),
            format!("telemetry.prometheus_targets=\"{}\"", self.targets_dir().display()),
        ];
        a.extend(self.sets.iter().cloned());
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    }

    /// Where this experiment's processes write their Prometheus targets.
    pub fn targets_dir(&self) -> PathBuf {
        self.run_dir.join("prometheus")
    }

    /// `buffer-server serve` of this experiment.
    pub fn server(&self) -> Proc {
        self.server_with(&[])
    }

    /// `buffer-server serve` of this experiment with `--set` overrides of its own.
    pub fn server_with(&self, sets: &[&str]) -> Proc {
        let sets = sets.iter().flat_map(|s| ["--set", s]);
        Proc::spawn("buffer-server", Command::new(bin("buffer-server")).arg("serve").args(self.args(&[])).args(sets))
    }

    /// The self-driven pipeline actor (`actor run`) of this experiment, with `extra` arguments.
    pub fn pipeline_actor(&self, extra: &[&str]) -> Proc {
        Proc::spawn("actor", Command::new(bin("actor")).arg("run").args(self.args(extra)))
    }

    /// The audited summary of a stored dataset, read back from disk.
    pub fn stored(&self, dataset: &str) -> serde_json::Value {
        let out = Command::new(bin("buffer-server"))
            .args(["summary", "--dataset", dataset, "--run-dir"])
            .arg(&self.run_dir)
            .output()
            .expect("buffer-server summary runs");
        last_json("buffer-server summary", &out)
    }
}

impl Drop for Experiment {
    fn drop(&mut self) {
        remove_namespace_files(&self.ns);
        let _ = std::fs::remove_dir_all(&self.run_dir);
    }
}

/// Polls `ok` every 200 ms until it holds; panics naming `what` after `timeout`.
pub fn wait_for(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !ok() {
        assert!(t0.elapsed() < timeout, "{what}: not within {timeout:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Writes the study both Slurm tests run to `<dir>/<name>-study.toml`: `toy/corridor`, Active
/// and Passive, seeds 0 and 1, 600 env steps under the `ci` and `quickstart` presets, one core
/// per job, its run folder `<dir>/run`.
pub fn slurm_study(dir: &std::path::Path, name: &str) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let file = dir.join(format!("{name}-study.toml"));
    let text = format!(
        r#"[study]
name = "{name}"
run_dir = "{run}"
max_env_steps = 600
learner_cores = 1
presets = ["ci", "quickstart"]
sets = ["learner.eval_every_env_steps=300", "learner.eval_episodes=2", "learner.log_every_updates=10", "telemetry.prometheus_targets=\"{run}/prometheus\""]

[matrix]
tasks = ["toy/corridor"]
regimes = ["active", "passive"]
seeds = [0, 1]

[slurm]
cpus_per_task = 1
"#,
        run = dir.join("run").display()
    );
    std::fs::write(&file, text).unwrap();
    file
}

/// Stops a daemon as its service manager would: SIGTERM, up to `grace` to exit, then SIGKILL; reaped.
pub fn terminate(child: &mut Child, grace: Duration) {
    // SAFETY: kill(2) on the pid of a child this process has not reaped yet.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let t0 = Instant::now();
    while child.try_wait().ok().flatten().is_none() && t0.elapsed() < grace {
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = child.kill();
    let _ = child.wait();
}
