//! Running a study: every experiment not done, `parallel` at once, with a live view.

use std::time::Instant;

use anyhow::Context;
use tokio::signal::unix::{signal, SignalKind};

use crate::supervisor::{self, Outcome};

use super::*;

/// Runs every experiment not done yet, `parallel` at once, each on cores of its own. Returns the
/// exit code: 0 all done, 1 one failed (the others ran to their end), 130/143 interrupted.
pub async fn run(study: Study) -> anyhow::Result<i32> {
    let total = study.experiments.len();
    let todo: Vec<Experiment> = study.experiments.iter().filter(|e| !e.done()).cloned().collect();
    for e in study.experiments.iter().filter(|e| e.done()) {
        tracing::info!(experiment = %e.label(), "finished before; skipped");
    }
    tracing::info!(study = %study.name, experiments = total, to_run = todo.len(), parallel = study.parallel, folder = %study.dir.display(), "study");
    let (mut sigint, mut sigterm) = (signal(SignalKind::interrupt())?, signal(SignalKind::terminate())?);
    let mut tally = Tally { total, done: total - todo.len(), failed: 0, interrupted: None, spent: Vec::new(), started: Instant::now() };
    let mut queue = todo.into_iter();
    let mut running = tokio::task::JoinSet::new();
    // The experiments now running, for the progress lines.
    let mut active: Vec<Experiment> = Vec::new();
    let mut shown = crate::view::Shown::new(total, study.max_env_steps);
    let mut progress = tokio::time::interval(shown.every());
    progress.tick().await;
    loop {
        while tally.interrupted.is_none() && running.len() < study.parallel {
            let Some(e) = queue.next() else { break };
            // Cores no other experiment holds, of this study or another on the machine.
            let claim = supervisor::CoreClaim::take(study.learner_cores);
            let group = study.group(&e, claim.cores.clone(), Phase::All)?;
            tracing::info!(experiment = %e.label(), folder = %e.dir.display(), cores = ?claim.cores, "started");
            let t0 = Instant::now();
            active.push(e.clone());
            running.spawn(async move {
                let outcome = supervisor::supervise(group).await;
                drop(claim);
                (e, t0, outcome)
            });
        }
        // A Ctrl-C reaches every running experiment's supervisor too; here it stops new starts.
        let joined = tokio::select! {
            joined = running.join_next() => match joined {
                Some(joined) => joined,
                None => break,
            },
            _ = sigint.recv() => {
                tally.interrupted.get_or_insert(libc::SIGINT);
                continue;
            }
            _ = sigterm.recv() => {
                tally.interrupted.get_or_insert(libc::SIGTERM);
                continue;
            }
            _ = progress.tick() => {
                let eta = eta(&tally.spent, queue.len() + running.len(), study.parallel);
                shown.show(&active, tally.done, tally.failed, tally.started.elapsed().as_secs(), eta);
                continue;
            }
        };
        let (e, t0, outcome) = joined.context("an experiment's task failed")?;
        active.retain(|a| a.dir != e.dir);
        tally.record(&e, t0, outcome, queue.len() + running.len(), study.parallel);
    }
    shown.show(&[], tally.done, tally.failed, tally.started.elapsed().as_secs(), Some(0));
    shown.finish();
    Ok(tally.exit_code())
}

/// What a study run has come to so far.
pub(super) struct Tally {
    pub(super) total: usize,
    pub(super) done: usize,
    pub(super) failed: usize,
    pub(super) interrupted: Option<i32>,
    /// Seconds of each experiment this run finished, for the ETA.
    pub(super) spent: Vec<f64>,
    pub(super) started: Instant,
}

impl Tally {
    /// Counts how experiment `e` (started at `t0`) ended and logs it, with an ETA for the `left`.
    fn record(&mut self, e: &Experiment, t0: Instant, outcome: anyhow::Result<Outcome>, left: usize, parallel: usize) {
        match outcome {
            Ok(Outcome::Finished) => {
                self.done += 1;
                self.spent.push(t0.elapsed().as_secs_f64());
            }
            Ok(Outcome::Interrupted(sig)) => self.interrupted = Some(sig),
            Ok(Outcome::Failed(why)) => {
                self.failed += 1;
                tracing::error!(experiment = %e.label(), %why, "failed");
            }
            Err(err) => {
                self.failed += 1;
                tracing::error!(experiment = %e.label(), error = %err, "could not run");
            }
        }
        let eta = eta(&self.spent, left, parallel).map_or("unknown".to_owned(), |s| format!("{s}s"));
        let (done, failed, of, elapsed_s) = (self.done, self.failed, self.total, self.started.elapsed().as_secs());
        tracing::info!(experiment = %e.label(), seconds = t0.elapsed().as_secs(), done, failed, of, %eta, elapsed_s, "ended");
    }

    /// 0 all done, 1 one failed (the others ran to their end), 128 + signal when interrupted.
    fn exit_code(&self) -> i32 {
        match (self.interrupted, self.failed) {
            (Some(sig), _) => 128 + sig,
            (None, 0) => 0,
            _ => 1,
        }
    }
}

/// Seconds left: the mean time of the experiments this run finished, times the rounds of
/// `parallel` the `left` ones take; `None` before one finished.
pub(super) fn eta(spent: &[f64], left: usize, parallel: usize) -> Option<u64> {
    let mean = spent.iter().sum::<f64>() / spent.len() as f64;
    (!spent.is_empty()).then(|| (mean * left.div_ceil(parallel.max(1)) as f64) as u64)
}
