//! Datasets shared with the Python world: export to .npz, read and rewrite with numpy
//! (compressed), import back, export again: numpy sees the same arrays at every step.
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use tests::{bin, last_json, python, remove_namespace_files, unique_namespace, Proc};

const CHECK: &str = r#"
import sys, glob, os, numpy as np
mode, first, rewritten, second = sys.argv[1:5]
files = sorted(glob.glob(os.path.join(first, "*.npz")))
assert files, "no files exported"
total = 0
for i, f in enumerate(files):
    d = np.load(f)
    assert sorted(d.files) == ["action", "is_first", "is_last", "is_terminal", "reward", "vector"], d.files
    L = d["reward"].shape[0]
    assert d["vector"].shape == (L, 9) and d["vector"].dtype == np.float32
    assert d["action"].shape == (L,) and d["action"].dtype == np.int32
    for k in ["is_first", "is_last", "is_terminal"]:
        assert d[k].dtype == np.bool_ and d[k].shape == (L,), k
    assert d["is_first"][0] and not d["is_first"][1:].any()
    assert d["is_last"][-1] and not d["is_last"][:-1].any()
    # toy/corridor: the reset observation is cell 0 with all the time left.
    assert d["vector"][0][0] == 1.0 and d["vector"][0][-1] == 1.0
    assert d["action"][0] == 0
    assert (d["is_terminal"] <= d["is_last"]).all()
    total += L
    if mode == "write":
        np.savez_compressed(os.path.join(rewritten, f"ep{i:04d}.npz"), **{k: d[k] for k in d.files})
if mode == "write":
    sys.exit(0)
again = sorted(glob.glob(os.path.join(second, "*.npz")))
assert len(again) == len(files), (len(again), len(files))
for f, g in zip(files, again):
    a, b = np.load(f), np.load(g)
    for k in a.files:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), (f, g, k)
print(total)
"#;

#[test]
fn episodes_round_trip_through_numpy_npz_files() {
    let ns = unique_namespace("npz");
    let run_dir = std::env::temp_dir().join(format!("tandem-test-{ns}"));
    let _ = std::fs::remove_dir_all(&run_dir);
    let args = |process: &str| {
        let mut c = Command::new(bin(process));
        c.args(if process == "actor" { ["run"] } else { ["serve"] }).args([
            "--preset".to_owned(),
            "ci".to_owned(),
            "--set".to_owned(),
            format!("experiment.namespace=\"{ns}\""),
            "--set".to_owned(),
            format!("experiment.run_dir=\"{}\"", run_dir.display()),
        ]);
        c
    };
    let server = Proc::spawn("buffer-server", &mut args("buffer-server"));
    last_json("actor", &Proc::spawn("actor", &mut args("actor")).finish(Duration::from_secs(60)));
    server.interrupt();
    server.finish(Duration::from_secs(30));
    remove_namespace_files(&ns);

    let (first, rewritten, second) = (run_dir.join("npz-first"), run_dir.join("npz-numpy"), run_dir.join("npz-second"));
    std::fs::create_dir_all(&rewritten).unwrap();
    let export = |dataset: &str, out: &PathBuf| {
        let out =
            Command::new(bin("buffer-server")).args(["export", "--run-dir"]).arg(&run_dir).args(["--dataset", dataset, "--out"]).arg(out).output().unwrap();
        last_json("export", &out)
    };
    let exported = export("pipeline", &first);
    let episodes = exported["episodes"].as_u64().unwrap();
    assert!(episodes > 5, "{exported}");

    // numpy reads our files and writes them back compressed; we import those and export again.
    let check = |mode: &str| Command::new(python()).args(["-c", CHECK, mode]).arg(&first).arg(&rewritten).arg(&second).output().unwrap();
    let out = check("write");
    assert!(out.status.success(), "numpy could not read our files: {}", String::from_utf8_lossy(&out.stderr));
    let imported = Command::new(bin("buffer-server"))
        .args(["import", "--run-dir"])
        .arg(&run_dir)
        .args(["--dataset", "from_numpy", "--env", "toy/corridor", "--action", "discrete:2", "--from"])
        .arg(&rewritten)
        .output()
        .unwrap();
    let imported = last_json("import", &imported);
    assert_eq!(imported["episodes"].as_u64(), Some(episodes), "{imported}");
    export("from_numpy", &second);
    let out = check("compare");
    assert!(out.status.success(), "numpy check failed: {}", String::from_utf8_lossy(&out.stderr));
    let steps: u64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    assert_eq!(imported["steps"].as_u64(), Some(steps));
    let _ = std::fs::remove_dir_all(&run_dir);
}

