//! Cutting a batch out of the stored streams, straight into its shared-memory slice.
//!
//! Layout: `proto::wire::BatchLayout` (every key contiguous, `[B, T, …]`, 8-byte aligned). For
//! row `b` and step `t` of window `(stream, start)` the step at position `start + t` of the
//! stream is read from the segment maps and its fields are written to index `b·T + t` of each key.
//! Every byte of the slice is written (padding included), so the slice may start uninitialised.
//!
//! The `stream` key holds the stream's index in its dataset, with bit 31 ([`OVERLAY_STREAM_BIT`])
//! set for streams of the overlay dataset of a `with_overlay` view.
use std::mem::MaybeUninit;

use proto::wire::{self, BatchLayout, BatchMeta, BATCH_META_BYTES};

use crate::index::{Index, ReadError, SegmentMaps};
use crate::sampler::WindowStart;
use crate::store::FrameLoc;

/// Set in the `stream` key for rows cut from the overlay dataset.
pub use proto::regime::OVERLAY_STREAM_BIT;

/// The datasets a batch is cut from: the base and, for `with_overlay`, the overlay.
pub struct Pool<'a> {
    pub base: (&'a Index, &'a mut SegmentMaps),
    pub overlay: Option<(&'a Index, &'a mut SegmentMaps)>,
}

impl Pool<'_> {
    fn part(&mut self, overlay: bool) -> (&Index, &mut SegmentMaps) {
        match (overlay, &mut self.overlay) {
            (true, Some((index, maps))) => (index, maps),
            (true, None) => panic!("a window of the overlay was drawn, but the pool has none"),
            (false, _) => (self.base.0, self.base.1),
        }
    }

    /// Step `k` of window `w`, validated: (its location, its sequence number, the step).
    pub fn step(&mut self, w: &WindowStart, k: u64) -> Result<(FrameLoc, u64, proto::wire::StepView<'_>), ReadError> {
        let (index, maps) = self.part(w.overlay);
        let (position, slot) = (w.start + k, index.streams[w.stream].1);
        let (loc, seq) = (index.loc(w.stream, position), index.seq(w.stream, position));
        let (found_seq, step) = maps.step(loc)?;
        if (found_seq, step.meta.slot) != (seq, slot) {
            return Err(ReadError::NotIndexed { segment: loc.segment, offset: loc.offset, slot, seq, found_slot: step.meta.slot, found_seq });
        }
        Ok((loc, seq, step))
    }
}

/// Writes into possibly uninitialised memory through raw copies, bounds-checked.
struct Out<'a> {
    buf: &'a mut [MaybeUninit<u8>],
}

impl Out<'_> {
    fn put(&mut self, at: usize, bytes: &[u8]) {
        let dst = &mut self.buf[at..at + bytes.len()];
        // SAFETY: `dst` has exactly `bytes.len()` elements (checked by the slice above).
        unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), dst.as_mut_ptr().cast::<u8>(), bytes.len()) }
    }

    fn zero(&mut self, range: std::ops::Range<usize>) {
        for b in &mut self.buf[range] {
            b.write(0);
        }
    }
}

/// Fills `buf` (exactly `layout.total` bytes) with the batch of `windows` × `meta.length` steps.
/// `meta.running_hash` is written as given; see [`finish_hash`].
pub fn assemble(pool: &mut Pool<'_>, windows: &[WindowStart], meta: &BatchMeta, layout: &BatchLayout, buf: &mut [MaybeUninit<u8>]) -> Result<(), ReadError> {
    assert_eq!(buf.len(), layout.total, "batch slice must match its layout");
    let mut out = Out { buf };
    let mut head = [0u8; BATCH_META_BYTES];
    wire::encode_batch_meta(meta, &mut head).expect("meta buffer is BATCH_META_BYTES long");
    out.put(0, &head);
    // Alignment gaps between sections.
    let sections = [&layout.seq, &layout.action, &layout.reward, &layout.obs, &layout.stream, &layout.is_first, &layout.is_last, &layout.is_terminal];
    for pair in sections.windows(2) {
        out.zero(pair[0].end..pair[1].start);
    }
    out.zero(layout.is_terminal.end..layout.total);

    let t_len = meta.length as usize;
    let obs_bytes = meta.obs_bytes as usize;
    let action_bytes = 4 * meta.action_len as usize;
    for (row, w) in windows.iter().enumerate() {
        for t in 0..t_len {
            let i = row * t_len + t;
            let (seq, step) = check_step(pool, w, t as u64, meta)?;
            let m = &step.meta;
            out.put(layout.seq.start + 8 * i, &seq.to_le_bytes());
            let mut a = layout.action.start + action_bytes * i;
            for v in step.action() {
                out.put(a, &v.to_le_bytes());
                a += 4;
            }
            out.put(layout.reward.start + 4 * i, &m.reward.to_le_bytes());
            out.put(layout.obs.start + obs_bytes * i, step.obs);
            let stream = w.stream as u32 | if w.overlay { OVERLAY_STREAM_BIT } else { 0 };
            out.put(layout.stream.start + 4 * i, &stream.to_le_bytes());
            out.put(layout.is_first.start + i, &[m.is_first() as u8]);
            out.put(layout.is_last.start + i, &[m.is_last() as u8]);
            out.put(layout.is_terminal.start + i, &[m.is_terminal() as u8]);
        }
    }
    Ok(())
}

/// Reads step `k` of window `w` and checks that it has the batch's observation and action sizes
/// (a stored step of other sizes is corruption: `meta.json` and the segments disagree).
pub fn check_step<'p>(pool: &'p mut Pool<'_>, w: &WindowStart, k: u64, meta: &BatchMeta) -> Result<(u64, wire::StepView<'p>), ReadError> {
    let (loc, seq, step) = pool.step(w, k)?;
    let (obs_bytes, action_len) = (meta.obs_bytes as usize, meta.action_len as usize);
    let corrupt = |what, declared, available| ReadError::Corrupt {
        segment: loc.segment,
        offset: loc.offset,
        source: wire::DecodeError::LengthMismatch { what, declared, available },
    };
    if step.obs.len() != obs_bytes {
        return Err(corrupt("observation bytes of a stored step vs the dataset's meta.json", obs_bytes, step.obs.len()));
    }
    if step.meta.action_len as usize != action_len {
        return Err(corrupt("action values of a stored step vs the dataset's meta.json", action_len, step.meta.action_len as usize));
    }
    Ok((seq, step))
}

/// Offset of `running_hash` inside the batch meta.
pub const RUNNING_HASH_OFFSET: usize = 32;

/// Extends `state` with the batch's data keys (everything after the meta) and writes the result
/// into the meta's `running_hash`. Returns the new state. `buf` must have been filled by [`assemble`].
pub fn finish_hash(state: u64, buf: &mut [MaybeUninit<u8>]) -> u64 {
    // SAFETY: `assemble` initialised every byte of `buf`.
    let bytes: &[u8] = unsafe { std::slice::from_raw_parts(buf.as_ptr().cast::<u8>(), buf.len()) };
    let h = wire::batch_hash(state, &bytes[BATCH_META_BYTES..]);
    Out { buf }.put(RUNNING_HASH_OFFSET, &h.to_le_bytes());
    h
}
