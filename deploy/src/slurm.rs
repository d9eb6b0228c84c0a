//! `tandem study run FILE --backend slurm`: each experiment as Slurm jobs, followed like local runs.
//!
//! An experiment is two jobs: the **online** one (buffer-server, actor, the Active and the Tandems
//! beside it) and, `afterok` it, the **offline** one (a buffer-server on the same run folder, the
//! learners that train on the Active's data: Passive, Passive with interaction, …). Each job runs
//! `tandem study job`, the same supervised group a local run starts, so restarts, checkpoints,
//! logs and finished marks are the same; the run folder must be on a file system the nodes share.
//!
//! The study file's `[slurm]` section sets each job's resources:
//!
//! ```toml
//! [slurm]
//! partition = "gpu"            # default: the cluster's default partition
//! cpus_per_task = 5            # default: study.learner_cores + 1 (the server and actors share one)
//! mem = "32G"
//! time = "1-00:00:00"
//! gres = "gpu:1"
//! extra = ["--account=rl"]     # passed to sbatch as they are
//! ```
//!
//! The submitted jobs are recorded in `<run folder>/slurm.json`: a second `study run` follows the
//! jobs still queued or running instead of submitting them again, and skips what is done.
//! `tandem study status` shows each learner's job and its state. Ctrl-C stops following; the jobs
//! keep running (`scancel` stops them).
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};
use tokio::signal::unix::{signal, SignalKind};

use crate::study::{Experiment, Phase, Resources, Study};

/// The sbatch options of `r` for a job whose learners get `learner_cores` cores.
fn sbatch_args(r: &Resources, learner_cores: usize) -> Vec<String> {
    let mut args = vec![format!("--cpus-per-task={}", r.cpus_per_task.unwrap_or(learner_cores + 1))];
    for (flag, value) in [("partition", &r.partition), ("mem", &r.mem), ("time", &r.time), ("gres", &r.gres)] {
        if let Some(v) = value {
            args.push(format!("--{flag}={v}"));
        }
    }
    args.extend(r.extra.iter().cloned());
    args
}

/// A submitted job, as `slurm.json` keeps it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Job {
    pub id: String,
    pub experiment: String,
    pub phase: String,
    /// The job this one runs `afterok`.
    pub after: Option<String>,
}

fn book_path(study: &Study) -> PathBuf {
    study.dir.join("slurm.json")
}

fn read_book(study: &Study) -> anyhow::Result<Vec<Job>> {
    let path = book_path(study);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes).with_context(|| format!("{} is not the list of a study's Slurm jobs: move it away", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
    }
}

fn write_book(study: &Study, jobs: &[Job]) -> anyhow::Result<()> {
    let path = book_path(study);
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(jobs)?).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))
}

pub fn phase_name(phase: Phase) -> &'static str {
    match phase {
        Phase::All => "all",
        Phase::Online => "online",
        Phase::Offline => "offline",
    }
}

