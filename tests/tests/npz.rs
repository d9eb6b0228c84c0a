//! Datasets shared with the Python world: export to .npz, read and rewrite with numpy
//! (compressed), import back, export again: numpy sees the same arrays at every step.
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use tests::{bin, last_json, remove_namespace_files, unique_namespace, Proc};

fn python() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python");
    assert!(p.exists(), "{} is missing: run deploy/bootstrap", p.display());
    p
}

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
        let out = Command::new(bin("buffer-server")).args(["export", "--run-dir"]).arg(&run_dir).args(["--dataset", dataset, "--out"]).arg(out).output().unwrap();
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
