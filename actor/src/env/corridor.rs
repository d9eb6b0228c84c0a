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

#[cfg(test)]
mod tests {
    use super::*;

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
