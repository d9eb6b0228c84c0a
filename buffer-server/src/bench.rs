//! `buffer-server bench`: our paths against their baselines, each measured in the same run.
//!
//! - `bench ipc`: our step stream against raw iceoryx2 and a socket (below);
//! - `bench ingest`: the server's whole ingest path against a subscriber that stores each payload;
//! - `bench store`: cutting batches against memcpy, and bytes per stored step;
//! - `bench open`: opening a large dataset with its segment index files, against scanning it;
//! - `bench` alone: `ingest`, `store` and `open`, the targets and the open time, in one JSON.
//!
//! `bench ipc`:
//! Every measurement streams frames from a writer thread to reader threads, each thread with its own
//! iceoryx2 node (as separate processes would have), for a fixed time, and reports what the readers
//! received per second. Baselines on the same payloads:
//! - raw iceoryx2 publish–subscribe with the same service settings (no overflow, retry until
//!   delivered), the reader polling `receive()` and yielding when empty;
//! - a Unix-domain socket carrying length-prefixed rmp-serde messages.
//!
//! Plus a ping–pong round trip over two of our streams, each hop woken through the inbox event.
use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Barrier};
use std::thread;
use std::time::{Duration, Instant};

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use proto::names::Namespace;
use proto::transport::{StreamOptions, StreamReader, StreamWriter, Transport, TransportError};
use proto::wire::{FrameHeader, PayloadKind};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

const END: u64 = u64::MAX;

/// Frames per second seen by each reader and the bytes per second they amount to.
#[derive(Debug, Clone, Serialize)]
pub struct Throughput {
    pub payload_bytes: usize,
    pub readers: usize,
    /// Frames per second, per reader (mean over readers).
    pub records_per_s: f64,
    /// Payload GB/s, per reader.
    pub gb_per_s: f64,
}

fn throughput(payload: usize, readers: usize, per_reader: &[(u64, f64)]) -> Throughput {
    let rate = per_reader.iter().map(|(n, s)| *n as f64 / s.max(1e-9)).sum::<f64>() / per_reader.len().max(1) as f64;
    Throughput { payload_bytes: payload, readers, records_per_s: rate, gb_per_s: rate * payload as f64 / 1e9 }
}

fn bench_namespace(tag: &str) -> Namespace {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().subsec_nanos();
    Namespace::new(&format!("bench-{tag}-{}-{:x}", std::process::id(), nanos)[..]).expect("valid namespace")
}

