//! Views: which stored steps a learner's batches are drawn from, without copying or changing the
//! dataset. A view turns the dataset's index into [`Span`]s for the sampler.
//!
//! Every view first limits each dataset to its newest `capacity` steps by arrival (FIFO eviction:
//! older steps are no longer sampled, but stay on disk and readable, so recordings that name them
//! still replay). Within those *held* steps, by insertion order (i.e. env step):
//!
//! | view | steps | paper |
//! |---|---|---|
//! | `full` | all held steps | Passive, Tandem |
//! | `first_half` | the first ⌊n/2⌋ held steps | "suboptimal" data |
//! | `second_half` | the rest | "expert" data |
//! | `uniform_half` | a seeded half of the held steps, in blocks of [`UNIFORM_HALF_BLOCK`] | "mixed" data |
//! | `with_overlay:<dataset>` | all held steps of this dataset and of `<dataset>`, one pool | Passive + self-generated data |
//!
//! `uniform_half` selects blocks, not steps, so that DreamerV3's windows of T consecutive steps
//! stay meaningful: a block is [`UNIFORM_HALF_BLOCK`] = 1024 consecutive steps of one slot (the
//! positions `[1024·k, 1024·(k+1))` of its stream, DreamerV3's replay chunk size), so a selected
//! block alone holds 1024 − T + 1 windows (961 for T = 64), and adjacent selected blocks form one
//! span that windows may cross, as in the stream itself. Blocks are paired (`2j`, `2j + 1`) and a
//! seeded coin per pair, from the experiment seed, the dataset name, the stream's producer and
//! slot and `j`, picks one: exactly half of every complete pair, each block with probability ½, and
//! a block's choice never changes as the dataset grows or is evicted. `uniform_half:<seed>`
//! names the seed explicitly instead of the experiment's.
//!
//! `with_overlay` samples uniformly over the windows of both datasets together; a window lies
//! within one stream of one dataset, so it never runs from the base into the overlay.
use proto::rng::SplitMix64;
use proto::wire;

use crate::index::Index;
use crate::sampler::Span;

/// Steps per `uniform_half` block, per stream.
pub const UNIFORM_HALF_BLOCK: u64 = 1024;

pub use proto::regime::{View, VIEW_NAMES};

/// The first insertion index the sampler may draw from: FIFO eviction beyond `capacity` steps.
pub fn held_from(index: &Index, capacity: u64) -> u64 {
    index.len.saturating_sub(capacity)
}

/// One span per stream covering the held insertion indices `[from, to)`.
fn between(index: &Index, overlay: bool, from: u64, to: u64) -> Vec<Span> {
    (0..index.streams.len())
        .map(|stream| {
            let (lo, hi) = index.positions_between(stream, from, to);
            Span { overlay, stream, lo, hi }
        })
        .collect()
}

/// The spans of `view` over `base` (and `overlay`, for `with_overlay`), each dataset limited to its
/// newest `capacity` steps. `dataset` and `seed` feed `uniform_half`'s coins.
pub fn spans(view: &View, dataset: &str, base: &Index, overlay: Option<&Index>, capacity: u64, seed: u64) -> Vec<Span> {
    let from = held_from(base, capacity);
    let half = from + (base.len - from) / 2;
    match view {
        View::Full => between(base, false, from, u64::MAX),
        View::FirstHalf => between(base, false, from, half),
        View::SecondHalf => between(base, false, half, u64::MAX),
        View::UniformHalf { seed: explicit } => {
            let seed = explicit.unwrap_or(seed) ^ wire::batch_hash(wire::HASH_START, dataset.as_bytes());
            between(base, false, from, u64::MAX).into_iter().flat_map(|s| uniform_half(base, s, seed)).collect()
        }
        View::WithOverlay { .. } => {
            let mut out = between(base, false, from, u64::MAX);
            if let Some(o) = overlay {
                out.extend(between(o, true, held_from(o, capacity), u64::MAX));
            }
            out
        }
    }
}

/// Whether block `block` of the stream keyed `key` is the chosen one of its pair.
fn block_chosen(seed: u64, key: (u16, u32), block: u64) -> bool {
    let stream_key = ((key.0 as u64) << 32) | key.1 as u64;
    let mut rng = SplitMix64::new(seed ^ stream_key.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (block / 2).wrapping_mul(0xD1B5_4A32_D192_ED03));
    (rng.next_u64() >> 63) == block % 2
}

