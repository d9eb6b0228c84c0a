//! Plan2Explore (Sekar et al. 2020) on DreamerV3, as the paper's section 5.1 uses it: an
//! ensemble's disagreement is the exploration reward, and two policies share one world model.
//!
//! **Ensemble.** `M = 8` heads `g_m`, each an MLP (`layers × units`, RMSNorm, SiLU) and a
//! linear output, predict the next flattened stochastic state from the current state and action:
//! `g_m(h_t, z_t, a_t) ≈ z_{t+1}`, inputs `[.., D + S·K + A]`, outputs `[.., S·K]`. Trained on
//! the posterior sequence with everything detached (no gradient into the world model):
//!
//! ```text
//! L_ens = Σ_m  Σ_{b,t} mask_{b,t} · ‖g_m(h_t, z_t, a_t) − z_{t+1}‖² / Σ_{b,t} mask_{b,t}
//! ```
//!
//! over `t = 0 … T−2`, where `a_t` is the replayed action that led to step `t+1` and
//! `mask = 1 − is_first_{t+1}` drops pairs that straddle an episode boundary.
//!
//! **Reward.** `r_disag(s, a) = mean_dims std_m g_m(s, a)` (population standard deviation across
//! heads, averaged over the `S·K` output dimensions), `[..]`. On an imagined trajectory
//! `r_disag[:, h]` is computed from `(s_h, a_h)`, the disagreement about the step leaving
//! `s_h` (the 2023 reference's pairing), `[N, H+1]`.
//!
//! **Behaviours** (paper eq. 1). The exploration behaviour collects data; its critics are `extr`
//! (task reward, weight `w_task`) and `expl` (`r_disag`, weight `w_expl`), each with its own
//! return normaliser, and their normalised advantages are mixed with the weights, normalised to
//! `w_task + w_expl = 1` (the reference's multi-critic `ImagActorCritic`). Pure exploration is
//! `w_task = 0`. The task behaviour has only the task critic and is the one evaluated.
use std::collections::BTreeMap;

use tch::{nn, Kind, Tensor};

use crate::behavior::{host_metrics, Behavior, BehaviorConfig, Imagined, IntrinsicReward, Replay};
use crate::nets::{ActSpace, Linear, Mlp, RssmState, WorldModel};
use crate::preset::Preset;
use crate::returns::StateError;

/// Plan2Explore's settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Plan2ExploreConfig {
    /// Ensemble size M.
    pub heads: usize,
    /// Hidden layers per head.
    pub layers: usize,
    /// Width of each head's hidden layers; `None` takes the preset's `units`.
    pub units: Option<i64>,
    /// Weight of the task reward in the exploration behaviour.
    pub w_task: f64,
    /// Weight of the disagreement reward in the exploration behaviour.
    pub w_expl: f64,
}

impl Default for Plan2ExploreConfig {
    /// Pure exploration with 8 heads of the actor-critic's depth (3 layers).
    fn default() -> Self {
        Plan2ExploreConfig { heads: 8, layers: 3, units: None, w_task: 0.0, w_expl: 1.0 }
    }
}

/// The disagreement ensemble (module header).
#[derive(Debug)]
pub struct Ensemble {
    /// The heads, each hidden layers and an output layer `units → S·K`.
    pub heads: Vec<(Mlp, Linear)>,
    /// Input width `D + S·K + A`.
    pub input: i64,
    /// Output width `S·K`.
    pub output: i64,
}

impl Ensemble {
    /// `heads` predictors for states of `deter` + `stoch_flat` and actions of width `action`,
    /// under `path / head{m} / {mlp, out}`.
    pub fn new(path: &nn::Path, deter: i64, stoch_flat: i64, action: i64, units: i64, layers: usize, heads: usize) -> Ensemble {
        assert!(heads >= 2, "Ensemble: disagreement needs at least 2 heads, got {heads}");
        let input = deter + stoch_flat + action;
        let heads = (0..heads)
            .map(|m| {
                let p = path / format!("head{m}");
                let mlp = Mlp::new(&p / "mlp", input, units, layers);
                let out = Linear::new(&p / "out", mlp.output(), stoch_flat, 1.0, true);
                (mlp, out)
            })
            .collect();
        Ensemble { heads, input, output: stoch_flat }
    }