/// Runs a Slurm client command; its stdout, or an error with what it printed.
fn client(program: &str, args: &[String]) -> anyhow::Result<String> {
    let out = Command::new(program).args(args).output().map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            anyhow::anyhow!(
                "--backend slurm: `{program}` is not on PATH. Install Slurm's client (Debian: apt-get install slurm-client), point SLURM_CONF at the cluster's slurm.conf, or run the study without --backend to run it on this machine"
            )
        } else {
            anyhow::anyhow!("--backend slurm: cannot run `{program}`: {e}")
        }
    })?;
    if !out.status.success() {
        bail!("`{program} {}` failed ({}): {}", args.join(" "), out.status, String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Checks, before anything is submitted, that the Slurm client is here and its controller answers.
pub fn check_cluster() -> anyhow::Result<()> {
    client("sbatch", &["--version".into()])?;
    client("sinfo", &["--noheader".into(), "--format=%P".into()]).map_err(|e| {
        anyhow::anyhow!(
            "--backend slurm: the Slurm controller does not answer ({e}); check SLURM_CONF and that slurmctld runs, or run the study without --backend"
        )
    })?;
    Ok(())
}

/// A job's state as `squeue` tells it: `PENDING`, `RUNNING`, `COMPLETED`, … and the
/// reason (`Dependency`, `Resources`, `None`, …).
#[derive(Debug, Clone, PartialEq)]
pub struct JobState {
    pub state: String,
    pub reason: String,
    pub exit_code: String,
}

impl JobState {
    pub fn ended(&self) -> bool {
        !matches!(self.state.as_str(), "PENDING" | "RUNNING" | "CONFIGURING" | "COMPLETING" | "SUSPENDED" | "REQUEUED" | "RESIZING" | "SIGNALING" | "STAGE_OUT")
    }

    pub fn describe(&self) -> String {
        match self.reason.as_str() {
            "None" | "" => self.state.clone(),
            reason => format!("{} ({reason})", self.state),
        }
    }
}

/// The states of the jobs the controller still knows (it forgets ended ones after `MinJobAge`):
/// one `squeue` for all of them (only these jobs, in any state), and for a job that ended other
/// than COMPLETED its exit code from `scontrol show job`.
pub fn job_states(ids: &[String]) -> anyhow::Result<BTreeMap<String, JobState>> {
    if ids.is_empty() {
        return Ok(BTreeMap::new());
    }
    let args = ["--noheader".to_owned(), "--states=all".to_owned(), format!("--jobs={}", ids.join(",")), "--format=%i|%T|%r".to_owned()];
    let text = match client("squeue", &args) {
        Ok(text) => text,
        // Every one of them forgotten.
        Err(e) if e.to_string().contains("Invalid job id") => String::new(),
        Err(e) => return Err(e),
    };
    let mut states = BTreeMap::new();
    for line in text.lines() {
        let mut f = line.trim().splitn(3, '|');
        let (Some(id), Some(state), reason) = (f.next(), f.next(), f.next()) else { continue };
        if ids.iter().any(|i| i == id) {
            states.insert(id.to_owned(), JobState { state: state.to_owned(), reason: reason.unwrap_or_default().to_owned(), exit_code: String::new() });
        }
    }
    for (id, s) in states.iter_mut().filter(|(_, s)| s.ended() && s.state != "COMPLETED") {
        let line = client("scontrol", &["--oneliner".into(), "show".into(), "job".into(), id.clone()]).unwrap_or_default();
        s.exit_code = line.split_whitespace().find_map(|f| f.strip_prefix("ExitCode=")).unwrap_or_default().to_owned();
    }
    for s in states.values_mut().filter(|s| s.state == "COMPLETED") {
        s.exit_code = "0:0".into();
    }
    Ok(states)
}

/// A job the controller no longer knows: it ended; the run folder tells whether its learners did.
fn forgotten(e: &Experiment, phase: Phase) -> JobState {
    let state = if e.phase_done(phase) { "COMPLETED" } else { "ENDED" };
    JobState { state: state.into(), reason: "no longer known to slurmctld".into(), exit_code: String::new() }
}

/// Single-quotes `s` for a shell script.
fn quoted(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn submit(study: &Study, e: &Experiment, phase: Phase, after: Option<&str>) -> anyhow::Result<String> {
    let tandem = std::env::current_exe().context("cannot find the tandem binary's path")?;
    let dir = std::path::absolute(&study.dir).unwrap_or_else(|_| study.dir.clone());
    let logs = e.dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("cannot create {}", logs.display()))?;
    let script = std::path::absolute(e.dir.join(format!("slurm-{}.sh", phase_name(phase))))?;
    let text = format!(
        "#!/bin/sh\n# tandem study {study}: the {phase} learners of {exp}\n\
         echo \"tandem study job: Slurm job $SLURM_JOB_ID on $SLURMD_NODENAME, attempt $((${{SLURM_RESTART_COUNT:-0}} + 1))\" >&2\n\
         exec {tandem} study job {file} --run-dir {dir} --experiment {label} --phase {phase}\n",
        study = study.name,
        phase = phase_name(phase),
        exp = e.label(),
        tandem = quoted(&tandem.display().to_string()),
        file = quoted(&study.file.display().to_string()),
        dir = quoted(&dir.display().to_string()),
        label = quoted(&e.label()),
    );
    std::fs::write(&script, text).with_context(|| format!("cannot write {}", script.display()))?;
    let mut args = vec![
        "--parsable".to_owned(),
        format!("--job-name=tandem-{}-{}-seed{}-{}", study.name, e.task.replace('/', "-"), e.seed, phase_name(phase)),
        format!("--chdir={}", std::env::current_dir()?.display()),
        format!("--output={}", std::path::absolute(&logs)?.join(format!("slurm-{}-%j.out", phase_name(phase))).display()),
        // A job requeued after its node failed runs again under the same id: its next attempt
        // goes on in the same log instead of truncating the failed one's.
        "--open-mode=append".to_owned(),
    ];
    args.extend(sbatch_args(&study.slurm, study.learner_cores()));
    if let Some(id) = after {
        args.extend([format!("--dependency=afterok:{id}"), "--kill-on-invalid-dep=yes".to_owned()]);
    }
    args.push(script.display().to_string());
    let out = client("sbatch", &args)?;
    let id = out.trim().split(';').next().unwrap_or_default().to_owned();
    anyhow::ensure!(!id.is_empty() && id.chars().all(|c| c.is_ascii_digit()), "sbatch answered {out:?}, not a job id");
    Ok(id)
}

/// The jobs this run follows: those still queued or running from before, and new ones for every
/// phase not done yet (the offline one `afterok` the online one).
fn plan_jobs(study: &Study) -> anyhow::Result<Vec<Job>> {
    let before = read_book(study)?;
    let live = job_states(&before.iter().map(|j| j.id.clone()).collect::<Vec<_>>())?;
    // The book keeps every job ever submitted (status shows the latest of each phase), written
    // after each submission: a failure later in the loop loses no job id.
    let mut book = before.clone();
    let mut jobs = Vec::new();
    for e in &study.experiments {
        if e.done() {
            tracing::info!(experiment = %e.label(), "finished before; skipped");
            continue;
        }
        let mut after: Option<String> = None;
        for phase in [Phase::Online, Phase::Offline] {
            if e.learners_of(phase).next().is_none() || e.phase_done(phase) {
                continue;
            }
            let old = before.iter().rev().find(|j| j.experiment == e.label() && j.phase == phase_name(phase));
            let job = match old.filter(|j| live.get(&j.id).is_some_and(|s| !s.ended())) {
                Some(j) => {
                    tracing::info!(experiment = %e.label(), phase = phase_name(phase), job = %j.id, "submitted before and not ended: followed");
                    j.clone()
                }
                None => {
                    let id = submit(study, e, phase, after.as_deref())?;
                    tracing::info!(experiment = %e.label(), phase = phase_name(phase), job = %id, after = ?after, "submitted");
                    let job = Job { id, experiment: e.label(), phase: phase_name(phase).into(), after: after.clone() };
                    book.push(job.clone());
                    write_book(study, &book)?;
                    job
                }
            };
            after = Some(job.id.clone());
            jobs.push(job);
        }
    }
    Ok(jobs)
}

/// Submits what is not done and follows the jobs to their end: a line per change of state and the
/// learners' progress every 15 s, as a local run logs it. Exit code 0 when every job completed, 1
/// when one did not, 130/143 when Ctrl-C or SIGTERM stopped the following (not the jobs).
pub async fn run(study: Study) -> anyhow::Result<i32> {
    check_cluster()?;
    tracing::info!(study = %study.name, experiments = study.experiments.len(), folder = %study.dir.display(), backend = "slurm", "study");
    let jobs = plan_jobs(&study)?;
    match follow(&study, &jobs).await? {
        Followed::Ended(seen) => Ok(report_end(&study, &jobs, &seen)),
        Followed::Interrupted(sig) => Ok(128 + sig),
    }
}

/// How following a study's jobs ended.
enum Followed {
    /// Every job ended: its last state.
    Ended(BTreeMap<String, JobState>),
    /// Ctrl-C or SIGTERM (the signal); the jobs keep running.
    Interrupted(i32),
}

/// The experiment a job runs.
fn experiment_of<'a>(study: &'a Study, j: &Job) -> &'a Experiment {
    study.experiments.iter().find(|e| e.label() == j.experiment).expect("planned from the study")
}

