//! Shared-memory layouts: what one process writes into iceoryx2 memory and another reads in place.
//!
//! Every sample is an iceoryx2 `[u8]` slice behind a [`FrameHeader`] (the service's user header).
//! The header says what the bytes are ([`PayloadKind`]), which layout version wrote them, how many
//! bytes follow, and where the frame sits in its stream. Nothing is trusted before
//! [`FrameHeader::validate`] and the payload's own `decode` have checked it; both return a
//! [`DecodeError`] on any malformed input and never panic.
//!
//! Payloads (all integers and floats little-endian, offsets in bytes):
//!
//! ```text
//! Step   : StepMeta (56 B) | observation (obs_len B) | pad to 4 | action (action_len × f32)
//! Action : ActionMeta (32 B) | action (action_len × f32)
//! Batch  : BatchMeta (64 B) | seq [B,T] u64 | action [B,T,A] f32 | reward [B,T] f32
//!          | obs [B,T,obs_bytes] | stream [B,T] u32 | is_first [B,T] u8 | is_last | is_terminal
//! ```
//! Each batch section starts at a multiple of 8 bytes from the payload start (iceoryx2 payloads
//! are 8-byte aligned), so a learner can wrap every key as a tensor in place.
//!
//! A step carries the action *that led to it* (zeros on `is_first`), as in DreamerV3's replay.
//! Discrete actions travel as one f32 holding the index, continuous ones as `n` f32 values.

mod action;
mod batch;
mod step;

pub use action::{encode_action, ActionMeta, ActionView, ACTION_HOLD, ACTION_META_BYTES};
pub use batch::{batch_hash, encode_batch_meta, BatchLayout, BatchMeta, BatchView, BATCH_META_BYTES, HASH_START};
pub use step::{encode_step, max_step_payload, step_flags, StepMeta, StepView, STEP_META_BYTES};

use iceoryx2::prelude::ZeroCopySend;

/// `b"TNDM"` read as a little-endian u32.
pub const MAGIC: u32 = u32::from_le_bytes(*b"TNDM");
/// Bumped whenever a layout in this module changes; readers reject other versions.
pub const LAYOUT_VERSION: u16 = 1;
/// Upper bound on one payload; larger lengths are rejected before any slicing.
pub const MAX_PAYLOAD_BYTES: usize = 64 << 20;

/// What a frame's payload holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
pub enum PayloadKind {
    /// Raw bytes of a benchmark or transport test; no inner layout.
    Raw = 0,
    /// A [`StepMeta`]-led environment step.
    Step = 1,
    /// An [`ActionMeta`]-led action for one actor slot.
    Action = 2,
    /// A [`BatchMeta`]-led training batch.
    Batch = 3,
    /// A learner's world-model weights after some update (the learner's own layout).
    WorldModel = 4,
}

impl PayloadKind {
    fn from_u16(v: u16) -> Option<Self> {
        match v {
            0 => Some(Self::Raw),
            1 => Some(Self::Step),
            2 => Some(Self::Action),
            3 => Some(Self::Batch),
            4 => Some(Self::WorldModel),
            _ => None,
        }
    }
}

/// Header in front of every shared-memory payload (the iceoryx2 user header of each service).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("tandem::FrameHeader")]
pub struct FrameHeader {
    /// Always [`MAGIC`]; anything else is not a tandem frame.
    pub magic: u32,
    /// The [`LAYOUT_VERSION`] of the writer.
    pub version: u16,
    /// A [`PayloadKind`] as u16.
    pub kind: u16,
    /// Number of meaningful payload bytes (the slice may be longer).
    pub payload_len: u32,
    /// Reserved; zero.
    pub flags: u32,
    /// Random id of the writer instance: a change tells readers that the writer restarted.
    pub epoch: u64,
    /// Position of this frame in its stream, from 0, +1 per frame; readers detect gaps with it.
    pub stream_seq: u64,
    /// Per-slot sequence number for steps (from 0, +1 per step of that slot); free for other kinds.
    pub seq: u64,
}

/// Size of [`FrameHeader`] when serialised with [`FrameHeader::to_bytes`].
pub const FRAME_HEADER_BYTES: usize = 40;
const _: () = assert!(std::mem::size_of::<FrameHeader>() == FRAME_HEADER_BYTES);

