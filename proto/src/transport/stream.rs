//! Streams: publish–subscribe of frames with a handshake, retry-until-delivered and resend after a
//! stalled reader (see the module above).

use super::*;

/// Settings shared by the writer and readers of a stream; both sides must use the same values.
#[derive(Debug, Clone)]
pub struct StreamOptions {
    /// Largest payload a frame may carry, in bytes.
    pub max_payload: usize,
    /// Frames a reader can hold before the writer blocks.
    pub reader_buffer: usize,
    /// Most readers at once.
    pub max_readers: usize,
    /// The writer wakes readers at least every this many frames (and on [`StreamWriter::flush`]).
    /// Must not exceed `reader_buffer`, or a sleeping reader could leave the writer blocked.
    pub notify_every: u32,
    /// How long a blocked send waits on one reader before the writer checks for dead readers and resends.
    pub stall_timeout: Duration,
    /// If set, a frame that could not be delivered within this time fails with an error instead
    /// of blocking on (a server must not hang on one client). `None`: block as long as it takes.
    pub give_up_after: Option<Duration>,
    /// Let the writer's shared memory grow (power-of-two steps) when a frame exceeds `max_payload`.
    pub growable: bool,
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self {
            max_payload: 1 << 16,
            reader_buffer: 256,
            max_readers: 8,
            notify_every: 64,
            stall_timeout: Duration::from_secs(1),
            give_up_after: None,
            growable: false,
        }
    }
}

impl StreamOptions {
    /// A learner's action stream to the actors it leases: small frames, every flush wakes the
    /// actors, and the learner gives up on an actor that does not read within 10 s.
    pub fn for_actions() -> Self {
        Self { max_payload: 4096, give_up_after: Some(Duration::from_secs(10)), ..Self::default() }
    }

    /// The batch stream of one learner: large frames (memory grows with the largest batch), few in
    /// flight, every frame wakes the reader, and the server gives up on a learner that does not
    /// read within 10 s.
    pub fn for_batches() -> Self {
        Self {
            max_payload: 1 << 20,
            growable: true,
            reader_buffer: 2,
            max_readers: 2,
            notify_every: 1,
            stall_timeout: Duration::from_millis(500),
            give_up_after: Some(Duration::from_secs(10)),
        }
    }
}

impl StreamOptions {
    /// An Active learner's world-model stream to its `tandem_same_wm` twins: one frame per
    /// update (memory grows with the model), at most two in flight per reader (back-pressure, no
    /// update skipped). A send that a reader has not taken within `stall_timeout` returns
    /// [`TransportError::Stalled`], so the writer can keep its other duties while it waits and
    /// publish the frame again.
    pub fn for_world_models() -> Self {
        Self {
            max_payload: 1 << 20,
            growable: true,
            reader_buffer: 2,
            max_readers: 4,
            notify_every: 1,
            stall_timeout: Duration::from_millis(500),
            give_up_after: Some(Duration::ZERO),
        }
    }
}

/// Hello of a reader: where to wake it.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("tandem::StreamHello")]
pub struct StreamHello {
    /// The reader process's [`Transport::incarnation`].
    pub incarnation: u64,
    pub inbox_len: u32,
    pub inbox: [u8; 64],
}

/// Answer to a hello: the writer's epoch and the first frame promised to the reader.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
#[type_name("tandem::StreamWelcome")]
pub struct StreamWelcome {
    pub epoch: u64,
    pub first_stream_seq: u64,
    /// The writer process's [`Transport::incarnation`].
    pub writer_incarnation: u64,
}

