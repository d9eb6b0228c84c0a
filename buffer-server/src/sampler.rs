//! Which windows a batch is cut from, and how many batches a learner may have.
//!
//! DreamerV3 replays uniformly over all windows of `T` consecutive steps of the stored step
//! streams (one stream per actor slot, in sequence order). A window may cross an episode boundary;
//! the step's `is_first` flag marks the reset inside it. A view restricts each stream to a range
//! `[lo, hi)` of positions, and a window must lie inside it.
//!
//! With `W_s = max(0, hi_s − lo_s − T + 1)` windows in stream `s` and `W = Σ W_s`, each window is
//! drawn with probability `1/W`, independently for each of the `B` rows of a batch (with
//! replacement), from a seeded generator: the same seed and the same data give the same batches.
use proto::rng::SplitMix64;

/// Where a window starts: stream index and the position of its first step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct WindowStart {
    pub stream: usize,
    pub start: u64,
}

/// Uniform window sampler over a set of streams.
#[derive(Debug, Clone)]
pub struct WindowSampler {
    rng: SplitMix64,
    /// Per stream: the `[lo, hi)` range of positions in the view.
    ranges: Vec<(u64, u64)>,
}

impl WindowSampler {
    pub fn new(seed: u64) -> Self {
        Self { rng: SplitMix64::new(seed), ranges: Vec::new() }
    }

    /// Sets stream `stream`'s in-view range to `[lo, hi)` (adding streams as needed).
    pub fn set_range(&mut self, stream: usize, lo: u64, hi: u64) {
        if self.ranges.len() <= stream {
            self.ranges.resize(stream + 1, (0, 0));
        }
        self.ranges[stream] = (lo, hi.max(lo));
    }

    fn windows_in(&self, stream: usize, length: u64) -> u64 {
        let (lo, hi) = self.ranges[stream];
        (hi - lo + 1).saturating_sub(length)
    }

    /// Number of distinct windows of `length` steps.
    pub fn windows(&self, length: u64) -> u64 {
        (0..self.ranges.len()).map(|s| self.windows_in(s, length)).sum()
    }

    /// One window, uniformly over all windows of `length`; `None` if there is none.
    pub fn sample(&mut self, length: u64) -> Option<WindowStart> {
        let total = self.windows(length);
        if total == 0 || length == 0 {
            return None;
        }
        // Multiply-shift maps 64 random bits to [0, total) with negligible bias for total < 2^40.
        let mut k = ((self.rng.next_u64() as u128 * total as u128) >> 64) as u64;
        for stream in 0..self.ranges.len() {
            let w = self.windows_in(stream, length);
            if k < w {
                return Some(WindowStart { stream, start: self.ranges[stream].0 + k });
            }
            k -= w;
        }
        unreachable!("k < total = Σ windows")
    }

    /// `rows` windows drawn independently (a B×T batch); `None` if there is no window.
    pub fn sample_batch(&mut self, rows: usize, length: u64) -> Option<Vec<WindowStart>> {
        (0..rows).map(|_| self.sample(length)).collect()
    }
}

/// Keeps an online learner at the configured train ratio: replayed steps per inserted env step.
///
/// With `r = train_ratio`, `B·T = batch_steps` and `m = min_steps`, after `n` inserted steps the
/// learner may have had `0` batches while `n < m`, and `1 + ⌊(n − m)·r / (B·T)⌋` from then on:
/// the first batch as soon as the buffer holds `m` steps, then one batch per `B·T / r` env steps
/// (with the paper's 512 and 16×64: one train step per 2 env steps).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RatioLimiter {
    pub train_ratio: f64,
    pub batch_steps: u64,
    pub min_steps: u64,
}

impl RatioLimiter {
    /// Total batches allowed after `inserted` env steps.
    pub fn allowed(&self, inserted: u64) -> u64 {
        if inserted < self.min_steps {
            return 0;
        }
        1 + ((inserted - self.min_steps) as f64 * self.train_ratio / self.batch_steps as f64).floor() as u64
    }

    /// Whether batch number `served` (0-based) may be handed out after `inserted` env steps.
    pub fn may_serve(&self, served: u64, inserted: u64) -> bool {
        served < self.allowed(inserted)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_are_counted_per_stream_within_their_ranges() {
        let mut s = WindowSampler::new(0);
        s.set_range(0, 0, 10); // starts 0..=6 for T = 4: 7 windows
        s.set_range(1, 0, 3); // shorter than T: none
        s.set_range(2, 5, 10); // starts 5, 6: 2 windows
        assert_eq!(s.windows(4), 9);
        assert_eq!(s.windows(10), 1);
        assert_eq!(s.windows(11), 0);
    }

    #[test]
    fn every_window_is_drawn_equally_often() {
        // 7 + 2 windows; 90 000 draws: 10 000 expected each, binomial sd = sqrt(90000·(1/9)·(8/9)) ≈ 94.3.
        let mut s = WindowSampler::new(42);
        s.set_range(0, 0, 10);
        s.set_range(1, 0, 3);
        s.set_range(2, 5, 10);
        let mut counts = std::collections::HashMap::new();
        for _ in 0..90_000 {
            *counts.entry(s.sample(4).unwrap()).or_insert(0i64) += 1;
        }
        let mut expected: Vec<WindowStart> = (0..7).map(|start| WindowStart { stream: 0, start }).collect();
        expected.extend([5, 6].map(|start| WindowStart { stream: 2, start }));
        assert_eq!(counts.len(), expected.len(), "{counts:?}");
        for w in expected {
            let c = counts[&w];
            assert!((c - 10_000).abs() < 4 * 95, "{w:?} drawn {c} times");
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_batches() {
        let make = || {
            let mut s = WindowSampler::new(7);
            s.set_range(0, 0, 100);
            s.set_range(1, 0, 50);
            s
        };
        let (mut a, mut b) = (make(), make());
        for _ in 0..10 {
            assert_eq!(a.sample_batch(16, 8), b.sample_batch(16, 8));
        }
        assert_eq!(WindowSampler::new(1).sample_batch(1, 4), None);
    }

    #[test]
    fn the_paper_ratio_allows_one_batch_per_two_env_steps_after_the_minimum() {
        // 512 replayed steps per env step, 16×64 = 1024 steps per batch: 0.5 batches per env step.
        let l = RatioLimiter { train_ratio: 512.0, batch_steps: 16 * 64, min_steps: 1024 };
        assert_eq!(l.allowed(1023), 0);
        assert_eq!(l.allowed(1024), 1);
        assert_eq!(l.allowed(1025), 1);
        assert_eq!(l.allowed(1026), 2);
        assert_eq!(l.allowed(1024 + 2000), 1001);
        assert!(l.may_serve(0, 1024) && !l.may_serve(1, 1025) && l.may_serve(1, 1026));
    }
}
