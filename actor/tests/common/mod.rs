//! What the reference checks share: the bootstrap venv's Python, scratch folders, and comparing
//! two sets of episode starts by the mean of every observation value.
// Each test binary that includes this module uses part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// The bootstrap venv's Python, which `installs` the reference package (for the message when it
/// is missing).
pub fn python(installs: &str) -> PathBuf {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python");
    assert!(python.is_file(), "no Python at {}: run deploy/bootstrap (it installs {installs})", python.display());
    python
}

/// A new empty folder `tandem-<test>-<pid>-<name>` in the temp folder.
pub fn scratch(test: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tandem-{test}-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn mean_and_standard_error(rows: &[Vec<f64>], i: usize) -> (f64, f64) {
    let n = rows.len() as f64;
    let mean = rows.iter().map(|r| r[i]).sum::<f64>() / n;
    let var = rows.iter().map(|r| (r[i] - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

/// Asserts that the mean of every observation value over our starts and over the reference's
/// agree within 5 combined standard errors, plus `rounding`·max(1, |reference mean|) for values
/// that hardly vary (our observations are f32). Prints the largest difference in standard
/// errors. `env` and `reference` name the two sides in messages.
pub fn assert_start_means_agree(env: &str, reference: &str, ours: &[Vec<f64>], theirs: &[Vec<f64>], rounding: f64) {
    assert_eq!(ours[0].len(), theirs[0].len(), "{env}: observation length");
    let mut worst = (0.0f64, 0usize);
    for i in 0..ours[0].len() {
        let (m1, s1) = mean_and_standard_error(ours, i);
        let (m2, s2) = mean_and_standard_error(theirs, i);
        let se = (s1 * s1 + s2 * s2).sqrt();
        let allowed = 5.0 * se + rounding * m2.abs().max(1.0);
        assert!((m1 - m2).abs() <= allowed, "{env} obs[{i}]: mean over {} starts {m1} (±{s1}) vs {reference} {m2} (±{s2})", ours.len());
        if se > 1e-9 && (m1 - m2).abs() / se > worst.0 {
            worst = ((m1 - m2).abs() / se, i);
        }
    }
    println!("{env}: {} starts; largest mean difference {:.2} standard errors (obs[{}])", ours.len(), worst.0, worst.1);
}
