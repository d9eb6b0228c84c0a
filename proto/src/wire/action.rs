//! Action payloads: what a lease holder sends to one actor slot.

use super::{action_kind, ActionKind, DecodeError, EncodeError, Reader, Writer};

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

#[cfg(test)]
mod tests {
    use super::*;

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
