//! Episodes to and from `.npz` files that `numpy.load` reads, with DreamerV3's replay keys.
//!
//! One file per stored episode (`is_first` … `is_last` of one slot), arrays of length L:
//! - `image` (L, H, W, C) uint8 for image observations, or `vector` (L, D) float32;
//! - `action` (L, A) float32 for continuous actions, or (L,) int32 action indices for discrete ones
//!   (the action that led to each step; zeros on the first);
//! - `reward` (L,) float32; `is_first`, `is_last`, `is_terminal` (L,) bool;
//! - `success` (L,) bool, only for envs that define success (Metaworld): the env's flag at each
//!   step. Steps stored before success was carried have none, and export without it.
//!
//! Export writes uncompressed archives (as `numpy.savez`); import reads both `savez` and
//! `savez_compressed` archives. An imported episode becomes a stream of its own in the dataset
//! (source `import`, one slot per file), so no batch window crosses from one file into another.
use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use proto::control::{ActionSpec, ObsSpec};
use proto::wire::{self, step_flags, FrameHeader, PayloadKind, StepMeta, StepView};

use crate::store::{self, DatasetMeta, DatasetWriter, MetaFile, StoreError};

/// Export or import failure, naming the file and what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum NpzError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {detail}")]
    Format { path: PathBuf, detail: String },
}

/// One array of an archive: dtype descriptor, shape, raw little-endian C-order data.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub descr: String,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl Array {
    fn new(descr: &str, shape: Vec<usize>, data: Vec<u8>) -> Self {
        Self { descr: descr.to_owned(), shape, data }
    }

    /// The `.npy` (format 1.0) bytes of this array.
    fn to_npy(&self) -> Vec<u8> {
        let shape = match self.shape.as_slice() {
            [n] => format!("({n},)"),
            dims => format!("({})", dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
        };
        let mut header = format!("{{'descr': '{}', 'fortran_order': False, 'shape': {shape}, }}", self.descr);
        // magic (6) + version (2) + header length (2) + header, padded with spaces to 64 bytes, ending in '\n'.
        let unpadded = 10 + header.len() + 1;
        header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
        header.push('\n');
        let mut out = Vec::with_capacity(10 + header.len() + self.data.len());
        out.extend_from_slice(b"\x93NUMPY\x01\x00");
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(&self.data);
        out
    }

    /// Parses `.npy` bytes (format 1.x or 2.x, little-endian, C order).
    fn from_npy(bytes: &[u8]) -> Result<Self, String> {
        if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
            return Err("not a .npy array (bad magic)".into());
        }
        let (header_len, start) = match bytes[6] {
            1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
            2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
            v => return Err(format!(".npy format version {v} is not supported")),
        };
        let header = bytes.get(start..start + header_len).ok_or("truncated .npy header")?;
        let header = std::str::from_utf8(header).map_err(|_| "non-UTF-8 .npy header")?;
        let field = |key: &str| -> Result<&str, String> {
            let at = header.find(&format!("'{key}':")).ok_or(format!("header lacks '{key}'"))?;
            Ok(header[at + key.len() + 3..].trim_start())
        };
        let descr = field("descr")?.strip_prefix('\'').and_then(|r| r.split('\'').next()).ok_or("bad descr")?.to_owned();
        if field("fortran_order")?.starts_with("True") {
            return Err("Fortran-order arrays are not supported; save with np.ascontiguousarray".into());
        }
        let shape_text = field("shape")?.strip_prefix('(').and_then(|r| r.split(')').next()).ok_or("bad shape")?;
        let shape = shape_text
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape entry {s:?}")))
            .collect::<Result<Vec<_>, _>>()?;
        let data = bytes[start + header_len..].to_vec();
        let item = match descr.as_str() {
            "|u1" | "|b1" | "|i1" => 1,
            "<f4" | "<i4" | "<u4" => 4,
            "<f8" | "<i8" | "<u8" => 8,
            d => return Err(format!("dtype {d:?} is not supported (use little-endian uint8, bool, int32/64 or float32/64)")),
        };
        let n: usize = shape.iter().product();
        if data.len() != n * item {
            return Err(format!("array of shape {shape:?} and dtype {descr} needs {} bytes, has {}", n * item, data.len()));
        }
        Ok(Self { descr, shape, data })
    }

    /// Values as f32 (from float32/64 or integer dtypes).
    fn to_f32(&self) -> Vec<f32> {
        match self.descr.as_str() {
            "<f4" => self.data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4"))).collect(),
            "<f8" => self.data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8")) as f32).collect(),
            "<i4" => self.data.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().expect("4")) as f32).collect(),
            "<u4" => self.data.chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().expect("4")) as f32).collect(),
            "<i8" => self.data.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8")) as f32).collect(),
            "<u8" => self.data.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8")) as f32).collect(),
            _ => self.data.iter().map(|b| *b as f32).collect(),
        }
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> NpzError + '_ {
    move |source| NpzError::Io { path: path.to_owned(), source }
}