    /// Every head's prediction `[M, .., S·K]` from `deter [.., D]`, `stoch [.., S, K]`,
    /// `action [.., A]`.
    pub fn predict(&self, deter: &Tensor, stoch: &Tensor, action: &Tensor) -> Tensor {
        let x = Tensor::cat(&[deter.shallow_clone(), stoch.flatten(-2, -1), action.to_kind(Kind::Float)], -1);
        let size = x.size();
        assert_eq!(size.last().copied(), Some(self.input), "Ensemble: expected inputs [.., {}], got {size:?}", self.input);
        let preds: Vec<Tensor> = self.heads.iter().map(|(mlp, out)| out.forward(&mlp.forward(&x))).collect();
        Tensor::stack(&preds, 0)
    }

    /// The ensemble loss of the module header on a posterior sequence `post [B, T]` with the
    /// replayed `prev_action [B, T, A]` (the action that led to each step) and `is_first [B, T]`.
    pub fn loss(&self, post: &RssmState, prev_action: &Tensor, is_first: &Tensor) -> Tensor {
        let t = post.deter.size()[1];
        assert!(t >= 2, "Ensemble::loss: needs sequences of at least 2 steps, got {t}");
        let now = post.narrow(1, 0, t - 1).detach();
        let action = prev_action.narrow(1, 1, t - 1).detach();
        let target = post.stoch.narrow(1, 1, t - 1).flatten(-2, -1).detach();
        let mask = is_first.narrow(1, 1, t - 1).to_kind(Kind::Float).neg() + 1.0;
        let preds = self.predict(&now.deter, &now.stoch, &action);
        let err = (preds - target.unsqueeze(0)).square().sum_dim_intlist(-1, false, Kind::Float);
        let per_head = (err * mask.unsqueeze(0)).sum_dim_intlist([1, 2].as_slice(), false, Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0);
        per_head.sum(Kind::Float)
    }

    /// `r_disag [..]` for states and actions `[..]` (module header); no gradients.
    pub fn disagreement(&self, deter: &Tensor, stoch: &Tensor, action: &Tensor) -> Tensor {
        tch::no_grad(|| disagreement(&self.predict(deter, stoch, action)))
    }
}

/// Standard deviation across heads (axis 0, population) averaged over the last axis:
/// `preds [M, .., X] → [..]`.
pub fn disagreement(preds: &Tensor) -> Tensor {
    preds.std_dim(0, false, false).mean_dim(-1, false, Kind::Float)
}

impl IntrinsicReward for Ensemble {
    fn imagined_reward(&self, imag: &Imagined) -> Tensor {
        self.disagreement(&imag.states.deter, &imag.states.stoch, &imag.action)
    }
}

/// Plan2Explore: the ensemble and the two behaviours on one world model.
#[derive(Debug)]
pub struct Plan2Explore {
    /// The disagreement ensemble.
    pub ensemble: Ensemble,
    /// Collects data; critics `extr` and `expl` mixed by `w_task`, `w_expl`.
    pub explore: Behavior,
    /// Trained on the task reward only; the policy that is evaluated.
    pub task: Behavior,
}

impl Plan2Explore {
    /// Builds `path / {ens, explore, task}` for a world model with `preset`'s sizes; `base` is
    /// the actor-critic configuration both behaviours start from.
    pub fn new(path: &nn::Path, preset: &Preset, act: ActSpace, base: BehaviorConfig, cfg: &Plan2ExploreConfig) -> Plan2Explore {
        let units = cfg.units.unwrap_or(preset.units);
        let ensemble = Ensemble::new(&(path / "ens"), preset.deter, preset.stoch_flat(), act.dim(), units, cfg.layers, cfg.heads);
        let feat = preset.feat();
        let explore = Behavior::new(&(path / "explore"), feat, act, preset, base.clone().exploration(cfg.w_task, cfg.w_expl));
        let task = Behavior::new(&(path / "task"), feat, act, preset, base);
        Plan2Explore { ensemble, explore, task }
    }

    /// The unscaled ensemble loss plus both behaviours' scaled losses, for one batch; add the
    /// world-model loss and step the one optimiser. Metrics are prefixed `explore/`, `task/`,
    /// and `loss/ensemble`.
    pub fn loss(&mut self, wm: &WorldModel, replay: &Replay, prev_action: &Tensor, is_first: &Tensor, update: bool) -> (Tensor, BTreeMap<String, f64>) {
        let (total, metrics) = self.loss_on_device(wm, replay, prev_action, is_first, update, &mut |_| {});
        (total, host_metrics(metrics))
    }

