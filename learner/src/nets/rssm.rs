//! Recurrent state-space model, as the reference's `rssm.RSSM` (DreamerV3, section 2).
//!
//! State: `deter h [.., D]`, `stoch z [.., S, K]` (S one-hot categoricals of K classes), and the
//! raw `logits [.., S, K]` z was drawn from. With `g` blocks, one step is
//! - core (block GRU): `a ← a / max(1, |a|)`; `x_j = silu(norm(W_j · in_j))` for
//!   `in = (h, z flat, a)`; per block `k`: `u_k = [h_k, x_0, x_1, x_2]`;
//!   `u = silu(norm(BlockLinear(u)))` (`dyn_layers` times); `r, c, z̃ = split₃(BlockLinear(u))`
//!   per block; `r = σ(r)`, `c = tanh(r ⊙ c)`, `z̃ = σ(z̃ − 1)`; `h' = z̃ ⊙ c + (1 − z̃) ⊙ h`.
//! - prior `p(z | h)`: `img_layers` × (Linear → norm → silu) on `h'`, then Linear → `[.., S, K]`.
//! - posterior `q(z | h, e)`: `obs_layers` × (…) on `[h', e]`, then Linear → `[.., S, K]`.
//! - both distributions mix 1% uniform: `p = 0.99 · softmax(l) + 0.01 / K`; samples are one-hot
//!   with straight-through gradients.
//! - where `is_first`, the previous state and action are zeroed (the initial state) first.
//! - KL losses, summed over the S groups then clipped by free nats (1.0):
//!   `dyn = max(1, KL(sg(q) ‖ p))`, `rep = max(1, KL(q ‖ sg(p)))`; the caller scales them.
use super::linear::{BlockLinear, Linear};
use super::math::{categorical_entropy, categorical_kl, onehot_mode, onehot_straight_through, unimix_probs};
use super::norm::RmsNorm;
use crate::preset::Preset;
use tch::{nn, Device, Kind, Tensor};

/// One (batch of) RSSM state(s); every field shares the leading dims `[..]`.
#[derive(Debug)]
pub struct RssmState {
    /// Deterministic GRU state `[.., D]`.
    pub deter: Tensor,
    /// Stochastic state `[.., S, K]`, one-hot samples carrying straight-through gradients.
    pub stoch: Tensor,
    /// Raw logits `[.., S, K]` of the distribution `stoch` came from (before unimix).
    pub logits: Tensor,
}

impl RssmState {
    /// The same tensors, without gradient history.
    pub fn detach(&self) -> RssmState {
        RssmState { deter: self.deter.detach(), stoch: self.stoch.detach(), logits: self.logits.detach() }
    }

    /// Another handle on the same tensors.
    pub fn shallow_clone(&self) -> RssmState {
        RssmState { deter: self.deter.shallow_clone(), stoch: self.stoch.shallow_clone(), logits: self.logits.shallow_clone() }
    }

    /// Stacks states along a new axis `dim` (e.g. `[B] × T → [B, T]` with `dim = 1`).
    pub fn stack(states: &[RssmState], dim: i64) -> RssmState {
        let pick = |f: fn(&RssmState) -> &Tensor| Tensor::stack(&states.iter().map(f).collect::<Vec<_>>(), dim);
        RssmState { deter: pick(|s| &s.deter), stoch: pick(|s| &s.stoch), logits: pick(|s| &s.logits) }
    }

    /// Concatenates states along an existing axis `dim`.
    pub fn cat(states: &[RssmState], dim: i64) -> RssmState {
        let pick = |f: fn(&RssmState) -> &Tensor| Tensor::cat(&states.iter().map(f).collect::<Vec<_>>(), dim);
        RssmState { deter: pick(|s| &s.deter), stoch: pick(|s| &s.stoch), logits: pick(|s| &s.logits) }
    }

    /// The states at `index` of leading axis `dim` (e.g. time step `t` of `[B, T]`).
    pub fn select(&self, dim: i64, index: i64) -> RssmState {
        RssmState { deter: self.deter.select(dim, index), stoch: self.stoch.select(dim, index), logits: self.logits.select(dim, index) }
    }

