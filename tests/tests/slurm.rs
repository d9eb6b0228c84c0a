//! `tandem study run --backend slurm` against a real single-node Slurm cluster: Debian's munged,
//! slurmctld and slurmd, started by the test as local daemons in a folder of its own (their own
//! ports, munge socket and state), stopped at its end. A two-experiment study with a dependency
//! (each Passive `afterok` its Active) runs to completion; a second run skips it; without Slurm, or
//! with its controller down, the study is refused before anything is submitted.
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use tests::{bin, Proc};

/// munged, slurmctld and slurmd on 127.0.0.1, configured by `slurm.conf` in `dir`.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
    daemons: Vec<Child>,
}

/// Two free ports (both bound at once, so they differ).
fn free_ports() -> (u16, u16) {
    let (a, b) = (TcpListener::bind("127.0.0.1:0").unwrap(), TcpListener::bind("127.0.0.1:0").unwrap());
    (a.local_addr().unwrap().port(), b.local_addr().unwrap().port())
}

fn user() -> String {
    let out = Command::new("id").arg("-un").output().expect("id");
    String::from_utf8_lossy(&out.stdout).trim().to_owned()
}

fn daemon(program: &str, args: &[&str], log: &Path, conf: &Path) -> Child {
    let log = std::fs::File::create(log).unwrap();
    Command::new(program)
        .args(args)
        .env("SLURM_CONF", conf)
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {program} ({e}): deploy/test installs Debian's slurmctld, slurmd, slurm-client and munge"))
}

