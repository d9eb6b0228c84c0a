//! Model-size presets as named overlays on the reference defaults (`dreamerv3/configs.yaml`).
//!
//! | preset  | deter | hidden | stoch × classes | depth | units |
//! |---------|-------|--------|-----------------|-------|-------|
//! | tiny    | 64    | 32     | 8 × 4           | 4     | 32    |
//! | size1m  | 512   | 64     | 32 × 4          | 4     | 64    |
//! | size12m | 2048  | 256    | 32 × 16         | 16    | 256   |
//!
//! `tiny` is ours (tests and smoke runs); the other two are the reference's overlays. Every
//! other field keeps the reference default in all presets.
use serde::Serialize;

/// The loss weights of DreamerV3 (`agent.loss_scales`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LossScales {
    /// Reconstruction (each decoded observation key).
    pub rec: f64,
    /// Reward prediction.
    pub rew: f64,
    /// Continuation prediction.
    pub con: f64,
    /// Dynamics KL `KL(sg(post) ‖ prior)`.
    pub dyn_: f64,
    /// Representation KL `KL(post ‖ sg(prior))`.
    pub rep: f64,
    /// Actor loss on imagined trajectories.
    pub policy: f64,
    /// Critic loss on imagined trajectories.
    pub value: f64,
    /// Critic loss on replayed trajectories.
    pub repval: f64,
}

impl Default for LossScales {
    fn default() -> Self {
        LossScales { rec: 1.0, rew: 1.0, con: 1.0, dyn_: 1.0, rep: 0.1, policy: 1.0, value: 1.0, repval: 0.3 }
    }
}

/// Network sizes and the world-model constants they go with.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Preset {
    /// The preset's name, as `by_name` takes it.
    pub name: String,
    /// GRU state width (`rssm.deter`).
    pub deter: i64,
    /// Width of the RSSM's input/prior/posterior layers (`rssm.hidden`).
    pub hidden: i64,
    /// Number of categorical latents (`rssm.stoch`).
    pub stoch: i64,
    /// Classes per categorical latent (`rssm.classes`).
    pub classes: i64,
    /// Blocks of the block-diagonal GRU (`rssm.blocks`); must divide `deter`.
    pub blocks: i64,
    /// Uniform mixture on the prior and posterior categoricals (`rssm.unimix`).
    pub unimix: f64,
    /// Free nats clipping each KL term from below (`rssm.free_nats`).
    pub free_nats: f64,
    /// Hidden layers of the prior (`rssm.imglayers`).
    pub img_layers: usize,
    /// Hidden layers of the posterior (`rssm.obslayers`).
    pub obs_layers: usize,
    /// Block-linear hidden layers before the GRU gates (`rssm.dynlayers`).
    pub dyn_layers: usize,
    /// CNN base channels; stage `i` has `depth · mults[i]` channels (`enc/dec.depth`).
    pub depth: i64,
    /// Channel multipliers of the CNN stages (`enc/dec.mults`).
    pub mults: Vec<i64>,
    /// CNN kernel size (`enc/dec.kernel`).
    pub kernel: i64,
    /// Width of every MLP (`.*.units`).
    pub units: i64,
    /// MLP layers of the vector encoder (`enc.layers`).
    pub enc_layers: usize,
    /// MLP layers of the vector decoder (`dec.layers`).
    pub dec_layers: usize,
    /// Blocks of the decoder's deter → image-grid map (`dec.bspace`).
    pub dec_bspace: i64,
    /// MLP layers of the reward head (`rewhead.layers`).
    pub rew_layers: usize,
    /// MLP layers of the continue head (`conhead.layers`).
    pub con_layers: usize,
    /// MLP layers of the actor (`policy.layers`).
    pub policy_layers: usize,
    /// MLP layers of the critic (`value.layers`).
    pub value_layers: usize,
    /// Two-hot bins of the reward and value heads (`rewhead/value.bins`).
    pub bins: i64,
    /// Imagination horizon (`imag_length`).
    pub imag_length: i64,
    /// Effective horizon `H` of the discount `1 − 1/H` (`horizon`).
    pub horizon: f64,
    /// Whether the discount is folded into the continue target, `(1 − terminal)(1 − 1/H)`,
    /// so the imagined discount is the predicted continuation itself (`contdisc`).
    pub contdisc: bool,
    /// Loss weights.
    pub scales: LossScales,
}

/// The names `Preset::by_name` accepts.
pub const PRESET_NAMES: &[&str] = &["tiny", "size1m", "size12m"];

impl Preset {
    fn base(name: &str, deter: i64, hidden: i64, stoch: i64, classes: i64, depth: i64, units: i64) -> Preset {
        Preset {
            name: name.to_owned(),
            deter,
            hidden,
            stoch,
            classes,
            blocks: 8,
            unimix: 0.01,
            free_nats: 1.0,
            img_layers: 2,
            obs_layers: 1,
            dyn_layers: 1,
            depth,
            mults: vec![2, 3, 4, 4],
            kernel: 5,
            units,
            enc_layers: 3,
            dec_layers: 3,
            dec_bspace: 8,
            rew_layers: 1,
            con_layers: 1,
            policy_layers: 3,
            value_layers: 3,
            bins: 255,
            imag_length: 15,
            horizon: 333.0,
            contdisc: true,
            scales: LossScales::default(),
        }
    }

    /// Ours, for tests: a train step on 16×64 runs in well under a second on 2 CPU cores.
    pub fn tiny() -> Preset {
        Preset::base("tiny", 64, 32, 8, 4, 4, 32)
    }

    /// The reference's `size1m`.
    pub fn size1m() -> Preset {
        Preset::base("size1m", 512, 64, 32, 4, 4, 64)
    }

    /// The reference's `size12m`.
    pub fn size12m() -> Preset {
        Preset::base("size12m", 2048, 256, 32, 16, 16, 256)
    }

    /// The preset called `name`; the error lists the valid names.
    pub fn by_name(name: &str) -> Result<Preset, String> {
        match name {
            "tiny" => Ok(Preset::tiny()),
            "size1m" => Ok(Preset::size1m()),
            "size12m" => Ok(Preset::size12m()),
            _ => Err(format!("unknown model preset {name:?}: use one of {}", PRESET_NAMES.join(", "))),
        }
    }

    /// Width of a flattened stochastic state, `stoch · classes`.
    pub fn stoch_flat(&self) -> i64 {
        self.stoch * self.classes
    }

    /// Width of the model state fed to every head, `deter + stoch · classes`.
    pub fn feat(&self) -> i64 {
        self.deter + self.stoch_flat()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_found_by_name_and_unknown_names_list_the_choices() {
        for name in PRESET_NAMES {
            assert_eq!(Preset::by_name(name).unwrap().name, *name);
        }
        let err = Preset::by_name("huge").unwrap_err();
        assert!(err.contains("tiny") && err.contains("size1m") && err.contains("size12m"), "{err}");
    }

    #[test]
    fn presets_match_the_reference_overlays() {
        let p = Preset::size12m();
        assert_eq!((p.deter, p.hidden, p.classes, p.depth, p.units), (2048, 256, 16, 16, 256));
        let p = Preset::size1m();
        assert_eq!((p.deter, p.hidden, p.classes, p.depth, p.units), (512, 64, 4, 4, 64));
        assert_eq!(p.feat(), 512 + 32 * 4);
        for p in [Preset::tiny(), Preset::size1m(), Preset::size12m()] {
            assert_eq!(p.deter % p.blocks, 0, "{}", p.name);
            assert_eq!(p.deter % p.dec_bspace, 0, "{}", p.name);
        }
    }
}
