//! The reader side of a stream: the handshake ([`PendingReader`]) and the in-order delivery of
//! frames ([`StreamReader`]).

use super::*;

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
const MIN_SPIN: Duration = Duration::from_micros(1);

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

fn send_hello(
    client: &Client<Ipc, StreamHello, (), StreamWelcome, ()>,
    hello: StreamHello,
    service: &str,
) -> Result<iceoryx2::pending_response::PendingResponse<Ipc, StreamHello, (), StreamWelcome, ()>, TransportError> {
    client.send_copy(hello).map_err(|e| TransportError::Send { service: format!("{service}/hello"), detail: format!("{e:?}") })
}
