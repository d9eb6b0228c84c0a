//! DreamerV3's networks on tch: the world model's modules and the building blocks the
//! actor-critic reuses. Every module is built from an `nn::Path`, so one `nn::VarStore` holds
//! all parameters. Tensors are f32; images enter as u8.
#![warn(missing_docs)]
pub mod autoencoder;
pub mod conv;
pub mod decoder;
pub mod encoder;
pub mod heads;
pub mod linear;
pub mod math;
pub mod mlp;
pub mod norm;
pub mod rssm;
pub mod twohot;
pub mod world_model;

pub use autoencoder::PolicyInputAutoencoder;
pub use conv::Conv2d;
pub use decoder::{Decoder, Recon, ReconLoss};
pub use encoder::Encoder;
pub use heads::{BinaryHead, TwoHotHead, TWOHOT_BINS, TWOHOT_HI, TWOHOT_LO};
pub use linear::{trunc_normal_in, BlockLinear, Linear};
pub use math::{categorical_entropy, categorical_kl, symexp, symlog, unimix_logprobs, unimix_probs};
pub use mlp::Mlp;
pub use norm::RmsNorm;
pub use rssm::{kl_loss, Rssm, RssmState};
pub use world_model::{count_by_module, param_counts, WmInputs, WorldModel, WORLD_MODEL_MODULES};

/// What the agent observes: an image `(H, W, C)` (u8), a flat vector of width `D` (f32), or both.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsSpace {
    /// Image height, width and channels; H and W must divide by 16.
    pub image: Option<(i64, i64, i64)>,
    /// Width of the vector observation.
    pub vector: Option<i64>,
}

/// What the agent does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActSpace {
    /// One of `n` actions, fed to the networks one-hot.
    Discrete(i64),
    /// A vector of `n` actions in `[−1, 1]`.
    Continuous(i64),
}

impl ActSpace {
    /// Width of the action vector the networks take (`n` either way).
    pub fn dim(&self) -> i64 {
        match *self {
            ActSpace::Discrete(n) | ActSpace::Continuous(n) => n,
        }
    }
}