fn format_err(path: &Path, detail: impl Into<String>) -> NpzError {
    NpzError::Format { path: path.to_owned(), detail: detail.into() }
}

/// Writes `arrays` as an uncompressed `.npz` archive.
pub fn write_npz(path: &Path, arrays: &[(&str, Array)]) -> Result<(), NpzError> {
    let file = File::create(path).map_err(io(path))?;
    write_npz_to(file, path, arrays)
}

/// The bytes of `arrays` as an uncompressed `.npz` archive (`label` names it in errors).
pub fn npz_bytes(label: &Path, arrays: &[(&str, Array)]) -> Result<Vec<u8>, NpzError> {
    let mut out = std::io::Cursor::new(Vec::new());
    write_npz_to(&mut out, label, arrays)?;
    Ok(out.into_inner())
}

fn write_npz_to(to: impl Write + std::io::Seek, path: &Path, arrays: &[(&str, Array)]) -> Result<(), NpzError> {
    let mut zip = zip::ZipWriter::new(to);
    let options = zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Stored).large_file(true);
    for (name, array) in arrays {
        zip.start_file(format!("{name}.npy"), options).map_err(|e| format_err(path, e.to_string()))?;
        zip.write_all(&array.to_npy()).map_err(io(path))?;
    }
    zip.finish().map_err(|e| format_err(path, e.to_string()))?;
    Ok(())
}

/// Reads every array of a `.npz` archive.
pub fn read_npz(path: &Path) -> Result<HashMap<String, Array>, NpzError> {
    let file = File::open(path).map_err(io(path))?;
    read_npz_from(file, path)
}

/// Reads every array of a `.npz` archive held in `from` (`path` names it in errors).
pub fn read_npz_from(from: impl Read + std::io::Seek, path: &Path) -> Result<HashMap<String, Array>, NpzError> {
    let mut zip = zip::ZipArchive::new(from).map_err(|e| format_err(path, format!("not a zip archive: {e}")))?;
    let mut out = HashMap::new();
    for i in 0..zip.len() {
        let mut entry = zip.by_index(i).map_err(|e| format_err(path, e.to_string()))?;
        let name = entry.name().trim_end_matches(".npy").to_owned();
        let mut bytes = Vec::new();
        entry.read_to_end(&mut bytes).map_err(io(path))?;
        let array = Array::from_npy(&bytes).map_err(|e| format_err(path, format!("array {name:?}: {e}")))?;
        out.insert(name, array);
    }
    Ok(out)
}

/// One episode gathered from the stored steps of a slot.
#[derive(Default)]
struct Episode {
    obs: Vec<u8>,
    action: Vec<f32>,
    reward: Vec<f32>,
    is_first: Vec<u8>,
    is_last: Vec<u8>,
    is_terminal: Vec<u8>,
    /// Per step, for envs that define success (`HAS_SUCCESS` on a step): whether it succeeded.
    success: Vec<u8>,
    has_success: bool,
}

/// Exports every complete episode of the dataset folder `dir` into `out`. Returns the file count.
pub fn export(dir: &Path, out: &Path) -> Result<usize, NpzError> {
    export_with(dir, out, false)
}

/// [`export`]; with `unfinished`, also each slot's episode still running at the dataset's end
/// (its last step not `is_last`; file name `…-unfinished-len<N>.npz`), so that every stored step
/// whose episode start is stored is in a file.
pub fn export_with(dir: &Path, out: &Path, unfinished: bool) -> Result<usize, NpzError> {
    std::fs::create_dir_all(out).map_err(io(out))?;
    for_each_episode(dir, unfinished, |name, arrays| {
        let path = out.join(format!("{name}.npz"));
        write_npz(&path, &arrays)
    })
}