impl Cluster {
    /// Writes the cluster's files; with `start`, runs its daemons and waits for the node to be idle.
    fn new(start: bool) -> Self {
        let dir = std::env::temp_dir().join(tests::unique_namespace("slurm"));
        let _ = std::fs::remove_dir_all(&dir);
        for sub in ["state", "spool", "log", "munge"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
        }
        // munged refuses a socket folder others may write to, and a key others may read.
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir.join("munge"), std::fs::Permissions::from_mode(0o755)).unwrap();
        let key = dir.join("munge/munge.key");
        let mut bytes = vec![0u8; 1024];
        use std::io::Read;
        std::fs::File::open("/dev/urandom").unwrap().read_exact(&mut bytes).unwrap();
        std::fs::write(&key, bytes).unwrap();
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let (user, d) = (user(), dir.display());
        let conf = dir.join("slurm.conf");
        let ports = free_ports();
        let text = format!(
            "ClusterName=tandemtest\nSlurmctldHost=localhost(127.0.0.1)\nSlurmctldPort={ctld}\nSlurmdPort={slurmd}\n\
             SlurmUser={user}\nSlurmdUser={user}\nAuthType=auth/munge\nCredType=cred/munge\nAuthInfo=socket={d}/munge/munge.sock\n\
             StateSaveLocation={d}/state\nSlurmdSpoolDir={d}/spool\nSlurmctldPidFile={d}/state/slurmctld.pid\nSlurmdPidFile={d}/spool/slurmd.pid\n\
             SlurmctldLogFile={d}/log/slurmctld.log\nSlurmdLogFile={d}/log/slurmd.log\n\
             ProctrackType=proctrack/linuxproc\nTaskPlugin=task/affinity\nSwitchType=switch/none\nMpiDefault=none\n\
             SchedulerType=sched/backfill\nSelectType=select/cons_tres\nSelectTypeParameters=CR_CPU\n\
             JobAcctGatherType=jobacct_gather/none\nAccountingStorageType=accounting_storage/none\nJobCompType=jobcomp/none\n\
             ReturnToService=2\nMinJobAge=3600\nSchedulerParameters=sched_interval=2\n\
             NodeName=localhost NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=1000 State=UNKNOWN\n\
             PartitionName=test Nodes=localhost Default=YES MaxTime=INFINITE State=UP\n",
            ctld = ports.0,
            slurmd = ports.1,
        );
        std::fs::write(&conf, text).unwrap();
        let mut cluster = Cluster { dir: dir.clone(), conf: conf.clone(), daemons: Vec::new() };
        if !start {
            return cluster;
        }
        let munged_args = [
            "--foreground".to_owned(),
            "--force".to_owned(),
            format!("--key-file={}", key.display()),
            format!("--socket={d}/munge/munge.sock"),
            format!("--log-file={d}/log/munged.log"),
            format!("--pid-file={d}/munge/munged.pid"),
            format!("--seed-file={d}/state/munge.seed"),
        ];
        let munged_args: Vec<&str> = munged_args.iter().map(String::as_str).collect();
        cluster.daemons.push(daemon("munged", &munged_args, &dir.join("log/munged.out"), &conf));
        tests::wait_for("munged's socket", Duration::from_secs(20), || dir.join("munge/munge.sock").exists());
        let c = conf.display().to_string();
        cluster.daemons.push(daemon("slurmctld", &["-D", "-f", &c], &dir.join("log/slurmctld.out"), &conf));
        cluster.daemons.push(daemon("slurmd", &["-D", "-N", "localhost", "-f", &c], &dir.join("log/slurmd.out"), &conf));
        tests::wait_for("the Slurm node to be idle", Duration::from_secs(60), || cluster.client("sinfo", &["--noheader", "--format=%T"]).trim() == "idle");
        cluster
    }

    /// A Slurm client command's stdout (empty when it fails).
    fn client(&self, program: &str, args: &[&str]) -> String {
        let out = Command::new(program).args(args).env("SLURM_CONF", &self.conf).stderr(Stdio::null()).output().unwrap();
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// `scontrol show job`'s fields of job `id`.
    fn job(&self, id: &str) -> std::collections::HashMap<String, String> {
        let line = self.client("scontrol", &["--oneliner", "show", "job", id]);
        line.split_whitespace().filter_map(|f| f.split_once('=')).map(|(k, v)| (k.to_owned(), v.to_owned())).collect()
    }

    fn tandem(&self, args: &[&str], file: &Path, timeout: Duration) -> std::process::Output {
        Proc::spawn("tandem study", Command::new(bin("tandem")).arg("study").args(args).arg(file).env("SLURM_CONF", &self.conf)).finish(timeout)
    }

    fn logs(&self) -> String {
        ["slurmctld.log", "slurmd.log", "munged.log"]
            .iter()
            .map(|f| format!("--- {f}\n{}", std::fs::read_to_string(self.dir.join("log").join(f)).unwrap_or_default()))
            .collect()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if !self.daemons.is_empty() {
            // Jobs first (their processes end with them), then the daemons, newest first.
            let _ = Command::new("scancel").arg(format!("--user={}", user())).env("SLURM_CONF", &self.conf).status();
            std::thread::sleep(Duration::from_secs(1));
        }
        for d in self.daemons.iter_mut().rev() {
            tests::terminate(d, Duration::from_secs(10));
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

#[test]
fn without_slurm_or_with_its_controller_down_a_slurm_study_is_refused_before_anything_is_submitted() {
    let down = Cluster::new(false);
    let dir = down.dir.join("study");
    let file = tests::slurm_study(&dir, "onslurm");
    // No Slurm client on PATH.
    let out = Proc::spawn("tandem study", Command::new(bin("tandem")).args(["study", "run", "--backend", "slurm"]).arg(&file).env("PATH", "/nonexistent"))
        .finish(Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("`sbatch` is not on PATH") && err.contains("without --backend"), "{err}");
    // The client, but no controller at the configured address.
    let out = down.tandem(&["run", "--backend", "slurm"], &file, Duration::from_secs(120));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("the Slurm controller does not answer") && err.contains("SLURM_CONF"), "{err}");
    assert!(!dir.join("run/slurm.json").exists(), "nothing was submitted");
}

#[test]
fn a_two_experiment_study_with_a_dependency_runs_to_completion_on_a_local_slurm_cluster() {
    let cluster = Cluster::new(true);
    let dir = cluster.dir.join("study");
    let file = tests::slurm_study(&dir, "onslurm");
    let out = cluster.tandem(&["run", "--backend", "slurm"], &file, Duration::from_secs(1200));
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{log}\n{}", cluster.logs());

    let jobs: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(dir.join("run/slurm.json")).unwrap()).unwrap();
    assert_eq!(jobs.len(), 4, "an online and an offline job per experiment: {jobs:?}");
    for seed in [0, 1] {
        let label = format!("toy/corridor/seed{seed}");
        let of =
            |phase: &str| jobs.iter().find(|j| j["experiment"] == label.as_str() && j["phase"] == phase).unwrap_or_else(|| panic!("{label} {phase}: {jobs:?}"));
        let (online, offline) = (of("online"), of("offline"));
        assert_eq!(offline["after"], online["id"], "{label}: the offline job runs afterok the online one");
        let (on, off) = (cluster.job(online["id"].as_str().unwrap()), cluster.job(offline["id"].as_str().unwrap()));
        assert_eq!((on["JobState"].as_str(), off["JobState"].as_str()), ("COMPLETED", "COMPLETED"), "{on:?} {off:?}");
        // Slurm held the Passive back until the Active's job ended (timestamps to the second).
        assert!(off["StartTime"] >= on["EndTime"], "{label}: offline started {} before the online job ended {}", off["StartTime"], on["EndTime"]);
        let exp = dir.join(format!("run/toy-corridor/seed{seed}"));
        for learner in ["active", "passive"] {
            assert!(exp.join(learner).join("finished").exists(), "{label}: {learner} finished: {log}");
        }
        let summary = |l: &str| -> serde_json::Value { serde_json::from_slice(&std::fs::read(exp.join(l).join("summary.json")).unwrap()).unwrap() };
        assert_eq!(summary("passive")["updates"], summary("active")["updates"], "{label}: the Passive matched its Active's updates");
        let ns = serde_json::from_slice::<serde_json::Value>(&std::fs::read(exp.join("supervisor.json")).unwrap()).unwrap()["namespace"]
            .as_str()
            .unwrap()
            .to_owned();
        let left: Vec<_> =
            std::fs::read_dir("/dev/shm").unwrap().flatten().filter(|e| e.file_name().to_string_lossy().starts_with(&format!("tandem_{ns}_"))).collect();
        assert!(left.is_empty(), "{label}: no shared-memory file of {ns} left: {left:?}");
    }
    // The follower saw the dependency hold the offline jobs back, and every job complete.
    assert!(log.contains("state=PENDING (Dependency)"), "{log}");
    assert_eq!(log.matches("state=COMPLETED").count(), 4, "{log}");

    let status = cluster.tandem(&["status", "--json"], &file, Duration::from_secs(60));
    let rows: Vec<serde_json::Value> = String::from_utf8_lossy(&status.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 4, "{rows:?}");
    for r in &rows {
        assert_eq!(r["state"], "done", "{r}");
        assert!(r["slurm_job"].as_str().is_some_and(|s| s.ends_with(" COMPLETED")), "{r}");
    }

    // Run again: nothing is submitted, everything is skipped.
    let again = cluster.tandem(&["run", "--backend", "slurm"], &file, Duration::from_secs(120));
    let log2 = String::from_utf8_lossy(&again.stderr);
    assert_eq!(again.status.code(), Some(0), "{log2}");
    assert_eq!(log2.matches("finished before; skipped").count(), 2, "{log2}");
    assert!(!log2.contains("submitted"), "{log2}");
    drop(cluster);
}
