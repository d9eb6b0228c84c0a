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

/// Step flags, as in DreamerV3's replay (`is_first`, `is_last`, `is_terminal`).
pub mod step_flags {
    /// First step of an episode (after reset); its action is all zeros.
    pub const IS_FIRST: u32 = 1;
    /// Last step of an episode, by termination or truncation.
    pub const IS_LAST: u32 = 1 << 1;
    /// The episode ended in a terminal state (discount 0); implies `IS_LAST`.
    pub const IS_TERMINAL: u32 = 1 << 2;
    /// The env failed (e.g. NaN physics) and the episode was cut; implies `IS_LAST`.
    pub const ENV_FAILURE: u32 = 1 << 3;
    /// Produced under an `eval` lease: never stored, never learned from.
    pub const EVAL: u32 = 1 << 4;
    /// The env defines success (Metaworld): [`SUCCESS`] says whether this step succeeded. Steps
    /// of envs without it, and every step stored before success was carried, have neither bit.
    pub const HAS_SUCCESS: u32 = 1 << 5;
    /// The step succeeded (the env's `success` flag at this step); only with [`HAS_SUCCESS`].
    pub const SUCCESS: u32 = 1 << 6;
    pub const ALL: u32 = IS_FIRST | IS_LAST | IS_TERMINAL | ENV_FAILURE | EVAL | HAS_SUCCESS | SUCCESS;

    /// The bits of an env's success at a step (`None`: the env does not define it).
    pub fn of_success(success: Option<bool>) -> u32 {
        match success {
            None => 0,
            Some(false) => HAS_SUCCESS,
            Some(true) => HAS_SUCCESS | SUCCESS,
        }
    }

    /// The success the bits say (`None`: not defined for this step).
    pub fn success(flags: u32) -> Option<bool> {
        (flags & HAS_SUCCESS != 0).then_some(flags & SUCCESS != 0)
    }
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

/// Fixed part of a step payload.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepMeta {
    /// The lease under which the step was produced (0: none, e.g. a self-driven actor).
    pub lease_id: u64,
    /// Episode counter of the slot, from 0.
    pub episode: u64,
    /// Index of the step within its episode (0 on `is_first`).
    pub step_in_episode: u32,
    /// The actor slot that produced the step.
    pub slot: u32,
    pub reward: f32,
    pub discount: f32,
    /// [`step_flags`] bits.
    pub flags: u32,
    pub obs_kind: ObsKind,
    pub action_kind: ActionKind,
    /// Observation bytes that follow the meta.
    pub obs_len: u32,
    /// Number of f32 action values after the (padded) observation.
    pub action_len: u32,
}

/// Serialised size of [`StepMeta`].
pub const STEP_META_BYTES: usize = 56;

fn pad4(n: usize) -> usize {
    (n + 3) & !3
}

impl StepMeta {
    /// Bytes of the whole step payload this meta describes.
    pub fn payload_len(&self) -> usize {
        STEP_META_BYTES + pad4(self.obs_len as usize) + 4 * self.action_len as usize
    }

    pub fn is_first(&self) -> bool {
        self.flags & step_flags::IS_FIRST != 0
    }
    pub fn is_last(&self) -> bool {
        self.flags & step_flags::IS_LAST != 0
    }
    /// The env's success at this step, where it defines one (`step_flags::success`).
    pub fn success(&self) -> Option<bool> {
        step_flags::success(self.flags)
    }
    pub fn is_terminal(&self) -> bool {
        self.flags & step_flags::IS_TERMINAL != 0
    }
}

/// A decoded step, borrowing observation and action bytes from the sample.
#[derive(Debug, Clone, Copy)]
pub struct StepView<'a> {
    pub meta: StepMeta,
    /// Raw observation bytes, to be read according to `meta.obs_kind`.
    pub obs: &'a [u8],
    action: &'a [u8],
}

