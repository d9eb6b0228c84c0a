//! `learner run`: the learner's metrics and its summary; the regimes and their one training loop
//! are in `regime/`.
use prometheus::{Histogram, HistogramOpts, IntCounter, IntGauge, Registry};
use proto::control::{ActionSpec, ObsSpec};
use proto::regime::Regime;
use proto::telemetry::metric_name;
use serde::Serialize;

use crate::nets::{ActSpace, ObsSpace};

/// The learner's Prometheus metrics (`learner_<name>_<unit>[_total]`).
pub struct LearnerMetrics {
    pub registry: Registry,
    pub env_steps: IntCounter,
    pub updates: IntCounter,
    pub episodes: IntCounter,
    pub eval_return: prometheus::Gauge,
    /// The last evaluation's success rate (envs that define success; stays unset elsewhere).
    pub eval_success_rate: prometheus::Gauge,
    pub leased_slots: IntGauge,
    pub train_seconds: Histogram,
    pub fetch_seconds: Histogram,
    pub policy_seconds: Histogram,
}

impl LearnerMetrics {
    pub fn new() -> Self {
        let registry = Registry::new();
        let counter = |name: &str, unit: &str, help: &str| {
            let c = IntCounter::new(metric_name("learner", name, unit, true), help).expect("valid metric");
            registry.register(Box::new(c.clone())).expect("unique metric");
            c
        };
        let histogram = |name: &str, help: &str| {
            let h = Histogram::with_opts(
                HistogramOpts::new(metric_name("learner", name, "seconds", false), help)
                    .buckets(prometheus::exponential_buckets(1e-4, 2.0, 18).expect("valid buckets")),
            )
            .expect("valid metric");
            registry.register(Box::new(h.clone())).expect("unique metric");
            h
        };
        let eval_return =
            prometheus::Gauge::new(metric_name("learner", "eval_return", "", false), "Mean return of the last evaluation.").expect("valid metric");
        registry.register(Box::new(eval_return.clone())).expect("unique metric");
        let eval_success_rate = prometheus::Gauge::new(
            metric_name("learner", "eval_success_rate", "", false),
            "Share of the last evaluation's episodes with a successful step (Metaworld).",
        )
        .expect("valid metric");
        registry.register(Box::new(eval_success_rate.clone())).expect("unique metric");
        let leased_slots = IntGauge::new(metric_name("learner", "leased", "slots", false), "Actor slots leased now.").expect("valid metric");
        registry.register(Box::new(leased_slots.clone())).expect("unique metric");
        Self {
            env_steps: counter("env", "steps", "Env steps: received under the train lease (Active), virtual (offline regimes)."),
            updates: counter("update", "", "Train steps (updates) done."),
            episodes: counter("train_episode", "episodes", "Training episodes finished."),
            eval_return,
            eval_success_rate,
            leased_slots,
            train_seconds: histogram("update", "Time of one update."),
            fetch_seconds: histogram("batch_fetch", "Time to fetch one batch into tensors."),
            policy_seconds: histogram("policy", "Time of one batched policy call."),
            registry,
        }
    }
}

impl Default for LearnerMetrics {
    fn default() -> Self {
        Self::new()
    }
}

/// What `learner run` prints when it stops.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub learner: String,
    pub regime: Regime,
    pub env: String,
    /// The dataset its batches came from.
    pub dataset: String,
    pub seed: u64,
    /// Env steps: received (Active) or virtual (offline regimes).
    pub env_steps: u64,
    pub updates: u64,
    pub train_episodes: u64,
    /// (env steps, mean return) of every evaluation of this run.
    pub evals: Vec<(u64, f64)>,
    /// Mean return of the evaluation at `--max-env-steps`, if it ran.
    pub final_eval: Option<f64>,
    pub train_return_mean_last_20: f64,
    pub running_hash: String,
    /// Collections of its own data (Passive with `--interact`) and the steps they stored.
    pub collections: u64,
    pub self_generated_steps: u64,
    /// The env actions of those collections (stored steps less episode starts).
    pub self_generated_actions: u64,
    pub resumed: bool,
    pub seconds: f64,
    /// True only when the run reached its end (its budget and the last evaluation); a stop by a
    /// signal or an error writes `false`. Offline learners take their budget from an Active's
    /// summary only when this is true, so a summary left by an interrupted Active is never a budget.
    pub finished: bool,
}

/// Maps the env's specs onto the agent's spaces.
pub fn spaces(obs: &ObsSpec, action: &ActionSpec) -> (ObsSpace, ActSpace) {
    let obs = match *obs {
        ObsSpec::Image { height, width, channels } => ObsSpace { image: Some((height as i64, width as i64, channels as i64)), vector: None },
        ObsSpec::Vector { dim } => ObsSpace { image: None, vector: Some(dim as i64) },
    };
    let act = match *action {
        ActionSpec::Discrete { n } => ActSpace::Discrete(n as i64),
        ActionSpec::Continuous { dim, .. } => ActSpace::Continuous(dim as i64),
    };
    (obs, act)
}
