//! The step-stream transport between real processes: backpressure instead of loss, and the
//! readiness handshake that makes a late reader's promise exact.
use std::process::Command;
use std::time::Duration;

use tests::{last_json, remove_namespace_files, unique_namespace, Proc};

fn peer() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stream-peer"))
}

#[test]
fn a_deliberately_slow_reader_receives_100k_records_with_none_lost_or_duplicated() {
    let ns = unique_namespace("slowreader");
    // The reader sleeps 1 ms every 64 frames: ~10x slower than the writer could go.
    let reader = Proc::spawn("reader", peer().args(["read", &ns, "steps", "writer", "slow", "99999", "1"]));
    let writer = Proc::spawn("writer", peer().args(["write", &ns, "steps", "100000", "1024", "1"]));
    let w = last_json("writer", &writer.finish(Duration::from_secs(120)));
    let r = last_json("reader", &reader.finish(Duration::from_secs(120)));
    remove_namespace_files(&ns);
    assert_eq!(w["published"], 100000);
    assert_eq!(r["first_promised"], 0, "{r}");
    assert_eq!(r["received"], 100000, "{r}");
    assert_eq!(r["first"], 0);
    assert_eq!(r["last"], 99999);
    assert_eq!(r["in_order"], true, "{r}");
    assert_eq!(r["payload_ok"], true, "{r}");
    assert_eq!(r["gaps"], 0);
    assert_eq!(r["invalid"], 0);
}

#[test]
fn a_reader_that_starts_late_misses_nothing_it_was_promised() {
    let ns = unique_namespace("latereader");
    let early = Proc::spawn("early", peer().args(["read", &ns, "steps", "writer", "early", "9999"]));
    // One frame every 200 µs, so the late reader joins mid-stream.
    let writer = Proc::spawn("writer", peer().args(["write", &ns, "steps", "10000", "256", "1", "200"]));
    std::thread::sleep(Duration::from_millis(600));
    let late = Proc::spawn("late", peer().args(["read", &ns, "steps", "writer", "late", "9999"]));
    let l = last_json("late", &late.finish(Duration::from_secs(60)));
    let e = last_json("early", &early.finish(Duration::from_secs(60)));
    last_json("writer", &writer.finish(Duration::from_secs(60)));
    remove_namespace_files(&ns);

    let promised = l["first_promised"].as_u64().unwrap();
    assert!(promised > 0 && promised < 9999, "the late reader should join mid-stream: {l}");
    assert_eq!(l["first"].as_u64().unwrap(), promised, "first frame delivered must be the promised one: {l}");
    assert_eq!(l["received"].as_u64().unwrap(), 10000 - promised, "{l}");
    assert_eq!(l["in_order"], true);
    assert_eq!(l["payload_ok"], true);
    assert_eq!(l["gaps"], 0);
    assert_eq!(e["received"], 10000, "{e}");
    assert_eq!(e["gaps"], 0);
}

#[test]
fn two_namespaces_with_the_same_service_names_do_not_cross_talk() {
    let a = unique_namespace("isoa");
    let b = unique_namespace("isob");
    let ra = Proc::spawn("reader a", peer().args(["read", &a, "steps", "writer", "r", "999"]));
    let rb = Proc::spawn("reader b", peer().args(["read", &b, "steps", "writer", "r", "499"]));
    let wa = Proc::spawn("writer a", peer().args(["write", &a, "steps", "1000", "64", "1"]));
    let wb = Proc::spawn("writer b", peer().args(["write", &b, "steps", "500", "2048", "1"]));
    let (ja, jb) = (last_json("a", &ra.finish(Duration::from_secs(60))), last_json("b", &rb.finish(Duration::from_secs(60))));
    wa.finish(Duration::from_secs(60));
    wb.finish(Duration::from_secs(60));
    remove_namespace_files(&a);
    remove_namespace_files(&b);
    assert_eq!((ja["received"].as_u64(), ja["last"].as_u64(), ja["payload_ok"].as_bool()), (Some(1000), Some(999), Some(true)), "{ja}");
    assert_eq!((jb["received"].as_u64(), jb["last"].as_u64(), jb["payload_ok"].as_bool()), (Some(500), Some(499), Some(true)), "{jb}");
}

#[test]
fn a_writer_killed_with_sigkill_leaves_nothing_that_blocks_its_restart() {
    let ns = unique_namespace("sigkill");
    // The first writer waits for a reader that never comes; kill -9 leaves its node, inbox and
    // services behind in shared memory.
    let doomed = Proc::spawn("doomed writer", peer().args(["write", &ns, "steps", "10", "64", "1"]));
    std::thread::sleep(Duration::from_millis(500));
    let _ = Command::new("kill").args(["-KILL", &doomed.pid().to_string()]).status();
    let _ = doomed.finish(Duration::from_secs(10));
    // A new writer with the same process name must start (stale resources cleaned) and serve.
    let reader = Proc::spawn("reader", peer().args(["read", &ns, "steps", "writer", "r", "999"]));
    let writer = Proc::spawn("writer", peer().args(["write", &ns, "steps", "1000", "64", "1"]));
    let w = writer.finish(Duration::from_secs(60));
    assert!(w.status.success(), "restarted writer failed: {}", String::from_utf8_lossy(&w.stderr));
    let r = last_json("reader", &reader.finish(Duration::from_secs(60)));
    remove_namespace_files(&ns);
    assert_eq!((r["received"].as_u64(), r["gaps"].as_u64(), r["payload_ok"].as_bool()), (Some(1000), Some(0), Some(true)), "{r}");
}
