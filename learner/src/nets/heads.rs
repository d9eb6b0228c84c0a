//! Prediction heads on the model state `feat [.., F]` (reward, continue; reused by the critic).
//!
//! - `TwoHotHead`: MLP → Linear (zero-initialised, outscale 0) → logits `[.., n]` over bins
//!   `b = symexp(linspace(−20, 20, n))`, dense near zero and reaching ±(e²⁰ − 1) (the 2024
//!   reference's `symexp_twohot`). Mean `Σ_k softmax(l)_k b_k` (summed symmetrically); loss
//!   `−Σ_k twohot(y)_k · log_softmax(l)_k` with `y` placed between its two neighbouring bins in
//!   raw space, per element `[..]`.
//! - `BinaryHead`: MLP → Linear → one logit `[..]`; Bernoulli `p = σ(l)`, loss
//!   `−(t ln σ(l) + (1 − t) ln σ(−l))` per element `[..]`, soft targets `t ∈ [0, 1]` allowed.
use super::linear::Linear;
use super::math::symexp;
use super::mlp::Mlp;
use super::twohot;
use tch::{nn, Kind, Tensor};

/// Lower end of the two-hot grid, in symlog space (the bins are its symexp).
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
    /// Bin centres `[n]`, raw values (a constant, not a variable).
    pub bins: Tensor,
}

impl TwoHotHead {
    /// A head `in → layers × units → 255 bins` with a zero output layer.
    pub fn new(path: nn::Path, input: i64, units: i64, layers: usize) -> TwoHotHead {
        let bins = symexp(&twohot::bins(TWOHOT_BINS, TWOHOT_LO, TWOHOT_HI, path.device()));
        let mlp = Mlp::new(&path / "mlp", input, units, layers);
        let out = Linear::new(&path / "out", mlp.output(), TWOHOT_BINS, 0.0, true);
        TwoHotHead { mlp, out, bins }
    }

    /// Logits `[.., n]` of `feat [.., in]`.
    pub fn logits(&self, feat: &Tensor) -> Tensor {
        self.out.forward(&self.mlp.forward(feat))
    }

    /// The prediction `Σ_k p_k b_k` `[..]`.
    pub fn mean(&self, feat: &Tensor) -> Tensor {
        self.mean_of_logits(&self.logits(feat))
    }

    /// The prediction from already computed logits `[.., n]`.
    pub fn mean_of_logits(&self, logits: &Tensor) -> Tensor {
        twohot::decode(&logits.softmax(-1, Kind::Float), &self.bins)
    }

    /// Negative log-likelihood of the two-hot encoded `target` `[..]`, per element.
    pub fn loss(&self, feat: &Tensor, target: &Tensor) -> Tensor {
        self.loss_of_logits(&self.logits(feat), target)
    }

    /// As [`TwoHotHead::loss`], from logits `[.., n]`.
    pub fn loss_of_logits(&self, logits: &Tensor, target: &Tensor) -> Tensor {
        self.loss_of_logprobs(&logits.log_softmax(-1, Kind::Float), target)
    }

