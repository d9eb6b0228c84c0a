//! The vocabulary of training regimes that every process shares: which agent a learner is
//! ([`Regime`]), how an offline one starts ([`Init`]), when it may collect data of its own
//! ([`Interaction`]), which stored steps its batches come from ([`View`]) and how updates are
//! paced against env steps ([`TrainRatio`]: the buffer-server's limiter and the learners' clocks are this one rule).
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// The learning agents of the paper (Sec. 2.2, 4.3.1; App. A.5, Alg. 1–2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Regime {
    /// Online: collects with its own policy and trains on what it collected.
    Active,
    /// Offline: samples uniformly from the final dataset of an Active run.
    Passive,
    /// Offline: replays the Active learner's recorded batches, batch by batch.
    Tandem,
    /// Offline (Sec. 4.3.1, Alg. 2 "Passive_sameWM (frozen)"): the Active's final world model,
    /// frozen; only the actor-critic trains, on the Active's final dataset.
    PassiveSameWm,
    /// Offline (Sec. 4.3.1, Alg. 2 "Tandem_sameWM"): replays the Active's batches as Tandem does
    /// and, before each update, takes the Active's world model of that same update (streamed
    /// live); only the actor-critic trains.
    TandemSameWm,
}

/// Every regime, for error messages and tests.
pub const REGIMES: [Regime; 5] = [Regime::Active, Regime::Passive, Regime::Tandem, Regime::PassiveSameWm, Regime::TandemSameWm];

impl Regime {
    pub fn as_str(self) -> &'static str {
        match self {
            Regime::Active => "active",
            Regime::Passive => "passive",
            Regime::Tandem => "tandem",
            Regime::PassiveSameWm => "passive_same_wm",
            Regime::TandemSameWm => "tandem_same_wm",
        }
    }

    /// Whether the regime trains on data it did not collect (its env steps are virtual).
    pub fn is_offline(self) -> bool {
        self != Regime::Active
    }
}

impl fmt::Display for Regime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A name that is not a regime, a view or an interaction schedule.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what} {given:?} is not known: use {allowed}")]
pub struct UnknownName {
    pub what: &'static str,
    pub given: String,
    pub allowed: String,
}

impl FromStr for Regime {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        REGIMES.into_iter().find(|r| r.as_str() == s).ok_or_else(|| UnknownName {
            what: "regime",
            given: s.to_owned(),
            allowed: REGIMES.map(Regime::as_str).join(", "),
        })
    }
}

/// When an offline agent leases train slots and adds data of its own policy (paper Sec. 5.2,
/// Alg. 3). Each collection is `learner.collect_steps` env steps (the paper's 2K).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Interaction {
    /// Never (Passive, Tandem).
    Never,
    /// `fixed:N`: a collection every N env steps (paper: 4K, 20K, 200K).
    Fixed { every: u64 },
    /// `ood:T`: at every evaluation, a collection when the OOD ratio exceeds T (paper: 1.35);
    /// `ood:inf` never collects, `ood:0` at every evaluation.
    Ood { threshold: f64 },
    /// `offline:T` (beyond the paper): every `learner.check_every_env_steps`, a collection when the
    /// imagination OOD ratio, measured without env interaction, exceeds T; `offline:inf` never
    /// collects, `offline:0` at every check.
    Offline { threshold: f64 },
}

impl FromStr for Interaction {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || UnknownName {
            what: "interaction",
            given: s.to_owned(),
            allowed: "never, fixed:<env steps ≥ 1>, ood:<threshold ≥ 0, or inf>, offline:<threshold ≥ 0, or inf>".into(),
        };
        let threshold = |t: &str| t.parse::<f64>().ok().filter(|t| *t >= 0.0 && !t.is_nan());
        match s.split_once(':') {
            None if s == "never" => Ok(Interaction::Never),
            Some(("fixed", n)) => n.parse().ok().filter(|&n| n >= 1).map(|every| Interaction::Fixed { every }).ok_or_else(bad),
            Some(("ood", t)) => threshold(t).map(|threshold| Interaction::Ood { threshold }).ok_or_else(bad),
            Some(("offline", t)) => threshold(t).map(|threshold| Interaction::Offline { threshold }).ok_or_else(bad),
            _ => Err(bad()),
        }
    }
}

impl fmt::Display for Interaction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Interaction::Never => f.write_str("never"),
            Interaction::Fixed { every } => write!(f, "fixed:{every}"),
            Interaction::Ood { threshold } if threshold.is_infinite() => f.write_str("ood:inf"),
            Interaction::Ood { threshold } => write!(f, "ood:{threshold}"),
            Interaction::Offline { threshold } if threshold.is_infinite() => f.write_str("offline:inf"),
            Interaction::Offline { threshold } => write!(f, "offline:{threshold}"),
        }
    }
}

/// An offline learner's initial weights (`--init`): its own (`own`, seeded with its own seed), the
/// Active's update-0 weights (`same` = `mix:0`), or the paper's mix `(1 − α)·Active + α·own`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    Own,
    Mix(f64),
}