    /// `len` states from `start` along leading axis `dim`.
    pub fn narrow(&self, dim: i64, start: i64, len: i64) -> RssmState {
        RssmState { deter: self.deter.narrow(dim, start, len), stoch: self.stoch.narrow(dim, start, len), logits: self.logits.narrow(dim, start, len) }
    }

    /// Merges the two leading axes, `[B, T, ..] → [B·T, ..]` (imagination starts).
    pub fn flatten_batch(&self) -> RssmState {
        let f = |t: &Tensor| t.flatten(0, 1);
        RssmState { deter: f(&self.deter), stoch: f(&self.stoch), logits: f(&self.logits) }
    }
}

/// The RSSM's layers and sizes.
#[derive(Debug)]
pub struct Rssm {
    /// Deterministic width `D`.
    pub deter: i64,
    /// Stochastic groups `S`.
    pub stoch: i64,
    /// Classes per group `K`.
    pub classes: i64,
    /// GRU blocks `g`.
    pub blocks: i64,
    /// Uniform mixture on prior and posterior.
    pub unimix: f64,
    /// Free nats of each KL term.
    pub free_nats: f64,
    /// Action width `A`.
    pub action: i64,
    /// Embedding width `E`.
    pub embed: i64,
    /// Where the initial state lives.
    pub device: Device,
    /// Actions are one-hot (a discrete action space), so the core's bound `a / max(1, |a|)` is
    /// the identity and is skipped; the world model sets it.
    pub one_hot_actions: bool,
    /// Input layers on deter, stoch and action, each with its norm.
    pub dynin: Vec<(Linear, RmsNorm)>,
    /// Block-linear hidden layers before the gates.
    pub dynhid: Vec<(BlockLinear, RmsNorm)>,
    /// The gates, block-linear `→ 3D`.
    pub dyngru: BlockLinear,
    /// Posterior hidden layers.
    pub obs: Vec<(Linear, RmsNorm)>,
    /// Posterior logits.
    pub obslogit: Linear,
    /// Prior hidden layers.
    pub prior: Vec<(Linear, RmsNorm)>,
    /// Prior logits.
    pub priorlogit: Linear,
}

fn stack_layers(path: &nn::Path, name: &str, input: i64, units: i64, layers: usize) -> Vec<(Linear, RmsNorm)> {
    let mut width = input;
    (0..layers)
        .map(|i| {
            let l = Linear::new(path / format!("{name}{i}"), width, units, 1.0, true);
            let n = RmsNorm::new(path / format!("{name}{i}norm"), units);
            width = units;
            (l, n)
        })
        .collect()
}

fn run_layers(layers: &[(Linear, RmsNorm)], x: &Tensor) -> Tensor {
    let mut x = x.shallow_clone();
    for (l, n) in layers {
        x = n.forward_silu(&l.forward(&x));
    }
    x
}

impl Rssm {
    /// An RSSM of `preset`'s sizes for actions of width `action` and embeddings of width `embed`.
    pub fn new(path: nn::Path, preset: &Preset, action: i64, embed: i64) -> Rssm {
        let (d, h, g) = (preset.deter, preset.hidden, preset.blocks);
        assert!(d % g == 0, "Rssm: deter {d} must divide by blocks {g}");
        let sk = preset.stoch * preset.classes;
        let dynin = [(d, "dynin0"), (sk, "dynin1"), (action, "dynin2")]
            .into_iter()
            .map(|(input, name)| (Linear::new(&path / name, input, h, 1.0, true), RmsNorm::new(&path / format!("{name}norm"), h)))
            .collect();
        let dynhid = (0..preset.dyn_layers)
            .map(|i| {
                let input = if i == 0 { d + 3 * h * g } else { d };
                (BlockLinear::new(&path / format!("dynhid{i}"), input, d, g, 1.0), RmsNorm::new(&path / format!("dynhid{i}norm"), d))
            })
            .collect::<Vec<_>>();
        let gru_in = if dynhid.is_empty() { d + 3 * h * g } else { d };
        let dyngru = BlockLinear::new(&path / "dyngru", gru_in, 3 * d, g, 1.0);
        let obs = stack_layers(&path, "obs", d + embed, h, preset.obs_layers);
        let obslogit = Linear::new(&path / "obslogit", if obs.is_empty() { d + embed } else { h }, sk, 1.0, true);
        let prior = stack_layers(&path, "prior", d, h, preset.img_layers);
        let priorlogit = Linear::new(&path / "priorlogit", if prior.is_empty() { d } else { h }, sk, 1.0, true);
        Rssm {
            deter: d,
            stoch: preset.stoch,
            classes: preset.classes,
            blocks: g,
            unimix: preset.unimix,
            free_nats: preset.free_nats,
            action,
            embed,
            device: path.device(),
            one_hot_actions: false,
            dynin,
            dynhid,
            dyngru,
            obs,
            obslogit,
            prior,
            priorlogit,
        }
    }

