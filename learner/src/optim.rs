//! LaProp with adaptive gradient clipping: the one optimiser DreamerV3 (2024) runs over all of
//! its modules (world model, policy, value) after summing their scaled losses.
//!
//! Per parameter tensor `p` with gradient `g` (any shape; `‖·‖` is the L2 norm over all its
//! elements), at update `t = 1, 2, …` with `k = t − 1` earlier updates:
//!
//! ```text
//! g  ← g · 1 / max(1, ‖g‖ / (agc · max(pmin, ‖p‖)))          adaptive gradient clipping
//! ν  ← β₂ ν + (1 − β₂) g²          u = g / (√(ν / (1 − β₂ᵗ)) + ε)   RMS scaling, debiased
//! μ  ← β₁ μ + (1 − β₁) u           m = μ / (1 − β₁ᵗ)                momentum on the scaled step
//! m  ← m + wd · p                  (only matrices and larger, the reference's `/kernel$`)
//! p  ← p − η(k) · m                η(k) = lr · min(k, warmup) / warmup
//! ```
//!
//! The order is the reference's optax chain (`clip_by_agc`, `scale_by_rms`,
//! `scale_by_momentum`, decayed weights, `scale_by_learning_rate`): momentum is taken of the
//! already RMS-normalised step, which makes this LaProp rather than Adam. The learning-rate
//! schedule counts updates from zero, so the very first update has `η = 0` during warm-up.
use std::collections::BTreeMap;

use tch::{Kind, Tensor};

/// LaProp hyperparameters; `Default` is the DreamerV3 (2024) `opt` config.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LaPropConfig {
    /// Peak learning rate η.
    pub lr: f64,
    /// Adaptive clipping ratio: ‖g‖ is kept below `agc · max(pmin, ‖p‖)`; 0 turns it off.
    pub agc: f64,
    /// Floor on ‖p‖ in the clipping bound, so zero-initialised tensors can still move.
    pub pmin: f64,
    /// Added to the RMS denominator.
    pub eps: f64,
    /// Momentum decay β₁.
    pub beta1: f64,
    /// Second-moment decay β₂.
    pub beta2: f64,
    /// Updates over which η ramps linearly from 0 to `lr`; 0 means no warm-up.
    pub warmup: i64,
    /// Decoupled weight decay on tensors of rank ≥ 2.
    pub wd: f64,
}

impl Default for LaPropConfig {
    fn default() -> Self {
        Self { lr: 4e-5, agc: 0.3, pmin: 1e-3, eps: 1e-20, beta1: 0.9, beta2: 0.999, warmup: 1000, wd: 0.0 }
    }
}