fn remove_namespace_files(ns: &Namespace) {
    let prefix = ns.iceoryx_prefix();
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// Our stream: one writer, `readers` readers, for `duration`.
fn ours(payload: usize, readers: usize, duration: Duration) -> Result<Throughput, TransportError> {
    let ns = bench_namespace("ours");
    let service = ns.service("bench/steps");
    let opts = StreamOptions { max_payload: payload, ..StreamOptions::default() };
    let mut handles = Vec::new();
    for r in 0..readers {
        let (ns, service, opts) = (ns.clone(), service.clone(), opts.clone());
        handles.push(thread::spawn(move || -> Result<(u64, f64), TransportError> {
            let t = Transport::open(&ns, &format!("reader-{r}"))?;
            let mut reader = StreamReader::connect(&t, &service, "writer", &opts, Duration::from_secs(20))?;
            let mut n = 0u64;
            let mut start = None;
            loop {
                let Some(frame) = reader.recv(&t, Duration::from_secs(20))? else { break };
                if frame.header().seq == END {
                    break;
                }
                start.get_or_insert_with(Instant::now);
                n += 1;
            }
            Ok((n, start.map_or(0.0, |s| s.elapsed().as_secs_f64())))
        }));
    }
    let t = Transport::open(&ns, "writer")?;
    let mut writer = StreamWriter::create(&t, &service, opts)?;
    writer.wait_for_readers(&t, readers, Duration::from_secs(20))?;
    let buf = vec![7u8; payload];
    let until = Instant::now() + duration;
    let mut seq = 0u64;
    while Instant::now() < until {
        for _ in 0..256 {
            writer.publish(&t, PayloadKind::Raw, seq, &buf)?;
            seq += 1;
        }
    }
    writer.publish(&t, PayloadKind::Raw, END, &buf)?;
    writer.flush(&t);
    let results: Vec<(u64, f64)> = handles.into_iter().map(|h| h.join().expect("reader thread")).collect::<Result<_, _>>()?;
    drop(writer);
    drop(t);
    remove_namespace_files(&ns);
    Ok(throughput(payload, readers, &results))
}

/// What a raw iceoryx2 reader does with each sample.
#[derive(Clone, Copy, PartialEq)]
enum RawSink {
    /// Counts it (touches no payload byte).
    Count,
    /// Appends its payload once to a file of its own (`write(2)` into the page cache, no fsync):
    /// the least a storing subscriber does.
    Store,
}

/// Raw iceoryx2 with the same service settings, the reader yielding while empty.
fn raw_iceoryx2(payload: usize, readers: usize, duration: Duration, sink: RawSink) -> Result<Throughput, String> {
    let ns = bench_namespace("raw");
    let mut config = iceoryx2::config::Config::default();
    config.global.prefix = FileName::new(ns.iceoryx_prefix().as_bytes()).map_err(|e| format!("{e:?}"))?;
    let service_name = ns.service("bench/raw");
    let open = {
        let config = config.clone();
        let service_name = service_name.clone();
        move |node_name: &str| -> Result<_, String> {
            let node = NodeBuilder::new()
                .name(&NodeName::new(node_name).map_err(|e| format!("{e:?}"))?)
                .config(&config)
                .create::<ipc::Service>()
                .map_err(|e| format!("{e:?}"))?;
            let service = node
                .service_builder(&ServiceName::new(&service_name).map_err(|e| format!("{e:?}"))?)
                .publish_subscribe::<[u8]>()
                .user_header::<FrameHeader>()
                .payload_alignment(Alignment::new(8).expect("power of two"))
                .enable_safe_overflow(false)
                .history_size(0)
                .subscriber_max_buffer_size(256)
                .subscriber_max_borrowed_samples(64)
                .max_subscribers(8)
                .max_publishers(2)
                .open_or_create()
                .map_err(|e| format!("{e:?}"))?;
            Ok((node, service))
        }
    };
    let (_node, service) = open("raw-writer")?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(payload)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(|e| format!("{e:?}"))?;
    let ready = Arc::new(Barrier::new(readers + 1));
    let mut handles = Vec::new();
    for r in 0..readers {
        let open = open.clone();
        let ready = ready.clone();
        let file = match sink {
            RawSink::Count => None,
            RawSink::Store => {
                let path = std::env::temp_dir().join(format!("tandem-bench-store-{}-{r}.bin", ns.as_str()));
                let file = std::fs::OpenOptions::new()
                    .create(true)
                    .truncate(true)
                    .read(true)
                    .write(true)
                    .open(&path)
                    .map_err(|e| format!("{}: {e}", path.display()))?;
                // Unlinked at once: the file lives as long as the reader holds it.
                let _ = std::fs::remove_file(&path);
                Some(file)
            }
        };
        let name = if sink == RawSink::Store { "storing-reader" } else { "raw-reader" };
        handles.push(
            thread::Builder::new()
                .name(name.into())
                .spawn(move || -> Result<(u64, f64), String> {
                    let mut file = file;
                    let (_node, service) = open(&format!("raw-reader-{r}"))?;
                    let sub = service.subscriber_builder().buffer_size(256).create().map_err(|e| format!("{e:?}"))?;
                    sub.update_connections().map_err(|e| format!("{e:?}"))?;
                    ready.wait();
                    let mut n = 0u64;
                    let mut start = None;
                    let give_up = Instant::now() + Duration::from_secs(60);
                    loop {
                        match sub.receive().map_err(|e| format!("{e:?}"))? {
                            Some(sample) => {
                                if sample.user_header().seq == END {
                                    break;
                                }
                                start.get_or_insert_with(Instant::now);
                                if let Some(f) = file.as_mut() {
                                    f.write_all(sample.payload()).map_err(|e| format!("storing subscriber: {e}"))?;
                                }
                                n += 1;
                            }
                            None if Instant::now() > give_up => break,
                            None => thread::yield_now(),
                        }
                    }
                    Ok((n, start.map_or(0.0, |s| s.elapsed().as_secs_f64())))
                })
                .map_err(|e| format!("reader thread: {e}"))?,
        );
    }
    ready.wait();
    // Let the publisher see its subscribers (the start-up loss the handshake exists for).
    thread::sleep(Duration::from_millis(50));
    publisher.update_connections().map_err(|e| format!("{e:?}"))?;
    let buf = vec![7u8; payload];
    let send = |seq: u64| -> Result<(), String> {
        let mut s = publisher.loan_slice_uninit(payload).map_err(|e| format!("{e:?}"))?;
        let mut h = FrameHeader::new(PayloadKind::Raw, payload as u32);
        h.seq = seq;
        *s.user_header_mut() = h;
        s.write_from_slice(&buf).send().map_err(|e| format!("{e:?}"))?;
        Ok(())
    };
    let until = Instant::now() + duration;
    let mut seq = 0;
    while Instant::now() < until {
        for _ in 0..256 {
            send(seq)?;
            seq += 1;
        }
    }
    send(END)?;
    let results: Vec<(u64, f64)> = handles.into_iter().map(|h| h.join().expect("reader thread")).collect::<Result<_, _>>()?;
    drop(publisher);
    remove_namespace_files(&ns);
    Ok(throughput(payload, readers, &results))
}

/// What the socket baseline sends: the same fields a step header carries, and the payload.
#[derive(Serialize, Deserialize)]
struct SocketFrame {
    seq: u64,
    stream_seq: u64,
    #[serde(with = "serde_bytes_compat")]
    payload: Vec<u8>,
}

/// rmp-serde encodes `Vec<u8>` as an array of integers unless told it is bytes.
mod serde_bytes_compat {
    use serde::{Deserializer, Serializer};
    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(v)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Vec<u8>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("bytes")
            }
            fn visit_bytes<E>(self, v: &[u8]) -> Result<Vec<u8>, E> {
                Ok(v.to_vec())
            }
            fn visit_byte_buf<E>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
                Ok(v)
            }
        }
        d.deserialize_bytes(V)
    }
}