impl Init {
    /// Whether the Active's update-0 weights take part.
    pub fn uses_active(self) -> bool {
        !matches!(self, Init::Own | Init::Mix(1.0))
    }
}

impl FromStr for Init {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("--init {s:?}: expected own, same, or mix:α with α in [0, 1] (mix:0 = same, mix:1 = own)");
        match s {
            "own" => Ok(Init::Own),
            "same" => Ok(Init::Mix(0.0)),
            _ => {
                let alpha: f64 = s.strip_prefix("mix:").ok_or_else(bad)?.parse().map_err(|_| bad())?;
                if !(0.0..=1.0).contains(&alpha) {
                    return Err(bad());
                }
                Ok(if alpha == 1.0 { Init::Own } else { Init::Mix(alpha) })
            }
        }
    }
}

impl fmt::Display for Init {
    /// The spelling [`Init::from_str`] reads back: `own`, `same` (`mix:0`) or `mix:α`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Init::Own => f.write_str("own"),
            Init::Mix(alpha) if *alpha == 0.0 => f.write_str("same"),
            Init::Mix(alpha) => write!(f, "mix:{alpha}"),
        }
    }
}

/// Bit 31 of a batch's `stream` key: the row's window lies in the overlay dataset of a
/// `with_overlay` view (the rest of the key is the stream's index in its dataset).
pub const OVERLAY_STREAM_BIT: u32 = 1 << 31;

/// The views a batch request may name, for error messages.
pub const VIEW_NAMES: &str = "full, first_half, second_half, uniform_half[:<seed>], with_overlay:<dataset>";

/// Which stored steps of a dataset batches are drawn from (the buffer-server's `views`
/// documents each; the paper's names: `second_half` "expert", `first_half` "suboptimal",
/// `uniform_half` "mixed").
///
/// On the wire and in files it is its name ([`View::parse`] / `Display`): a name that is not a
/// view fails to decode, naming itself and the views there are.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum View {
    Full,
    FirstHalf,
    SecondHalf,
    /// A seeded half in blocks; `None`: the experiment seed.
    UniformHalf {
        seed: Option<u64>,
    },
    /// This dataset and the named one as one pool.
    WithOverlay {
        overlay: String,
    },
}

impl View {
    /// Parses a view name; `None` for a name that is not a view.
    pub fn parse(name: &str) -> Option<Self> {
        Some(match name.split_once(':') {
            None => match name {
                "full" => View::Full,
                "first_half" => View::FirstHalf,
                "second_half" => View::SecondHalf,
                "uniform_half" => View::UniformHalf { seed: None },
                _ => return None,
            },
            Some(("uniform_half", seed)) => View::UniformHalf { seed: Some(seed.parse().ok()?) },
            Some(("with_overlay", overlay)) if !overlay.is_empty() => View::WithOverlay { overlay: overlay.to_owned() },
            Some(_) => return None,
        })
    }

    /// The overlay dataset this view reads besides the base, if any.
    pub fn overlay(&self) -> Option<&str> {
        match self {
            View::WithOverlay { overlay } => Some(overlay),
            _ => None,
        }
    }
}

impl FromStr for View {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        View::parse(s).ok_or_else(|| UnknownName { what: "view", given: s.to_owned(), allowed: VIEW_NAMES.into() })
    }
}

impl From<View> for String {
    fn from(view: View) -> String {
        view.to_string()
    }
}

impl TryFrom<String> for View {
    type Error = UnknownName;
    fn try_from(name: String) -> Result<Self, Self::Error> {
        name.parse()
    }
}

impl fmt::Display for View {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            View::Full => f.write_str("full"),
            View::FirstHalf => f.write_str("first_half"),
            View::SecondHalf => f.write_str("second_half"),
            View::UniformHalf { seed: None } => f.write_str("uniform_half"),
            View::UniformHalf { seed: Some(s) } => write!(f, "uniform_half:{s}"),
            View::WithOverlay { overlay } => write!(f, "with_overlay:{overlay}"),
        }
    }
}

/// DreamerV3's train ratio: replayed steps per env step. After `min_steps` env steps the agent
/// may do one update, and one more every `batch_steps / train_ratio` env steps:
///
/// `allowed(n) = 0` for `n < min_steps`, else `1 + ⌊(n − min_steps) · train_ratio / batch_steps⌋`.
///
/// The buffer-server limits the batches it serves a learner by this rule on the steps it holds;
/// the Active learner paces its updates by it on the env steps it received; offline learners
/// invert it ([`TrainRatio::env_steps_at`]) into their virtual env-step clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainRatio {
    pub train_ratio: f64,
    /// Steps in one batch, B·T.
    pub batch_steps: u64,
    pub min_steps: u64,
}

