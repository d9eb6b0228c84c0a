//! `toy/corridor`: a small deterministic env for tests and the quickstart.
//!
//! The agent starts in cell 0 of a corridor of `LENGTH` cells and moves left (action 0) or right
//! (action 1); moving left in cell 0 stays there. Reaching the last cell gives reward 1 and ends the
//! episode as terminal (discount 0). Episodes are truncated after `TIME_LIMIT` steps.
//! Observation: the one-hot cell (`LENGTH` values) followed by the fraction of time left.
//!
//! A random policy rarely gets there in time (a walk of 7 right-steps within 20 moves, reflected at
//! 0), while the optimal policy always scores 1 in 7 steps: a clear gap for a learning check.
use proto::control::{ActionSpec, ObsSpec};

use super::{Env, Observation, Step};

pub const LENGTH: usize = 8;
pub const TIME_LIMIT: u32 = 20;

#[derive(Debug, Default, Clone)]
pub struct Corridor {
    cell: usize,
    t: u32,
}

impl Corridor {
    fn observation(&self) -> Observation {
        let mut v = vec![0.0f32; LENGTH + 1];
        v[self.cell] = 1.0;
        v[LENGTH] = (TIME_LIMIT - self.t) as f32 / TIME_LIMIT as f32;
        Observation::Vector(v)
    }
}

impl Env for Corridor {
    fn obs_spec(&self) -> ObsSpec {
        ObsSpec::Vector { dim: (LENGTH + 1) as u32 }
    }

    fn action_spec(&self) -> ActionSpec {
        ActionSpec::Discrete { n: 2 }
    }

    fn reset(&mut self, _seed: u64) -> Step {
        self.cell = 0;
        self.t = 0;
        Step { obs: self.observation(), reward: 0.0, discount: 1.0, is_first: true, is_last: false, is_terminal: false }
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let right = action.first().is_some_and(|a| *a >= 0.5);
        self.cell = if right { (self.cell + 1).min(LENGTH - 1) } else { self.cell.saturating_sub(1) };
        self.t += 1;
        let arrived = self.cell == LENGTH - 1;
        let truncated = !arrived && self.t >= TIME_LIMIT;
        Step {
            obs: self.observation(),
            reward: if arrived { 1.0 } else { 0.0 },
            discount: if arrived { 0.0 } else { 1.0 },
            is_first: false,
            is_last: arrived || truncated,
            is_terminal: arrived,
        }
    }
}

/// `toy/fragile`: the corridor whose "physics" blows up in cell [`FRAGILE_CELL`]: the step there
/// returns NaN in the observation and the reward, as a diverged simulator would. It exists to
/// exercise the actor's env-failure path (flag, log line, reset, the process goes on) end to end.
#[derive(Debug, Default, Clone)]
pub struct Fragile(Corridor);

pub const FRAGILE_CELL: usize = 3;

impl Env for Fragile {
    fn obs_spec(&self) -> ObsSpec {
        self.0.obs_spec()
    }

    fn action_spec(&self) -> ActionSpec {
        self.0.action_spec()
    }

    fn reset(&mut self, seed: u64) -> Step {
        self.0.reset(seed)
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let mut s = self.0.step(action);
        if self.0.cell == FRAGILE_CELL {
            if let Observation::Vector(v) = &mut s.obs {
                v[0] = f32::NAN;
            }
            s.reward = f32::NAN;
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use proto::wire::ObsKind;

    use super::*;

    #[test]
    fn a_non_finite_step_is_cleaned_and_ends_the_episode() {
        let mut env = Fragile::default();
        env.reset(0);
        env.step(&[1.0]);
        env.step(&[1.0]);
        let (mut scratch, mut repaired) = (Vec::new(), Vec::new());
        let (mut s, obs) = env.step_into(&[1.0], &mut scratch);
        assert!(s.reward.is_nan() && !s.is_last);
        let (bad, obs) = crate::link::sanitize(&mut s, obs, ObsKind::F32Vector, &mut repaired);
        assert!(bad);
        assert_eq!((s.reward, s.is_last, s.is_terminal), (0.0, true, false));
        assert!(obs.chunks_exact(4).all(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite()));
        let mut corridor = Corridor::default();
        let (mut fine, obs) = corridor.reset_into(0, &mut scratch);
        assert!(!crate::link::sanitize(&mut fine, obs, ObsKind::F32Vector, &mut repaired).0);
        assert!(!fine.is_last);
    }

    #[test]
    fn always_right_arrives_after_seven_steps_with_reward_one_as_terminal() {
        let mut env = Corridor::default();
        assert!(env.reset(0).is_first);
        for _ in 0..LENGTH - 2 {
            let s = env.step(&[1.0]);
            assert!(!s.is_last && s.reward == 0.0);
        }
        let s = env.step(&[1.0]);
        assert_eq!((s.reward, s.discount, s.is_last, s.is_terminal), (1.0, 0.0, true, true));
    }

    #[test]
    fn always_left_is_truncated_at_the_time_limit_without_reward() {
        let mut env = Corridor::default();
        env.reset(0);
        for t in 1..=TIME_LIMIT {
            let s = env.step(&[0.0]);
            assert_eq!(s.is_last, t == TIME_LIMIT, "step {t}");
            assert!(!s.is_terminal && s.reward == 0.0 && s.discount == 1.0);
            assert_eq!(s.obs, {
                let mut v = vec![0.0; LENGTH + 1];
                v[0] = 1.0;
                v[LENGTH] = (TIME_LIMIT - t) as f32 / TIME_LIMIT as f32;
                Observation::Vector(v)
            });
        }
    }
}