/// Unix-domain socket + rmp-serde, length-prefixed.
fn socket_msgpack(payload: usize, duration: Duration) -> std::io::Result<Throughput> {
    let (mut tx, mut rx) = UnixStream::pair()?;
    let reader = thread::spawn(move || -> std::io::Result<(u64, f64)> {
        let mut n = 0u64;
        let mut start = None;
        let mut len = [0u8; 4];
        let mut body = Vec::new();
        loop {
            rx.read_exact(&mut len)?;
            body.resize(u32::from_le_bytes(len) as usize, 0);
            rx.read_exact(&mut body)?;
            let frame: SocketFrame = rmp_serde::from_slice(&body).map_err(|e| std::io::Error::other(e.to_string()))?;
            if frame.seq == END {
                break;
            }
            start.get_or_insert_with(Instant::now);
            n += 1;
        }
        Ok((n, start.map_or(0.0, |s| s.elapsed().as_secs_f64())))
    });
    let until = Instant::now() + duration;
    let mut seq = 0;
    let mut frame = SocketFrame { seq: 0, stream_seq: 0, payload: vec![7u8; payload] };
    let mut out = Vec::new();
    let mut send = |frame: &SocketFrame| -> std::io::Result<()> {
        out.clear();
        out.extend_from_slice(&[0; 4]);
        rmp_serde::encode::write(&mut out, frame).map_err(|e| std::io::Error::other(e.to_string()))?;
        let len = (out.len() - 4) as u32;
        out[..4].copy_from_slice(&len.to_le_bytes());
        tx.write_all(&out)
    };
    while Instant::now() < until {
        for _ in 0..64 {
            frame.seq = seq;
            frame.stream_seq = seq;
            send(&frame)?;
            seq += 1;
        }
    }
    frame.seq = END;
    send(&frame)?;
    let result = reader.join().expect("reader thread")?;
    Ok(throughput(payload, 1, &[result]))
}