pub(super) fn stream_service(
    transport: &Transport,
    service: &str,
    opts: &StreamOptions,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>, TransportError> {
    transport
        .node()
        .service_builder(&service_name(service)?)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .payload_alignment(Alignment::new(8).expect("8 is a power of two"))
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(opts.reader_buffer)
        .subscriber_max_borrowed_samples(opts.reader_buffer.min(64))
        .max_subscribers(opts.max_readers)
        .max_publishers(2)
        .open_or_create()
        .map_err(|e| setup("stream", service, e))
}

pub(super) fn hello_service(
    transport: &Transport,
    service: &str,
) -> Result<iceoryx2::service::port_factory::request_response::PortFactory<Ipc, StreamHello, (), StreamWelcome, ()>, TransportError> {
    let name = format!("{service}/hello");
    transport
        .node()
        .service_builder(&service_name(&name)?)
        .request_response::<StreamHello, StreamWelcome>()
        .max_clients(16)
        .max_servers(2)
        .open_or_create()
        .map_err(|e| setup("stream hello service", &name, e))
}

/// The single writer of a stream.
pub struct StreamWriter {
    service: String,
    opts: StreamOptions,
    publisher: Publisher<Ipc, [u8], FrameHeader>,
    hello: Server<Ipc, StreamHello, (), StreamWelcome, ()>,
    /// Inboxes of the readers that completed the handshake.
    readers: Vec<String>,
    /// The incarnation of each reader's latest handshake: a reader that died stays in `readers`
    /// until a process of its name says hello again.
    reader_incarnations: HashMap<String, u64>,
    /// This process's incarnation, sent in welcomes.
    incarnation: u64,
    epoch: u64,
    next_stream_seq: u64,
    since_notify: u32,
    /// Readers the last frame reached (0: nobody is listening any more).
    last_recipients: usize,
    /// Number of resends after a stalled reader (diagnostics).
    pub resends: u64,
    /// Whether `publish` answers pending hellos itself (see [`StreamWriter::accept_only_when_asked`]).
    auto_accept: bool,
}

impl StreamWriter {
    pub fn create(transport: &Transport, service: &str, opts: StreamOptions) -> Result<Self, TransportError> {
        assert!(opts.notify_every as usize <= opts.reader_buffer, "notify_every must not exceed reader_buffer");
        let ps = stream_service(transport, service, &opts)?;
        let stall = opts.stall_timeout;
        let publisher = ps
            .publisher_builder()
            .initial_max_slice_len(opts.max_payload)
            .allocation_strategy(if opts.growable { AllocationStrategy::PowerOfTwo } else { AllocationStrategy::Static })
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(
                move |info: &iceoryx2::port::BackpressureInfo| {
                    if info.elapsed_time > stall {
                        BackpressureAction::DiscardDataAndFail
                    } else {
                        BackpressureAction::Retry
                    }
                },
            )
            .create()
            .map_err(|e| setup("stream writer", service, e))?;
        let hello = hello_service(transport, service)?.server_builder().create().map_err(|e| setup("stream hello server", service, e))?;
        Ok(Self {
            service: service.to_owned(),
            opts,
            publisher,
            hello,
            readers: Vec::new(),
            reader_incarnations: HashMap::new(),
            incarnation: transport.incarnation(),
            epoch: random_u64(),
            next_stream_seq: 0,
            since_notify: 0,
            last_recipients: 0,
            resends: 0,
            auto_accept: true,
        })
    }

    pub fn service(&self) -> &str {
        &self.service
    }

    /// Readers that completed the handshake (by inbox).
    pub fn readers(&self) -> &[String] {
        &self.readers
    }

    /// The incarnation of the process `inbox` at its latest handshake (see
    /// [`Transport::incarnation`]): whether the reader of that name is the process now running, or
    /// a predecessor that died.
    pub fn reader_incarnation(&self, inbox: &str) -> Option<u64> {
        self.reader_incarnations.get(inbox).copied()
    }

    /// How many readers the last published frame reached. 0 after a handshake means every reader
    /// is gone (e.g. the buffer-server died): what was published since is not promised to anyone.
    pub fn last_recipients(&self) -> usize {
        self.last_recipients
    }

    /// Forgets the readers that completed a handshake, so [`StreamWriter::wait_for_readers`] waits
    /// for new ones (after the old ones died).
    pub fn forget_readers(&mut self) {
        self.readers.clear();
        self.reader_incarnations.clear();
    }

    /// Readers are accepted only by [`StreamWriter::accept_readers`], never inside `publish`: the
    /// writer then decides what a new reader gets first (the world-model stream resends its kept
    /// frames to a restarted twin before the next one).
    pub fn accept_only_when_asked(&mut self) {
        self.auto_accept = false;
    }

    /// The `stream_seq` the next frame will get.
    pub fn next_stream_seq(&self) -> u64 {
        self.next_stream_seq
    }

    /// Answers pending hellos: connects to the new readers and promises them the next frame on.
    pub fn accept_readers(&mut self, transport: &Transport) -> Result<usize, TransportError> {
        let mut accepted = 0;
        loop {
            let request = self.hello.receive().map_err(|e| TransportError::Receive { service: self.service.clone(), detail: format!("{e:?}") })?;
            let Some(request) = request else { break };
            let hello = *request.payload();
            let len = (hello.inbox_len as usize).min(hello.inbox.len());
            let Ok(inbox) = std::str::from_utf8(&hello.inbox[..len]).map(str::to_owned) else {
                tracing::warn!(service = %self.service, "ignored a hello with a non-UTF-8 inbox name");
                continue;
            };
            // Connect before promising: frames sent from here on reach the new subscriber.
            self.publisher.update_connections().map_err(|e| setup("stream connection", &self.service, e))?;
            let welcome = StreamWelcome { epoch: self.epoch, first_stream_seq: self.next_stream_seq, writer_incarnation: self.incarnation };
            if request.send_copy(welcome).is_err() {
                continue;
            }
            transport.notify(&inbox);
            self.reader_incarnations.insert(inbox.clone(), hello.incarnation);
            if !self.readers.contains(&inbox) {
                self.readers.push(inbox);
            }
            accepted += 1;
        }
        Ok(accepted)
    }

    /// Blocks until `n` readers completed the handshake, serving hellos meanwhile.
    pub fn wait_for_readers(&mut self, transport: &Transport, n: usize, timeout: Duration) -> Result<(), TransportError> {
        let deadline = Instant::now() + timeout;
        loop {
            self.accept_readers(transport)?;
            if self.readers.len() >= n {
                return Ok(());
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(timeout_error("readers", self.service.clone(), transport, timeout));
            }
            transport.wait((deadline - now).min(Duration::from_millis(100)))?;
        }
    }

    /// Publishes one frame. Blocks while a reader's buffer is full (backpressure, never overwrite).
    /// Returns the frame's `stream_seq`.
    pub fn publish(&mut self, transport: &Transport, kind: PayloadKind, seq: u64, payload: &[u8]) -> Result<u64, TransportError> {
        // SAFETY: the closure initialises all `payload.len()` bytes of the loan.
        unsafe {
            self.publish_in_place(transport, kind, seq, payload.len(), |out| {
                std::ptr::copy_nonoverlapping(payload.as_ptr(), out.as_mut_ptr().cast::<u8>(), payload.len());
            })
        }
    }

    /// Publishes one frame of `len` bytes that `fill` writes directly into shared memory (no copy).
    /// `fill` may be called again if the frame has to be resent after a stalled reader.
    ///
    /// # Safety
    /// `fill` must initialise every one of the `len` bytes it is given.
    pub unsafe fn publish_in_place(
        &mut self,
        transport: &Transport,
        kind: PayloadKind,
        seq: u64,
        len: usize,
        mut fill: impl FnMut(&mut [std::mem::MaybeUninit<u8>]),
    ) -> Result<u64, TransportError> {
        if len > self.opts.max_payload && !self.opts.growable {
            return Err(TransportError::Send {
                service: self.service.clone(),
                detail: format!("payload of {len} bytes exceeds the stream's max_payload {}", self.opts.max_payload),
            });
        }
        if self.since_notify == 0 && self.auto_accept {
            self.accept_readers(transport)?;
        }
        let mut header = FrameHeader::new(kind, len as u32);
        header.epoch = self.epoch;
        header.stream_seq = self.next_stream_seq;
        header.seq = seq;
        // Set at the first failed delivery only: the common path reads no clock.
        let mut stalled_since: Option<Instant> = None;
        loop {
            let mut sample =
                self.publisher.loan_slice_uninit(len).map_err(|e| TransportError::Send { service: self.service.clone(), detail: format!("loan: {e:?}") })?;
            *sample.user_header_mut() = header;
            fill(sample.payload_mut());
            // SAFETY: the caller's contract: `fill` initialised all `len` bytes.
            let sample = unsafe { sample.assume_init() };
            match sample.send() {
                Ok(n) => {
                    self.last_recipients = n;
                    break;
                }
                Err(iceoryx2::port::SendError::UnableToDeliver) => {
                    // A reader stalled past stall_timeout: maybe it died. Clean up and resend; readers
                    // that already have this frame drop the copy by its stream_seq.
                    self.resends += 1;
                    let cleaned = transport.cleanup_dead_nodes();
                    self.notify_readers(transport);
                    if transport.termination_requested() {
                        return Err(TransportError::Terminated);
                    }
                    // The first failure came after one stall_timeout already.
                    let since = *stalled_since.get_or_insert_with(|| Instant::now() - self.opts.stall_timeout);
                    if self.opts.give_up_after.is_some_and(|limit| since.elapsed() > limit) {
                        return Err(TransportError::Stalled { service: self.service.clone(), waited: since.elapsed() });
                    }
                    tracing::debug!(service = %self.service, cleaned, "reader stalled; resending");
                }
                Err(e) => return Err(TransportError::Send { service: self.service.clone(), detail: format!("{e:?}") }),
            }
        }
        self.next_stream_seq += 1;
        self.since_notify += 1;
        if self.since_notify >= self.opts.notify_every {
            self.notify_readers(transport);
        }
        Ok(header.stream_seq)
    }

    /// Wakes all readers now (call after the last frame of a burst).
    pub fn flush(&mut self, transport: &Transport) {
        self.notify_readers(transport);
    }

    fn notify_readers(&mut self, transport: &Transport) {
        for r in &self.readers {
            transport.notify(r);
        }
        self.since_notify = 0;
    }
}

/// Counters of a [`StreamReader`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReaderStats {
    /// Frames handed to the caller.
    pub delivered: u64,
    /// Frames dropped because their `stream_seq` was already delivered (resends).
    pub redelivered: u64,
    /// Frames missing between two delivered ones (should stay 0).
    pub gaps: u64,
    /// Frames dropped because they preceded the promise of the handshake.
    pub unpromised: u64,
    /// Frames that failed header validation.
    pub invalid: u64,
    /// Times the writer restarted (a new epoch).
    pub writer_restarts: u64,
}

