//! What a study run shows while it runs.
//!
//! On a terminal, a live view redrawn every second: a bar per learner of each running experiment
//! (env steps of the study's budget; updates, last evaluation, state) and one for the study
//! (experiments done of all, failures, elapsed time, ETA). Log lines print above it. Elsewhere (a
//! pipe, a file, CI) a plain log line per learner every 15 s, and a line per event.
use std::io::{IsTerminal, Write};
use std::path::Path;
use std::sync::OnceLock;
use std::time::Duration;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use proto::files::MetricsLine;

use crate::study::{Experiment, LearnerPlan};

/// The view being drawn, once one is: log lines are written around it.
static DRAWN: OnceLock<MultiProgress> = OnceLock::new();

/// The log writer of `tandem`: stderr, printed above the live view when one is drawn.
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match DRAWN.get() {
            Some(multi) => multi.suspend(|| std::io::stderr().write_all(buf)).map(|()| buf.len()),
            None => std::io::stderr().write(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// A learner's progress, from the tail of its `metrics.jsonl`.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Progress {
    pub env_steps: Option<u64>,
    pub updates: Option<u64>,
    pub last_eval: Option<f64>,
    pub finished: bool,
}

/// The last train and eval lines of `metrics` (only its last 256 KiB are read: a long run's file
/// grows to many MB, and the view reads it every second).
pub fn progress(dir: &Path, learner: &str, finished: bool) -> Progress {
    let path = dir.join(learner).join("metrics.jsonl");
    let text = tail(&path, 256 * 1024);
    let lines = MetricsLine::parse_all(&text);
    let train = lines.iter().rev().find_map(MetricsLine::as_train);
    let eval = lines.iter().rev().find_map(MetricsLine::as_eval);
    let mut p = Progress { env_steps: train.map(|t| t.env_steps), updates: train.map(|t| t.updates), last_eval: eval.map(|e| e.return_mean), finished };
    // A finished learner's summary has the final counts (train lines come every few updates).
    if let Some(s) = proto::files::RunSummary::read(&dir.join(learner)).filter(|_| finished) {
        p.env_steps = Some(s.env_steps);
        p.updates = Some(s.updates);
        p.last_eval = s.final_eval.or(p.last_eval);
    }
    p
}

fn tail(path: &Path, bytes: u64) -> String {
    use std::io::{Read, Seek, SeekFrom};
    let Ok(mut f) = std::fs::File::open(path) else { return String::new() };
    let len = f.metadata().map_or(0, |m| m.len());
    let _ = f.seek(SeekFrom::Start(len.saturating_sub(bytes)));
    let mut buf = Vec::new();
    let _ = f.read_to_end(&mut buf);
    // A cut first line does not parse and is skipped.
    String::from_utf8_lossy(&buf).into_owned()
}

/// A learner's row: `updates 120 · eval 0.830 · training`.
pub fn describe(p: &Progress) -> String {
    let state = match (p.finished, p.env_steps) {
        (true, _) => "done",
        (false, Some(_)) => "training",
        (false, None) => "waiting",
    };
    let updates = p.updates.map_or("-".to_owned(), |u| u.to_string());
    let eval = p.last_eval.map_or("none yet".to_owned(), |e| format!("{e:.3}"));
    format!("updates {updates} · last eval {eval} · {state}")
}

/// `4m05s`.
pub fn duration(secs: u64) -> String {
    match secs {
        s if s >= 3600 => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
        s if s >= 60 => format!("{}m{:02}s", s / 60, s % 60),
        s => format!("{s}s"),
    }
}

/// Shows a study's progress: the live view on a terminal, else a log line per running learner.
pub struct Shown {
    view: Option<View>,
}

/// How often the progress of the running learners is logged when there is no live view.
const LOG_EVERY: Duration = Duration::from_secs(15);

impl Shown {
    /// For a study of `total` experiments whose Actives run `budget` env steps.
    pub fn new(total: usize, budget: u64) -> Self {
        Shown { view: View::on_terminal(total, budget) }
    }

    /// How often [`Shown::show`] is to be called.
    pub fn every(&self) -> Duration {
        if self.view.is_some() {
            REDRAW_EVERY
        } else {
            LOG_EVERY
        }
    }

    pub fn show(&mut self, running: &[Experiment], done: usize, failed: usize, elapsed_s: u64, eta_s: Option<u64>) {
        match &mut self.view {
            Some(view) => view.update(running, done, failed, elapsed_s, eta_s),
            None => log_progress(running),
        }
    }

    pub fn finish(&mut self) {
        if let Some(view) = &mut self.view {
            view.finish();
        }
    }
}

/// One line per learner that trains in the `running` experiments: env steps, updates, last evaluation.
fn log_progress(running: &[Experiment]) {
    for e in running {
        for l in &e.learners {
            let p = progress(&e.dir, &l.id, e.dir.join(&l.id).join("finished").exists());
            let (Some(env_steps), Some(updates), false) = (p.env_steps, p.updates, p.finished) else { continue };
            let last_eval = p.last_eval.map_or("none yet".to_owned(), |r| format!("{r:.3}"));
            tracing::info!(experiment = %e.label(), learner = %l.id, env_steps, updates, %last_eval, "progress");
        }
    }
}

/// The live view of a terminal.
struct View {
    multi: MultiProgress,
    overall: ProgressBar,
    /// A bar per learner, and the last evaluation seen (the metrics' tail may no longer hold it).
    rows: Vec<(String, ProgressBar, Option<f64>)>,
    budget: u64,
}

/// How often the view is redrawn from the run folders.
const REDRAW_EVERY: Duration = Duration::from_secs(1);

impl View {
    fn on_terminal(total: usize, budget: u64) -> Option<View> {
        if !std::io::stderr().is_terminal() {
            return None;
        }
        let multi = MultiProgress::with_draw_target(ProgressDrawTarget::stderr_with_hz(4));
        let overall = multi.add(ProgressBar::new(total as u64));
        overall.set_style(
            ProgressStyle::with_template("{prefix:.bold} [{bar:30.green/white}] {pos}/{len} experiments · {msg}").expect("template").progress_chars("=> "),
        );
        overall.set_prefix(format!("{:<44}", "study"));
        let _ = DRAWN.set(multi.clone());
        Some(View { multi, overall, rows: Vec::new(), budget })
    }

    /// Redraws: a row per learner of the `running` experiments, the study's line from the counts.
    fn update(&mut self, running: &[Experiment], done: usize, failed: usize, elapsed_s: u64, eta_s: Option<u64>) {
        let keys: Vec<String> = running.iter().flat_map(|e| e.learners.iter().map(move |l| row_key(e, l))).collect();
        // Rows of experiments that ended go.
        self.rows.retain(|(key, bar, _)| {
            let keep = keys.contains(key);
            if !keep {
                bar.finish_and_clear();
                self.multi.remove(bar);
            }
            keep
        });
        for e in running {
            for l in &e.learners {
                let key = row_key(e, l);
                let at = match self.rows.iter().position(|(k, _, _)| *k == key) {
                    Some(at) => at,
                    None => {
                        let bar = self.multi.insert_before(&self.overall, ProgressBar::new(self.budget));
                        bar.set_style(
                            ProgressStyle::with_template("{prefix} [{bar:30.cyan/white}] {pos:>7}/{len} env steps · {msg}")
                                .expect("template")
                                .progress_chars("=> "),
                        );
                        bar.set_prefix(format!("{key:<44}"));
                        self.rows.push((key, bar, None));
                        self.rows.len() - 1
                    }
                };
                let (_, bar, seen_eval) = &mut self.rows[at];
                let mut p = progress(&e.dir, &l.id, e.dir.join(&l.id).join("finished").exists());
                p.last_eval = p.last_eval.or(*seen_eval);
                *seen_eval = p.last_eval;
                bar.set_position(p.env_steps.unwrap_or(0).min(self.budget));
                bar.set_message(describe(&p));
            }
        }
        self.overall.set_position(done as u64);
        let eta = eta_s.map_or("ETA after the first experiment".to_owned(), |s| format!("ETA {}", duration(s)));
        self.overall.set_message(format!("{failed} failed · {} running · elapsed {} · {eta}", running.len(), duration(elapsed_s)));
    }

    fn finish(&mut self) {
        for (_, bar, _) in self.rows.drain(..) {
            bar.finish_and_clear();
        }
        self.overall.finish();
    }
}

fn row_key(e: &Experiment, l: &LearnerPlan) -> String {
    format!("{} {}", e.label(), l.id)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn train(env_steps: u64, updates: u64) -> String {
        format!("{{\"kind\":\"train\",\"env_steps\":{env_steps},\"updates\":{updates},\"seconds\":1.0,\"loss/model\":2.0}}\n")
    }

    /// An eval line with every key the schema requires.
    fn eval(return_mean: f64) -> String {
        let keys = "\"env_steps\":5,\"updates\":1,\"episodes\":2,\"return_std\":0.0,\"length_mean\":3.0,\"seconds\":1.0,\"eval_seconds\":0.1,\"metric_episodes\":2,\"window_steps\":3,\"ood_ratio\":null,\"value\":0.0,\"mc_return\":0.0,\"value_error\":0.0,\"self_generated_steps\":0,\"self_generated_actions\":0,\"collections\":0,\"self_generated_pct\":null";
        format!("{{\"kind\":\"eval\",\"return_mean\":{return_mean},{keys}}}\n")
    }

    #[test]
    fn a_learners_row_reads_the_last_lines_of_its_metrics_and_a_cut_first_line_is_skipped() {
        let dir = std::env::temp_dir().join(format!("view-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("active")).unwrap();
        let mut text = train(1, 1);
        for i in 0..5000 {
            text.push_str(&train(i * 10, i));
        }
        text.push_str(&eval(0.5));
        text.push_str(&train(50000, 5000));
        std::fs::write(dir.join("active/metrics.jsonl"), &text).unwrap();
        let p = progress(&dir, "active", false);
        assert_eq!(p, Progress { env_steps: Some(50000), updates: Some(5000), last_eval: Some(0.5), finished: false });
        assert_eq!(describe(&p), "updates 5000 · last eval 0.500 · training");
        assert_eq!(describe(&progress(&dir, "passive", false)), "updates - · last eval none yet · waiting");
        // An eval line that lacks a key the schema requires is not an eval line.
        std::fs::write(dir.join("active/metrics.jsonl"), format!("{}{{\"kind\":\"eval\",\"return_mean\":1}}\n", eval(0.25))).unwrap();
        assert_eq!(progress(&dir, "active", false).last_eval, Some(0.25));
        // Only the tail is read: a file whose last 256 KiB hold no eval line shows none (the view
        // keeps the last one it saw).
        let long: String = (0..20000).map(|i| train(i, i)).collect();
        std::fs::write(dir.join("active/metrics.jsonl"), format!("{}{long}", eval(1.0))).unwrap();
        assert_eq!(progress(&dir, "active", true).last_eval, None);
        assert_eq!((duration(59), duration(245), duration(7300)), ("59s".to_owned(), "4m05s".to_owned(), "2h01m".to_owned()));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
