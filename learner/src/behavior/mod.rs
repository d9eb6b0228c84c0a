//! DreamerV3's actor-critic, trained in the world model's imagination (DreamerV3 section 3;
//! the 2024 reference's `imag_loss` and `repl_loss`), with one critic per reward so that
//! Plan2Explore's exploration bonus (paper section 5.1) enters as a second critic.
//!
//! **Imagination.** From every posterior state of the batch, `N = B·T` starts (no gradient into
//! the world model), roll the prior `H = 15` steps with actions sampled from the policy:
//! states `s [N, H+1]` (index 0 is the start), features `f [N, H+1, F]`, actions `a [N, H+1, A]`
//! (`a_h` is taken in `s_h`; the last one only enters the policy loss shape), predicted reward
//! `r̂ [N, H+1]` and continue probability `ĉ [N, H+1]`.
//!
//! **Policy.** Discrete: categorical over `n` actions, `p = 0.99·softmax(l) + 0.01/n`, actions
//! one-hot `[.., n]`. Continuous: `Normal(tanh(μ), σ)` with
//! `σ = (σ_max − σ_min)·sigmoid(ρ + 2) + σ_min ∈ [0.1, 1]`, log-probability and entropy summed over the `n` dimensions; samples
//! are not squashed (the environment side clips them to `[−1, 1]`). Both output layers are
//! initialised with outscale 0.01.
//!
//! **Per critic k** (value `v_k` and its slow copy `v'_k`, symexp two-hot, zero-initialised):
//!
//! ```text
//! w_h  = Π_{i≤h} (d · ĉ_i) / d                       d = 1 with contdisc, else 1 − 1/333
//! R_k  = λ-return(last = 0, term = 1 − ĉ, r_k, v_k, disc = d, λ = 0.95)             [N, H]
//! A_k  = advnorm((R_k − v_k[:, :H]) / retnorm_scale(R_k))
//! A    = Σ_k (β_k / Σβ) · A_k                                     β = critic weights
//! L_policy = mean_{N,H} sg(w) · −(log π(sg(a)) · sg(A) + η · H[π]),       η = 3e-4
//! L_value  = Σ_k mean_{N,H} sg(w) · (−ln p_{v_k}(sg(valnorm(R_k))) − 1.0 · ln p_{v_k}(sg(v'_k)))
//! ```
//!
//! (REINFORCE for discrete and continuous actions alike, as the 2024 reference.)
//!
//! **Replay value loss** (task critics only): on the replayed posterior features `f [B, T]`
//! (with gradients into the world model, the reference's `repval_grad`),
//! `R = λ-return(is_last, is_terminal, reward, boot = R_imag[:, 0] as [B, T], γ = 1 − 1/333)`,
//! `L_repval = mean sg(1 − last) · (−ln p_v(valnorm(R)) − ln p_v(sg(v')))` over `[B, T−1]`.
//!
//! Total: `1.0·L_policy + 1.0·L_value + 0.3·L_repval`. Call [`Behavior::update_slow`] after
//! each optimiser step (slow critic EMA, τ = 0.02).
//!
//! The settings are in `config.rs`, the policy network and its distributions in `policy.rs`;
//! this file holds the critics, imagination and the losses.
use std::collections::BTreeMap;

use tch::{nn, Kind, Tensor};

use crate::nets::{ActSpace, Rssm, RssmState, TwoHotHead, WorldModel};
use crate::preset::Preset;
use crate::returns::{lambda_return, Normalize, SlowCopy, StateError};

mod config;
mod policy;

pub use config::{BehaviorConfig, CriticConfig, RewardKind};
pub use policy::{Dist, Policy};

/// A reward for imagined trajectories beyond the world model's reward head.
pub trait IntrinsicReward {
    /// The reward `[N, H+1]` of arriving in each imagined state (index 0 is the start).
    fn imagined_reward(&self, imag: &Imagined) -> Tensor;
}

/// A critic, its slow copy and its normalisers.
#[derive(Debug)]
struct Critic {
    cfg: CriticConfig,
    value: TwoHotHead,
    slow: TwoHotHead,
    slowcopy: SlowCopy,
    retnorm: Normalize,
    valnorm: Normalize,
    advnorm: Normalize,
}

/// An imagined batch of trajectories, without gradient history.
#[derive(Debug)]
pub struct Imagined {
    /// States `[N, H+1]`, the start first.
    pub states: RssmState,
    /// Features `[N, H+1, F]`.
    pub feat: Tensor,
    /// Actions `[N, H+1, A]`, `a_h` taken in `s_h`.
    pub action: Tensor,
    /// Predicted reward of arriving in each state `[N, H+1]`.
    pub reward: Tensor,
    /// Predicted continue probability `[N, H+1]`.
    pub cont: Tensor,
}

