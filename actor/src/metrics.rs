//! The actor's Prometheus metrics (`actor_<name>_<unit>[_total]`).
use prometheus::{Histogram, HistogramOpts, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry};
use proto::telemetry::metric_name;

pub struct ActorMetrics {
    pub registry: Registry,
    /// Steps published, all slots.
    pub steps: IntCounter,
    /// Episodes finished, all slots.
    pub episodes: IntCounter,
    /// Envs with a success criterion (Metaworld): steps that succeeded, and episodes in which
    /// one did.
    pub success_steps: IntCounter,
    pub successful_episodes: IntCounter,
    /// Env failures that ended an episode early.
    pub env_failures: IntCounter,
    /// Slots hosted.
    pub slots: IntGauge,
    /// Times the actor registered again after losing the buffer-server.
    pub reconnects: IntCounter,
    /// Steps published again after a reconnect (the server had not made them durable).
    pub resent: IntCounter,
    /// Time one publish waited (backpressure from a slow reader shows here).
    pub publish_wait: Histogram,
    /// Slots by lease state (label `state`: `idle`, `train`, `eval`).
    pub lease_slots: IntGaugeVec,
    /// Leases this actor served to the end, or gave up (label `end`: `done`, `action_timeout`,
    /// `revoked`).
    pub leases: IntCounterVec,
    /// Time a leased slot waited for its next action (since the step, or its last hold).
    pub action_wait: Histogram,
    /// Holds received: a lease holder kept a step waiting and restarted its action timeout.
    pub action_holds: IntCounter,
}

impl ActorMetrics {
    pub fn new() -> Self {
        let registry = Registry::new();
        let counter = |name: &str, unit: &str, help: &str| {
            let c = IntCounter::new(metric_name("actor", name, unit, true), help).expect("valid metric");
            registry.register(Box::new(c.clone())).expect("unique metric");
            c
        };
        let steps = counter("published", "steps", "Steps published on the step stream.");
        let episodes = counter("finished", "episodes", "Episodes finished.");
        let env_failures = counter("env_failure", "episodes", "Episodes cut short by an env failure.");
        let success_steps = counter("succeeded", "steps", "Steps whose env reported success (Metaworld's info[\"success\"]).");
        let successful_episodes = counter("successful", "episodes", "Finished episodes in which some step succeeded.");
        let reconnects = counter("reconnect", "", "Re-registrations after losing the buffer-server.");
        let resent = counter("resent", "steps", "Steps published again after a reconnect.");
        let action_holds = counter("action_hold", "", "Holds received: steps a lease holder kept waiting.");
        let slots = IntGauge::new(metric_name("actor", "hosted", "slots", false), "Env slots hosted.").expect("valid metric");
        registry.register(Box::new(slots.clone())).expect("unique metric");
        let publish_wait = Histogram::with_opts(
            HistogramOpts::new(metric_name("actor", "publish_wait", "seconds", false), "Time one step publish waited.")
                .buckets(prometheus::exponential_buckets(1e-6, 4.0, 12).expect("valid buckets")),
        )
        .expect("valid metric");
        registry.register(Box::new(publish_wait.clone())).expect("unique metric");
        let lease_slots =
            IntGaugeVec::new(Opts::new(metric_name("actor", "lease", "slots", false), "Slots by lease state."), &["state"]).expect("valid metric");
        registry.register(Box::new(lease_slots.clone())).expect("unique metric");
        let leases = IntCounterVec::new(Opts::new(metric_name("actor", "lease_end", "leases", true), "Leases ended, by how."), &["end"]).expect("valid metric");
        registry.register(Box::new(leases.clone())).expect("unique metric");
        let action_wait = Histogram::with_opts(
            HistogramOpts::new(metric_name("actor", "action_wait", "seconds", false), "Time a leased slot waited for its action.")
                .buckets(prometheus::exponential_buckets(1e-5, 4.0, 12).expect("valid buckets")),
        )
        .expect("valid metric");
        registry.register(Box::new(action_wait.clone())).expect("unique metric");
        Self {
            registry,
            steps,
            episodes,
            success_steps,
            successful_episodes,
            env_failures,
            slots,
            reconnects,
            resent,
            publish_wait,
            lease_slots,
            leases,
            action_wait,
            action_holds,
        }
    }
}

impl Default for ActorMetrics {
    fn default() -> Self {
        Self::new()
    }
}