impl LaPropConfig {
    /// The learning rate of the update that follows `count` earlier updates.
    pub fn lr_at(&self, count: i64) -> f64 {
        if self.warmup > 0 {
            self.lr * (count.clamp(0, self.warmup) as f64 / self.warmup as f64)
        } else {
            self.lr
        }
    }
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct OptStats {
    /// Global L2 norm of the raw gradients, before clipping.
    pub grad_norm: f64,
    /// Global L2 norm of the change applied to the parameters, `η · m`.
    pub update_norm: f64,
    /// The learning rate η this update used.
    pub lr: f64,
    /// Updates done, this one included.
    pub step: i64,
}

impl OptStats {
    /// The stats as metrics under `prefix` (`opt/grad_norm`, …).
    pub fn metrics(&self, prefix: &str) -> BTreeMap<String, f64> {
        BTreeMap::from([
            (format!("{prefix}/grad_norm"), self.grad_norm),
            (format!("{prefix}/update_norm"), self.update_norm),
            (format!("{prefix}/lr"), self.lr),
            (format!("{prefix}/updates"), self.step as f64),
        ])
    }
}

/// Why an optimiser state could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum OptimError {
    #[error("optimiser state lacks {0:?}; was it saved by a LaProp over the same parameters?")]
    Missing(String),
    #[error("optimiser state {name:?} has shape {actual:?}, the parameter has {expected:?}; the model was built with other sizes")]
    Shape { name: String, expected: Vec<i64>, actual: Vec<i64> },
    #[error("optimiser state holds {actual} parameter slots, this optimiser has {expected}")]
    Count { expected: usize, actual: usize },
    #[error("libtorch failed: {0}")]
    Torch(#[from] tch::TchError),
}

/// LaProp + AGC over a fixed list of parameter tensors (see the module header).
///
/// The parameters, their gradients and both moments live in four flat buffers, one element
/// per parameter element in the order of `params`: each parameter (and, after the first update,
/// its gradient) is made a view of its range, so the update is a handful of whole-buffer
/// operations, not two dozen per tensor. Only the two norms of the clipping are taken per
/// tensor, as before, so the numbers are those of the per-tensor form.
#[derive(Debug)]
pub struct LaProp {
    cfg: LaPropConfig,
    /// The parameters, updated in place; their order names the state slots.
    params: Vec<Tensor>,
    /// Every parameter's elements, in order; `params[i]` is a view of its range.
    flat: Tensor,
    /// The gradients, laid out as `flat`; each parameter's gradient becomes a view of its range
    /// at the first update that finds it.
    grad: Tensor,
    /// Second moments ν, laid out as `flat`.
    nu: Tensor,
    /// Momenta μ, laid out as `flat`.
    mu: Tensor,
    /// `(start, numel)` of each parameter's range.
    ranges: Vec<(i64, i64)>,
    /// The element counts as a tensor, to spread one value per parameter over its range.
    counts: Tensor,
    /// 1 on the elements of tensors of rank ≥ 2 (the decayed ones), else 0; only with `wd ≠ 0`.
    decayed: Option<Tensor>,
    /// Updates done so far (t of the last update).
    step: i64,
}

impl LaProp {
    /// An optimiser over `params` (e.g. `VarStore::trainable_variables()`, whose order is the
    /// creation order and so the same for every run of the same model). The parameters move
    /// into the optimiser's flat buffer (their values, names and gradients stay theirs); they
    /// must share one kind and device.
    pub fn new(params: Vec<Tensor>, cfg: LaPropConfig) -> Self {
        let (kind, device) = params.first().map_or((Kind::Float, tch::Device::Cpu), |p| (p.kind(), p.device()));
        for p in &params {
            assert!(p.kind() == kind && p.device() == device, "LaProp: parameters of {kind:?} on {device:?} and of {:?} on {:?}", p.kind(), p.device());
        }
        let mut ranges = Vec::with_capacity(params.len());
        let mut total = 0;
        for p in &params {
            ranges.push((total, p.numel() as i64));
            total += p.numel() as i64;
        }
        let work = if kind == Kind::Double { Kind::Double } else { Kind::Float };
        let (flat, grad, nu, mu, counts, decayed) = tch::no_grad(|| {
            let flat = if params.is_empty() {
                Tensor::zeros([0], (kind, device))
            } else {
                Tensor::cat(&params.iter().map(|p| p.detach().reshape([-1])).collect::<Vec<_>>(), 0)
            };
            let zeros = || Tensor::zeros([total], (work, device));
            let counts = Tensor::from_slice(&ranges.iter().map(|r| r.1).collect::<Vec<i64>>()).to_device(device);
            let decayed = (cfg.wd != 0.0).then(|| {
                let rank2 = Tensor::from_slice(&params.iter().map(|p| f64::from(u8::from(p.dim() >= 2))).collect::<Vec<f64>>());
                rank2.to_kind(work).to_device(device).repeat_interleave_self_tensor(&counts, 0, Some(total))
            });
            (flat, Tensor::zeros([total], (kind, device)), zeros(), zeros(), counts, decayed)
        });
        let mut params = params;
        for (p, &(start, n)) in params.iter_mut().zip(&ranges) {
            let view = flat.narrow(0, start, n).view(p.size().as_slice());
            p.set_data(&view);
        }
        Self { cfg, params, flat, grad, nu, mu, ranges, counts, decayed, step: 0 }
    }

    /// The configuration.
    pub fn config(&self) -> &LaPropConfig {
        &self.cfg
    }

    /// Updates done so far.
    pub fn step_count(&self) -> i64 {
        self.step
    }

    /// Zeroes the gradients, back-propagates `loss` (a scalar) and applies one update.
    pub fn step(&mut self, loss: &Tensor) -> OptStats {
        self.backward(loss);
        self.apply()
    }

    /// The first half of [`LaProp::step`]: zeroes the gradients and back-propagates `loss`.
    pub fn backward(&self, loss: &Tensor) {
        tch::no_grad(|| {
            let _ = self.grad.shallow_clone().zero_();
        });
        for (i, p) in self.params.iter().enumerate() {
            if !self.owns_grad(i) {
                p.shallow_clone().zero_grad();
            }
        }
        loss.backward();
    }

