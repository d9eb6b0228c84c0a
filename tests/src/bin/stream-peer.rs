//! A process at one end of a proto stream, for the transport's integration tests.
//!
//! ```text
//! stream-peer write NAMESPACE SERVICE COUNT PAYLOAD_BYTES READERS [INTERVAL_US]
//! stream-peer read  NAMESPACE SERVICE WRITER_PROCESS NAME LAST_SEQ [DELAY_MS_PER_64]
//! stream-peer control NAMESPACE garbage|old-version|ping
//! ```
//! `control` sends one request to the buffer-server's control service (malformed on purpose, or a
//! ping) and prints the decoded reply as `{"reply": "<debug>"}`.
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

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let ns = Namespace::new(&args[1])?;
    let service = ns.service(args.get(2).map_or("", String::as_str));
    let opts = StreamOptions { max_payload: 1 << 16, ..StreamOptions::default() };
    match args[0].as_str() {
        "write" => {
            let count: u64 = args[3].parse()?;
            let len: usize = args[4].parse()?;
            let readers: usize = args[5].parse()?;
            let interval = Duration::from_micros(args.get(6).map(|a| a.parse()).transpose()?.unwrap_or(0));
            let transport = Transport::open(&ns, "writer")?;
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
        }
        "read" => {
            let writer_process = &args[3];
            let name = &args[4];
            let last: u64 = args[5].parse()?;
            let delay = Duration::from_millis(args.get(6).map(|a| a.parse()).transpose()?.unwrap_or(0));
            let transport = Transport::open(&ns, name)?;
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
        }
        "control" => {
            let transport = Transport::open(&ns, "control-peer")?;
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
                other => anyhow::bail!("unknown control case {other:?}"),
            };
            let reply = client.call(&transport, &body, Duration::from_secs(30))?;
            let decoded = proto::control::decode::<proto::control::Reply>(&reply)?;
            println!("{}", serde_json::json!({ "reply": format!("{:?}", decoded.body) }));
        }
        other => anyhow::bail!("unknown mode {other:?}: use write, read or control"),
    }
    Ok(())
}
