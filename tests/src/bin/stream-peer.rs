//! A process at one end of a proto stream, for the transport's integration tests.
//!
//! ```text
//! stream-peer write NAMESPACE SERVICE COUNT PAYLOAD_BYTES READERS [INTERVAL_US]
//! stream-peer read  NAMESPACE SERVICE WRITER_PROCESS NAME LAST_SEQ [DELAY_MS_PER_64]
//! stream-peer control NAMESPACE garbage|old-version|ping
//! stream-peer hold NAMESPACE FILE
//! stream-peer batch NAMESPACE LEARNER DATASET VIEW MODE COUNT B T [TIMEOUT_MS]   (MODE: sample | record:NAME | replay:NAME)
//! ```
//! `batch` is a minimal learner: it connects to its batch stream, asks for COUNT batches, checks
//! each against its layout and prints `{"batches", "hashes" (per batch, over the data keys),
//! "running_hash" (its own), "server_hash" (the server's), "rows_consecutive", "first_flags_ok",
//! "streams" (distinct `stream` keys seen, sorted), "min_seq", "max_seq", "windows" ([stream, first
//! seq] of every row, in order)}`; `rows_consecutive`:
//! every row is consecutive sequence numbers of one stream.
//! `batch` names its run folder (the server refuses another experiment's) as `$TANDEM_RUN_DIR`, by
//! default the test harness's `<temp>/tandem-test-<NAMESPACE>`.
//! `control` sends one request to the buffer-server's control service (malformed on purpose, or a
//! ping) and prints the decoded reply as `{"reply": "<debug>"}`.
//! `hold` serves the buffer-server's control service as process `buffer-server` and never replies:
//! it keeps every request it takes and writes how many to FILE (a server that hangs, to be killed).
//! The writer is process `writer`; it waits for READERS handshakes, then publishes COUNT frames whose
//! payload encodes their stream_seq. A reader stops after frame LAST_SEQ (or 20 s of silence) and
//! prints one JSON line: what it received, and whether every payload matched its sequence number.
use std::time::{Duration, Instant};

use proto::names::Namespace;
use proto::transport::{StreamOptions, StreamReader, StreamWriter, Transport};
use proto::wire::PayloadKind;

fn payload_for(seq: u64, len: usize) -> Vec<u8> {
    let mut p = vec![(seq % 251) as u8; len.max(8)];
    p[..8].copy_from_slice(&seq.to_le_bytes());
    p.truncate(len.max(8));
    p
}

/// The run folder a `batch` peer names: `$TANDEM_RUN_DIR`, or the harness's folder of `ns`.
fn run_dir_identity(ns: &Namespace) -> String {
    let dir = std::env::var_os("TANDEM_RUN_DIR").map_or_else(|| std::env::temp_dir().join(format!("tandem-test-{ns}")), std::path::PathBuf::from);
    proto::names::run_dir_identity(&dir)
}

/// The options of the `write` and `read` peers' stream.
fn stream_options() -> StreamOptions {
    StreamOptions { max_payload: 1 << 16, ..StreamOptions::default() }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let ns = Namespace::new(&args[1])?;
    let mode = match args[0].as_str() {
        "write" => write,
        "read" => read,
        "control" => control,
        "hold" => hold_requests,
        "batch" => batch,
        other => anyhow::bail!("unknown mode {other:?}: use write, read, control, hold or batch"),
    };
    mode(&ns, &args)
}