/// Round trips over two of our streams (ping → echo → pong), each hop woken by an event.
fn ping_pong(payload: usize, duration: Duration) -> Result<Value, TransportError> {
    let ns = bench_namespace("pingpong");
    let opts = StreamOptions { max_payload: payload, ..StreamOptions::default() };
    let (ping, pong) = (ns.service("bench/ping"), ns.service("bench/pong"));
    let stop = Arc::new(AtomicBool::new(false));
    let echo = {
        let (ns, ping, pong, opts, stop) = (ns.clone(), ping.clone(), pong.clone(), opts.clone(), stop.clone());
        thread::spawn(move || -> Result<(), TransportError> {
            let t = Transport::open(&ns, "echo")?;
            let mut out = StreamWriter::create(&t, &pong, opts.clone())?;
            let mut inp = StreamReader::connect(&t, &ping, "client", &opts, Duration::from_secs(20))?;
            out.wait_for_readers(&t, 1, Duration::from_secs(20))?;
            while !stop.load(Ordering::Relaxed) {
                if let Some(f) = inp.recv(&t, Duration::from_millis(200))? {
                    let seq = f.header().seq;
                    let body = f.payload().to_vec();
                    drop(f);
                    out.publish(&t, PayloadKind::Raw, seq, &body)?;
                    out.flush(&t);
                    if seq == END {
                        break;
                    }
                }
            }
            Ok(())
        })
    };
    let t = Transport::open(&ns, "client")?;
    let mut out = StreamWriter::create(&t, &ping, opts.clone())?;
    out.wait_for_readers(&t, 1, Duration::from_secs(20))?;
    let mut inp = StreamReader::connect(&t, &pong, "echo", &opts, Duration::from_secs(20))?;
    let buf = vec![1u8; payload];
    let mut rtts = Vec::new();
    let until = Instant::now() + duration;
    let mut seq = 0;
    while Instant::now() < until {
        let t0 = Instant::now();
        out.publish(&t, PayloadKind::Raw, seq, &buf)?;
        out.flush(&t);
        loop {
            match inp.recv(&t, Duration::from_secs(5))? {
                Some(f) if f.header().seq == seq => break,
                Some(_) => continue,
                None => return Err(TransportError::Timeout { what: "pong", service: pong.clone(), namespace: ns.to_string(), waited: Duration::from_secs(5) }),
            }
        }
        rtts.push(t0.elapsed().as_secs_f64() * 1e6);
        seq += 1;
    }
    stop.store(true, Ordering::Relaxed);
    out.publish(&t, PayloadKind::Raw, END, &buf)?;
    out.flush(&t);
    echo.join().expect("echo thread")?;
    remove_namespace_files(&ns);
    rtts.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| rtts.get(((rtts.len() as f64 - 1.0) * p) as usize).copied().unwrap_or(f64::NAN);
    Ok(json!({ "payload_bytes": payload, "round_trips": rtts.len(), "p50_us": q(0.5), "p90_us": q(0.9), "p99_us": q(0.99) }))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// A configuration measured `rounds` times: the median and every sample (records/s per reader).
fn summarize(samples: Vec<Throughput>) -> Value {
    let first = samples[0].clone();
    let rates: Vec<f64> = samples.iter().map(|t| t.records_per_s).collect();
    let med = median(rates.clone());
    json!({
        "payload_bytes": first.payload_bytes,
        "readers": first.readers,
        "records_per_s": med,
        "gb_per_s": med * first.payload_bytes as f64 / 1e9,
        "samples_records_per_s": rates,
    })
}

/// `bench ipc`'s target: our stream against raw iceoryx2, for every payload and reader count.
pub const IPC_VS_RAW_AT_LEAST: f64 = 0.8;

/// Runs every measurement `rounds` times for `duration` each. Within a round the configurations
/// being compared run back to back (ours, raw iceoryx2 and, for one reader, the socket; their order
/// rotating from round to round), and each ratio is the median of the per-round ratios: this
/// machine drifts between fast and slow phases that last longer than a round, and pairing within
/// a round cancels the drift.
pub fn ipc(duration: Duration, rounds: usize) -> anyhow::Result<Value> {
    let rounds = rounds.max(1);
    let mut ours_runs = Vec::new();
    let mut raw_runs = Vec::new();
    let mut socket_runs = Vec::new();
    let mut ratios = serde_json::Map::new();
    for payload in [12 * 1024, 256] {
        let tag = if payload == 256 { "256" } else { "12k" };
        for readers in [1, 2] {
            let (mut o, mut r, mut s) = (Vec::new(), Vec::new(), Vec::new());
            for round in 0..rounds {
                for k in 0..3 {
                    match (round + k) % 3 {
                        0 => o.push(ours(payload, readers, duration)?),
                        1 => r.push(raw_iceoryx2(payload, readers, duration, RawSink::Count).map_err(anyhow::Error::msg)?),
                        _ if readers == 1 => s.push(socket_msgpack(payload, duration)?),
                        _ => {}
                    }
                }
            }
            let paired = |a: &[Throughput], b: &[Throughput]| median(a.iter().zip(b).map(|(x, y)| x.records_per_s / y.records_per_s).collect());
            let suffix = if readers == 1 { "1_reader" } else { "2_readers" };
            ratios.insert(format!("ours_vs_raw_iceoryx2_{tag}_{suffix}"), json!(paired(&o, &r)));
            if readers == 1 {
                ratios.insert(format!("ours_vs_socket_{tag}"), json!(paired(&o, &s)));
                ratios.insert(format!("raw_iceoryx2_vs_socket_{tag}"), json!(paired(&r, &s)));
                socket_runs.push(summarize(s));
            }
            ours_runs.push(summarize(o));
            raw_runs.push(summarize(r));
        }
    }
    let get = |k: &str| ratios.get(k).and_then(Value::as_f64).unwrap_or(0.0);
    // The target: at least 0.8x raw iceoryx2 for both payloads with one and two readers. The
    // socket ratios are context only (raw iceoryx2 itself is many times a socket).
    let targeted = ["12k_1_reader", "12k_2_readers", "256_1_reader", "256_2_readers"].map(|c| format!("ours_vs_raw_iceoryx2_{c}"));
    let met = targeted.iter().all(|k| get(k) >= IPC_VS_RAW_AT_LEAST);
    Ok(json!({
        "bench": "ipc",
        "seconds_per_measurement": duration.as_secs_f64(),
        "rounds": rounds,
        "cpus": thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        "ours": ours_runs,
        "raw_iceoryx2": raw_runs,
        "unix_socket_rmp_serde": socket_runs,
        "ping_pong_ours": [ping_pong(256, duration)?, ping_pong(12 * 1024, duration)?],
        "ratios": ratios,
        "targets": {
            "ours_vs_raw_iceoryx2_at_least": IPC_VS_RAW_AT_LEAST,
            "checked": targeted,
            "met": met,
        },
    }))
}

/// A dataset of `slots` × `steps_per_slot` image steps (`obs_bytes` u8, `action_len` f32
/// actions) written into `dir` as the server writes, and its index.
fn write_image_steps(dir: &std::path::Path, slots: u32, steps_per_slot: u64, obs_bytes: usize, action_len: usize) -> anyhow::Result<crate::index::Index> {
    use proto::wire::{encode_step, step_flags, ActionKind, ObsKind, StepMeta};
    let (mut writer, _) = crate::store::DatasetWriter::open(dir, 256, proto::config::FsyncPolicy::Never)?;
    let mut index = crate::index::Index::default();
    let mut payload = Vec::new();
    let obs: Vec<u8> = (0..obs_bytes).map(|i| (i % 251) as u8).collect();
    let action = vec![0.25f32; action_len];
    for seq in 0..steps_per_slot {
        for slot in 0..slots {
            let meta = StepMeta {
                lease_id: 0,
                episode: 0,
                step_in_episode: seq as u32,
                slot,
                reward: 1.0,
                discount: 1.0,
                flags: if seq == 0 { step_flags::IS_FIRST } else { 0 },
                obs_kind: ObsKind::U8Image,
                action_kind: ActionKind::Continuous,
                obs_len: obs_bytes as u32,
                action_len: action_len as u32,
            };
            payload.resize(meta.payload_len(), 0);
            encode_step(&meta, &obs, &action, &mut payload)?;
            let mut h = FrameHeader::new(PayloadKind::Step, payload.len() as u32);
            h.seq = seq;
            if writer.append(0, slot, &h, &payload)? {
                index.add(&writer.write_chunk(false)?);
            }
        }
    }
    index.add(&writer.write_chunk(true)?);
    Ok(index)
}

/// The sizes [`gather_rows`] copies with: bytes per stored row, slots interleaved per step,
/// steps per window, observation bytes and action length.
#[derive(Clone, Copy)]
struct GatherShape {
    row: usize,
    slots: usize,
    t: usize,
    obs_bytes: usize,
    action_len: usize,
}

/// The fair baseline of the batch cut: the observations and actions of the rows `windows`
/// names, memcpy'd from `source` (rows laid out as stored: step-major, the slots interleaved)
/// into the batch layout's places.
fn gather_rows(
    index: &crate::index::Index,
    windows: &[crate::sampler::WindowStart],
    source: &[u8],
    g: GatherShape,
    layout: &proto::wire::BatchLayout,
    dst: &mut [u8],
) {
    let act = 4 * g.action_len;
    for (i, w) in windows.iter().enumerate() {
        let slot = index.streams[w.stream].1 as usize;
        for k in 0..g.t {
            let seq = index.seq(w.stream, w.start + k as u64) as usize;
            let from = (seq * g.slots + slot) * g.row;
            let to = (i * g.t + k) * g.obs_bytes;
            dst[to..to + g.obs_bytes].copy_from_slice(&source[from..from + g.obs_bytes]);
            let a = layout.action.start + (i * g.t + k) * act;
            dst[a..a + act].copy_from_slice(&source[from + g.obs_bytes..from + g.obs_bytes + act]);
        }
    }
}

/// `bench store`: cutting 16×64 batches of 64×64×3 image steps from stored segments, against a
/// memcpy gather of the same rows from a source as large as the stored steps (and, as context, a
/// cache-resident memcpy of one batch), and the bytes each stored step costs on disk and in
/// the index, against its raw bytes (observation + action + reward + 3 flags).
pub fn store(rounds: usize) -> anyhow::Result<Value> {
    use crate::index::SegmentMaps;
    use crate::sampler::WindowSampler;
    use proto::wire::{ActionKind, BatchLayout, BatchMeta, ObsKind};

    let (b, t, obs_bytes, action_len) = (16usize, 64usize, 64 * 64 * 3, 6usize);
    let slots = 4u32;
    let dir = std::env::temp_dir().join(format!("tandem-bench-store-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let index = write_image_steps(&dir, slots, 2048, obs_bytes, action_len)?;
    let mut maps = SegmentMaps::new(&dir);
    let mut sampler = WindowSampler::new(1);
    sampler.set_spans(crate::views::spans(&crate::views::View::Full, "bench", &index, None, u64::MAX, 0));
    let meta = BatchMeta {
        batch_size: b as u32,
        length: t as u32,
        obs_kind: ObsKind::U8Image,
        action_kind: ActionKind::Continuous,
        obs_bytes: obs_bytes as u32,
        action_len: action_len as u32,
        index: 0,
        running_hash: 0,
    };
    let layout = BatchLayout::of(&meta).expect("small layout");
    let mut out = vec![std::mem::MaybeUninit::<u8>::uninit(); layout.total];
    let src = vec![7u8; layout.total];
    let mut dst = vec![0u8; layout.total];
    // The fair baseline: the same rows gathered by memcpy from a source as large as the stored
    // steps, laid out as they are stored (the slots' steps interleaved, step-major), so it pays
    // the same cache and TLB misses; the cache-resident copy of one batch is kept as context.
    let row = obs_bytes + 4 * action_len + 16;
    let rows = index.len as usize;
    let source: Vec<u8> = (0..rows * row).map(|i| (i % 253) as u8).collect();
    let (mut ours, mut memcpy, mut gather) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..rounds.max(1) {
        let n = 20;
        let drawn: Vec<_> = (0..n).map(|_| sampler.sample_batch(b, t as u64).expect("windows")).collect();
        let start = Instant::now();
        for windows in &drawn {
            let mut pool = crate::batch::Pool { base: (&index, &mut maps), overlay: None };
            crate::batch::assemble(&mut pool, windows, &meta, &layout, &mut out)?;
        }
        ours.push(n as f64 * layout.total as f64 / start.elapsed().as_secs_f64() / 1e9);
        let start = Instant::now();
        for windows in &drawn {
            gather_rows(&index, windows, &source, GatherShape { row, slots: slots as usize, t, obs_bytes, action_len }, &layout, &mut dst);
            std::hint::black_box(&mut dst);
        }
        gather.push(n as f64 * layout.total as f64 / start.elapsed().as_secs_f64() / 1e9);
        let start = Instant::now();
        for _ in 0..n {
            dst.copy_from_slice(&src);
            std::hint::black_box(&mut dst);
        }
        memcpy.push(n as f64 * layout.total as f64 / start.elapsed().as_secs_f64() / 1e9);
    }
    drop(source);
    // The running hash the server adds to every served batch (over the data keys).
    let start = Instant::now();
    std::hint::black_box(proto::wire::batch_hash(proto::wire::HASH_START, &src));
    let hash_gb = layout.total as f64 / start.elapsed().as_secs_f64() / 1e9;
    let stored_steps = index.len;
    let disk: u64 = crate::store::segments(&dir)?.iter().filter_map(|p| std::fs::metadata(p).ok()).map(|m| m.len()).sum();
    let raw_step = obs_bytes + 4 * action_len + 4 + 3;
    let index_bytes_per_step = 24.0;
    let _ = std::fs::remove_dir_all(&dir);
    let (ours_gb, memcpy_gb, gather_gb) = (median(ours.clone()), median(memcpy.clone()), median(gather.clone()));
    let disk_per_step = disk as f64 / stored_steps as f64;
    Ok(json!({
        "bench": "store",
        "batch": format!("{b}x{t} of 64x64x3 u8 + {action_len} f32 actions"),
        "batch_bytes": layout.total,
        "rounds": rounds,
        "sampling_gb_per_s": ours_gb,
        "gather_gb_per_s": gather_gb,
        "sampling_vs_gather": ours_gb / gather_gb,
        "memcpy_gb_per_s": memcpy_gb,
        "sampling_vs_memcpy": ours_gb / memcpy_gb,
        "samples_gb_per_s": ours,
        "samples_gather_gb_per_s": gather,
        "samples_memcpy_gb_per_s": memcpy,
        "baselines": "gather: memcpy of the same rows (observations and actions) from a source as large as the stored steps, laid out as stored; memcpy: one batch copied again and again (cache-resident, context only)",
        "running_hash_gb_per_s": hash_gb,
        "stored_steps": stored_steps,
        "raw_bytes_per_step": raw_step,
        "disk_bytes_per_step": disk_per_step,
        "index_bytes_per_step": index_bytes_per_step,
        "storage_vs_raw": (disk_per_step + index_bytes_per_step) / raw_step as f64,
        "targets": {
            "sampling_vs_gather_at_least": 0.5,
            "storage_vs_raw_at_most": 1.1,
            "met": ours_gb / gather_gb >= 0.5 && (disk_per_step + index_bytes_per_step) / raw_step as f64 <= 1.1,
        },
        "note": "storage is the page-cached segment files (read through memory maps) plus the index; ingest is `bench ingest`",
    }))
}

/// 64×64×3 image steps with 6 continuous actions, as `bench ingest` and `bench store` use.
const IMAGE_OBS_BYTES: usize = 64 * 64 * 3;
const IMAGE_ACTION_LEN: usize = 6;
const INGEST_SLOTS: u32 = 4;

/// One encoded image step of `slot` (the same bytes are republished under rising sequence numbers).
fn image_step(slot: u32) -> anyhow::Result<Vec<u8>> {
    use proto::wire::{encode_step, ActionKind, ObsKind, StepMeta};
    let meta = StepMeta {
        lease_id: 0,
        episode: 0,
        step_in_episode: 1,
        slot,
        reward: 1.0,
        discount: 1.0,
        flags: 0,
        obs_kind: ObsKind::U8Image,
        action_kind: ActionKind::Continuous,
        obs_len: IMAGE_OBS_BYTES as u32,
        action_len: IMAGE_ACTION_LEN as u32,
    };
    let obs: Vec<u8> = (0..IMAGE_OBS_BYTES).map(|i| (i % 251) as u8).collect();
    let mut payload = vec![0u8; meta.payload_len()];
    encode_step(&meta, &obs, &[0.25; IMAGE_ACTION_LEN], &mut payload)?;
    Ok(payload)
}

/// Our ingest path end to end: a writer thread acting as an actor (register, handshake, publish
/// `INGEST_SLOTS` slots round-robin for `duration`, unregister) and the real [`BufferServer`] in
/// another thread, with its own iceoryx2 node as in separate processes. Steps per second from
/// the first publish to the `Unregistered` reply, which comes once every step is validated,
/// sequence-checked, assembled into chunks and written to the segment files. `fsync = "never"`:
/// this measures the ingest path, not the disk.
fn ours_ingest(duration: Duration) -> anyhow::Result<Throughput> {
    use proto::config::{Config, FsyncPolicy};
    use proto::control::{self, ActionSpec, ActorRegistration, ObsSpec, Reply, Request};
    use proto::names::services;
    use proto::transport::ControlClient;

    let ns = bench_namespace("ingest");
    let run_dir = std::env::temp_dir().join(format!("tandem-bench-ingest-{ns}"));
    let _ = std::fs::remove_dir_all(&run_dir);
    let mut config = Config::default();
    config.experiment.namespace = ns.to_string();
    config.experiment.run_dir = run_dir.clone();
    config.buffer.fsync = FsyncPolicy::Never;
    let stop = proto::transport::Stop::new();
    let server = {
        let stop = stop.clone();
        thread::Builder::new().name("ingest-server".into()).spawn(move || -> anyhow::Result<Vec<crate::summary::DatasetSummary>> {
            Ok(crate::server::BufferServer::open(config, crate::metrics::BufferMetrics::new(), stop)?.serve()?)
        })?
    };
    let payloads: Vec<Vec<u8>> = (0..INGEST_SLOTS).map(image_step).collect::<anyhow::Result<_>>()?;
    let t = Transport::open(&ns, &services::actor_process("bench"))?;
    let opts = StreamOptions { max_payload: payloads[0].len(), ..StreamOptions::default() };
    let mut writer = StreamWriter::create(&t, &ns.service(&services::actor_steps("bench")), opts)?;
    let client = ControlClient::create(&t, &ns.service(services::BUFFER_CONTROL), services::BUFFER_SERVER_PROCESS)?;
    let call = |id: u64, request: &Request| -> anyhow::Result<Reply> {
        Ok(control::decode::<Reply>(&client.call(&t, &control::encode(id, request), Duration::from_secs(60))?)?.body)
    };
    let registration = ActorRegistration {
        actor: "bench".into(),
        slots: INGEST_SLOTS,
        env: "bench/image".into(),
        obs: ObsSpec::Image { height: 64, width: 64, channels: 3 },
        action: ActionSpec::Continuous { dim: IMAGE_ACTION_LEN as u32, low: -1.0, high: 1.0 },
        dataset: "bench".into(),
        render: "fast".into(),
        leasable: false,
        run_dir: proto::names::run_dir_identity(&run_dir),
    };
    match call(1, &Request::RegisterActor(registration))? {
        Reply::Registered { .. } => {}
        other => anyhow::bail!("bench ingest: RegisterActor answered {other:?}"),
    }
    writer.wait_for_readers(&t, 1, Duration::from_secs(20))?;
    let mut seq = vec![0u64; INGEST_SLOTS as usize];
    let start = Instant::now();
    let until = start + duration;
    while Instant::now() < until {
        for i in 0..256 {
            let slot = i % INGEST_SLOTS as usize;
            writer.publish(&t, PayloadKind::Step, seq[slot], &payloads[slot])?;
            seq[slot] += 1;
        }
    }
    writer.flush(&t);
    let acknowledged = match call(2, &Request::UnregisterActor { actor: "bench".into(), published: seq.clone() })? {
        Reply::Unregistered { acknowledged, .. } => acknowledged,
        other => anyhow::bail!("bench ingest: UnregisterActor answered {other:?}"),
    };
    let seconds = start.elapsed().as_secs_f64();
    stop.request();
    t.notify(services::BUFFER_SERVER_PROCESS);
    let summaries = server.join().expect("server thread")?;
    let total: u64 = seq.iter().sum();
    anyhow::ensure!(acknowledged == seq, "bench ingest: published {seq:?} per slot but the server acknowledged {acknowledged:?}");
    let stored = summaries.iter().find(|s| s.dataset == "bench").map_or(0, |s| s.steps);
    anyhow::ensure!(stored == total && summaries.iter().all(|s| s.gaps == 0 && s.duplicates == 0), "bench ingest: {total} published, stored {summaries:?}");
    drop(writer);
    drop(t);
    let _ = std::fs::remove_dir_all(&run_dir);
    remove_namespace_files(&ns);
    Ok(throughput(payloads[0].len(), 1, &[(total, seconds)]))
}

/// `bench ingest`'s target: our ingest against the storing subscriber.
pub const INGEST_VS_STORING_AT_LEAST: f64 = 0.7;

/// `bench ingest`: 64×64×3 image steps through our transport into the real server ingest path
/// (see [`ours_ingest`]) against a *storing* subscriber, a raw iceoryx2 subscriber with the same
/// service settings that appends each payload once to a file with the same write settings (page
/// cache, no fsync), in the same run; the bare subscriber, which touches no payload byte, is
/// reported as context. The order rotates from round to round; each ratio is the median of the
/// per-round ratios, as in `bench ipc`.
pub fn ingest(duration: Duration, rounds: usize) -> anyhow::Result<Value> {
    let payload = image_step(0)?.len();
    let (mut ours, mut storing, mut bare) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..rounds.max(1) {
        for k in 0..3 {
            match if std::env::var_os("ONLY_OURS").is_some() {
                0
            } else if std::env::var_os("ONLY_STORING").is_some() {
                1
            } else {
                (round + k) % 3
            } {
                0 => ours.push(ours_ingest(duration)?),
                1 => storing.push(raw_iceoryx2(payload, 1, duration, RawSink::Store).map_err(anyhow::Error::msg)?),
                _ => bare.push(raw_iceoryx2(payload, 1, duration, RawSink::Count).map_err(anyhow::Error::msg)?),
            }
        }
    }
    let paired = |a: &[Throughput], b: &[Throughput]| median(a.iter().zip(b).map(|(x, y)| x.records_per_s / y.records_per_s).collect());
    let rates = |v: &[Throughput]| v.iter().map(|t| t.records_per_s).collect::<Vec<_>>();
    let ratio = paired(&ours, &storing);
    Ok(json!({
        "bench": "ingest",
        "step": format!("64x64x3 u8 image + {IMAGE_ACTION_LEN} f32 actions, {INGEST_SLOTS} slots round-robin"),
        "payload_bytes": payload,
        "seconds_per_measurement": duration.as_secs_f64(),
        "rounds": rounds.max(1),
        "fsync": "never",
        "ours_steps_per_s": median(rates(&ours)),
        "storing_subscriber_steps_per_s": median(rates(&storing)),
        "raw_iceoryx2_steps_per_s": median(rates(&bare)),
        "samples_ours_steps_per_s": rates(&ours),
        "samples_storing_subscriber_steps_per_s": rates(&storing),
        "samples_raw_iceoryx2_steps_per_s": rates(&bare),
        "ours_gb_per_s": median(ours.iter().map(|t| t.gb_per_s).collect()),
        "storing_subscriber_gb_per_s": median(storing.iter().map(|t| t.gb_per_s).collect()),
        "raw_iceoryx2_gb_per_s": median(bare.iter().map(|t| t.gb_per_s).collect()),
        "ingest_vs_storing_subscriber": ratio,
        "ingest_vs_raw_iceoryx2": paired(&ours, &bare),
        "targets": { "ingest_vs_storing_subscriber_at_least": INGEST_VS_STORING_AT_LEAST, "met": ratio >= INGEST_VS_STORING_AT_LEAST },
        "note": "the storing subscriber receives each step and write(2)s its payload into the page cache; ours also validates, sequence-checks, frames and checksums every step, writes whole chunks and acknowledges them. The bare subscriber touches no payload byte (context only)",
    }))
}

/// `bench` (no subcommand): the buffer-server's targets, `ingest` and `store`, and the open time
/// of a dataset of `open_steps` image steps, in one JSON.
pub fn targets(duration: Duration, rounds: usize, open_steps: u64) -> anyhow::Result<Value> {
    let ingest = ingest(duration, rounds)?;
    let store = store(rounds)?;
    let open = open(open_steps, rounds.min(3))?;
    let get = |v: &Value, k: &str| v.get(k).cloned().unwrap_or(Value::Null);
    let met = |v: &Value| v["targets"]["met"].as_bool().unwrap_or(false);
    Ok(json!({
        "bench": "targets",
        "targets": {
            "ingest_vs_storing_subscriber": { "value": get(&ingest, "ingest_vs_storing_subscriber"), "at_least": INGEST_VS_STORING_AT_LEAST },
            "sampling_vs_gather": { "value": get(&store, "sampling_vs_gather"), "at_least": 0.5 },
            "sampling_vs_memcpy": { "value": get(&store, "sampling_vs_memcpy"), "context": "a cache-resident copy of one batch" },
            "storage_vs_raw": { "value": get(&store, "storage_vs_raw"), "at_most": 1.1 },
            "met": met(&ingest) && met(&store),
        },
        "open_s": { "steps": open_steps, "with_index_files": get(&open, "open_s_with_index_files"), "scanning_every_segment": get(&open, "open_s_scanning_every_segment") },
        "ingest": ingest,
        "store": store,
        "open": open,
    }))
}

/// Moves a dataset folder's segment index files into `aside` (and back with `restore`).
fn move_index_files(from: &std::path::Path, to: &std::path::Path) -> anyhow::Result<usize> {
    std::fs::create_dir_all(to)?;
    let mut n = 0;
    for e in std::fs::read_dir(from)?.flatten() {
        if e.path().extension().is_some_and(|x| x == "idx") {
            std::fs::rename(e.path(), to.join(e.file_name()))?;
            n += 1;
        }
    }
    Ok(n)
}

/// What the server does to open a dataset: index every segment, and open the newest for appending
/// (truncating a torn tail). Seconds taken and steps found.
fn open_dataset(dir: &std::path::Path) -> anyhow::Result<(f64, u64)> {
    let start = Instant::now();
    let (index, damaged, _) = crate::index::Index::load_checked(dir)?;
    let _writer = crate::store::DatasetWriter::open(dir, 256, proto::config::FsyncPolicy::Never)?;
    anyhow::ensure!(damaged.is_empty(), "bench open: the written dataset reads as damaged: {damaged:?}");
    Ok((start.elapsed().as_secs_f64(), index.len))
}

/// `bench open`: opening a dataset of `steps` 64×64×3 image steps (4 slots, 256 MiB segments, as
/// the server writes them) with the closed segments' index files, against the same open with
/// those files moved aside (every segment scanned, as before index files existed). The page cache
/// is warm for both (the data was just written); rounds alternate the order; the ratio is the
/// median of per-round ratios.
pub fn open(steps: u64, rounds: usize) -> anyhow::Result<Value> {
    use crate::store::DatasetWriter;
    let dir = std::env::temp_dir().join(format!("tandem-bench-open-{}", std::process::id()));
    let aside = dir.with_extension("idx-aside");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&aside);
    let payloads: Vec<Vec<u8>> = (0..INGEST_SLOTS).map(image_step).collect::<anyhow::Result<_>>()?;
    let gb = steps as f64 * payloads[0].len() as f64 / 1e9;
    eprintln!("bench open: writing {steps} image steps ({gb:.1} GB) to {}", dir.display());
    let (mut writer, _) = DatasetWriter::open(&dir, 256, proto::config::FsyncPolicy::Never)?;
    let written = Instant::now();
    for i in 0..steps {
        let slot = (i % INGEST_SLOTS as u64) as u32;
        let mut h = FrameHeader::new(PayloadKind::Step, payloads[slot as usize].len() as u32);
        h.seq = i / INGEST_SLOTS as u64;
        if writer.append(0, slot, &h, &payloads[slot as usize])? {
            writer.write_chunk(false)?;
        }
        if (i + 1) % (steps / 10).max(1) == 0 {
            eprintln!("bench open: {} of {steps} steps written ({:.0} s)", i + 1, written.elapsed().as_secs_f64());
        }
    }
    writer.write_chunk(true)?;
    drop(writer);
    let segments = crate::store::segments(&dir)?.len();
    let disk: u64 = crate::store::segments(&dir)?.iter().filter_map(|p| std::fs::metadata(p).ok()).map(|m| m.len()).sum();
    let (mut with_files, mut scanning) = (Vec::new(), Vec::new());
    for round in 0..rounds.max(1) {
        for k in 0..2 {
            if (round + k) % 2 == 0 {
                let (s, n) = open_dataset(&dir)?;
                anyhow::ensure!(n == steps, "bench open: {n} steps indexed of {steps}");
                with_files.push(s);
            } else {
                let moved = move_index_files(&dir, &aside)?;
                let (s, n) = open_dataset(&dir)?;
                move_index_files(&aside, &dir)?;
                anyhow::ensure!(n == steps && moved + 1 >= segments, "bench open: {n} steps indexed of {steps}, {moved} index files for {segments} segments");
                scanning.push(s);
            }
        }
        eprintln!("bench open: round {} of {}", round + 1, rounds.max(1));
    }
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&aside);
    let speedup = median(scanning.iter().zip(&with_files).map(|(s, w)| s / w).collect());
    Ok(json!({
        "bench": "open",
        "steps": steps,
        "step": format!("64x64x3 u8 image + {IMAGE_ACTION_LEN} f32 actions, {INGEST_SLOTS} slots"),
        "segments": segments,
        "bytes_on_disk": disk,
        "rounds": rounds.max(1),
        "page_cache": "warm",
        "open_s_with_index_files": median(with_files.clone()),
        "open_s_scanning_every_segment": median(scanning.clone()),
        "samples_open_s_with_index_files": with_files,
        "samples_open_s_scanning_every_segment": scanning,
        "speedup_vs_scanning": speedup,
        "note": "the server's open path: every closed segment read from its index file (28 bytes a step), the newest segment scanned for a torn tail",
    }))
}