impl<'a> StepView<'a> {
    /// Validates `payload` (already checked against its header) as a step.
    pub fn decode(payload: &'a [u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(payload, "step meta");
        let lease_id = r.u64()?;
        let episode = r.u64()?;
        let step_in_episode = r.u32()?;
        let slot = r.u32()?;
        let reward = r.f32()?;
        let discount = r.f32()?;
        let flags = r.u32()?;
        let obs_kind = obs_kind(r.u16()?)?;
        let action_kind = action_kind(r.u16()?)?;
        let obs_len = r.u32()?;
        let action_len = r.u32()?;
        let _reserved = (r.u32()?, r.u32()?);
        if flags & !step_flags::ALL != 0 {
            return Err(DecodeError::InvalidField { field: "step flags", value: flags as u64 });
        }
        let ends = step_flags::IS_TERMINAL | step_flags::ENV_FAILURE;
        if flags & ends != 0 && flags & step_flags::IS_LAST == 0 {
            return Err(DecodeError::InvalidField { field: "step flags (terminal without is_last)", value: flags as u64 });
        }
        if obs_kind == ObsKind::F32Vector && obs_len % 4 != 0 {
            return Err(DecodeError::InvalidField { field: "obs_len (f32 vector)", value: obs_len as u64 });
        }
        if action_kind == ActionKind::Discrete && action_len != 1 {
            return Err(DecodeError::InvalidField { field: "action_len (discrete)", value: action_len as u64 });
        }
        let meta = StepMeta { lease_id, episode, step_in_episode, slot, reward, discount, flags, obs_kind, action_kind, obs_len, action_len };
        // u64 arithmetic: lengths near u32::MAX must not overflow on 32-bit targets either.
        let needed = STEP_META_BYTES as u64 + ((obs_len as u64 + 3) & !3) + 4 * action_len as u64;
        if needed > payload.len() as u64 {
            return Err(DecodeError::LengthMismatch { what: "step payload", declared: needed as usize, available: payload.len() });
        }
        let obs_start = STEP_META_BYTES;
        let obs_end = obs_start + obs_len as usize;
        let act_start = STEP_META_BYTES + pad4(obs_len as usize);
        let act_end = act_start + 4 * action_len as usize;
        Ok(Self { meta, obs: &payload[obs_start..obs_end], action: &payload[act_start..act_end] })
    }

    /// The action values (copied out of the possibly unaligned bytes).
    pub fn action(&self) -> impl Iterator<Item = f32> + 'a {
        self.action.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
    }

    /// The observation as f32 values (for `F32Vector` observations).
    pub fn obs_f32(&self) -> impl Iterator<Item = f32> + 'a {
        self.obs.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
    }
}

/// Writes a step payload into `out`, which must be at least `meta.payload_len()` bytes long.
/// Returns the number of bytes written. `obs.len()` and `action.len()` must match the meta.
pub fn encode_step(meta: &StepMeta, obs: &[u8], action: &[f32], out: &mut [u8]) -> Result<usize, EncodeError> {
    if obs.len() != meta.obs_len as usize || action.len() != meta.action_len as usize {
        return Err(EncodeError::Mismatch {
            what: "step",
            detail: format!("meta says obs {} B / action {} values, got {} B / {} values", meta.obs_len, meta.action_len, obs.len(), action.len()),
        });
    }
    let len = meta.payload_len();
    if out.len() < len {
        return Err(EncodeError::BufferTooSmall { needed: len, available: out.len() });
    }
    let mut w = Writer::new(out);
    w.u64(meta.lease_id);
    w.u64(meta.episode);
    w.u32(meta.step_in_episode);
    w.u32(meta.slot);
    w.f32(meta.reward);
    w.f32(meta.discount);
    w.u32(meta.flags);
    w.u16(meta.obs_kind as u16);
    w.u16(meta.action_kind as u16);
    w.u32(meta.obs_len);
    w.u32(meta.action_len);
    w.u32(0);
    w.u32(0);
    w.bytes(obs);
    w.zeros(pad4(obs.len()) - obs.len());
    for a in action {
        w.f32(*a);
    }
    Ok(len)
}

