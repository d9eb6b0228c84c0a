use super::sweep::shm_namespace;
use super::*;

#[test]
fn every_shared_memory_file_of_an_opened_namespace_is_private_to_its_user() {
    use std::os::unix::fs::PermissionsExt;
    let ns = Namespace::new(&format!("t{}perm", std::process::id())).unwrap();
    let transport = Transport::open_leaving_signals(&ns, "perm").unwrap();
    let files: Vec<(String, u32)> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_str().and_then(shm_namespace) == Some(ns.as_str()))
        .map(|e| (e.file_name().into_string().unwrap(), e.metadata().unwrap().permissions().mode() & 0o777))
        .collect();
    assert!(files.iter().any(|(name, _)| name.ends_with("global_mgmt")), "the management file is there: {files:?}");
    let open: Vec<String> = files.iter().filter(|(_, mode)| mode & 0o077 != 0).map(|(name, mode)| format!("{name} {mode:o}")).collect();
    assert!(open.is_empty(), "files others can read or write: {open:?}");
    drop(transport);
}

#[test]
fn shared_memory_file_names_give_their_namespace() {
    let hash = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";
    assert_eq!(shm_namespace(&format!("tandem_a_b-1_{hash}_node.0_10_0.global_mgmt")), Some("a_b-1"));
    assert_eq!(shm_namespace(&format!("tandem_x_{hash}_3169132__0.data")), Some("x"));
    assert_eq!(shm_namespace(&format!("tandem_{hash}_1.data")), None, "no namespace before the hash");
    assert_eq!(shm_namespace("tandem_x_buffer-server.stopped"), None);
    assert_eq!(shm_namespace("other_x_1.data"), None);
}

/// A zero (or sub-microsecond) wait used to mean "block until woken" in the socket below the
/// inbox; an idle process then slept until its next notification (seen as an actor that stopped
/// polling for 12 s). It must return at once instead.
#[test]
fn waits_shorter_than_a_microsecond_do_not_block() {
    let ns = Namespace::new(&format!("t{}w", std::process::id())).unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let ns2 = ns.clone();
    std::thread::spawn(move || {
        let transport = Transport::open(&ns2, "waiter").unwrap();
        for d in [Duration::ZERO, Duration::from_nanos(500), Duration::from_micros(1), Duration::from_millis(1)] {
            transport.wait(d).unwrap();
            tx.send(d).unwrap();
        }
    });
    for _ in 0..4 {
        let d = rx.recv_timeout(Duration::from_secs(20)).expect("a short wait blocked");
        assert!(d <= Duration::from_millis(1));
    }
}

fn handshake(writer: &mut StreamWriter, w: &Transport, r: &Transport) -> StreamReader {
    let mut pending = PendingReader::start(r, "t/s", "w", &StreamOptions::default(), Duration::from_secs(10)).unwrap();
    loop {
        pending = match pending.poll(r).unwrap() {
            Polled::Ready(reader) => return reader,
            Polled::Pending(p) => p,
        };
        writer.accept_readers(w).unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// A reader process killed and started again under its name is a new incarnation: the writer
/// tells the two apart (the actor starts a lease only for the holder that reads it now).
#[test]
fn handshakes_name_each_sides_incarnation_and_a_restarted_reader_replaces_its_predecessor() {
    let ns = Namespace::new(&format!("t{}i", std::process::id())).unwrap();
    let w = Transport::open(&ns, "w").unwrap();
    let mut writer = StreamWriter::create(&w, "t/s", StreamOptions::default()).unwrap();
    let first = Transport::open(&ns, "r").unwrap();
    let reader = handshake(&mut writer, &w, &first);
    assert_eq!(reader.writer_incarnation(), w.incarnation());
    assert_eq!(writer.reader_incarnation("r"), Some(first.incarnation()));
    let old = first.incarnation();
    drop(reader);
    drop(first);
    assert_eq!(writer.readers(), ["r"], "a dead reader stays listed until its name says hello again");
    let again = Transport::open(&ns, "r").unwrap();
    assert_ne!(again.incarnation(), old);
    assert_eq!(writer.reader_incarnation("r"), Some(old), "no hello yet: still the predecessor's");
    let _reader = handshake(&mut writer, &w, &again);
    assert_eq!(writer.reader_incarnation("r"), Some(again.incarnation()));
    assert_eq!(writer.readers(), ["r"]);
}
