//! The policy-input autoencoder (paper App. A.8): an OOD detector for what the actor sees.
//!
//! The actor's input is the model state `x = [h, z]` (`[.., F]`, `F = D + S·K`: the RSSM's
//! deterministic state and its flattened stochastic state). The autoencoder squeezes it through a
//! bottleneck and back,
//!
//! `x̂ = dec(enc(x))`, `enc: Mlp(F → units) → Linear(units → bottleneck)`,
//! `dec: Mlp(bottleneck → units) → Linear(units → F)`,
//!
//! and is trained on `sg(x)` of the training batches' posterior states (the starts of the actor's
//! imagination) to minimise `ℓ = mean_F (x̂ − x)²` — the negative log-likelihood of a unit-variance
//! Gaussian up to a constant. A high `ℓ` on a state means the actor's input is unlike those it was
//! trained on. Its gradient reaches only its own weights.
use tch::{nn, Kind, Tensor};

use super::linear::Linear;
use super::mlp::Mlp;

/// Width of the bottleneck (the paper does not give one; small against `F`, as a detector needs).
pub const BOTTLENECK: i64 = 32;

/// The autoencoder `x ↦ x̂` of the actor's inputs (module header).
#[derive(Debug)]
pub struct PolicyInputAutoencoder {
    enc: Mlp,
    code: Linear,
    dec: Mlp,
    out: Linear,
    feat: i64,
}

impl PolicyInputAutoencoder {
    /// An autoencoder of `feat`-wide inputs with `layers` hidden layers of `units` on each side,
    /// under `path / {enc, code, dec, out}`.
    pub fn new(path: nn::Path, feat: i64, units: i64, layers: usize) -> Self {
        let enc = Mlp::new(&path / "enc", feat, units, layers);
        let code = Linear::new(&path / "code", enc.output(), BOTTLENECK, 1.0, true);
        let dec = Mlp::new(&path / "dec", BOTTLENECK, units, layers);
        let out = Linear::new(&path / "out", dec.output(), feat, 1.0, true);
        Self { enc, code, dec, out, feat }
    }

    /// The reconstruction `x̂ [.., F]` of `x [.., F]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.out.forward(&self.dec.forward(&self.code.forward(&self.enc.forward(x))))
    }

    /// `ℓ [..]`: the mean squared reconstruction error of each state `x [.., F]` (detached first).
    pub fn loss(&self, x: &Tensor) -> Tensor {
        let size = x.size();
        assert_eq!(size.last().copied(), Some(self.feat), "PolicyInputAutoencoder: expected [.., {}], got {size:?}", self.feat);
        let x = x.detach();
        (self.forward(&x) - &x).square().mean_dim(-1, false, Kind::Float)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::OptimizerConfig;
    use tch::Device;

    /// States on a 2-dim plane inside a 40-dim space are learned; states off it are not.
    #[test]
    fn the_reconstruction_loss_is_low_on_trained_inputs_and_high_on_novel_ones() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let ae = PolicyInputAutoencoder::new(vs.root(), 40, 64, 1);
        let basis = Tensor::randn([2, 40], (Kind::Float, Device::Cpu));
        let sample = |n: i64| Tensor::randn([n, 2], (Kind::Float, Device::Cpu)).matmul(&basis);
        let mut opt = nn::Adam::default().build(&vs, 1e-2).unwrap();
        for _ in 0..400 {
            opt.backward_step(&ae.loss(&sample(128)).mean(Kind::Float));
        }
        let seen = ae.loss(&sample(256)).mean(Kind::Float).double_value(&[]);
        let novel = ae.loss(&(Tensor::randn([256, 40], (Kind::Float, Device::Cpu)) * 1.4)).mean(Kind::Float).double_value(&[]);
        assert!(novel > 5.0 * seen, "reconstruction loss {seen} on the trained plane, {novel} off it");
    }
}
