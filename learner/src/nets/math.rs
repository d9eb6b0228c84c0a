//! Elementwise squashing and categorical-distribution helpers shared by the world model and
//! the actor-critic (DreamerV3, Hafner et al. 2023, sections 2 and 3).
//!
//! - `symlog(x) = sign(x) · ln(1 + |x|)`, `symexp(x) = sign(x) · (exp(|x|) − 1)`; inverses.
//! - unimix: `p = (1 − α) · softmax(l) + α / K` over the last axis of `l [.., K]`, α = 0.01.
//! - `KL(p ‖ q) = Σ_k p_k (ln p_k − ln q_k)` over the last axis, both after unimix.
//! - straight-through one-hot sample: `onehot(k ~ p) + p − sg(p)`, shape `[.., K]`.
use tch::{Device, Kind, Tensor};

/// `sign(x) · ln(1 + |x|)`, elementwise.
pub fn symlog(x: &Tensor) -> Tensor {
    x.sign() * x.abs().log1p()
}

/// `sign(x) · (exp(|x|) − 1)`, elementwise; the inverse of [`symlog`].
pub fn symexp(x: &Tensor) -> Tensor {
    x.sign() * x.abs().expm1()
}

/// Below this many classes a CPU softmax runs across rows ([`softmax_last`]).
const SHORT_CLASS_AXIS: i64 = 8;

/// `f(rows, axis)` over the last axis of `x [.., K]`: on the CPU with `K` below
/// [`SHORT_CLASS_AXIS`], on the rows transposed to `[K, rows]` along axis 0, else on `x` along
/// axis −1. ATen's last-axis softmax kernels work one row at a time, vectorised along the row,
/// which a row of 4 classes leaves mostly idle; along the first axis of `[K, rows]` they are
/// vectorised across rows. Same values within rounding (a few 1e-8), and the result is a
/// strided view of the `[K, rows]` one.
fn over_classes(x: &Tensor, f: impl Fn(&Tensor, i64) -> Tensor) -> Tensor {
    let size = x.size();
    let classes = *size.last().expect("a categorical needs a class axis");
    if classes >= SHORT_CLASS_AXIS || x.device() != Device::Cpu {
        return f(x, -1);
    }
    f(&x.reshape([-1, classes]).tr(), 0).tr().reshape(size.as_slice())
}

/// `softmax(x)` over the last axis, in f32 ([`over_classes`]).
pub fn softmax_last(x: &Tensor) -> Tensor {
    over_classes(x, |x, axis| x.softmax(axis, Kind::Float))
}

/// `log_softmax(x)` over the last axis, in f32 ([`over_classes`]).
pub fn log_softmax_last(x: &Tensor) -> Tensor {
    over_classes(x, |x, axis| x.log_softmax(axis, Kind::Float))
}

/// Probabilities `(1 − mix) · softmax(logits) + mix / K` over the last axis `[.., K]`.
pub fn unimix_probs(logits: &Tensor, mix: f64) -> Tensor {
    let probs = softmax_last(&logits.to_kind(Kind::Float));
    if mix == 0.0 {
        return probs;
    }
    let classes = *logits.size().last().expect("unimix needs at least one axis") as f64;
    probs * (1.0 - mix) + mix / classes
}

/// Log-probabilities `ln((1 − mix) · softmax(logits) + mix / K)` over the last axis `[.., K]`.
pub fn unimix_logprobs(logits: &Tensor, mix: f64) -> Tensor {
    if mix == 0.0 {
        return log_softmax_last(&logits.to_kind(Kind::Float));
    }
    unimix_probs(logits, mix).log()
}

/// `KL(p ‖ q)` per categorical over the last axis, where `p` and `q` are the unimix
/// distributions of `lhs` and `rhs` logits `[.., K]`; returns `[..]`.
pub fn categorical_kl(lhs: &Tensor, rhs: &Tensor, mix: f64) -> Tensor {
    let logp = unimix_logprobs(lhs, mix);
    let logq = unimix_logprobs(rhs, mix);
    (logp.exp() * (logp - logq)).sum_dim_intlist(-1, false, Kind::Float)
}

/// Entropy `−Σ p ln p` per categorical over the last axis of unimix logits `[.., K]`; `[..]`.
pub fn categorical_entropy(logits: &Tensor, mix: f64) -> Tensor {
    let logp = unimix_logprobs(logits, mix);
    -(logp.exp() * logp).sum_dim_intlist(-1, false, Kind::Float)
}

