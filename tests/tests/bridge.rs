//! Actors on another host, through the bridge (`bridge listen` beside the buffer-server, `bridge
//! connect` beside the actors), with the other host made real: a network namespace of its own
//! (a veth pair, 10.232.0.2 there, 10.232.0.1 here) and a mount namespace with its own `/dev/shm`
//! and iceoryx2 folder, so no shared memory crosses hosts and only the bridge's TCP link does.
//!
//! - An Active learner on `toy/corridor` whose only actor is on the other host learns as the local
//!   one does (the check of `learning.rs`), and its dataset audits clean.
//! - The link is cut mid-stream (the veth taken down) and restored: the bridge re-makes the link,
//!   the actor recovers as from a restarted server, and every step is stored once (0 gaps, 0
//!   duplicates); the buffer-server ends the leases of the silent host's leasable actor.
//!
//! Needs root (namespaces, mounts); without, each test prints why and returns. The refusals (wrong
//! key, another namespace, a wildcard address) need no second host: `bridge_refusals.rs`.
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use tests::{bin, last_json, Experiment, Proc};

const NETNS: &str = "tdmhostb";
const VETH: &str = "tdmbv0";
const HOME_ADDR: &str = "10.232.0.1";
const REMOTE_ADDR: &str = "10.232.0.2";

/// Both tests build the same second host: one at a time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn run(program: &str, args: &[&str]) -> Result<(), String> {
    let out = Command::new(program).args(args).stdin(Stdio::null()).output().map_err(|e| format!("cannot run {program}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("`{program} {}` failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
    }
}

/// The second host: its network namespace, and a keeper process whose mount namespace (private
/// `/dev/shm`, `/tmp/iceoryx2`) every process of the host joins.
struct RemoteHost {
    keeper: Child,
}

impl RemoteHost {
    fn remove() {
        let pids = Command::new("ip").args(["netns", "pids", NETNS]).stderr(Stdio::null()).output();
        for p in
            pids.map(|o| String::from_utf8_lossy(&o.stdout).split_whitespace().filter_map(|p| p.parse::<i32>().ok()).collect::<Vec<_>>()).unwrap_or_default()
        {
            unsafe { libc::kill(p, libc::SIGKILL) };
        }
        let _ = run("ip", &["netns", "del", NETNS]);
        let _ = run("ip", &["link", "del", VETH]);
    }

    /// The host, or why it cannot be made here.
    fn make() -> Result<Self, String> {
        if unsafe { libc::geteuid() } != 0 {
            return Err("not root: a network namespace and mounts need root".into());
        }
        Self::remove();
        run("ip", &["netns", "add", NETNS])?;
        run("ip", &["link", "add", VETH, "type", "veth", "peer", "name", "eth0", "netns", NETNS])?;
        run("ip", &["addr", "add", &format!("{HOME_ADDR}/24"), "dev", VETH])?;
        run("ip", &["link", "set", VETH, "up"])?;
        run("ip", &["-n", NETNS, "addr", "add", &format!("{REMOTE_ADDR}/24"), "dev", "eth0"])?;
        run("ip", &["-n", NETNS, "link", "set", "eth0", "up"])?;
        run("ip", &["-n", NETNS, "link", "set", "lo", "up"])?;
        std::fs::create_dir_all("/tmp/iceoryx2").map_err(|e| e.to_string())?;
        let script = format!(
            "mount -t tmpfs -o size=2g,mode=1777 tdmshm-b /dev/shm && mount -t tmpfs -o mode=0755 tdmipc-b /tmp/iceoryx2 && exec nsenter --net=/run/netns/{NETNS} sleep infinity"
        );
        let keeper = Command::new("unshare")
            .args(["--mount", "--propagation", "private", "--", "sh", "-c", &script])
            .stdin(Stdio::null())
            .spawn()
            .map_err(|e| format!("cannot run unshare: {e}"))?;
        let host = Self { keeper };
        // The keeper is ready once it sleeps in the namespace.
        let ns_of = |pid: u32| std::fs::read_link(format!("/proc/{pid}/ns/net")).ok();
        let ours = ns_of(std::process::id());
        tests::wait_for("the remote host's keeper", Duration::from_secs(10), || ns_of(host.keeper.id()).is_some_and(|n| Some(n) != ours));
        Ok(host)
    }