/// The chosen blocks of `span`, clipped to it, adjacent ones merged.
fn uniform_half(index: &Index, span: Span, seed: u64) -> Vec<Span> {
    let key = index.streams[span.stream];
    let mut out: Vec<Span> = Vec::new();
    if span.hi <= span.lo {
        return out;
    }
    for block in span.lo / UNIFORM_HALF_BLOCK..=(span.hi - 1) / UNIFORM_HALF_BLOCK {
        if !block_chosen(seed, key, block) {
            continue;
        }
        let lo = (block * UNIFORM_HALF_BLOCK).max(span.lo);
        let hi = ((block + 1) * UNIFORM_HALF_BLOCK).min(span.hi);
        match out.last_mut() {
            Some(prev) if prev.hi == lo => prev.hi = hi,
            _ => out.push(Span { lo, hi, ..span }),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::{FrameLoc, WrittenRecord};

    /// An index of `slots` streams of `steps` steps each, stored round-robin (as one actor does).
    fn index(slots: u32, steps: u64) -> Index {
        let mut index = Index::default();
        let records: Vec<WrittenRecord> = (0..steps)
            .flat_map(|seq| (0..slots).map(move |slot| (seq, slot)))
            .map(|(seq, slot)| WrittenRecord { source: 0, slot, seq, loc: FrameLoc { segment: 0, offset: 0, len: 0 }, is_last: false })
            .collect();
        index.add(&records);
        index
    }

    fn steps_in(spans: &[Span]) -> u64 {
        spans.iter().map(|s| s.hi - s.lo).sum()
    }

    #[test]
    fn view_names_parse_and_others_do_not() {
        assert_eq!(View::parse("full"), Some(View::Full));
        assert_eq!(View::parse("uniform_half"), Some(View::UniformHalf { seed: None }));
        assert_eq!(View::parse("uniform_half:7"), Some(View::UniformHalf { seed: Some(7) }));
        assert_eq!(View::parse("with_overlay:passive"), Some(View::WithOverlay { overlay: "passive".into() }));
        for bad in ["", "Full", "half", "uniform_half:x", "with_overlay", "with_overlay:", "first_half:3"] {
            assert_eq!(View::parse(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn uniform_half_holds_exactly_one_block_of_every_pair_and_depends_on_the_seed() {
        // 2 streams × 8 blocks: 4 complete pairs each, so exactly 8 of the 16 blocks.
        let idx = index(2, 8 * UNIFORM_HALF_BLOCK);
        let view = View::UniformHalf { seed: None };
        let a = spans(&view, "d", &idx, None, u64::MAX, 1);
        assert_eq!(steps_in(&a), 8 * UNIFORM_HALF_BLOCK);
        for s in &a {
            assert_eq!((s.lo % UNIFORM_HALF_BLOCK, s.hi % UNIFORM_HALF_BLOCK), (0, 0), "{s:?} must be whole blocks");
        }
        for stream in 0..2 {
            for pair in 0..4u64 {
                let held = |block: u64| a.iter().any(|s| s.stream == stream && s.lo <= block * UNIFORM_HALF_BLOCK && (block + 1) * UNIFORM_HALF_BLOCK <= s.hi);
                assert!(held(2 * pair) != held(2 * pair + 1), "stream {stream} pair {pair}: exactly one block");
            }
        }
        assert_eq!(spans(&view, "d", &idx, None, u64::MAX, 1), a, "the same (dataset, seed) gives the same half");
        let others: Vec<Vec<Span>> = (2..6).map(|seed| spans(&view, "d", &idx, None, u64::MAX, seed)).collect();
        assert!(others.iter().any(|o| *o != a), "another seed must choose another half");
        assert!(["e", "f", "g", "h"].iter().any(|name| spans(&view, name, &idx, None, u64::MAX, 1) != a), "the dataset name feeds the coins");
        assert_eq!(spans(&View::UniformHalf { seed: Some(9) }, "d", &idx, None, u64::MAX, 1), spans(&view, "d", &idx, None, u64::MAX, 9));
    }

    #[test]
    fn uniform_half_keeps_its_choice_as_the_dataset_grows() {
        let view = View::UniformHalf { seed: None };
        let small = spans(&view, "d", &index(1, 6 * UNIFORM_HALF_BLOCK), None, u64::MAX, 3);
        let large = spans(&view, "d", &index(1, 20 * UNIFORM_HALF_BLOCK + 17), None, u64::MAX, 3);
        let in_spans = |spans: &[Span], p: u64| spans.iter().any(|s| s.lo <= p && p < s.hi);
        for p in (0..6 * UNIFORM_HALF_BLOCK).step_by(97) {
            assert_eq!(in_spans(&small, p), in_spans(&large, p), "position {p}");
        }
    }

    #[test]
    fn halves_split_the_held_steps_by_insertion_order() {
        let idx = index(2, 100); // insertion i is slot i % 2, seq i / 2
        let first = spans(&View::FirstHalf, "d", &idx, None, u64::MAX, 0);
        let second = spans(&View::SecondHalf, "d", &idx, None, u64::MAX, 0);
        assert_eq!(first.iter().map(|s| (s.lo, s.hi)).collect::<Vec<_>>(), vec![(0, 50), (0, 50)]);
        assert_eq!(second.iter().map(|s| (s.lo, s.hi)).collect::<Vec<_>>(), vec![(50, 100), (50, 100)]);
    }

    #[test]
    fn beyond_capacity_only_the_newest_steps_are_held() {
        let idx = index(2, 100); // 200 steps; capacity 60 holds insertions 140..200: seqs 70..100
        let full = spans(&View::Full, "d", &idx, None, 60, 0);
        assert_eq!(full.iter().map(|s| (s.lo, s.hi)).collect::<Vec<_>>(), vec![(70, 100), (70, 100)]);
        let second = spans(&View::SecondHalf, "d", &idx, None, 60, 0);
        assert_eq!(second.iter().map(|s| (s.lo, s.hi)).collect::<Vec<_>>(), vec![(85, 100), (85, 100)]);
        assert_eq!(held_from(&idx, 1000), 0);
    }

    #[test]
    fn with_overlay_pools_both_datasets_and_marks_the_overlay_spans() {
        let (base, overlay) = (index(2, 50), index(1, 30));
        let view = View::parse("with_overlay:o").unwrap();
        let s = spans(&view, "d", &base, Some(&overlay), u64::MAX, 0);
        assert_eq!(
            s,
            vec![
                Span { overlay: false, stream: 0, lo: 0, hi: 50 },
                Span { overlay: false, stream: 1, lo: 0, hi: 50 },
                Span { overlay: true, stream: 0, lo: 0, hi: 30 },
            ]
        );
        let capped = spans(&view, "d", &base, Some(&overlay), 20, 0);
        assert_eq!(capped.iter().map(|s| (s.overlay, s.lo, s.hi)).collect::<Vec<_>>(), vec![(false, 40, 50), (false, 40, 50), (true, 10, 30)]);
    }
}
