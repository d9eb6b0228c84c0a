//! The observation and action layouts of an env: what an actor announces, what a step record
//! carries, what the learner sizes its networks by.

use serde::{Deserialize, Serialize};

/// Observation layout of an env.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ObsSpec {
    /// f32 vector of this length (`proprio`).
    Vector { dim: u32 },
    /// u8 image of height × width × channels (`vision`).
    Image { height: u32, width: u32, channels: u32 },
}

impl ObsSpec {
    /// How a step record carries the observation.
    pub fn kind(&self) -> crate::wire::ObsKind {
        match self {
            ObsSpec::Vector { .. } => crate::wire::ObsKind::F32Vector,
            ObsSpec::Image { .. } => crate::wire::ObsKind::U8Image,
        }
    }

    /// Bytes of one observation in a step record (4 per vector value, 1 per pixel channel).
    pub fn bytes(&self) -> u32 {
        match *self {
            ObsSpec::Vector { dim } => 4 * dim,
            ObsSpec::Image { height, width, channels } => height * width * channels,
        }
    }
}

/// Action layout of an env.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ActionSpec {
    Discrete { n: u32 },
    Continuous { dim: u32, low: f32, high: f32 },
}

impl ActionSpec {
    /// How a step or action record carries the action.
    pub fn kind(&self) -> crate::wire::ActionKind {
        match self {
            ActionSpec::Discrete { .. } => crate::wire::ActionKind::Discrete,
            ActionSpec::Continuous { .. } => crate::wire::ActionKind::Continuous,
        }
    }

    /// f32 values of one action: 1 (the index) for a discrete action, `dim` for a continuous one.
    pub fn values(&self) -> u32 {
        match *self {
            ActionSpec::Discrete { .. } => 1,
            ActionSpec::Continuous { dim, .. } => dim,
        }
    }

    /// A uniformly random action, into `out`: an index in `0..n`, or each of `dim` values uniform
    /// in `[low, high)`. The one random policy of the project (`actor run`, `actor rollout`,
    /// `learner act --random`).
    pub fn random(&self, rng: &mut crate::rng::SplitMix64, out: &mut Vec<f32>) {
        out.clear();
        match *self {
            ActionSpec::Discrete { n } => out.push(rng.below(n as usize) as f32),
            ActionSpec::Continuous { dim, low, high } => out.extend((0..dim).map(|_| low + (high - low) * rng.unit_f32())),
        }
    }
}
