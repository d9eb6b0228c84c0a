//! The games against the reference package, frame by frame: tandem plays episodes while recording
//! its game's random draws; `actor/tests/minatar_trajectories.py` replays the same actions in
//! `minatar` 1.0.15 with its generator handing out exactly those draws (sticky actions off), and
//! every reward, game-over flag and 10×10×C grid must be equal. This pins the rules, the order of
//! the updates within a frame and the order of the random draws; the distribution check in
//! `actor/tests/minatar_reference.rs` covers sticky actions and the env wrapper. Each game is
//! played by the uniform random policy and by a simple heuristic one that gets further into the
//! game (tracking the ball through brick refills, clearing alien waves, surfacing with divers,
//! dodging to the later difficulty ramps), with ramping on and, for some, off.
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use proto::config::ObsMode;
use proto::rng::SplitMix64;
use serde_json::{json, Value};

use super::{Action, Draw, Game, Grid, MinAtar, Settings};
use crate::env::Env;

fn python() -> PathBuf {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python");
    assert!(python.exists(), "{} is missing: the MinAtar reference check needs the project venv; run deploy/bootstrap", python.display());
    python
}

struct Episode {
    draws: Vec<Draw>,
    actions: Vec<usize>,
    /// (reward, game over, grid bits) after reset and after each action.
    frames: Vec<(u32, bool, String)>,
}

fn bits<G: Game>(env: &mut MinAtar<G>) -> String {
    env.grid().cells().iter().map(|&on| if on { '1' } else { '0' }).collect()
}

/// Plays `episodes` episodes (at most `max_steps` each) under `policy`, recording the game's draws.
fn play<G: Game>(ramping: bool, episodes: u64, max_steps: usize, mut policy: impl FnMut(&mut SplitMix64, &Grid) -> usize) -> Vec<Episode> {
    let settings = Settings { sticky_action_prob: 0.0, difficulty_ramping: ramping, time_limit: None };
    let mut env = MinAtar::<G>::new(settings, ObsMode::Proprio);
    env.dice.log = Some(Vec::new());
    let mut rng = SplitMix64::new(0xC0FFEE);
    (0..episodes)
        .map(|seed| {
            env.reset(seed);
            let mut frames = vec![(0, false, bits(&mut env))];
            let mut actions = Vec::new();
            while actions.len() < max_steps {
                let a = policy(&mut rng, env.grid());
                actions.push(a);
                let step = env.step(&[a as f32]);
                frames.push((step.reward as u32, step.is_terminal, bits(&mut env)));
                if step.is_last {
                    break;
                }
            }
            let draws = std::mem::take(env.dice.log.as_mut().expect("logging is on"));
            Episode { draws, actions, frames }
        })
        .collect()
}

fn replay_in_reference(game: &str, ramping: bool, episodes: &[Episode]) -> Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/minatar_trajectories.py");
    let job = json!({
        "game": game,
        "ramping": ramping,
        "episodes": episodes.iter().map(|e| json!({
            "draws": e.draws.iter().map(|d| match *d {
                Draw::Uniform(u) => json!(["u", u]),
                Draw::Below(k) => json!(["b", k]),
            }).collect::<Vec<_>>(),
            "actions": e.actions,
        })).collect::<Vec<_>>(),
    });
    let mut child =
        Command::new(python()).arg(&script).stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn().expect("start the reference replay");
    let input = serde_json::to_vec(&job).unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let writer = std::thread::spawn(move || stdin.write_all(&input));
    let out = child.wait_with_output().expect("run the reference replay");
    writer.join().unwrap().expect("send the episodes to the reference replay");
    assert!(out.status.success(), "{} failed", script.display());
    serde_json::from_slice(&out.stdout).expect("the replay prints JSON")
}

