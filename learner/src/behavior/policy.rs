//! The actor: the policy network and its action distributions (the **Policy** paragraph of the
//! `behavior` module header).
use tch::{nn, Kind, Tensor};

use super::config::BehaviorConfig;
use crate::nets::{math::sample_onehot, unimix_logprobs, ActSpace, Linear, Mlp};

/// An action distribution over a batch `[..]` of states.
#[derive(Debug)]
pub enum Dist {
    /// Categorical with unimix; `logp [.., n]` are the mixed log-probabilities.
    Categorical { logp: Tensor },
    /// Independent normals per dimension, `mean, std [.., n]`.
    Normal { mean: Tensor, std: Tensor },
}

impl Dist {
    /// A sample without gradient: one-hot `[.., n]` (discrete) or `[.., n]` values.
    pub fn sample(&self) -> Tensor {
        tch::no_grad(|| match self {
            Dist::Categorical { logp } => sample_onehot(&logp.exp()),
            Dist::Normal { mean, std } => mean + std * mean.randn_like(),
        })
    }

    /// The most likely action, shaped as [`Dist::sample`]'s.
    pub fn mode(&self) -> Tensor {
        tch::no_grad(|| match self {
            Dist::Categorical { logp } => {
                let n = *logp.size().last().expect("a class axis");
                logp.argmax(-1, false).one_hot(n).to_kind(Kind::Float)
            }
            Dist::Normal { mean, .. } => mean.copy(),
        })
    }

    /// `log π(a)` `[..]` for `a [.., n]` (one-hot for a categorical; integer indices `[..]` also
    /// accepted); gradients reach the distribution's parameters, not `a`.
    pub fn log_prob(&self, action: &Tensor) -> Tensor {
        let action = action.detach();
        match self {
            Dist::Categorical { logp } => {
                let n = *logp.size().last().expect("a class axis");
                let onehot = match action.kind() {
                    Kind::Int64 | Kind::Int | Kind::Int16 | Kind::Int8 | Kind::Uint8 => action.to_kind(Kind::Int64).one_hot(n),
                    _ => action,
                };
                (logp * onehot.to_kind(Kind::Float)).sum_dim_intlist(-1, false, Kind::Float)
            }
            Dist::Normal { mean, std } => {
                let z = (action.to_kind(Kind::Float) - mean) / std;
                let per_dim = z.square() * -0.5 - std.log() - 0.5 * (2.0 * std::f64::consts::PI).ln();
                per_dim.sum_dim_intlist(-1, false, Kind::Float)
            }
        }
    }

    /// Entropy `[..]` (summed over dimensions for the normal).
    pub fn entropy(&self) -> Tensor {
        match self {
            Dist::Categorical { logp } => -(logp.exp() * logp).sum_dim_intlist(-1, false, Kind::Float),
            Dist::Normal { std, .. } => {
                let per_dim = (std.square() * (2.0 * std::f64::consts::PI)).log() * 0.5 + 0.5;
                per_dim.sum_dim_intlist(-1, false, Kind::Float)
            }
        }
    }
}

/// The policy network: MLP on the model state, then a categorical or bounded-normal head.
#[derive(Debug)]
pub struct Policy {
    /// Hidden layers `F → units`.
    pub mlp: Mlp,
    /// Logits (discrete) or mean (continuous), outscale 0.01.
    pub out: Linear,
    /// Pre-activation of σ (continuous only), outscale 0.01.
    pub std: Option<Linear>,
    /// Categorical unimix.
    pub unimix: f64,
    /// σ bounds (continuous).
    pub minstd: f64,
    /// σ bounds (continuous).
    pub maxstd: f64,
}

impl Policy {
    /// A policy for `act` on features of width `feat` under `path / {mlp, out, std}`.
    pub fn new(path: nn::Path, feat: i64, act: ActSpace, units: i64, layers: usize, cfg: &BehaviorConfig) -> Policy {
        let mlp = Mlp::new(&path / "mlp", feat, units, layers);
        let out = Linear::new(&path / "out", mlp.output(), act.dim(), cfg.outscale, true);
        let std = match act {
            ActSpace::Discrete(_) => None,
            ActSpace::Continuous(n) => Some(Linear::new(&path / "std", mlp.output(), n, cfg.outscale, true)),
        };
        Policy { mlp, out, std, unimix: cfg.unimix, minstd: cfg.minstd, maxstd: cfg.maxstd }
    }

