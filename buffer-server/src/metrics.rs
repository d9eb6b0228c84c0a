//! The buffer-server's Prometheus metrics (`buffer_server_<name>_<unit>[_total]`).
use prometheus::{IntCounter, IntGauge, Registry};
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
        Self { registry, received, acknowledged, gaps, duplicates, invalid, eval_skipped, control_errors, actors }
    }
}

impl Default for BufferMetrics {
    fn default() -> Self {
        Self::new()
    }
}
