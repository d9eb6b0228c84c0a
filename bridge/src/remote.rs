//! `bridge connect`, the remote half: on the actors' host, it stands in for the buffer-server and
//! for the lease holders. While linked it is the process `buffer-server` of the experiment's shared
//! memory here: it serves the actors' control requests (each sent home and answered with the home
//! buffer-server's reply) and reads their step streams (each frame sent home). For each lease
//! holder it is the process `learner-<id>`: it publishes the holder's actions that come down the
//! link, and reads the leased actor's steps as the holder would, so the actor starts the lease.
//!
//! Two states: **down** (no session, or no accepted hello; nothing of the stand-ins exists, so an
//! actor here sees no buffer-server and waits for one, as after a server crash) and **linked**.
//! The link goes down when the home half is silent for the link timeout, when it says it does not
//! know this link, when a frame from home goes missing, or when the home buffer-server is gone.
//! Then the stand-ins close, and the actors register again once the link is back and publish every
//! step the buffer-server had not acknowledged: none is lost, none stored twice.
use std::collections::HashMap;
use std::time::{Duration, Instant};

use proto::config::Config;
use proto::control::{self, Reply, Request};
use proto::names::{services, Namespace};
use proto::transport::{ControlCall, ControlServer, PendingReader, Stop, StreamOptions, StreamWriter, Transport};
use proto::wire::PayloadKind;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::sample::Sample;
use zenoh::Wait;

use crate::home::ControlAnswer;
use crate::incoming::Incoming;
use crate::metrics::BridgeMetrics;
use crate::protocol::{self, Beat, FrameEnvelope, Hello, Keys, Welcome};
use crate::BridgeError;

/// How long a forwarded control request waits for the home half's answer.
const CONTROL_WAIT: Duration = Duration::from_secs(15);
/// Pause between attempts to link.
const RELINK_EVERY: Duration = Duration::from_millis(500);

pub struct RemoteOptions {
    pub connect: String,
    pub host: String,
    pub key: Option<String>,
    pub link_timeout: Duration,
    /// Give up when no link was made for this long (from the start, or since the link was lost).
    pub give_up_after: Duration,
}

/// A lease holder's stand-in: its action stream, and its readers of the leased actors' steps.
struct Holder {
    transport: Transport,
    writer: StreamWriter,
    steps: HashMap<String, Incoming>,
}

/// An actor's request on its way home.
struct Pending {
    call: ControlCall,
    request: Option<Request>,
    answers: FifoChannelHandler<zenoh::query::Reply>,
}

/// Everything that exists while linked.
struct Linked {
    session: zenoh::Session,
    keys: Keys,
    epoch: u64,
    last_beat: Instant,
    /// Last: stopped before the session closes.
    _beater: protocol::Beater,
    sent_up: u64,
    expected_down: u64,
    up: Publisher<'static>,
    down: Subscriber<FifoChannelHandler<Sample>>,
    beats: Subscriber<FifoChannelHandler<Sample>>,
    /// The buffer-server's stand-in.
    server: Transport,
    control: ControlServer,
    steps: HashMap<String, Incoming>,
    holders: HashMap<String, Holder>,
    pending: Vec<Pending>,
}

enum State {
    Down { since: Instant, next_try: Instant },
    Linked(Box<Linked>),
}

pub struct Remote {
    ns: Namespace,
    opts: RemoteOptions,
    state: State,
    own: Transport,
    pub metrics: BridgeMetrics,
}

impl Remote {
    pub fn new(config: &Config, opts: RemoteOptions, stop: Stop) -> Result<Self, BridgeError> {
        proto::names::check_name("host", &opts.host).map_err(BridgeError::Refused)?;
        let ns = config.experiment.namespace();
        let own = Transport::open(&ns, &format!("bridge-{}", opts.host))?.stopped_by(stop);
        let now = Instant::now();
        Ok(Self { ns, opts, state: State::Down { since: now, next_try: now }, own, metrics: BridgeMetrics::new("remote") })
    }

    /// This host's name in the link.
    pub fn host(&self) -> &str {
        &self.opts.host
    }

    /// Runs until stopped, or until no link could be made for `give_up_after`.
    pub fn run(&mut self) -> Result<(), BridgeError> {
        while !self.own.termination_requested() {
            self.turn()?;
        }
        Ok(())
    }

