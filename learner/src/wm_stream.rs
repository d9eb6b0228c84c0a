//! The world model a `tandem_same_wm` learner shares with its Active (paper Alg. 2, "Copy
//! M = M_A^i"): the Active publishes its world-model weights over shared memory once its readers
//! are connected (the weights after the updates done so far) and after every update; before its
//! own update `i` the Tandem_sameWM takes the weights the Active had before its update `i`, and
//! trains only its actor-critic on the same batch `i`.
//!
//! Frame (`PayloadKind::WorldModel`, `seq` = updates done): the layout hash (u64 LE: every
//! world-model variable's name and shape, in name order), the update count (u64 LE), then each
//! variable's f32 data in name order. Back-pressure: each reader holds at most two frames, so the
//! Active waits for a slower twin (keeping its leased env steps alive meanwhile) and no update is
//! skipped; a twin that has not read for [`GIVE_UP`] (stopped, hung) is given up on: the Active
//! trains on and says so, the twin then stops with an error naming the update it missed.
//!
//! Resume: a twin checkpoints every [`TWIN_CHECKPOINT_EVERY`] updates, and the Active keeps its
//! last [`KEEP`] frames. When a twin is killed its reader vanishes (its node is cleaned up after a
//! stall); the Active then trains no further until as many readers have said hello again (or
//! [`GIVE_UP`] passed), and resends the kept frames. The restarted twin, back at its checkpoint
//! `k`, skips the frames before `k`: the Active is at most two frames past the twin's progress
//! (back-pressure), and the twin's complete checkpoint at most two cadences behind it (one if the
//! kill cut a save short), so the frame of update `k` is among the kept ones.
use std::collections::VecDeque;
use std::time::{Duration, Instant};

use anyhow::Context;
use proto::names::services;
use proto::transport::{StreamOptions, StreamReader, StreamWriter, Transport, TransportError};
use proto::wire::PayloadKind;
use tch::{Device, Kind, Tensor};

use crate::agent::Agent;
use crate::folder::Folder;

/// How long the Active waits on a twin that does not read before it gives up on the stream
/// (longer than any evaluation of the twin, during which it reads no frames).
pub const GIVE_UP: Duration = Duration::from_secs(600);
const PREFIX: usize = 16;
/// How long a follower waits for the Active's stream to appear (as long as a learner waits for
/// slots when it leases).
const PUBLISHER_WAIT: Duration = Duration::from_secs(120);
/// A Tandem_sameWM checkpoints at least this often (in updates), so a restarted twin finds the
/// frame it resumes from among the Active's kept ones.
pub const TWIN_CHECKPOINT_EVERY: u64 = 10;
/// Frames the Active keeps for twins that restart: two checkpoint cadences, the two frames in
/// flight and the current one, plus one. (`size12m`: 24 × 39 MB of host memory.)
pub const KEEP: usize = 2 * TWIN_CHECKPOINT_EVERY as usize + 4;

/// Names and shapes of the world model's variables, and their hash.
struct Layout {
    shapes: Vec<(String, Vec<i64>)>,
    hash: u64,
    /// f32 data bytes of all variables together.
    bytes: usize,
}

impl Layout {
    fn of(agent: &Agent) -> anyhow::Result<Self> {
        let mut hash = proto::wire::HASH_START;
        let mut bytes = 0;
        let mut shapes = Vec::new();
        for (name, t) in agent.world_model_variables() {
            anyhow::ensure!(t.kind() == Kind::Float, "world-model variable {name} is {:?}; the stream carries f32", t.kind());
            let size = t.size();
            hash = proto::wire::batch_hash(hash, name.as_bytes());
            for d in &size {
                hash = proto::wire::batch_hash(hash, &d.to_le_bytes());
            }
            bytes += 4 * size.iter().product::<i64>() as usize;
            shapes.push((name, size));
        }
        anyhow::ensure!(!shapes.is_empty(), "the agent has no world-model variables");
        Ok(Self { shapes, hash, bytes })
    }
}

fn service(transport: &Transport, active: &str) -> String {
    transport.namespace().service(&services::learner_world_model(active))
}

/// The Active's side: the stream and the readers it waits for.
pub struct WmPublisher {
    writer: Option<StreamWriter>,
    layout: Layout,
    readers: usize,
    ready: bool,
    waiting_since: Instant,
    /// The last [`KEEP`] frames (oldest first), resent to twins that restart.
    kept: VecDeque<Vec<u8>>,
    /// Readers that vanished (killed twins) and have not said hello again, since when.
    lost: Option<(usize, Instant)>,
}