/// Longest time [`StreamReader::recv`] keeps checking (yielding the CPU) before it sleeps.
pub const MAX_SPIN: Duration = Duration::from_micros(100);
pub(super) const MIN_SPIN: Duration = Duration::from_micros(1);

/// One received frame, read in place from shared memory until dropped.
pub struct Frame {
    sample: Sample<Ipc, [u8], FrameHeader>,
}

impl Frame {
    pub fn header(&self) -> &FrameHeader {
        self.sample.user_header()
    }
    /// The payload bytes (exactly `payload_len`, validated).
    pub fn payload(&self) -> &[u8] {
        &self.sample.payload()[..self.header().payload_len as usize]
    }
}

/// A reader of a stream. Everything from [`StreamReader::first_promised`] on arrives once, in order.
pub struct StreamReader {
    service: String,
    subscriber: Subscriber<Ipc, [u8], FrameHeader>,
    epoch: u64,
    /// The writer process's incarnation at the handshake.
    writer_incarnation: u64,
    first_promised: u64,
    next_expected: u64,
    stats: ReaderStats,
    /// Current spin budget of [`StreamReader::recv`].
    spin: Duration,
}

impl StreamReader {
    /// Connects to the stream `service` whose writer runs in process `writer_process`, and completes
    /// the handshake within `timeout` (the writer may start later, within that time).
    pub fn connect(transport: &Transport, service: &str, writer_process: &str, opts: &StreamOptions, timeout: Duration) -> Result<Self, TransportError> {
        let mut pending = PendingReader::start(transport, service, writer_process, opts, timeout)?;
        loop {
            pending = match pending.poll(transport)? {
                Polled::Ready(reader) => return Ok(reader),
                Polled::Pending(p) => p,
            };
            transport.wait(pending.next_wake())?;
        }
    }