    /// [`Plan2Explore::loss`] as the agent trains through it: metrics on the device, `lap` as in
    /// [`Behavior::loss_on_device`] (the ensemble loss counts as actor-critic time, part 1).
    pub fn loss_on_device(
        &mut self,
        wm: &WorldModel,
        replay: &Replay,
        prev_action: &Tensor,
        is_first: &Tensor,
        update: bool,
        lap: &mut dyn FnMut(usize),
    ) -> (Tensor, Vec<(String, Tensor)>) {
        let ens = self.ensemble.loss(replay.post, prev_action, is_first);
        lap(1);
        let (explore, m_explore) = self.explore.loss_on_device(wm, replay, Some(&self.ensemble), update, lap);
        let (task, m_task) = self.task.loss_on_device(wm, replay, None, update, lap);
        let mut metrics = vec![("loss/ensemble".to_owned(), ens.detach())];
        metrics.extend(m_explore.into_iter().map(|(k, v)| (format!("explore/{k}"), v)));
        metrics.extend(m_task.into_iter().map(|(k, v)| (format!("task/{k}"), v)));
        (ens + explore + task, metrics)
    }

    /// Moves both behaviours' slow critics; call after each optimiser step.
    pub fn update_slow(&mut self) {
        self.explore.update_slow();
        self.task.update_slow();
    }