/// Writes one folder of `.npz` files per case (numpy, as a Python user would), each a corridor
/// episode with one thing wrong, plus `good`.
const BAD_FILES: &str = r#"
import sys, os, numpy as np
root = sys.argv[1]
def episode(L=4):
    vector = np.zeros((L, 9), np.float32); vector[:, 0] = 1.0
    flags = lambda i: np.array([j == i for j in range(L)])
    return dict(vector=vector, action=np.zeros(L, np.int32), reward=np.zeros(L, np.float32),
                is_first=flags(0), is_last=flags(L - 1), is_terminal=np.zeros(L, bool))
def case(name, **changes):
    d = episode(); d.update(changes)
    os.makedirs(os.path.join(root, name)); np.savez(os.path.join(root, name, "ep.npz"), **d)
e = episode()
case("good")
case("nan_reward", reward=np.array([0, np.nan, 0, 0], np.float32))
v = e["vector"].copy(); v[2, 3] = np.inf
case("inf_obs", vector=v)
case("action_99", action=np.array([0, 1, 99, 0], np.int32))
case("no_last", is_last=np.zeros(4, bool))
case("no_first", is_first=np.zeros(4, bool))
case("two_episodes", is_last=np.array([0, 1, 0, 1], bool), is_first=np.array([1, 0, 1, 0], bool))
case("breakout_obs", vector=np.zeros((4, 400), np.float32))
"#;

#[test]
fn an_import_that_is_not_whole_episodes_of_the_env_is_refused_naming_the_file_and_what_is_wrong() {
    let root = std::env::temp_dir().join(format!("tandem-test-{}", unique_namespace("npzbad")));
    let _ = std::fs::remove_dir_all(&root);
    let files = root.join("files");
    let out = Command::new(python()).args(["-c", BAD_FILES]).arg(&files).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let import = |case: &str, env: &str, action: Option<&str>| {
        let mut c = Command::new(bin("buffer-server"));
        c.args(["import", "--run-dir"]).arg(&root).args(["--dataset", case, "--env", env, "--from"]).arg(files.join(case));
        if let Some(a) = action {
            c.args(["--action", a]);
        }
        let out = c.output().unwrap();
        let dataset_left = root.join("datasets").join(case).exists();
        (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned(), dataset_left)
    };
    let cases: &[(&str, &str, Option<&str>, &[&str])] = &[
        ("nan_reward", "toy/corridor", None, &["ep.npz", "\"reward\" step 1", "not finite"]),
        ("inf_obs", "toy/corridor", None, &["ep.npz", "\"vector\" step 2", "not finite"]),
        ("action_99", "toy/corridor", None, &["\"action\" step 2", "99 is not an action index in 0..2"]),
        ("action_99", "toy/corridor", Some("discrete:2"), &["\"action\" step 2"]),
        ("good", "toy/corridor", Some("discrete:0"), &["discrete:0", ">= 1"]),
        ("good", "toy/corridor", Some("discrete:3"), &["not toy/corridor's action space"]),
        ("good", "toy/nowhere", None, &["unknown env id \"toy/nowhere\"", "toy/corridor"]),
        ("good", "minatar/breakout", None, &["not minatar/breakout's", "another env"]),
        ("breakout_obs", "toy/corridor", None, &["Vector { dim: 400 }", "not toy/corridor's"]),
        ("no_last", "toy/corridor", None, &["step 3", "lacks is_last"]),
        ("no_first", "toy/corridor", None, &["step 0", "lacks is_first"]),
        ("two_episodes", "toy/corridor", None, &["step 1", "one file holds one episode"]),
    ];
    for (case, env, action, expect) in cases {
        let (ok, stderr, left) = import(case, env, *action);
        assert!(!ok, "{case} with --env {env} {action:?} was accepted");
        assert!(!left, "{case}: a refused import leaves no dataset");
        for e in *expect {
            assert!(stderr.contains(e), "{case} ({env}, {action:?}): {e:?} missing from: {stderr}");
        }
    }
    let (ok, stderr, left) = import("good", "toy/corridor", Some("discrete:2"));
    assert!(ok && left, "the good file imports: {stderr}");
    let _ = std::fs::remove_dir_all(&root);
}