    pub fn service(&self) -> &str {
        &self.service
    }

    /// The writer process's [`Transport::incarnation`] at the handshake.
    pub fn writer_incarnation(&self) -> u64 {
        self.writer_incarnation
    }

    /// The first `stream_seq` the writer promised to this reader.
    pub fn first_promised(&self) -> u64 {
        self.first_promised
    }

    pub fn stats(&self) -> ReaderStats {
        self.stats
    }

    /// Returns the next frame if one is there (never blocks). Invalid, unpromised and resent frames
    /// are dropped and counted; gaps are counted and logged.
    pub fn try_recv(&mut self) -> Result<Option<Frame>, TransportError> {
        loop {
            let sample = self.subscriber.receive().map_err(|e| TransportError::Receive { service: self.service.clone(), detail: format!("{e:?}") })?;
            let Some(sample) = sample else { return Ok(None) };
            let header = *sample.user_header();
            if let Err(e) = header.validate(sample.payload().len()) {
                self.stats.invalid += 1;
                tracing::warn!(service = %self.service, error = %e, "dropped an invalid frame");
                continue;
            }
            if header.epoch != self.epoch {
                // The writer restarted: it promised us nothing yet, but a restarted writer starts at 0.
                self.stats.writer_restarts += 1;
                tracing::warn!(service = %self.service, old = self.epoch, new = header.epoch, "stream writer restarted");
                self.epoch = header.epoch;
                self.next_expected = 0;
            }
            let s = header.stream_seq;
            if s < self.next_expected {
                if s < self.first_promised && self.stats.delivered == 0 {
                    self.stats.unpromised += 1;
                } else {
                    self.stats.redelivered += 1;
                }
                continue;
            }
            if s > self.next_expected {
                let missing = s - self.next_expected;
                self.stats.gaps += missing;
                tracing::error!(service = %self.service, expected = self.next_expected, got = s, missing, "gap in stream");
            }
            self.next_expected = s + 1;
            self.stats.delivered += 1;
            return Ok(Some(Frame { sample }));
        }
    }