    /// Starts `program` on this host.
    fn spawn(&self, name: &str, program: &Path, args: &[String]) -> Proc {
        let target = self.keeper.id().to_string();
        Proc::spawn(name, Command::new("nsenter").args(["--target", &target, "--mount", "--net", "--"]).arg(program).args(args))
    }

    /// Takes the link down (`false`) or up again.
    fn link(&self, up: bool) {
        run("ip", &["link", "set", VETH, if up { "up" } else { "down" }]).unwrap();
    }
}

impl Drop for RemoteHost {
    fn drop(&mut self) {
        let _ = self.keeper.kill();
        let _ = self.keeper.wait();
        Self::remove();
    }
}

/// The second host, or `None` after printing why the test is skipped.
fn remote_host(test: &str) -> Option<RemoteHost> {
    match RemoteHost::make() {
        Ok(h) => Some(h),
        Err(why) => {
            println!("SKIPPED {test}: {why}");
            None
        }
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind(format!("{HOME_ADDR}:0")).unwrap().local_addr().unwrap().port()
}

/// The two halves of a bridge for `exp`, sharing a key; the remote one linked when this returns.
struct Bridge {
    home: Proc,
    remote: Proc,
    _key: PathBuf,
}

impl Bridge {
    fn start(exp: &Experiment, host: &RemoteHost, link_timeout_ms: u64) -> Self {
        let key = std::env::temp_dir().join(format!("tandem-test-key-{}", exp.ns));
        std::fs::write(&key, "a-test-key-of-thirty-two-chars!!\n").unwrap();
        let endpoint = format!("tcp/{HOME_ADDR}:{}", free_port());
        let timeout = link_timeout_ms.to_string();
        let key_arg = key.display().to_string();
        let link = |a: &[&str]| command(exp, a, &["--key-file", &key_arg, "--link-timeout-ms", &timeout]);
        let home = Proc::spawn("bridge listen", Command::new(bin("bridge")).args(link(&["listen", "--listen", &endpoint])));
        let remote = host.spawn("bridge connect", &bin("bridge"), &link(&["connect", "--connect", &endpoint, "--host", "hostb"]));
        // Linked once the remote half stands in for the buffer-server: its process is listed.
        let t0 = Instant::now();
        while !iceoryx_process_listed(host, &exp.ns) {
            assert!(t0.elapsed() < Duration::from_secs(30), "the bridge did not link within 30 s");
            std::thread::sleep(Duration::from_millis(100));
        }
        Self { home, remote, _key: key }
    }

    /// Ctrl-C to both halves; their JSON summaries (home, remote).
    fn stop(self) -> (serde_json::Value, serde_json::Value) {
        self.remote.interrupt();
        let remote = last_json("bridge connect", &self.remote.finish(Duration::from_secs(30)));
        self.home.interrupt();
        let home = last_json("bridge listen", &self.home.finish(Duration::from_secs(30)));
        let _ = std::fs::remove_file(&self._key);
        (home, remote)
    }
}

/// Whether the remote host has a live iceoryx2 node of `ns` named `buffer-server` (the stand-in).
fn iceoryx_process_listed(host: &RemoteHost, ns: &str) -> bool {
    let target = host.keeper.id().to_string();
    let script = format!("grep -ls buffer-server /tmp/iceoryx2/nodes/*/tandem_{ns}_node.details");
    let out = Command::new("nsenter").args(["--target", &target, "--mount", "--", "sh", "-c", &script]).output().unwrap();
    out.status.success()
}

fn audit_clean(exp: &Experiment, dataset: &str) -> serde_json::Value {
    let s = exp.stored(dataset);
    assert_eq!((s["gaps"].as_u64(), s["duplicates"].as_u64(), s["invalid"].as_u64()), (Some(0), Some(0), Some(0)), "{dataset}: {s}");
    s
}

#[test]
fn an_active_learner_whose_only_actor_is_on_another_host_learns_the_corridor() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(host) = remote_host("bridge learning") else { return };
    let exp = Experiment::new("bridgelearn");
    let server = exp.server();
    let bridge = Bridge::start(&exp, &host, 3000);
    let actor = host.spawn("actor serve", &bin("actor"), &command(&exp, &["serve", "--id", "a0", "--dataset", "active"], &["--set", "actor.slots=6"]));
    let learn = ["--set", "learner.eval_every_env_steps=500", "--set", "learner.eval_episodes=8", "--set", "learner.eval_slots=2"];
    let learner = Proc::spawn(
        "learner run",
        Command::new(bin("learner"))
            .args(["run", "--regime", "active", "--id", "active", "--max-env-steps", "2500"])
            .args(exp.args(tests::FAST_LEARNER))
            .args(learn),
    );
    let summary = last_json("learner run", &learner.finish(Duration::from_secs(900)));
    actor.interrupt();
    let served = last_json("actor serve", &actor.finish(Duration::from_secs(60)));
    let (home, remote) = bridge.stop();
    server.interrupt();
    server.finish(Duration::from_secs(30));

    // The local test's bar (learning.rs): the task policy's final evaluation.
    let final_eval = summary["final_eval"].as_f64().unwrap_or_else(|| panic!("no final evaluation: {summary}"));
    assert!(final_eval >= 0.75, "the trained policy scores {final_eval} with its actor on another host: {summary}");
    assert_eq!(served["published"], served["acknowledged"], "every train step the remote actor published is stored: {served}");
    let stored = audit_clean(&exp, "active");
    let env_steps = summary["env_steps"].as_u64().unwrap();
    assert!((env_steps..=env_steps + 6).contains(&stored["steps"].as_u64().unwrap()), "{env_steps} env steps, stored {stored}");
    assert!(served["eval_steps"].as_u64().unwrap() > 0, "the evaluations ran on the remote actor: {served}");
    assert!(home["steps_forwarded"].as_u64().unwrap() >= env_steps && remote["actions_forwarded"].as_u64().unwrap() >= env_steps, "{home} {remote}");
    assert_eq!((home["links"].as_u64(), home["links_lost"].as_u64()), (Some(1), Some(0)), "{home}");
}

