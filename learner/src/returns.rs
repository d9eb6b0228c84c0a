//! Return estimates and the running statistics around them (DreamerV3, section 3 "Critic
//! learning" and "Actor learning"; the 2024 reference's `lambda_return`, `Normalize`,
//! `SlowModel`).
//!
//! **λ-return.** All inputs `[B, T]` over the same time steps, output `[B, T−1]`:
//!
//! ```text
//! live_t = disc · (1 − term_t)        cont_t = λ · (1 − last_t)          (t = 1 … T−1)
//! R_{T−1} = boot_{T−1}
//! R_t     = rew_{t+1} + live_{t+1} · ((1 − cont_{t+1}) · boot_{t+1} + cont_{t+1} · R_{t+1})
//! ```
//!
//! so `rew_t` is the reward of arriving in step `t`, `term_t` says step `t` is terminal (nothing
//! after it counts) and `last_t` that the sequence is cut after `t` (the return bootstraps
//! there instead of continuing). In imagination `last = 0`, `term = 1 − ĉ` with ĉ the predicted
//! continue probability, and `disc = 1`: with `contdisc` the continue head is trained on
//! `γ · (1 − terminal)`, `γ = 1 − 1/333`, so `live = ĉ ≈ γ·cont` carries the discount. On
//! replayed data `disc = γ` and `term`, `last` are the stored flags.
//!
//! **Normalisers.** `perc`: `lo ← (1−r)·lo + r·P₅(x)`, `hi ← (1−r)·hi + r·P₉₅(x)` from `lo = hi
//! = 0`; offset `lo`, scale `max(limit, hi − lo)`. `meanstd`: EMAs of `E[x]` and `E[x²]`, scale
//! `max(limit, std)`. `none`: offset 0, scale 1. With `debias` both EMAs are divided by
//! `max(r, c)` where `c ← (1−r)·c + r` counts the updates. The reference keeps three: `retnorm`
//! (perc, r = 0.01, limit 1, no debias), `valnorm` and `advnorm` (none).
//!
//! **Slow critic.** A frozen copy θ' of the critic's parameters θ, moved after every update as
//! `θ' ← (1 − τ)·θ' + τ·θ`, τ = 0.02; the critic is regularised toward its predictions.
use std::collections::BTreeMap;

use tch::{nn, Device, Kind, Tensor};

/// The λ-return of the module header: `last, term, rew, boot [B, T]` → `[B, T−1]`.
///
/// `disc` is the per-step discount and `lam` the λ of TD(λ); `last` and `term` are 0/1 (or
/// probabilities) in any float or bool kind.
///
/// Three steps, rewards 0, 1, 2, the value 10 after the last: with λ = 1 and no discount the
/// returns are the rewards ahead plus the bootstrap (1 + 2 + 10, 2 + 10); with λ = 0 each is one
/// reward plus the next value (1 + 0, 2 + 10); γ = 0.5 halves each step ahead (1 + 0.5·(2 + 0.5·10)).
///
/// ```
/// use learner::returns::lambda_return;
/// use tch::Tensor;
///
/// let zeros = Tensor::zeros([1, 3], (tch::Kind::Float, tch::Device::Cpu));
/// let (rew, boot) = (Tensor::from_slice(&[0f32, 1., 2.]).view([1, 3]), Tensor::from_slice(&[0f32, 0., 10.]).view([1, 3]));
/// let returns = |disc, lam| Vec::<f32>::try_from(lambda_return(&zeros, &zeros, &rew, &boot, disc, lam).view([-1])).unwrap();
/// assert_eq!(returns(1.0, 1.0), [13.0, 12.0]);
/// assert_eq!(returns(1.0, 0.0), [1.0, 12.0]);
/// assert_eq!(returns(0.5, 1.0), [4.5, 7.0]);
/// ```
pub fn lambda_return(last: &Tensor, term: &Tensor, rew: &Tensor, boot: &Tensor, disc: f64, lam: f64) -> Tensor {
    let shape = rew.size();
    for (name, t) in [("last", last), ("term", term), ("boot", boot)] {
        assert_eq!(t.size(), shape, "lambda_return: {name} has shape {:?}, rew has {shape:?}", t.size());
    }
    assert!(shape.len() == 2 && shape[1] >= 2, "lambda_return: expected [B, T] with T ≥ 2, got {shape:?}");
    let steps = shape[1];
    let f = |t: &Tensor| t.to_kind(Kind::Float);
    let tail = |t: &Tensor| -> Tensor { f(t).narrow(1, 1, steps - 1) };
    let live: Tensor = (tail(term).neg() + 1.0) * disc;
    let cont: Tensor = (tail(last).neg() + 1.0) * lam;
    let boot_next = tail(boot);
    let interm: Tensor = tail(rew) + (cont.neg() + 1.0) * &live * &boot_next;
    let mut ret = f(boot).select(1, steps - 1);
    let mut out = Vec::with_capacity((steps - 1) as usize);
    for t in (0..steps - 1).rev() {
        ret = interm.select(1, t) + live.select(1, t) * cont.select(1, t) * ret;
        out.push(ret.shallow_clone());
    }
    out.reverse();
    Tensor::stack(&out, 1)
}

