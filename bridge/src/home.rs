//! `bridge listen`, the home half: on the host of the buffer-server and the learners, it stands in
//! for each remote actor. For actor `X` of a linked host it opens a process `actor-X` in the
//! experiment's shared memory, with X's step stream (the buffer-server and X's lease holders read
//! it as if X were here), a control client to the buffer-server (X's requests go through it, as
//! sent) and readers of the action streams of X's lease holders (their actions for X's leases go
//! down the link).
//!
//! A host is linked from its accepted hello until it is silent for the link timeout, a frame of it
//! goes missing, or it says hello again: then its stand-ins close, and the buffer-server ends their
//! leases once they stop polling (`buffer.lease_timeout_ms`). Nothing acknowledged is lost: a step
//! is acknowledged by the buffer-server only once stored, and the remote actor keeps every step
//! until then, to publish again when it registers anew.
use std::collections::HashMap;
use std::time::{Duration, Instant};

use proto::config::Config;
use proto::control::{self, ErrorCode, ErrorReply, Reply, Request};
use proto::names::{services, Namespace};
use proto::transport::{ControlClient, PendingReader, Stop, StreamOptions, StreamWriter, Transport, TransportError};
use proto::wire::{self, ActionView, PayloadKind};
use serde::{Deserialize, Serialize};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::query::{Query, Queryable};
use zenoh::sample::Sample;
use zenoh::Wait;

use crate::incoming::Incoming;
use crate::metrics::BridgeMetrics;
use crate::protocol::{self, Beat, FrameEnvelope, Hello, Keys, Welcome};
use crate::BridgeError;

/// Longest time a turn forwards frames before it looks at everything else.
pub(crate) const TURN_BUDGET: Duration = Duration::from_millis(5);
/// Longest a step passed to the stream of a stand-in without leases waits before the stream's
/// readers are woken. Waking them after every burst from the link (a burst is often one Zenoh
/// message, five image steps) cost the buffer-server a wake-up every few steps; the stream also
/// wakes its readers every `notify_every` frames by itself. A stand-in with live leases wakes its
/// readers after every burst: a lease holder acts on each step, and waits for it.
const WAKE_READERS_WITHIN: Duration = Duration::from_micros(500);
/// How long a forwarded control request may take at the buffer-server.
const SERVER_CALL_TIMEOUT: Duration = Duration::from_secs(10);

/// The home half's answer to a forwarded control request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ControlAnswer {
    /// The reply bytes for the actor (the buffer-server's, or the bridge's refusal in its form).
    Reply(Vec<u8>),
    /// No buffer-server is running here: the remote half lets its actors see that.
    NoServer(String),
    /// The request came on a link this half does not know (say hello again).
    NotLinked,
}

pub struct HomeOptions {
    pub listen: String,
    pub allow_any_address: bool,
    pub key: Option<String>,
    pub link_timeout: Duration,
}

/// A remote actor's stand-in.
struct Proxy {
    transport: Transport,
    writer: StreamWriter,
    /// Frames published since its readers were last woken.
    unflushed: bool,
    client: ControlClient,
    /// The actor's live leases (from its polls): lease id → holder.
    leases: HashMap<u64, String>,
    /// The holders' action streams, by learner.
    actions: HashMap<String, Incoming>,
}

/// A control request waiting for the frames sent before it.
struct Deferred {
    query: Query,
    host: String,
    /// Link epoch (8 bytes), frames sent before it (8 bytes), the request.
    bytes: Vec<u8>,
}

