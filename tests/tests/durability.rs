//! kill -9 of the buffer-server at arbitrary moments during ingest: after every restart it still
//! holds every step it acknowledged, the actor re-registers and republishes what was not durable,
//! and at the end every slot's sequence is complete: no gap, no duplicate.
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use tests::{bin, last_json, remove_namespace_files, unique_namespace, Proc};

fn args(ns: &str, run_dir: &Path, extra: &[&str]) -> Vec<String> {
    let mut a = vec![
        "--preset".to_owned(),
        "ci".to_owned(),
        "--set".to_owned(),
        format!("experiment.namespace=\"{ns}\""),
        "--set".to_owned(),
        format!("experiment.run_dir=\"{}\"", run_dir.display()),
    ];
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

/// The acknowledged-steps counter of the running server (whose address file the test removed
/// before starting it, so a stale file of its predecessor is never read), once it reaches
/// `at_least`: kill points follow the server's progress, not the clock, so a slow or busy
/// machine moves them in time but not in what they test.
fn acknowledged_at_least(run_dir: &Path, at_least: u64) -> u64 {
    let path = run_dir.join("metrics-buffer-server.addr");
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut last = None;
    loop {
        if let Some(v) = std::fs::read_to_string(&path).ok().and_then(|addr| acknowledged_metric(&addr)) {
            if v >= at_least {
                return v;
            }
            last = Some(v);
        }
        assert!(Instant::now() < deadline, "the buffer-server acknowledged {last:?} steps in 120 s, not {at_least}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn acknowledged_metric(addr: &str) -> Option<u64> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr.trim()).ok()?;
    write!(s, "GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    text.lines().find_map(|l| l.strip_prefix("buffer_server_acknowledged_steps_total ")).and_then(|v| v.trim().parse().ok())
}

fn stored(run_dir: &PathBuf) -> serde_json::Value {
    let out = Command::new(bin("buffer-server")).args(["summary", "--run-dir"]).arg(run_dir).output().unwrap();
    last_json("buffer-server summary", &out)
}

#[test]
fn the_buffer_server_killed_repeatedly_during_ingest_keeps_every_acknowledged_step() {
    let ns = unique_namespace("sigkillserver");
    let run_dir = std::env::temp_dir().join(format!("tandem-test-{ns}"));
    let _ = std::fs::remove_dir_all(&run_dir);
    let serve = || {
        let _ = std::fs::remove_file(run_dir.join("metrics-buffer-server.addr"));
        Proc::spawn("buffer-server", Command::new(bin("buffer-server")).arg("serve").args(args(&ns, &run_dir, &[])))
    };
    let mut server = serve();
    // 2 slots × 400 000 steps, every 64-step chunk fsynced: long enough to be killed mid-stream.
    let actor = Proc::spawn("actor", Command::new(bin("actor")).arg("run").args(args(&ns, &run_dir, &["--set", "pipeline.steps_per_slot=400000"])));
    let mut held_before = 0u64;
    // Kill points in acknowledged steps of each server instance: right after the first chunk
    // (the dataset was just created), then deeper into the stream.
    for (kill, at_least) in [1u64, 3_000, 20_000, 60_000].into_iter().enumerate() {
        let acked = acknowledged_at_least(&run_dir, at_least);
        let _ = Command::new("kill").args(["-KILL", &server.pid().to_string()]).status();
        let _ = server.finish(Duration::from_secs(10));
        let s = stored(&run_dir);
        let steps = s["steps"].as_u64().unwrap();
        assert!(steps >= held_before + acked, "kill {kill}: {steps} steps on disk, but {held_before} were held at start and {acked} acknowledged since: {s}");
        assert_eq!((s["gaps"].as_u64(), s["duplicates"].as_u64()), (Some(0), Some(0)), "kill {kill}: {s}");
        held_before = steps;
        server = serve();
    }
    let out = actor.finish(Duration::from_secs(240));
    assert!(out.status.success(), "actor failed: {}", String::from_utf8_lossy(&out.stderr));
    let summary = last_json("actor", &out);
    assert_eq!(summary["published"], serde_json::json!([400000, 400000]), "{summary}");
    assert_eq!(summary["acknowledged"], summary["published"]);
    assert!(summary["reconnects"].as_u64().unwrap() >= 1, "the actor should have lost the server at least once: {summary}");
    server.interrupt();
    let _ = server.finish(Duration::from_secs(30));
    let s = stored(&run_dir);
    assert_eq!(s["steps"], 800000, "{s}");
    assert_eq!((s["gaps"].as_u64(), s["duplicates"].as_u64(), s["invalid"].as_u64()), (Some(0), Some(0), Some(0)), "{s}");
    remove_namespace_files(&ns);
    let _ = std::fs::remove_dir_all(&run_dir);
}

/// A buffer-server whose writes fail (its file size limit stands in for a full disk: writes past
/// it fail with EFBIG as they would with ENOSPC) stops with the error naming the file; its actor
/// notices within seconds and says why the server is gone, and what was acknowledged is stored.
#[test]
fn an_actor_whose_server_stops_on_a_write_error_says_so_within_seconds_with_the_reason() {
    use std::os::unix::process::CommandExt;
    let ns = unique_namespace("diskfull");
    let run_dir = std::env::temp_dir().join(format!("tandem-test-{ns}"));
    let _ = std::fs::remove_dir_all(&run_dir);
    let mut server = Command::new(bin("buffer-server"));
    server.arg("serve").args(args(&ns, &run_dir, &[]));
    // SAFETY: only async-signal-safe calls between fork and exec. An ignored SIGXFSZ stays
    // ignored across exec, so writes past the limit fail with EFBIG instead of killing it.
    unsafe {
        server.pre_exec(|| {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            Ok(())
        });
    }
    let server = Proc::spawn("buffer-server", &mut server);
    let actor = Proc::spawn("actor", Command::new(bin("actor")).arg("run").args(args(&ns, &run_dir, &["--set", "pipeline.steps_per_slot=100000"])));
    acknowledged_at_least(&run_dir, 1000);
    // From now on no file of the server may grow past 4 KiB: the segment already has.
    let limit = libc::rlimit { rlim_cur: 4096, rlim_max: 4096 };
    // SAFETY: plain syscall on our own child.
    let set = unsafe { libc::prlimit(server.pid() as i32, libc::RLIMIT_FSIZE, &limit, std::ptr::null_mut()) };
    assert_eq!(set, 0, "prlimit: {}", std::io::Error::last_os_error());
    let out = server.finish(Duration::from_secs(120));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("segment-") && err.contains("File too large"), "the server names the file: {err}");
    // The actor now waits for a restart; it has told why within a few seconds.
    std::thread::sleep(Duration::from_secs(5));
    actor.interrupt();
    let out = actor.finish(Duration::from_secs(20));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("lost the buffer-server: it stopped with an error") && err.contains("File too large"), "the actor says why: {err}");
    assert!(!out.status.success() && err.contains("lost the buffer-server of namespace"), "{err}");
    let audit = Command::new(bin("buffer-server")).args(["summary", "--dataset", "pipeline", "--run-dir"]).arg(&run_dir).output().unwrap();
    let audit = last_json("summary", &audit);
    assert!(audit["steps"].as_u64().unwrap() > 0 && audit["gaps"] == 0, "{audit}");
    remove_namespace_files(&ns);
    let _ = std::fs::remove_dir_all(&run_dir);
}