/// Follows the jobs until all ended, logging each change of state and showing progress.
async fn follow(study: &Study, jobs: &[Job]) -> anyhow::Result<Followed> {
    let phase = |j: &Job| if j.phase == "online" { Phase::Online } else { Phase::Offline };
    let (mut sigint, mut sigterm) = (signal(SignalKind::interrupt())?, signal(SignalKind::terminate())?);
    let mut poll = tokio::time::interval(POLL_EVERY);
    let mut shown = crate::view::Shown::new(study.experiments.len(), study.max_env_steps());
    let mut progress = tokio::time::interval(shown.every());
    progress.tick().await;
    let started = std::time::Instant::now();
    let total = study.experiments.len();
    let before = study.experiments.iter().filter(|e| e.done()).count();
    // ETA from this run's throughput: the experiments it finished so far in the time it took.
    let show = |shown: &mut crate::view::Shown, running: &[Experiment], seen: &BTreeMap<String, JobState>| {
        let done = study.experiments.iter().filter(|e| e.done()).count();
        let failed = jobs.iter().filter(|j| seen.get(&j.id).is_some_and(|s| s.ended() && s.state != "COMPLETED")).count();
        let elapsed = started.elapsed().as_secs();
        let eta = (done > before).then(|| elapsed * (total - done) as u64 / (done - before) as u64);
        shown.show(running, done, failed, elapsed, eta);
    };
    let mut seen: BTreeMap<String, JobState> = BTreeMap::new();
    let ids: Vec<String> = jobs.iter().map(|j| j.id.clone()).collect();
    while seen.len() < jobs.len() || !seen.values().all(JobState::ended) {
        let interrupted = tokio::select! {
            _ = poll.tick() => None,
            _ = progress.tick() => {
                let running: Vec<Experiment> =
                    jobs.iter().filter(|j| seen.get(&j.id).is_some_and(|s| s.state == "RUNNING")).map(|j| experiment_of(study, j).clone()).collect();
                show(&mut shown, &running, &seen);
                continue;
            }
            _ = sigint.recv() => Some(libc::SIGINT),
            _ = sigterm.recv() => Some(libc::SIGTERM),
        };
        if let Some(sig) = interrupted {
            shown.finish();
            tracing::warn!(jobs = %ids.join(","), "stopped following; the jobs keep running: `tandem study status` shows them, `scancel {}` stops them", ids.join(" "));
            return Ok(Followed::Interrupted(sig));
        }
        // A controller that does not answer for a moment is asked again at the next poll.
        let known = match job_states(&ids) {
            Ok(known) => known,
            Err(e) => {
                tracing::warn!(error = %e, "the Slurm controller did not answer; asking again");
                continue;
            }
        };
        for j in jobs {
            let now = known.get(&j.id).cloned().unwrap_or_else(|| forgotten(experiment_of(study, j), phase(j)));
            if seen.get(&j.id) != Some(&now) {
                let exit_code = if now.ended() { now.exit_code.as_str() } else { "-" };
                tracing::info!(experiment = %j.experiment, phase = %j.phase, job = %j.id, state = %now.describe(), exit_code, "slurm job");
                seen.insert(j.id.clone(), now);
            }
        }
    }
    show(&mut shown, &[], &seen);
    shown.finish();
    Ok(Followed::Ended(seen))
}

