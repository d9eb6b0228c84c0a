//! The bridge's Prometheus metrics (`bridge_<name>_total`, label `half`: `home` or `remote`), and
//! the summary each half prints when it stops.
use prometheus::{IntCounter, IntGauge, Opts, Registry};
use proto::telemetry::metric_name;
use serde::Serialize;

pub struct BridgeMetrics {
    pub registry: Registry,
    /// Links made (hellos accepted).
    pub links: IntCounter,
    /// Links closed for silence, a lost frame or a vanished buffer-server.
    pub links_lost: IntCounter,
    /// Hellos refused (another version, namespace or host name).
    pub refused_hellos: IntCounter,
    pub steps_forwarded: IntCounter,
    pub actions_forwarded: IntCounter,
    pub control_calls: IntCounter,
    /// Frames dropped with a logged reason (malformed, of an unknown actor, of an old link).
    pub dropped_frames: IntCounter,
    /// Hosts linked now (home), or 1 while linked (remote).
    pub linked: IntGauge,
}

/// What a half counted, printed as JSON when it stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Summary {
    pub links: u64,
    pub links_lost: u64,
    pub refused_hellos: u64,
    pub steps_forwarded: u64,
    pub actions_forwarded: u64,
    pub control_calls: u64,
    pub dropped_frames: u64,
}

impl BridgeMetrics {
    pub fn new(half: &str) -> Self {
        let registry = Registry::new();
        let counter = |name: &str, help: &str| {
            let c = IntCounter::with_opts(Opts::new(metric_name("bridge", name, "", true), help).const_label("half", half)).expect("valid metric");
            registry.register(Box::new(c.clone())).expect("unique metric");
            c
        };
        let links = counter("links", "Links made (hellos accepted).");
        let links_lost = counter("links_lost", "Links closed for silence, a lost frame or a vanished buffer-server.");
        let refused_hellos = counter("refused_hellos", "Hellos refused (another version, namespace or host name).");
        let steps_forwarded = counter("steps_forwarded", "Step frames passed across the link.");
        let actions_forwarded = counter("actions_forwarded", "Action frames passed across the link.");
        let control_calls = counter("control_calls", "Actors' control requests carried.");
        let dropped_frames = counter("dropped_frames", "Frames dropped with a logged reason.");
        let linked =
            IntGauge::with_opts(Opts::new(metric_name("bridge", "linked", "", false), "Hosts linked now.").const_label("half", half)).expect("valid metric");
        registry.register(Box::new(linked.clone())).expect("unique metric");
        Self { registry, links, links_lost, refused_hellos, steps_forwarded, actions_forwarded, control_calls, dropped_frames, linked }
    }

    pub fn summary(&self) -> Summary {
        Summary {
            links: self.links.get(),
            links_lost: self.links_lost.get(),
            refused_hellos: self.refused_hellos.get(),
            steps_forwarded: self.steps_forwarded.get(),
            actions_forwarded: self.actions_forwarded.get(),
            control_calls: self.control_calls.get(),
            dropped_frames: self.dropped_frames.get(),
        }
    }
}
