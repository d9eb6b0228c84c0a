//! Scoring a finished evaluation with the paper's metrics (Sec. 3.2, App. A.7; formulas in
//! `ood.rs`): episode score; world-model loss on each episode's last ≤ 500 steps, per episode and
//! then averaged, total and per term; the same loss on as many windows of the same length sampled
//! from the agent's own view (a batch stream of its own, `<learner>-ref`, so the agent's training
//! batches and its recording are untouched); their ratio; the value of each window's first state
//! against the discounted return from there. The world model is not updated. Evaluations of more
//! than [`METRIC_EPISODES`] episodes score all of them but compute the world-model metrics on the
//! first [`METRIC_EPISODES`] that finished.
use std::collections::BTreeMap;

use proto::config::Config;
use proto::control::BatchMode;
use proto::regime::View;
use proto::transport::Transport;

use crate::agent::Agent;
use crate::batch::{BatchClient, BatchShape};
use crate::folder::RunInfo;
use crate::imagination::ImaginationReport;
use crate::lockstep::Lockstep;
use crate::ood;
use proto::files::{Collections, EvalLine};

/// Episodes whose windows the world-model metrics use (the first to finish): the paper's 4, and
/// a bound on the scoring time of larger evaluations (the train slots wait meanwhile).
pub const METRIC_EPISODES: usize = 16;

pub struct Evaluator {
    reference: BatchClient,
    info: RunInfo,
    gamma: f64,
    /// Imagination horizon H (the preset's): batches for the imagination ratio hold ≥ 4H steps.
    imag_length: u32,
}

/// One evaluation's numbers.
#[derive(Debug, Clone)]
pub struct EvalReport {
    pub episodes: usize,
    pub return_mean: f64,
    pub return_std: f64,
    pub length_mean: f64,
    /// The share of episodes with a successful step, for envs that define success (Metaworld,
    /// as the paper scores it); `None` for the others.
    pub success_rate: Option<f64>,
    pub eval_seconds: f64,
    /// Mean world-model losses on the evaluation windows (`loss/<term>`, `loss/model`).
    pub eval_loss: BTreeMap<String, f64>,
    /// The same on training-data windows (empty if none could be sampled).
    pub train_loss: BTreeMap<String, f64>,
    pub ood_ratio: Option<f64>,
    /// Episodes and mean steps of the windows the world-model metrics used.
    pub metric_episodes: usize,
    pub window_steps: usize,
    pub value: f64,
    pub mc_return: f64,
    /// The imagination OOD ratio at this evaluation (`imagination.rs`), for calibrating the
    /// offline trigger against the OOD ratio; `None` if no replay batch could be sampled.
    pub imagination: Option<ImaginationReport>,
}

impl Evaluator {
    /// The evaluator of `learner`: its own batch stream (`<learner>-ref`) for the windows it
    /// measures on, of `shape`'s layouts and device.
    pub fn open(transport: &Transport, learner: &str, config: &Config, info: &RunInfo, shape: BatchShape) -> anyhow::Result<Self> {
        let reference = BatchClient::open(transport, &format!("{learner}-ref"), proto::wire::HASH_START, &config.experiment.run_dir, shape)?;
        let preset = crate::preset::Preset::by_name(&config.learner.preset).map_err(|e| anyhow::anyhow!(e))?;
        Ok(Self { reference, info: info.clone(), gamma: 1.0 - 1.0 / preset.horizon, imag_length: preset.imag_length as u32 })
    }

    /// Scores the finished evaluation `e`; the training-data windows come from `dataset`/`view`.
    pub fn score(&mut self, transport: &Transport, agent: &Agent, e: &Lockstep, dataset: &str, view: &View) -> anyhow::Result<EvalReport> {
        let rets: Vec<f64> = e.finished.iter().map(|f| f.ret).collect();
        let lens: Vec<f64> = e.finished.iter().map(|f| f.len as f64).collect();
        let (return_mean, return_std) = crate::episodes::mean_std(&rets);
        let successes: Vec<bool> = e.finished.iter().filter_map(|f| f.success).collect();
        let success_rate = (!successes.is_empty()).then(|| successes.iter().filter(|&&s| s).count() as f64 / successes.len() as f64);
        let device = agent.config().device;
        let windows: Vec<_> = e.finished.iter().map(|f| &f.window).filter(|w| w.len() >= 2).take(METRIC_EPISODES).collect();
        let mut reports = Vec::new();
        let (mut values, mut returns) = (Vec::new(), Vec::new());
        for w in &windows {
            let r = ood::report(agent, &ood::window_batch(w, &self.info.obs, &self.info.action, device))?;
            values.push(r.first_values[0]);
            returns.push(ood::discounted_return(w, self.gamma));
            reports.push(r);
        }
        let eval_loss = ood::mean_losses(&reports);
        let window_steps = (windows.iter().map(|w| w.len()).sum::<usize>() as f64 / windows.len().max(1) as f64).round() as usize;
        let train_loss = self.train_loss(transport, agent, dataset, view, windows.len() as u32, window_steps as u32);
        let ood_ratio = ood::ood_ratio(&eval_loss, &train_loss);
        let imagination = self.imagination(transport, agent, dataset, view);
        Ok(EvalReport {
            episodes: rets.len(),
            return_mean,
            return_std,
            length_mean: crate::episodes::mean_std(&lens).0,
            success_rate,
            eval_seconds: e.started.elapsed().as_secs_f64(),
            eval_loss,
            train_loss,
            ood_ratio,
            metric_episodes: windows.len(),
            window_steps,
            value: crate::episodes::mean_std(&values).0,
            mc_return: crate::episodes::mean_std(&returns).0,
            imagination,
        })
    }

