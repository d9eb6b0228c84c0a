//! `tandem study run --backend slurm` on a two-node Slurm cluster: Debian's munged and slurmctld in
//! this machine's namespaces, and two `slurmd` nodes, each a host of its own: its own network
//! namespace (a veth pair to a bridge, its own address on 10.231.0.0/24), hostname, `/dev/shm` and
//! iceoryx2 folder (`/tmp/iceoryx2`), so no shared memory can cross nodes; the run folder is shared,
//! as a cluster's file system is. A study of two experiments (each an online job and an offline job
//! `afterok` it) runs with its jobs on both nodes; every process of a job lives in its job's node.
//! One node crashes mid-study (every process of it killed, then marked down): its job is requeued,
//! never shown done; the node comes back, a second `study run` follows the requeued job (it submits
//! nothing again) to done, with the single-node test's checks and the dataset audit of a local run.
//!
//! Needs root (network namespaces, a bridge, mounts); without, it prints why and returns.
use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::net::TcpListener;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tests::{bin, Proc};

/// The nodes (each also its network namespace's name), their addresses, the bridge and the
/// controller's address on it. Fixed names: a crashed earlier run's leftovers are found and removed.
const NODES: [&str; 2] = ["tdmnode1", "tdmnode2"];
const ADDRS: [&str; 2] = ["10.231.0.11", "10.231.0.12"];
const BRIDGE: &str = "tdmbr0";
const CONTROLLER: &str = "10.231.0.1";
/// The iceoryx2 folder a node gets for itself (iceoryx2's default root, as tandem uses it).
const ICEORYX_ROOT: &str = "/tmp/iceoryx2";

fn veth(i: usize) -> String {
    format!("tdmveth{}", i + 1)
}