    /// Whether parameter `i`'s gradient is already its range of the flat gradient (autograd
    /// then accumulates straight into it).
    fn owns_grad(&self, i: usize) -> bool {
        let g = self.params[i].grad();
        g.defined() && g.numel() as i64 == self.ranges[i].1 && g.data_ptr() == self.slot(&self.grad, i).data_ptr()
    }

    /// Brings every gradient into the flat buffer: one autograd made on its own is copied in
    /// and from then on is a view of its range; a missing one counts as zero.
    fn gather_grads(&self) {
        for (i, p) in self.params.iter().enumerate() {
            if self.owns_grad(i) {
                continue;
            }
            let mut g = p.grad();
            let mut view = self.slot(&self.grad, i);
            if g.defined() {
                view.copy_(&g);
                g.set_data(&view);
            } else {
                let _ = view.zero_();
            }
        }
    }

    /// Applies one update from the gradients already accumulated on the parameters (those
    /// without a gradient count as zero, as in the reference, so their momentum still decays).
    pub fn apply(&mut self) -> OptStats {
        let cfg = self.cfg;
        let lr = cfg.lr_at(self.step);
        let t = (self.step + 1) as f64;
        let corr2 = 1.0 - cfg.beta2.powf(t);
        let corr1 = 1.0 - cfg.beta1.powf(t);
        let norms = tch::no_grad(|| {
            self.gather_grads();
            let work = self.nu.kind();
            let g = self.grad.to_kind(work);
            let pf = self.flat.to_kind(work);
            let grad_sq = g.square().sum(Kind::Double);
            let g = if cfg.agc > 0.0 && !self.params.is_empty() {
                // Per tensor, as in the reference: ‖g‖ and ‖p‖ of each parameter's range.
                let norms = |t: &Tensor| Tensor::stack(&self.ranges.iter().map(|&(s, n)| t.narrow(0, s, n).norm()).collect::<Vec<_>>(), 0);
                let upper = norms(&pf).clamp_min(cfg.pmin) * cfg.agc;
                let factor = (norms(&g) / upper).clamp_min(1.0).reciprocal();
                g * factor.repeat_interleave_self_tensor(&self.counts, 0, Some(self.flat.numel() as i64))
            } else {
                g
            };
            let (mut nu, mut mu) = (self.nu.shallow_clone(), self.mu.shallow_clone());
            nu.copy_(&(&nu * cfg.beta2 + g.square() * (1.0 - cfg.beta2)));
            let u = &g / ((&nu / corr2).sqrt() + cfg.eps);
            mu.copy_(&(&mu * cfg.beta1 + u * (1.0 - cfg.beta1)));
            let mut m = &mu / corr1;
            if let Some(decayed) = &self.decayed {
                m += &pf * decayed * cfg.wd;
            }
            let delta = m * lr;
            let upd_sq = delta.square().sum(Kind::Double);
            let _ = self.flat.shallow_clone().g_sub_(&delta.to_kind(self.flat.kind()));
            Tensor::stack(&[grad_sq, upd_sq], 0).sqrt()
        });
        self.step += 1;
        let norms = Vec::<f64>::try_from(norms.to_device(tch::Device::Cpu)).unwrap_or(vec![f64::NAN; 2]);
        OptStats { grad_norm: norms[0], update_norm: norms[1], lr, step: self.step }
    }

    /// The range of `buffer` that belongs to parameter `i`, shaped like it.
    fn slot(&self, buffer: &Tensor, i: usize) -> Tensor {
        let (start, n) = self.ranges[i];
        buffer.narrow(0, start, n).view(self.params[i].size().as_slice())
    }

    /// The optimiser's state for a checkpoint: `laprop/step` and `laprop/{nu,mu}/<index>`, one
    /// tensor of the parameter's shape per slot.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![("laprop/step".to_owned(), Tensor::from_slice(&[self.step]))];
        for i in 0..self.params.len() {
            out.push((format!("laprop/nu/{i}"), self.slot(&self.nu, i).detach().copy()));
            out.push((format!("laprop/mu/{i}"), self.slot(&self.mu, i).detach().copy()));
        }
        out
    }

