//! Datasets in Minari's format, through the real `minari` package (0.5.4) of the venv:
//!
//! - the round trip for a vector env with discrete actions (`toy/corridor`), an image env
//!   (`minatar/breakout`) and a continuous one (`dmc/cheetah_run`): tandem → Minari →
//!   `minari.load_dataset`, every array compared with what tandem stored; then Minari → tandem,
//!   and every stored array compared again;
//! - a dataset that `minari.DataCollector` records from Metaworld's Gymnasium env is imported as
//!   `metaworld/button-press`, and a Passive learner trains on it through the real processes;
//! - bad input (no metadata.json, a truncated HDF5 file, NaN rewards, an action outside the space,
//!   observations of the wrong shape, a Tuple space, episodes without truncations, an id with
//!   `..`) is refused naming the episode and field, and nothing is imported.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

use tests::{bin, last_json, python, Experiment, Proc};

fn py(script: &str, args: &[&str], env: &[(&str, &Path)]) -> Output {
    let mut c = Command::new(python());
    c.arg("-c").arg(script).args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().unwrap()
}

fn ok(what: &str, out: Output) -> Output {
    assert!(out.status.success(), "{what} failed: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

/// Random whole episodes of an env's layout as `.npz` files (DreamerV3 keys): lengths 2..40,
/// every other one ending truncated (is_last without is_terminal).
const MAKE: &str = r#"
import sys, os, numpy as np
out, kind, shape, act, n = sys.argv[1], sys.argv[2], [int(x) for x in sys.argv[3].split("x")], sys.argv[4], int(sys.argv[5])
success = len(sys.argv) > 6 and sys.argv[6] == "success"
os.makedirs(out, exist_ok=True)
rng = np.random.default_rng(7)
for i in range(n):
    L = int(rng.integers(2, 40))
    d = {}
    if kind == "image":
        d["image"] = rng.integers(0, 256, (L, *shape), dtype=np.uint8)
    else:
        d["vector"] = rng.normal(size=(L, *shape)).astype(np.float32)
    if act.startswith("discrete:"):
        d["action"] = rng.integers(0, int(act.split(":")[1]), L).astype(np.int32)
    else:
        d["action"] = rng.uniform(-1, 1, (L, int(act.split(":")[1]))).astype(np.float32)
    d["action"][0] = 0
    d["reward"] = rng.normal(size=L).astype(np.float32)
    d["reward"][0] = 0
    d["is_first"] = np.arange(L) == 0
    d["is_last"] = np.arange(L) == L - 1
    d["is_terminal"] = d["is_last"] & (i % 2 == 0)
    if success:
        d["success"] = rng.random(L) < 0.3
    np.savez(os.path.join(out, f"ep{i:04d}.npz"), **d)
"#;

/// Minari's view of the export against tandem's own `.npz` export of the same dataset.
const COMPARE_MINARI: &str = r#"
import sys, glob, os, re, numpy as np, minari
ids, stored = sys.argv[1], sys.argv[2]
# In stored order: the export's running index (…-slot<S>-<index>-len<L>.npz).
files = sorted(glob.glob(os.path.join(stored, "*.npz")), key=lambda f: int(re.search(r"-(\d{6})-len", f).group(1)))
d = minari.load_dataset(ids)
assert d.total_episodes == len(files), (d.total_episodes, len(files))
steps = 0
for ep, f in zip(d.iterate_episodes(), files):
    t = np.load(f)
    obs = t["image"] if "image" in t.files else t["vector"]
    L = len(t["reward"])
    assert ep.observations.shape == obs.shape and ep.observations.dtype == obs.dtype, (f, ep.observations.shape, obs.shape, ep.observations.dtype)
    assert np.array_equal(ep.observations, obs), f
    assert np.array_equal(ep.actions, t["action"][1:].astype(ep.actions.dtype)), f
    assert np.array_equal(ep.rewards, t["reward"][1:].astype(np.float64)), f
    assert np.array_equal(ep.terminations, t["is_terminal"][1:]), f
    trunc = np.zeros(L - 1, bool); trunc[-1] = bool(t["is_last"][-1] and not t["is_terminal"][-1])
    assert np.array_equal(ep.truncations, trunc), f
    if "success" in t.files:
        assert np.array_equal(ep.infos["success"], t["success"]), f
    else:
        assert not ep.infos or "success" not in ep.infos, f
    steps += L - 1
assert d.total_steps == steps, (d.total_steps, steps)
assert d.spec.dataset_id == ids
print(len(files), steps)
"#;

/// Two `.npz` exports hold the same episodes, array for array.
const COMPARE_NPZ: &str = r#"
import sys, glob, os, numpy as np
a, b = (sorted(glob.glob(os.path.join(x, "*.npz"))) for x in sys.argv[1:3])
assert len(a) == len(b) and a, (len(a), len(b))
for x, y in zip(a, b):
    p, q = np.load(x), np.load(y)
    assert sorted(p.files) == sorted(q.files), (p.files, q.files)
    for k in p.files:
        assert p[k].dtype == q[k].dtype and np.array_equal(p[k], q[k]), (x, y, k)
print(len(a))
"#;

fn export_npz(run_dir: &Path, dataset: &str, out: &Path) {
    ok(
        "export npz",
        Command::new(bin("buffer-server")).args(["export", "--dataset", dataset, "--run-dir"]).arg(run_dir).arg("--out").arg(out).output().unwrap(),
    );
}

fn import_minari(run_dir: &Path, dataset: &str, env: &str, from: &Path) -> Output {
    Command::new(bin("buffer-server"))
        .args(["import", "--format", "minari", "--dataset", dataset, "--env", env, "--run-dir"])
        .arg(run_dir)
        .arg("--from")
        .arg(from)
        .output()
        .unwrap()
}

fn round_trip(env: &str, kind: &str, shape: &str, action: &str, success: bool) {
    let root = std::env::temp_dir().join(format!("tandem-minari-{}-{}", std::process::id(), env.replace('/', "-")));
    let _ = std::fs::remove_dir_all(&root);
    let (made, run_dir, minari_root) = (root.join("made"), root.join("run"), root.join("minari"));
    ok("making episodes", py(MAKE, &[made.to_str().unwrap(), kind, shape, action, "12", if success { "success" } else { "" }], &[]));
    ok(
        "npz import",
        Command::new(bin("buffer-server"))
            .args(["import", "--dataset", "d", "--env", env, "--run-dir"])
            .arg(&run_dir)
            .arg("--from")
            .arg(&made)
            .output()
            .unwrap(),
    );
    let stored = root.join("stored");
    export_npz(&run_dir, "d", &stored);
    let out = ok(
        "minari export",
        Command::new(bin("buffer-server"))
            .args(["export", "--format", "minari", "--dataset", "d", "--run-dir"])
            .arg(&run_dir)
            .arg("--out")
            .arg(&minari_root)
            .output()
            .unwrap(),
    );
    let summary = last_json("minari export", &out);
    let id = format!("tandem/{env}/d-v0");
    assert_eq!(summary["minari"]["id"], id.as_str(), "{summary}");
    let seen = ok("minari.load_dataset", py(COMPARE_MINARI, &[&id, stored.to_str().unwrap()], &[("MINARI_DATASETS_PATH", &minari_root)]));
    assert!(String::from_utf8_lossy(&seen.stdout).starts_with("12 "), "{}", String::from_utf8_lossy(&seen.stdout));

    // And back: Minari → tandem holds the same arrays as the first dataset.
    let back = ok("minari import", import_minari(&run_dir, "back", env, &minari_root.join(&id)));
    let b = last_json("minari import", &back);
    assert_eq!(b["episodes"], 12, "{b}");
    let again = root.join("again");
    export_npz(&run_dir, "back", &again);
    ok("the stored arrays after the round trip", py(COMPARE_NPZ, &[stored.to_str().unwrap(), again.to_str().unwrap()], &[]));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_vector_dataset_with_discrete_actions_round_trips_through_minari() {
    round_trip("toy/corridor", "vector", "9", "discrete:2", false);
}

#[test]
fn an_image_dataset_round_trips_through_minari() {
    round_trip("minatar/breakout", "image", "32x32x3", "discrete:6", false);
}

#[test]
fn a_continuous_action_dataset_round_trips_through_minari() {
    round_trip("dmc/cheetah_run", "vector", "17", "continuous:6", false);
}

#[test]
fn metaworld_steps_carry_their_success_through_the_store_and_minari() {
    round_trip("metaworld/button-press", "vector", "39", "continuous:4", true);
}

/// The arrays of every `.npz` file in a folder: (file, keys).
const KEYS: &str = r#"
import sys, glob, os, json, numpy as np
print(json.dumps({os.path.basename(f): sorted(np.load(f).files) for f in sorted(glob.glob(os.path.join(sys.argv[1], "*.npz")))}))
"#;

#[test]
fn a_dataset_stored_before_steps_carried_success_still_opens_and_exports_without_it() {
    let root = std::env::temp_dir().join(format!("tandem-minari-old-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let run_dir = root.join("run");
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/datasets/before-success");
    std::fs::create_dir_all(run_dir.join("datasets/before-success")).unwrap();
    for f in std::fs::read_dir(&fixture).unwrap().flatten() {
        std::fs::copy(f.path(), run_dir.join("datasets/before-success").join(f.file_name())).unwrap();
    }
    let audit = ok("summary", Command::new(bin("buffer-server")).args(["summary", "--dataset", "before-success", "--run-dir"]).arg(&run_dir).output().unwrap());
    let audit = last_json("summary", &audit);
    assert_eq!((audit["steps"].as_u64(), audit["episodes"].as_u64(), audit["invalid"].as_u64()), (Some(21), Some(3), Some(0)), "{audit}");
    let out = root.join("npz");
    export_npz(&run_dir, "before-success", &out);
    let keys = ok("reading the export", py(KEYS, &[out.to_str().unwrap()], &[]));
    let keys: serde_json::Value = serde_json::from_slice(&keys.stdout).unwrap();
    let files = keys.as_object().unwrap();
    assert_eq!(files.len(), 3, "{keys}");
    assert!(files.values().all(|k| k.as_array().unwrap().iter().all(|k| k != "success")), "read as no success: {keys}");
    ok(
        "minari export of the old dataset",
        Command::new(bin("buffer-server"))
            .args(["export", "--format", "minari", "--dataset", "before-success", "--run-dir"])
            .arg(&run_dir)
            .arg("--out")
            .arg(root.join("minari"))
            .output()
            .unwrap(),
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// Metaworld's Gymnasium env recorded with `minari.DataCollector` (random actions, short episodes).
const COLLECT: &str = r#"
import sys, os, numpy as np, gymnasium as gym, metaworld, minari, mujoco
from metaworld.sawyer_xyz_env import SawyerMocapBase
root, episodes = sys.argv[1], int(sys.argv[2])

# The one fix the package needs for MuJoCo 3.17 (actor/tests/metaworld_reference.py says why):
# a weld's eq_data has 12 entries there, the package writes 11.
def reset_mocap_welds(self):
    if self.model.nmocap > 0 and self.model.eq_data is not None:
        for i in range(self.model.neq):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_data[i] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0, 0.0]
SawyerMocapBase.reset_mocap_welds = reset_mocap_welds

os.environ["MINARI_DATASETS_PATH"] = root
# The registered spec holds a callable entry point, which Gymnasium cannot write as JSON: the
# collector sees the env without it. Minari keeps infos only when reset's and step's have the
# same keys: both give the package's success flag.
class Recorded(gym.Wrapper):
    @property
    def spec(self):
        return None
    def reset(self, **kw):
        obs, _ = self.env.reset(**kw)
        return obs, {"success": 0.0}
    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return obs, r, term, trunc, {"success": float(info["success"])}
env = minari.DataCollector(Recorded(gym.make("Meta-World/MT1", env_name="button-press-v3", max_episode_steps=60)), record_infos=True)
for i in range(episodes):
    env.reset(seed=i)
    while True:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            break
d = env.create_dataset(dataset_id="test/button-press-random-v0", algorithm_name="random", author="tandem tests")
print(d.total_episodes, d.total_steps)
"#;

#[test]
fn a_passive_learner_trains_on_a_dataset_minari_collected_from_metaworld() {
    let exp = Experiment::new("minaripassive");
    let root = exp.run_dir.join("minari");
    let out = ok("DataCollector on Meta-World/MT1 button-press-v3", py(COLLECT, &[root.to_str().unwrap(), "6"], &[]));
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("6 360"), "{}", String::from_utf8_lossy(&out.stdout));
    let imported = ok("minari import", import_minari(&exp.run_dir, "mw", "metaworld/button-press", &root.join("test/button-press-random-v0")));
    let i = last_json("minari import", &imported);
    assert_eq!((i["episodes"].as_u64(), i["steps"].as_u64()), (Some(6), Some(366)), "{i}");

    let _server = exp.server();
    let _actor = Proc::spawn(
        "actor serve",
        Command::new(bin("actor")).args(["serve", "--id", "a0", "--dataset", "eval"]).args(exp.args(&[
            "--set",
            "actor.slots=1",
            "--set",
            "actor.env=\"metaworld/button-press\"",
        ])),
    );
    let learner = Proc::spawn(
        "learner passive",
        Command::new(bin("learner"))
            .args(["run", "--regime", "passive", "--id", "passive", "--dataset", "mw", "--max-updates", "6"])
            .args(exp.args(tests::FAST_LEARNER))
            .args([
                "--set",
                "learner.eval_episodes=1",
                "--set",
                "learner.eval_slots=1",
                "--set",
                "learner.log_every_updates=2",
                "--set",
                "buffer.min_steps=64",
            ]),
    );
    let out = learner.finish(Duration::from_secs(600));
    assert!(out.status.success(), "the Passive learner on the Minari data failed: {}", String::from_utf8_lossy(&out.stderr));
    let summary = last_json("learner", &out);
    assert_eq!(summary["updates"], 6, "{summary}");
    assert_eq!(summary["dataset"], "mw", "{summary}");
    assert_eq!(summary["finished"], true, "{summary}");

    // The success the package recorded is stored with every step.
    let exported = exp.run_dir.join("mw-npz");
    export_npz(&exp.run_dir, "mw", &exported);
    let keys = ok("reading the export", py(KEYS, &[exported.to_str().unwrap()], &[]));
    let keys: serde_json::Value = serde_json::from_slice(&keys.stdout).unwrap();
    assert!(keys.as_object().unwrap().values().all(|k| k.as_array().unwrap().iter().any(|k| k == "success")), "{keys}");

    // Its evaluation on Metaworld carries the success rate, and a report plots it.
    let metrics = std::fs::read_to_string(exp.run_dir.join("passive/metrics.jsonl")).unwrap();
    let evals: Vec<serde_json::Value> =
        metrics.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()).filter(|l| l["kind"] == "eval").collect();
    assert!(!evals.is_empty() && evals.iter().all(|e| e["success_rate"].as_f64().is_some_and(|r| (0.0..=1.0).contains(&r))), "{evals:?}");
    let study = exp.run_dir.join("study");
    let learner = study.join("metaworld-button-press/seed0/passive");
    std::fs::create_dir_all(&learner).unwrap();
    std::fs::write(study.join("study.json"), r#"{"name": "minari-passive"}"#).unwrap();
    for f in ["run.json", "metrics.jsonl", "summary.json"] {
        std::fs::copy(exp.run_dir.join("passive").join(f), learner.join(f)).unwrap();
    }
    let report = Command::new(bin("tandem")).arg("report").arg(&study).output().unwrap();
    assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
    let csv = std::fs::read_to_string(study.join("report/evals.csv")).unwrap();
    assert!(csv.lines().next().unwrap().split(',').any(|c| c == "success_rate"), "{csv}");
    let svg = std::fs::read_to_string(study.join("report/curves-metaworld-button-press.svg")).unwrap();
    assert!(svg.contains("success rate"), "the curves show a success-rate panel beside the score");
}

/// Damaged or unrepresentable Minari datasets, each made from a good one.
const DAMAGE: &str = r#"
import sys, os, json, shutil, h5py, numpy as np
good, out, case = sys.argv[1], sys.argv[2], sys.argv[3]
shutil.copytree(good, out)
data = os.path.join(out, "data")
main, meta = os.path.join(data, "main_data.hdf5"), os.path.join(data, "metadata.json")
if case == "no_metadata":
    os.remove(meta)
elif case == "truncated_hdf5":
    size = os.path.getsize(main)
    with open(main, "r+b") as f:
        f.truncate(size // 2)
elif case == "tuple_space":
    m = json.load(open(meta))
    m["observation_space"] = json.dumps({"type": "Tuple", "subspaces": [json.loads(m["observation_space"])]})
    json.dump(m, open(meta, "w"))
elif case == "dotdot_id":
    m = json.load(open(meta)); m["dataset_id"] = "tandem/../escape-v0"; json.dump(m, open(meta, "w"))
else:
    with h5py.File(main, "a") as f:
        ep = f["episode_3"]
        if case == "nan_reward":
            ep["rewards"][2] = np.nan
        elif case == "action_outside":
            ep["actions"][1] = 7
        elif case == "obs_shape":
            obs = ep["observations"][()]
            del ep["observations"]
            ep["observations"] = obs[:, :5]
        elif case == "no_truncations":
            del ep["truncations"]
"#;

#[test]
fn a_minari_dataset_that_tandem_cannot_take_is_refused_naming_the_episode_and_field_and_nothing_is_imported() {
    let root = std::env::temp_dir().join(format!("tandem-minari-bad-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (made, run_dir, minari_root) = (root.join("made"), root.join("run"), root.join("minari"));
    ok("making episodes", py(MAKE, &[made.to_str().unwrap(), "vector", "9", "discrete:2", "6"], &[]));
    ok(
        "npz import",
        Command::new(bin("buffer-server"))
            .args(["import", "--dataset", "d", "--env", "toy/corridor", "--run-dir"])
            .arg(&run_dir)
            .arg("--from")
            .arg(&made)
            .output()
            .unwrap(),
    );
    ok(
        "minari export",
        Command::new(bin("buffer-server"))
            .args(["export", "--format", "minari", "--dataset", "d", "--run-dir"])
            .arg(&run_dir)
            .arg("--out")
            .arg(&minari_root)
            .output()
            .unwrap(),
    );
    let good = minari_root.join("tandem/toy/corridor/d-v0");
    let cases: &[(&str, &[&str])] = &[
        ("no_metadata", &["no metadata.json"]),
        ("truncated_hdf5", &["main_data.hdf5", "HDF5"]),
        ("tuple_space", &["observation_space", "Tuple"]),
        ("dotdot_id", &["dataset_id", ".."]),
        ("nan_reward", &["episode 3", "rewards", "nan"]),
        ("action_outside", &["episode 3", "actions", "Discrete(2)"]),
        ("obs_shape", &["episode 3", "observations", "shape"]),
        ("no_truncations", &["episode 3", "truncations"]),
    ];
    for (case, names) in cases {
        let bad = root.join(format!("bad-{case}"));
        ok(case, py(DAMAGE, &[good.to_str().unwrap(), bad.to_str().unwrap(), case], &[]));
        let out = import_minari(&run_dir, case, "toy/corridor", &bad);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{case}: imported: {}", String::from_utf8_lossy(&out.stdout));
        assert_eq!(out.status.code(), Some(1), "{case}: a clear error, not a crash: {err}");
        for n in *names {
            assert!(err.contains(n), "{case}: the error does not name {n:?}: {err}");
        }
        let left: Vec<String> = std::fs::read_dir(run_dir.join("datasets")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        assert!(left.iter().all(|n| !n.contains(case)), "{case}: something of the failed import is left: {left:?}");
    }
    // Another env's data, and a dataset id that climbs out of the Minari root.
    let out = import_minari(&run_dir, "maze", "toy/maze", &good);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("toy/maze"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = import_minari(&run_dir, "climb", "toy/corridor", Path::new("../tandem/x-v0"));
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains(".."), "{}", String::from_utf8_lossy(&out.stderr));
    // A tandem dataset name is one path component.
    for name in ["../escape", "a/b"] {
        let out = import_minari(&run_dir, name, "toy/corridor", &good);
        assert_eq!(out.status.code(), Some(2), "{name}: refused as a bad argument: {}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stderr).contains(name), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let _ = std::fs::remove_dir_all(&root);
}