/// Runs a command quietly: Ok, or Err with what it printed.
fn run(program: &str, args: &[&str]) -> Result<(), String> {
    let out = Command::new(program).args(args).stdin(Stdio::null()).output().map_err(|e| format!("cannot run {program}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("`{program} {}` failed ({}): {}", args.join(" "), out.status, String::from_utf8_lossy(&out.stderr).trim()))
    }
}

/// The pids in network namespace `ns`.
fn netns_pids(ns: &str) -> Vec<i32> {
    let out = Command::new("ip").args(["netns", "pids", ns]).stderr(Stdio::null()).output();
    out.map(|o| String::from_utf8_lossy(&o.stdout).split_whitespace().filter_map(|p| p.parse().ok()).collect()).unwrap_or_default()
}

/// Kills every process of a node (a crash: no signal handler runs) and waits until none is left.
fn kill_node_processes(ns: &str) {
    let t0 = Instant::now();
    loop {
        let pids = netns_pids(ns);
        if pids.is_empty() || t0.elapsed() > Duration::from_secs(20) {
            return;
        }
        for p in pids {
            unsafe { libc::kill(p, libc::SIGKILL) };
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The two nodes' network: a bridge in this namespace with the controller's address, a namespace
/// per node joined to it by a veth pair. Removed when dropped, and at the start of the next run if
/// a crash left it.
struct Net;

impl Net {
    fn remove() {
        for (i, ns) in NODES.iter().enumerate() {
            kill_node_processes(ns);
            let _ = run("ip", &["netns", "del", ns]);
            let _ = run("ip", &["link", "del", &veth(i)]);
        }
        let _ = run("ip", &["link", "del", BRIDGE]);
    }

    /// The network, or why it cannot be made here.
    fn make() -> Result<Net, String> {
        if unsafe { libc::geteuid() } != 0 {
            return Err("not root: network namespaces, a bridge and mounts need root".into());
        }
        Net::remove();
        let net = Net;
        let cidr = format!("{CONTROLLER}/24");
        run("ip", &["link", "add", BRIDGE, "type", "bridge"])?;
        run("ip", &["addr", "add", &cidr, "dev", BRIDGE])?;
        run("ip", &["link", "set", BRIDGE, "up"])?;
        for (i, ns) in NODES.iter().enumerate() {
            let (v, addr) = (veth(i), format!("{}/24", ADDRS[i]));
            run("ip", &["netns", "add", ns])?;
            run("ip", &["link", "add", &v, "type", "veth", "peer", "name", "eth0", "netns", ns])?;
            run("ip", &["link", "set", &v, "master", BRIDGE])?;
            run("ip", &["link", "set", &v, "up"])?;
            run("ip", &["-n", ns, "addr", "add", &addr, "dev", "eth0"])?;
            run("ip", &["-n", ns, "link", "set", "eth0", "up"])?;
            // Every process serves its metrics on 127.0.0.1: the node's own loopback.
            run("ip", &["-n", ns, "link", "set", "lo", "up"])?;
        }
        // A node is a mount and UTS namespace of its own (for /dev/shm and its hostname).
        run("unshare", &["--mount", "--uts", "--propagation", "private", "true"])?;
        Ok(net)
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        Net::remove();
    }
}

fn free_ports() -> (u16, u16) {
    let (a, b) = (TcpListener::bind("0.0.0.0:0").unwrap(), TcpListener::bind("0.0.0.0:0").unwrap());
    (a.local_addr().unwrap().port(), b.local_addr().unwrap().port())
}

fn log_file(path: &Path) -> (Stdio, Stdio) {
    let f = std::fs::File::create(path).unwrap();
    (f.try_clone().unwrap().into(), f.into())
}

/// munged and slurmctld here, a slurmd in each node.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
    daemons: Vec<Child>,
    nodes: BTreeMap<&'static str, Child>,
    _net: Net,
}

impl Cluster {
    fn new(net: Net) -> Self {
        let dir = std::env::temp_dir().join(tests::unique_namespace("slurmnodes"));
        let _ = std::fs::remove_dir_all(&dir);
        for sub in ["state", "log", "munge"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
        }
        for n in NODES {
            std::fs::create_dir_all(dir.join(format!("spool-{n}"))).unwrap();
        }
        std::fs::create_dir_all(ICEORYX_ROOT).unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir.join("munge"), std::fs::Permissions::from_mode(0o755)).unwrap();
        let key = dir.join("munge/munge.key");
        let mut bytes = vec![0u8; 1024];
        use std::io::Read;
        std::fs::File::open("/dev/urandom").unwrap().read_exact(&mut bytes).unwrap();
        std::fs::write(&key, bytes).unwrap();
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
        let d = dir.display();
        let conf = dir.join("slurm.conf");
        let ports = free_ports();
        // One CPU a node, so the two online jobs start on different nodes; no task binding (both
        // nodes share this machine's cores, and tandem's core claims in /tmp keep them apart).
        let nodes: String = NODES.iter().zip(ADDRS).map(|(n, a)| format!("NodeName={n} NodeAddr={a} CPUs=1 RealMemory=1000 State=UNKNOWN\n")).collect();
        let text = format!(
            "ClusterName=tandemnodes\nSlurmctldHost=localhost({CONTROLLER})\nSlurmctldPort={ctld}\nSlurmdPort={slurmd}\n\
             SlurmUser=root\nSlurmdUser=root\nAuthType=auth/munge\nCredType=cred/munge\nAuthInfo=socket={d}/munge/munge.sock\n\
             StateSaveLocation={d}/state\nSlurmdSpoolDir={d}/spool-%n\nSlurmctldPidFile={d}/state/slurmctld.pid\nSlurmdPidFile={d}/spool-%n/slurmd.pid\n\
             SlurmctldLogFile={d}/log/slurmctld.log\nSlurmdLogFile={d}/log/slurmd-%n.log\n\
             ProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\nSwitchType=switch/none\nMpiDefault=none\n\
             SchedulerType=sched/backfill\nSelectType=select/cons_tres\nSelectTypeParameters=CR_CPU\n\
             JobAcctGatherType=jobacct_gather/none\nAccountingStorageType=accounting_storage/none\nJobCompType=jobcomp/none\n\
             ReturnToService=2\nMinJobAge=3600\nSchedulerParameters=sched_interval=2\n{nodes}\
             PartitionName=test Nodes={all} Default=YES MaxTime=INFINITE State=UP\n",
            ctld = ports.0,
            slurmd = ports.1,
            all = NODES.join(","),
        );
        std::fs::write(&conf, text).unwrap();
        let mut cluster = Cluster { dir: dir.clone(), conf: conf.clone(), daemons: Vec::new(), nodes: BTreeMap::new(), _net: net };
        let munged = |flag: &str, path: String| format!("--{flag}={path}");
        let (out, err) = log_file(&dir.join("log/munged.out"));
        let munged = Command::new("munged")
            .args(["--foreground".to_owned(), "--force".to_owned(), munged("key-file", key.display().to_string())])
            .args([
                munged("socket", format!("{d}/munge/munge.sock")),
                munged("log-file", format!("{d}/log/munged.log")),
                munged("pid-file", format!("{d}/munge/munged.pid")),
                munged("seed-file", format!("{d}/state/munge.seed")),
            ])
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start munged ({e}): deploy/test installs Debian's slurmctld, slurmd, slurm-client and munge"));
        cluster.daemons.push(munged);
        tests::wait_for("munged's socket", Duration::from_secs(20), || dir.join("munge/munge.sock").exists());
        let (out, err) = log_file(&dir.join("log/slurmctld.out"));
        let ctld = Command::new("slurmctld").args(["-D", "-f"]).arg(&conf).env("SLURM_CONF", &conf).stdout(out).stderr(err).spawn().expect("slurmctld");
        cluster.daemons.push(ctld);
        for n in NODES {
            cluster.start_node(n);
        }
        tests::wait_for("both Slurm nodes to be idle", Duration::from_secs(60), || NODES.iter().all(|n| cluster.node_state(n) == "idle"));
        cluster
    }

    /// Starts node `n`'s slurmd as a fresh host: its network namespace, a hostname of its own, and an
    /// empty /dev/shm and iceoryx2 folder (a mount namespace that dies with its last process).
    fn start_node(&mut self, n: &'static str) {
        let script = format!(
            "hostname {n} && mount -t tmpfs -o size=2g,mode=1777 tdmshm-{n} /dev/shm && mount -t tmpfs -o mode=0755 tdmipc-{n} {ICEORYX_ROOT} \
             && exec nsenter --net=/run/netns/{n} slurmd -D -N {n} -f {conf}",
            conf = self.conf.display()
        );
        let (out, err) = log_file(&self.dir.join(format!("log/slurmd-{n}.out")));
        let child = Command::new("unshare")
            .args(["--mount", "--uts", "--propagation", "private", "--", "sh", "-c", &script])
            .env("SLURM_CONF", &self.conf)
            .stdout(out)
            .stderr(err)
            .spawn()
            .expect("unshare");
        self.nodes.insert(n, child);
    }

    /// A node crashes: every process on it killed at once (slurmd, the job's step, its supervisor
    /// and processes), with its /dev/shm; then the controller is told.
    fn crash_node(&mut self, n: &'static str) {
        kill_node_processes(n);
        if let Some(mut c) = self.nodes.remove(n) {
            let _ = c.kill();
            let _ = c.wait();
        }
        let node = format!("nodename={n}");
        let out = self.client("scontrol", &["update", &node, "state=down", "reason=test-crash"]);
        assert!(self.node_state(n).starts_with("down"), "{n} marked down: {out}\n{}", self.logs());
    }

    fn resume_node(&mut self, n: &'static str) {
        self.start_node(n);
        tests::wait_for(&format!("{n}'s slurmd to register"), Duration::from_secs(60), || {
            let _ = self.client("scontrol", &["update", &format!("nodename={n}"), "state=resume"]);
            matches!(self.node_state(n).as_str(), "idle" | "allocated" | "mixed")
        });
    }

    /// `sinfo`'s state of node `n` (`idle`, `allocated`, `down*`, …).
    fn node_state(&self, n: &str) -> String {
        self.client("sinfo", &["--noheader", "--nodes", n, "--format=%T"]).trim().to_owned()
    }

    fn client(&self, program: &str, args: &[&str]) -> String {
        let out = Command::new(program).args(args).env("SLURM_CONF", &self.conf).stderr(Stdio::null()).output().unwrap();
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    fn job(&self, id: &str) -> BTreeMap<String, String> {
        let line = self.client("scontrol", &["--oneliner", "show", "job", id]);
        line.split_whitespace().filter_map(|f| f.split_once('=')).map(|(k, v)| (k.to_owned(), v.to_owned())).collect()
    }

    /// `squeue`'s jobs: id → (name, state, node list).
    fn queue(&self) -> BTreeMap<String, (String, String, String)> {
        let text = self.client("squeue", &["--noheader", "--states=all", "--format=%i|%j|%T|%N"]);
        text.lines()
            .filter_map(|l| {
                let f: Vec<&str> = l.trim().splitn(4, '|').collect();
                (f.len() == 4).then(|| (f[0].to_owned(), (f[1].to_owned(), f[2].to_owned(), f[3].to_owned())))
            })
            .collect()
    }

    fn tandem(&self, args: &[&str], file: &Path) -> Proc {
        Proc::spawn("tandem study", Command::new(bin("tandem")).arg("study").args(args).arg(file).env("SLURM_CONF", &self.conf))
    }

    fn logs(&self) -> String {
        let mut files: Vec<PathBuf> = std::fs::read_dir(self.dir.join("log")).unwrap().flatten().map(|e| e.path()).collect();
        files.sort();
        files.iter().map(|f| format!("--- {}\n{}", f.display(), std::fs::read_to_string(f).unwrap_or_default())).collect()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("scancel").arg("--user=root").env("SLURM_CONF", &self.conf).stderr(Stdio::null()).status();
        std::thread::sleep(Duration::from_secs(1));
        for (n, mut c) in std::mem::take(&mut self.nodes) {
            tests::terminate(&mut c, Duration::from_secs(10));
            // What of the node outlived its slurmd (a job's processes).
            kill_node_processes(n);
        }
        for d in self.daemons.iter_mut().rev() {
            tests::terminate(d, Duration::from_secs(10));
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A process of a Slurm job, as seen in /proc while it ran.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
struct Seen {
    job: String,
    node: String,
    comm: String,
    /// Its network and mount namespaces are those of the slurmd of `node`.
    on_its_node: bool,
}

/// What the watcher saw: the jobs' processes, and which node's /dev/shm held which tandem
/// namespace's files (with this machine's own /dev/shm as node "-").
#[derive(Debug, Default)]
struct Watched {
    procs: BTreeSet<Seen>,
    shm: BTreeSet<(String, String)>,
}

fn ns_link(pid: &str, kind: &str) -> Option<String> {
    std::fs::read_link(format!("/proc/{pid}/ns/{kind}")).ok().map(|p| p.display().to_string())
}

fn tandem_namespaces(shm: &Path) -> BTreeSet<String> {
    let names = std::fs::read_dir(shm).into_iter().flatten().flatten().map(|e| e.file_name().to_string_lossy().into_owned());
    // tandem_<namespace>_<service>: a study's namespaces (`st-<hash>`) have no '_'.
    names.filter_map(|n| n.strip_prefix("tandem_").and_then(|r| r.split_once('_')).map(|(ns, _)| ns.to_owned())).collect()
}

/// Looks at /proc twice a second until `stop`: every process with a `SLURM_JOB_ID` (wherever it
/// runs), and each node's /dev/shm through its slurmd's root.
fn watch(stop: Arc<AtomicBool>, seen: Arc<Mutex<Watched>>) {
    while !stop.load(Ordering::Relaxed) {
        let pids: Vec<String> = std::fs::read_dir("/proc")
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|p| p.bytes().all(|b| b.is_ascii_digit()))
            .collect();
        // Each node's slurmd: its namespaces.
        let mut slurmds: BTreeMap<String, (String, Option<String>, Option<String>)> = BTreeMap::new();
        let mut jobs = Vec::new();
        for pid in &pids {
            let Some(net) = ns_link(pid, "net") else { continue };
            let net = Some(net);
            let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default().trim().to_owned();
            let environ = std::fs::read(format!("/proc/{pid}/environ")).unwrap_or_default();
            let env: BTreeMap<String, String> =
                environ.split(|&b| b == 0).filter_map(|kv| std::str::from_utf8(kv).ok()?.split_once('=').map(|(k, v)| (k.to_owned(), v.to_owned()))).collect();
            if comm == "slurmd" {
                let node = NODES.iter().find(|n| std::fs::metadata(format!("/run/netns/{n}")).is_ok_and(|m| net == Some(format!("net:[{}]", m.ino()))));
                if let Some(n) = node {
                    slurmds.insert(n.to_string(), (pid.clone(), net.clone(), ns_link(pid, "mnt")));
                }
            } else if let (Some(job), Some(node)) = (env.get("SLURM_JOB_ID"), env.get("SLURMD_NODENAME")) {
                if ["tandem", "buffer-server", "actor", "learner"].contains(&comm.as_str()) {
                    jobs.push((pid.clone(), job.clone(), node.clone(), comm, net, ns_link(pid, "mnt")));
                }
            }
        }
        let mut w = seen.lock().unwrap();
        for (_pid, job, node, comm, net, mnt) in jobs {
            let Some((_, node_net, node_mnt)) = slurmds.get(&node) else { continue };
            w.procs.insert(Seen { job, node, comm, on_its_node: net == *node_net && mnt == *node_mnt });
        }
        for (node, (pid, _, _)) in &slurmds {
            for ns in tandem_namespaces(&PathBuf::from(format!("/proc/{pid}/root/dev/shm"))) {
                w.shm.insert((node.clone(), ns));
            }
        }
        for ns in tandem_namespaces(Path::new("/dev/shm")) {
            w.shm.insert(("-".into(), ns));
        }
        drop(w);
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// The env steps of the Active's last training line in `exp` (0 before the first).
fn trained_env_steps(exp: &Path) -> u64 {
    let text = std::fs::read_to_string(exp.join("active/metrics.jsonl")).unwrap_or_default();
    let lines = text.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok());
    lines.filter(|v| v["kind"] == "train").filter_map(|v| v["env_steps"].as_u64()).max().unwrap_or(0)
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

/// Notes the node of every running job in `queue` under its id.
fn note_running(ran_on: &mut BTreeMap<String, BTreeSet<String>>, queue: &BTreeMap<String, (String, String, String)>) {
    for (id, (_, state, nodes)) in queue {
        if state == "RUNNING" && !nodes.is_empty() {
            ran_on.entry(id.clone()).or_default().insert(nodes.clone());
        }
    }
}

/// Waits until the online job on node 2 has trained a third of its budget (both online jobs run,
/// one on each node): that job's id and its experiment's seed.
fn wait_until_mid_study(cluster: &Cluster, exp: &dyn Fn(u32) -> PathBuf, ran_on: &mut BTreeMap<String, BTreeSet<String>>) -> (String, u32) {
    let t0 = Instant::now();
    let victim = loop {
        let q = cluster.queue();
        note_running(ran_on, &q);
        let on_two = q.iter().find(|(_, (name, state, nodes))| name.ends_with("-online") && state == "RUNNING" && nodes == NODES[1]);
        if let Some((id, (name, _, _))) = on_two {
            let seed: u32 = name.rsplit("seed").next().and_then(|s| s.strip_suffix("-online")).unwrap().parse().unwrap();
            // Mid-study: its Active trained on a third of its budget, stored by its server.
            if trained_env_steps(&exp(seed)) >= 200 {
                break (id.clone(), seed);
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(600), "an online job trains on {}: {q:?}\n{}", NODES[1], cluster.logs());
        std::thread::sleep(Duration::from_millis(500));
    };
    let q = cluster.queue();
    assert!(
        q.values().any(|(name, state, nodes)| name.ends_with("-online") && state == "RUNNING" && nodes == NODES[0]),
        "the other online job runs on {}: {q:?}",
        NODES[0]
    );
    victim
}

/// One experiment's end as on one node: both jobs completed in order, both learners finished
/// and agreeing, the dataset audited, and every process and shared-memory file of its jobs on
/// their node. `crashed`: its Active was killed with its node and resumed. Its iceoryx2 namespace.
#[allow(clippy::too_many_arguments)]
fn check_experiment(
    cluster: &Cluster,
    jobs: &[serde_json::Value],
    watched: &Watched,
    ran_on: &BTreeMap<String, BTreeSet<String>>,
    e: &Path,
    seed: u32,
    crashed: bool,
    log2: &str,
) -> String {
    let label = format!("toy/corridor/seed{seed}");
    let of =
        |phase: &str| jobs.iter().find(|j| j["experiment"] == label.as_str() && j["phase"] == phase).unwrap_or_else(|| panic!("{label} {phase}: {jobs:?}"));
    let (online, offline) = (of("online"), of("offline"));
    assert_eq!(offline["after"], online["id"], "{label}: the offline job runs afterok the online one");
    let (on_id, off_id) = (online["id"].as_str().unwrap(), offline["id"].as_str().unwrap());
    let (on, off) = (cluster.job(on_id), cluster.job(off_id));
    assert_eq!((on["JobState"].as_str(), off["JobState"].as_str()), ("COMPLETED", "COMPLETED"), "{on:?} {off:?}");
    assert!(off["StartTime"] >= on["EndTime"], "{label}: offline started {} before the online job ended {}", off["StartTime"], on["EndTime"]);
    for learner in ["active", "passive"] {
        assert!(e.join(learner).join("finished").exists(), "{label}: {learner} finished: {log2}");
    }
    let summary = |l: &str| read_json(&e.join(l).join("summary.json"));
    assert_eq!(summary("passive")["updates"], summary("active")["updates"], "{label}: the Passive matched its Active's updates");
    // The dataset as a local run's audit reads it: every step the Active took, stored once.
    let audit = Command::new(bin("buffer-server")).args(["summary", "--dataset", "active", "--run-dir"]).arg(e).output().unwrap();
    assert!(audit.status.success(), "{label}: {}", String::from_utf8_lossy(&audit.stderr));
    let audit: serde_json::Value = serde_json::from_slice(&audit.stdout).unwrap();
    assert_eq!(
        (audit["gaps"].as_u64(), audit["duplicates"].as_u64(), audit["sources"].clone()),
        (Some(0), Some(0), serde_json::json!(["a0"])),
        "{label}: {audit}"
    );
    let (stored, counted) = (audit["steps"].as_u64().unwrap(), summary("active")["env_steps"].as_u64().unwrap());
    if crashed {
        // Resumed from its last checkpoint (or from 0 without one), the Active counts its env
        // steps from there, as after a local kill -9; the steps its actor took after it stay
        // stored. Nothing it counted is missing.
        assert!(stored >= counted, "{label}: every step the crashed-and-resumed Active counted is stored: {audit}\n{log2}");
    } else {
        assert_eq!(stored, counted, "{label}: {audit}");
    }

    // Every process of its jobs lived on its job's node, and its shared memory with it.
    let ns = read_json(&e.join("supervisor.json"))["namespace"].as_str().unwrap().to_owned();
    let mut nodes_of_jobs = BTreeSet::new();
    for (id, want) in [(on_id, &["tandem", "buffer-server", "actor", "learner"][..]), (off_id, &["tandem", "buffer-server", "learner"][..])] {
        let procs: Vec<&Seen> = watched.procs.iter().filter(|s| s.job == id).collect();
        let comms: BTreeSet<&str> = procs.iter().map(|s| s.comm.as_str()).collect();
        assert!(want.iter().all(|c| comms.contains(c)), "{label}: job {id}'s processes {want:?} seen on its node: {procs:?}");
        assert!(procs.iter().all(|s| s.on_its_node), "{label}: job {id}'s processes in its node's network and mount namespaces: {procs:?}");
        let squeue_nodes = ran_on.get(id).cloned().unwrap_or_default();
        assert!(procs.iter().all(|s| squeue_nodes.contains(&s.node)), "{label}: job {id} ran on {squeue_nodes:?}: {procs:?}");
        nodes_of_jobs.extend(squeue_nodes);
    }
    let shm_nodes: BTreeSet<&String> = watched.shm.iter().filter(|(_, n)| *n == ns).map(|(node, _)| node).collect();
    assert!(
        !shm_nodes.is_empty() && shm_nodes.iter().all(|n| nodes_of_jobs.contains(*n)),
        "{label}: {ns}'s shared memory only on its jobs' nodes {nodes_of_jobs:?}: {shm_nodes:?}"
    );
    ns
}

/// The end: every row of `study status` done; run again, nothing is submitted and both
/// experiments are skipped.
fn all_done_and_a_rerun_skips_everything(cluster: &Cluster, file: &Path) {
    let rows = status_rows(cluster, file);
    assert_eq!(rows.len(), 4, "{rows:?}");
    for r in &rows {
        assert_eq!(r["state"], "done", "{r}");
        assert!(r["slurm_job"].as_str().is_some_and(|s| s.ends_with(" COMPLETED")), "{r}");
    }
    let again = cluster.tandem(&["run", "--backend", "slurm"], file).finish(Duration::from_secs(120));
    let log3 = String::from_utf8_lossy(&again.stderr);
    assert_eq!(again.status.code(), Some(0), "{log3}");
    assert_eq!(log3.matches("finished before; skipped").count(), 2, "{log3}");
    assert!(!log3.contains("submitted"), "{log3}");
}

/// `tandem study status --json`'s rows.
fn status_rows(cluster: &Cluster, file: &Path) -> Vec<serde_json::Value> {
    let out = cluster.tandem(&["status", "--json"], file).finish(Duration::from_secs(60));
    String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn a_study_runs_on_two_slurm_nodes_and_survives_one_crashing_mid_study() {
    let net = match Net::make() {
        Ok(net) => net,
        Err(reason) => {
            // Straight to stderr, past the test harness's capture: a skip is never silent.
            let _ = writeln!(std::io::stderr(), "SKIPPED slurm_nodes: cannot build the two nodes' namespaces here: {reason}");
            return;
        }
    };
    let mut cluster = Cluster::new(net);
    let dir = cluster.dir.join("study");
    let file = tests::slurm_study(&dir, "nodes");
    let exp = |seed: u32| dir.join(format!("run/toy-corridor/seed{seed}"));

    let stop = Arc::new(AtomicBool::new(false));
    let watched = Arc::new(Mutex::new(Watched::default()));
    let watcher = {
        let (stop, watched) = (stop.clone(), watched.clone());
        std::thread::spawn(move || watch(stop, watched))
    };
    // Every node a job was seen on by squeue.
    let mut ran_on: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();

    // 1. The study starts: both online jobs at once, one on each node.
    let first = cluster.tandem(&["run", "--backend", "slurm"], &file);
    let (victim, victim_seed) = wait_until_mid_study(&cluster, &exp, &mut ran_on);

    // 2. Node 2 crashes mid-study: its job is requeued, not lost and not done.
    cluster.crash_node(NODES[1]);
    tests::wait_for("the crashed node's job to be requeued", Duration::from_secs(60), || {
        let j = cluster.job(&victim);
        j.get("JobState").is_some_and(|s| s == "PENDING") && j.get("Restarts").is_some_and(|r| r != "0")
    });
    let victim_label = format!("toy/corridor/seed{victim_seed}");
    for r in status_rows(&cluster, &file).iter().filter(|r| r["experiment"] == victim_label.as_str()) {
        assert_ne!(r["state"], "done", "the crashed node's experiment is not shown done: {r}");
    }
    assert!(!exp(victim_seed).join("active/finished").exists(), "the crashed Active did not finish");
    // The follower saw it requeued; then it stops following (Ctrl-C), the jobs go on.
    std::thread::sleep(Duration::from_secs(5));
    first.interrupt();
    let out = first.finish(Duration::from_secs(60));
    let log1 = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(130), "{log1}");
    let victim_lines: Vec<&str> = log1.lines().filter(|l| l.contains(&format!("job={victim} ")) && l.contains("state=")).collect();
    let ran = victim_lines.iter().position(|l| l.contains("state=RUNNING"));
    assert!(
        ran.is_some_and(|i| victim_lines[i + 1..].iter().any(|l| l.contains("state=PENDING"))) && !victim_lines.iter().any(|l| l.contains("state=COMPLETED")),
        "the follower saw job {victim} run, then requeued: {victim_lines:?}\n{log1}"
    );

    // 3. The node comes back; a second run follows the requeued job (nothing submitted again) to done.
    cluster.resume_node(NODES[1]);
    let book_before: Vec<serde_json::Value> = serde_json::from_value(read_json(&dir.join("run/slurm.json"))).unwrap();
    let out = std::thread::scope(|s| {
        let second = s.spawn(|| cluster.tandem(&["run", "--backend", "slurm"], &file).finish(Duration::from_secs(1500)));
        while !second.is_finished() {
            note_running(&mut ran_on, &cluster.queue());
            std::thread::sleep(Duration::from_millis(500));
        }
        second.join().unwrap()
    });
    stop.store(true, Ordering::Relaxed);
    watcher.join().unwrap();
    let log2 = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(0), "{log2}\n{}", cluster.logs());
    assert!(log2.contains("submitted before and not ended: followed"), "{log2}");
    let jobs: Vec<serde_json::Value> = serde_json::from_value(read_json(&dir.join("run/slurm.json"))).unwrap();
    assert_eq!(jobs, book_before, "the second run submitted nothing");
    assert_eq!(jobs.len(), 4, "an online and an offline job per experiment: {jobs:?}");
    assert_ne!(cluster.job(&victim).get("Restarts").map(String::as_str), Some("0"), "the crashed job ran again");
    // Its log keeps both attempts: the crashed one's, then the one that completed.
    let victim_log = std::fs::read_to_string(exp(victim_seed).join(format!("logs/slurm-online-{victim}.out"))).unwrap();
    let attempts: Vec<&str> = victim_log.lines().filter(|l| l.starts_with("tandem study job: ")).collect();
    assert!(
        attempts.len() == 2 && attempts[0].ends_with(&format!("on {}, attempt 1", NODES[1])) && attempts[1].ends_with(", attempt 2"),
        "{attempts:?}\n{victim_log}"
    );

    // 4. The same end as on one node.
    let watched = watched.lock().unwrap();
    let mut namespaces = BTreeSet::new();
    for seed in [0, 1] {
        namespaces.insert(check_experiment(&cluster, &jobs, &watched, &ran_on, &exp(seed), seed, seed == victim_seed, &log2));
    }
    assert_eq!(namespaces.len(), 2, "an iceoryx2 namespace per experiment: {namespaces:?}");
    assert!(ran_on[&victim].contains(NODES[1]), "the crashed job ran on {} first: {ran_on:?}", NODES[1]);
    let all_nodes: BTreeSet<&String> = ran_on.values().flatten().collect();
    assert_eq!(all_nodes.len(), 2, "jobs ran on both nodes: {ran_on:?}");
    for node in NODES {
        let pid = cluster.nodes[node].id();
        let left = tandem_namespaces(&PathBuf::from(format!("/proc/{pid}/root/dev/shm")));
        assert!(left.is_disjoint(&namespaces), "no shared-memory file of the study left on {node}: {left:?}");
    }

    drop(watched);
    all_done_and_a_rerun_skips_everything(&cluster, &file);
    drop(cluster);
}