/// Fixed part of an action payload, sent by the lease holder to an actor slot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionMeta {
    /// The lease the action belongs to; actors ignore actions of other leases.
    pub lease_id: u64,
    /// The per-slot sequence number of the step this action answers.
    pub responds_to_seq: u64,
    /// Target slot of the actor.
    pub slot: u32,
    pub action_kind: ActionKind,
    /// Number of f32 values that follow (0 for a hold).
    pub action_len: u32,
    /// No action yet: the holder keeps the step waiting (e.g. while it evaluates, or trains to
    /// catch up with its train ratio), and the actor restarts its `actor.action_timeout_ms` for
    /// the step. Carries no values. Flag bit [`ACTION_HOLD`] of the word after `action_kind`.
    pub hold: bool,
}

/// Flag bit of an action payload: a hold (see [`ActionMeta::hold`]).
pub const ACTION_HOLD: u16 = 1;

/// Serialised size of [`ActionMeta`].
pub const ACTION_META_BYTES: usize = 32;

/// A decoded action.
#[derive(Debug, Clone, Copy)]
pub struct ActionView<'a> {
    pub meta: ActionMeta,
    values: &'a [u8],
}

impl<'a> ActionView<'a> {
    pub fn decode(payload: &'a [u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(payload, "action meta");
        let lease_id = r.u64()?;
        let responds_to_seq = r.u64()?;
        let slot = r.u32()?;
        let action_kind = action_kind(r.u16()?)?;
        let flags = r.u16()?;
        let action_len = r.u32()?;
        let _reserved = r.u32()?;
        if flags & !ACTION_HOLD != 0 {
            return Err(DecodeError::InvalidField { field: "action flags", value: flags as u64 });
        }
        let hold = flags & ACTION_HOLD != 0;
        if hold && action_len != 0 {
            return Err(DecodeError::InvalidField { field: "action_len (hold)", value: action_len as u64 });
        }
        if !hold && action_kind == ActionKind::Discrete && action_len != 1 {
            return Err(DecodeError::InvalidField { field: "action_len (discrete)", value: action_len as u64 });
        }
        let needed = ACTION_META_BYTES as u64 + 4 * action_len as u64;
        if needed > payload.len() as u64 {
            return Err(DecodeError::LengthMismatch { what: "action payload", declared: needed as usize, available: payload.len() });
        }
        let meta = ActionMeta { lease_id, responds_to_seq, slot, action_kind, action_len, hold };
        Ok(Self { meta, values: &payload[ACTION_META_BYTES..needed as usize] })
    }

    pub fn values(&self) -> impl Iterator<Item = f32> + 'a {
        self.values.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
    }
}

/// Writes an action payload; returns the bytes written.
pub fn encode_action(meta: &ActionMeta, values: &[f32], out: &mut [u8]) -> Result<usize, EncodeError> {
    if values.len() != meta.action_len as usize {
        return Err(EncodeError::Mismatch { what: "action", detail: format!("meta says {} values, got {}", meta.action_len, values.len()) });
    }
    let len = ACTION_META_BYTES + 4 * values.len();
    if out.len() < len {
        return Err(EncodeError::BufferTooSmall { needed: len, available: out.len() });
    }
    let mut w = Writer::new(out);
    w.u64(meta.lease_id);
    w.u64(meta.responds_to_seq);
    w.u32(meta.slot);
    w.u16(meta.action_kind as u16);
    w.u16(if meta.hold { ACTION_HOLD } else { 0 });
    w.u32(meta.action_len);
    w.u32(0);
    for v in values {
        w.f32(*v);
    }
    Ok(len)
}

/// Fixed part of a batch payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchMeta {
    /// Rows (B).
    pub batch_size: u32,
    /// Steps per row (T).
    pub length: u32,
    pub obs_kind: ObsKind,
    pub action_kind: ActionKind,
    /// Observation bytes of one step.
    pub obs_bytes: u32,
    /// f32 action values of one step.
    pub action_len: u32,
    /// Train-step index within a recording, or `u64::MAX` for an unrecorded batch.
    pub index: u64,
    /// Running hash of all batch contents up to and including this one (see `batch_hash`).
    pub running_hash: u64,
}

/// Serialised size of [`BatchMeta`].
pub const BATCH_META_BYTES: usize = 64;