    /// The all-zero initial state for `batch` sequences: deter `[batch, D]`, stoch and logits
    /// `[batch, S, K]`.
    pub fn initial(&self, batch: i64) -> RssmState {
        let opts = (Kind::Float, self.device);
        RssmState {
            deter: Tensor::zeros([batch, self.deter], opts),
            stoch: Tensor::zeros([batch, self.stoch, self.classes], opts),
            logits: Tensor::zeros([batch, self.stoch, self.classes], opts),
        }
    }

    /// Width of [`Rssm::feat`], `D + S·K`.
    pub fn feat_dim(&self) -> i64 {
        self.deter + self.stoch * self.classes
    }

    /// The model state fed to the heads: `[deter, stoch flat]`, `[.., D + S·K]`.
    pub fn feat(&self, state: &RssmState) -> Tensor {
        Tensor::cat(&[state.deter.shallow_clone(), state.stoch.flatten(-2, -1)], -1)
    }

    /// The block GRU: next deter `[N, D]` from deter `[N, D]`, stoch `[N, S, K]`, action `[N, A]`.
    pub fn core(&self, deter: &Tensor, stoch: &Tensor, action: &Tensor) -> Tensor {
        self.core_bounded(deter, stoch, &self.bound_action(action))
    }

    /// `a / max(1, |a|)` elementwise, the core's action bound; the identity (skipped) for
    /// one-hot actions (`one_hot_actions`: every entry is 0 or 1).
    pub fn bound_action(&self, action: &Tensor) -> Tensor {
        if self.one_hot_actions {
            return action.shallow_clone();
        }
        action / action.abs().clamp_min(1.0).detach()
    }

    /// [`Rssm::core`] for an action already bounded by [`Rssm::bound_action`].
    fn core_bounded(&self, deter: &Tensor, stoch: &Tensor, action: &Tensor) -> Tensor {
        let n = deter.size()[0];
        let (d, g) = (self.deter, self.blocks);
        let inputs = [deter.shallow_clone(), stoch.reshape([n, -1]), action.shallow_clone()];
        let xs: Vec<Tensor> = self.dynin.iter().zip(&inputs).map(|((l, norm), x)| norm.forward_silu(&l.forward(x))).collect();
        // Block k's input is [h_k, x], x the same for every block: the first block layer takes
        // the two parts apart (BlockLinear::forward_shared) instead of g copies of x.
        let (own, shared) = (deter.view([n, g, d / g]), Tensor::cat(&xs, -1));
        let gates = match self.dynhid.split_first() {
            Some(((first, norm), rest)) => {
                let x = norm.forward_silu(&first.forward_shared(&own, &shared));
                self.dyngru.forward(&rest.iter().fold(x, |x, (l, norm)| norm.forward_silu(&l.forward(&x))))
            }
            None => self.dyngru.forward_shared(&own, &shared),
        };
        self.gru_update(&gates, deter)
    }

    /// `h' = z̃ ⊙ c + (1 − z̃) ⊙ h` from the gate pre-activations `[N, 3D]` (module header).
    fn gru_update(&self, gates: &Tensor, deter: &Tensor) -> Tensor {
        let n = deter.size()[0];
        let (d, g) = (self.deter, self.blocks);
        // The gates as strided views `[N, g, D/g]` of the block outputs (no copies); deter seen
        // the same way, so the update stays elementwise and is flattened once at the end.
        let gates = gates.view([n, g, 3, d / g]);
        let reset = gates.select(2, 0).sigmoid();
        let cand = (reset * gates.select(2, 1)).tanh();
        let update = (gates.select(2, 2) - 1.0).sigmoid();
        let next: Tensor = &update * cand + (1.0 - &update) * deter.view([n, g, d / g]);
        next.reshape([n, d])
    }

