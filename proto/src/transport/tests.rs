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

fn thread_cpu_time() -> Duration {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes the timespec it is given.
    assert_eq!(unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) }, 0);
    Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
}

/// A writer held back by a slow reader sleeps between its retries: iceoryx2 alone yields up to
/// 10 000 times per blocked send, so a writer kept at a full buffer by a reader that frees a slot
/// now and then spun all the while (a bench actor took a third of two cores from the bridge it
/// waited on).
#[test]
fn a_writer_held_back_by_a_slow_reader_leaves_the_cpu_to_it() {
    let ns = Namespace::new(&format!("t{}bp", std::process::id())).unwrap();
    let opts = StreamOptions { max_payload: 64, ..StreamOptions::default() };
    let (frames, slow) = (opts.reader_buffer + 800, 800);
    let ns2 = ns.clone();
    let wopts = opts.clone();
    let writer = std::thread::spawn(move || {
        let w = Transport::open_leaving_signals(&ns2, "w").unwrap();
        let mut writer = StreamWriter::create(&w, "t/s", wopts).unwrap();
        writer.wait_for_readers(&w, 1, Duration::from_secs(20)).unwrap();
        let (wall, cpu) = (Instant::now(), thread_cpu_time());
        for seq in 0..frames as u64 {
            writer.publish(&w, PayloadKind::Step, seq, &[0u8; 64]).unwrap();
        }
        writer.flush(&w);
        (wall.elapsed(), thread_cpu_time() - cpu)
    });
    let r = Transport::open_leaving_signals(&ns, "r").unwrap();
    let mut pending = PendingReader::start(&r, "t/s", "w", &opts, Duration::from_secs(20)).unwrap();
    let mut reader = loop {
        pending = match pending.poll(&r).unwrap() {
            Polled::Ready(reader) => break reader,
            Polled::Pending(p) => p,
        };
        std::thread::sleep(Duration::from_millis(1));
    };
    // The buffer fills at once; then the reader frees a slot every 300 µs for `slow` frames.
    std::thread::sleep(Duration::from_millis(50));
    let mut read = 0;
    while read < frames {
        if reader.recv(&r, Duration::from_secs(10)).unwrap().is_some() {
            read += 1;
        }
        if read < slow {
            std::thread::sleep(Duration::from_micros(300));
        }
    }
    let (wall, cpu) = writer.join().unwrap();
    assert!(wall > Duration::from_millis(200), "the reader held the writer back ({wall:?})");
    assert!(cpu < wall / 4, "the blocked writer used {cpu:?} of CPU in {wall:?}");
}
