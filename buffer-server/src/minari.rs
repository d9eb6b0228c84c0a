//! Datasets in Minari's format (the Farama Foundation's standard for offline RL, minari 0.5.4,
//! HDF5), written and read through the `minari` package of the project's venv.
//!
//! Why Python: Minari's layout is what `minari.load_dataset` reads, and its own storage class
//! writes it. Writing the HDF5 file from Rust would need the C library and a second copy of that
//! layout to keep in step with the package; the venv already holds `h5py` and `minari`
//! (`deploy/bootstrap`). The script `deploy/minari_io.py` is compiled into this binary, and the
//! two sides stream one episode at a time over a pipe (an 8-byte length, then the episode as an
//! `.npz` archive with DreamerV3's replay keys): a dataset of a million image steps never sits
//! in memory, on either side.
//!
//! - Export: every finished episode of a tandem dataset → `<out>/tandem/<env>/<dataset>-v0/data/`
//!   (`metadata.json`, `main_data.hdf5`), which `minari.load_dataset` finds with
//!   `MINARI_DATASETS_PATH=<out>`. Images are stored raw (no JPEG: the round trip is exact).
//! - Import: a Minari dataset folder (or an id under `MINARI_DATASETS_PATH`) → a new tandem
//!   dataset, through the same checks and all-or-nothing folder as the `.npz` import.
use std::io::{BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};

use proto::control::{ActionSpec, ObsSpec};

use crate::npz::{self, Archive, NpzError};
use crate::store::{DatasetMeta, MetaFile};

/// The script both directions run (`python -c`).
const SCRIPT: &str = include_str!("../../deploy/minari_io.py");

/// The venv's Python: `TANDEM_PYTHON`, or `.deps/venv/bin/python` in a folder above this binary.
fn python() -> Result<PathBuf, NpzError> {
    if let Some(p) = std::env::var_os("TANDEM_PYTHON") {
        return Ok(PathBuf::from(p));
    }
    let exe = std::env::current_exe().unwrap_or_default();
    exe.ancestors().map(|d| d.join(".deps/venv/bin/python")).find(|p| p.exists()).ok_or_else(|| NpzError::Format {
        path: exe.clone(),
        detail:
            "no .deps/venv/bin/python above this binary: run deploy/bootstrap (it installs minari and h5py), or set TANDEM_PYTHON to a Python that has them"
                .into(),
    })
}

/// The script started with `args`, its stderr collected by a thread (so it can never block).
struct Script {
    child: Child,
    stderr: Option<std::thread::JoinHandle<String>>,
}

impl Script {
    fn start(args: &[&str], stdin: Stdio) -> Result<Self, NpzError> {
        let exe = python()?;
        let mut child = Command::new(&exe)
            .arg("-c")
            .arg(SCRIPT)
            .args(args)
            .stdin(stdin)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|source| NpzError::Io { path: exe.clone(), source })?;
        let mut err = child.stderr.take().expect("piped");
        let stderr = Some(std::thread::spawn(move || {
            let mut s = String::new();
            let _ = err.read_to_string(&mut s);
            s
        }));
        Ok(Self { child, stderr })
    }

    /// Waits for the script; its stdout's rest, or an error holding what it said.
    fn finish(mut self, what: &Path) -> Result<String, NpzError> {
        let mut out = String::new();
        if let Some(mut o) = self.child.stdout.take() {
            let _ = o.read_to_string(&mut out);
        }
        let status = self.child.wait().map_err(|source| NpzError::Io { path: what.to_owned(), source })?;
        let err = self.stderr.take().and_then(|h| h.join().ok()).unwrap_or_default();
        if !status.success() {
            let said = err.lines().rev().find(|l| l.starts_with("minari: ")).map(str::to_owned).unwrap_or_else(|| err.trim().to_owned());
            return Err(NpzError::Format { path: what.to_owned(), detail: format!("{said} (the Minari script exited with {status})") });
        }
        Ok(out)
    }
}

impl Script {
    /// After an error on our side: the script's own error if it has already failed, else it is
    /// stopped (nothing more of its stream is read).
    fn stop(mut self, what: &Path) -> Option<NpzError> {
        std::thread::sleep(std::time::Duration::from_millis(50));
        match self.child.try_wait() {
            Ok(Some(status)) if !status.success() => self.finish(what).err(),
            _ => None,
        }
    }
}

