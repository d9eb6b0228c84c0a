//! Streams: publish–subscribe of frames with a handshake, retry-until-delivered and resend after a
//! stalled reader (see the module above). Here the settings, the handshake messages and the
//! writer; the reader side is in `reader`.

mod reader;

pub use reader::{Frame, PendingReader, Polled, ReaderStats, StreamReader, MAX_SPIN};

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

/// Retries of a send into a full reader buffer that only yield the CPU (iceoryx2 yields between
/// retries); after them each retry first sleeps [`FULL_BUFFER_NAP`].
const FULL_BUFFER_YIELDS: u64 = 2;
/// Long enough that a writer held back by a slow reader leaves the CPU to it (iceoryx2 alone
/// yields 10 000 times before it sleeps: a blocked bench actor took a third of two cores from
/// the bridge it waited on), short against the time a reader takes to drain a buffer (256 image
/// steps are milliseconds of work for the buffer-server).
const FULL_BUFFER_NAP: Duration = Duration::from_micros(50);

/// The writer's wait before its `retries`-th retry into a full reader buffer.
fn back_off(retries: u64) {
    if retries >= FULL_BUFFER_YIELDS {
        std::thread::sleep(FULL_BUFFER_NAP);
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
            .set_backpressure_handler(move |info: &iceoryx2::port::BackpressureInfo| {
                if info.elapsed_time > stall {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    back_off(info.retries);
                    BackpressureAction::Retry
                }
            })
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

    /// The largest payload a frame may carry without growing the writer's memory.
    pub fn max_payload(&self) -> usize {
        self.opts.max_payload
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