impl WmPublisher {
    pub fn create(transport: &Transport, learner: &str, readers: u32, agent: &Agent) -> anyhow::Result<Self> {
        let layout = Layout::of(agent)?;
        let mut writer = StreamWriter::create(transport, &service(transport, learner), StreamOptions::for_world_models())?;
        writer.accept_only_when_asked();
        tracing::info!(
            readers,
            bytes_per_update = layout.bytes + PREFIX,
            variables = layout.shapes.len(),
            "streaming the world model to tandem_same_wm learners"
        );
        Ok(Self { writer: Some(writer), layout, readers: readers as usize, ready: false, waiting_since: Instant::now(), kept: VecDeque::new(), lost: None })
    }

    /// Bytes of one frame: what each update adds to shared memory traffic per reader.
    pub fn frame_bytes(&self) -> usize {
        self.layout.bytes + PREFIX
    }

    /// Whether every reader has connected; the first time they have, the current weights go out
    /// (a reader's update 0 — or the update a resumed Active continues from). After a reader
    /// vanished: whether as many have connected again (then the kept frames go out), or
    /// [`GIVE_UP`] passed (then the Active trains on without them). `on_stall` as in `publish`.
    pub fn ready(&mut self, transport: &Transport, agent: &Agent, on_stall: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<bool> {
        if self.ready {
            return Ok(true);
        }
        let mut on_stall = on_stall;
        if let Some((missing, since)) = self.lost {
            let back = self.welcome(transport, &mut on_stall)?;
            if back < missing && since.elapsed() < GIVE_UP {
                self.lost = Some((missing - back, since));
                if self.waiting_since.elapsed() > Duration::from_secs(30) {
                    tracing::info!(
                        missing = missing - back,
                        waited_s = since.elapsed().as_secs(),
                        "waiting for a restarted tandem_same_wm learner before the next update"
                    );
                    self.waiting_since = Instant::now();
                }
                return Ok(false);
            }
            if back < missing {
                tracing::error!(
                    missing = missing - back,
                    "a tandem_same_wm learner did not come back within 10 minutes; training on without it (it cannot follow any more)"
                );
                self.readers -= missing - back;
            }
            self.lost = None;
            self.ready = true;
            return Ok(true);
        }
        let Some(writer) = self.writer.as_mut() else { return Ok(true) };
        writer.accept_readers(transport)?;
        if writer.readers().len() < self.readers {
            if self.waiting_since.elapsed() > Duration::from_secs(30) {
                tracing::info!(
                    connected = writer.readers().len(),
                    wanted = self.readers,
                    "waiting for tandem_same_wm learners (learner.world_model_readers) before the first update"
                );
                self.waiting_since = Instant::now();
            }
            return Ok(false);
        }
        self.ready = true;
        self.publish(transport, agent, on_stall)?;
        Ok(true)
    }

    /// Answers pending hellos. A reader that connects after the first frame is a restarted twin:
    /// it gets the kept frames, oldest first, before any new one (readers that have them skip them
    /// by update). Returns how many connected.
    fn welcome(&mut self, transport: &Transport, on_stall: &mut impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<usize> {
        let Some(writer) = self.writer.as_mut() else { return Ok(0) };
        let before: Vec<(String, Option<u64>)> = writer.readers().iter().map(|r| (r.clone(), writer.reader_incarnation(r))).collect();
        if writer.accept_readers(transport)? == 0 {
            return Ok(0);
        }
        // New processes (a hello resent before its answer arrived counts once).
        let n = writer.readers().iter().filter(|r| !before.contains(&((*r).clone(), writer.reader_incarnation(r)))).count();
        if n > 0 && !self.kept.is_empty() {
            tracing::info!(readers = n, frames = self.kept.len(), "a tandem_same_wm learner (re)connected: resending the kept world models");
            let kept = std::mem::take(&mut self.kept);
            let sent = kept.iter().try_for_each(|frame| {
                let updates = u64::from_le_bytes(frame[8..16].try_into().expect("a frame has its prefix"));
                self.deliver(transport, updates, frame, on_stall)
            });
            self.kept = kept;
            sent?;
        }
        Ok(n)
    }

    /// Publishes the weights after `agent.updates()` updates (and keeps them); returns the
    /// seconds it took. While a reader is slower it waits, calling `on_stall` every half second; a
    /// reader that stopped reading closes the stream (logged), it does not stop the Active; one
    /// that vanished (killed) makes [`WmPublisher::ready`] wait for its restart.
    pub fn publish(&mut self, transport: &Transport, agent: &Agent, mut on_stall: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> {
        let start = Instant::now();
        if self.writer.is_none() {
            return Ok(0.0);
        }
        let updates = agent.updates();
        let mut frame = if self.kept.len() >= KEEP { self.kept.pop_front().expect("full") } else { Vec::new() };
        frame.resize(self.frame_bytes(), 0);
        write_frame(&mut frame, self.layout.hash, updates, &host_variables(agent));
        self.welcome(transport, &mut on_stall)?;
        self.deliver(transport, updates, &frame, &mut on_stall)?;
        self.kept.push_back(frame);
        Ok(start.elapsed().as_secs_f64())
    }

    /// Sends one frame to every reader, waiting on slower ones; notes readers that vanished.
    fn deliver(&mut self, transport: &Transport, updates: u64, frame: &[u8], on_stall: &mut impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<()> {
        let start = Instant::now();
        let Some(writer) = self.writer.as_mut() else { return Ok(()) };
        let mut logged = Instant::now();
        loop {
            match writer.publish(transport, PayloadKind::WorldModel, updates, frame) {
                Ok(_) => break,
                Err(TransportError::Stalled { .. }) if start.elapsed() < GIVE_UP => {
                    if logged.elapsed() > Duration::from_secs(30) {
                        tracing::info!(updates, waited_s = start.elapsed().as_secs(), "waiting for a slower tandem_same_wm learner to take the world model");
                        logged = Instant::now();
                    }
                    on_stall()?;
                }
                Err(TransportError::Terminated) => return Err(TransportError::Terminated.into()),
                Err(e) => {
                    tracing::error!(error = %e, updates, "a tandem_same_wm learner stopped reading the world-model stream; it is closed (that learner cannot follow any more)");
                    self.writer = None;
                    return Ok(());
                }
            }
        }
        let reached = writer.last_recipients();
        if reached < self.readers && self.lost.is_none() {
            tracing::warn!(
                reached,
                readers = self.readers,
                updates,
                "a tandem_same_wm learner vanished (killed?): no further update until it is back (restart it on its folder: it resumes at its checkpoint)"
            );
            self.lost = Some((self.readers - reached, Instant::now()));
            self.ready = false;
        }
        Ok(())
    }
}

/// The world model's variables in name order, on the host.
fn host_variables(agent: &Agent) -> Vec<Tensor> {
    agent
        .world_model_variables()
        .into_iter()
        .map(|(_, t)| if t.device() == Device::Cpu { t.contiguous() } else { t.to_device(Device::Cpu).contiguous() })
        .collect()
}

/// Writes a frame (module header) into `out`, exactly `PREFIX + layout.bytes` long.
fn write_frame(out: &mut [u8], hash: u64, updates: u64, vars: &[Tensor]) {
    out[..8].copy_from_slice(&hash.to_le_bytes());
    out[8..16].copy_from_slice(&updates.to_le_bytes());
    let mut at = PREFIX;
    for t in vars {
        let n = t.numel();
        t.copy_data_u8(&mut out[at..at + 4 * n], n);
        at += 4 * n;
    }
}

/// Copies a frame's variable data into the agent's world model.
fn copy_in(agent: &mut Agent, layout: &Layout, data: &[u8]) -> anyhow::Result<()> {
    let mut at = 0;
    tch::no_grad(|| -> anyhow::Result<()> {
        for ((name, mut var), (_, shape)) in agent.world_model_variables().into_iter().zip(&layout.shapes) {
            let n = 4 * shape.iter().product::<i64>() as usize;
            let src = Tensor::f_from_data_size(&data[at..at + n], shape, Kind::Float).with_context(|| format!("world-model variable {name}"))?;
            var.f_copy_(&src).with_context(|| format!("world-model variable {name}"))?;
            at += n;
        }
        Ok(())
    })
}

/// `learner bench`'s figures of the stream: bytes per update, the Active's cost of publishing
/// one frame (copying the weights into shared memory; delivering it is a pointer hand-off per
/// reader), and the twin's cost of taking one (copying them into its world model). Medians of
/// `steps` rounds, after one warm-up. `twin` is an agent of the same preset and spaces.
pub fn bench(agent: &Agent, twin: &mut Agent, steps: usize) -> anyhow::Result<serde_json::Value> {
    let ns = proto::names::Namespace::new(&format!("bench{}", std::process::id()))?;
    let transport = Transport::open(&ns, "learner-bench")?;
    let mut publisher = WmPublisher::create(&transport, "bench", 1, agent)?;
    let layout = Layout::of(agent)?;
    let mut frame = vec![0u8; publisher.frame_bytes()];
    let (mut publish, mut take) = (Vec::new(), Vec::new());
    for step in 0..=steps {
        let p = publisher.publish(&transport, agent, || Ok(()))?;
        write_frame(&mut frame, layout.hash, 0, &host_variables(agent));
        let t = Instant::now();
        copy_in(twin, &layout, &frame[PREFIX..])?;
        let t = t.elapsed().as_secs_f64();
        if step > 0 {
            publish.push(p);
            take.push(t);
        }
    }
    let median = |xs: &mut Vec<f64>| {
        xs.sort_by(f64::total_cmp);
        xs[xs.len() / 2]
    };
    Ok(serde_json::json!({
        "bytes_per_update": publisher.frame_bytes(),
        "variables": layout.shapes.len(),
        "publish_seconds": median(&mut publish),
        "take_seconds": median(&mut take),
    }))
}

/// The Tandem_sameWM's side: the Active's stream and the update whose weights it holds.
pub struct WmFollower {
    reader: StreamReader,
    layout: Layout,
    active: Folder,
    loaded: Option<u64>,
}

impl WmFollower {
    /// Connects to the world-model stream of the Active learner `active_id` (folder `active`).
    pub fn connect(transport: &Transport, active_id: &str, active: Folder, agent: &Agent) -> anyhow::Result<Self> {
        let layout = Layout::of(agent)?;
        let service = service(transport, active_id);
        let opts = StreamOptions::for_world_models();
        let reader = StreamReader::connect(transport, &service, &services::learner_process(active_id), &opts, PUBLISHER_WAIT)
            .with_context(|| format!("cannot connect to the world-model stream of the Active learner {active_id:?} (is it running, started with --set learner.world_model_readers=1 or more?)"))?;
        Ok(Self { reader, layout, active, loaded: None })
    }

    /// Makes the agent's world model the Active's after as many updates as the agent has done,
    /// waiting for it. False if interrupted (SIGINT/SIGTERM) while waiting.
    pub fn take(&mut self, transport: &Transport, agent: &mut Agent) -> anyhow::Result<bool> {
        let update = agent.updates();
        if self.loaded == Some(update) {
            return Ok(true);
        }
        let mut logged = Instant::now();
        let mut active_gone: Option<Instant> = None;
        loop {
            if transport.termination_requested() {
                return Ok(false);
            }
            let Some(frame) = self.reader.recv(transport, Duration::from_millis(500))? else {
                let finished = self.active.finished_updates()?;
                if let Some(n) = finished {
                    anyhow::ensure!(n >= update, "the Active stopped after {n} updates: it has no world model of update {update} to share");
                    // It published every update before it stopped: the frame is on its way or lost.
                    let since = *active_gone.get_or_insert_with(Instant::now);
                    anyhow::ensure!(
                        since.elapsed() < Duration::from_secs(10),
                        "the Active stopped after {n} updates, but its world model of update {update} never arrived (did it give up on this learner?)"
                    );
                }
                if logged.elapsed() > Duration::from_secs(30) {
                    tracing::info!(update, active = %self.active.dir.display(), "waiting for the Active's world model of this update");
                    logged = Instant::now();
                }
                continue;
            };
            let p = frame.payload();
            anyhow::ensure!(
                frame.header().kind == PayloadKind::WorldModel as u16 && p.len() == PREFIX + self.layout.bytes,
                "the world-model stream sent a frame of {} bytes; this learner's world model is {} bytes (another preset or env?)",
                p.len(),
                PREFIX + self.layout.bytes
            );
            let hash = u64::from_le_bytes(p[..8].try_into().expect("8 bytes"));
            anyhow::ensure!(
                hash == self.layout.hash,
                "the Active's world model has another layout (names or shapes) than this learner's: give it the Active's preset and env"
            );
            let theirs = u64::from_le_bytes(p[8..16].try_into().expect("8 bytes"));
            if theirs < update {
                continue;
            }
            anyhow::ensure!(theirs == update,
                "the Active's world model of update {update} went by before this learner was there (the stream is at update {theirs}): a tandem_same_wm learner must run from the Active's first update on (or from the update both resumed at)");
            copy_in(agent, &self.layout, &p[PREFIX..])?;
            self.loaded = Some(update);
            return Ok(true);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::AgentConfig;
    use crate::nets::{ActSpace, ObsSpace};
    use crate::preset::Preset;

    fn agent(seed: u64) -> Agent {
        let cfg = AgentConfig {
            preset: Preset::by_name("tiny").unwrap(),
            obs: ObsSpace { image: None, vector: Some(3) },
            act: ActSpace::Discrete(2),
            device: Device::Cpu,
            seed,
            explore: None,
        };
        Agent::new(cfg).unwrap()
    }

    fn weights(agent: &Agent) -> Vec<(String, Vec<f32>)> {
        agent.world_model_variables().into_iter().map(|(n, t)| (n, Vec::<f32>::try_from(t.reshape([-1])).unwrap())).collect()
    }

    #[test]
    fn a_follower_takes_the_publishers_world_model_bit_for_bit_through_shared_memory() {
        let ns = proto::names::Namespace::new(&format!("wm{}", std::process::id())).unwrap();
        let transport = Transport::open(&ns, "learner-active").unwrap();
        let active = agent(1);
        let mut publisher = WmPublisher::create(&transport, "active", 1, &active).unwrap();
        let want = weights(&active);
        let folder = std::env::temp_dir().join(format!("wm-follower-{}", std::process::id()));
        let twin = std::thread::spawn(move || {
            let transport = Transport::open(&ns, "learner-twin").unwrap();
            let mut twin = agent(2);
            let before = weights(&twin);
            let mut follower = WmFollower::connect(&transport, "active", Folder::new(folder), &twin).unwrap();
            assert!(follower.take(&transport, &mut twin).unwrap());
            (before, weights(&twin))
        });
        let deadline = Instant::now() + Duration::from_secs(30);
        while !publisher.ready(&transport, &active, || Ok(())).unwrap() {
            assert!(Instant::now() < deadline, "the follower never connected");
            transport.wait(Duration::from_millis(10)).unwrap();
        }
        let (before, after) = twin.join().unwrap();
        assert_ne!(before, want, "two seeds, two world models");
        assert_eq!(after, want, "the twin holds the Active's world model, bit for bit");
        assert!(publisher.frame_bytes() == 16 + 4 * want.iter().map(|(_, v)| v.len()).sum::<usize>());
    }

    /// The Active's weights after `i` updates, made distinct per update.
    fn at_update(active: &mut Agent, i: u64) {
        active.updates = i;
        tch::no_grad(|| {
            for (_, mut t) in active.world_model_variables() {
                let _ = t.f_add_scalar_(1.0).unwrap();
            }
        });
    }

    #[test]
    fn a_twin_that_vanished_and_restarted_resumes_from_the_frames_the_active_kept() {
        let ns = proto::names::Namespace::new(&format!("wr{}", std::process::id())).unwrap();
        let transport = Transport::open(&ns, "learner-active").unwrap();
        let mut active = agent(1);
        let mut publisher = WmPublisher::create(&transport, "active", 1, &active).unwrap();
        let folder = std::env::temp_dir().join(format!("wm-resume-{}", std::process::id()));
        // A twin that takes updates `from..=to`, then vanishes; returns the weights it took.
        let twin = |from: u64, to: u64| {
            let (ns, folder) = (ns.clone(), folder.clone());
            std::thread::spawn(move || {
                let transport = Transport::open(&ns, "learner-twin").unwrap();
                let mut twin = agent(2);
                let mut follower = WmFollower::connect(&transport, "active", Folder::new(folder), &twin).unwrap();
                (from..=to)
                    .map(|i| {
                        twin.updates = i;
                        assert!(follower.take(&transport, &mut twin).unwrap());
                        weights(&twin)
                    })
                    .collect::<Vec<_>>()
            })
        };
        let first = twin(0, 2);
        let deadline = Instant::now() + Duration::from_secs(30);
        while !publisher.ready(&transport, &active, || Ok(())).unwrap() {
            assert!(Instant::now() < deadline, "the twin never connected");
            transport.wait(Duration::from_millis(10)).unwrap();
        }
        let mut want = vec![weights(&active)];
        for i in 1..=5 {
            at_update(&mut active, i);
            want.push(weights(&active));
            publisher.publish(&transport, &active, || Ok(())).unwrap();
        }
        assert_eq!(first.join().unwrap(), want[..=2], "the first twin took updates 0..=2");
        assert!(!publisher.ready(&transport, &active, || Ok(())).unwrap(), "no update while the twin is gone");
        // Restarted at its checkpoint of update 1: the kept frames carry it on to the Active's 5.
        let again = twin(1, 5);
        let deadline = Instant::now() + Duration::from_secs(30);
        while !publisher.ready(&transport, &active, || Ok(())).unwrap() {
            assert!(Instant::now() < deadline, "the restarted twin was not taken back");
            transport.wait(Duration::from_millis(10)).unwrap();
        }
        assert_eq!(again.join().unwrap(), want[1..=5], "the restarted twin took the Active's weights of updates 1..=5, bit for bit");
        at_update(&mut active, 6);
        assert!(publisher.publish(&transport, &active, || Ok(())).is_ok());
    }
}