/// How a [`Normalize`] measures location and scale.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormImpl {
    /// Offset 0, scale 1.
    None,
    /// 5th/95th percentile EMAs; scale is their spread.
    Perc,
    /// Mean and mean-square EMAs; scale is the standard deviation.
    MeanStd,
}

/// Settings of one normaliser; see [`NormalizeConfig::retnorm`] and friends for the reference's.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormalizeConfig {
    /// Which statistic.
    #[serde(rename = "impl")]
    pub kind: NormImpl,
    /// EMA rate r.
    pub rate: f64,
    /// Lower bound on the returned scale.
    pub limit: f64,
    /// Lower percentile (of 100) for `perc`.
    pub perclo: f64,
    /// Upper percentile (of 100) for `perc`.
    pub perchi: f64,
    /// Divide the EMAs by their accumulated weight (bias correction of the zero start).
    pub debias: bool,
}

impl NormalizeConfig {
    /// The return normaliser: `perc`, r = 0.01, limit 1, P₅/P₉₅, no debias.
    pub fn retnorm() -> Self {
        Self { kind: NormImpl::Perc, rate: 0.01, limit: 1.0, perclo: 5.0, perchi: 95.0, debias: false }
    }

    /// The value-target normaliser: `none` in the reference (limit 1e-8).
    pub fn valnorm() -> Self {
        Self { kind: NormImpl::None, rate: 0.01, limit: 1e-8, perclo: 5.0, perchi: 95.0, debias: true }
    }

    /// The advantage normaliser: `none` in the reference (limit 1e-8).
    pub fn advnorm() -> Self {
        Self::valnorm()
    }
}

/// Why a normaliser or slow-copy state could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum StateError {
    #[error("state lacks {0:?}; was it saved by the same agent configuration?")]
    Missing(String),
    #[error("state {name:?} has shape {actual:?}, expected {expected:?}")]
    Shape { name: String, expected: Vec<i64>, actual: Vec<i64> },
}

/// A running location/scale estimate (module header); all statistics are 0-d f32 tensors on
/// the data's device, so updating and reading them never waits for the device.
#[derive(Debug)]
pub struct Normalize {
    cfg: NormalizeConfig,
    /// Prefix of the state names, e.g. `retnorm`.
    name: String,
    /// `perc`: EMA of the low percentile; `meanstd`: EMA of the mean.
    lo: Tensor,
    /// `perc`: EMA of the high percentile; `meanstd`: EMA of the mean square.
    hi: Tensor,
    /// Accumulated EMA weight, for `debias`.
    corr: Tensor,
}