    pub fn turn(&mut self) -> Result<(), BridgeError> {
        match &mut self.state {
            State::Down { since, next_try } => {
                let (since, next_try) = (*since, *next_try);
                if since.elapsed() > self.opts.give_up_after {
                    return Err(BridgeError::NoLink { endpoint: self.opts.connect.clone(), waited: self.opts.give_up_after });
                }
                if Instant::now() < next_try {
                    std::thread::sleep(Duration::from_millis(20));
                    return Ok(());
                }
                match self.try_link() {
                    Ok(linked) => {
                        self.metrics.links.inc();
                        self.metrics.linked.set(1);
                        tracing::info!(home = %self.opts.connect, epoch = linked.epoch, "linked: standing in for the buffer-server here");
                        self.state = State::Linked(Box::new(linked));
                    }
                    Err(BridgeError::Refused(why)) => return Err(BridgeError::Refused(why)),
                    Err(e) => {
                        tracing::warn!(home = %self.opts.connect, error = %e, "no link yet; trying again");
                        self.state = State::Down { since, next_try: Instant::now() + RELINK_EVERY };
                    }
                }
                Ok(())
            }
            State::Linked(linked) => {
                if let Err(why) = linked.turn(&self.metrics, self.opts.link_timeout) {
                    self.metrics.links_lost.inc();
                    self.metrics.linked.set(0);
                    tracing::warn!(home = %self.opts.connect, reason = %why, "link lost: the stand-ins here are closed until it is back");
                    let now = Instant::now();
                    let State::Linked(linked) = std::mem::replace(&mut self.state, State::Down { since: now, next_try: now + RELINK_EVERY }) else {
                        unreachable!()
                    };
                    let _ = linked.session.close().wait();
                }
                Ok(())
            }
        }
    }

    /// Opens a session, says hello, and opens the stand-ins once welcomed.
    fn try_link(&mut self) -> Result<Linked, BridgeError> {
        let session = crate::session::open_remote(&self.opts.connect, self.opts.key.as_deref(), self.opts.link_timeout)?;
        let keys = Keys::new(&self.ns, &self.opts.host);
        let epoch = proto::transport::random_u64() | 1;
        let hello = Hello::new(&self.ns, &self.opts.host, epoch);
        let answers = session
            .get(keys.key("hello"))
            .payload(protocol::encode(&hello))
            .timeout(Duration::from_secs(3))
            .wait()
            .map_err(|e| BridgeError::zenoh("hello", e))?;
        let reply = answers
            .recv_timeout(Duration::from_secs(4))
            .ok()
            .flatten()
            .ok_or_else(|| BridgeError::Zenoh("no answer to hello (is `bridge listen` of this namespace running there?)".into()))?;
        let sample = reply.result().map_err(|e| BridgeError::zenoh("hello refused", format!("{:?}", e.payload().to_bytes())))?;
        match protocol::decode::<Welcome>(&sample.payload().to_bytes(), "welcome").map_err(BridgeError::Zenoh)? {
            Welcome::Accepted { epoch: e } if e == epoch => {}
            Welcome::Accepted { .. } => return Err(BridgeError::Zenoh("a welcome of another link".into())),
            Welcome::Refused(why) => return Err(BridgeError::Refused(format!("the home bridge at {} refused this host: {why}", self.opts.connect))),
        }
        let up = session
            .declare_publisher(keys.key("up"))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| BridgeError::zenoh("step publisher", e))?;
        let down = session.declare_subscriber(keys.key("down")).wait().map_err(|e| BridgeError::zenoh("action subscriber", e))?;
        let beats = session.declare_subscriber(keys.key("beat-a")).wait().map_err(|e| BridgeError::zenoh("beat subscriber", e))?;
        let server = Transport::open_leaving_signals(&self.ns, services::BUFFER_SERVER_PROCESS)?;
        let control = ControlServer::create(&server, &self.ns.service(services::BUFFER_CONTROL))?;
        let beater = protocol::Beater::start(session.clone());
        beater.set(vec![(keys.key("beat-b"), epoch)]);
        let now = Instant::now();
        Ok(Linked {
            session,
            keys,
            epoch,
            last_beat: now,
            _beater: beater,
            sent_up: 0,
            expected_down: 0,
            up,
            down,
            beats,
            server,
            control,
            steps: HashMap::new(),
            holders: HashMap::new(),
            pending: Vec::new(),
        })
    }
}

impl Linked {
    /// One turn while linked; `Err(why)` ends the link.
    fn turn(&mut self, metrics: &BridgeMetrics, link_timeout: Duration) -> Result<(), String> {
        self.server.wait(Duration::from_micros(300)).map_err(|e| e.to_string())?;
        self.requests(metrics)?;
        self.answers()?;
        self.steps_up(metrics)?;
        self.actions_down(metrics)?;
        self.holders_read()?;
        self.beat(link_timeout)
    }