/// Draws one class per categorical from `probs [.., K]` (rows summing to one) with tch's RNG:
/// one-hot `[.., K]`, no gradient. The class is where the row's CDF first passes a uniform
/// draw `u ∈ [0, 1)`: class `k` has `P(cdf_{k−1} ≤ u < cdf_k) = p_k`, so a class of
/// probability 0 is never drawn. One uniform per row and a handful of whole-tensor operations
/// (`multinomial` draws an exponential per class and checks its input with three host syncs).
pub fn sample_onehot(probs: &Tensor) -> Tensor {
    tch::no_grad(|| {
        let probs = probs.to_kind(Kind::Float);
        let mut rows = probs.size();
        let classes = *rows.last().expect("a categorical needs a class axis");
        *rows.last_mut().expect("a class axis") = 1;
        let u = Tensor::rand(rows.as_slice(), (Kind::Float, probs.device()));
        let cdf = probs.cumsum(-1, Kind::Float);
        // Rounding can leave the last CDF value a hair under one: a draw above it is the last class.
        let index = cdf.le_tensor(&u).sum_dim_intlist(-1, true, Kind::Int64).clamp_max(classes - 1);
        probs.zeros_like().scatter_value(-1, &index, 1.0)
    })
}

/// Draws one class per categorical from `probs [.., K]` ([`sample_onehot`]) and returns the
/// one-hot sample with straight-through gradients `onehot + probs − sg(probs)`, `[.., K]`; where
/// `probs` carries no gradient (imagination, acting) the plain one-hot.
pub fn onehot_straight_through(probs: &Tensor) -> Tensor {
    let onehot = sample_onehot(probs);
    if probs.requires_grad() {
        onehot + probs - probs.detach()
    } else {
        onehot
    }
}

