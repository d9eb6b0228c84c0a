//! The paper's evaluation metrics of the world model (Sec. 3.2, 5.2; App. A.7): its loss on the
//! agent's own evaluation trajectories, the same loss on training data, their ratio (the **OOD
//! ratio**), and the value estimate against the Monte-Carlo return.
//!
//! For each evaluation episode the last ≤ 500 steps (a FIFO) form one window `[1, L]`; the world
//! model observes it from the zero state, as it does a training window, without updating:
//!
//! `ℓ_eval = mean over episodes e of mean over t of ℓ_t(e)`  (per term and for the scaled total)
//!
//! `ℓ_train` is the same loss on as many windows of the same length from the agent's own sampling
//! view, and `ood_ratio = ℓ_eval / ℓ_train` (total loss, `loss/model`): ≈ 1 where the policy visits
//! what the model was trained on, above 1 where it leaves it (the paper's trigger: 1.35).
//!
//! Policy-input reconstruction loss: the autoencoder of the actor's inputs (`nets/autoencoder.rs`)
//! on the same windows' posterior states, evaluation and training windows alike.
//!
//! Value error: the task critic's value of the window's first state against the discounted
//! return from there, `G = Σ_{k=1}^{L−1} γ^{k−1} r_k` with `γ = 1 − 1/horizon` (the window's
//! rewards until the episode ends; an episode truncated by its time limit cuts `G` short there).
use std::collections::BTreeMap;

use proto::control::{ActionSpec, ObsSpec};
use tch::{Device, Kind, Tensor};

use crate::agent::{Agent, TrainBatch};
use crate::lockstep::WindowStep;

/// The world model's report on one batch: every `loss/<term>` (unscaled), `loss/model` (the
/// scaled total), `policy_input` (the policy-input autoencoder's reconstruction loss on the
/// posterior states, App. A.8), and the task value at each row's first step.
#[derive(Debug, Clone)]
pub struct WmReport {
    pub losses: BTreeMap<String, f64>,
    /// `[B]` values of the first state of each row.
    pub first_values: Vec<f64>,
}

/// Evaluates the world model (and the task critic) on `batch` without gradients or updates.
pub fn report(agent: &Agent, batch: &TrainBatch) -> Result<WmReport, tch::TchError> {
    tch::no_grad(|| {
        let (_, metrics, post) = agent.wm.loss(&batch.wm_inputs());
        let mut losses: BTreeMap<String, f64> = metrics.into_iter().filter(|(k, _)| k.starts_with("loss/")).collect();
        let feats = agent.wm.rssm.feat(&post);
        losses.insert("policy_input".into(), agent.pae.loss(&feats).mean(Kind::Float).double_value(&[]));
        let feat = feats.select(1, 0);
        let values = agent.task_behavior().value(&feat).to_kind(Kind::Double).to_device(Device::Cpu);
        Ok(WmReport { losses, first_values: Vec::<f64>::try_from(values.reshape([-1]))? })
    })
}

/// One evaluation window as a `[1, L]` batch on `device` (actions as the buffer-server stores
/// them: the discrete index becomes one-hot, zero at `is_first`).
pub fn window_batch(window: &[WindowStep], obs: &ObsSpec, action: &ActionSpec, device: Device) -> TrainBatch {
    let l = window.len() as i64;
    let bytes: Vec<u8> = window.iter().flat_map(|s| s.obs.iter().copied()).collect();
    let (image, vector) = match *obs {
        ObsSpec::Image { height, width, channels } => {
            (Some(Tensor::from_data_size(&bytes, &[1, l, height as i64, width as i64, channels as i64], Kind::Uint8).to_device(device)), None)
        }
        ObsSpec::Vector { dim } => (None, Some(Tensor::from_data_size(&bytes, &[1, l, dim as i64], Kind::Float).to_device(device))),
    };
    let dim = match *action {
        ActionSpec::Discrete { n } => n as usize,
        ActionSpec::Continuous { dim, .. } => dim as usize,
    };
    let mut prev = vec![0f32; window.len() * dim];
    for (t, s) in window.iter().enumerate() {
        if s.is_first || s.action.is_empty() {
            continue;
        }
        match *action {
            ActionSpec::Discrete { n } => prev[t * dim + (s.action[0].max(0.0) as usize).min(n as usize - 1)] = 1.0,
            ActionSpec::Continuous { .. } => prev[t * dim..(t + 1) * dim].copy_from_slice(&s.action[..dim]),
        }
    }
    let flags = |f: fn(&WindowStep) -> bool| Tensor::from_slice(&window.iter().map(f).collect::<Vec<bool>>()).view([1, l]).to_device(device);
    TrainBatch {
        image,
        vector,
        prev_action: Tensor::from_slice(&prev).view([1, l, dim as i64]).to_device(device),
        reward: Tensor::from_slice(&window.iter().map(|s| s.reward).collect::<Vec<f32>>()).view([1, l]).to_device(device),
        is_first: flags(|s| s.is_first),
        is_last: flags(|_| false),
        is_terminal: flags(|s| s.is_terminal),
    }
}

/// `Σ_{k=1}^{L−1} γ^{k−1} r_k`: the discounted return from the window's first step.
pub fn discounted_return(window: &[WindowStep], gamma: f64) -> f64 {
    window.iter().skip(1).rev().fold(0.0, |g, s| s.reward as f64 + gamma * g)
}

/// Means of each key over reports (each report weighted once: per-episode means, then the mean).
pub fn mean_losses(reports: &[WmReport]) -> BTreeMap<String, f64> {
    let mut sums: BTreeMap<String, f64> = BTreeMap::new();
    for r in reports {
        for (k, v) in &r.losses {
            *sums.entry(k.clone()).or_default() += v;
        }
    }
    sums.into_iter().map(|(k, v)| (k, v / reports.len().max(1) as f64)).collect()
}