    /// Actors' control requests: each sent home.
    fn requests(&mut self, metrics: &BridgeMetrics) -> Result<(), String> {
        while let Some(call) = self.control.try_recv().map_err(|e| e.to_string())? {
            let Some(body) = call.body() else { continue };
            let request = control::decode::<Request>(body).ok().map(|e| e.body);
            // What the actor published before it asked goes home first, and home answers only
            // once it has passed those frames on (an unregistration counts on it).
            if let Some(actor) = request.as_ref().and_then(requester) {
                self.forward_steps(&actor, None, metrics)?;
            }
            let mut payload = self.epoch.to_le_bytes().to_vec();
            payload.extend_from_slice(&self.sent_up.to_le_bytes());
            payload.extend_from_slice(body);
            let answers =
                self.session.get(self.keys.key("control")).payload(payload).timeout(CONTROL_WAIT).wait().map_err(|e| format!("sending a request home: {e}"))?;
            metrics.control_calls.inc();
            self.pending.push(Pending { call, request, answers });
        }
        Ok(())
    }

    /// Answers from home: to the actors, after what they ask of the stand-ins.
    fn answers(&mut self) -> Result<(), String> {
        let mut i = 0;
        while i < self.pending.len() {
            let reply = match self.pending[i].answers.try_recv() {
                Ok(None) => {
                    i += 1;
                    continue;
                }
                Ok(Some(reply)) => reply,
                Err(_) => return Err("a request sent home got no answer".into()),
            };
            let p = self.pending.swap_remove(i);
            let sample = reply.result().map_err(|_| "home could not answer a request".to_owned())?;
            match protocol::decode::<ControlAnswer>(&sample.payload().to_bytes(), "control answer")? {
                ControlAnswer::Reply(bytes) => {
                    self.before_reply(p.request.as_ref(), &bytes)?;
                    p.call.reply(&self.server, &bytes).map_err(|e| e.to_string())?;
                }
                ControlAnswer::NoServer(why) => return Err(format!("the home buffer-server does not answer ({why})")),
                ControlAnswer::NotLinked => return Err("home does not know this link".into()),
            }
        }
        Ok(())
    }

    /// What a reply asks of the stand-ins before the actor reads it: a registered actor's steps
    /// are read (the actor waits for its reader), a lease holder's stand-in exists before the
    /// actor looks for its actions.
    fn before_reply(&mut self, request: Option<&Request>, reply: &[u8]) -> Result<(), String> {
        let ns = self.server.namespace().clone();
        match (request, control::decode::<Reply>(reply).map(|e| e.body)) {
            (_, Ok(Reply::Registered { actor, .. })) => {
                let service = ns.service(&services::actor_steps(&actor));
                let pending =
                    PendingReader::start(&self.server, &service, &services::actor_process(&actor), &StreamOptions::default(), Duration::from_secs(30))
                        .map_err(|e| e.to_string())?;
                self.steps.insert(actor, Incoming::Connecting(pending));
            }
            (Some(Request::ActorPoll { actor }), Ok(Reply::Assignments { leases, .. })) => {
                for a in &leases {
                    let holder = Holder::get_or_open(&mut self.holders, &ns, &a.learner)?;
                    if !holder.steps.contains_key(actor) {
                        let service = ns.service(&services::actor_steps(actor));
                        let pending = PendingReader::start(
                            &holder.transport,
                            &service,
                            &services::actor_process(actor),
                            &StreamOptions::default(),
                            Duration::from_secs(30),
                        )
                        .map_err(|e| e.to_string())?;
                        holder.steps.insert(actor.clone(), Incoming::Connecting(pending));
                    }
                }
            }
            _ => {}
        }
        Ok(())
    }

    /// The actors' steps: each frame home, numbered (a bounded share of the turn per actor).
    fn steps_up(&mut self, metrics: &BridgeMetrics) -> Result<(), String> {
        let actors: Vec<String> = self.steps.keys().cloned().collect();
        for actor in actors {
            self.forward_steps(&actor, Some(Instant::now() + crate::home::TURN_BUDGET), metrics)?;
        }
        Ok(())
    }

    /// Sends home the waiting frames of `actor`'s step stream, until `until` if given. A stream
    /// that fails is dropped (logged); `Err` only when the link fails.
    fn forward_steps(&mut self, actor: &str, until: Option<Instant>, metrics: &BridgeMetrics) -> Result<(), String> {
        let Some(stream) = self.steps.get_mut(actor) else { return Ok(()) };
        let mut failed = stream.advance(&self.server).err();
        let mut batch = protocol::Batch::default();
        while failed.is_none() && until.is_none_or(|u| Instant::now() < u) {
            let frame = match stream.try_recv() {
                Ok(Some(f)) => f,
                Ok(None) => break,
                Err(e) => {
                    failed = Some(e);
                    break;
                }
            };
            let envelope = FrameEnvelope { epoch: self.epoch, n: self.sent_up, actor, learner: "", header: *frame.header(), payload: frame.payload() };
            if let Some(full) = batch.push(&envelope) {
                self.up.put(full).wait().map_err(|e| format!("sending steps home: {e}"))?;
            }
            self.sent_up += 1;
            metrics.steps_forwarded.inc();
        }
        if !batch.is_empty() {
            self.up.put(batch.take()).wait().map_err(|e| format!("sending steps home: {e}"))?;
        }
        if let Some(e) = failed {
            tracing::warn!(actor, error = %e, "lost an actor's step stream");
            self.steps.remove(actor);
        }
        Ok(())
    }

