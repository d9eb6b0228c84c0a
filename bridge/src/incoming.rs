//! A stream the bridge reads on its own host: connecting (the handshake), then reading.
use proto::transport::{Frame, PendingReader, Polled, StreamReader, Transport, TransportError};

pub enum Incoming {
    Connecting(PendingReader),
    Reading(StreamReader),
    /// Failed; kept so the caller can log once and drop it.
    Broken,
}

impl Incoming {
    /// Advances a handshake; returns whether the stream is readable now.
    pub fn advance(&mut self, transport: &Transport) -> Result<bool, TransportError> {
        if let Incoming::Connecting(_) = self {
            let Incoming::Connecting(p) = std::mem::replace(self, Incoming::Broken) else { unreachable!() };
            *self = match p.poll(transport)? {
                Polled::Ready(r) => Incoming::Reading(r),
                Polled::Pending(p) => Incoming::Connecting(p),
            };
        }
        Ok(matches!(self, Incoming::Reading(_)))
    }

    /// The next frame, if the stream is connected and one waits.
    pub fn try_recv(&mut self) -> Result<Option<Frame>, TransportError> {
        match self {
            Incoming::Reading(r) => r.try_recv(),
            _ => Ok(None),
        }
    }
}
