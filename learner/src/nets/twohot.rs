//! Two-hot encoding over a fixed grid of bins (DreamerV3, section 3, "Robust predictions").
//!
//! A scalar `x` between neighbouring bins `b_k ≤ x < b_{k+1}` becomes the vector with weight
//! `(b_{k+1} − x)/(b_{k+1} − b_k)` on bin `k` and `(x − b_k)/(b_{k+1} − b_k)` on bin `k + 1`;
//! outside `[b_0, b_{n−1}]` all weight goes to the nearest end bin. Shapes: `x [..]`,
//! `bins [n]`, encoding `[.., n]`. Decoding is the expectation `Σ_k p_k b_k`, summed from the
//! outside in so that symmetric bins with uniform `p` give exactly 0.
//!
//! The reward and value heads ([`super::TwoHotHead`]) use the 2024 reference's bins
//! `symexp(linspace(−20, 20, 255))`: the target is `twohot(y)` between raw-valued bins and the
//! prediction `Σ p_k b_k`.
use tch::{Device, Kind, Tensor};

/// `n` bins evenly spaced over `[lo, hi]` (f32 `[n]`), mirrored so that `bins[i] = −bins[n−1−i]`
/// exactly whenever `lo = −hi` (and the middle bin of an odd grid is exactly 0).
pub fn bins(n: i64, lo: f64, hi: f64, device: Device) -> Tensor {
    assert!(n >= 2 && lo < hi, "bins needs n ≥ 2 and lo < hi, got n={n}, lo={lo}, hi={hi}");
    let step = (hi - lo) / (n - 1) as f64;
    let values: Vec<f32> = if lo == -hi {
        let half: Vec<f64> = (0..(n + 1) / 2).map(|i| lo + step * i as f64).collect();
        let mut v: Vec<f64> = half.clone();
        if n % 2 == 1 {
            *v.last_mut().unwrap() = 0.0;
        }
        let mirrored: Vec<f64> = half[..(n / 2) as usize].iter().rev().map(|b| -b).collect();
        v.extend(mirrored);
        v.into_iter().map(|b| b as f32).collect()
    } else {
        (0..n).map(|i| (lo + step * i as f64) as f32).collect()
    };
    Tensor::from_slice(&values).to_device(device)
}

/// The two-hot encoding of `x [..]` over increasing `bins [n]`: `[.., n]`, each row sums to 1.
///
/// A value between two bins splits its weight between them by closeness (0.25 over bins 0 and 1:
/// ¾ to 0, ¼ to 1); one on a bin, or outside them all, puts it all on the nearest:
///
/// ```
/// use learner::nets::twohot::encode;
/// use tch::Tensor;
///
/// let bins = Tensor::from_slice(&[-1f32, 0., 1., 2.]);
/// let rows = encode(&Tensor::from_slice(&[0.25f32, 1., 5.]), &bins);
/// let rows: Vec<f32> = Vec::try_from(rows.view([-1])).unwrap();
/// assert_eq!(rows, [0., 0.75, 0.25, 0., 0., 0., 1., 0., 0., 0., 0., 1.]);
/// ```
pub fn encode(x: &Tensor, bins: &Tensor) -> Tensor {
    let n = bins.size()[0];
    let near = Neighbours::of(x, bins);
    let mut out_shape = near.below.size();
    out_shape.push(n);
    Tensor::zeros(out_shape.as_slice(), (Kind::Float, bins.device())).scatter_add(-1, &near.below.unsqueeze(-1), &near.w_below.unsqueeze(-1)).scatter_add(
        -1,
        &near.above.unsqueeze(-1),
        &near.w_above.unsqueeze(-1),
    )
}

/// The two bins of the two-hot encoding of each `x [..]` and their weights, all `[..]`: the
/// encoding's only non-zero entries, so a loss against it can gather two log-probabilities a
/// row instead of multiplying all `n`. One on a bin, or outside them all, has `below = above`
/// and half its weight on each.
#[derive(Debug)]
pub struct Neighbours {
    /// Index of the last bin `≤ x` (0 below the grid).
    pub below: Tensor,
    /// Index of the first bin `> x` (`n − 1` above the grid).
    pub above: Tensor,
    /// Weight on `below`, `(b_above − x) / (b_above − b_below)`.
    pub w_below: Tensor,
    /// Weight on `above`, `(x − b_below) / (b_above − b_below)`.
    pub w_above: Tensor,
}