/// Mode (argmax) of `probs [.., K]` as a one-hot tensor with straight-through gradients.
pub fn onehot_mode(probs: &Tensor) -> Tensor {
    let index = probs.detach().argmax(-1, true);
    let onehot = probs.detach().zeros_like().scatter_value(-1, &index, 1.0);
    onehot + probs - probs.detach()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{close, vals};

    #[test]
    fn symlog_and_symexp_match_hand_values_and_invert_each_other() {
        // symlog(e − 1) = ln(e) = 1; symlog(−(e² − 1)) = −2; symlog(0) = 0; symlog(9) = ln 10.
        let e = std::f64::consts::E;
        let x = Tensor::from_slice(&[e - 1.0, -(e * e - 1.0), 0.0, 9.0]);
        close(&vals(&symlog(&x)), &[1.0, -2.0, 0.0, 10f64.ln()], 1e-12);
        // symexp(1) = e − 1, symexp(−2) = −(e² − 1).
        close(&vals(&symexp(&Tensor::from_slice(&[1.0, -2.0]))), &[e - 1.0, -(e * e - 1.0)], 1e-12);
        let y = Tensor::from_slice(&[-1000.0f64, -3.5, -1e-3, 0.0, 0.25, 7.0, 1e4]);
        close(&vals(&symexp(&symlog(&y))), &vals(&y), 1e-9);
    }

    #[test]
    fn unimix_puts_one_percent_uniform_mass_on_the_softmax() {
        // logits [0, ln 3] → softmax [1/4, 3/4]; 0.99·[0.25, 0.75] + 0.01/2 = [0.2525, 0.7475].
        let l = Tensor::from_slice(&[0.0f32, 3f32.ln()]);
        close(&vals(&unimix_probs(&l, 0.01)), &[0.2525, 0.7475], 1e-6);
        close(&vals(&unimix_logprobs(&l, 0.01)), &[0.2525f64.ln(), 0.7475f64.ln()], 1e-6);
    }

    #[test]
    fn the_softmax_across_rows_equals_the_last_axis_kernel_within_rounding_values_and_gradients() {
        // Short class axes (across rows) and long ones (the last-axis kernel itself), 2-D to 4-D.
        tch::manual_seed(21);
        let opts = (Kind::Float, tch::Device::Cpu);
        for shape in [vec![128, 8, 4], vec![4, 5, 32, 4], vec![33, 3], vec![7, 1], vec![64, 16], vec![9, 255]] {
            let x = (Tensor::randn(shape.as_slice(), opts) * 4.0).set_requires_grad(true);
            let w = Tensor::randn(shape.as_slice(), opts);
            let pairs = [(softmax_last(&x), x.softmax(-1, Kind::Float)), (log_softmax_last(&x), x.log_softmax(-1, Kind::Float))];
            for (i, (ours, eager)) in pairs.iter().enumerate() {
                assert_eq!(ours.size(), shape);
                let gap = (ours - eager).abs().max().double_value(&[]);
                assert!(gap <= 1e-6, "{shape:?} form {i}: values differ by {gap}");
                let g1 = Tensor::run_backward(&[(ours * &w).sum(Kind::Float)], &[&x], true, false);
                let g2 = Tensor::run_backward(&[(eager * &w).sum(Kind::Float)], &[&x], true, false);
                let gap = (&g1[0] - &g2[0]).abs().max().double_value(&[]);
                assert!(gap <= 1e-5, "{shape:?} form {i}: gradients differ by {gap}");
            }
        }
    }

    #[test]
    fn categorical_kl_matches_hand_value() {
        // Without unimix: p = [1/4, 3/4], q = [1/2, 1/2]:
        // KL = 0.25·ln(0.5) + 0.75·ln(1.5) = 0.130812035...
        let p = Tensor::from_slice(&[0.0f32, 3f32.ln()]);
        let q = Tensor::from_slice(&[0.0f32, 0.0]);
        let want = 0.25 * 0.5f64.ln() + 0.75 * 1.5f64.ln();
        close(&vals(&categorical_kl(&p, &q, 0.0)), &[want], 1e-6);
        // Entropy of [1/4, 3/4] = −(0.25 ln 0.25 + 0.75 ln 0.75) = 0.562335...
        let h = -(0.25 * 0.25f64.ln() + 0.75 * 0.75f64.ln());
        close(&vals(&categorical_entropy(&p, 0.0)), &[h], 1e-6);
    }

    #[test]
    fn samples_follow_the_probabilities_and_never_draw_a_class_of_probability_zero() {
        // 200 000 draws of [0.1, 0.2, 0.3, 0.4]: each frequency within 0.005 (the standard error
        // is at most 0.0011); [0.5, 0, 0.5]: the middle class never comes up. Rows of a [.., K]
        // tensor are drawn apart: shape kept, one 1 per row.
        tch::manual_seed(3);
        let n = 200_000;
        let probs = Tensor::from_slice(&[0.1f32, 0.2, 0.3, 0.4]).view([1, 4]).expand([n, 4], false).contiguous();
        let freq = vals(&(sample_onehot(&probs).sum_dim_intlist(0, false, Kind::Float) / n as f64));
        for (f, p) in freq.iter().zip([0.1, 0.2, 0.3, 0.4]) {
            assert!((f - p).abs() < 0.005, "{freq:?}");
        }
        let gap = Tensor::from_slice(&[0.5f32, 0.0, 0.5]).view([1, 1, 3]).expand([100, 50, 3], false).contiguous();
        let s = sample_onehot(&gap);
        assert_eq!(s.size(), vec![100, 50, 3]);
        assert_eq!(vals(&s.sum_dim_intlist(-1, false, Kind::Float)), vec![1.0; 5000]);
        assert_eq!(vals(&s.select(-1, 1).sum(Kind::Float)), vec![0.0]);
        let halves = vals(&s.select(-1, 0).sum(Kind::Float))[0] / 5000.0;
        assert!((halves - 0.5).abs() < 0.03, "{halves}");
    }

    #[test]
    fn straight_through_samples_are_one_hot_with_the_probabilities_gradient() {
        tch::manual_seed(0);
        let logits = Tensor::from_slice(&[0.5f32, -1.0, 2.0, 0.0, 0.0, 0.0]).view([2, 3]).set_requires_grad(true);
        let probs = unimix_probs(&logits, 0.01);
        let s = onehot_straight_through(&probs);
        // Each row sums to one and takes only the values 0 and 1 (up to rounding).
        close(&vals(&s.sum_dim_intlist(-1, false, Kind::Float)), &[1.0, 1.0], 1e-6);
        assert!(vals(&s).iter().all(|v| v.abs() < 1e-6 || (v - 1.0).abs() < 1e-6));
        // d(Σ w·s)/d logits equals d(Σ w·probs)/d logits, the straight-through estimator.
        let w = Tensor::from_slice(&[1.0f32, 2.0, 3.0, -1.0, 0.5, 4.0]).view([2, 3]);
        let g1 = Tensor::run_backward(&[(&s * &w).sum(Kind::Float)], &[&logits], true, false);
        let g2 = Tensor::run_backward(&[(&probs * &w).sum(Kind::Float)], &[&logits], false, false);
        close(&vals(&g1[0]), &vals(&g2[0]), 1e-6);
    }
}
