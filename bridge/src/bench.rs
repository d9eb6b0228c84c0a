//! The two sides of the bridge benchmark (`deploy/bridge-bench` runs them on two hosts):
//! - `bench actor`: an actor that publishes steps as fast as the path takes them, then waits until
//!   the buffer-server holds every one (its `UnregisterActor` reply). Run beside a buffer-server
//!   it measures the shared-memory path; beside `bridge connect`, the Zenoh path.
//! - `bench raw-send` / `bench raw-receive`: the limit, raw Zenoh put and subscribe of payloads of
//!   the same size between the same two hosts, with the same session settings as the bridge.
use std::time::{Duration, Instant};

use proto::cli::ConfigArgs;
use proto::control::{self, ActionSpec, ActorRegistration, ObsSpec, Reply, Request};
use proto::names::services;
use proto::transport::{ControlClient, StreamOptions, StreamWriter, Transport};
use proto::wire::{self, ActionKind, ObsKind, PayloadKind, StepMeta};
use serde_json::json;
use zenoh::Wait;

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// Publish steps as actor `bench` for `--seconds`; print steps/s and bytes/s once all are stored.
    Actor {
        #[command(flatten)]
        config: ConfigArgs,
        /// `image` (64×64×3, 12 KiB) or `vector` (a 256-byte step).
        #[arg(long, default_value = "image")]
        obs: String,
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// A sink in the buffer-server's place that reads steps and stores nothing: with it at the
    /// far end, `bench actor` through the bridge measures the bridge alone. Runs until SIGINT.
    Sink {
        #[command(flatten)]
        config: ConfigArgs,
    },
    /// Receive raw Zenoh payloads on `--listen` until the sender's end mark; print the rate.
    RawReceive {
        #[arg(long)]
        listen: String,
    },
    /// Send raw Zenoh payloads of `--bytes` to `--connect` for `--seconds`, then the end mark.
    RawSend {
        #[arg(long)]
        connect: String,
        #[arg(long)]
        bytes: usize,
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
}

pub fn run(what: BenchCommand) -> anyhow::Result<()> {
    let report = match what {
        BenchCommand::Actor { config, obs, seconds } => actor(&config.load()?, &obs, Duration::from_secs_f64(seconds))?,
        BenchCommand::Sink { config } => sink(&config.load()?)?,
        BenchCommand::RawReceive { listen } => raw_receive(&listen)?,
        BenchCommand::RawSend { connect, bytes, seconds } => raw_send(&connect, bytes, Duration::from_secs_f64(seconds))?,
    };
    println!("{report}");
    Ok(())
}

/// The observation spec and one encoded step of `obs` (`image` or `vector`).
fn step(obs: &str, slot: u32) -> anyhow::Result<(ObsSpec, Vec<u8>)> {
    let (spec, kind, obs_len) = match obs {
        "image" => (ObsSpec::Image { height: 64, width: 64, channels: 3 }, ObsKind::U8Image, 64 * 64 * 3),
        // 48 floats: with the step's meta and its one action value, a 256-byte payload.
        "vector" => (ObsSpec::Vector { dim: 48 }, ObsKind::F32Vector, 48 * 4),
        other => anyhow::bail!("--obs {other:?}: use image or vector"),
    };
    let meta = StepMeta {
        lease_id: 0,
        episode: 0,
        step_in_episode: 1,
        slot,
        reward: 1.0,
        discount: 1.0,
        flags: 0,
        obs_kind: kind,
        action_kind: ActionKind::Continuous,
        obs_len: obs_len as u32,
        action_len: 1,
    };
    let bytes: Vec<u8> = (0..obs_len).map(|i| if kind == ObsKind::F32Vector { 0 } else { (i % 251) as u8 }).collect();
    let mut payload = vec![0u8; meta.payload_len()];
    wire::encode_step(&meta, &bytes, &[0.5], &mut payload)?;
    Ok((spec, payload))
}

const SLOTS: u32 = 4;

fn actor(config: &proto::config::Config, obs: &str, duration: Duration) -> anyhow::Result<serde_json::Value> {
    let ns = config.experiment.namespace();
    let (spec, payload) = step(obs, 0)?;
    let payloads: Vec<Vec<u8>> = (0..SLOTS).map(|s| step(obs, s).map(|(_, p)| p)).collect::<anyhow::Result<_>>()?;
    let t = Transport::open(&ns, &services::actor_process("bench"))?;
    let mut writer =
        StreamWriter::create(&t, &ns.service(&services::actor_steps("bench")), StreamOptions { max_payload: payload.len(), ..StreamOptions::default() })?;
    let client = ControlClient::create(&t, &ns.service(services::BUFFER_CONTROL), services::BUFFER_SERVER_PROCESS)?;
    let call = |id: u64, request: &Request| -> anyhow::Result<Reply> {
        Ok(control::decode::<Reply>(&client.call(&t, &control::encode(id, request), Duration::from_secs(120))?)?.body)
    };
    let registration = ActorRegistration {
        actor: "bench".into(),
        slots: SLOTS,
        env: format!("bench/{obs}"),
        obs: spec,
        action: ActionSpec::Continuous { dim: 1, low: -1.0, high: 1.0 },
        dataset: format!("bench-{obs}"),
        render: "fast".into(),
        leasable: false,
        run_dir: proto::names::run_dir_identity(&config.experiment.run_dir),
    };
    let mut seq = match call(1, &Request::RegisterActor(registration))? {
        Reply::Registered { next_seq, .. } => next_seq,
        other => anyhow::bail!("RegisterActor answered {other:?}"),
    };
    writer.wait_for_readers(&t, 1, Duration::from_secs(30))?;
    let first = seq.clone();
    let start = Instant::now();
    while start.elapsed() < duration {
        for i in 0..256 {
            let slot = i % SLOTS as usize;
            writer.publish(&t, PayloadKind::Step, seq[slot], &payloads[slot])?;
            seq[slot] += 1;
        }
    }
    writer.flush(&t);
    let acknowledged = match call(2, &Request::UnregisterActor { actor: "bench".into(), published: seq.clone() })? {
        Reply::Unregistered { acknowledged, .. } => acknowledged,
        other => anyhow::bail!("UnregisterActor answered {other:?}"),
    };
    let seconds = start.elapsed().as_secs_f64();
    anyhow::ensure!(acknowledged == seq, "published {seq:?} per slot, the server acknowledged {acknowledged:?}");
    let steps: u64 = seq.iter().zip(&first).map(|(a, b)| a - b).sum();
    Ok(json!({
        "bench": "actor", "obs": obs, "payload_bytes": payload.len(), "steps": steps, "seconds": seconds,
        "steps_per_s": steps as f64 / seconds, "bytes_per_s": (steps * payload.len() as u64) as f64 / seconds,
    }))
}

/// `bench sink`: answers `RegisterActor` and `UnregisterActor` (once it has read every step
/// published), reads each registered actor's step stream, counts and drops.
fn sink(config: &proto::config::Config) -> anyhow::Result<serde_json::Value> {
    use proto::transport::{ControlServer, PendingReader, Polled, StreamReader};
    let ns = config.experiment.namespace();
    let t = Transport::open(&ns, services::BUFFER_SERVER_PROCESS)?;
    let control = ControlServer::create(&t, &ns.service(services::BUFFER_CONTROL))?;
    let (mut reader, mut pending): (Option<StreamReader>, Option<PendingReader>) = (None, None);
    let mut counts: Vec<u64> = Vec::new();
    let mut waiting: Option<(proto::transport::ControlCall, u64, Vec<u64>)> = None;
    let mut steps = 0u64;
    while !t.termination_requested() {
        t.wait(Duration::from_millis(1))?;
        if let Some(p) = pending.take() {
            match p.poll(&t)? {
                Polled::Ready(r) => reader = Some(r),
                Polled::Pending(p) => pending = Some(p),
            }
        }
        if let Some(r) = reader.as_mut() {
            while let Some(frame) = r.try_recv()? {
                let slot = wire::StepView::decode(frame.payload())?.meta.slot as usize;
                counts[slot] = counts[slot].max(frame.header().seq + 1);
                steps += 1;
            }
        }
        if waiting.as_ref().is_some_and(|(_, _, published)| &counts == published) {
            let (call, id, _) = waiting.take().expect("checked");
            call.reply(&t, &control::encode(id, &Reply::Unregistered { actor: "bench".into(), acknowledged: counts.clone() }))?;
            reader = None;
        }
        while let Some(call) = control.try_recv()? {
            let envelope = control::decode::<Request>(call.body().unwrap_or_default())?;
            match envelope.body {
                Request::RegisterActor(reg) => {
                    counts = vec![0; reg.slots as usize];
                    let service = ns.service(&services::actor_steps(&reg.actor));
                    pending =
                        Some(PendingReader::start(&t, &service, &services::actor_process(&reg.actor), &StreamOptions::default(), Duration::from_secs(30))?);
                    let reply = Reply::Registered { actor: reg.actor, dataset: reg.dataset, next_seq: counts.clone() };
                    call.reply(&t, &control::encode(envelope.id, &reply))?;
                }
                Request::UnregisterActor { published, .. } => waiting = Some((call, envelope.id, published)),
                other => anyhow::bail!("bench sink: {other:?} is not a bench actor's request"),
            }
        }
    }
    Ok(json!({ "bench": "sink", "steps": steps }))
}

fn raw_session(endpoint: &str, listen: bool) -> anyhow::Result<zenoh::Session> {
    let dir = std::env::temp_dir();
    let timeout = crate::protocol::DEFAULT_LINK_TIMEOUT;
    Ok(if listen { crate::session::open_home(endpoint, false, None, &dir, timeout)? } else { crate::session::open_remote(endpoint, None, timeout)? })
}

const RAW_KEY: &str = "tandem/bench/raw";

fn raw_receive(listen: &str) -> anyhow::Result<serde_json::Value> {
    let session = raw_session(listen, true)?;
    let sub = session.declare_subscriber(RAW_KEY).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    let (mut frames, mut bytes, mut first) = (0u64, 0u64, None);
    let mut last = Instant::now();
    loop {
        let sample = sub.recv().map_err(|e| anyhow::anyhow!("{e}"))?;
        let payload = sample.payload().to_bytes();
        if payload.len() == 8 {
            let sent = u64::from_le_bytes(payload[..8].try_into()?);
            anyhow::ensure!(sent == frames, "the sender sent {sent} payloads, {frames} arrived");
            break;
        }
        first.get_or_insert_with(Instant::now);
        last = Instant::now();
        frames += 1;
        bytes += payload.len() as u64;
    }
    let seconds = first.map_or(0.0, |f| last.duration_since(f).as_secs_f64()).max(1e-9);
    Ok(json!({ "bench": "raw-zenoh", "frames": frames, "payload_bytes": bytes / frames.max(1), "seconds": seconds,
        "steps_per_s": frames as f64 / seconds, "bytes_per_s": bytes as f64 / seconds }))
}

fn raw_send(connect: &str, len: usize, duration: Duration) -> anyhow::Result<serde_json::Value> {
    anyhow::ensure!(len != 8, "--bytes 8 is the end mark's size: use another size");
    let session = raw_session(connect, false)?;
    let publisher = session.declare_publisher(RAW_KEY).congestion_control(zenoh::qos::CongestionControl::Block).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    // The receiver subscribes before the sender starts (deploy/bridge-bench waits for it), and a
    // first payload is sent until it is routed: wait for the subscriber to be matched.
    let deadline = Instant::now() + Duration::from_secs(10);
    while !publisher.matching_status().wait().map_err(|e| anyhow::anyhow!("{e}"))?.matching() {
        anyhow::ensure!(Instant::now() < deadline, "no raw-receive subscriber at {connect}");
        std::thread::sleep(Duration::from_millis(20));
    }
    let payload = vec![7u8; len];
    let start = Instant::now();
    let mut frames = 0u64;
    while start.elapsed() < duration {
        for _ in 0..64 {
            publisher.put(payload.as_slice()).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
            frames += 1;
        }
    }
    publisher.put(frames.to_le_bytes().to_vec()).wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    let seconds = start.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(500));
    Ok(json!({ "bench": "raw-send", "frames": frames, "seconds": seconds }))
}