#[test]
fn a_cut_link_loses_no_acknowledged_step_and_the_silent_hosts_leases_end() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(host) = remote_host("bridge link cut") else { return };
    // Leases of an actor silent for 1.5 s end.
    let exp = Experiment::new("bridgecut").with_sets(&["buffer.lease_timeout_ms=1500"]);
    let server = exp.server();
    let bridge = Bridge::start(&exp, &host, 1000);
    let actor = host.spawn("actor run", &bin("actor"), &command(&exp, &["run", "--id", "p0"], &["--set", "pipeline.steps_per_slot=150000"]));
    // A leasable actor there too, leased from here by a random-policy learner.
    let serving = host.spawn("actor serve", &bin("actor"), &command(&exp, &["serve", "--id", "s0", "--dataset", "served"], &["--set", "actor.slots=2"]));
    let leaser = Proc::spawn(
        "learner act",
        Command::new(bin("learner"))
            .args(["act", "--id", "leaser", "--slots", "2", "--episodes", "100000", "--mode", "train", "--dataset", "served", "--timeout-s", "3000"])
            .args(exp.args(&[])),
    );
    tests::wait_for("steps stored through the bridge", Duration::from_secs(60), || stored_steps(&exp.run_dir, "pipeline") >= 5000);
    host.link(false);
    std::thread::sleep(Duration::from_secs(4));
    host.link(true);
    let out = actor.finish(Duration::from_secs(300));
    assert!(out.status.success(), "the remote actor failed: {}", String::from_utf8_lossy(&out.stderr));
    let summary = last_json("actor run", &out);
    assert_eq!(summary["published"], serde_json::json!([150000, 150000]), "{summary}");
    assert_eq!(summary["acknowledged"], summary["published"], "{summary}");
    assert!(summary["reconnects"].as_u64().unwrap() >= 1, "the actor should have lost its (stand-in) server: {summary}");
    drop(leaser);
    serving.interrupt();
    let _ = serving.finish(Duration::from_secs(60));
    let (home, remote) = bridge.stop();
    server.interrupt();
    let server_out = server.finish(Duration::from_secs(30));
    let stored = audit_clean(&exp, "pipeline");
    assert_eq!(stored["steps"], 300000, "{stored}");
    audit_clean(&exp, "served");
    assert!(home["links"].as_u64().unwrap() >= 2 && home["links_lost"].as_u64().unwrap() >= 1, "{home}");
    assert!(remote["links"].as_u64().unwrap() >= 2 && remote["links_lost"].as_u64().unwrap() >= 1, "{remote}");
    let log = String::from_utf8_lossy(&server_out.stderr);
    assert!(
        log.lines().any(|l| l.contains("a leasable actor stopped polling; its leases end") && l.contains("s0")),
        "the buffer-server ended the silent host's leases:\n{log}"
    );
}