    /// Restores what [`LaProp::state`] saved, for an optimiser over the same parameters.
    pub fn load_state(&mut self, state: &[(String, Tensor)]) -> Result<(), OptimError> {
        let map: BTreeMap<&str, &Tensor> = state.iter().map(|(k, v)| (k.as_str(), v)).collect();
        let slots = map.keys().filter(|k| k.starts_with("laprop/nu/")).count();
        if slots != self.params.len() {
            return Err(OptimError::Count { expected: self.params.len(), actual: slots });
        }
        let get = |name: String, like: &Tensor| -> Result<Tensor, OptimError> {
            let t = map.get(name.as_str()).ok_or_else(|| OptimError::Missing(name.clone()))?;
            if t.size() != like.size() {
                return Err(OptimError::Shape { name, expected: like.size(), actual: t.size() });
            }
            Ok(t.to_device(like.device()).to_kind(like.kind()))
        };
        let mut loaded = Vec::with_capacity(self.params.len());
        for i in 0..self.params.len() {
            let (nu, mu) = (self.slot(&self.nu, i), self.slot(&self.mu, i));
            loaded.push((get(format!("laprop/nu/{i}"), &nu)?, nu, get(format!("laprop/mu/{i}"), &mu)?, mu));
        }
        let step = map.get("laprop/step").ok_or_else(|| OptimError::Missing("laprop/step".into()))?;
        let step = step.f_int64_value(&[0])?;
        tch::no_grad(|| {
            for (nu_new, mut nu, mu_new, mut mu) in loaded {
                nu.copy_(&nu_new);
                mu.copy_(&mu_new);
            }
        });
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(t: &Tensor) -> Vec<f64> {
        Vec::<f64>::try_from(t.to_kind(Kind::Double).reshape([-1])).unwrap()
    }

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol * (1.0 + y.abs()))
    }

    /// `loss = Σ w ⊙ p`, whose gradient is `w`.
    fn linear_loss(p: &Tensor, w: &[f64]) -> Tensor {
        (p * Tensor::from_slice(w)).sum(Kind::Double)
    }

    /// The update as it was written per tensor before the flat buffers (the oracle of the test
    /// below): `(params, nu, mu)` move by one step of LaProp + AGC from their own gradients.
    fn per_tensor_step(cfg: &LaPropConfig, step: i64, params: &[Tensor], nu: &[Tensor], mu: &[Tensor]) {
        let lr = cfg.lr_at(step);
        let t = (step + 1) as f64;
        let (corr2, corr1) = (1.0 - cfg.beta2.powf(t), 1.0 - cfg.beta1.powf(t));
        tch::no_grad(|| {
            for ((p, nu), mu) in params.iter().zip(nu).zip(mu) {
                let g = p.grad();
                let upper = p.norm().clamp_min(cfg.pmin) * cfg.agc;
                let g = &g * (g.norm() / upper).clamp_min(1.0).reciprocal();
                let (mut nu, mut mu) = (nu.shallow_clone(), mu.shallow_clone());
                nu.copy_(&(&nu * cfg.beta2 + g.square() * (1.0 - cfg.beta2)));
                let u = &g / ((&nu / corr2).sqrt() + cfg.eps);
                mu.copy_(&(&mu * cfg.beta1 + u * (1.0 - cfg.beta1)));
                let mut m = &mu / corr1;
                if cfg.wd != 0.0 && p.dim() >= 2 {
                    m += p * cfg.wd;
                }
                let _ = p.shallow_clone().g_sub_(&(m * lr));
            }
        });
    }

    #[test]
    fn the_flat_update_is_bit_for_bit_the_per_tensor_one_and_gradients_become_views_of_its_buffer() {
        // Four f32 tensors of several ranks, one of them clipped hard (a weight of 50 on its
        // loss), with and without weight decay: five updates each way, compared exactly.
        for wd in [0.0, 0.1] {
            let cfg = LaPropConfig { lr: 0.01, warmup: 2, wd, ..LaPropConfig::default() };
            tch::manual_seed(7);
            let shapes: [&[i64]; 4] = [&[3, 4], &[5], &[2, 3, 2], &[1]];
            let ours: Vec<Tensor> = shapes.iter().map(|s| Tensor::randn(*s, (Kind::Float, tch::Device::Cpu)).set_requires_grad(true)).collect();
            let theirs: Vec<Tensor> = ours.iter().map(|p| p.detach().copy().set_requires_grad(true)).collect();
            let loss = |ps: &[Tensor], k: i64| {
                ps.iter().enumerate().map(|(i, p)| (p.square() * (if i == 0 { 50.0 } else { 1.0 + k as f64 })).sum(Kind::Float)).sum::<Tensor>()
            };
            let mut opt = LaProp::new(ours.iter().map(|p| p.shallow_clone()).collect(), cfg);
            let nu: Vec<Tensor> = theirs.iter().map(|p| p.detach().zeros_like()).collect();
            let mu: Vec<Tensor> = theirs.iter().map(|p| p.detach().zeros_like()).collect();
            for k in 0..5 {
                opt.step(&loss(&ours, k));
                for p in &theirs {
                    p.shallow_clone().zero_grad();
                }
                loss(&theirs, k).backward();
                per_tensor_step(&cfg, k, &theirs, &nu, &mu);
                for (a, b) in ours.iter().zip(&theirs) {
                    assert_eq!(Vec::<f32>::try_from(a.reshape([-1])).unwrap(), Vec::<f32>::try_from(b.reshape([-1])).unwrap(), "wd {wd}, update {k}");
                }
            }
            for (i, (nu_b, mu_b)) in nu.iter().zip(&mu).enumerate() {
                let state = opt.state();
                let get = |name: String| state.iter().find(|(k, _)| *k == name).unwrap().1.shallow_clone();
                assert!(get(format!("laprop/nu/{i}")).equal(nu_b) && get(format!("laprop/mu/{i}")).equal(mu_b));
            }
            for i in 0..ours.len() {
                assert!(opt.owns_grad(i), "parameter {i}'s gradient is a view of the flat buffer");
            }
        }
    }

    #[test]
    fn warm_up_ramps_the_learning_rate_linearly_from_zero_over_1000_updates() {
        // η(k) = 4e-5 · min(k, 1000) / 1000: 0, 4e-8, 2e-5, then 4e-5 for good.
        let cfg = LaPropConfig::default();
        assert_eq!(cfg.lr_at(0), 0.0);
        assert!((cfg.lr_at(1) - 4e-8).abs() < 1e-20);
        assert!((cfg.lr_at(500) - 2e-5).abs() < 1e-18);
        assert_eq!(cfg.lr_at(1000), 4e-5);
        assert_eq!(cfg.lr_at(50_000), 4e-5);
        assert_eq!(LaPropConfig { warmup: 0, ..cfg }.lr_at(0), 4e-5);
    }

    #[test]
    fn the_first_warm_up_update_moves_nothing_and_the_second_moves_by_lr_per_element() {
        // p = [3, 4], constant gradient g = [0.3, 0.4] (‖g‖ = 0.5 < 0.3·5, no clipping).
        // t=1: ν = 0.001 g², ν̂ = g², u = g/|g| = [1, 1]; μ = 0.1 u, m = u; η(0) = 0 → p unchanged.
        // t=2: ν = 0.001999 g², ν̂ = g², u = [1, 1]; μ = 0.19, m = 0.19/0.19 = 1; η(1) = 4e-8
        //      → p = [3 − 4e-8, 4 − 4e-8].
        let p = Tensor::from_slice(&[3.0f64, 4.0]).set_requires_grad(true);
        let mut opt = LaProp::new(vec![p.shallow_clone()], LaPropConfig::default());
        let s1 = opt.step(&linear_loss(&p, &[0.3, 0.4]));
        assert_eq!((s1.lr, s1.step, s1.update_norm), (0.0, 1, 0.0));
        assert!((s1.grad_norm - 0.5).abs() < 1e-12);
        assert_eq!(values(&p), vec![3.0, 4.0]);
        let s2 = opt.step(&linear_loss(&p, &[0.3, 0.4]));
        assert_eq!(s2.step, 2);
        assert!((s2.lr - 4e-8).abs() < 1e-20);
        assert!(close(&values(&p), &[3.0 - 4e-8, 4.0 - 4e-8], 1e-12), "{:?}", values(&p));
        assert!((s2.update_norm - 4e-8 * 2f64.sqrt()).abs() < 1e-18);
    }

    #[test]
    fn two_updates_with_clipping_match_the_hand_computation() {
        // lr 0.1, no warm-up, p0 = [3, 4].
        // t=1: g = [0.6, 0.8] (‖g‖ = 1 < 0.3·5 = 1.5, kept). ν = [0.00036, 0.00064], ν̂ = g²,
        //      u = [1, 1], μ = [0.1, 0.1], m = [1, 1] → p1 = [2.9, 3.9].
        // t=2: raw g = [30, 0], ‖g‖ = 30; ‖p1‖ = √23.62 = 4.860041, bound 1.458012 → clipped
        //      g = [1.458012, 0]. ν = 0.999·[0.00036, 0.00064] + 0.001·[2.125800, 0]
        //      = [0.002485440, 0.00063936]; ν̂ = ν / 0.001999 = [1.243342, 0.319840];
        //      u = [1.458012/√1.243342, 0] = [1.307573, 0]; μ = 0.9·0.1 + 0.1·u = [0.220757, 0.09];
        //      m = μ / 0.19 = [1.161880, 0.473684] → p2 = p1 − 0.1 m = [2.783812, 3.852632].
        let cfg = LaPropConfig { lr: 0.1, warmup: 0, ..LaPropConfig::default() };
        let p = Tensor::from_slice(&[3.0f64, 4.0]).set_requires_grad(true);
        let mut opt = LaProp::new(vec![p.shallow_clone()], cfg);
        opt.step(&linear_loss(&p, &[0.6, 0.8]));
        assert!(close(&values(&p), &[2.9, 3.9], 1e-12), "{:?}", values(&p));
        let s = opt.step(&linear_loss(&p, &[30.0, 0.0]));
        assert!((s.grad_norm - 30.0).abs() < 1e-9, "the reported norm is the raw one");
        assert!(close(&values(&p), &[2.783812, 3.852632], 2e-6), "{:?}", values(&p));
    }

    #[test]
    fn a_zero_tensor_is_clipped_against_pmin() {
        // p = [0, 0]: bound 0.3 · max(1e-3, 0) = 3e-4, so g = [3, 4] shrinks to [1.8e-4, 2.4e-4];
        // the first RMS-scaled step is still sign(g) = [1, 1], so p = −0.1 · [1, 1]. What the
        // clipping changes is ν: ν = 0.001 · [3.24e-8, 5.76e-8].
        let cfg = LaPropConfig { lr: 0.1, warmup: 0, ..LaPropConfig::default() };
        let p = Tensor::from_slice(&[0.0f64, 0.0]).set_requires_grad(true);
        let mut opt = LaProp::new(vec![p.shallow_clone()], cfg);
        opt.step(&linear_loss(&p, &[3.0, 4.0]));
        assert!(close(&values(&p), &[-0.1, -0.1], 1e-12));
        let nu = opt.state().into_iter().find(|(k, _)| k == "laprop/nu/0").unwrap().1;
        assert!(close(&values(&nu), &[3.24e-11, 5.76e-11], 1e-9), "{:?}", values(&nu));
    }

    #[test]
    fn a_restored_optimiser_continues_exactly_like_the_original() {
        let cfg = LaPropConfig { lr: 0.1, warmup: 3, ..LaPropConfig::default() };
        let a = Tensor::from_slice(&[1.0f64, -2.0, 0.5]).set_requires_grad(true);
        let b = a.detach().copy().set_requires_grad(true);
        let mut opt_a = LaProp::new(vec![a.shallow_clone()], cfg);
        for w in [[0.1, 0.2, -0.3], [1.0, -1.0, 2.0]] {
            opt_a.step(&linear_loss(&a, &w));
        }
        tch::no_grad(|| b.shallow_clone().copy_(&a));
        let mut opt_b = LaProp::new(vec![b.shallow_clone()], cfg);
        opt_b.load_state(&opt_a.state()).unwrap();
        assert_eq!(opt_b.step_count(), 2);
        let w = [0.5, 0.5, -4.0];
        let (sa, sb) = (opt_a.step(&linear_loss(&a, &w)), opt_b.step(&linear_loss(&b, &w)));
        assert_eq!(sa, sb);
        assert_eq!(values(&a), values(&b));
        let mut wrong = LaProp::new(vec![Tensor::zeros([2], (Kind::Double, tch::Device::Cpu))], cfg);
        assert!(matches!(wrong.load_state(&opt_a.state()), Err(OptimError::Shape { .. })));
    }
}