    /// The action distribution at features `feat [.., F]`.
    pub fn dist(&self, feat: &Tensor) -> Dist {
        let x = self.mlp.forward(feat);
        let out = self.out.forward(&x);
        match &self.std {
            None => Dist::Categorical { logp: unimix_logprobs(&out, self.unimix) },
            Some(std) => {
                let std = (std.forward(&x) + 2.0).sigmoid() * (self.maxstd - self.minstd) + self.minstd;
                Dist::Normal { mean: out.tanh(), std }
            }
        }
    }

    /// The entropy range `(min, max)` per state, for the `rand` metric.
    pub(super) fn entropy_range(&self) -> (f64, f64) {
        let n = self.out.output() as f64;
        match self.std {
            None => (0.0, n.ln()),
            Some(_) => {
                let h = |s: f64| n * (0.5 * (2.0 * std::f64::consts::PI * s * s).ln() + 0.5);
                (h(self.minstd), h(self.maxstd))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{close, vals};
    use tch::Device;

    #[test]
    fn categorical_policy_with_unimix_has_the_hand_computed_log_prob_and_entropy() {
        // logits [0, ln 3] → softmax [1/4, 3/4] → unimix 0.99·p + 0.005 = [0.2525, 0.7475].
        // log π(a = 1) = ln 0.7475 = −0.291016; H = −(0.2525 ln 0.2525 + 0.7475 ln 0.7475)
        // = 0.347587 + 0.217535 = 0.565122.
        let logits = Tensor::from_slice(&[0.0f32, 3f32.ln()]).view([1, 2]);
        let d = Dist::Categorical { logp: unimix_logprobs(&logits, 0.01) };
        close(&vals(&d.log_prob(&Tensor::from_slice(&[0.0f32, 1.0]).view([1, 2]))), &[0.7475f64.ln()], 1e-6);
        close(&vals(&d.log_prob(&Tensor::from_slice(&[1i64]))), &[0.7475f64.ln()], 1e-6);
        let h = -(0.2525 * 0.2525f64.ln() + 0.7475 * 0.7475f64.ln());
        close(&vals(&d.entropy()), &[h], 1e-6);
        assert_eq!(vals(&d.mode()), vec![0.0, 1.0]);
        let s = d.sample();
        assert_eq!(s.size(), vec![1, 2]);
        assert_eq!(vals(&s.sum(Kind::Float)), vec![1.0]);
    }

    #[test]
    fn bounded_normal_std_stays_within_its_bounds_and_starts_near_the_top() {
        // σ = 0.9·sigmoid(ρ + 2) + 0.1: ρ → −∞ gives 0.1, ρ → +∞ gives 1; a fresh policy has
        // ρ ≈ 0 (outscale 0.01), so σ ≈ 0.9·sigmoid(2) + 0.1 = 0.9·0.880797 + 0.1 = 0.892717.
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = BehaviorConfig::default();
        let pol = Policy::new(vs.root() / "pol", 6, ActSpace::Continuous(2), 16, 2, &cfg);
        let feat = Tensor::randn([64, 6], (Kind::Float, Device::Cpu));
        let Dist::Normal { mean, std } = pol.dist(&feat) else { panic!("continuous policy") };
        assert!(vals(&std).iter().all(|s| (s - 0.892717).abs() < 0.01), "{:?}", vals(&std));
        assert!(vals(&mean).iter().all(|m| m.abs() < 0.1));
        // Push ρ to ±100 through the bias: σ hits the bounds and no further.
        let std_layer = pol.std.as_ref().unwrap();
        for (bias, want) in [(-100.0, 0.1), (100.0, 1.0)] {
            tch::no_grad(|| {
                let _ = std_layer.bias.as_ref().unwrap().shallow_clone().fill_(bias);
            });
            let Dist::Normal { std, .. } = pol.dist(&feat) else { unreachable!() };
            assert!(vals(&std).iter().all(|s| (s - want).abs() < 1e-5 && *s >= 0.1 - 1e-7 && *s <= 1.0 + 1e-7));
        }
        // Normal log-density at the mean with σ = 1: −½ ln 2π per dim, two dims: −1.837877.
        let d = Dist::Normal { mean: Tensor::zeros([1, 2], (Kind::Float, Device::Cpu)), std: Tensor::ones([1, 2], (Kind::Float, Device::Cpu)) };
        close(&vals(&d.log_prob(&Tensor::zeros([1, 2], (Kind::Float, Device::Cpu)))), &[-(2.0 * std::f64::consts::PI).ln()], 1e-6);
        // Entropy 2·(½ ln 2π + ½) = 2.837877.
        close(&vals(&d.entropy()), &[(2.0 * std::f64::consts::PI).ln() + 1.0], 1e-6);
    }
}