    /// [`TwoHotHead::loss_of_logits`] from the log-probabilities `log_softmax(logits)`, so that
    /// two targets of the same logits (the critic's return and slow-critic regularisers) share
    /// one log-softmax. `−(w_below · logp[below] + w_above · logp[above])`: the cross-entropy
    /// against the two-hot encoding, whose other entries are zero.
    pub fn loss_of_logprobs(&self, logp: &Tensor, target: &Tensor) -> Tensor {
        let lsize = logp.size();
        assert_eq!(&lsize[..lsize.len() - 1], target.size().as_slice(), "TwoHotHead::loss: logits {lsize:?} vs target");
        -twohot::Neighbours::of(target, &self.bins).dot(logp)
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

    /// Golden numbers of the 2024 reference's `symexp_twohot` head (danijar/dreamerv3,
    /// `embodied/jax/heads.py::Head.symexp_twohot` and `outs.py::TwoHot.pred`/`loss`), restated
    /// with numpy in float32: bins `symexp(linspace(-20, 0, 128))` mirrored, logits
    /// `l_k = 3 sin(0.37 k) − 0.2 |k − 127|`, plus 6 at k = 140; `pred` the symmetric weighted
    /// sum, `loss(y)` the cross-entropy of y's two-hot in raw space (`learner/reference/twohot_golden.py`
    /// prints them).
    #[test]
    fn two_hot_bins_prediction_and_loss_match_the_reference() {
        let vs = nn::VarStore::new(Device::Cpu);
        let head = TwoHotHead::new(vs.root() / "value", 2, 4, 1);
        let bins = Vec::<f32>::try_from(&head.bins).unwrap();
        assert_eq!(bins.len(), 255);
        assert_eq!(bins[127], 0.0);
        for (k, want) in [(126, -0.170_557_71), (128, 0.170_557_71), (129, 0.370_205_37), (140, 6.746_523), (0, -4.851_652e8)] {
            assert!((bins[k] - want).abs() <= 1e-6 * want.abs().max(1.0), "bin {k}: {} vs {want}", bins[k]);
        }
        let k = Tensor::arange(255, (Kind::Float, Device::Cpu));
        let logits = (&k * 0.37).sin() * 3.0 - (&k - 127.0).abs() * 0.2;
        let _ = logits.get(140).g_add_scalar_(6.0);
        let pred = head.mean_of_logits(&logits).double_value(&[]);
        assert!((pred - 6.230_161_190_032_959).abs() < 1e-5, "pred {pred}");
        for (y, want) in [(0.0, 6.072_402), (0.5, 9.123_928), (-3.2, 9.345_478), (1234.5, 13.225_569), (1e9, 32.666_63)] {
            let loss = head.loss_of_logits(&logits, &Tensor::from(y as f32)).double_value(&[]);
            assert!((loss - want).abs() < 1e-4, "loss({y}) = {loss}, reference {want}");
        }
    }

    #[test]
    fn the_two_hot_loss_and_its_gradient_equal_the_dense_cross_entropy_and_a_shared_log_softmax_stays_within_rounding() {
        // Targets inside the bins, on a bin, and beyond both ends, against the cross-entropy with
        // the dense encoding: the same loss and logit gradient, bit for bit.
        let vs = nn::VarStore::new(Device::Cpu);
        let head = TwoHotHead::new(vs.root() / "value", 2, 4, 1);
        tch::manual_seed(5);
        let logits = (Tensor::randn([6, 255], (Kind::Float, Device::Cpu)) * 3.0).set_requires_grad(true);
        let bin = Vec::<f32>::try_from(&head.bins).unwrap()[140];
        let target = Tensor::from_slice(&[0.0f32, 0.3, -7.5, bin, 1e10, -1e10]);
        let grad_of = |loss: Tensor| {
            let g = Tensor::run_backward(&[loss.sum(Kind::Float)], &[&logits], false, false);
            Vec::<f32>::try_from(g[0].reshape([-1])).unwrap()
        };
        let ours = head.loss_of_logits(&logits, &target);
        let dense = -(twohot::encode(&target, &head.bins) * logits.log_softmax(-1, Kind::Float)).sum_dim_intlist(-1, false, Kind::Float);
        assert_eq!(Vec::<f32>::try_from(&ours).unwrap(), Vec::<f32>::try_from(&dense).unwrap());
        assert_eq!(grad_of(ours), grad_of(dense));
        // Two targets on one log-softmax (the critic's loss plus its slow regulariser): the
        // gradient sums before the log-softmax's backward, so it may differ in the last bits.
        let slow = Tensor::from_slice(&[0.1f32, 0.2, -7.0, 3.0, 5.0, -5.0]);
        let logp = logits.log_softmax(-1, Kind::Float);
        let shared = grad_of(head.loss_of_logprobs(&logp, &target) + head.loss_of_logprobs(&logp, &slow));
        let apart = grad_of(head.loss_of_logits(&logits, &target) + head.loss_of_logits(&logits, &slow));
        for (a, b) in shared.iter().zip(&apart) {
            assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "{a} vs {b}");
        }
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