    /// Both behaviours' slow critics and normalisers, prefixed `explore/` and `task/`.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (prefix, beh) in [("explore", &self.explore), ("task", &self.task)] {
            out.extend(beh.state().into_iter().map(|(k, v)| (format!("{prefix}/{k}"), v)));
        }
        out
    }

    /// Restores what [`Plan2Explore::state`] saved.
    pub fn load_state(&mut self, state: &[(String, Tensor)]) -> Result<(), StateError> {
        for (prefix, beh) in [("explore/", &mut self.explore), ("task/", &mut self.task)] {
            let own: Vec<(String, Tensor)> = state.iter().filter_map(|(k, v)| k.strip_prefix(prefix).map(|k| (k.to_owned(), v.shallow_clone()))).collect();
            beh.load_state(&own)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::behavior::RewardKind;
    use crate::nets::{ObsSpace, WmInputs};
    use crate::optim::{LaProp, LaPropConfig};
    use crate::testing::vals;
    use tch::Device;

    #[test]
    fn disagreement_is_the_population_std_across_heads_averaged_over_dims() {
        // Three heads, one state, two dims: dim 0 predictions [1, 2, 3] have mean 2 and
        // population std √((1 + 0 + 1)/3) = 0.816497; dim 1 [5, 5, 5] has std 0.
        // Mean over dims: 0.408248.
        let preds = Tensor::from_slice(&[1.0f32, 5.0, 2.0, 5.0, 3.0, 5.0]).view([3, 1, 2]);
        let d = vals(&disagreement(&preds));
        assert_eq!(d.len(), 1);
        assert!((d[0] - (2.0f64 / 3.0).sqrt() / 2.0).abs() < 1e-6, "{d:?}");
    }

    #[test]
    fn the_ensemble_reward_reads_every_head() {
        // Zero each head's output weights and set head m's bias to m: the heads predict 0…7
        // in every dim, whose population std is √((8² − 1)/12) = √5.25 = 2.291288.
        let vs = nn::VarStore::new(Device::Cpu);
        let ens = Ensemble::new(&vs.root(), 4, 6, 2, 8, 2, 8);
        tch::no_grad(|| {
            for (m, (_, out)) in ens.heads.iter().enumerate() {
                let _ = out.weight.shallow_clone().zero_();
                let _ = out.bias.as_ref().unwrap().shallow_clone().fill_(m as f64);
            }
        });
        let opts = (Kind::Float, Device::Cpu);
        let r = ens.disagreement(&Tensor::randn([5, 3, 4], opts), &Tensor::randn([5, 3, 3, 2], opts), &Tensor::randn([5, 3, 2], opts));
        assert_eq!(r.size(), vec![5, 3]);
        assert!(vals(&r).iter().all(|v| (v - 5.25f64.sqrt()).abs() < 1e-5), "{:?}", vals(&r));
    }

    #[test]
    fn exploration_weights_are_normalised_and_a_zero_weight_drops_its_critic() {
        // Eq. 1: w_task = 1, w_expl = 3 → 0.25 and 0.75; pure exploration keeps only `expl`.
        let cfg = BehaviorConfig::default().exploration(1.0, 3.0);
        let w: Vec<(String, RewardKind, f64)> = cfg.critics.iter().map(|c| (c.name.clone(), c.reward, c.weight)).collect();
        assert_eq!(w, vec![("extr".into(), RewardKind::Task, 0.25), ("expl".into(), RewardKind::Intrinsic, 0.75)]);
        let cfg = BehaviorConfig::default().exploration(0.0, 1.0);
        assert_eq!(cfg.critics.len(), 1);
        assert_eq!((cfg.critics[0].name.as_str(), cfg.critics[0].weight), ("expl", 1.0));
    }

    #[test]
    fn training_on_replay_shrinks_the_ensemble_loss_and_both_behaviours_run() {
        tch::manual_seed(4);
        let preset = Preset::tiny();
        let act = ActSpace::Discrete(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let wm = WorldModel::new(&(vs.root() / "wm"), &preset, &ObsSpace { image: None, vector: Some(5) }, &act);
        let cfg = Plan2ExploreConfig { w_task: 0.5, w_expl: 0.5, ..Plan2ExploreConfig::default() };
        let mut p2e = Plan2Explore::new(&(vs.root() / "p2e"), &preset, act, BehaviorConfig::from_preset(&preset), &cfg);
        assert!(p2e.explore.needs_intrinsic() && !p2e.task.needs_intrinsic());
        let (b, t) = (2, 6);
        let opts = (Kind::Float, Device::Cpu);
        let vector = Tensor::randn([b, t, 5], opts);
        let prev_action = Tensor::from_slice(&[0i64, 1, 2, 0, 1, 2, 2, 2, 1, 1, 0, 0]).view([b, t]).one_hot(3).to_kind(Kind::Float);
        let reward = Tensor::randn([b, t], opts);
        let zeros = Tensor::zeros([b, t], opts);
        let is_last = zeros.index_fill(1, &Tensor::from_slice(&[t - 1]), 1.0);
        let batch = WmInputs { image: None, vector: Some(&vector), prev_action: &prev_action, reward: &reward, is_first: &zeros, is_terminal: &zeros };
        let mut opt = LaProp::new(vs.trainable_variables(), LaPropConfig { lr: 1e-3, warmup: 0, ..LaPropConfig::default() });
        let mut ens_losses = Vec::new();
        for _ in 0..15 {
            let (wm_loss, _, post) = wm.loss(&batch);
            let replay = Replay { post: &post, reward: &reward, is_last: &is_last, is_terminal: &zeros };
            let (loss, metrics) = p2e.loss(&wm, &replay, &prev_action, &zeros, true);
            for key in ["explore/rew/expl", "explore/ret/extr", "explore/ret/expl", "task/ret/extr", "task/loss/repval"] {
                assert!(metrics.get(key).is_some_and(|v| v.is_finite()), "{key} in {metrics:?}");
            }
            assert!(metrics["explore/rew/expl"] > 0.0, "random heads disagree");
            assert!(!metrics.contains_key("task/rew/expl"));
            ens_losses.push(metrics["loss/ensemble"]);
            opt.step(&(wm_loss + loss));
            p2e.update_slow();
        }
        assert!(ens_losses[14] < 0.7 * ens_losses[0], "ensemble loss {ens_losses:?}");
        let state = p2e.state();
        assert!(state.iter().any(|(k, _)| k == "explore/retnorm_expl/lo"));
        assert!(state.iter().any(|(k, _)| k == "task/slow/val_extr/count"));
        let mut again = Plan2Explore::new(&(nn::VarStore::new(Device::Cpu).root()), &preset, act, BehaviorConfig::from_preset(&preset), &cfg);
        again.load_state(&state).unwrap();
        assert_eq!(vals(&again.explore.state()[1].1), vals(&p2e.explore.state()[1].1));
    }
}