impl Deferred {
    /// The link epoch the request was sent in (None: too short to say).
    fn epoch(&self) -> Option<u64> {
        self.bytes.get(..8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
    }

    /// How many frames its host sent before it.
    fn after(&self) -> u64 {
        self.bytes.get(8..16).map_or(0, |b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
    }
}

/// One linked remote host (by its name, in [`Home::hosts`]).
struct Host {
    epoch: u64,
    last_beat: Instant,
    expected_up: u64,
    sent_down: u64,
    down: Publisher<'static>,
    proxies: HashMap<String, Proxy>,
}

pub struct Home {
    ns: Namespace,
    session: zenoh::Session,
    hello: Queryable<FifoChannelHandler<Query>>,
    control: Queryable<FifoChannelHandler<Query>>,
    up: Subscriber<FifoChannelHandler<Sample>>,
    beats: Subscriber<FifoChannelHandler<Sample>>,
    hosts: HashMap<String, Host>,
    /// Since when steps were passed on without their readers woken.
    unflushed_since: Option<Instant>,
    deferred: Vec<Deferred>,
    link_timeout: Duration,
    beater: protocol::Beater,
    pub metrics: BridgeMetrics,
    /// This process in the experiment's shared memory (`bridge-home`): it takes SIGINT/SIGTERM.
    own: Transport,
}

impl Home {
    pub fn open(config: &Config, opts: &HomeOptions, stop: Stop) -> Result<Self, BridgeError> {
        let ns = config.experiment.namespace();
        let own = Transport::open(&ns, "bridge-home")?.stopped_by(stop);
        let key_dir = std::env::temp_dir().join(format!("tandem-bridge-{}-{}", ns.as_str(), std::process::id()));
        std::fs::create_dir_all(&key_dir).map_err(|e| BridgeError::Zenoh(format!("cannot make {}: {e}", key_dir.display())))?;
        let session = crate::session::open_home(&opts.listen, opts.allow_any_address, opts.key.as_deref(), &key_dir, opts.link_timeout)?;
        let _ = std::fs::remove_dir_all(&key_dir);
        let any = Keys::any_host(&ns);
        // Hellos of every namespace: one of another experiment is refused with the reason.
        let hello = session.declare_queryable(Keys::any_namespace().key("hello")).wait().map_err(|e| BridgeError::zenoh("hello queryable", e))?;
        let control = session.declare_queryable(any.key("control")).wait().map_err(|e| BridgeError::zenoh("control queryable", e))?;
        let up = session.declare_subscriber(any.key("up")).wait().map_err(|e| BridgeError::zenoh("step subscriber", e))?;
        let beats = session.declare_subscriber(any.key("beat-b")).wait().map_err(|e| BridgeError::zenoh("beat subscriber", e))?;
        if opts.key.is_none() {
            tracing::warn!(listen = %opts.listen, "no --key-file: any host that reaches this address can link; pass --key-file to require the shared key");
        }
        tracing::info!(listen = %opts.listen, namespace = %ns, "bridge listening");
        let beater = protocol::Beater::start(session.clone());
        Ok(Self {
            ns,
            session,
            hello,
            control,
            up,
            beats,
            hosts: HashMap::new(),
            unflushed_since: None,
            deferred: Vec::new(),
            link_timeout: opts.link_timeout,
            beater,
            metrics: BridgeMetrics::new("home"),
            own,
        })
    }

    /// Serves until `stop`, SIGINT or SIGTERM.
    pub fn run(&mut self) -> Result<(), BridgeError> {
        while !self.own.termination_requested() {
            self.turn()?;
        }
        Ok(())
    }

    /// One turn: hellos, control, frames up, actions down, beats, silent hosts.
    pub fn turn(&mut self) -> Result<(), BridgeError> {
        let wait = self.unflushed_since.map_or(Duration::from_micros(500), |t| WAKE_READERS_WITHIN.saturating_sub(t.elapsed()));
        if let Ok(Some(sample)) = self.up.recv_timeout(wait) {
            self.step_up(&sample);
            // A bounded share of the turn: hellos, control and beats must not wait behind a
            // stream that never runs dry.
            let until = Instant::now() + TURN_BUDGET;
            while Instant::now() < until {
                let Ok(Some(sample)) = self.up.try_recv() else { break };
                self.step_up(&sample);
            }
            let overdue = self.unflushed_since.is_some_and(|t| t.elapsed() >= WAKE_READERS_WITHIN);
            self.wake_readers(!overdue);
        } else {
            self.wake_readers(false);
        }
        while let Ok(Some(q)) = self.hello.try_recv() {
            self.answer_hello(&q);
        }
        while let Ok(Some(q)) = self.control.try_recv() {
            self.take_control(q);
        }
        self.answer_deferred();
        self.actions_down();
        self.beat();
        Ok(())
    }

    /// Wakes the readers of the stand-ins' streams that got steps since they were last woken
    /// (with `only_leased`, of those with live leases only; the rest wait, see
    /// [`WAKE_READERS_WITHIN`]).
    fn wake_readers(&mut self, only_leased: bool) {
        let mut left = false;
        for p in self.hosts.values_mut().flat_map(|h| h.proxies.values_mut()).filter(|p| p.unflushed) {
            if only_leased && p.leases.is_empty() {
                left = true;
                continue;
            }
            p.writer.flush(&p.transport);
            p.unflushed = false;
        }
        if !left {
            self.unflushed_since = None;
        }
    }

    fn answer_hello(&mut self, q: &Query) {
        let key = q.key_expr().as_str().to_owned();
        let host_in_key = Keys::host_of(&key).unwrap_or("").to_owned();
        let bytes = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
        let answer = match protocol::decode::<Hello>(&bytes, "hello") {
            Err(e) => Welcome::Refused(e),
            Ok(hello) => match hello.refusal(&self.ns, &host_in_key) {
                Some(why) => Welcome::Refused(why),
                None => match self.link(&hello) {
                    Ok(()) => Welcome::Accepted { epoch: hello.epoch },
                    Err(e) => Welcome::Refused(e.to_string()),
                },
            },
        };
        if let Welcome::Refused(why) = &answer {
            self.metrics.refused_hellos.inc();
            tracing::warn!(host = %host_in_key, reason = %why, "refused a bridge peer");
        }
        if let Err(e) = q.reply(key, protocol::encode(&answer)).wait() {
            tracing::warn!(host = %host_in_key, error = %e, "could not answer a hello");
        }
    }

    fn link(&mut self, hello: &Hello) -> Result<(), BridgeError> {
        if self.hosts.remove(&hello.host).is_some() {
            tracing::warn!(host = %hello.host, "host said hello again: its earlier link and stand-ins are closed");
        }
        let keys = Keys::new(&self.ns, &hello.host);
        let down = self
            .session
            .declare_publisher(keys.key("down"))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| BridgeError::zenoh("action publisher", e))?;
        self.hosts
            .insert(hello.host.clone(), Host { epoch: hello.epoch, last_beat: Instant::now(), expected_up: 0, sent_down: 0, down, proxies: HashMap::new() });
        self.metrics.links.inc();
        self.metrics.linked.set(self.hosts.len() as i64);
        self.beat_linked();
        tracing::info!(host = %hello.host, epoch = hello.epoch, "host linked");
        Ok(())
    }

    /// Closes a host's link and its stand-ins.
    fn unlink(&mut self, host: &str, why: &str) {
        if self.hosts.remove(host).is_some() {
            self.metrics.links_lost.inc();
            self.metrics.linked.set(self.hosts.len() as i64);
            self.beat_linked();
            tracing::warn!(host, reason = why, "link lost: the host's stand-ins are closed; it links again with a new hello");
        }
    }
}

mod control_calls;
mod frames;
