//! A study's status: one row per learner, from the run folder's files.

use proto::files::MetricsLine;

use crate::supervisor;

use super::*;

/// One line per learner of every experiment: its state and progress, from the run folders.
pub fn status(study: &Study) -> Vec<serde_json::Value> {
    let mut rows = Vec::new();
    let jobs = crate::slurm::latest_jobs(study);
    for e in &study.experiments {
        let sup: serde_json::Value = std::fs::read(e.dir.join("supervisor.json")).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default();
        for l in &e.learners {
            let proc = sup["processes"].as_array().and_then(|p| p.iter().find(|p| p["name"] == format!("learner-{}", l.id)).cloned()).unwrap_or_default();
            let metrics = MetricsLine::read_all(&e.dir.join(&l.id));
            let last_train = metrics.iter().rev().find_map(MetricsLine::as_train);
            let last_eval = metrics.iter().rev().find_map(MetricsLine::as_eval);
            // A finished learner's own summary has the final counts (train lines come every
            // log_every_updates updates).
            let (env_steps, updates) = match proto::files::RunSummary::read(&e.dir.join(&l.id)) {
                Some(s) => (Some(s.env_steps), Some(s.updates)),
                None => (last_train.map(|t| t.env_steps), last_train.map(|t| t.updates)),
            };
            let state = learner_state(e.finished_mark(&l.id).exists(), &sup, &proc);
            rows.push(serde_json::json!({
                "experiment": e.label(),
                "task": e.task,
                "seed": e.seed,
                "learner": l.id,
                "state": state,
                "env_steps": env_steps,
                "updates": updates,
                "last_eval": last_eval.map(|e| e.return_mean),
                "restarts": proc["restarts"],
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
pub(super) fn learner_state(finished: bool, sup: &serde_json::Value, proc: &serde_json::Value) -> String {
    if finished {
        return "done".to_owned();
    }
    match (proc["state"].as_str(), sup["outcome"].is_null()) {
        (Some(s), true) if supervisor_alive(sup) => s.to_owned(),
        (Some(_), _) | (None, false) => "interrupted".to_owned(),
        (None, true) => "pending".to_owned(),
    }
}

/// Whether the supervisor that wrote `sup` still runs: its recorded pid is alive and (where
/// recorded) started when it did, so a later process given the same pid does not count. A
/// supervisor on another host (a Slurm job's node) cannot be checked from here: its record is
/// trusted. A file from before the supervisor recorded itself: alive while one of its recorded
/// processes is (they stop with their supervisor).
pub(super) fn supervisor_alive(sup: &serde_json::Value) -> bool {
    if sup["host"].as_str().is_some_and(|h| h != supervisor::host_name()) {
        return true;
    }
    let alive = |pid: u64| u32::try_from(pid).is_ok_and(supervisor::pid_alive);
    match sup["supervisor_pid"].as_u64() {
        Some(pid) => {
            alive(pid) && sup["supervisor_start"].as_u64().is_none_or(|start| u32::try_from(pid).ok().and_then(supervisor::process_start) == Some(start))
        }
        None => sup["processes"].as_array().into_iter().flatten().filter_map(|p| p["pid"].as_u64()).any(alive),
    }
}