    /// The imagination OOD ratio on one replay batch from `dataset`/`view` (no env interaction):
    /// at least 16 rows of at least 4H steps (3 starts a row), at least the training batch's shape;
    /// `None`, with a warning, when the view holds no such window yet.
    pub fn imagination(&mut self, transport: &Transport, agent: &Agent, dataset: &str, view: &View) -> Option<ImaginationReport> {
        let t0 = std::time::Instant::now();
        let shape = (self.info.batch_size.max(16), self.info.batch_length.max(4 * self.imag_length));
        let fetched = self.reference.fetch_rows(transport, dataset, view, BatchMode::Sample, shape, 0);
        let measured = match fetched {
            Ok(Some(f)) => crate::imagination::measure(agent, &f.batch).map_err(anyhow::Error::from),
            Ok(None) => return None,
            Err(e) => Err(anyhow::anyhow!("{e}")),
        };
        match measured {
            // The cost of a check: the batch's fetch as well as the measurement.
            Ok(r) => Some(ImaginationReport { seconds: t0.elapsed().as_secs_f64(), ..r }),
            Err(e) => {
                tracing::warn!(error = %e, dataset, %view, "no imagination OOD ratio");
                None
            }
        }
    }

    /// The world-model loss on `rows` training windows of `length` steps (none if the view holds
    /// no such window yet, with a warning: the OOD ratio is then missing from the line).
    fn train_loss(&mut self, transport: &Transport, agent: &Agent, dataset: &str, view: &View, rows: u32, length: u32) -> BTreeMap<String, f64> {
        if rows == 0 || length < 2 {
            return BTreeMap::new();
        }
        let fetched = self.reference.fetch_rows(transport, dataset, view, BatchMode::Sample, (rows, length), 0);
        match fetched {
            Ok(Some(f)) => match ood::report(agent, &f.batch) {
                Ok(r) => ood::mean_losses(&[r]),
                Err(e) => {
                    tracing::warn!(error = %e, "the world model failed on the training windows");
                    BTreeMap::new()
                }
            },
            Ok(None) => BTreeMap::new(),
            Err(e) => {
                tracing::warn!(error = %e, dataset, %view, rows, length, "no training windows for the OOD ratio");
                BTreeMap::new()
            }
        }
    }
}

impl EvalReport {
    /// The `eval` line of `metrics.jsonl` (keys in docs/ARCHITECTURE.md), without the
    /// collection counts and the trigger's decision, which the loop knows.
    pub fn line(&self, env_steps: u64, updates: u64, seconds: f64) -> EvalLine {
        let mut losses = BTreeMap::new();
        for (prefix, measured) in [("eval", &self.eval_loss), ("train", &self.train_loss)] {
            for (k, v) in measured {
                let key = match k.strip_prefix("loss/") {
                    Some("model") => format!("{prefix}_wm"),
                    Some(term) => format!("{prefix}_wm/{term}"),
                    None => format!("{prefix}_{k}"),
                };
                losses.insert(key, *v);
            }
        }
        EvalLine {
            env_steps,
            updates,
            episodes: self.episodes as u64,
            return_mean: self.return_mean,
            return_std: self.return_std,
            length_mean: self.length_mean,
            success_rate: self.success_rate,
            seconds,
            eval_seconds: self.eval_seconds,
            metric_episodes: self.metric_episodes as u64,
            window_steps: self.window_steps as u64,
            ood_ratio: self.ood_ratio,
            value: self.value,
            mc_return: self.mc_return,
            value_error: self.value - self.mc_return,
            collections: Collections::default(),
            imagination: self.imagination.as_ref().map(ImaginationReport::keys),
            decision: None,
            losses,
        }
    }
}