/// Gives `each` every complete episode of the dataset folder `dir` (and, with `unfinished`, the
/// episodes still running at its end), in stored order, as its name (`<dataset>-<source>-slot<S>-
/// <index>-len<L>`) and arrays with DreamerV3's replay keys. Only one episode per slot is held in
/// memory at a time. Returns the episode count.
pub fn for_each_episode(
    dir: &Path,
    unfinished: bool,
    mut each: impl FnMut(String, Vec<(&'static str, Array)>) -> Result<(), NpzError>,
) -> Result<usize, NpzError> {
    let meta = DatasetMeta::load(dir)?.ok_or_else(|| format_err(&dir.join("meta.json"), "missing: not a tandem dataset"))?;
    let mut open: HashMap<(u16, u32), Episode> = HashMap::new();
    let mut written = 0usize;
    let mut failure = None;
    for seg in store::segments(dir)? {
        store::scan_segment(&seg, |r| {
            if failure.is_some() {
                return;
            }
            let Ok(step) = StepView::decode(r.payload) else { return };
            let key = (r.source, step.meta.slot);
            if step.meta.is_first() {
                open.insert(key, Episode::default());
            }
            // Steps of an episode whose start is not stored (e.g. a view cut) are skipped.
            let Some(ep) = open.get_mut(&key) else { return };
            ep.obs.extend_from_slice(step.obs);
            ep.action.extend(step.action());
            ep.reward.push(step.meta.reward);
            ep.is_first.push(step.meta.is_first() as u8);
            ep.is_last.push(step.meta.is_last() as u8);
            ep.is_terminal.push(step.meta.is_terminal() as u8);
            ep.has_success |= step.meta.success().is_some();
            ep.success.push(step.meta.success().unwrap_or(false) as u8);
            if step.meta.is_last() {
                let ep = open.remove(&key).expect("present");
                let source = meta.sources.get(r.source as usize).map_or("unknown", String::as_str);
                let name = format!("{}-{source}-slot{}-{written:06}-len{}", meta.name, key.1, ep.reward.len());
                if let Err(e) = each(name, episode_arrays(&meta, ep)) {
                    failure = Some(e);
                }
                written += 1;
            }
        })?;
    }
    if let Some(e) = failure {
        return Err(e);
    }
    if unfinished {
        let mut rest: Vec<((u16, u32), Episode)> = open.into_iter().collect();
        rest.sort_by_key(|(k, _)| *k);
        for ((source, slot), ep) in rest {
            let source = meta.sources.get(source as usize).map_or("unknown", String::as_str);
            let name = format!("{}-{source}-slot{slot}-{written:06}-unfinished-len{}", meta.name, ep.reward.len());
            each(name, episode_arrays(&meta, ep))?;
            written += 1;
        }
    }
    Ok(written)
}

fn episode_arrays(meta: &DatasetMeta, ep: Episode) -> Vec<(&'static str, Array)> {
    let len = ep.reward.len();
    let obs = match meta.obs {
        ObsSpec::Image { height, width, channels } => ("image", Array::new("|u1", vec![len, height as usize, width as usize, channels as usize], ep.obs)),
        ObsSpec::Vector { dim } => ("vector", Array::new("<f4", vec![len, dim as usize], ep.obs)),
    };
    let action = match meta.action {
        ActionSpec::Discrete { .. } => Array::new("<i4", vec![len], ep.action.iter().flat_map(|a| (*a as i32).to_le_bytes()).collect()),
        ActionSpec::Continuous { dim, .. } => Array::new("<f4", vec![len, dim as usize], ep.action.iter().flat_map(|a| a.to_le_bytes()).collect()),
    };
    let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let mut arrays = vec![
        obs,
        ("action", action),
        ("reward", Array::new("<f4", vec![len], f32s(&ep.reward))),
        ("is_first", Array::new("|b1", vec![len], ep.is_first)),
        ("is_last", Array::new("|b1", vec![len], ep.is_last)),
        ("is_terminal", Array::new("|b1", vec![len], ep.is_terminal)),
    ];
    if ep.has_success {
        arrays.push(("success", Array::new("|b1", vec![len], ep.success)));
    }
    arrays
}

/// Imports every `.npz` file of `from` into a new dataset folder `dir` (which must not exist), for
/// env `env` (a [`proto::envs`] id) with its action space, or `action` where given (it must be
/// the env's). Returns (episodes, steps). Each file must be one whole episode of that env, as the
/// actor would have stored it: the env's observation layout and action space, finite values,
/// actions inside the space, `is_first` on the first step only, `is_last` on the last only; the
/// first file that is not names itself, the array, the step and the value. The dataset is written
/// into a hidden sibling folder (`.<name>.importing`) and renamed into place only when every file
/// was read: a failed import leaves nothing behind, and the same command can simply run again.
pub fn import(from: &Path, dir: &Path, name: &str, env: &str, action: Option<ActionSpec>) -> Result<(usize, u64), NpzError> {
    let mut files: Vec<PathBuf> =
        std::fs::read_dir(from).map_err(io(from))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|x| x == "npz")).collect();
    files.sort();
    if files.is_empty() {
        return Err(format_err(from, "holds no .npz files"));
    }
    import_from(from, dir, name, env, action, files.into_iter().map(|p| read_npz(&p).map(|a| (p, a))))
}

