//! Step payloads: one env step of one actor slot, with the action that led to it.

use super::{action_kind, obs_kind, ActionKind, DecodeError, EncodeError, ObsKind, Reader, Writer};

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
    fn success_is_two_bits_and_steps_without_them_have_none() {
        for s in [None, Some(false), Some(true)] {
            assert_eq!(step_flags::success(step_flags::of_success(s)), s);
        }
        // Every step stored before success was carried: no bit, so no success.
        assert_eq!(step_flags::success(step_flags::IS_FIRST | step_flags::IS_LAST), None);
        assert_eq!(step_flags::of_success(Some(true)) & !step_flags::ALL, 0, "valid flags");
    }
}