impl Neighbours {
    /// The neighbours of `x [..]` among increasing `bins [n]` (no gradient).
    pub fn of(x: &Tensor, bins: &Tensor) -> Neighbours {
        let n = bins.size()[0];
        let x = x.to_kind(Kind::Float).detach();
        // How many bins are ≤ x, each row found by bisection.
        let at_or_below = x.contiguous().searchsorted(bins, false, true, "right", None::<Tensor>);
        let below = (&at_or_below - 1).clamp(0, n - 1);
        let above = at_or_below.clamp(0, n - 1);
        let equal = below.eq_tensor(&above);
        let shape = below.size();
        let pick = |idx: &Tensor| bins.index_select(0, &idx.reshape([-1])).reshape(shape.as_slice());
        let one = x.ones_like();
        let to_below = one.where_self(&equal, &(pick(&below) - &x).abs());
        let to_above = one.where_self(&equal, &(pick(&above) - &x).abs());
        let total = &to_below + &to_above;
        Neighbours { w_below: &to_above / &total, w_above: &to_below / &total, below, above }
    }

    /// `Σ_k twohot(x)_k · v_k` over the last axis of `values [.., n]`: `[..]`. One gather of
    /// both bins, so the gradient of `values` is one scatter into zeros.
    pub fn dot(&self, values: &Tensor) -> Tensor {
        let index = Tensor::stack(&[&self.below, &self.above], -1);
        let weight = Tensor::stack(&[&self.w_below, &self.w_above], -1);
        (values.gather(-1, &index, false) * weight).sum_dim_intlist(-1, false, Kind::Float)
    }
}

/// The expectation `Σ_k probs_k · bins_k` over the last axis of `probs [.., n]`: `[..]`.
/// Sums mirrored pairs first, so symmetric bins under uniform probabilities give exactly 0.
pub fn decode(probs: &Tensor, bins: &Tensor) -> Tensor {
    let n = bins.size()[0];
    let weighted = probs.to_kind(Kind::Float) * bins;
    let m = n / 2;
    let left = weighted.narrow(-1, 0, m).flip([-1]);
    let right = weighted.narrow(-1, n - m, m);
    let paired = (left + right).sum_dim_intlist(-1, false, Kind::Float);
    if n % 2 == 1 {
        paired + weighted.select(-1, m)
    } else {
        paired
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{close, vals};

    #[test]
    fn the_critic_bins_span_minus_twenty_to_twenty_symmetrically() {
        // linspace(−20, 20, 255): step 40/254, middle bin (index 127) exactly 0.
        let b = vals(&bins(255, -20.0, 20.0, Device::Cpu));
        assert_eq!(b.len(), 255);
        assert_eq!((b[0], b[127], b[254]), (-20.0, 0.0, 20.0));
        close(&[b[128]], &[40.0 / 254.0], 1e-6);
        assert!((0..255).all(|i| b[i] == -b[254 - i]));
    }

    #[test]
    fn two_hot_puts_all_weight_on_a_bin_it_hits_exactly() {
        // bins [−2, −1, 0, 1, 2]; x = 1 is bin 3 → [0, 0, 0, 1, 0]; x = −2 is bin 0.
        let b = bins(5, -2.0, 2.0, Device::Cpu);
        let e = encode(&Tensor::from_slice(&[1.0f32, -2.0, 2.0]), &b);
        close(&vals(&e), &[0., 0., 0., 1., 0., 1., 0., 0., 0., 0., 0., 0., 0., 0., 1.], 1e-6);
    }

    #[test]
    fn two_hot_splits_weight_between_neighbours_by_distance() {
        // x = 0.25 lies between bins 0 and 1 (indices 2, 3): weights 0.75 and 0.25.
        // x = −1.9 lies between −2 and −1: weight 0.9 on −2 and 0.1 on −1.
        let b = bins(5, -2.0, 2.0, Device::Cpu);
        let e = encode(&Tensor::from_slice(&[0.25f32, -1.9]), &b);
        close(&vals(&e), &[0., 0., 0.75, 0.25, 0., 0.9, 0.1, 0., 0., 0.], 1e-6);
    }

    #[test]
    fn two_hot_clamps_values_outside_the_range_to_the_end_bins() {
        // x = 7 > 2 → all weight on the last bin; x = −3 < −2 → all on the first.
        let b = bins(5, -2.0, 2.0, Device::Cpu);
        let e = encode(&Tensor::from_slice(&[7.0f32, -3.0]), &b);
        close(&vals(&e), &[0., 0., 0., 0., 1., 1., 0., 0., 0., 0.], 1e-6);
    }

    #[test]
    fn decoding_an_encoding_gives_back_the_value_inside_the_range() {
        let b = bins(255, -20.0, 20.0, Device::Cpu);
        let x = Tensor::from_slice(&[-19.99f32, -3.3, -0.01, 0.0, 0.07, 1.0, 5.5, 19.5]);
        close(&vals(&decode(&encode(&x, &b), &b)), &vals(&x), 1e-5);
    }

    #[test]
    fn uniform_probabilities_decode_to_exactly_zero() {
        let b = bins(255, -20.0, 20.0, Device::Cpu);
        let p = Tensor::full([3, 255], 1.0 / 255.0, (Kind::Float, Device::Cpu));
        assert_eq!(vals(&decode(&p, &b)), vec![0.0, 0.0, 0.0]);
    }
}