impl Normalize {
    /// A normaliser whose state is named `<name>/lo`, `<name>/hi`, `<name>/corr`.
    pub fn new(name: &str, cfg: NormalizeConfig, device: Device) -> Self {
        let zero = || Tensor::zeros([], (Kind::Float, device));
        Self { cfg, name: name.to_owned(), lo: zero(), hi: zero(), corr: zero() }
    }

    /// The configuration.
    pub fn config(&self) -> &NormalizeConfig {
        &self.cfg
    }

    /// Moves the statistics toward those of `x` (any shape; gradients are not followed).
    pub fn update(&mut self, x: &Tensor) {
        let rate = self.cfg.rate;
        let x = x.detach().to_kind(Kind::Float).reshape([-1]);
        let ema = |var: &Tensor, new: &Tensor| var.shallow_clone().copy_(&(var * (1.0 - rate) + new * rate));
        match self.cfg.kind {
            NormImpl::None => return,
            NormImpl::Perc => {
                let q = Tensor::from_slice(&[self.cfg.perclo / 100.0, self.cfg.perchi / 100.0]).to_kind(Kind::Float).to_device(x.device());
                let p = x.quantile(&q, 0, false, "linear");
                ema(&self.lo, &p.get(0));
                ema(&self.hi, &p.get(1));
            }
            NormImpl::MeanStd => {
                ema(&self.lo, &x.mean(Kind::Float));
                ema(&self.hi, &x.square().mean(Kind::Float));
            }
        }
        if self.cfg.debias {
            ema(&self.corr, &self.corr.ones_like());
        }
    }

    /// `(offset, scale)` as 0-d tensors; `(x − offset) / scale` normalises.
    pub fn stats(&self) -> (Tensor, Tensor) {
        let corr = if self.cfg.debias { self.corr.clamp_min(self.cfg.rate).reciprocal() } else { self.corr.ones_like() };
        match self.cfg.kind {
            NormImpl::None => (self.lo.zeros_like(), self.lo.ones_like()),
            NormImpl::Perc => {
                let (lo, hi) = (&self.lo * &corr, &self.hi * &corr);
                let scale = (hi - &lo).clamp_min(self.cfg.limit);
                (lo, scale)
            }
            NormImpl::MeanStd => {
                let mean = &self.lo * &corr;
                let var = (&self.hi * &corr - mean.square()).relu();
                let scale = var.sqrt().clamp_min(self.cfg.limit);
                (mean, scale)
            }
        }
    }

    /// Updates from `x` when `update` is set, then returns [`Normalize::stats`].
    pub fn call(&mut self, x: &Tensor, update: bool) -> (Tensor, Tensor) {
        if update {
            self.update(x);
        }
        self.stats()
    }

    /// The statistics for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        [("lo", &self.lo), ("hi", &self.hi), ("corr", &self.corr)].into_iter().map(|(k, t)| (format!("{}/{k}", self.name), t.copy())).collect()
    }

    /// Restores what [`Normalize::state`] saved (other names in `state` are ignored).
    pub fn load_state(&mut self, state: &[(String, Tensor)]) -> Result<(), StateError> {
        let map: BTreeMap<&str, &Tensor> = state.iter().map(|(k, v)| (k.as_str(), v)).collect();
        let mut new = Vec::new();
        for (k, t) in [("lo", &self.lo), ("hi", &self.hi), ("corr", &self.corr)] {
            let name = format!("{}/{k}", self.name);
            let src = map.get(name.as_str()).ok_or_else(|| StateError::Missing(name.clone()))?;
            if src.numel() != 1 {
                return Err(StateError::Shape { name, expected: vec![], actual: src.size() });
            }
            new.push((t.shallow_clone(), src.reshape(Vec::<i64>::new()).to_kind(Kind::Float).to_device(t.device())));
        }
        for (mut t, src) in new {
            t.copy_(&src);
        }
        Ok(())
    }
}

