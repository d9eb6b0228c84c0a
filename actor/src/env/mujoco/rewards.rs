//! dm_control's soft indicator `rewards.tolerance` (dm_control/utils/rewards.py), ported exactly;
//! Metaworld's `reward_utils.tolerance` is a copy of it.
//!
//! tolerance(x; [lo, hi], margin, sigmoid, v) = 1 inside the bounds; outside, with d the distance
//! to the nearer bound in units of `margin`, it is sigmoid(d) where sigmoid(0) = 1 and
//! sigmoid(1) = v (`value_at_margin`). With margin 0 it is the plain indicator of [lo, hi].
//!
//! The sigmoids (s is the scale that puts sigmoid(1) at v):
//! - gaussian:   exp(-½ (d·s)²),            s = √(−2 ln v)
//! - hyperbolic: 1 / cosh(d·s),             s = arcosh(1/v)
//! - long_tail:  1 / ((d·s)² + 1),          s = √(1/v − 1)
//! - reciprocal: 1 / (|d|·s + 1),           s = 1/v − 1
//! - cosine:     (1 + cos(π d s)) / 2 for |d s| < 1, else 0,   s = arccos(2v − 1) / π
//! - linear:     1 − d s for |d s| < 1, else 0,                s = 1 − v
//! - quadratic:  1 − (d s)² for |d s| < 1, else 0,             s = √(1 − v)
//! - tanh_squared: 1 − tanh(d s)²,          s = artanh(√(1 − v))

/// The shape of the fall-off outside the bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sigmoid {
    Gaussian,
    Hyperbolic,
    LongTail,
    Reciprocal,
    Cosine,
    Linear,
    Quadratic,
    TanhSquared,
}

/// dm_control's default `value_at_margin`.
pub(crate) const DEFAULT_VALUE_AT_MARGIN: f64 = 0.1;

fn sigmoid(d: f64, value_at_1: f64, kind: Sigmoid) -> f64 {
    match kind {
        Sigmoid::Gaussian => {
            let scale = (-2.0 * value_at_1.ln()).sqrt();
            (-0.5 * (d * scale) * (d * scale)).exp()
        }
        Sigmoid::Hyperbolic => {
            let scale = (1.0 / value_at_1).acosh();
            1.0 / (d * scale).cosh()
        }
        Sigmoid::LongTail => {
            let scale = (1.0 / value_at_1 - 1.0).sqrt();
            1.0 / ((d * scale) * (d * scale) + 1.0)
        }
        Sigmoid::Reciprocal => {
            let scale = 1.0 / value_at_1 - 1.0;
            1.0 / (d.abs() * scale + 1.0)
        }
        Sigmoid::Cosine => {
            let scaled = d * ((2.0 * value_at_1 - 1.0).acos() / std::f64::consts::PI);
            if scaled.abs() < 1.0 {
                (1.0 + (std::f64::consts::PI * scaled).cos()) / 2.0
            } else {
                0.0
            }
        }
        Sigmoid::Linear => {
            let scaled = d * (1.0 - value_at_1);
            if scaled.abs() < 1.0 {
                1.0 - scaled
            } else {
                0.0
            }
        }
        Sigmoid::Quadratic => {
            let scaled = d * (1.0 - value_at_1).sqrt();
            if scaled.abs() < 1.0 {
                1.0 - scaled * scaled
            } else {
                0.0
            }
        }
        Sigmoid::TanhSquared => {
            let scale = (1.0 - value_at_1).sqrt().atanh();
            1.0 - (d * scale).tanh().powi(2)
        }
    }
}