/// `write`: publishes COUNT frames once READERS readers are connected.
fn write(ns: &Namespace, args: &[String]) -> anyhow::Result<()> {
    let (service, opts) = (ns.service(&args[2]), stream_options());
    let count: u64 = args[3].parse()?;
    let len: usize = args[4].parse()?;
    let readers: usize = args[5].parse()?;
    let interval = Duration::from_micros(args.get(6).map(|a| a.parse()).transpose()?.unwrap_or(0));
    let transport = Transport::open(ns, "writer")?;
    let mut writer = StreamWriter::create(&transport, &service, opts)?;
    writer.wait_for_readers(&transport, readers, Duration::from_secs(30))?;
    eprintln!("writer: {readers} reader(s) connected");
    for seq in 0..count {
        let p = payload_for(seq, len);
        writer.publish(&transport, PayloadKind::Raw, seq, &p)?;
        if !interval.is_zero() {
            writer.flush(&transport);
            std::thread::sleep(interval);
        }
    }
    writer.flush(&transport);
    // Keep serving hellos and stay alive until readers have drained what is queued for them.
    let linger = if std::env::var_os("STREAM_PEER_NO_LINGER").is_some() { 0 } else { 2 };
    let until = Instant::now() + Duration::from_secs(linger);
    while Instant::now() < until {
        writer.accept_readers(&transport)?;
        transport.wait(Duration::from_millis(50))?;
    }
    println!("{{\"published\":{count},\"resends\":{}}}", writer.resends);
    Ok(())
}

/// `read`: reads until frame LAST_SEQ and prints what arrived.
fn read(ns: &Namespace, args: &[String]) -> anyhow::Result<()> {
    let (service, opts) = (ns.service(&args[2]), stream_options());
    let writer_process = &args[3];
    let name = &args[4];
    let last: u64 = args[5].parse()?;
    let delay = Duration::from_millis(args.get(6).map(|a| a.parse()).transpose()?.unwrap_or(0));
    let transport = Transport::open(ns, name)?;
    let mut reader = StreamReader::connect(&transport, &service, writer_process, &opts, Duration::from_secs(30))?;
    eprintln!("{name}: promised from {}", reader.first_promised());
    let mut first = None;
    let mut prev: Option<u64> = None;
    let mut in_order = true;
    let mut payload_ok = true;
    let mut received = 0u64;
    while let Some(frame) = reader.recv(&transport, Duration::from_secs(20))? {
        let h = *frame.header();
        let p = frame.payload();
        payload_ok &= p == payload_for(h.stream_seq, p.len()).as_slice() && h.seq == h.stream_seq;
        first.get_or_insert(h.stream_seq);
        if let Some(prev) = prev {
            in_order &= h.stream_seq == prev + 1;
        }
        prev = Some(h.stream_seq);
        received += 1;
        drop(frame);
        if !delay.is_zero() && received.is_multiple_of(64) {
            std::thread::sleep(delay);
        }
        if h.stream_seq >= last {
            break;
        }
    }
    let s = reader.stats();
    println!(
        "{{\"name\":\"{name}\",\"first_promised\":{},\"first\":{},\"last\":{},\"received\":{received},\"in_order\":{in_order},\"payload_ok\":{payload_ok},\"gaps\":{},\"redelivered\":{},\"unpromised\":{},\"invalid\":{}}}",
        reader.first_promised(),
        first.map_or(-1, |v| v as i64),
        prev.map_or(-1, |v| v as i64),
        s.gaps,
        s.redelivered,
        s.unpromised,
        s.invalid
    );
    Ok(())
}

/// `control`: sends one control request and prints the reply.
fn control(ns: &Namespace, args: &[String]) -> anyhow::Result<()> {
    let transport = Transport::open(ns, "control-peer")?;
    let client = proto::transport::ControlClient::create(
        &transport,
        &ns.service(proto::names::services::BUFFER_CONTROL),
        proto::names::services::BUFFER_SERVER_PROCESS,
    )?;
    let body = match args[2].as_str() {
        "garbage" => vec![0xc1, 0xff, 0x00, 0x13],
        "old-version" => {
            #[derive(serde::Serialize)]
            struct Old {
                version: u16,
                id: u64,
                body: proto::control::Request,
            }
            rmp_serde::to_vec_named(&Old { version: 0, id: 9, body: proto::control::Request::Ping })?
        }
        "ping" => proto::control::encode(1, &proto::control::Request::Ping),
        // A batch request as a client in another language could send it: a view that is none.
        "bad-view" => {
            #[derive(serde::Serialize)]
            enum Foreign {
                Batch { learner: String, dataset: String, view: String, mode: proto::control::BatchMode, batch_size: u32, batch_length: u32, timeout_ms: u64 },
            }
            let body = Foreign::Batch {
                learner: "foreign".into(),
                dataset: "pipeline".into(),
                view: "no_such_view".into(),
                mode: proto::control::BatchMode::Sample,
                batch_size: 4,
                batch_length: 16,
                timeout_ms: 0,
            };
            proto::control::encode(1, &body)
        }
        other => anyhow::bail!("unknown control case {other:?}"),
    };
    let reply = client.call(&transport, &body, Duration::from_secs(30))?;
    let decoded = proto::control::decode::<proto::control::Reply>(&reply)?;
    println!("{}", serde_json::json!({ "reply": format!("{:?}", decoded.body) }));
    Ok(())
}