impl Default for FrameHeader {
    fn default() -> Self {
        Self::new(PayloadKind::Raw, 0)
    }
}

impl FrameHeader {
    pub fn new(kind: PayloadKind, payload_len: u32) -> Self {
        Self { magic: MAGIC, version: LAYOUT_VERSION, kind: kind as u16, payload_len, flags: 0, epoch: 0, stream_seq: 0, seq: 0 }
    }

    /// Checks magic, version, kind and that `payload_len` fits the `available` bytes.
    pub fn validate(&self, available: usize) -> Result<PayloadKind, DecodeError> {
        if self.magic != MAGIC {
            return Err(DecodeError::BadMagic { found: self.magic });
        }
        if self.version != LAYOUT_VERSION {
            return Err(DecodeError::UnsupportedVersion { found: self.version, supported: LAYOUT_VERSION });
        }
        let kind = PayloadKind::from_u16(self.kind).ok_or(DecodeError::UnknownKind { found: self.kind })?;
        let len = self.payload_len as usize;
        if len > MAX_PAYLOAD_BYTES || len > available {
            return Err(DecodeError::LengthMismatch { what: "frame payload", declared: len, available });
        }
        Ok(kind)
    }

    pub fn to_bytes(&self) -> [u8; FRAME_HEADER_BYTES] {
        let mut out = [0u8; FRAME_HEADER_BYTES];
        let mut w = Writer::new(&mut out);
        w.u32(self.magic);
        w.u16(self.version);
        w.u16(self.kind);
        w.u32(self.payload_len);
        w.u32(self.flags);
        w.u64(self.epoch);
        w.u64(self.stream_seq);
        w.u64(self.seq);
        out
    }

    /// Parses a header from the front of `bytes` (as a file or socket would carry it), unvalidated.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(bytes, "frame header");
        Ok(Self {
            magic: r.u32()?,
            version: r.u16()?,
            kind: r.u16()?,
            payload_len: r.u32()?,
            flags: r.u32()?,
            epoch: r.u64()?,
            stream_seq: r.u64()?,
            seq: r.u64()?,
        })
    }
}

/// Splits a serialised frame (`header bytes | payload`) and validates the header.
pub fn decode_frame(bytes: &[u8]) -> Result<(FrameHeader, PayloadKind, &[u8]), DecodeError> {
    let header = FrameHeader::from_bytes(bytes)?;
    let payload = &bytes[FRAME_HEADER_BYTES..];
    let kind = header.validate(payload.len())?;
    Ok((header, kind, &payload[..header.payload_len as usize]))
}