/// The replayed batch the replay value loss reads; all `[B, T]`.
#[derive(Debug)]
pub struct Replay<'a> {
    /// Posterior states `[B, T]` as the world model's loss returned them (with gradients).
    pub post: &'a RssmState,
    /// Reward of arriving at each step.
    pub reward: &'a Tensor,
    /// The sequence is cut after this step (the episode's last step, or the batch's).
    pub is_last: &'a Tensor,
    /// The step is terminal.
    pub is_terminal: &'a Tensor,
}

/// What [`Behavior::imag_loss`] computed.
#[derive(Debug)]
pub struct ImagLoss {
    /// Unscaled L_policy (scalar).
    pub policy: Tensor,
    /// Unscaled L_value, summed over critics (scalar).
    pub value: Tensor,
    /// λ-returns `[N, H]` per critic, in critic order, detached.
    pub returns: Vec<Tensor>,
    /// Metric tensors (0-d).
    pub metrics: Vec<(String, Tensor)>,
}

/// One policy with its critics (see the module header).
#[derive(Debug)]
pub struct Behavior {
    cfg: BehaviorConfig,
    /// The actor.
    pub policy: Policy,
    critics: Vec<Critic>,
}

impl Behavior {
    /// A behaviour for `act` on features of width `feat` (the RSSM's `D + S·K`), with the MLP
    /// sizes of `preset`, under `path / {pol, val_<critic>}`.
    pub fn new(path: &nn::Path, feat: i64, act: ActSpace, preset: &Preset, cfg: BehaviorConfig) -> Behavior {
        assert!(!cfg.critics.is_empty(), "Behavior: needs at least one critic");
        let policy = Policy::new(path / "pol", feat, act, preset.units, preset.policy_layers, &cfg);
        let device = path.device();
        let critics = cfg
            .critics
            .iter()
            .filter(|c| c.weight > 0.0)
            .map(|c| {
                let (units, layers) = (preset.units, preset.value_layers);
                let (value, slow, slowcopy) =
                    SlowCopy::mirror(path, &format!("val_{}", c.name), cfg.slow_rate, cfg.slow_every, |p| TwoHotHead::new(p, feat, units, layers));
                Critic {
                    cfg: c.clone(),
                    value,
                    slow,
                    slowcopy,
                    retnorm: Normalize::new(&format!("retnorm_{}", c.name), cfg.retnorm, device),
                    valnorm: Normalize::new(&format!("valnorm_{}", c.name), cfg.valnorm, device),
                    advnorm: Normalize::new(&format!("advnorm_{}", c.name), cfg.advnorm, device),
                }
            })
            .collect();
        Behavior { cfg, policy, critics }
    }

    /// The configuration.
    pub fn config(&self) -> &BehaviorConfig {
        &self.cfg
    }

    /// The action distribution at features `feat [.., F]`.
    pub fn policy(&self, feat: &Tensor) -> Dist {
        self.policy.dist(feat)
    }

    /// The first critic's value `[..]` of features `feat [.., F]` (the task critic, `extr`).
    pub fn value(&self, feat: &Tensor) -> Tensor {
        self.critics[0].value.mean(feat)
    }

    /// Whether some critic needs an [`IntrinsicReward`].
    pub fn needs_intrinsic(&self) -> bool {
        self.critics.iter().any(|c| c.cfg.reward == RewardKind::Intrinsic)
    }

    /// Rolls `H` steps from `starts [N]` (detached first) with actions from the policy, and
    /// predicts reward and continuation with the world model's heads; nothing keeps gradients.
    pub fn imagine(&self, wm: &WorldModel, starts: &RssmState) -> Imagined {
        imagine_with(&wm.rssm, starts, self.cfg.imag_length, |feat| self.policy.dist(feat).sample(), |f| (wm.reward.mean(f), wm.cont.prob(f)))
    }

