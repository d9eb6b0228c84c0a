//! A regime's clock and its interaction policy: when it may update, and when it leases actor
//! time to collect data of its own.
//!
//! - **Clock.** The Active counts the env steps it receives and may update while
//!   `updates < allowed(env_steps)` ([`TrainRatio`]). An offline agent has no env steps of its
//!   own: its clock is virtual, `env_steps = env_steps_at(updates)` (the Active's rule inverted,
//!   paper App. A.4), and it updates freely up to its update budget — except while it collects,
//!   when each received step is one env step and updates follow the ratio, as the Active's.
//! - **Interaction.** Active: always (one train lease for the whole run); Passive and Tandem:
//!   never; `fixed:N`: a collection of `collect_steps` every N env steps (the first at N);
//!   `ood:T`: a collection after every evaluation whose OOD ratio exceeds T; `offline:T`: a
//!   collection after every check (each `check_every` env steps) whose imagination OOD ratio
//!   (`imagination.rs`, no env interaction) exceeds T.
use proto::regime::{Interaction, TrainRatio};
use serde::{Deserialize, Serialize};

/// The interaction policy and the counts the metrics report.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Collections {
    /// Collections started.
    pub started: u64,
    /// Self-generated env steps stored (train steps received while collecting, episode starts
    /// included: what the dataset gained, as its own step count counts).
    pub added_steps: u64,
    /// Self-generated env actions (the stored steps less the episode starts): `collect_steps` per
    /// complete collection, the paper's 2K.
    #[serde(default)]
    pub added_actions: u64,
    /// Env steps of the next `fixed:N` collection.
    pub next_fixed: Option<u64>,
    /// Env steps of the next `offline:T` check.
    #[serde(default)]
    pub next_check: Option<u64>,
}

/// What decides a regime's pace and its actor time.
#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    pub ratio: TrainRatio,
    /// Counts received env steps (Active) or derives them from updates (offline).
    pub online: bool,
    pub interaction: Interaction,
    /// Env steps per collection (the paper's 2K).
    pub collect_steps: u64,
    /// Env steps between `offline:T` checks.
    pub check_every: u64,
}

impl Schedule {
    /// Updates allowed now.
    pub fn allowed(&self, env_steps: u64, collecting: bool, max_updates: Option<u64>) -> u64 {
        let budget = max_updates.unwrap_or(u64::MAX);
        if self.online || collecting {
            self.ratio.allowed(env_steps).min(budget)
        } else {
            budget
        }
    }

    /// The env steps after an update: unchanged online (they count received steps), and for
    /// offline agents the virtual clock (never going back below steps received while collecting).
    pub fn env_steps_after_update(&self, env_steps: u64, updates: u64, collecting: bool) -> u64 {
        if self.online || collecting {
            env_steps
        } else {
            env_steps.max(self.ratio.env_steps_at(updates))
        }
    }

    /// Whether a `fixed:N` collection is due at `env_steps` (schedules the next one).
    pub fn fixed_due(&self, c: &mut Collections, env_steps: u64) -> bool {
        let Interaction::Fixed { every } = self.interaction else { return false };
        let next = *c.next_fixed.get_or_insert(every);
        if env_steps < next {
            return false;
        }
        c.next_fixed = Some(env_steps - env_steps % every + every);
        true
    }

    /// Whether an evaluation with this OOD ratio asks for a collection (`ood:T`).
    pub fn ood_due(&self, ood_ratio: Option<f64>) -> bool {
        match (self.interaction, ood_ratio) {
            (Interaction::Ood { threshold }, Some(r)) => above(r, threshold),
            _ => false,
        }
    }

    /// Whether an `offline:T` check is due at `env_steps` (schedules the next one).
    pub fn check_due(&self, c: &mut Collections, env_steps: u64) -> bool {
        let Interaction::Offline { .. } = self.interaction else { return false };
        let next = *c.next_check.get_or_insert(self.check_every);
        if env_steps < next {
            return false;
        }
        c.next_check = Some(env_steps - env_steps % self.check_every + self.check_every);
        true
    }

    /// Whether a check with this imagination ratio asks for a collection (`offline:T`).
    pub fn offline_due(&self, imag_ratio: Option<f64>) -> bool {
        match (self.interaction, imag_ratio) {
            (Interaction::Offline { threshold }, Some(r)) => above(r, threshold),
            _ => false,
        }
    }
}

/// A trigger's rule: above the threshold; at 0 always, at ∞ never.
fn above(ratio: f64, threshold: f64) -> bool {
    ratio > threshold || threshold == 0.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(online: bool, interaction: Interaction) -> Schedule {
        Schedule { ratio: TrainRatio { train_ratio: 512.0, batch_steps: 1024, min_steps: 1024 }, online, interaction, collect_steps: 2000, check_every: 5000 }
    }

    #[test]
    fn an_offline_clock_runs_on_updates_and_on_received_steps_only_while_collecting() {
        let s = schedule(false, Interaction::Never);
        assert_eq!(s.allowed(0, false, Some(500)), 500, "offline: the whole budget, no env steps needed");
        assert_eq!(s.env_steps_after_update(0, 10, false), 1024 + 20);
        assert_eq!(s.allowed(1024 + 20, true, Some(500)), 11, "collecting: the Active's rule");
        assert_eq!(s.env_steps_after_update(1100, 11, true), 1100);
        assert_eq!(s.env_steps_after_update(1100, 12, false), 1100, "never back below collected steps");
        let a = schedule(true, Interaction::Never);
        assert_eq!((a.allowed(1023, false, None), a.allowed(1026, false, None)), (0, 2));
    }

    #[test]
    fn fixed_collections_come_every_n_env_steps_from_n_on() {
        let s = schedule(false, Interaction::Fixed { every: 4000 });
        let mut c = Collections::default();
        let due: Vec<u64> = (0..20_000).step_by(500).filter(|&e| s.fixed_due(&mut c, e)).collect();
        assert_eq!(due, vec![4000, 8000, 12000, 16000]);
    }

    #[test]
    fn the_ood_trigger_fires_above_its_threshold_at_zero_always_and_at_inf_never() {
        let at = |t: f64, r: f64| schedule(false, Interaction::Ood { threshold: t }).ood_due(Some(r));
        assert!(at(1.35, 1.4) && !at(1.35, 1.3) && at(0.0, 0.0) && !at(f64::INFINITY, 1e30));
        assert!(!schedule(false, Interaction::Ood { threshold: 0.0 }).ood_due(None), "no ratio, no decision");
    }

    #[test]
    fn offline_checks_come_every_check_interval_and_fire_above_their_threshold() {
        let s = schedule(false, Interaction::Offline { threshold: 1.2 });
        let mut c = Collections::default();
        let due: Vec<u64> = (0..20_000).step_by(700).filter(|&e| s.check_due(&mut c, e)).collect();
        assert_eq!(due, vec![5600, 10500, 15400], "the first at 5000 or after, then every 5000 from there");
        assert!(s.offline_due(Some(1.3)) && !s.offline_due(Some(1.1)) && !s.offline_due(None));
        assert!(!s.ood_due(Some(9.0)), "the online trigger is not this one");
        let at = |t: f64, r: f64| schedule(false, Interaction::Offline { threshold: t }).offline_due(Some(r));
        assert!(at(0.0, 0.0) && !at(f64::INFINITY, 1e30));
        assert!(!schedule(false, Interaction::Fixed { every: 10 }).check_due(&mut Collections::default(), 1_000_000));
    }
}