/// Logs each job that did not complete and why; the study's exit code (0: every experiment done).
fn report_end(study: &Study, jobs: &[Job], seen: &BTreeMap<String, JobState>) -> i32 {
    let mut failed = 0;
    for j in jobs {
        let s = &seen[&j.id];
        if s.state == "COMPLETED" {
            continue;
        }
        failed += 1;
        if s.reason == "DependencyNeverSatisfied" {
            let after = j.after.as_deref().unwrap_or("?");
            tracing::error!(experiment = %j.experiment, phase = %j.phase, job = %j.id, "cancelled by Slurm: job {after}, which it runs after, did not complete");
        } else {
            let log = experiment_of(study, j).dir.join("logs").join(format!("slurm-{}-{}.out", j.phase, j.id));
            tracing::error!(experiment = %j.experiment, phase = %j.phase, job = %j.id, state = %s.describe(), log = %log.display(), "did not complete; the supervisor's log and each process's are in the experiment's logs/");
        }
    }
    let done = study.experiments.iter().filter(|e| e.done()).count();
    tracing::info!(done, failed_jobs = failed, of = study.experiments.len(), "study ended");
    if failed == 0 && done == study.experiments.len() {
        0
    } else {
        1
    }
}

/// How often the controller is asked for the jobs' states.
const POLL_EVERY: Duration = Duration::from_secs(2);

/// For `study status`: each (experiment, phase)'s latest job and its state, when the study was
/// submitted to Slurm.
pub fn latest_jobs(study: &Study) -> BTreeMap<(String, String), String> {
    let Ok(book) = read_book(study) else { return BTreeMap::new() };
    let mut latest: BTreeMap<(String, String), Job> = BTreeMap::new();
    for j in book {
        latest.insert((j.experiment.clone(), j.phase.clone()), j);
    }
    let ids: Vec<String> = latest.values().map(|j| j.id.clone()).collect();
    let known = job_states(&ids).unwrap_or_default();
    latest
        .into_iter()
        .map(|(key, j)| {
            let state = known.get(&j.id).map_or_else(|| "ended".to_owned(), JobState::describe);
            (key, format!("{} {state}", j.id))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resources_become_sbatch_options_and_bad_ones_are_refused() {
        let r: Resources = toml::from_str("partition = \"gpu\"\ngres = \"gpu:1\"\nextra = [\"--account=rl\"]").unwrap();
        assert_eq!(sbatch_args(&r, 4), ["--cpus-per-task=5", "--partition=gpu", "--gres=gpu:1", "--account=rl"]);
        assert!(Resources { extra: vec!["account=rl".into()], ..Default::default() }.check().unwrap_err().contains("--account=rl"));
        assert!(Resources { cpus_per_task: Some(0), ..Default::default() }.check().is_err());
        assert!(toml::from_str::<Resources>("partiton = \"x\"").is_err(), "a misspelt key is an error");
    }

    #[test]
    fn a_job_script_quotes_paths_with_spaces_and_quotes() {
        assert_eq!(quoted("/a b/it's"), r"'/a b/it'\''s'");
    }
}