    /// Policy and critic losses on an imagined batch (module header). `update` moves the
    /// normalisers (training) or only reads them (evaluation).
    pub fn imag_loss(&mut self, imag: &Imagined, intrinsic: Option<&dyn IntrinsicReward>, update: bool) -> ImagLoss {
        let size = imag.reward.size();
        let (n, h1) = (size[0], size[1]);
        let h = h1 - 1;
        let disc = if self.cfg.contdisc { 1.0 } else { 1.0 - 1.0 / self.cfg.horizon };
        let weight = ((&imag.cont * disc).cumprod(1, Kind::Float) / disc).detach();
        let w = weight.narrow(1, 0, h);
        let term = imag.cont.neg() + 1.0;
        let last = term.zeros_like();
        let total_weight: f64 = self.critics.iter().map(|c| c.cfg.weight).sum();
        let mut metrics: Vec<(String, Tensor)> = Vec::new();
        let mut adv_sum: Option<Tensor> = None;
        let mut value_loss: Option<Tensor> = None;
        let mut returns = Vec::new();
        for critic in &mut self.critics {
            let name = critic.cfg.name.clone();
            let rew = match critic.cfg.reward {
                RewardKind::Task => imag.reward.shallow_clone(),
                RewardKind::Intrinsic => {
                    let src = intrinsic.unwrap_or_else(|| panic!("Behavior: critic {name} needs an intrinsic reward"));
                    let r = tch::no_grad(|| src.imagined_reward(imag));
                    assert_eq!(r.size(), vec![n, h1], "IntrinsicReward: expected [{n}, {h1}]");
                    r
                }
            };
            let logits = critic.value.logits(&imag.feat);
            let (voff, vscale) = critic.valnorm.stats();
            let (val, slowval) = tch::no_grad(|| {
                let val = critic.value.mean_of_logits(&logits.detach());
                let slow = critic.slow.mean(&imag.feat);
                (val, slow)
            });
            let tarval = if self.cfg.slowtar { &slowval * &vscale + &voff } else { &val * &vscale + &voff };
            let ret = lambda_return(&last, &term, &rew, &tarval, disc, self.cfg.lam);
            let (_, rscale) = critic.retnorm.call(&ret, update);
            let adv = (&ret - tarval.narrow(1, 0, h)) / &rscale;
            let (aoff, ascale) = critic.advnorm.call(&adv, update);
            let adv_normed = (&adv - aoff) / ascale * (critic.cfg.weight / total_weight);
            adv_sum = Some(match adv_sum {
                None => adv_normed,
                Some(a) => a + adv_normed,
            });
            let (voff, vscale) = critic.valnorm.call(&ret, update);
            let tar = ((&ret - voff) / vscale).detach();
            let lp = logits.narrow(1, 0, h).log_softmax(-1, Kind::Float);
            let loss = critic.value.loss_of_logprobs(&lp, &tar) + critic.value.loss_of_logprobs(&lp, &slowval.narrow(1, 0, h)) * self.cfg.slowreg;
            let loss = (&w * loss).mean(Kind::Float);
            metrics.push((format!("loss/value_{name}"), loss.detach()));
            metrics.push((format!("ret/{name}"), ret.mean(Kind::Float)));
            metrics.push((format!("retnorm_scale/{name}"), rscale.shallow_clone()));
            metrics.push((format!("val/{name}"), val.mean(Kind::Float)));
            metrics.push((format!("rew/{name}"), rew.mean(Kind::Float)));
            metrics.push((format!("adv/{name}"), adv.mean(Kind::Float)));
            metrics.push((format!("adv_mag/{name}"), adv.abs().mean(Kind::Float)));
            value_loss = Some(match value_loss {
                None => loss,
                Some(l) => l + loss,
            });
            returns.push(ret);
        }
        let adv = adv_sum.expect("at least one critic").detach();
        let dist = self.policy.dist(&imag.feat);
        let logp = dist.log_prob(&imag.action).narrow(1, 0, h);
        let ent = dist.entropy().narrow(1, 0, h);
        let policy = (&w * -(&logp * &adv + &ent * self.cfg.actent)).mean(Kind::Float);
        let (lo, hi) = self.policy.entropy_range();
        let ent_mean = ent.mean(Kind::Float).detach();
        metrics.push(("ent".into(), ent_mean.shallow_clone()));
        metrics.push(("rand".into(), (ent_mean - lo) / (hi - lo)));
        metrics.push(("logp".into(), logp.mean(Kind::Float).detach()));
        metrics.push(("weight".into(), weight.mean(Kind::Float)));
        metrics.push(("con".into(), imag.cont.mean(Kind::Float)));
        ImagLoss { policy, value: value_loss.expect("at least one critic"), returns, metrics }
    }