    /// Actions from home: into their holder's stand-in stream, in order.
    fn actions_down(&mut self, metrics: &BridgeMetrics) -> Result<(), String> {
        let ns = self.server.namespace().clone();
        let mut touched = Vec::new();
        while let Ok(Some(sample)) = self.down.try_recv() {
            let bytes = sample.payload().to_bytes();
            for frame in protocol::frames(&bytes) {
                let frame = match frame {
                    Ok(f) => f,
                    Err(why) => {
                        metrics.dropped_frames.inc();
                        tracing::warn!(reason = %why, "dropped a frame from home");
                        break;
                    }
                };
                if frame.epoch != self.epoch {
                    metrics.dropped_frames.inc();
                    break;
                }
                if frame.n != self.expected_down {
                    return Err(format!("action {} came where {} was due: frames were lost in the link", frame.n, self.expected_down));
                }
                self.expected_down += 1;
                if !proto::names::valid_name(frame.learner) || !matches!(frame.header.validate(frame.payload.len()), Ok(PayloadKind::Action)) {
                    metrics.dropped_frames.inc();
                    tracing::warn!(learner = frame.learner, "dropped a frame from home that is not an action of a valid learner");
                    continue;
                }
                let holder = Holder::get_or_open(&mut self.holders, &ns, frame.learner)?;
                match holder.writer.publish(&holder.transport, PayloadKind::Action, frame.header.seq, frame.payload) {
                    Ok(_) => metrics.actions_forwarded.inc(),
                    // An actor that stopped reading: its lease ends by its own timeout, the link stays.
                    Err(e) => tracing::warn!(learner = frame.learner, error = %e, "could not hand an action to the actors here"),
                }
                if !touched.contains(&frame.learner.to_owned()) {
                    touched.push(frame.learner.to_owned());
                }
            }
        }
        for l in touched {
            if let Some(h) = self.holders.get_mut(&l) {
                h.writer.flush(&h.transport);
            }
        }
        Ok(())
    }

    /// The holders' stand-ins: readers join their action streams; their copies of the steps are
    /// read and dropped (the home half's holder gets the steps through the buffer-server's copy).
    fn holders_read(&mut self) -> Result<(), String> {
        for h in self.holders.values_mut() {
            h.writer.accept_readers(&h.transport).map_err(|e| e.to_string())?;
            let mut broken = Vec::new();
            for (actor, stream) in h.steps.iter_mut() {
                let ok = stream.advance(&h.transport).and_then(|ready| {
                    while ready && stream.try_recv()?.is_some() {}
                    Ok(())
                });
                if ok.is_err() {
                    broken.push(actor.clone());
                }
            }
            for a in broken {
                h.steps.remove(&a);
            }
        }
        Ok(())
    }

    fn beat(&mut self, link_timeout: Duration) -> Result<(), String> {
        while let Ok(Some(sample)) = self.beats.try_recv() {
            let beat = protocol::decode::<Beat>(&sample.payload().to_bytes(), "beat")?;
            if beat.epoch != self.epoch {
                return Err("home no longer knows this link".into());
            }
            self.last_beat = Instant::now();
        }
        let now = Instant::now();
        if now.duration_since(self.last_beat) > link_timeout {
            return Err(format!("no beat from home for {link_timeout:?}"));
        }
        Ok(())
    }
}

/// The actor a request is from, where it names one.
fn requester(request: &Request) -> Option<String> {
    match request {
        Request::RegisterActor(r) => Some(r.actor.clone()),
        Request::UnregisterActor { actor, .. } | Request::Acknowledged { actor } | Request::ActorPoll { actor } => Some(actor.clone()),
        _ => None,
    }
}

impl Holder {
    /// `learner`'s stand-in, opened the first time it is needed.
    fn get_or_open<'h>(holders: &'h mut HashMap<String, Holder>, ns: &Namespace, learner: &str) -> Result<&'h mut Holder, String> {
        if !holders.contains_key(learner) {
            let transport = Transport::open_leaving_signals(ns, &services::learner_process(learner)).map_err(|e| e.to_string())?;
            let writer =
                StreamWriter::create(&transport, &ns.service(&services::learner_actions(learner)), StreamOptions::for_actions()).map_err(|e| e.to_string())?;
            holders.insert(learner.to_owned(), Holder { transport, writer, steps: HashMap::new() });
        }
        Ok(holders.get_mut(learner).expect("inserted above"))
    }
}