/// A slowly moving copy θ' of a module's parameters θ: `θ' ← (1 − τ)·θ' + τ·θ` on every
/// `every`-th call of [`SlowCopy::update`] (the reference's `SlowModel`, τ = 0.02, every 1).
///
/// The copy lives in its own frozen `VarStore`, so it is neither trained nor in the trainable
/// variables a caller hands to the optimiser; [`SlowCopy::state`] carries it in checkpoints.
#[derive(Debug)]
pub struct SlowCopy {
    /// Holds the copy's variables.
    _store: nn::VarStore,
    /// `(name, source θ, copy θ')`, sorted by name.
    pairs: Vec<(String, Tensor, Tensor)>,
    /// τ.
    rate: f64,
    /// Mix only on every `every`-th update.
    every: i64,
    /// Updates so far.
    count: i64,
    /// Prefix of the state names.
    name: String,
}

impl SlowCopy {
    /// Builds the module twice with `build`: the trained one under `parent / name` (returned
    /// first) and a frozen copy with the same values (returned second), paired by variable name.
    pub fn mirror<M>(parent: &nn::Path, name: &str, rate: f64, every: i64, build: impl Fn(nn::Path) -> M) -> (M, M, SlowCopy) {
        assert!(rate == 1.0 || (0.0..0.5).contains(&rate), "SlowCopy: rate must be 1 or below 0.5, got {rate}");
        assert!(every >= 1, "SlowCopy: every must be ≥ 1, got {every}");
        let source = build(parent.sub(name));
        let mut store = nn::VarStore::new(parent.device());
        let copy = build(store.root().sub(name));
        let mut pairs: Vec<(String, Tensor, Tensor)> = store
            .variables()
            .into_iter()
            .map(|(var, dst)| {
                let parts: Vec<&str> = var.split('.').collect();
                let (leaf, dirs) = parts.split_last().expect("a variable has a name");
                let path = dirs[1..].iter().fold(parent.sub(name), |p, d| p.sub(*d));
                let src = path.get(leaf).unwrap_or_else(|| panic!("SlowCopy: {var} has no counterpart under the source"));
                assert_eq!(src.size(), dst.size(), "SlowCopy: {var} differs in shape");
                (var, src, dst)
            })
            .collect();
        pairs.sort_by(|a, b| a.0.cmp(&b.0));
        store.freeze();
        tch::no_grad(|| {
            for (_, src, dst) in &pairs {
                dst.shallow_clone().copy_(src);
            }
        });
        let slow = SlowCopy { _store: store, pairs, rate, every, count: 0, name: format!("slow/{name}") };
        (source, copy, slow)
    }

    /// One EMA step toward the source (a no-op except on every `every`-th call).
    pub fn update(&mut self) {
        if self.count % self.every == 0 {
            tch::no_grad(|| {
                for (_, src, dst) in &self.pairs {
                    dst.shallow_clone().copy_(&(dst * (1.0 - self.rate) + src.detach() * self.rate));
                }
            });
        }
        self.count += 1;
    }

    /// Updates done so far.
    pub fn count(&self) -> i64 {
        self.count
    }