impl TrainRatio {
    /// Updates allowed after `env_steps` env steps.
    ///
    /// The paper's Atari setting, by hand: batches of 16 × 64 = 1024 steps at train ratio 512 give
    /// one update per 2 env steps after the first 1024, so 1024 + 10 env steps allow 1 + 5:
    ///
    /// ```
    /// use proto::regime::TrainRatio;
    /// let r = TrainRatio { train_ratio: 512.0, batch_steps: 16 * 64, min_steps: 1024 };
    /// assert_eq!((r.allowed(1023), r.allowed(1024), r.allowed(1034)), (0, 1, 6));
    /// assert_eq!(r.env_steps_at(6), 1036); // the first count that allows a 7th
    /// ```
    pub fn allowed(&self, env_steps: u64) -> u64 {
        if env_steps < self.min_steps {
            return 0;
        }
        1 + ((env_steps - self.min_steps) as f64 * self.train_ratio / self.batch_steps as f64).floor() as u64
    }

    /// Whether batch number `served` (0-based) may be handed out after `inserted` env steps.
    pub fn may_serve(&self, served: u64, inserted: u64) -> bool {
        served < self.allowed(inserted)
    }

    /// The virtual env steps of an offline agent after `updates` updates: the Active's rule
    /// inverted, `min_steps + ⌈updates · batch_steps / train_ratio⌉`, so offline curves share the
    /// Active's x-axis. It is the first env-step count at which the rule allows more than
    /// `updates` updates (`allowed(env_steps_at(u)) == u + 1`), checked in integers so that
    /// rounding of the division never moves it by a step.
    pub fn env_steps_at(&self, updates: u64) -> u64 {
        let mut n = (updates as f64 * self.batch_steps as f64 / self.train_ratio).ceil() as u64;
        while n > 0 && self.allowed(self.min_steps + n - 1) > updates {
            n -= 1;
        }
        while self.allowed(self.min_steps + n) <= updates {
            n += 1;
        }
        self.min_steps + n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_init_interaction_and_view_reads_back_what_it_writes() {
        for init in [Init::Own, Init::Mix(0.0), Init::Mix(0.25)] {
            assert_eq!(init.to_string().parse::<Init>(), Ok(init), "{init}");
        }
        assert_eq!((Init::Mix(0.0).to_string(), Init::Mix(0.25).to_string()), ("same".to_owned(), "mix:0.25".to_owned()));
        for i in ["never", "fixed:4000", "ood:0", "ood:1.35", "ood:inf", "offline:1.02"] {
            assert_eq!(i.parse::<Interaction>().unwrap().to_string(), i);
        }
        for v in ["full", "first_half", "second_half", "uniform_half", "uniform_half:3", "with_overlay:passive-ood_0"] {
            assert_eq!(v.parse::<View>().unwrap().to_string(), v);
        }
    }

    #[test]
    fn regimes_views_and_interactions_round_trip_through_their_names() {
        for r in REGIMES {
            assert_eq!(r.as_str().parse::<Regime>().unwrap(), r);
        }
        let e = "passiv".parse::<Regime>().unwrap_err();
        assert!(e.to_string().contains("active, passive, tandem, passive_same_wm"), "{e}");
        for v in ["full", "first_half", "second_half", "uniform_half", "uniform_half:7", "with_overlay:own"] {
            assert_eq!(v.parse::<View>().unwrap().to_string(), v);
        }
        for bad in ["", "half", "uniform_half:x", "with_overlay:", "full:1"] {
            assert!(bad.parse::<View>().is_err(), "{bad:?}");
        }
        for i in ["never", "fixed:4000", "ood:1.35", "ood:0", "ood:inf"] {
            assert_eq!(i.parse::<Interaction>().unwrap().to_string(), i);
        }
        for bad in ["fixed:0", "fixed:-1", "ood:-1", "ood:nan", "always", "fixed"] {
            assert!(bad.parse::<Interaction>().is_err(), "{bad:?}");
        }
    }

    /// By hand: B·T = 1024, ratio 512 → one update per 2 env steps after 1024 prefill steps.
    #[test]
    fn the_virtual_clock_inverts_the_train_ratio_rule() {
        let r = TrainRatio { train_ratio: 512.0, batch_steps: 16 * 64, min_steps: 1024 };
        assert_eq!((r.allowed(1023), r.allowed(1024), r.allowed(1025), r.allowed(1026)), (0, 1, 1, 2));
        assert_eq!(r.allowed(1024 + 2000), 1001);
        assert_eq!(r.env_steps_at(0), 1024);
        assert_eq!(r.env_steps_at(1000), 1024 + 2000);
        for u in [0, 1, 7, 1000, 123_457] {
            assert_eq!(r.allowed(r.env_steps_at(u)), u + 1, "updates {u}");
        }
        // A ratio that does not divide B·T: 1024 / 3 env steps per update.
        let r = TrainRatio { train_ratio: 3.0, batch_steps: 1024, min_steps: 0 };
        for u in [0, 1, 2, 3, 10, 999] {
            assert_eq!(r.allowed(r.env_steps_at(u)), u + 1, "updates {u}");
        }
    }
}