    /// The replay value loss (module header) of the task critics; `boot` are the imagined
    /// returns of [`ImagLoss::returns`] (start index 0 of each `[B·T, H]` row). `None` when
    /// no critic predicts the task reward.
    pub fn repl_loss(&mut self, wm: &WorldModel, replay: &Replay, returns: &[Tensor], update: bool) -> Option<(Tensor, Vec<(String, Tensor)>)> {
        let size = replay.reward.size();
        assert_eq!(size.len(), 2, "Replay: expected reward [B, T], got {size:?}");
        let (b, t) = (size[0], size[1]);
        for (name, x) in [("is_last", replay.is_last), ("is_terminal", replay.is_terminal)] {
            assert_eq!(x.size(), size, "Replay: {name} has shape {:?}, reward has {size:?}", x.size());
        }
        let feat = wm.rssm.feat(replay.post);
        let last = replay.is_last.to_kind(Kind::Float);
        let term = replay.is_terminal.to_kind(Kind::Float);
        let rew = replay.reward.to_kind(Kind::Float);
        let weight = (last.neg() + 1.0).narrow(1, 0, t - 1);
        let disc = 1.0 - 1.0 / self.cfg.horizon;
        let mut total: Option<Tensor> = None;
        let mut metrics = Vec::new();
        for (critic, ret_imag) in self.critics.iter_mut().zip(returns) {
            if critic.cfg.reward != RewardKind::Task {
                continue;
            }
            let name = critic.cfg.name.clone();
            let boot = ret_imag.select(1, 0).reshape([b, t]).detach();
            let ret = lambda_return(&last, &term, &rew, &boot, disc, self.cfg.lam);
            let (voff, vscale) = critic.valnorm.call(&ret, update);
            let tar = ((&ret - voff) / vscale).detach();
            let lp = critic.value.logits(&feat).narrow(1, 0, t - 1).log_softmax(-1, Kind::Float);
            let slow = tch::no_grad(|| critic.slow.mean(&feat.detach()).narrow(1, 0, t - 1));
            let loss = critic.value.loss_of_logprobs(&lp, &tar) + critic.value.loss_of_logprobs(&lp, &slow) * self.cfg.slowreg;
            let loss = (&weight * loss).mean(Kind::Float);
            metrics.push((format!("loss/repval_{name}"), loss.detach()));
            metrics.push((format!("repret/{name}"), ret.mean(Kind::Float)));
            total = Some(match total {
                None => loss,
                Some(l) => l + loss,
            });
        }
        total.map(|l| (l, metrics))
    }

    /// The scaled actor-critic loss of one training batch: imagine from every posterior state
    /// of `replay.post`, then [`Behavior::imag_loss`] and (if enabled) [`Behavior::repl_loss`].
    /// Metrics: `loss/policy`, `loss/value`, `loss/repval` (unscaled) and per-critic values.
    pub fn loss(&mut self, wm: &WorldModel, replay: &Replay, intrinsic: Option<&dyn IntrinsicReward>, update: bool) -> (Tensor, BTreeMap<String, f64>) {
        let (total, metrics) = self.loss_on_device(wm, replay, intrinsic, update, &mut |_| {});
        (total, host_metrics(metrics))
    }

    /// [`Behavior::loss`] as the agent trains through it: the metrics stay on the device (the
    /// agent copies all of a train step's to the host at once), and `lap(part)` is called as each
    /// part ends — 0 after the imagination rollout, 1 after the actor-critic losses — so the two
    /// are timed apart.
    pub fn loss_on_device(
        &mut self,
        wm: &WorldModel,
        replay: &Replay,
        intrinsic: Option<&dyn IntrinsicReward>,
        update: bool,
        lap: &mut dyn FnMut(usize),
    ) -> (Tensor, Vec<(String, Tensor)>) {
        let starts = replay.post.flatten_batch().detach();
        let imag = self.imagine(wm, &starts);
        lap(0);
        let out = self.imag_loss(&imag, intrinsic, update);
        let mut metrics = out.metrics;
        metrics.push(("loss/policy".into(), out.policy.detach()));
        metrics.push(("loss/value".into(), out.value.detach()));
        let mut total = &out.policy * self.cfg.policy_scale + &out.value * self.cfg.value_scale;
        if self.cfg.repval {
            if let Some((repval, mets)) = self.repl_loss(wm, replay, &out.returns, update) {
                metrics.extend(mets);
                metrics.push(("loss/repval".into(), repval.detach()));
                total += repval * self.cfg.repval_scale;
            }
        }
        lap(1);
        (total, metrics)
    }

