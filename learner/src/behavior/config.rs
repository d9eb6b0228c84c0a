//! The actor-critic's settings: the critics and the constants of the losses (the equations are
//! in the `behavior` module header).
use crate::preset::Preset;
use crate::returns::NormalizeConfig;

/// Where a critic's reward comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardKind {
    /// The world model's reward head (`r_task`); also trained on replay (repval).
    Task,
    /// An [`IntrinsicReward`](super::IntrinsicReward) such as Plan2Explore's disagreement (`r_disag`).
    Intrinsic,
}

/// One critic of a [`Behavior`](super::Behavior).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CriticConfig {
    /// Name in metrics and checkpoints (`extr`, `expl`).
    pub name: String,
    /// Which reward it predicts the return of.
    pub reward: RewardKind,
    /// β: the weight of its advantage (weights are normalised to sum to 1; 0 drops the critic).
    pub weight: f64,
}

/// The actor-critic's settings; `Default` is the 2024 reference with one task critic.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BehaviorConfig {
    /// Imagination horizon H.
    pub imag_length: i64,
    /// Effective horizon of the discount `1 − 1/horizon`.
    pub horizon: f64,
    /// The continue head carries the discount (then the imagined `d` is 1).
    pub contdisc: bool,
    /// λ of the λ-return.
    pub lam: f64,
    /// Entropy bonus scale η.
    pub actent: f64,
    /// Weight of the critic's pull toward its slow copy.
    pub slowreg: f64,
    /// Bootstrap the returns from the slow critic instead of the critic (reference: false).
    pub slowtar: bool,
    /// Uniform mixture of the categorical policy: the paper's 1%. (The 2024 code's
    /// `categorical` head never applies its `unimix` setting; only its `onehot` output does.)
    pub unimix: f64,
    /// Lower bound of the continuous policy's σ.
    pub minstd: f64,
    /// Upper bound of the continuous policy's σ.
    pub maxstd: f64,
    /// Init scale of the policy's output layers.
    pub outscale: f64,
    /// Slow critic EMA rate τ.
    pub slow_rate: f64,
    /// Slow critic moves on every `slow_every`-th update.
    pub slow_every: i64,
    /// Scale of L_policy.
    pub policy_scale: f64,
    /// Scale of L_value.
    pub value_scale: f64,
    /// Scale of L_repval.
    pub repval_scale: f64,
    /// Whether the replay value loss runs at all.
    pub repval: bool,
    /// The return normaliser of each critic.
    pub retnorm: NormalizeConfig,
    /// The value-target normaliser of each critic.
    pub valnorm: NormalizeConfig,
    /// The advantage normaliser of each critic.
    pub advnorm: NormalizeConfig,
    /// The critics.
    pub critics: Vec<CriticConfig>,
}

impl Default for BehaviorConfig {
    fn default() -> Self {
        BehaviorConfig {
            imag_length: 15,
            horizon: 333.0,
            contdisc: true,
            lam: 0.95,
            actent: 3e-4,
            slowreg: 1.0,
            slowtar: false,
            unimix: 0.01,
            minstd: 0.1,
            maxstd: 1.0,
            outscale: 0.01,
            slow_rate: 0.02,
            slow_every: 1,
            policy_scale: 1.0,
            value_scale: 1.0,
            repval_scale: 0.3,
            repval: true,
            retnorm: NormalizeConfig::retnorm(),
            valnorm: NormalizeConfig::valnorm(),
            advnorm: NormalizeConfig::advnorm(),
            critics: vec![CriticConfig { name: "extr".into(), reward: RewardKind::Task, weight: 1.0 }],
        }
    }
}

impl BehaviorConfig {
    /// The defaults with the horizon, discount mode and loss scales of `preset`.
    pub fn from_preset(preset: &Preset) -> Self {
        BehaviorConfig {
            imag_length: preset.imag_length,
            horizon: preset.horizon,
            contdisc: preset.contdisc,
            policy_scale: preset.scales.policy,
            value_scale: preset.scales.value,
            repval_scale: preset.scales.repval,
            ..BehaviorConfig::default()
        }
    }

    /// Plan2Explore's exploration behaviour (paper eq. 1): critics `extr` (β = w_task) and
    /// `expl` (β = w_expl), weights normalised to sum to 1; a zero weight drops its critic.
    pub fn exploration(mut self, w_task: f64, w_expl: f64) -> Self {
        assert!(w_task >= 0.0 && w_expl >= 0.0 && w_task + w_expl > 0.0, "exploration weights must be ≥ 0 with a positive sum, got {w_task}, {w_expl}");
        let total = w_task + w_expl;
        self.critics = [("extr", RewardKind::Task, w_task), ("expl", RewardKind::Intrinsic, w_expl)]
            .into_iter()
            .filter(|(_, _, w)| *w > 0.0)
            .map(|(n, r, w)| CriticConfig { name: n.into(), reward: r, weight: w / total })
            .collect();
        self
    }
}
