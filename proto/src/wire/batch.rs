//! Batch payloads: a training batch of `[B, T]` steps, every key 8-byte aligned, and the
//! running hash of batch contents.

use super::{action_kind, obs_kind, ActionKind, DecodeError, EncodeError, ObsKind, Reader, Writer};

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

#[cfg(test)]
mod tests {
    use super::*;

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
}