fn describe(bits: &str, channels: &[&str]) -> String {
    let c = channels.len();
    channels
        .iter()
        .enumerate()
        .map(|(ch, name)| {
            let cells: Vec<String> =
                (0..100).filter(|cell| bits.as_bytes()[cell * c + ch] == b'1').map(|cell| format!("({},{})", cell / 10, cell % 10)).collect();
            format!("  {name}: {}", cells.join(" "))
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Plays and replays; panics at the first frame that differs, showing both grids.
fn check<G: Game>(game: &str, ramping: bool, episodes: u64, max_steps: usize, policy: impl FnMut(&mut SplitMix64, &Grid) -> usize) {
    let ours = play::<G>(ramping, episodes, max_steps, policy);
    let theirs = replay_in_reference(game, ramping, &ours);
    let names: Vec<&str> = theirs["channels"].as_array().unwrap().iter().map(|c| c.as_str().unwrap()).collect();
    assert_eq!(names, G::CHANNELS, "{game}: channel names and order differ from `env.env.channels`");
    let mut frames = 0;
    for (i, (mine, reference)) in ours.iter().zip(theirs["episodes"].as_array().unwrap()).enumerate() {
        let steps = reference["steps"].as_array().unwrap();
        for (t, (a, b)) in mine.frames.iter().zip(steps).enumerate() {
            let b = (b[0].as_u64().unwrap() as u32, b[1].as_bool().unwrap(), b[2].as_str().unwrap().to_owned());
            if *a != b {
                let recent = &mine.actions[t.saturating_sub(8)..t];
                let names: Vec<_> = recent.iter().map(|&k| format!("{:?}", Action::ALL[k])).collect();
                panic!(
                    "{game} episode {i}, frame {t} (actions before it: {names:?}): reward/game over \
                     tandem {:?}, reference {:?}\ntandem grid:\n{}\nreference grid:\n{}",
                    (a.0, a.1),
                    (b.0, b.1),
                    describe(&a.2, G::CHANNELS),
                    describe(&b.2, G::CHANNELS)
                );
            }
            frames += 1;
        }
        if let Some(e) = reference["error"].as_str() {
            panic!("{game} episode {i}: the reference replay stopped after {} frames: {e}", steps.len());
        }
        assert_eq!(mine.frames.len(), steps.len(), "{game} episode {i}: episode lengths differ");
        assert_eq!(
            reference["draws_used"].as_u64().unwrap() as usize,
            mine.draws.len(),
            "{game} episode {i}: the reference used a different number of random draws"
        );
    }
    let returns: Vec<u32> = ours.iter().map(|e| e.frames.iter().map(|f| f.0).sum()).collect();
    let longest = ours.iter().map(|e| e.frames.len() - 1).max().unwrap_or(0);
    eprintln!(
        "{game}: {frames} frames in {episodes} episodes equal to the reference \
         (best return {}, longest episode {longest})",
        returns.iter().max().unwrap_or(&0)
    );
}

fn uniform(rng: &mut SplitMix64, _: &Grid) -> usize {
    rng.below(6)
}

const NOOP: usize = 0;
const LEFT: usize = 1;
const UP: usize = 2;
const RIGHT: usize = 3;
const DOWN: usize = 4;
const FIRE: usize = 5;

/// Moves from column `from` towards column `to`, doing `there` on arrival.
fn towards(from: usize, to: usize, there: usize) -> usize {
    match from.cmp(&to) {
        std::cmp::Ordering::Less => RIGHT,
        std::cmp::Ordering::Greater => LEFT,
        std::cmp::Ordering::Equal => there,
    }
}

/// Asterix: leaves the lane when an enemy is about to reach the player; random otherwise.
fn asterix_dodger(rng: &mut SplitMix64, g: &Grid) -> usize {
    let Some(&(row, col)) = g.active(0).first() else { return uniform(rng, g) };
    let danger = |r: usize| g.active(1).iter().any(|&(er, ec)| er == r && ec.abs_diff(col) <= 2);
    if rng.below(5) > 0 && danger(row) {
        return if row > 1 && !danger(row - 1) { UP } else { DOWN };
    }
    uniform(rng, g)
}

/// Breakout: moves the paddle to where the ball will come down, with some random moves.
fn breakout_tracker(rng: &mut SplitMix64, g: &Grid) -> usize {
    let (Some(&(_, paddle)), Some(&(row, col)), Some(&(trail_row, trail_col))) = (g.active(0).first(), g.active(1).first(), g.active(2).first()) else {
        return uniform(rng, g);
    };
    if rng.below(50) == 0 {
        return uniform(rng, g);
    }
    let mut dx = col as i32 - trail_col as i32;
    if dx == 0 {
        dx = if col == 0 { 1 } else { -1 };
    }
    if row <= trail_row {
        return towards(paddle, col, NOOP);
    }
    let (mut x, mut y) = (col as i32, row as i32);
    while y < 8 {
        x += dx;
        if !(0..=9).contains(&x) {
            x = x.clamp(0, 9);
            dx = -dx;
        }
        y += 1;
    }
    towards(paddle, x as usize, NOOP)
}

/// Seaquest: chases divers, dodges and shoots enemies in its row, surfaces with divers when oxygen
/// runs low or 6 are on board; some random moves.
fn seaquest_diver(rng: &mut SplitMix64, g: &Grid) -> usize {
    let Some(&(row, col)) = g.active(0).first() else { return uniform(rng, g) };
    let (oxygen, divers) = (g.active(7).len(), g.active(8).len());
    if rng.below(10) == 0 {
        return uniform(rng, g);
    }
    if divers > 0 && (oxygen <= 3 || divers == 6) {
        return UP;
    }
    let enemies: Vec<(usize, usize)> = [4, 5, 6].iter().flat_map(|&ch| g.active(ch)).collect();
    if let Some(&(_, ec)) = enemies.iter().find(|&&(r, c)| r == row && c.abs_diff(col) <= 3) {
        let facing_right = g.active(1).first().is_some_and(|&(_, back)| back < col);
        if (ec > col) == facing_right && rng.below(2) == 0 {
            return FIRE;
        }
        return if row > 1 && rng.below(2) == 0 { UP } else { DOWN };
    }
    match g.active(9).iter().min_by_key(|&&(r, c)| r.abs_diff(row) + c.abs_diff(col)) {
        Some(&(r, _)) if r < row => UP,
        Some(&(r, _)) if r > row => DOWN,
        Some(&(_, c)) => towards(col, c, NOOP),
        None if row < 3 => DOWN,
        None => [LEFT, RIGHT, FIRE, NOOP][rng.below(4)],
    }
}

/// Space Invaders: walks under the nearest alien and fires, stepping aside from falling bullets.
fn space_invaders_sniper(rng: &mut SplitMix64, g: &Grid) -> usize {
    let Some(&(_, cannon)) = g.active(0).first() else { return uniform(rng, g) };
    let threatened = |c: usize| g.active(5).iter().any(|&(r, bc)| bc == c && r >= 6);
    if threatened(cannon) {
        return if cannon > 0 && !threatened(cannon - 1) { LEFT } else { RIGHT };
    }
    let target = g.active(1).iter().map(|&(_, c)| c).min_by_key(|&c| (c.abs_diff(cannon), c));
    match target {
        Some(c) if rng.below(5) > 0 => {
            let a = towards(cannon, c, FIRE);
            let next = match a {
                LEFT => cannon - 1,
                RIGHT => cannon + 1,
                _ => cannon,
            };
            if threatened(next) {
                FIRE
            } else {
                a
            }
        }
        _ => uniform(rng, g),
    }
}

#[test]
fn asterix_trajectories_match_the_reference_under_the_same_random_draws() {
    check::<super::Asterix>("asterix", true, 300, 3000, uniform);
    check::<super::Asterix>("asterix", true, 100, 3000, asterix_dodger);
    check::<super::Asterix>("asterix", false, 50, 3000, asterix_dodger);
}

#[test]
fn breakout_trajectories_match_the_reference_under_the_same_random_draws() {
    check::<super::Breakout>("breakout", true, 300, 3000, uniform);
    check::<super::Breakout>("breakout", true, 100, 3000, breakout_tracker);
}

#[test]
fn freeway_trajectories_match_the_reference_under_the_same_random_draws() {
    check::<super::Freeway>("freeway", true, 3, 3000, uniform);
    check::<super::Freeway>("freeway", true, 3, 3000, |rng, g| if rng.below(3) > 0 { UP } else { uniform(rng, g) });
}

#[test]
fn seaquest_trajectories_match_the_reference_under_the_same_random_draws() {
    check::<super::Seaquest>("seaquest", true, 300, 3000, uniform);
    check::<super::Seaquest>("seaquest", true, 300, 3000, seaquest_diver);
    check::<super::Seaquest>("seaquest", false, 100, 3000, seaquest_diver);
}

#[test]
fn space_invaders_trajectories_match_the_reference_under_the_same_random_draws() {
    check::<super::SpaceInvaders>("space_invaders", true, 300, 3000, uniform);
    check::<super::SpaceInvaders>("space_invaders", true, 50, 3000, space_invaders_sniper);
    check::<super::SpaceInvaders>("space_invaders", false, 20, 3000, space_invaders_sniper);
}