impl Drop for Script {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The Minari id of a tandem dataset: `tandem/<env>/<dataset>-v0`.
pub fn dataset_id(meta: &DatasetMeta) -> String {
    format!("tandem/{}/{}-v0", meta.env, meta.name)
}

/// Exports every finished episode of the tandem dataset folder `dir` as a Minari dataset under
/// `root` (`<root>/<id>/data/`). Returns the script's summary (id, path, episodes, steps).
pub fn export(dir: &Path, root: &Path) -> Result<serde_json::Value, NpzError> {
    let meta = DatasetMeta::load(dir)?.ok_or_else(|| NpzError::Format { path: dir.join("meta.json"), detail: "missing: not a tandem dataset".into() })?;
    let id = dataset_id(&meta);
    let (obs, action) = (serde_json::to_string(&meta.obs).expect("json"), serde_json::to_string(&meta.action).expect("json"));
    let regime = meta.regime.map_or("", |r| r.as_str());
    let root_s = root.display().to_string();
    let args = ["write", "--root", &root_s, "--id", &id, "--obs", &obs, "--action", &action, "--env", &meta.env, "--dataset", &meta.name, "--regime", regime];
    let mut script = Script::start(&args, Stdio::piped())?;
    let mut stdin = script.child.stdin.take().expect("piped");
    let streamed = npz::for_each_episode(dir, false, |name, arrays| {
        let bytes = npz::npz_bytes(Path::new(&name), &arrays)?;
        let sent = stdin.write_all(&(bytes.len() as u64).to_le_bytes()).and_then(|_| stdin.write_all(&bytes));
        sent.map_err(|source| NpzError::Io { path: root.to_owned(), source })
    });
    let ended = streamed.and_then(|_| stdin.write_all(&0u64.to_le_bytes()).map_err(|source| NpzError::Io { path: root.to_owned(), source }));
    drop(stdin);
    // The script's own error (it stopped reading) says more than a broken pipe.
    let out = script.finish(root)?;
    ended?;
    let line = out.lines().rev().find(|l| l.starts_with('{')).unwrap_or("{}");
    serde_json::from_str(line).map_err(|e| NpzError::Format { path: root.to_owned(), detail: format!("the Minari script's summary is not JSON ({e}): {out}") })
}

/// What the script says of a Minari dataset before its episodes.
#[derive(Debug, serde::Deserialize)]
struct Spec {
    obs: ObsSpec,
    action: ActionSpec,
    id: String,
}

/// The episodes the script streams, one archive at a time.
struct Frames {
    out: BufReader<ChildStdout>,
    from: PathBuf,
    next: u64,
    done: bool,
}

impl Frames {
    /// One frame's archive; `None` at the end mark; an error when the stream breaks off.
    fn read(&mut self) -> Result<Option<Archive>, String> {
        let mut len = [0u8; 8];
        self.out.read_exact(&mut len).map_err(|_| "the stream ended early".to_owned())?;
        let n = u64::from_le_bytes(len);
        if n == 0 {
            return Ok(None);
        }
        let mut body = vec![0u8; n as usize];
        self.out.read_exact(&mut body).map_err(|_| "the stream broke off inside an episode".to_owned())?;
        let label = PathBuf::from(format!("{} episode {}", self.from.display(), self.next.saturating_sub(1)));
        let arrays = npz::read_npz_from(std::io::Cursor::new(body), &label).map_err(|e| e.to_string())?;
        self.next += 1;
        Ok(Some((label, arrays)))
    }
}

/// Imports the Minari dataset at `from` (its folder, its `data/` folder, or an id under
/// `MINARI_DATASETS_PATH`) as the new tandem dataset `dir` of env `env`: the dataset's spaces
/// must be the env's (one-hot discrete actions are stored as indices, as the actor stores them).
/// Returns (episodes, steps, the Minari id). Nothing is left behind by a failed import.
pub fn import(from: &Path, dir: &Path, name: &str, env: &str) -> Result<(usize, u64, String), NpzError> {
    let env_spec = proto::envs::spec(env).map_err(|e| NpzError::Format { path: from.to_owned(), detail: format!("--env: {e}") })?;
    let from_s = from.display().to_string();
    let mut script = Script::start(&["read", "--path", &from_s], Stdio::null())?;
    let mut frames = Frames { out: BufReader::new(script.child.stdout.take().expect("piped")), from: from.to_owned(), next: 0, done: false };
    let spec = match frames.read() {
        Ok(Some((_, arrays))) => arrays.get("spec").and_then(|a| serde_json::from_slice::<Spec>(&a.data).ok()),
        _ => None,
    };
    let Some(spec) = spec else {
        drop(frames);
        script.finish(from)?;
        return Err(NpzError::Format { path: from.to_owned(), detail: "the Minari script sent no dataset spec".into() });
    };
    let bad = |detail: String| NpzError::Format { path: from.to_owned(), detail };
    if !env_spec.has_obs(&spec.obs) {
        let vision = env_spec.vision.as_ref().map_or(String::new(), |v| format!(" or {v:?}"));
        return Err(bad(format!("the Minari dataset {:?} observes {:?}, not {env}'s {:?}{vision}: data of another env?", spec.id, spec.obs, env_spec.proprio)));
    }
    let action_ok = match (&spec.action, &env_spec.action) {
        (ActionSpec::Discrete { n: a }, ActionSpec::Discrete { n: b }) => a == b,
        // The dataset's box may be narrower than the env's (its actions are checked one by one).
        (ActionSpec::Continuous { dim: a, low, high }, ActionSpec::Continuous { dim: b, low: lo, high: hi }) => a == b && low >= lo && high <= hi,
        _ => false,
    };
    if !action_ok {
        return Err(bad(format!("the Minari dataset {:?} acts in {:?}, not in {env}'s {:?}", spec.id, spec.action, env_spec.action)));
    }
    let episodes = std::iter::from_fn(|| {
        if frames.done {
            return None;
        }
        let next = frames.read();
        frames.done = !matches!(next, Ok(Some(_)));
        next.map_err(bad).transpose()
    });
    let imported = npz::import_from(from, dir, name, env, None, episodes);
    match imported {
        // Only a stream that reached its end mark is imported: the script has ended well.
        Ok((n, steps)) => {
            script.finish(from)?;
            Ok((n, steps, spec.id))
        }
        // The script's own error (an episode it refused, named) says more than a cut-off stream.
        Err(e) => Err(script.stop(from).unwrap_or(e)),
    }
}
