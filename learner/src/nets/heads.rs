//! Prediction heads on the model state `feat [.., F]` (reward, continue; reused by the critic).
//!
//! - `TwoHotHead`: MLP → Linear (zero-initialised, outscale 0) → logits `[.., n]` over bins
//!   `b = linspace(−20, 20, n)` in symlog space. Mean `symexp(Σ_k softmax(l)_k b_k)`; loss
//!   `−Σ_k twohot(symlog(y))_k · log_softmax(l)_k`, per element `[..]`.
//! - `BinaryHead`: MLP → Linear → one logit `[..]`; Bernoulli `p = σ(l)`, loss
//!   `−(t ln σ(l) + (1 − t) ln σ(−l))` per element `[..]`, soft targets `t ∈ [0, 1]` allowed.
use super::linear::Linear;
use super::math::{symexp, symlog};
use super::mlp::Mlp;
use super::twohot;
use tch::{nn, Kind, Tensor};

/// Lower end of the two-hot grid, in symlog space.
pub const TWOHOT_LO: f64 = -20.0;
/// Upper end of the two-hot grid, in symlog space.
pub const TWOHOT_HI: f64 = 20.0;
/// Number of two-hot bins of the reward and value heads.
pub const TWOHOT_BINS: i64 = 255;

/// A scalar regression head with a symexp two-hot output (reward, critic).
#[derive(Debug)]
pub struct TwoHotHead {
    /// Hidden layers.
    pub mlp: Mlp,
    /// Logits over the bins; zero at init, so the first predictions are exactly 0.
    pub out: Linear,
    /// Bin centres `[n]` in symlog space (a constant, not a variable).
    pub bins: Tensor,
}

impl TwoHotHead {
    /// A head `in → layers × units → 255 bins` with a zero output layer.
    pub fn new(path: nn::Path, input: i64, units: i64, layers: usize) -> TwoHotHead {
        let bins = twohot::bins(TWOHOT_BINS, TWOHOT_LO, TWOHOT_HI, path.device());
        let mlp = Mlp::new(&path / "mlp", input, units, layers);
        let out = Linear::new(&path / "out", mlp.output(), TWOHOT_BINS, 0.0, true);
        TwoHotHead { mlp, out, bins }
    }

    /// Logits `[.., n]` of `feat [.., in]`.
    pub fn logits(&self, feat: &Tensor) -> Tensor {
        self.out.forward(&self.mlp.forward(feat))
    }

    /// The prediction `symexp(Σ_k p_k b_k)` `[..]`.
    pub fn mean(&self, feat: &Tensor) -> Tensor {
        self.mean_of_logits(&self.logits(feat))
    }

    /// The prediction from already computed logits `[.., n]`.
    pub fn mean_of_logits(&self, logits: &Tensor) -> Tensor {
        symexp(&twohot::decode(&logits.softmax(-1, Kind::Float), &self.bins))
    }

    /// Negative log-likelihood of the two-hot encoded `symlog(target)` `[..]`, per element.
    pub fn loss(&self, feat: &Tensor, target: &Tensor) -> Tensor {
        self.loss_of_logits(&self.logits(feat), target)
    }

    /// As [`TwoHotHead::loss`], from logits `[.., n]`.
    pub fn loss_of_logits(&self, logits: &Tensor, target: &Tensor) -> Tensor {
        let lsize = logits.size();
        assert_eq!(&lsize[..lsize.len() - 1], target.size().as_slice(), "TwoHotHead::loss: logits {lsize:?} vs target");
        let enc = twohot::encode(&symlog(&target.to_kind(Kind::Float)), &self.bins);
        -(enc * logits.log_softmax(-1, Kind::Float)).sum_dim_intlist(-1, false, Kind::Float)
    }
}

/// A Bernoulli head (continuation flag).
#[derive(Debug)]
pub struct BinaryHead {
    /// Hidden layers.
    pub mlp: Mlp,
    /// The single logit.
    pub out: Linear,
}

impl BinaryHead {
    /// A head `in → layers × units → 1 logit`.
    pub fn new(path: nn::Path, input: i64, units: i64, layers: usize) -> BinaryHead {
        let mlp = Mlp::new(&path / "mlp", input, units, layers);
        let out = Linear::new(&path / "out", mlp.output(), 1, 1.0, true);
        BinaryHead { mlp, out }
    }

    /// The logit `[..]` of `feat [.., in]`.
    pub fn logits(&self, feat: &Tensor) -> Tensor {
        self.out.forward(&self.mlp.forward(feat)).squeeze_dim(-1)
    }

    /// `σ(logit)` `[..]`, the probability of the flag being 1.
    pub fn prob(&self, feat: &Tensor) -> Tensor {
        self.logits(feat).sigmoid()
    }

    /// `−(t ln σ(l) + (1 − t) ln σ(−l))` `[..]` for targets `t [..]` in `[0, 1]`.
    pub fn loss(&self, feat: &Tensor, target: &Tensor) -> Tensor {
        let l = self.logits(feat);
        assert_eq!(l.size(), target.size(), "BinaryHead::loss: logits vs target shape");
        let t = target.to_kind(Kind::Float);
        let not_t: Tensor = 1.0 - &t;
        -(&t * l.log_sigmoid() + not_t * (-&l).log_sigmoid())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn a_fresh_two_hot_head_predicts_zero_and_its_loss_is_log_n() {
        // Zero output layer → uniform probabilities → mean exactly 0 (symmetric bins), and the
        // NLL of any two-hot target is −Σ w_k ln(1/255) = ln 255 = 5.541264.
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let head = TwoHotHead::new(vs.root() / "rew", 6, 8, 1);
        let feat = Tensor::randn([4, 3, 6], (Kind::Float, Device::Cpu));
        let mean = head.mean(&feat);
        assert_eq!(mean.size(), vec![4, 3]);
        assert_eq!(mean.abs().max().double_value(&[]), 0.0);
        let loss = head.loss(&feat, &Tensor::full([4, 3], 2.5, (Kind::Float, Device::Cpu)));
        assert_eq!(loss.size(), vec![4, 3]);
        assert!((loss.mean(Kind::Float).double_value(&[]) - 255f64.ln()).abs() < 1e-5);
    }

    #[test]
    fn binary_head_loss_is_the_bernoulli_negative_log_likelihood() {
        // Force logit 0 by zeroing the output layer: loss = −ln σ(0) = ln 2 for t ∈ {0, 1}.
        let vs = nn::VarStore::new(Device::Cpu);
        let mut head = BinaryHead::new(vs.root() / "con", 3, 4, 1);
        tch::no_grad(|| {
            let _ = head.out.weight.zero_();
        });
        let feat = Tensor::ones([2, 3], (Kind::Float, Device::Cpu));
        let loss = head.loss(&feat, &Tensor::from_slice(&[0.0f32, 1.0]));
        let v = Vec::<f64>::try_from(loss.to_kind(Kind::Double)).unwrap();
        assert!(v.iter().all(|x| (x - 2f64.ln()).abs() < 1e-6), "{v:?}");
        assert!((head.prob(&feat).double_value(&[0]) - 0.5).abs() < 1e-6);
    }
}