/// Byte ranges of each key inside a batch payload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BatchLayout {
    pub seq: std::ops::Range<usize>,
    pub action: std::ops::Range<usize>,
    pub reward: std::ops::Range<usize>,
    pub obs: std::ops::Range<usize>,
    pub stream: std::ops::Range<usize>,
    pub is_first: std::ops::Range<usize>,
    pub is_last: std::ops::Range<usize>,
    pub is_terminal: std::ops::Range<usize>,
    /// Total payload bytes.
    pub total: usize,
}

fn align8(n: usize) -> usize {
    (n + 7) & !7
}

impl BatchLayout {
    /// The layout for `meta`, or `None` if its sizes overflow.
    pub fn of(meta: &BatchMeta) -> Option<Self> {
        let n = (meta.batch_size as usize).checked_mul(meta.length as usize)?;
        let mut at = BATCH_META_BYTES;
        let mut section = |bytes: usize| -> Option<std::ops::Range<usize>> {
            let start = at;
            let end = start.checked_add(bytes)?;
            at = align8(end);
            Some(start..end)
        };
        let seq = section(n.checked_mul(8)?)?;
        let action = section(n.checked_mul(4)?.checked_mul(meta.action_len as usize)?)?;
        let reward = section(n.checked_mul(4)?)?;
        let obs = section(n.checked_mul(meta.obs_bytes as usize)?)?;
        let stream = section(n.checked_mul(4)?)?;
        let is_first = section(n)?;
        let is_last = section(n)?;
        let is_terminal = section(n)?;
        Some(Self { seq, action, reward, obs, stream, is_first, is_last, is_terminal, total: at })
    }
}

/// Writes a batch meta into the front of `out` (at least [`BATCH_META_BYTES`] long).
pub fn encode_batch_meta(meta: &BatchMeta, out: &mut [u8]) -> Result<(), EncodeError> {
    if out.len() < BATCH_META_BYTES {
        return Err(EncodeError::BufferTooSmall { needed: BATCH_META_BYTES, available: out.len() });
    }
    let mut w = Writer::new(out);
    w.u32(meta.batch_size);
    w.u32(meta.length);
    w.u16(meta.obs_kind as u16);
    w.u16(meta.action_kind as u16);
    w.u32(meta.obs_bytes);
    w.u32(meta.action_len);
    w.u32(0);
    w.u64(meta.index);
    w.u64(meta.running_hash);
    w.zeros(BATCH_META_BYTES - 40);
    Ok(())
}

/// A decoded batch, borrowing every key from the payload.
#[derive(Debug, Clone)]
pub struct BatchView<'a> {
    pub meta: BatchMeta,
    pub layout: BatchLayout,
    pub bytes: &'a [u8],
}

impl<'a> BatchView<'a> {
    pub fn decode(payload: &'a [u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(payload, "batch meta");
        let batch_size = r.u32()?;
        let length = r.u32()?;
        let obs_kind = obs_kind(r.u16()?)?;
        let action_kind = action_kind(r.u16()?)?;
        let obs_bytes = r.u32()?;
        let action_len = r.u32()?;
        let _reserved = r.u32()?;
        let index = r.u64()?;
        let running_hash = r.u64()?;
        if payload.len() < BATCH_META_BYTES {
            return Err(DecodeError::Truncated { what: "batch meta", needed: BATCH_META_BYTES, available: payload.len() });
        }
        if action_kind == ActionKind::Discrete && action_len != 1 {
            return Err(DecodeError::InvalidField { field: "action_len (discrete)", value: action_len as u64 });
        }
        let meta = BatchMeta { batch_size, length, obs_kind, action_kind, obs_bytes, action_len, index, running_hash };
        let layout = BatchLayout::of(&meta).ok_or(DecodeError::InvalidField { field: "batch size", value: batch_size as u64 })?;
        if layout.total > payload.len() {
            return Err(DecodeError::LengthMismatch { what: "batch payload", declared: layout.total, available: payload.len() });
        }
        let total = layout.total;
        Ok(Self { meta, layout, bytes: &payload[..total] })
    }

    /// Raw bytes of one key.
    pub fn key(&self, range: &std::ops::Range<usize>) -> &'a [u8] {
        &self.bytes[range.clone()]
    }

    /// Sequence number of step (row, t).
    pub fn seq(&self, row: usize, t: usize) -> u64 {
        let i = self.layout.seq.start + 8 * (row * self.meta.length as usize + t);
        u64::from_le_bytes(self.bytes[i..i + 8].try_into().expect("8 bytes"))
    }
}