/// One episode to import: a label that names it in errors (its file, or its place in a stream)
/// and its arrays with DreamerV3's replay keys.
pub type Archive = (PathBuf, HashMap<String, Array>);

/// [`import`] from any source of episodes (`from` names the source in errors and in the
/// dataset's metadata): the same checks, the same all-or-nothing folder.
pub fn import_from(
    from: &Path,
    dir: &Path,
    name: &str,
    env: &str,
    action: Option<ActionSpec>,
    episodes: impl Iterator<Item = Result<Archive, NpzError>>,
) -> Result<(usize, u64), NpzError> {
    let env_spec = proto::envs::spec(env).map_err(|e| format_err(from, format!("--env: {e}")))?;
    let action = match action {
        Some(a) if a != env_spec.action => {
            return Err(format_err(from, format!("--action {a:?} is not {env}'s action space {:?}; leave --action out to take the env's", env_spec.action)))
        }
        _ => env_spec.action.clone(),
    };
    if dir.exists() {
        return Err(format_err(dir, "a dataset already exists here; import into a new dataset name"));
    }
    let parent = dir.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io(parent))?;
    let tmp = parent.join(format!(".{name}.importing"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    match import_into(from, episodes, &tmp, name, env_spec, action) {
        Ok(counts) => {
            std::fs::rename(&tmp, dir).map_err(io(dir))?;
            Ok(counts)
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e)
        }
    }
}

/// One checked episode file: per-step observation bytes (as a step record carries them), actions,
/// rewards and flags.
struct ImportedEpisode {
    obs_spec: ObsSpec,
    obs: Vec<u8>,
    action: Vec<f32>,
    reward: Vec<f32>,
    flags: Vec<u32>,
}

impl ImportedEpisode {
    fn len(&self) -> usize {
        self.reward.len()
    }
}

/// The observations of an episode of `len` steps: `image` (L,H,W,C) uint8 or `vector` (L,D).
/// An error names the array at fault and its shape or dtype.
fn read_observations(image: Option<&Array>, vector: Option<&Array>, len: usize) -> Result<(ObsSpec, Vec<u8>), String> {
    let steps = |name: &str, a: &Array| match a.shape.first() {
        Some(&n) if n == len => Ok(()),
        _ => {
            Err(format!("array {name:?} has shape {:?}, so not the {len} steps of array \"reward\": every array of an episode has one entry per step", a.shape))
        }
    };
    match (image, vector) {
        (Some(_), Some(_)) => Err("has both `image` and `vector`: an episode holds one observation array".to_owned()),
        (None, None) => Err(format!("missing the observations: array `image` ({len},H,W,C) uint8 or `vector` ({len},D)")),
        (Some(img), None) => {
            steps("image", img)?;
            let [_, h, w, c] = img.shape[..] else {
                return Err(format!("array \"image\" has shape {:?}: images are ({len},H,W,C)", img.shape));
            };
            if img.descr != "|u1" {
                return Err(format!("array \"image\" has dtype {}: images are uint8 (|u1)", img.descr));
            }
            Ok((ObsSpec::Image { height: h as u32, width: w as u32, channels: c as u32 }, img.data.clone()))
        }
        (None, Some(vec)) => {
            steps("vector", vec)?;
            let [_, dim] = vec.shape[..] else {
                return Err(format!("array \"vector\" has shape {:?}: vector observations are ({len},D)", vec.shape));
            };
            let values = vec.to_f32();
            if let Some(i) = values.iter().position(|x| !x.is_finite()) {
                return Err(format!("array \"vector\" step {}: value {} is not finite", i / dim.max(1), values[i]));
            }
            Ok((ObsSpec::Vector { dim: dim as u32 }, values.iter().flat_map(|x| x.to_le_bytes()).collect()))
        }
    }
}