/// Why a buffer was rejected. Every decoder in `proto` returns this and never panics.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// The buffer ended before a field could be read.
    #[error("{what} is truncated: needs {needed} bytes, has {available}")]
    Truncated { what: &'static str, needed: usize, available: usize },
    /// The first four bytes are not `TNDM`: the sender is not a tandem process or memory is corrupt.
    #[error("bad magic 0x{found:08x} (expected 0x{:08x}, b\"TNDM\"): not a tandem frame", MAGIC)]
    BadMagic { found: u32 },
    /// The writer used another layout version; rebuild both sides from the same tandem version.
    #[error("layout version {found} is not supported (this build reads version {supported}); run all processes from the same build")]
    UnsupportedVersion { found: u16, supported: u16 },
    /// The kind field names no known payload.
    #[error("unknown payload kind {found}")]
    UnknownKind { found: u16 },
    /// The frame holds a different payload than the decoder expects.
    #[error("expected a {expected:?} payload, got {found:?}")]
    WrongKind { expected: PayloadKind, found: PayloadKind },
    /// A length field disagrees with the bytes present.
    #[error("{what}: declared {declared} bytes but {available} are available")]
    LengthMismatch { what: &'static str, declared: usize, available: usize },
    /// A field holds a value outside its domain.
    #[error("field {field} has invalid value {value}")]
    InvalidField { field: &'static str, value: u64 },
    /// A control message is not valid msgpack for the expected type.
    #[error("malformed control message: {0}")]
    Msgpack(String),
}

/// Why a payload could not be written.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EncodeError {
    /// The destination slice is smaller than the payload.
    #[error("buffer too small: payload needs {needed} bytes, slice has {available}")]
    BufferTooSmall { needed: usize, available: usize },
    /// The meta's lengths disagree with the data given.
    #[error("{what} payload is inconsistent: {detail}")]
    Mismatch { what: &'static str, detail: String },
}

/// How the observation bytes of a step are to be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
pub enum ObsKind {
    /// Little-endian f32 vector (`proprio`).
    F32Vector = 0,
    /// u8 image, H×W×C (`vision`).
    U8Image = 1,
}

/// How the action values are to be read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
pub enum ActionKind {
    /// One f32 holding the action index.
    Discrete = 0,
    /// `n` f32 values in the action box.
    Continuous = 1,
}

fn obs_kind(v: u16) -> Result<ObsKind, DecodeError> {
    match v {
        0 => Ok(ObsKind::F32Vector),
        1 => Ok(ObsKind::U8Image),
        v => Err(DecodeError::InvalidField { field: "obs_kind", value: v as u64 }),
    }
}

fn action_kind(v: u16) -> Result<ActionKind, DecodeError> {
    match v {
        0 => Ok(ActionKind::Discrete),
        1 => Ok(ActionKind::Continuous),
        v => Err(DecodeError::InvalidField { field: "action_kind", value: v as u64 }),
    }
}

/// Bounds-checked little-endian reader; every read returns `Truncated` instead of panicking.
struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    what: &'static str,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8], what: &'static str) -> Self {
        Self { bytes, pos: 0, what }
    }
    fn take<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let end = self.pos + N;
        let Some(slice) = self.bytes.get(self.pos..end) else {
            return Err(DecodeError::Truncated { what: self.what, needed: end, available: self.bytes.len() });
        };
        self.pos = end;
        let mut out = [0u8; N];
        out.copy_from_slice(slice);
        Ok(out)
    }
    fn u16(&mut self) -> Result<u16, DecodeError> {
        self.take().map(u16::from_le_bytes)
    }
    fn u32(&mut self) -> Result<u32, DecodeError> {
        self.take().map(u32::from_le_bytes)
    }
    fn u64(&mut self) -> Result<u64, DecodeError> {
        self.take().map(u64::from_le_bytes)
    }
    fn f32(&mut self) -> Result<f32, DecodeError> {
        self.take().map(f32::from_le_bytes)
    }
}

/// Little-endian writer over a slice the caller has sized; only used after a length check.
struct Writer<'a> {
    out: &'a mut [u8],
    pos: usize,
}

impl<'a> Writer<'a> {
    fn new(out: &'a mut [u8]) -> Self {
        Self { out, pos: 0 }
    }
    fn bytes(&mut self, b: &[u8]) {
        self.out[self.pos..self.pos + b.len()].copy_from_slice(b);
        self.pos += b.len();
    }
    fn zeros(&mut self, n: usize) {
        self.out[self.pos..self.pos + n].fill(0);
        self.pos += n;
    }
    fn u16(&mut self, v: u16) {
        self.bytes(&v.to_le_bytes())
    }
    fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes())
    }
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes())
    }
    fn f32(&mut self, v: f32) {
        self.bytes(&v.to_le_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_header_with_another_version_names_both_versions() {
        let mut h = FrameHeader::new(PayloadKind::Step, 0);
        h.version = 9;
        let msg = h.validate(0).unwrap_err().to_string();
        assert!(msg.contains('9') && msg.contains(&LAYOUT_VERSION.to_string()), "{msg}");
    }

    #[test]
    fn a_frame_round_trips_through_bytes() {
        let mut h = FrameHeader::new(PayloadKind::Action, 3);
        h.epoch = 42;
        h.stream_seq = 5;
        h.seq = 6;
        let mut bytes = h.to_bytes().to_vec();
        bytes.extend_from_slice(&[9, 8, 7, 6]);
        let (h2, kind, payload) = decode_frame(&bytes).unwrap();
        assert_eq!((h2, kind, payload), (h, PayloadKind::Action, &[9u8, 8, 7][..]));
        bytes[0] ^= 1;
        assert!(matches!(decode_frame(&bytes), Err(DecodeError::BadMagic { .. })));
    }
}