/// `subcommand`, the experiment's config arguments, then `extra`.
fn command(exp: &Experiment, subcommand: &[&str], extra: &[&str]) -> Vec<String> {
    subcommand.iter().map(|s| s.to_string()).chain(exp.args(extra)).collect()
}

/// Steps the buffer-server reports stored for `dataset` (its metrics), 0 before it serves.
fn stored_steps(run_dir: &Path, dataset: &str) -> u64 {
    let Ok(addr) = std::fs::read_to_string(run_dir.join("metrics-buffer-server.addr")) else { return 0 };
    let Ok(text) = std::panic::catch_unwind(|| tests::http_get(&addr, "/metrics")) else { return 0 };
    let series = format!("buffer_server_dataset_steps{{dataset=\"{dataset}\"}} ");
    text.lines().find_map(|l| l.strip_prefix(&series)).and_then(|v| v.trim().parse().ok()).unwrap_or(0)
}

/// Resident memory of process `pid`, in MiB.
fn rss_mib(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let kb: f64 = status.lines().find_map(|l| l.strip_prefix("VmRSS:")).and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok()).unwrap_or(0.0);
    kb / 1024.0
}

#[test]
fn a_stalled_buffer_server_holds_the_remote_actor_back_and_the_bridge_stays_small() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(host) = remote_host("bridge backpressure") else { return };
    let exp = Experiment::new("bridgeflood");
    let server = exp.server();
    let bridge = Bridge::start(&exp, &host, 3000);
    let actor = host.spawn("actor run", &bin("actor"), &command(&exp, &["run", "--id", "p0"], &["--set", "pipeline.steps_per_slot=400000"]));
    tests::wait_for("steps stored through the bridge", Duration::from_secs(60), || stored_steps(&exp.run_dir, "pipeline") >= 20000);
    let (home_pid, remote_pid) = (bridge.home.pid(), bridge.remote.pid());
    let before = (rss_mib(home_pid), rss_mib(remote_pid));
    // The server stops taking steps for 6 s (SIGSTOP): the actor, still publishing at full speed,
    // must be held back, not buffered in the bridge.
    unsafe { libc::kill(server.pid() as i32, libc::SIGSTOP) };
    let mut peak = before;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(6) {
        peak = (peak.0.max(rss_mib(home_pid)), peak.1.max(rss_mib(remote_pid)));
        std::thread::sleep(Duration::from_millis(100));
    }
    unsafe { libc::kill(server.pid() as i32, libc::SIGCONT) };
    println!("bridge RSS (MiB) before the stall: home {:.1}, remote {:.1}; peak during it: home {:.1}, remote {:.1}", before.0, before.1, peak.0, peak.1);
    let out = actor.finish(Duration::from_secs(300));
    assert!(out.status.success(), "the remote actor failed: {}", String::from_utf8_lossy(&out.stderr));
    let summary = last_json("actor run", &out);
    assert_eq!(summary["acknowledged"], summary["published"], "{summary}");
    let (home, remote) = bridge.stop();
    server.interrupt();
    server.finish(Duration::from_secs(30));
    assert_eq!(audit_clean(&exp, "pipeline")["steps"], 800000);
    // Both halves kept beating while their loops were held back: a slow server is not a lost link.
    assert_eq!((home["links_lost"].as_u64(), remote["links_lost"].as_u64()), (Some(0), Some(0)), "{home} {remote}");
    assert!(peak.0 - before.0 < 64.0 && peak.1 - before.1 < 64.0, "the bridge grew while the server stalled: {before:?} -> {peak:?} MiB");
}
