//! SplitMix64: a tiny seedable generator for reproducible choices (random policies, fuzz inputs).
//! Not for cryptography.

#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

/// The state's increment: 2^64 / φ.
const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// SplitMix64's output function of a state.
fn finalize(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(GOLDEN);
        finalize(self.0)
    }

    /// Output `n` (from 0) of the generator seeded with `seed`, without drawing the ones before:
    /// SplitMix64's state is a counter, so any draw can be read directly (e.g. per update).
    pub fn nth(seed: u64, n: u64) -> u64 {
        finalize(seed.wrapping_add(n.wrapping_add(1).wrapping_mul(GOLDEN)))
    }

    /// Uniform in `0..n` (`n` ≥ 1; the modulo bias is below 2^-40 for the n used here).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// Uniform in `[0, 1)` with 24 bits of precision.
    pub fn unit_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_output_for_seed_zero_matches_the_published_splitmix64_value() {
        // Reference value of SplitMix64 (Vigna) from state 0: 0xE220A8397B1DCDAF.
        assert_eq!(SplitMix64::new(0).next_u64(), 0xE220_A839_7B1D_CDAF);
    }

    #[test]
    fn nth_reads_the_draw_the_sequence_gives_at_that_place() {
        for seed in [0, 7, u64::MAX] {
            let mut r = SplitMix64::new(seed);
            for n in 0..100 {
                assert_eq!(SplitMix64::nth(seed, n), r.next_u64(), "seed {seed}, draw {n}");
            }
        }
    }

    #[test]
    fn unit_values_stay_in_the_unit_interval() {
        let mut r = SplitMix64::new(5);
        assert!((0..10_000).map(|_| r.unit_f32()).all(|v| (0.0..1.0).contains(&v)));
    }
}