/// `rewards.tolerance(x, bounds=(lower, upper), margin, sigmoid, value_at_margin)`: 1 inside
/// `[lower, upper]`, outside falling off as `kind` (the module's formulas).
///
/// By hand, with bounds [0, 1]: inside, 1; one margin out (x = 1.5, margin 0.5) the gaussian is
/// exp(−½ s²) with s² = −2 ln 0.1, i.e. 0.1; with margin 0, outside is 0; half a margin out
/// (d = ½) the linear one with v = ½ is 1 − d (1 − v) = 0.75.
///
/// ```
/// use actor::env::mujoco::rewards::{tolerance, Sigmoid};
///
/// assert_eq!(tolerance(0.5, 0.0, 1.0, 0.5, Sigmoid::Gaussian, 0.1), 1.0);
/// assert!((tolerance(1.5, 0.0, 1.0, 0.5, Sigmoid::Gaussian, 0.1) - 0.1).abs() < 1e-12);
/// assert_eq!(tolerance(1.5, 0.0, 1.0, 0.0, Sigmoid::Gaussian, 0.1), 0.0);
/// assert_eq!(tolerance(1.25, 0.0, 1.0, 0.5, Sigmoid::Linear, 0.5), 0.75);
/// ```
pub fn tolerance(x: f64, lower: f64, upper: f64, margin: f64, kind: Sigmoid, value_at_margin: f64) -> f64 {
    debug_assert!(lower <= upper && margin >= 0.0);
    let in_bounds = lower <= x && x <= upper;
    if in_bounds {
        1.0
    } else if margin == 0.0 {
        0.0
    } else {
        let d = if x < lower { lower - x } else { x - upper } / margin;
        sigmoid(d, value_at_margin, kind)
    }
}

/// The mean over a vector of `tolerance` with bounds (0, 0), as dm_control's small-control terms
/// compute it: `tolerance(control, margin=1, value_at_margin=0, sigmoid='quadratic').mean()`.
pub(crate) fn small_control(ctrl: &[f64]) -> f64 {
    let sum: f64 = ctrl.iter().map(|&u| tolerance(u, 0.0, 0.0, 1.0, Sigmoid::Quadratic, 0.0)).sum();
    sum / ctrl.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_sigmoid_is_one_at_the_bound_and_value_at_margin_one_margin_away() {
        use Sigmoid::*;
        for kind in [Gaussian, Hyperbolic, LongTail, Reciprocal, Cosine, Linear, Quadratic, TanhSquared] {
            assert_eq!(tolerance(2.0, 0.0, 2.0, 0.5, kind, 0.3), 1.0, "{kind:?}");
            let at_margin = tolerance(2.5, 0.0, 2.0, 0.5, kind, 0.3);
            assert!((at_margin - 0.3).abs() < 1e-12, "{kind:?}: {at_margin}");
            let below = tolerance(-0.5, 0.0, 2.0, 0.5, kind, 0.3);
            assert!((below - 0.3).abs() < 1e-12, "{kind:?}: {below}");
        }
    }

    #[test]
    fn linear_and_quadratic_reach_zero_where_dm_control_cuts_them_off() {
        // value_at_margin 0: the scaled distance reaches 1 exactly at the margin.
        assert_eq!(tolerance(20.0, 10.0, f64::INFINITY, 10.0, Sigmoid::Linear, 0.0), 1.0);
        assert_eq!(tolerance(0.0, 10.0, f64::INFINITY, 10.0, Sigmoid::Linear, 0.0), 0.0);
        assert!((tolerance(5.0, 10.0, f64::INFINITY, 10.0, Sigmoid::Linear, 0.0) - 0.5).abs() < 1e-15);
        assert_eq!(small_control(&[1.0, -1.0]), 0.0);
        assert!((small_control(&[0.5, 0.0]) - (0.75 + 1.0) / 2.0).abs() < 1e-15);
    }

    #[test]
    fn a_zero_margin_is_the_indicator_of_the_bounds() {
        assert_eq!(tolerance(0.1, 0.0, 0.2, 0.0, Sigmoid::Gaussian, 0.1), 1.0);
        assert_eq!(tolerance(0.3, 0.0, 0.2, 0.0, Sigmoid::Gaussian, 0.1), 0.0);
    }
}