    /// Moves every slow critic toward its critic; call once after each optimiser step.
    pub fn update_slow(&mut self) {
        for c in &mut self.critics {
            c.slowcopy.update();
        }
    }

    /// Slow critics and normaliser statistics for a checkpoint (the trained networks live in
    /// the caller's `VarStore`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for c in &self.critics {
            out.extend(c.slowcopy.state());
            out.extend(c.retnorm.state());
            out.extend(c.valnorm.state());
            out.extend(c.advnorm.state());
        }
        out
    }

    /// Restores what [`Behavior::state`] saved.
    pub fn load_state(&mut self, state: &[(String, Tensor)]) -> Result<(), StateError> {
        for c in &mut self.critics {
            c.slowcopy.load_state(state)?;
            c.retnorm.load_state(state)?;
            c.valnorm.load_state(state)?;
            c.advnorm.load_state(state)?;
        }
        Ok(())
    }
}

/// Imagination without gradients: `H` prior steps from `starts [N]` with `act(feat [N, F])`
/// choosing actions, and `heads(feat [N, H+1, F]) → (reward, cont)` `[N, H+1]` each.
pub fn imagine_with(
    rssm: &Rssm,
    starts: &RssmState,
    horizon: i64,
    mut act: impl FnMut(&Tensor) -> Tensor,
    heads: impl Fn(&Tensor) -> (Tensor, Tensor),
) -> Imagined {
    tch::no_grad(|| {
        let start = starts.detach();
        let (states, actions) = rssm.imagine(&start, horizon, |s| act(&rssm.feat(s)));
        let n = start.deter.size()[0];
        let start1 = RssmState { deter: start.deter.unsqueeze(1), stoch: start.stoch.unsqueeze(1), logits: start.logits.unsqueeze(1) };
        let states = RssmState::cat(&[start1, states], 1);
        let feat = rssm.feat(&states);
        let last_action = act(&feat.select(1, horizon)).unsqueeze(1);
        let action = Tensor::cat(&[actions, last_action], 1);
        let (reward, cont) = heads(&feat);
        assert_eq!(reward.size(), vec![n, horizon + 1], "imagine: reward head shape");
        Imagined { states, feat, action, reward, cont }
    })
}

