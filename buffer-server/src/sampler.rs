//! Which windows a batch is cut from, and how many batches a learner may have.
//!
//! DreamerV3 replays uniformly over all windows of `T` consecutive steps of the stored step
//! streams (one stream per actor slot, in sequence order). A window may cross an episode boundary;
//! the step's `is_first` flag marks the reset inside it. A view (`crate::views`) restricts the
//! streams to spans `[lo, hi)` of positions, and a window must lie inside one span; a stream may
//! have several spans (`uniform_half`), and spans may come from an overlay dataset.
//!
//! With `W_i = max(0, hi_i − lo_i − T + 1)` windows in span `i` and `W = Σ W_i`, each window is
//! drawn with probability `1/W`, independently for each of the `B` rows of a batch (with
//! replacement), from a seeded generator: the same seed and the same data give the same batches.
use proto::rng::SplitMix64;

/// Where a window starts: which dataset (base or overlay), stream index and the position of its
/// first step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct WindowStart {
    /// Whether the stream is one of the overlay dataset's (`with_overlay`), not the base's.
    pub overlay: bool,
    pub stream: usize,
    pub start: u64,
}

/// Positions `[lo, hi)` of one stream that windows may lie in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Span {
    /// Whether `stream` indexes the overlay dataset's streams.
    pub overlay: bool,
    pub stream: usize,
    pub lo: u64,
    pub hi: u64,
}

impl Span {
    fn windows(&self, length: u64) -> u64 {
        (self.hi.saturating_sub(self.lo) + 1).saturating_sub(length)
    }
}

/// Uniform window sampler over a set of spans.
#[derive(Debug, Clone)]
pub struct WindowSampler {
    rng: SplitMix64,
    spans: Vec<Span>,
}

impl WindowSampler {
    pub fn new(seed: u64) -> Self {
        Self { rng: SplitMix64::new(seed), spans: Vec::new() }
    }

    /// Replaces the spans windows are drawn from (a view's, at the data's current extent).
    pub fn set_spans(&mut self, spans: Vec<Span>) {
        self.spans = spans;
    }

    /// Number of distinct windows of `length` steps.
    pub fn windows(&self, length: u64) -> u64 {
        self.spans.iter().map(|s| s.windows(length)).sum()
    }

    /// One window, uniformly over all windows of `length`; `None` if there is none.
    pub fn sample(&mut self, length: u64) -> Option<WindowStart> {
        self.sample_batch(1, length).map(|mut w| w.remove(0))
    }

    /// `rows` windows drawn independently (a B×T batch); `None` if there is no window.
    pub fn sample_batch(&mut self, rows: usize, length: u64) -> Option<Vec<WindowStart>> {
        // cumulative[i] = windows in spans 0..=i.
        let mut total = 0u64;
        let cumulative: Vec<u64> = self
            .spans
            .iter()
            .map(|s| {
                total += s.windows(length);
                total
            })
            .collect();
        if total == 0 || length == 0 {
            return None;
        }
        let out = (0..rows)
            .map(|_| {
                // Multiply-shift maps 64 random bits to [0, total) with negligible bias for total < 2^40.
                let k = ((self.rng.next_u64() as u128 * total as u128) >> 64) as u64;
                let i = cumulative.partition_point(|&c| c <= k);
                let before = if i == 0 { 0 } else { cumulative[i - 1] };
                let s = &self.spans[i];
                WindowStart { overlay: s.overlay, stream: s.stream, start: s.lo + (k - before) }
            })
            .collect();
        Some(out)
    }
}

/// The train-ratio limiter: the one rule of `proto::regime`.
pub use proto::regime::TrainRatio as RatioLimiter;

#[cfg(test)]
mod tests {
    use super::*;

    fn span(stream: usize, lo: u64, hi: u64) -> Span {
        Span { overlay: false, stream, lo, hi }
    }

    fn three_spans() -> Vec<Span> {
        // For T = 4: starts 0..=6 (7 windows); shorter than T (none); starts 5, 6 (2 windows).
        vec![span(0, 0, 10), span(1, 0, 3), span(2, 5, 10)]
    }

    #[test]
    fn windows_are_counted_per_span() {
        let mut s = WindowSampler::new(0);
        s.set_spans(three_spans());
        assert_eq!(s.windows(4), 9);
        assert_eq!(s.windows(10), 1);
        assert_eq!(s.windows(11), 0);
    }

    #[test]
    fn every_window_is_drawn_equally_often() {
        // 7 + 2 windows; 90 000 draws: 10 000 expected each, binomial sd = sqrt(90000·(1/9)·(8/9)) ≈ 94.3.
        let mut s = WindowSampler::new(42);
        s.set_spans(three_spans());
        let mut counts = std::collections::HashMap::new();
        for _ in 0..90_000 {
            *counts.entry(s.sample(4).unwrap()).or_insert(0i64) += 1;
        }
        let mut expected: Vec<WindowStart> = (0..7).map(|start| WindowStart { overlay: false, stream: 0, start }).collect();
        expected.extend([5, 6].map(|start| WindowStart { overlay: false, stream: 2, start }));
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
            s.set_spans(vec![span(0, 0, 100), span(1, 0, 50)]);
            s
        };
        let (mut a, mut b) = (make(), make());
        for _ in 0..10 {
            assert_eq!(a.sample_batch(16, 8), b.sample_batch(16, 8));
        }
        assert_eq!(WindowSampler::new(1).sample_batch(1, 4), None);
    }

    #[test]
    fn windows_stay_inside_one_span_even_between_spans_of_one_stream() {
        // Stream 0 holds positions 0..10 and 20..26 (a gap between them); the overlay's stream 0
        // holds 0..5. For T = 4: 7 + 3 + 2 windows, none starting at 7..=19 of stream 0.
        let mut s = WindowSampler::new(3);
        s.set_spans(vec![span(0, 0, 10), span(0, 20, 26), Span { overlay: true, stream: 0, lo: 0, hi: 5 }]);
        assert_eq!(s.windows(4), 12);
        let mut seen = std::collections::HashSet::new();
        for _ in 0..2000 {
            let w = s.sample(4).unwrap();
            let fits = if w.overlay { w.start + 4 <= 5 } else { w.start + 4 <= 10 || (20..=22).contains(&w.start) };
            assert!(fits, "{w:?} leaves its span");
            seen.insert(w);
        }
        assert_eq!(seen.len(), 12, "every window is reachable");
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