    /// Prior logits `[.., S, K]` from deter `[.., D]`.
    pub fn prior_logits(&self, deter: &Tensor) -> Tensor {
        let l = self.priorlogit.forward(&run_layers(&self.prior, deter));
        self.group(&l)
    }

    /// Posterior logits `[.., S, K]` from deter `[.., D]` and embedding `[.., E]`.
    pub fn post_logits(&self, deter: &Tensor, embed: &Tensor) -> Tensor {
        let x = Tensor::cat(&[deter.shallow_clone(), embed.shallow_clone()], -1);
        let l = self.obslogit.forward(&run_layers(&self.obs, &x));
        self.group(&l)
    }

    fn group(&self, flat: &Tensor) -> Tensor {
        let mut size = flat.size();
        size.pop();
        size.extend([self.stoch, self.classes]);
        flat.reshape(size.as_slice())
    }

    /// A straight-through one-hot sample `[.., S, K]` of the unimix distribution of `logits`.
    pub fn sample(&self, logits: &Tensor) -> Tensor {
        onehot_straight_through(&unimix_probs(logits, self.unimix))
    }

    /// The most likely class per group, one-hot `[.., S, K]` (straight-through gradients).
    pub fn mode(&self, logits: &Tensor) -> Tensor {
        onehot_mode(&unimix_probs(logits, self.unimix))
    }

    /// Entropy of the unimix distribution of `logits [.., S, K]`, summed over groups: `[..]`.
    pub fn entropy(&self, logits: &Tensor) -> Tensor {
        categorical_entropy(logits, self.unimix).sum_dim_intlist(-1, false, Kind::Float)
    }

    /// One imagined step: the prior state after taking `action [N, A]` in `state [N]`.
    pub fn img_step(&self, state: &RssmState, action: &Tensor) -> RssmState {
        self.check_action(action, state.deter.size()[0]);
        let deter = self.core(&state.deter, &state.stoch, action);
        let logits = self.prior_logits(&deter);
        let stoch = self.sample(&logits);
        RssmState { deter, stoch, logits }
    }

    /// One observed step: `(posterior, prior)` `[N]` after `action [N, A]` led to an observation
    /// embedded as `embed [N, E]`; where `is_first [N]` the state and action are reset first.
    pub fn obs_step(&self, state: &RssmState, action: &Tensor, embed: &Tensor, is_first: &Tensor) -> (RssmState, RssmState) {
        let deter = self.observe_deter(state, action, is_first);
        let post_logits = self.post_logits(&deter, embed);
        let prior_logits = self.prior_logits(&deter);
        let post = RssmState { deter: deter.shallow_clone(), stoch: self.sample(&post_logits), logits: post_logits };
        let prior = RssmState { deter, stoch: self.sample(&prior_logits), logits: prior_logits };
        (post, prior)
    }

    fn observe_deter(&self, state: &RssmState, action: &Tensor, is_first: &Tensor) -> Tensor {
        let n = state.deter.size()[0];
        self.check_action(action, n);
        assert_eq!(is_first.size(), vec![n], "Rssm: expected is_first [{n}]");
        self.observe_deter_kept(state, &self.bound_action(action), &keep_mask(is_first))
    }

    /// The next deter from `state`, a bounded `action [N, A]` and `keep [N]` (0 where the step
    /// is first, so state and action are zeroed; the bound of a zero is zero).
    fn observe_deter_kept(&self, state: &RssmState, action: &Tensor, keep: &Tensor) -> Tensor {
        let n = state.deter.size()[0];
        let deter = &state.deter * keep.view([n, 1]);
        let stoch = &state.stoch * keep.view([n, 1, 1]);
        let action = action * keep.view([n, 1]);
        self.core_bounded(&deter, &stoch, &action)
    }

    fn check_action(&self, action: &Tensor, n: i64) {
        assert_eq!(action.size(), vec![n, self.action], "Rssm: expected action [{n}, {}]", self.action);
    }