/// Reads `path` and checks it is one whole episode of `env` with action space `action`.
fn read_episode(path: &Path, arrays: &HashMap<String, Array>, env: &proto::envs::EnvSpec, action: &ActionSpec) -> Result<ImportedEpisode, NpzError> {
    let bad = |detail: String| format_err(path, detail);
    let get = |k: &str| {
        arrays
            .get(k)
            .ok_or_else(|| bad(format!("missing array {k:?} (DreamerV3 replay keys: image or vector, action, reward, is_first, is_last, is_terminal)")))
    };
    let reward_array = get("reward")?;
    let len = match reward_array.shape[..] {
        [len] if len >= 2 => len,
        _ => return Err(bad(format!("array \"reward\" has shape {:?}: an episode is (L,) with L >= 2 steps", reward_array.shape))),
    };
    let (obs_spec, obs) = read_observations(arrays.get("image"), arrays.get("vector"), len).map_err(bad)?;
    if !env.has_obs(&obs_spec) {
        let vision = env.vision.as_ref().map_or(String::new(), |v| format!(" or {v:?}"));
        return Err(bad(format!("observations {obs_spec:?} are not {}'s ({:?}{vision}): data of another env?", env.id, env.proprio)));
    }
    let reward = reward_array.to_f32();
    if let Some(i) = reward.iter().position(|x| !x.is_finite()) {
        return Err(bad(format!("array \"reward\" step {i}: value {} is not finite", reward[i])));
    }
    let action = read_actions(get("action")?, len, action).map_err(bad)?;
    let flags = read_flags(arrays, len).map_err(bad)?;
    Ok(ImportedEpisode { obs_spec, obs, action, reward, flags })
}

/// The `action` array as f32 values, checked against the action space.
fn read_actions(array: &Array, len: usize, spec: &ActionSpec) -> Result<Vec<f32>, String> {
    let values = array.to_f32();
    match *spec {
        ActionSpec::Discrete { n } => {
            if array.shape != [len] {
                return Err(format!("array \"action\" has shape {:?}; discrete actions are ({len},) indices", array.shape));
            }
            if let Some(i) = values.iter().position(|a| !(a.fract() == 0.0 && *a >= 0.0 && *a < n as f32)) {
                return Err(format!("array \"action\" step {i}: {} is not an action index in 0..{n}", values[i]));
            }
        }
        ActionSpec::Continuous { dim, low, high } => {
            if array.shape != [len, dim as usize] {
                return Err(format!("array \"action\" has shape {:?}; this env's actions are ({len}, {dim})", array.shape));
            }
            if let Some(i) = values.iter().position(|a| !(a.is_finite() && (low..=high).contains(a))) {
                return Err(format!("array \"action\" step {}: {} is outside the action box [{low}, {high}]", i / dim as usize, values[i]));
            }
        }
    }
    Ok(values)
}

