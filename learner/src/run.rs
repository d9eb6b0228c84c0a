//! `learner run`: the learner's metrics and its summary; the regimes and their one training loop
//! are in `regime/`.
use prometheus::{Histogram, HistogramOpts, IntCounter, IntGauge, Registry};
use proto::control::{ActionSpec, ObsSpec};
use proto::telemetry::metric_name;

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

pub use proto::files::RunSummary;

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