    /// Filters a sequence from `start [B]`: `actions [B, T, A]` (the action that led to each
    /// step), `embeds [B, T, E]`, `is_first [B, T]`; returns `(posterior, prior)` `[B, T]`.
    pub fn observe(&self, start: &RssmState, actions: &Tensor, embeds: &Tensor, is_first: &Tensor) -> (RssmState, RssmState) {
        let (b, t) = (start.deter.size()[0], actions.size()[1]);
        assert_eq!(actions.size(), vec![b, t, self.action], "Rssm::observe: expected actions [{b}, {t}, {}]", self.action);
        assert_eq!(embeds.size(), vec![b, t, self.embed], "Rssm::observe: expected embeds [{b}, {t}, {}]", self.embed);
        assert_eq!(is_first.size(), vec![b, t], "Rssm::observe: expected is_first [{b}, {t}]");
        let mut state = start.shallow_clone();
        let mut posts = Vec::with_capacity(t as usize);
        // Elementwise, so bounded and masked once for the whole sequence.
        let (actions, keep) = (self.bound_action(actions), keep_mask(is_first));
        for i in 0..t {
            let deter = self.observe_deter_kept(&state, &actions.select(1, i), &keep.select(1, i));
            let logits = self.post_logits(&deter, &embeds.select(1, i));
            state = RssmState { deter, stoch: self.sample(&logits), logits };
            posts.push(state.shallow_clone());
        }
        let post = RssmState::stack(&posts, 1);
        // The prior needs only deter, so it runs once over all steps.
        let prior_logits = self.prior_logits(&post.deter);
        let prior = RssmState { deter: post.deter.shallow_clone(), stoch: self.sample(&prior_logits), logits: prior_logits };
        (post, prior)
    }

    /// Rolls the prior forward `horizon` steps from `start [N]`, asking `policy` for each action
    /// (it sees the state without gradient history). Returns the imagined states `[N, H]`
    /// (excluding `start`) and the actions `[N, H, A]` that led to them.
    pub fn imagine(&self, start: &RssmState, horizon: i64, mut policy: impl FnMut(&RssmState) -> Tensor) -> (RssmState, Tensor) {
        let mut state = start.shallow_clone();
        let mut states = Vec::with_capacity(horizon as usize);
        let mut actions = Vec::with_capacity(horizon as usize);
        for _ in 0..horizon {
            let action = policy(&state.detach());
            state = self.img_step(&state, &action);
            states.push(state.shallow_clone());
            actions.push(action);
        }
        (RssmState::stack(&states, 1), Tensor::stack(&actions, 1))
    }

    /// `(dyn, rep)` KL losses `[..]` of posterior and prior logits `[.., S, K]`, summed over groups
    /// and clipped below at the free nats: `max(f, KL(sg(q) ‖ p))`, `max(f, KL(q ‖ sg(p)))`.
    pub fn kl_loss(&self, post_logits: &Tensor, prior_logits: &Tensor) -> (Tensor, Tensor) {
        kl_loss(post_logits, prior_logits, self.unimix, self.free_nats)
    }
}

/// `1 − is_first` as f32: the factor that zeroes the state and action of a first step.
fn keep_mask(is_first: &Tensor) -> Tensor {
    1.0 - is_first.to_kind(Kind::Float)
}

