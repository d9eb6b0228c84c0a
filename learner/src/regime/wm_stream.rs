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
use std::time::{Duration, Instant};

use anyhow::Context;
use proto::names::services;
use proto::transport::{StreamOptions, StreamReader, StreamWriter, Transport, TransportError};
use proto::wire::PayloadKind;
use tch::{Device, Kind, Tensor};

use super::folder::Folder;
use crate::agent::Agent;

/// How long the Active waits on a twin that does not read before it gives up on the stream
/// (longer than any evaluation of the twin, during which it reads no frames).
pub const GIVE_UP: Duration = Duration::from_secs(600);
const PREFIX: usize = 16;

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
}

impl WmPublisher {
    pub fn create(transport: &Transport, learner: &str, readers: u32, agent: &Agent) -> anyhow::Result<Self> {
        let layout = Layout::of(agent)?;
        let writer = StreamWriter::create(transport, &service(transport, learner), StreamOptions::for_world_models())?;
        tracing::info!(readers, bytes_per_update = layout.bytes + PREFIX, variables = layout.shapes.len(), "streaming the world model to tandem_same_wm learners");
        Ok(Self { writer: Some(writer), layout, readers: readers as usize, ready: false, waiting_since: Instant::now() })
    }

    /// Bytes of one frame: what each update adds to shared memory traffic per reader.
    pub fn frame_bytes(&self) -> usize {
        self.layout.bytes + PREFIX
    }

    /// Whether every reader has connected; the first time they have, the current weights go out
    /// (a reader's update 0 — or the update a resumed Active continues from).
    pub fn ready(&mut self, transport: &Transport, agent: &Agent) -> anyhow::Result<bool> {
        if self.ready {
            return Ok(true);
        }
        let Some(writer) = self.writer.as_mut() else { return Ok(true) };
        writer.accept_readers(transport)?;
        if writer.readers().len() < self.readers {
            if self.waiting_since.elapsed() > Duration::from_secs(30) {
                tracing::info!(connected = writer.readers().len(), wanted = self.readers, "waiting for tandem_same_wm learners (learner.world_model_readers) before the first update");
                self.waiting_since = Instant::now();
            }
            return Ok(false);
        }
        self.ready = true;
        self.publish(transport, agent, || Ok(()))?;
        Ok(true)
    }

    /// Publishes the weights after `agent.updates()` updates; returns the seconds it took. While
    /// a reader is slower it waits, calling `on_stall` every half second; a reader that stopped
    /// reading closes the stream (logged), it does not stop the Active.
    pub fn publish(&mut self, transport: &Transport, agent: &Agent, mut on_stall: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> {
        let start = Instant::now();
        let (hash, len) = (self.layout.hash, self.frame_bytes());
        let Some(writer) = self.writer.as_mut() else { return Ok(0.0) };
        let updates = agent.updates();
        let vars = host_variables(agent);
        let fill = |out: &mut [std::mem::MaybeUninit<u8>]| {
            // SAFETY: MaybeUninit<u8> and u8 have one layout; `write_frame` writes every byte.
            let out = unsafe { std::slice::from_raw_parts_mut(out.as_mut_ptr().cast::<u8>(), out.len()) };
            write_frame(out, hash, updates, &vars);
        };
        let mut logged = Instant::now();
        loop {
            // SAFETY: `fill` writes all `len` bytes (the layout's variables, checked at creation).
            match unsafe { writer.publish_in_place(transport, PayloadKind::WorldModel, updates, len, &fill) } {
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
                    break;
                }
            }
        }
        Ok(start.elapsed().as_secs_f64())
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
        let reader = StreamReader::connect(transport, &service, &services::learner_process(active_id), &opts, super::LEASE_WAIT)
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
                    anyhow::ensure!(since.elapsed() < Duration::from_secs(10), "the Active stopped after {n} updates, but its world model of update {update} never arrived (did it give up on this learner?)");
                }
                if logged.elapsed() > Duration::from_secs(30) {
                    tracing::info!(update, active = %self.active.dir.display(), "waiting for the Active's world model of this update");
                    logged = Instant::now();
                }
                continue;
            };
            let p = frame.payload();
            anyhow::ensure!(frame.header().kind == PayloadKind::WorldModel as u16 && p.len() == PREFIX + self.layout.bytes,
                "the world-model stream sent a frame of {} bytes; this learner's world model is {} bytes (another preset or env?)", p.len(), PREFIX + self.layout.bytes);
            let hash = u64::from_le_bytes(p[..8].try_into().expect("8 bytes"));
            anyhow::ensure!(hash == self.layout.hash, "the Active's world model has another layout (names or shapes) than this learner's: give it the Active's preset and env");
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
        while !publisher.ready(&transport, &active).unwrap() {
            assert!(Instant::now() < deadline, "the follower never connected");
            transport.wait(Duration::from_millis(10)).unwrap();
        }
        let (before, after) = twin.join().unwrap();
        assert_ne!(before, want, "two seeds, two world models");
        assert_eq!(after, want, "the twin holds the Active's world model, bit for bit");
        assert!(publisher.frame_bytes() == 16 + 4 * want.iter().map(|(_, v)| v.len()).sum::<usize>());
    }
}
