//! The buffer-server's Prometheus metrics (`buffer_server_<name>_<unit>[_total]`).
use prometheus::{Histogram, HistogramOpts, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry};
use proto::telemetry::metric_name;

pub struct BufferMetrics {
    pub registry: Registry,
    /// Valid step records received from actors.
    pub received: IntCounter,
    /// Steps written and (by the fsync policy) durable: what the server acknowledges.
    pub acknowledged: IntCounter,
    /// Steps missing in a slot's sequence.
    pub gaps: IntCounter,
    /// Steps received twice (dropped).
    pub duplicates: IntCounter,
    /// Records that failed validation (dropped).
    pub invalid: IntCounter,
    /// Eval-mode steps seen and not stored.
    pub eval_skipped: IntCounter,
    /// Control requests that could not be served (malformed, unknown names, …).
    pub control_errors: IntCounter,
    /// Actors currently registered.
    pub actors: IntGauge,
    /// Steps stored per dataset (label `dataset`).
    pub dataset_steps: IntGaugeVec,
    /// Batches recorded per recording (label `recording`).
    pub recording_batches: IntGaugeVec,
    /// Batches served (sampled, recorded or replayed).
    pub batches: IntCounter,
    /// Time from a batch request's turn to the batch being in the learner's stream.
    pub batch_seconds: Histogram,
    /// Batch requests answered `Timeout` (the limiter or an unrecorded replay made them wait).
    pub batch_not_ready: IntCounter,
    /// Leased slots now, by mode (label `mode`: `train` or `eval`).
    pub leases_held: IntGaugeVec,
    /// Leases granted.
    pub lease_grants: IntCounter,
    /// Lease requests refused for lack of free slots (the learner asks again).
    pub lease_refusals: IntCounter,
    /// Leases ended, by reason (label `reason`: `released`, `holder_silent`, `actor_gone`).
    pub lease_ends: IntCounterVec,
}

impl BufferMetrics {
    pub fn new() -> Self {
        let registry = Registry::new();
        let counter = |name: &str, unit: &str, help: &str| {
            let c = IntCounter::new(metric_name("buffer-server", name, unit, true), help).expect("valid metric");
            registry.register(Box::new(c.clone())).expect("unique metric");
            c
        };
        let received = counter("received", "steps", "Valid step records received.");
        let acknowledged = counter("acknowledged", "steps", "Steps stored durably.");
        let gaps = counter("gap", "steps", "Steps missing from a slot's sequence.");
        let duplicates = counter("duplicate", "steps", "Steps received twice and dropped.");
        let invalid = counter("invalid", "records", "Records that failed validation.");
        let eval_skipped = counter("eval_skipped", "steps", "Eval-mode steps not stored.");
        let control_errors = counter("control_error", "requests", "Control requests answered with an error.");
        let actors = IntGauge::new(metric_name("buffer-server", "registered", "actors", false), "Actors registered.").expect("valid metric");
        registry.register(Box::new(actors.clone())).expect("unique metric");
        let gauge_vec = |name: &str, unit: &str, help: &str, label: &str| {
            let g = IntGaugeVec::new(Opts::new(metric_name("buffer-server", name, unit, false), help), &[label]).expect("valid metric");
            registry.register(Box::new(g.clone())).expect("unique metric");
            g
        };
        let dataset_steps = gauge_vec("dataset", "steps", "Steps stored per dataset.", "dataset");
        let recording_batches = gauge_vec("recording", "batches", "Batches recorded per recording.", "recording");
        let batches = counter("served", "batches", "Batches served to learners.");
        let batch_seconds = Histogram::with_opts(
            HistogramOpts::new(metric_name("buffer-server", "batch", "seconds", false), "Time to cut and deliver one batch.")
                .buckets(prometheus::exponential_buckets(1e-4, 2.0, 14).expect("valid buckets")),
        )
        .expect("valid metric");
        registry.register(Box::new(batch_seconds.clone())).expect("unique metric");
        let leases_held = gauge_vec("leased", "slots", "Actor slots leased now, by mode.", "mode");
        let batch_not_ready = counter("batch_not_ready", "requests", "Batch requests answered Timeout (not ready yet).");
        let lease_grants = counter("lease_grant", "leases", "Leases granted.");
        let lease_refusals = counter("lease_refusal", "requests", "Lease requests refused for lack of free slots.");
        let lease_ends = IntCounterVec::new(Opts::new(metric_name("buffer-server", "lease_end", "leases", true), "Leases ended, by reason."), &["reason"])
            .expect("valid metric");
        registry.register(Box::new(lease_ends.clone())).expect("unique metric");
        Self {
            registry,
            received,
            acknowledged,
            gaps,
            duplicates,
            invalid,
            eval_skipped,
            control_errors,
            actors,
            dataset_steps,
            recording_batches,
            batches,
            batch_seconds,
            batch_not_ready,
            leases_held,
            lease_grants,
            lease_refusals,
            lease_ends,
        }
    }
}

impl Default for BufferMetrics {
    fn default() -> Self {
        Self::new()
    }
}