    /// The copy's variables and the update count, for a checkpoint (`slow/<name>/…`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("{}/count", self.name), Tensor::from_slice(&[self.count]))];
        out.extend(self.pairs.iter().map(|(k, _, dst)| (format!("{}/{k}", self.name), dst.copy())));
        out
    }

    /// Restores what [`SlowCopy::state`] saved.
    pub fn load_state(&mut self, state: &[(String, Tensor)]) -> Result<(), StateError> {
        let map: BTreeMap<&str, &Tensor> = state.iter().map(|(k, v)| (k.as_str(), v)).collect();
        let count_name = format!("{}/count", self.name);
        let count = map.get(count_name.as_str()).ok_or(StateError::Missing(count_name))?.int64_value(&[0]);
        let mut new = Vec::new();
        for (k, _, dst) in &self.pairs {
            let name = format!("{}/{k}", self.name);
            let src = map.get(name.as_str()).ok_or_else(|| StateError::Missing(name.clone()))?;
            if src.size() != dst.size() {
                return Err(StateError::Shape { name, expected: dst.size(), actual: src.size() });
            }
            new.push((dst.shallow_clone(), src.to_kind(dst.kind()).to_device(dst.device())));
        }
        tch::no_grad(|| {
            for (mut dst, src) in new {
                dst.copy_(&src);
            }
        });
        self.count = count;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{close, vals};

    fn row(v: &[f32]) -> Tensor {
        Tensor::from_slice(v).view([1, -1])
    }

    #[test]
    fn lambda_return_stops_at_a_terminal_and_bootstraps_elsewhere() {
        // disc γ = 0.5, λ = 0.5, rew = [·, 1, 2, 3], boot = [10, 20, 30, 40], term at step 2.
        // live = γ(1 − term)[1:] = [0.5, 0, 0.5], cont = λ = [0.5, 0.5, 0.5].
        // R₂ = 3 + 0.5·40 = 23 (the last return is one-step: R₃ = boot₃ = 40).
        // R₁ = 2 + 0·(…) = 2 (step 2 is terminal: its reward counts, nothing after it).
        // R₀ = 1 + 0.5·(0.5·20 + 0.5·R₁) = 1 + 0.5·11 = 6.5.
        let zero = row(&[0.0; 4]);
        let term = row(&[0.0, 0.0, 1.0, 0.0]);
        let rew = row(&[0.0, 1.0, 2.0, 3.0]);
        let boot = row(&[10.0, 20.0, 30.0, 40.0]);
        let r = lambda_return(&zero, &term, &rew, &boot, 0.5, 0.5);
        assert_eq!(r.size(), vec![1, 3]);
        close(&vals(&r), &[6.5, 2.0, 23.0], 1e-6);
        // A cut (last) at step 2 instead: R₁ = 2 + 0.5·boot₂ = 17 (bootstraps, no λ-mixing),
        // R₀ = 1 + 0.5·(0.5·20 + 0.5·17) = 10.25; R₂ is unchanged.
        let r = lambda_return(&term, &zero, &rew, &boot, 0.5, 0.5);
        close(&vals(&r), &[10.25, 17.0, 23.0], 1e-6);
    }

    #[test]
    fn lambda_one_without_terminals_is_the_discounted_sum_plus_bootstrap() {
        // λ = 1, γ = 0.9, rewards 1 each step, boot₃ = 10: R₀ = 1 + 0.9 + 0.81 + 0.729·10 = 10,
        // R₁ = 1 + 0.9 + 0.81·10 = 10, R₂ = 1 + 0.9·10 = 10; boot₀…₂ = 5 never enter (λ = 1).
        let zero = row(&[0.0; 4]);
        let r = lambda_return(&zero, &zero, &row(&[0.0, 1.0, 1.0, 1.0]), &row(&[5.0, 5.0, 5.0, 10.0]), 0.9, 1.0);
        close(&vals(&r), &[10.0, 10.0, 10.0], 1e-5);
    }

    #[test]
    fn percentile_normaliser_moves_one_percent_toward_the_batch_percentiles() {
        // x = 0, 1, …, 100: P₅ = 5 and P₉₅ = 95 exactly (linear interpolation at 0.05·100).
        // From lo = hi = 0 with r = 0.01: lo = 0.05, hi = 0.95; scale = max(1, 0.9) = 1.
        let mut n = Normalize::new("retnorm", NormalizeConfig::retnorm(), Device::Cpu);
        let x = Tensor::arange(101, (Kind::Float, Device::Cpu));
        let (off, scale) = n.call(&x, true);
        close(&[off.double_value(&[]), scale.double_value(&[])], &[0.05, 1.0], 1e-6);
        // Then x·100 (P₅ = 500, P₉₅ = 9500): lo = 0.99·0.05 + 5 = 5.0495,
        // hi = 0.99·0.95 + 95 = 95.9405, scale = 90.891.
        let (off, scale) = n.call(&(&x * 100.0), true);
        close(&[off.double_value(&[]), scale.double_value(&[])], &[5.0495, 90.891], 1e-3);
        // The state round-trips.
        let mut m = Normalize::new("retnorm", NormalizeConfig::retnorm(), Device::Cpu);
        m.load_state(&n.state()).unwrap();
        close(&vals(&m.stats().1), &[90.891], 1e-3);
    }

    #[test]
    fn debiased_normalisers_report_the_batch_statistics_after_one_update() {
        // With debias the EMA weight c = 0.01 after one update, so lo/c = 5 and hi/c = 95.
        let cfg = NormalizeConfig { debias: true, ..NormalizeConfig::retnorm() };
        let mut n = Normalize::new("r", cfg, Device::Cpu);
        let (off, scale) = n.call(&Tensor::arange(101, (Kind::Float, Device::Cpu)), true);
        close(&[off.double_value(&[]), scale.double_value(&[])], &[5.0, 90.0], 1e-3);
        // meanstd on [1, 3]: mean 2, E[x²] = 5, std = √(5 − 4) = 1.
        let cfg = NormalizeConfig { kind: NormImpl::MeanStd, debias: true, ..NormalizeConfig::valnorm() };
        let mut n = Normalize::new("v", cfg, Device::Cpu);
        let (off, scale) = n.call(&Tensor::from_slice(&[1.0f32, 3.0]), true);
        close(&[off.double_value(&[]), scale.double_value(&[])], &[2.0, 1.0], 1e-5);
        // none ignores its input.
        let mut n = Normalize::new("a", NormalizeConfig::advnorm(), Device::Cpu);
        let (off, scale) = n.call(&Tensor::from_slice(&[100.0f32, 300.0]), true);
        close(&[off.double_value(&[]), scale.double_value(&[])], &[0.0, 1.0], 0.0);
    }

    #[test]
    fn the_slow_copy_starts_equal_and_moves_two_percent_per_update() {
        // θ = 1 at build; θ' copies it. Set θ = 11: θ' = 0.98·1 + 0.02·11 = 1.2, then
        // 0.98·1.2 + 0.02·11 = 1.396.
        let vs = nn::VarStore::new(Device::Cpu);
        let (src, copy, mut slow) = SlowCopy::mirror(&vs.root(), "value", 0.02, 1, |p| (p / "layer").ones("w", &[2]));
        assert_eq!(vals(&copy), vec![1.0, 1.0]);
        assert!(!copy.requires_grad() && src.requires_grad());
        assert_eq!(vs.trainable_variables().len(), 1, "the copy is not trainable in the caller's store");
        tch::no_grad(|| {
            let _ = src.shallow_clone().fill_(11.0);
        });
        slow.update();
        close(&vals(&copy), &[1.2, 1.2], 1e-6);
        slow.update();
        close(&vals(&copy), &[1.396, 1.396], 1e-6);
        // A restored copy holds the same values and count.
        let vs2 = nn::VarStore::new(Device::Cpu);
        let (_, copy2, mut slow2) = SlowCopy::mirror(&vs2.root(), "value", 0.02, 1, |p| (p / "layer").ones("w", &[2]));
        slow2.load_state(&slow.state()).unwrap();
        close(&vals(&copy2), &[1.396, 1.396], 1e-6);
        assert_eq!(slow2.count(), 2);
    }

    #[test]
    fn the_slow_copy_skips_updates_between_every_nth() {
        // every = 2: the 1st and 3rd calls mix (τ = 0.25), the 2nd does not: 0 → 1 → 1 → 1.75.
        let vs = nn::VarStore::new(Device::Cpu);
        let (src, copy, mut slow) = SlowCopy::mirror(&vs.root(), "v", 0.25, 2, |p| p.zeros("w", &[1]));
        tch::no_grad(|| {
            let _ = src.shallow_clone().fill_(4.0);
        });
        let mut seen = Vec::new();
        for _ in 0..3 {
            slow.update();
            seen.push(vals(&copy)[0]);
        }
        close(&seen, &[1.0, 1.0, 1.75], 1e-6);
    }
}
