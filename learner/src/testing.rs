//! Test support shared by the learner's unit tests.

/// Runs the test `path` (its module path inside the crate, e.g. `agent::tests::name`) alone in a
/// child process of this test binary and asserts that it passed; returns `true` in the parent,
/// `false` in the child (which then runs the test body). For tests that compare draws from
/// libtorch's process-wide generator: a test in another thread could draw from it in between.
pub(crate) fn ran_alone_in_child(path: &str) -> bool {
    const CHILD: &str = "LEARNER_TEST_RUN_ALONE";
    if std::env::var_os(CHILD).is_some() {
        return false;
    }
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args([path, "--exact", "--test-threads=1", "--nocapture"])
        .env(CHILD, "1")
        .output()
        .unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success() && text.contains("1 passed"), "child run of {path} failed:\n{text}");
    true
}

/// The values of `t`, flattened, as f64.
pub(crate) fn vals(t: &tch::Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(tch::Kind::Double).reshape([-1])).unwrap()
}

/// Asserts that `a` and `b` have equal lengths and agree element-wise within `tol`.
pub(crate) fn close(a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len(), "{a:?} vs {b:?}");
    assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol), "{a:?} vs {b:?}");
}