/// Copies metric tensors to the host in one transfer.
pub(crate) fn host_metrics(metrics: Vec<(String, Tensor)>) -> BTreeMap<String, f64> {
    if metrics.is_empty() {
        return BTreeMap::new();
    }
    let values: Vec<Tensor> = metrics.iter().map(|(_, t)| t.detach().to_kind(Kind::Double).reshape(Vec::<i64>::new())).collect();
    let host = Vec::<f64>::try_from(Tensor::stack(&values, 0).to_device(tch::Device::Cpu)).unwrap_or_else(|_| vec![f64::NAN; values.len()]);
    metrics.into_iter().map(|(k, _)| k).zip(host).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::ObsSpace;
    use crate::optim::{LaProp, LaPropConfig};
    use tch::Device;

    fn tiny_agent(act: ActSpace) -> (nn::VarStore, WorldModel, Behavior) {
        let vs = nn::VarStore::new(Device::Cpu);
        let preset = Preset::tiny();
        let obs = ObsSpace { image: None, vector: Some(5) };
        let wm = WorldModel::new(&(vs.root() / "wm"), &preset, &obs, &act);
        let beh = Behavior::new(&(vs.root() / "ac"), wm.rssm.feat_dim(), act, &preset, BehaviorConfig::from_preset(&preset));
        (vs, wm, beh)
    }

    fn random_states(rssm: &Rssm, n: i64) -> RssmState {
        let opts = (Kind::Float, Device::Cpu);
        let logits = Tensor::randn([n, rssm.stoch, rssm.classes], opts);
        RssmState { deter: Tensor::randn([n, rssm.deter], opts).tanh(), stoch: rssm.sample(&logits).detach(), logits }
    }

    #[test]
    fn the_critic_loss_falls_when_trained_on_a_fixed_imagined_batch() {
        // Rewards fixed to 1 and continuation to 0.99 per step: the λ-returns are near Σ 0.99^h,
        // far from the fresh critic's prediction 0. Without the slow-critic pull (slowreg 0, so
        // the loss measures only the fit to the returns) the first loss is, per step h = 0…14,
        // the weight w_h = 0.99^(h+1) times ln 255 (uniform bins): 5.541264 · mean_h 0.99^(h+1)
        // = 5.541264 · 0.99·(1 − 0.99^15)/(0.01·15) = 5.541264 · 0.923619 = 5.117987.
        // Training must bring it well below that (the returns bootstrap from the critic, so
        // they move too; the fit still tightens).
        tch::manual_seed(1);
        let (vs, wm, _) = tiny_agent(ActSpace::Discrete(3));
        let cfg = BehaviorConfig { slowreg: 0.0, ..BehaviorConfig::from_preset(&Preset::tiny()) };
        let mut beh = Behavior::new(&(vs.root() / "fit"), wm.rssm.feat_dim(), ActSpace::Discrete(3), &Preset::tiny(), cfg);
        let starts = random_states(&wm.rssm, 32);
        let mut imag = beh.imagine(&wm, &starts);
        assert_eq!(imag.feat.size(), vec![32, 16, wm.rssm.feat_dim()]);
        assert_eq!(imag.action.size(), vec![32, 16, 3]);
        imag.reward = imag.reward.ones_like();
        imag.cont = imag.cont.ones_like() * 0.99;
        let params: Vec<Tensor> = vs.trainable_variables();
        let mut opt = LaProp::new(params, LaPropConfig { lr: 3e-3, warmup: 0, ..LaPropConfig::default() });
        let mut losses = Vec::new();
        for _ in 0..60 {
            let out = beh.imag_loss(&imag, None, true);
            losses.push(out.value.double_value(&[]));
            opt.step(&(&out.policy + &out.value));
            beh.update_slow();
        }
        let (first, last) = (losses[0], *losses.last().unwrap());
        assert!((first - 5.117987).abs() < 1e-3, "fresh critic loss {first}");
        assert!(last < 0.5 * first, "value loss went {losses:?}");
    }

    #[test]
    fn the_full_actor_critic_loss_runs_on_a_world_model_batch_and_reaches_every_part() {
        tch::manual_seed(2);
        for act in [ActSpace::Discrete(3), ActSpace::Continuous(2)] {
            let (vs, wm, mut beh) = tiny_agent(act);
            let (b, t) = (2, 6);
            let opts = (Kind::Float, Device::Cpu);
            let vector = Tensor::randn([b, t, 5], opts);
            let prev_action = Tensor::zeros([b, t, act.dim()], opts);
            let reward = Tensor::randn([b, t], opts);
            let flags = Tensor::zeros([b, t], opts);
            let is_last = flags.zeros_like().index_fill(1, &Tensor::from_slice(&[t - 1]), 1.0);
            let batch =
                crate::nets::WmInputs { image: None, vector: Some(&vector), prev_action: &prev_action, reward: &reward, is_first: &flags, is_terminal: &flags };
            let (_, _, post) = wm.loss(&batch);
            let replay = Replay { post: &post, reward: &reward, is_last: &is_last, is_terminal: &flags };
            let (loss, metrics) = beh.loss(&wm, &replay, None, true);
            for key in ["loss/policy", "loss/value", "loss/repval", "ret/extr", "ent", "rand"] {
                assert!(metrics.get(key).is_some_and(|v| v.is_finite()), "{key} in {metrics:?}");
            }
            // The critic starts with uniform bins, so every replayed step costs ln 255 for the
            // target plus ln 255 for the slow term; weights 1 − last are 1 on all T − 1 = 5 steps
            // used, so repval = 2·ln 255 = 11.082527.
            assert!((metrics["loss/repval"] - 2.0 * 255f64.ln()).abs() < 1e-4, "{metrics:?}");
            loss.backward();
            let named = vs.variables();
            let grad_of = |name: &str| {
                let g = named[name].grad();
                if g.defined() {
                    g.abs().sum(Kind::Float).double_value(&[])
                } else {
                    0.0
                }
            };
            // The advantages are 0 here (zero reward and value heads), so only the entropy bonus
            // moves the policy: the logits when discrete, the σ layer when continuous.
            let pol = if act.dim() == 3 { "ac.pol.out.weight" } else { "ac.pol.std.weight" };
            assert!(grad_of(pol) > 0.0, "{act:?}: the policy learns");
            assert!(grad_of("ac.val_extr.out.weight") > 0.0, "{act:?}: the critic learns");
            // Imagination is detached: the reward and continue heads get nothing from it.
            assert_eq!(grad_of("wm.rew.out.weight"), 0.0);
            assert_eq!(grad_of("wm.con.out.weight"), 0.0);
            let state = beh.state();
            assert!(state.iter().any(|(k, _)| k == "slow/val_extr/count"));
            assert!(state.iter().any(|(k, _)| k == "retnorm_extr/lo"));
        }
    }
}
