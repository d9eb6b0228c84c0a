//! The env ids the actor hosts and their spaces, as a contract the other processes can check data
//! against without building the envs (the buffer-server's `import` does). The actor's tests
//! compare every entry with the env it makes, so this table cannot drift from the real envs.
use crate::control::{ActionSpec, ObsSpec};

/// One hosted env: its observation layouts (`proprio`, and `vision` where it has one) and its
/// action space.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    pub id: &'static str,
    pub proprio: ObsSpec,
    pub vision: Option<ObsSpec>,
    pub action: ActionSpec,
}

const fn vector(dim: u32) -> ObsSpec {
    ObsSpec::Vector { dim }
}

const fn image(side: u32) -> Option<ObsSpec> {
    Some(ObsSpec::Image { height: side, width: side, channels: 3 })
}

const fn discrete(n: u32) -> ActionSpec {
    ActionSpec::Discrete { n }
}

const fn continuous(dim: u32) -> ActionSpec {
    ActionSpec::Continuous { dim, low: -1.0, high: 1.0 }
}

/// MinAtar's grid (10 × 10 cells, one proprio value per cell and channel); vision frames are
/// 32 × 32 RGB. DMC and Metaworld vision frames are 64 × 64 RGB; agents act in [-1, 1] (Metaworld:
/// the hand's x, y, z move and the gripper; proprio is the package's 39-value observation).
pub const SPECS: &[EnvSpec] = &[
    EnvSpec { id: "toy/corridor", proprio: vector(9), vision: None, action: discrete(2) },
    EnvSpec { id: "toy/fragile", proprio: vector(9), vision: None, action: discrete(2) },
    EnvSpec { id: "toy/maze", proprio: vector(31), vision: None, action: discrete(4) },
    EnvSpec { id: "minatar/asterix", proprio: vector(400), vision: image(32), action: discrete(6) },
    EnvSpec { id: "minatar/breakout", proprio: vector(400), vision: image(32), action: discrete(6) },
    EnvSpec { id: "minatar/freeway", proprio: vector(700), vision: image(32), action: discrete(6) },
    EnvSpec { id: "minatar/seaquest", proprio: vector(1000), vision: image(32), action: discrete(6) },
    EnvSpec { id: "minatar/space_invaders", proprio: vector(600), vision: image(32), action: discrete(6) },
    EnvSpec { id: "dmc/cheetah_run", proprio: vector(17), vision: image(64), action: continuous(6) },
    EnvSpec { id: "dmc/walker_walk", proprio: vector(24), vision: image(64), action: continuous(6) },
    EnvSpec { id: "dmc/reacher_hard", proprio: vector(6), vision: image(64), action: continuous(2) },
    EnvSpec { id: "dmc/cup_catch", proprio: vector(8), vision: image(64), action: continuous(2) },
    EnvSpec { id: "dmc/finger_turn_hard", proprio: vector(12), vision: image(64), action: continuous(2) },
    EnvSpec { id: "dmc/hopper_hop", proprio: vector(15), vision: image(64), action: continuous(4) },
    EnvSpec { id: "dmc/quadruped_run", proprio: vector(78), vision: image(64), action: continuous(12) },
    EnvSpec { id: "dmc/humanoid_walk", proprio: vector(67), vision: image(64), action: continuous(21) },
    EnvSpec { id: "dmc/point_mass_maze", proprio: vector(4), vision: image(64), action: continuous(2) },
    EnvSpec { id: "metaworld/assembly", proprio: vector(39), vision: image(64), action: continuous(4) },
    EnvSpec { id: "metaworld/basketball", proprio: vector(39), vision: image(64), action: continuous(4) },
    EnvSpec { id: "metaworld/button-press", proprio: vector(39), vision: image(64), action: continuous(4) },
    EnvSpec { id: "metaworld/lever-pull", proprio: vector(39), vision: image(64), action: continuous(4) },
    EnvSpec { id: "metaworld/peg-insert-side", proprio: vector(39), vision: image(64), action: continuous(4) },
    EnvSpec { id: "metaworld/pick-place", proprio: vector(39), vision: image(64), action: continuous(4) },
    EnvSpec { id: "metaworld/soccer", proprio: vector(39), vision: image(64), action: continuous(4) },
    EnvSpec { id: "metaworld/window-open", proprio: vector(39), vision: image(64), action: continuous(4) },
];

/// The spec of env `id`, or an error listing the known ids.
pub fn spec(id: &str) -> Result<&'static EnvSpec, String> {
    SPECS.iter().find(|s| s.id == id).ok_or_else(|| format!("unknown env id {id:?}; known: {}", SPECS.iter().map(|s| s.id).collect::<Vec<_>>().join(", ")))
}

impl EnvSpec {
    /// Whether `obs` is one of this env's observation layouts.
    pub fn has_obs(&self, obs: &ObsSpec) -> bool {
        *obs == self.proprio || self.vision.as_ref() == Some(obs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_unique_and_an_unknown_one_lists_the_known() {
        let mut ids: Vec<_> = SPECS.iter().map(|s| s.id).collect();
        ids.sort();
        ids.dedup();
        assert_eq!(ids.len(), SPECS.len());
        let err = spec("dmc/cheetah_fly").unwrap_err();
        assert!(err.contains("dmc/cheetah_fly") && err.contains("dmc/cheetah_run"), "{err}");
        assert!(spec("toy/corridor").unwrap().has_obs(&ObsSpec::Vector { dim: 9 }));
        assert!(spec("toy/maze").unwrap().has_obs(&ObsSpec::Vector { dim: 31 }));
    }
}