    /// Waits up to `timeout` for the next frame. It first checks again for a short, adaptive time,
    /// yielding the CPU between checks, and then sleeps on the process inbox until the writer's next
    /// wake-up. The spin budget doubles (up to [`MAX_SPIN`]) each time a frame arrives within it and
    /// halves each time the reader has to sleep: a writer mid-burst costs no event round trip, and
    /// a sparse stream costs next to no spinning.
    pub fn recv(&mut self, transport: &Transport, timeout: Duration) -> Result<Option<Frame>, TransportError> {
        // The common case, a frame waiting, reads no clock.
        if let Some(f) = self.try_recv()? {
            self.spin = (self.spin * 2).clamp(MIN_SPIN, MAX_SPIN);
            return Ok(Some(f));
        }
        let start = Instant::now();
        let deadline = start + timeout;
        let mut slept = false;
        loop {
            if let Some(f) = self.try_recv()? {
                if !slept {
                    self.spin = (self.spin * 2).clamp(MIN_SPIN, MAX_SPIN);
                }
                return Ok(Some(f));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            if !slept && now - start < self.spin {
                std::thread::yield_now();
                continue;
            }
            if !slept {
                self.spin /= 2;
                slept = true;
            }
            transport.wait(deadline - now)?;
        }
    }
}

/// A reader whose handshake is under way; [`PendingReader::poll`] it from an event loop, so that a
/// process serving others never blocks on one slow writer.
pub struct PendingReader {
    service: String,
    writer_process: String,
    subscriber: Subscriber<Ipc, [u8], FrameHeader>,
    client: Client<Ipc, StreamHello, (), StreamWelcome, ()>,
    hello: StreamHello,
    pending: Option<iceoryx2::pending_response::PendingResponse<Ipc, StreamHello, (), StreamWelcome, ()>>,
    retry_at: Instant,
    deadline: Instant,
    timeout: Duration,
}

/// Result of polling a [`PendingReader`].
pub enum Polled {
    Ready(StreamReader),
    Pending(PendingReader),
}

impl PendingReader {
    /// Creates the reader's ports; the first [`PendingReader::poll`] sends the hello (and later polls
    /// resend it while no writer answers).
    pub fn start(transport: &Transport, service: &str, writer_process: &str, opts: &StreamOptions, timeout: Duration) -> Result<Self, TransportError> {
        let ps = stream_service(transport, service, opts)?;
        let subscriber = ps.subscriber_builder().buffer_size(opts.reader_buffer).create().map_err(|e| setup("stream reader", service, e))?;
        let client = hello_service(transport, service)?.client_builder().create().map_err(|e| setup("stream hello client", service, e))?;
        let mut hello = StreamHello { incarnation: transport.incarnation(), inbox_len: 0, inbox: [0; 64] };
        let name = transport.process().as_bytes();
        if name.len() > hello.inbox.len() {
            return Err(setup("stream reader", service, format!("process name {:?} is longer than 64 bytes", transport.process())));
        }
        hello.inbox[..name.len()].copy_from_slice(name);
        hello.inbox_len = name.len() as u32;
        let now = Instant::now();
        Ok(Self {
            service: service.to_owned(),
            writer_process: writer_process.to_owned(),
            subscriber,
            client,
            hello,
            pending: None,
            retry_at: now,
            deadline: now + timeout,
            timeout,
        })
    }