/// The OOD ratio of two mean total losses (`loss/model`): the world model's loss on the
/// evaluation's data over its loss on training batches. None without both, or a zero train loss.
///
/// ```
/// use std::collections::BTreeMap;
/// use learner::ood::ood_ratio;
///
/// let losses = |model: f64| BTreeMap::from([("loss/model".to_owned(), model), ("loss/rew".to_owned(), 0.1)]);
/// assert_eq!(ood_ratio(&losses(0.6), &losses(0.3)), Some(2.0));
/// assert_eq!(ood_ratio(&losses(0.6), &losses(0.0)), None);
/// assert_eq!(ood_ratio(&losses(0.6), &BTreeMap::new()), None);
/// ```
pub fn ood_ratio(eval: &BTreeMap<String, f64>, train: &BTreeMap<String, f64>) -> Option<f64> {
    let (e, t) = (eval.get("loss/model")?, train.get("loss/model")?);
    (*t > 0.0).then(|| e / t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::AgentConfig;
    use crate::nets::{ActSpace, ObsSpace};
    use crate::optim::LaPropConfig;
    use crate::preset::Preset;

    /// Episodes of a 4-vector env whose observation is a smooth function of time: easy to learn,
    /// and a shuffled copy (the same values at other times) is what the model never saw.
    fn episode(seed: u64, len: usize) -> Vec<WindowStep> {
        let mut rng = proto::rng::SplitMix64::new(seed);
        (0..len)
            .map(|t| {
                let x = t as f32 / len as f32;
                let obs = [x, 1.0 - x, (6.0 * x).sin(), 0.5];
                WindowStep {
                    obs: obs.iter().flat_map(|v| v.to_le_bytes()).collect(),
                    action: if t == 0 { vec![] } else { vec![rng.below(2) as f32] },
                    reward: if t + 1 == len { 1.0 } else { 0.0 },
                    is_first: t == 0,
                    is_terminal: t + 1 == len,
                }
            })
            .collect()
    }

    fn stack(batches: Vec<TrainBatch>) -> TrainBatch {
        let cat = |f: &dyn Fn(&TrainBatch) -> Tensor| Tensor::cat(&batches.iter().map(f).collect::<Vec<_>>(), 0);
        TrainBatch {
            image: None,
            vector: Some(cat(&|b| b.vector.as_ref().unwrap().shallow_clone())),
            prev_action: cat(&|b| b.prev_action.shallow_clone()),
            reward: cat(&|b| b.reward.shallow_clone()),
            is_first: cat(&|b| b.is_first.shallow_clone()),
            is_last: cat(&|b| b.is_last.shallow_clone()),
            is_terminal: cat(&|b| b.is_terminal.shallow_clone()),
        }
    }

    /// Hand-built case: a tiny agent trained on these windows scores ≈ 1 on them and clearly
    /// more on the same windows with their observations shuffled in time.
    #[test]
    fn the_ood_ratio_is_about_one_on_training_windows_and_above_one_on_shuffled_observations() {
        {
            let (obs, act) = (ObsSpec::Vector { dim: 4 }, ActionSpec::Discrete { n: 2 });
            let cfg = AgentConfig {
                preset: Preset::by_name("tiny").unwrap(),
                obs: ObsSpace { image: None, vector: Some(4) },
                act: ActSpace::Discrete(2),
                device: Device::Cpu,
                seed: 3,
                explore: None,
            };
            let mut agent = Agent::with_optimizer(cfg, LaPropConfig { lr: 1e-3, warmup: 0, ..Default::default() }).unwrap();
            let windows: Vec<Vec<WindowStep>> = (0..4).map(|e| episode(e, 32)).collect();
            let train = stack(windows.iter().map(|w| window_batch(w, &obs, &act, Device::Cpu)).collect());
            for _ in 0..150 {
                agent.train(&train).unwrap();
            }
            let per_episode =
                |ws: &[Vec<WindowStep>]| -> Vec<WmReport> { ws.iter().map(|w| report(&agent, &window_batch(w, &obs, &act, Device::Cpu)).unwrap()).collect() };
            let train_loss = mean_losses(&[report(&agent, &train).unwrap()]);
            let own = ood_ratio(&mean_losses(&per_episode(&windows)), &train_loss).unwrap();
            let mut rng = proto::rng::SplitMix64::new(11);
            let shuffled: Vec<Vec<WindowStep>> = windows
                .iter()
                .map(|w| {
                    let mut obs: Vec<Vec<u8>> = w.iter().map(|s| s.obs.clone()).collect();
                    for i in (1..obs.len()).rev() {
                        obs.swap(i, rng.below(i + 1));
                    }
                    w.iter().zip(obs).map(|(s, o)| WindowStep { obs: o, ..s.clone() }).collect()
                })
                .collect();
            let novel = ood_ratio(&mean_losses(&per_episode(&shuffled)), &train_loss).unwrap();
            eprintln!("OOD ratio: {own} on the training windows, {novel} on shuffled observations");
            assert!((own - 1.0).abs() < 0.05, "on its own training windows the ratio is {own}");
            assert!(novel > 1.5, "on shuffled observations the ratio is {novel} (own: {own})");
        }
    }

    #[test]
    fn the_discounted_return_starts_after_the_first_step() {
        let mut w = episode(0, 4);
        for (i, s) in w.iter_mut().enumerate() {
            s.reward = i as f32;
        }
        // r_1 + γ r_2 + γ² r_3 = 1 + 0.5·2 + 0.25·3
        assert!((discounted_return(&w, 0.5) - 2.75).abs() < 1e-12);
    }
}