/// Step flags from `is_first`, `is_last`, `is_terminal`: one whole episode, `is_first` on step 0
/// only, `is_last` on the last step only, `is_terminal` (which implies `is_last`) nowhere else.
fn read_flags(arrays: &HashMap<String, Array>, len: usize) -> Result<Vec<u32>, String> {
    let mut flags = vec![0u32; len];
    for (key, bit) in [("is_first", step_flags::IS_FIRST), ("is_last", step_flags::IS_LAST), ("is_terminal", step_flags::IS_TERMINAL)] {
        let array = arrays.get(key).ok_or_else(|| format!("missing array {key:?}"))?;
        if array.shape != [len] {
            return Err(format!("array {key:?} has shape {:?}, not ({len},)", array.shape));
        }
        for (f, v) in flags.iter_mut().zip(array.to_f32()) {
            if v != 0.0 {
                *f |= bit;
            }
        }
    }
    let last = len - 1;
    for (i, f) in flags.iter_mut().enumerate() {
        let (first, is_last, terminal) = (*f & step_flags::IS_FIRST != 0, *f & step_flags::IS_LAST != 0, *f & step_flags::IS_TERMINAL != 0);
        let problem = match i {
            0 if !first => Some("the first step lacks is_first"),
            i if i > 0 && first => Some("is_first after the first step: one file holds one episode (split it)"),
            i if i < last && (is_last || terminal) => Some("is_last or is_terminal before the last step: one file holds one episode (split it)"),
            i if i == last && !(is_last || terminal) => Some("the last step lacks is_last: only whole episodes are imported"),
            _ => None,
        };
        if let Some(p) = problem {
            return Err(format!("step {i}: {p}"));
        }
        if terminal {
            *f |= step_flags::IS_LAST;
        }
    }
    // Optional: the env's success at each step (Metaworld episodes).
    if let Some(array) = arrays.get("success") {
        if array.shape != [len] {
            return Err(format!("array \"success\" has shape {:?}, not ({len},)", array.shape));
        }
        for (f, v) in flags.iter_mut().zip(array.to_f32()) {
            *f |= step_flags::of_success(Some(v != 0.0));
        }
    }
    Ok(flags)
}