    /// How long a caller may sleep before polling again.
    pub fn next_wake(&self) -> Duration {
        let now = Instant::now();
        (self.retry_at.min(self.deadline).saturating_duration_since(now)).max(Duration::from_millis(1))
    }

    /// Advances the handshake without blocking.
    pub fn poll(mut self, transport: &Transport) -> Result<Polled, TransportError> {
        if let Some(pending) = &self.pending {
            if let Some(resp) = pending.receive().map_err(|e| TransportError::Receive { service: self.service.clone(), detail: format!("{e:?}") })? {
                let welcome = *resp.payload();
                return Ok(Polled::Ready(StreamReader {
                    service: self.service,
                    subscriber: self.subscriber,
                    epoch: welcome.epoch,
                    writer_incarnation: welcome.writer_incarnation,
                    first_promised: welcome.first_stream_seq,
                    next_expected: welcome.first_stream_seq,
                    stats: ReaderStats::default(),
                    spin: MAX_SPIN,
                }));
            }
        }
        let now = Instant::now();
        if now >= self.deadline {
            return Err(timeout_error("the writer's answer to the handshake", self.service, transport, self.timeout));
        }
        if now >= self.retry_at {
            // First hello, or the writer may not have existed yet: connect again and resend.
            self.subscriber.update_connections().map_err(|e| setup("stream reader connection", &self.service, e))?;
            self.pending = Some(send_hello(&self.client, self.hello, &self.service)?);
            transport.notify(&self.writer_process);
            self.retry_at = now + Duration::from_millis(200);
        }
        Ok(Polled::Pending(self))
    }
}

pub(super) fn send_hello(
    client: &Client<Ipc, StreamHello, (), StreamWelcome, ()>,
    hello: StreamHello,
    service: &str,
) -> Result<iceoryx2::pending_response::PendingResponse<Ipc, StreamHello, (), StreamWelcome, ()>, TransportError> {
    client.send_copy(hello).map_err(|e| TransportError::Send { service: format!("{service}/hello"), detail: format!("{e:?}") })
}
