//! A study's status: one row per learner, from the run folder's files.

use proto::files::MetricsLine;

use crate::supervisor;
use crate::supervisor::status::{ProcessLine, StatusFile};

use super::*;

/// One line per learner of every experiment: its state and progress, from the run folders.
pub fn status(study: &Study) -> Vec<serde_json::Value> {
    let mut rows = Vec::new();
    let jobs = crate::slurm::latest_jobs(study);
    for e in &study.experiments {
        let sup = StatusFile::read(&e.dir).unwrap_or_default();
        for l in &e.learners {
            let proc = sup.process(&format!("learner-{}", l.id));
            let metrics = MetricsLine::read_all(&e.dir.join(&l.id));
            let last_train = metrics.iter().rev().find_map(MetricsLine::as_train);
            let last_eval = metrics.iter().rev().find_map(MetricsLine::as_eval);
            // A finished learner's own summary has the final counts (train lines come every
            // log_every_updates updates).
            let (env_steps, updates) = match proto::files::RunSummary::read(&e.dir.join(&l.id)) {
                Some(s) => (Some(s.env_steps), Some(s.updates)),
                None => (last_train.map(|t| t.env_steps), last_train.map(|t| t.updates)),
            };
            let state = learner_state(e.finished_mark(&l.id).exists(), &sup, proc);
            rows.push(serde_json::json!({
                "experiment": e.label(),
                "task": e.task,
                "seed": e.seed,
                "learner": l.id,
                "state": state,
                "env_steps": env_steps,
                "updates": updates,
                "last_eval": last_eval.map(|e| e.return_mean),
                "restarts": proc.map(|p| p.restarts),
                "slurm_job": jobs.get(&(e.label(), crate::slurm::phase_name(if l.online() { Phase::Online } else { Phase::Offline }).to_owned())),
            }));
        }
    }
    rows
}

/// A learner's state for `study status`, from its finished mark, its group's `supervisor.json`
/// (`sup`) and its line there (`proc`): `done` once it finished; `pending` where no group ran it;
/// the state its supervisor recorded while that supervisor runs; `interrupted` once it ended
/// without finishing the learner, or died before it could record its end (killed with SIGKILL,
/// the machine rebooted): see [`supervisor_alive`].
pub(super) fn learner_state(finished: bool, sup: &StatusFile, proc: Option<&ProcessLine>) -> String {
    if finished {
        return "done".to_owned();
    }
    match (proc, sup.outcome.is_none()) {
        (Some(p), true) if supervisor_alive(sup) => serde_json::to_value(p.state).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default(),
        (Some(_), _) | (None, false) => "interrupted".to_owned(),
        (None, true) => "pending".to_owned(),
    }
}

/// Whether the supervisor that wrote `sup` still runs: its recorded pid is alive and (where
/// recorded) started when it did, so a later process given the same pid does not count. A
/// supervisor on another host (a Slurm job's node) cannot be checked from here: its record is
/// trusted. A file from before the supervisor recorded itself: alive while one of its recorded
/// processes is (they stop with their supervisor).
pub(super) fn supervisor_alive(sup: &StatusFile) -> bool {
    if sup.host.as_deref().is_some_and(|h| h != supervisor::host_name()) {
        return true;
    }
    match sup.supervisor_pid {
        Some(pid) => supervisor::pid_alive(pid) && sup.supervisor_start.is_none_or(|start| supervisor::process_start(pid) == Some(start)),
        None => sup.processes.iter().filter_map(|p| p.pid).any(supervisor::pid_alive),
    }
}