fn import_into(
    from: &Path,
    episodes: impl Iterator<Item = Result<Archive, NpzError>>,
    dir: &Path,
    name: &str,
    env: &proto::envs::EnvSpec,
    action: ActionSpec,
) -> Result<(usize, u64), NpzError> {
    let mut meta: Option<DatasetMeta> = None;
    let (mut writer, _) = DatasetWriter::open(dir, 1024, proto::config::FsyncPolicy::Chunk)?;
    let mut steps = 0u64;
    let (action_kind, action_len) = (action.kind(), action.values() as usize);
    let mut count = 0usize;
    for (slot, archive) in episodes.enumerate() {
        let (path, arrays) = archive?;
        let path = &path;
        let ep = read_episode(path, &arrays, env, &action)?;
        drop(arrays);
        count += 1;
        match &meta {
            None => {
                let m = DatasetMeta {
                    name: name.to_owned(),
                    env: env.id.to_owned(),
                    obs: ep.obs_spec.clone(),
                    action: action.clone(),
                    sources: vec!["import".into()],
                    render: String::new(),
                    run: crate::store::ProducingRun { namespace: "import".into(), run_dir: from.display().to_string() },
                    regime: None,
                    steps: 0,
                    episodes: 0,
                    next_seq: Default::default(),
                };
                m.save(dir)?;
                meta = Some(m);
            }
            Some(m) if m.obs != ep.obs_spec => {
                return Err(format_err(path, format!("observations {:?} differ from the first file's {:?}", ep.obs_spec, m.obs)))
            }
            Some(_) => {}
        }
        let (obs_kind, obs_bytes) = (ep.obs_spec.kind(), ep.obs.len() / ep.len());
        let mut payload = Vec::new();
        for i in 0..ep.len() {
            let bits = ep.flags[i];
            let step = StepMeta {
                lease_id: 0,
                episode: slot as u64,
                step_in_episode: i as u32,
                slot: slot as u32,
                reward: ep.reward[i],
                discount: if bits & step_flags::IS_TERMINAL != 0 { 0.0 } else { 1.0 },
                flags: bits,
                obs_kind,
                action_kind,
                obs_len: obs_bytes as u32,
                action_len: action_len as u32,
            };
            payload.resize(step.payload_len(), 0);
            wire::encode_step(&step, &ep.obs[i * obs_bytes..(i + 1) * obs_bytes], &ep.action[i * action_len..(i + 1) * action_len], &mut payload)
                .expect("payload sized from its meta");
            let mut header = FrameHeader::new(PayloadKind::Step, payload.len() as u32);
            header.seq = i as u64;
            if writer.append(0, slot as u32, &header, &payload)? {
                writer.write_chunk(false)?;
            }
            steps += 1;
        }
    }
    writer.write_chunk(true)?;
    let Some(mut m) = meta else { return Err(format_err(from, "holds no episodes")) };
    (m.steps, m.episodes) = (steps, count as u64);
    m.save(dir)?;
    Ok((count, steps))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_headers_are_64_byte_aligned_and_parse_back() {
        let a = Array::new("<f4", vec![3, 2], (0..6).flat_map(|i| (i as f32).to_le_bytes()).collect());
        let bytes = a.to_npy();
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        assert_eq!(bytes[10 + header_len - 1], b'\n');
        assert_eq!(Array::from_npy(&bytes).unwrap(), a);
        let one = Array::new("|b1", vec![4], vec![1, 0, 0, 1]);
        assert!(String::from_utf8_lossy(&one.to_npy()).contains("'shape': (4,)"));
        assert!(Array::from_npy(&bytes[..bytes.len() - 1]).is_err());
    }

    #[test]
    fn a_failed_import_leaves_no_dataset_and_the_retry_succeeds() {
        let root = std::env::temp_dir().join(format!("tandem-npz-import-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let (from, dir) = (root.join("from"), root.join("datasets").join("d"));
        std::fs::create_dir_all(&from).unwrap();
        let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let flag = |v: [u8; 3]| Array::new("|b1", vec![3], v.to_vec());
        let episode = [
            ("vector", Array::new("<f4", vec![3, 9], f32s(&[0.5; 27]))),
            ("action", Array::new("<i4", vec![3], [0i32, 1, 0].iter().flat_map(|a| a.to_le_bytes()).collect())),
            ("reward", Array::new("<f4", vec![3], f32s(&[0.0, 0.0, 1.0]))),
            ("is_first", flag([1, 0, 0])),
            ("is_last", flag([0, 0, 1])),
            ("is_terminal", flag([0, 0, 1])),
        ];
        write_npz(&from.join("a.npz"), &episode).unwrap();
        std::fs::write(from.join("b.npz"), b"not a zip file").unwrap();
        let spec = ActionSpec::Discrete { n: 2 };
        assert!(import(&from, &dir, "d", "toy/corridor", Some(spec.clone())).is_err());
        assert!(!dir.exists() && !root.join("datasets").join(".d.importing").exists(), "nothing is left behind");
        std::fs::remove_file(from.join("b.npz")).unwrap();
        assert_eq!(import(&from, &dir, "d", "toy/corridor", Some(spec)).unwrap(), (1, 3));
        assert_eq!(DatasetMeta::load(&dir).unwrap().unwrap().steps, 3);
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_shape_error_names_the_array_at_fault_and_its_shape() {
        let root = std::env::temp_dir().join(format!("tandem-npz-shapes-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let f32s = |n: usize| (0..n).flat_map(|_| 0.5f32.to_le_bytes()).collect::<Vec<u8>>();
        let flags = |n: usize| Array::new("|b1", vec![n], (0..n).map(|i| (i + 1 == n) as u8).collect());
        let import_one = |case: &str, obs: (&str, Array), reward_steps: usize| {
            let (from, dir) = (root.join(case), root.join("datasets").join(case));
            std::fs::create_dir_all(&from).unwrap();
            let episode = [
                obs,
                ("action", Array::new("<i4", vec![6], [0i32; 6].iter().flat_map(|a| a.to_le_bytes()).collect())),
                ("reward", Array::new("<f4", vec![reward_steps], f32s(reward_steps))),
                ("is_first", flags(6)),
                ("is_last", flags(6)),
                ("is_terminal", flags(6)),
            ];
            write_npz(&from.join("a.npz"), &episode).unwrap();
            import(&from, &dir, case, "toy/corridor", Some(ActionSpec::Discrete { n: 2 })).unwrap_err().to_string()
        };
        let err = import_one("rank", ("vector", Array::new("<f4", vec![6, 9, 1], f32s(54))), 6);
        assert!(err.contains("array \"vector\" has shape [6, 9, 1]") && err.contains("(6,D)"), "{err}");
        let err = import_one("short", ("vector", Array::new("<f4", vec![6, 9], f32s(54))), 3);
        assert!(err.contains("array \"vector\" has shape [6, 9], so not the 3 steps of array \"reward\""), "{err}");
        let err = import_one("dtype", ("image", Array::new("<f4", vec![6, 2, 2, 1], f32s(24))), 6);
        assert!(err.contains("array \"image\" has dtype <f4"), "{err}");
        let err = import_one("none", ("observation", Array::new("<f4", vec![6, 9], f32s(54))), 6);
        assert!(err.contains("missing the observations"), "{err}");
        let _ = std::fs::remove_dir_all(&root);
    }
}
