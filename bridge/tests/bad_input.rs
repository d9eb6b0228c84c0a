//! The home half against a peer that speaks the protocol badly, over a real Zenoh session on
//! loopback: a hello of another version, garbage and truncated frames, a frame of an actor that
//! never registered, an unreadable control request, a learner's request, a request on a link it
//! does not know. Each gets a reason (a refusal, a logged drop) and the half serves on: a proper
//! hello is welcomed after all of them.
use std::time::{Duration, Instant};

use bridge::home::{ControlAnswer, Home, HomeOptions};
use bridge::protocol::{self, Batch, FrameEnvelope, Hello, Keys, Welcome};
use proto::control::{self, ErrorCode, Reply, Request};
use proto::names::Namespace;
use proto::wire::{FrameHeader, PayloadKind};
use zenoh::Wait;

fn ask(session: &zenoh::Session, key: String, payload: Vec<u8>) -> Vec<u8> {
    let replies = session.get(key).payload(payload).timeout(Duration::from_secs(5)).wait().unwrap();
    let reply = replies.recv_timeout(Duration::from_secs(6)).unwrap().expect("an answer");
    reply.result().expect("a reply, not an error").payload().to_bytes().into_owned()
}

fn hello(session: &zenoh::Session, keys: &Keys, hello: &Hello) -> Welcome {
    protocol::decode(&ask(session, keys.key("hello"), protocol::encode(hello)), "welcome").unwrap()
}

fn control_call(session: &zenoh::Session, keys: &Keys, epoch: u64, body: &[u8]) -> ControlAnswer {
    let mut payload = epoch.to_le_bytes().to_vec();
    payload.extend_from_slice(&0u64.to_le_bytes());
    payload.extend_from_slice(body);
    protocol::decode(&ask(session, keys.key("control"), payload), "answer").unwrap()
}

fn refusal(answer: ControlAnswer) -> (ErrorCode, String) {
    let ControlAnswer::Reply(bytes) = answer else { panic!("a refusal in a reply, not {answer:?}") };
    match control::decode::<Reply>(&bytes).unwrap().body {
        Reply::Error(e) => (e.code, e.message),
        other => panic!("an error reply, not {other:?}"),
    }
}

#[test]
fn bad_hellos_frames_and_requests_get_a_reason_and_the_home_half_serves_on() {
    let ns_name = format!("brbad-{}", std::process::id());
    let ns = Namespace::new(&ns_name).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let stop = proto::transport::Stop::new();
    let home = {
        let (stop, endpoint) = (stop.clone(), endpoint.clone());
        let mut config = proto::config::Config::default();
        config.experiment.namespace = ns_name.clone();
        config.experiment.run_dir = std::env::temp_dir().join(format!("tandem-test-{ns_name}"));
        std::thread::spawn(move || {
            let opts = HomeOptions { listen: endpoint, allow_any_address: false, key: None, link_timeout: Duration::from_secs(30) };
            let mut home = Home::open(&config, &opts, stop).unwrap();
            home.run().unwrap();
            home.metrics.summary()
        })
    };
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(t0.elapsed() < Duration::from_secs(20), "the home half never listened");
        std::thread::sleep(Duration::from_millis(50));
    }
    let session = bridge::session::open_remote(&endpoint, None, Duration::from_secs(30)).unwrap();
    let keys = Keys::new(&ns, "hostb");

    let old = Hello { bridge_version: 0, ..Hello::new(&ns, "hostb", 11) };
    assert!(matches!(hello(&session, &keys, &old), Welcome::Refused(why) if why.contains("versions differ")));
    assert_eq!(hello(&session, &keys, &Hello::new(&ns, "hostb", 12)), Welcome::Accepted { epoch: 12 });

    // Frames: garbage; a truncated batch; a well-formed step of an actor that never registered.
    let up = keys.key("up");
    session.put(&up, vec![0xde, 0xad, 0xbe, 0xef, 1, 2, 3]).wait().unwrap();
    let payload = [0u8; 16];
    let header = FrameHeader::new(PayloadKind::Step, payload.len() as u32);
    let mut batch = Batch::default();
    assert!(batch.push(&FrameEnvelope { epoch: 12, n: 0, actor: "nobody", learner: "", header, payload: &payload }).is_none());
    let good = batch.take();
    session.put(&up, good[..good.len() - 5].to_vec()).wait().unwrap();
    session.put(&up, good).wait().unwrap();

    // Control: unreadable bytes; a learner's request; a request on an unknown link.
    let (code, why) = refusal(control_call(&session, &keys, 12, b"\xc1 not msgpack"));
    assert!(code == ErrorCode::Malformed && why.contains("could not read"), "{why}");
    let (code, why) = refusal(control_call(&session, &keys, 12, &control::encode(3, &Request::Ping)));
    assert!(code == ErrorCode::Malformed && why.contains("actors' requests only"), "{why}");
    let (code, _) = refusal(control_call(&session, &keys, 12, &control::encode(4, &Request::Acknowledged { actor: "nobody".into() })));
    assert_eq!(code, ErrorCode::UnknownActor);
    assert_eq!(control_call(&session, &keys, 99, &control::encode(5, &Request::Ping)), ControlAnswer::NotLinked);

    // Still serving.
    assert_eq!(hello(&session, &keys, &Hello::new(&ns, "hostb", 13)), Welcome::Accepted { epoch: 13 });
    stop.request();
    let summary = home.join().unwrap();
    assert_eq!((summary.refused_hellos, summary.links), (1, 2), "{summary:?}");
    // Garbage, the cut batch and the unknown actor's frame.
    assert_eq!(summary.dropped_frames, 3, "{summary:?}");
    assert_eq!(summary.steps_forwarded, 0, "{summary:?}");
}