/// The running hash of batch contents that an Active learner and its Tandem twin both report:
/// FNV-1a 64 applied to 64-bit little-endian words (8× fewer multiplies than byte-wise FNV-1a;
/// the bytes after the last whole word are folded in one at a time), continuing from `state`
/// (start with [`HASH_START`]). Feed each batch whole: `h_i = batch_hash(h_{i−1}, data_i)`.
pub fn batch_hash(state: u64, bytes: &[u8]) -> u64 {
    const PRIME: u64 = 0x0000_0100_0000_01B3;
    let mut words = bytes.chunks_exact(8);
    let mut h = state;
    for w in &mut words {
        h = (h ^ u64::from_le_bytes(w.try_into().expect("8 bytes"))).wrapping_mul(PRIME);
    }
    words.remainder().iter().fold(h, |h, b| (h ^ *b as u64).wrapping_mul(PRIME))
}

/// FNV-1a 64 offset basis.
pub const HASH_START: u64 = 0xcbf2_9ce4_8422_2325;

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

/// The largest step payload of an env whose observation is `obs_bytes` long (`ObsSpec::bytes`)
/// with `action_len` action values: what an actor's step stream must carry.
pub fn max_step_payload(obs_bytes: u32, action_len: u32) -> usize {
    STEP_META_BYTES + pad4(obs_bytes as usize) + 4 * action_len as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_meta() -> StepMeta {
        StepMeta {
            lease_id: 7,
            episode: 3,
            step_in_episode: 11,
            slot: 2,
            reward: 1.5,
            discount: 0.0,
            flags: step_flags::IS_LAST | step_flags::IS_TERMINAL,
            obs_kind: ObsKind::U8Image,
            action_kind: ActionKind::Continuous,
            obs_len: 5,
            action_len: 3,
        }
    }

    #[test]
    fn a_step_round_trips_with_its_observation_and_action() {
        let meta = sample_meta();
        let mut buf = vec![0u8; meta.payload_len()];
        let n = encode_step(&meta, &[1, 2, 3, 4, 5], &[0.5, -1.0, 2.0], &mut buf).unwrap();
        assert_eq!(n, STEP_META_BYTES + 8 + 12);
        let view = StepView::decode(&buf).unwrap();
        assert_eq!(view.meta, meta);
        assert_eq!(view.obs, &[1, 2, 3, 4, 5]);
        assert_eq!(view.action().collect::<Vec<_>>(), vec![0.5, -1.0, 2.0]);
        assert!(view.meta.is_terminal() && view.meta.is_last() && !view.meta.is_first());
    }

    #[test]
    fn a_step_cut_short_by_one_byte_is_truncated() {
        let meta = sample_meta();
        let mut buf = vec![0u8; meta.payload_len()];
        encode_step(&meta, &[1, 2, 3, 4, 5], &[0.5, -1.0, 2.0], &mut buf).unwrap();
        let err = StepView::decode(&buf[..buf.len() - 1]).unwrap_err();
        assert!(matches!(err, DecodeError::LengthMismatch { .. }), "{err}");
    }

    #[test]
    fn terminal_without_last_is_rejected() {
        let mut meta = sample_meta();
        meta.flags = step_flags::IS_TERMINAL;
        let mut buf = vec![0u8; meta.payload_len()];
        encode_step(&meta, &[1, 2, 3, 4, 5], &[0.5, -1.0, 2.0], &mut buf).unwrap();
        assert!(StepView::decode(&buf).is_err());
    }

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

    #[test]
    fn a_batch_layout_aligns_every_key_to_8_bytes_and_decodes() {
        let meta = BatchMeta {
            batch_size: 3,
            length: 5,
            obs_kind: ObsKind::U8Image,
            action_kind: ActionKind::Continuous,
            obs_bytes: 7,
            action_len: 2,
            index: 4,
            running_hash: 99,
        };
        let l = BatchLayout::of(&meta).unwrap();
        // 15 steps: seq 120 B at 64; action 120 B at 184; reward 60 B at 304; obs 105 B at 368;
        // stream 60 B at 480; flags 15 B each at 544, 560, 576; total 591 → 592.
        assert_eq!((l.seq.start, l.action.start, l.reward.start, l.obs.start, l.stream.start), (64, 184, 304, 368, 480));
        assert_eq!((l.is_first.start, l.is_last.start, l.is_terminal.start, l.total), (544, 560, 576, 592));
        let mut buf = vec![0u8; l.total];
        encode_batch_meta(&meta, &mut buf).unwrap();
        let v = BatchView::decode(&buf).unwrap();
        assert_eq!(v.meta, meta);
        assert!(BatchView::decode(&buf[..l.total - 1]).is_err());
    }

    #[test]
    fn success_is_two_bits_and_steps_without_them_have_none() {
        for s in [None, Some(false), Some(true)] {
            assert_eq!(step_flags::success(step_flags::of_success(s)), s);
        }
        // Every step stored before success was carried: no bit, so no success.
        assert_eq!(step_flags::success(step_flags::IS_FIRST | step_flags::IS_LAST), None);
        assert_eq!(step_flags::of_success(Some(true)) & !step_flags::ALL, 0, "valid flags");
    }

    #[test]
    fn the_batch_hash_is_fnv1a_over_words_then_bytes() {
        // Shorter than a word it is byte-wise FNV-1a 64: the published vectors "" → cbf29ce484222325,
        // "a" → af63dc4c8601ec8c.
        assert_eq!(batch_hash(HASH_START, b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(batch_hash(HASH_START, b"a"), 0xaf63_dc4c_8601_ec8c);
        // One word: (basis XOR le64("abcdefgh")) · prime, then the tail byte "i" byte-wise.
        let word = (HASH_START ^ u64::from_le_bytes(*b"abcdefgh")).wrapping_mul(0x100_0000_01B3);
        assert_eq!(batch_hash(HASH_START, b"abcdefgh"), word);
        assert_eq!(batch_hash(HASH_START, b"abcdefghi"), (word ^ b'i' as u64).wrapping_mul(0x100_0000_01B3));
        assert_eq!(batch_hash(batch_hash(HASH_START, b"abcdefgh"), b"i"), batch_hash(HASH_START, b"abcdefghi"));
    }

    #[test]
    fn an_action_round_trips() {
        let meta = ActionMeta { lease_id: 1, responds_to_seq: 99, slot: 3, action_kind: ActionKind::Discrete, action_len: 1, hold: false };
        let mut buf = [0u8; 64];
        let n = encode_action(&meta, &[4.0], &mut buf).unwrap();
        let view = ActionView::decode(&buf[..n]).unwrap();
        assert_eq!(view.meta, meta);
        assert_eq!(view.values().collect::<Vec<_>>(), vec![4.0]);
    }

    #[test]
    fn a_hold_round_trips_without_values_and_bad_flags_or_a_hold_with_values_are_refused() {
        let meta = ActionMeta { lease_id: 7, responds_to_seq: 5, slot: 1, action_kind: ActionKind::Discrete, action_len: 0, hold: true };
        let mut buf = [0u8; 64];
        let n = encode_action(&meta, &[], &mut buf).unwrap();
        assert_eq!(n, ACTION_META_BYTES);
        assert_eq!(u16::from_le_bytes([buf[22], buf[23]]), ACTION_HOLD, "the flag word follows action_kind");
        let view = ActionView::decode(&buf[..n]).unwrap();
        assert_eq!(view.meta, meta);
        assert_eq!(view.values().count(), 0);
        // A flag bit this version does not know.
        let mut bad = buf;
        bad[22] = 0b10;
        assert!(matches!(ActionView::decode(&bad[..n]), Err(DecodeError::InvalidField { field: "action flags", value: 2 })));
        // A hold that carries a value.
        let with_value = ActionMeta { action_len: 1, ..meta };
        let n = encode_action(&with_value, &[3.0], &mut buf).unwrap();
        assert!(matches!(ActionView::decode(&buf[..n]), Err(DecodeError::InvalidField { field: "action_len (hold)", value: 1 })));
    }
}