/// `hold`: takes control requests and never replies (a hung server, to be killed).
fn hold_requests(ns: &Namespace, args: &[String]) -> anyhow::Result<()> {
    let transport = Transport::open(ns, proto::names::services::BUFFER_SERVER_PROCESS)?;
    let server = proto::transport::ControlServer::create(&transport, &ns.service(proto::names::services::BUFFER_CONTROL))?;
    let mut held = Vec::new();
    loop {
        while let Some(call) = server.try_recv()? {
            held.push(call);
            std::fs::write(&args[2], held.len().to_string())?;
        }
        transport.wait(Duration::from_millis(20))?;
    }
}

/// `batch`: a minimal learner: COUNT batches, each checked against its layout.
fn batch(ns: &Namespace, args: &[String]) -> anyhow::Result<()> {
    use proto::control::{BatchMode, BatchRequest, Reply, Request};
    use proto::wire::{batch_hash, BatchView, BATCH_META_BYTES, HASH_START};
    let (learner, dataset, mode) = (&args[2], &args[3], &args[5]);
    let view: proto::regime::View = args[4].parse()?;
    let count: u64 = args[6].parse()?;
    let (b, t): (u32, u32) = (args[7].parse()?, args[8].parse()?);
    let timeout_ms: u64 = args.get(9).map(|a| a.parse()).transpose()?.unwrap_or(30_000);
    let transport = Transport::open(ns, &format!("learner-{learner}"))?;
    let control = proto::transport::ControlClient::create(
        &transport,
        &ns.service(proto::names::services::BUFFER_CONTROL),
        proto::names::services::BUFFER_SERVER_PROCESS,
    )?;
    if let Some(recording) = mode.strip_prefix("unopened-record:") {
        // One Record request without OpenBatches: the reply, as debug text.
        let req = Request::Batch(BatchRequest {
            learner: learner.clone(),
            dataset: dataset.clone(),
            view: view.clone(),
            mode: BatchMode::Record { recording: recording.into(), at: None },
            batch_size: b,
            batch_length: t,
            timeout_ms,
        });
        let reply = control.call(&transport, &proto::control::encode(0, &req), Duration::from_secs(60))?;
        println!("{}", serde_json::json!({ "reply": format!("{:?}", proto::control::decode::<Reply>(&reply)?.body) }));
        return Ok(());
    }
    let open = control.call(
        &transport,
        &proto::control::encode(0, &Request::OpenBatches { learner: learner.clone(), running_hash: None, run_dir: run_dir_identity(ns) }),
        Duration::from_secs(30),
    )?;
    let service = match proto::control::decode::<Reply>(&open)?.body {
        Reply::BatchesOpen { service } => service,
        other => anyhow::bail!("OpenBatches: {other:?}"),
    };
    let mut reader =
        StreamReader::connect(&transport, &service, proto::names::services::BUFFER_SERVER_PROCESS, &StreamOptions::for_batches(), Duration::from_secs(30))?;
    let (mut hashes, mut running, mut server_hash) = (Vec::new(), HASH_START, 0u64);
    let (mut rows_consecutive, mut first_flags_ok) = (true, true);
    let (mut streams, mut min_seq, mut max_seq) = (std::collections::BTreeSet::new(), u64::MAX, 0u64);
    let mut windows = Vec::new();
    for i in 0..count {
        let mode = match mode.split_once(':') {
            None if mode == "sample" => BatchMode::Sample,
            Some(("record", name)) => BatchMode::Record { recording: name.into(), at: None },
            // `record-at:<name>:<n>`: the i-th request says it is at batch n + i.
            Some(("record-at", rest)) => {
                let (name, n) = rest.split_once(':').ok_or_else(|| anyhow::anyhow!("record-at:<name>:<n>"))?;
                BatchMode::Record { recording: name.into(), at: Some(n.parse::<u64>()? + i) }
            }
            Some(("replay", name)) => BatchMode::Replay { recording: name.into(), index: i },
            _ => anyhow::bail!("bad mode {mode:?}"),
        };
        let req = Request::Batch(BatchRequest {
            learner: learner.clone(),
            dataset: dataset.clone(),
            view: view.clone(),
            mode,
            batch_size: b,
            batch_length: t,
            timeout_ms,
        });
        let reply = control.call(&transport, &proto::control::encode(i, &req), Duration::from_secs(60))?;
        let ready = match proto::control::decode::<Reply>(&reply)?.body {
            Reply::Batch(r) => r,
            other => anyhow::bail!("batch {i}: {other:?}"),
        };
        server_hash = ready.running_hash;
        let r = &mut reader;
        let frame = r.recv(&transport, Duration::from_secs(30))?.ok_or_else(|| anyhow::anyhow!("batch {i} did not arrive"))?;
        let v = BatchView::decode(frame.payload())?;
        anyhow::ensure!(v.meta.batch_size == b && v.meta.length == t, "batch {i} has shape {}x{}", v.meta.batch_size, v.meta.length);
        let data = &v.bytes[BATCH_META_BYTES..];
        hashes.push(format!("{:016x}", batch_hash(HASH_START, data)));
        running = batch_hash(running, data);
        anyhow::ensure!(v.meta.running_hash == server_hash, "meta hash differs from the reply's");
        let obs = v.key(&v.layout.obs);
        let first = v.key(&v.layout.is_first);
        let stream_key = v.key(&v.layout.stream);
        let step_obs = v.meta.obs_bytes as usize;
        for row in 0..b as usize {
            let i0 = row * t as usize;
            windows.push((u32::from_le_bytes(stream_key[4 * i0..4 * i0 + 4].try_into()?), v.seq(row, 0)));
            for k in 0..t as usize {
                let i = row * t as usize + k;
                streams.insert(u32::from_le_bytes(stream_key[4 * i..4 * i + 4].try_into()?));
                (min_seq, max_seq) = (min_seq.min(v.seq(row, k)), max_seq.max(v.seq(row, k)));
                let same_stream = k == 0 || stream_key[4 * i..4 * i + 4] == stream_key[4 * (i - 1)..4 * i];
                if k > 0 && (v.seq(row, k) != v.seq(row, k - 1) + 1 || !same_stream) {
                    rows_consecutive = false;
                }
                // toy/corridor: the last observation value (time left) is 1.0 exactly on is_first.
                if v.meta.obs_kind == proto::wire::ObsKind::F32Vector {
                    let o = &obs[i * step_obs..(i + 1) * step_obs];
                    let last = f32::from_le_bytes(o[step_obs - 4..].try_into()?);
                    first_flags_ok &= (last == 1.0) == (first[i] == 1);
                }
            }
        }
    }
    println!(
        "{}",
        serde_json::json!({
            "batches": hashes.len(),
            "hashes": hashes,
            "running_hash": format!("{running:016x}"),
            "server_hash": format!("{server_hash:016x}"),
            "rows_consecutive": rows_consecutive,
            "first_flags_ok": first_flags_ok,
            "streams": streams,
            "min_seq": min_seq,
            "max_seq": max_seq,
            "windows": windows,
        })
    );
    Ok(())
}
