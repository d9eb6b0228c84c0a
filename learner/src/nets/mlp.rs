//! Multi-layer perceptron as the reference's `MLP`: `layers` × (Linear → RMSNorm → SiLU).
//!
//! `x [.., in] → [.., units]`; layer `i` lives under `path / "linear{i}"` and `path / "norm{i}"`.
//! With `layers = 0` it is the identity.
use super::linear::Linear;
use super::norm::RmsNorm;
use tch::{nn, Tensor};

/// `layers` blocks of Linear → RMSNorm → SiLU, all `units` wide.
#[derive(Debug)]
pub struct Mlp {
    /// The dense layer and its norm, in order.
    pub layers: Vec<(Linear, RmsNorm)>,
    /// Input width.
    pub input: i64,
}

impl Mlp {
    /// An MLP `in → units` with `layers` hidden layers (each with bias).
    pub fn new(path: nn::Path, input: i64, units: i64, layers: usize) -> Mlp {
        let mut width = input;
        let layers = (0..layers)
            .map(|i| {
                let linear = Linear::new(&path / format!("linear{i}"), width, units, 1.0, true);
                let norm = RmsNorm::new(&path / format!("norm{i}"), units);
                width = units;
                (linear, norm)
            })
            .collect();
        Mlp { layers, input }
    }

    /// Output width (`units`, or `in` when there are no layers).
    pub fn output(&self) -> i64 {
        self.layers.last().map_or(self.input, |(l, _)| l.output())
    }

    /// Maps `x [.., in]` to `[.., units]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let size = x.size();
        assert_eq!(size.last().copied(), Some(self.input), "Mlp: expected [.., {}], got {size:?}", self.input);
        let mut x = x.shallow_clone();
        for (linear, norm) in &self.layers {
            x = norm.forward_silu(&linear.forward(&x));
        }
        x
    }
}