/// `(dyn, rep)` = `(max(f, Σ_s KL(sg(q_s) ‖ p_s)), max(f, Σ_s KL(q_s ‖ sg(p_s))))` for posterior and
/// prior logits `[.., S, K]` under `unimix`; `[..]` each.
pub fn kl_loss(post_logits: &Tensor, prior_logits: &Tensor, unimix: f64, free_nats: f64) -> (Tensor, Tensor) {
    let sum = |t: Tensor| t.sum_dim_intlist(-1, false, Kind::Float);
    let dyn_ = sum(categorical_kl(&post_logits.detach(), prior_logits, unimix));
    let rep = sum(categorical_kl(post_logits, &prior_logits.detach(), unimix));
    (dyn_.clamp_min(free_nats), rep.clamp_min(free_nats))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(action: i64, embed: i64) -> (nn::VarStore, Rssm) {
        let vs = nn::VarStore::new(Device::Cpu);
        let rssm = Rssm::new(vs.root() / "rssm", &Preset::tiny(), action, embed);
        (vs, rssm)
    }

    #[test]
    fn kl_is_summed_over_groups_and_clipped_at_one_free_nat() {
        // Without unimix, one group with p = [0.9, 0.1] against q = [0.5, 0.5]:
        //   KL = 0.9 ln 1.8 + 0.1 ln 0.2 = 0.368064. Two such groups sum to 0.736128 < 1 → 1.
        // Four groups sum to 1.472256 > 1 → kept.
        let one = 0.9f64 * 1.8f64.ln() + 0.1 * 0.2f64.ln();
        let post = |groups: i64| Tensor::from_slice(&[9f32.ln(), 0.0]).repeat([groups, 1]);
        let prior = |groups: i64| Tensor::zeros([groups, 2], (Kind::Float, Device::Cpu));
        for (groups, want) in [(2, 1.0), (4, 4.0 * one)] {
            let (d, r) = kl_loss(&post(groups), &prior(groups), 0.0, 1.0);
            assert!((d.double_value(&[]) - want).abs() < 1e-5, "groups {groups}: dyn {d:?}");
            assert!((r.double_value(&[]) - want).abs() < 1e-5, "groups {groups}: rep {r:?}");
        }
        // With 1% unimix the same four groups: p = [0.896, 0.104] (= 0.99·[0.9, 0.1] + 0.005),
        //   KL per group = 0.896 ln(1.792) + 0.104 ln(0.208) = 0.359363; × 4 = 1.437453.
        let mixed = 0.896f64 * 1.792f64.ln() + 0.104 * 0.208f64.ln();
        let (d, _) = kl_loss(&post(4), &prior(4), 0.01, 1.0);
        assert!((d.double_value(&[]) - 4.0 * mixed).abs() < 1e-5, "{d:?}");
    }

    #[test]
    fn dyn_trains_only_the_prior_and_rep_only_the_posterior() {
        let post = Tensor::from_slice(&[1.0f32, -1.0, 0.5, 2.0]).view([2, 2]).set_requires_grad(true);
        let prior = Tensor::zeros([2, 2], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let (d, r) = kl_loss(&post, &prior, 0.01, 0.0);
        let g = Tensor::run_backward(&[d], &[&post, &prior], true, true);
        assert!(!g[0].defined() || g[0].abs().sum(Kind::Float).double_value(&[]) == 0.0);
        assert!(g[1].abs().sum(Kind::Float).double_value(&[]) > 0.0);
        let g = Tensor::run_backward(&[r], &[&post, &prior], true, true);
        assert!(g[0].abs().sum(Kind::Float).double_value(&[]) > 0.0);
        assert!(!g[1].defined() || g[1].abs().sum(Kind::Float).double_value(&[]) == 0.0);
    }

    #[test]
    fn steps_and_sequences_have_the_documented_shapes() {
        tch::manual_seed(0);
        let (_vs, rssm) = tiny(3, 10);
        let p = Preset::tiny();
        let s0 = rssm.initial(5);
        let a = Tensor::randn([5, 3], (Kind::Float, Device::Cpu));
        let prior = rssm.img_step(&s0, &a);
        assert_eq!(prior.deter.size(), vec![5, p.deter]);
        assert_eq!(prior.stoch.size(), vec![5, p.stoch, p.classes]);
        assert_eq!(rssm.feat(&prior).size(), vec![5, p.deter + p.stoch * p.classes]);
        let e = Tensor::randn([5, 10], (Kind::Float, Device::Cpu));
        let first = Tensor::from_slice(&[true, false, false, true, false]);
        let (post, prior) = rssm.obs_step(&prior, &a, &e, &first);
        assert_eq!(post.logits.size(), vec![5, p.stoch, p.classes]);
        assert_eq!(prior.deter.size(), post.deter.size());
        let (post, prior) = rssm.observe(
            &rssm.initial(2),
            &Tensor::randn([2, 7, 3], (Kind::Float, Device::Cpu)),
            &Tensor::randn([2, 7, 10], (Kind::Float, Device::Cpu)),
            &Tensor::zeros([2, 7], (Kind::Bool, Device::Cpu)),
        );
        assert_eq!(post.stoch.size(), vec![2, 7, p.stoch, p.classes]);
        assert_eq!(prior.logits.size(), vec![2, 7, p.stoch, p.classes]);
        let (imag, acts) = rssm.imagine(&post.flatten_batch(), 4, |s| s.deter.narrow(-1, 0, 3).tanh());
        assert_eq!(imag.deter.size(), vec![14, 4, p.deter]);
        assert_eq!(acts.size(), vec![14, 4, 3]);
    }

    #[test]
    fn is_first_resets_the_state_and_the_action() {
        // A step from any state with any action, flagged is_first, equals a step from the zero
        // state with a zero action: the core is deterministic, so deter must match exactly.
        tch::manual_seed(3);
        let (_vs, rssm) = tiny(2, 6);
        let opts = (Kind::Float, Device::Cpu);
        let busy =
            RssmState { deter: Tensor::randn([1, 64], opts), stoch: rssm.sample(&Tensor::randn([1, 8, 4], opts)), logits: Tensor::zeros([1, 8, 4], opts) };
        let e = Tensor::randn([1, 6], opts);
        let (a, _) = rssm.obs_step(&busy, &Tensor::ones([1, 2], opts), &e, &Tensor::from_slice(&[true]));
        let (b, _) = rssm.obs_step(&rssm.initial(1), &Tensor::zeros([1, 2], opts), &e, &Tensor::from_slice(&[false]));
        assert_eq!((&a.deter - &b.deter).abs().max().double_value(&[]), 0.0);
        assert_eq!((&a.logits - &b.logits).abs().max().double_value(&[]), 0.0);
        let (c, _) = rssm.obs_step(&busy, &Tensor::ones([1, 2], opts), &e, &Tensor::from_slice(&[false]));
        assert!((&a.deter - &c.deter).abs().max().double_value(&[]) > 0.0);
    }

    #[test]
    fn the_core_equals_the_form_it_replaced_and_one_hot_actions_skip_only_an_identity() {
        // The form before: the action bounded inside, the block input concatenated (x repeated
        // for every block), each gate copied out to [N, D]. Equal within rounding (the first
        // block layer sums its two parts apart); the skipped bound changes no bit.
        tch::manual_seed(8);
        let (_vs, mut rssm) = tiny(3, 6);
        let opts = (Kind::Float, Device::Cpu);
        let n = 5;
        let deter = Tensor::randn([n, 64], opts);
        let stoch = rssm.sample(&Tensor::randn([n, 8, 4], opts));
        let before = |action: &Tensor| {
            let (d, g) = (rssm.deter, rssm.blocks);
            let action = action / action.abs().clamp_min(1.0).detach();
            let inputs = [deter.shallow_clone(), stoch.reshape([n, -1]), action];
            let xs: Vec<Tensor> = rssm.dynin.iter().zip(&inputs).map(|((l, norm), x)| norm.forward_silu(&l.forward(x))).collect();
            let x = Tensor::cat(&xs, -1).unsqueeze(1).expand([n, g, -1], false);
            let mut x = Tensor::cat(&[deter.view([n, g, d / g]), x], -1).reshape([n, -1]);
            for (l, norm) in &rssm.dynhid {
                x = norm.forward_silu(&l.forward(&x));
            }
            let gates = rssm.dyngru.forward(&x).view([n, g, 3, d / g]);
            let reset = gates.select(2, 0).reshape([n, d]).sigmoid();
            let cand = (reset * gates.select(2, 1).reshape([n, d])).tanh();
            let update = (gates.select(2, 2).reshape([n, d]) - 1.0).sigmoid();
            &update * cand + (1.0 - &update) * &deter
        };
        let same = |a: &Tensor, b: &Tensor| assert!(a.equal(b), "max difference {}", (a - b).abs().max().double_value(&[]));
        let close = |a: &Tensor, b: &Tensor| assert!((a - b).abs().max().double_value(&[]) < 1e-6, "max difference {}", (a - b).abs().max().double_value(&[]));
        // Continuous actions, some beyond the bound.
        let wide = Tensor::randn([n, 3], opts) * 2.0;
        close(&rssm.core(&deter, &stoch, &wide), &before(&wide));
        // One-hot actions (and a zero row, as after is_first): the skipped bound changes nothing.
        let onehot = Tensor::from_slice(&[1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]).view([n, 3]);
        let bounded = rssm.core(&deter, &stoch, &onehot);
        rssm.one_hot_actions = true;
        same(&rssm.core(&deter, &stoch, &onehot), &bounded);
        close(&bounded, &before(&onehot));
    }
}
