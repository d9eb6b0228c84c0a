//! `minatar/<game>`: the five MinAtar games (Young & Tian 2019, "MinAtar: An Atari-Inspired Testbed
//! for Thorough and Reproducible Reinforcement Learning Experiments") with the behaviour of the
//! reference Python package `minatar` 1.0.15.
//!
//! **Provenance.** The reference code is GPL-3.0. These games are written from their rules: the
//! paper, the package's README, and the package's behaviour observed by running it as a black box
//! (stepping it, reading its observations, rewards, episode lengths, the attributes it exposes, and
//! the calls it makes to its random generator). No reference source was translated. Each game file
//! states the rules it implements, quirks of the package included (they are matched on purpose:
//! Breakout's pass-through of a brick met right after a hit, Seaquest's diver count of -1 after a
//! 6-diver surfacing, Freeway's cars stepping every s + 1 frames). Two checks compare this code
//! with the installed package: `trajectory_check.rs` (frame by frame, under the same random draws)
//! and `actor/tests/minatar_reference.rs` (random-policy distributions through the env wrapper).
//!
//! **Env semantics** (all as the reference `minatar.Environment`, unless said otherwise):
//! - Actions: the full set of 6, index `i` in `action[0]`: 0 no-op, 1 left, 2 up, 3 right, 4 down,
//!   5 fire ([`Action`]); games ignore the ones they do not use (as `use_minimal_action_set=False`).
//!   The index is rounded and clamped into `0..=5`; NaN is a no-op.
//! - Sticky actions: with probability [`Settings::sticky_action_prob`] (0.1) the previous action is
//!   applied instead of the chosen one. As in the reference, `reset` keeps the previous action, so a
//!   sticky action can carry into the next episode (the first action ever is a no-op).
//! - Difficulty ramping ([`Settings::difficulty_ramping`], on): each game speeds up as in the
//!   reference (see the game files).
//! - Episode end: a game over is terminal (discount 0). An episode still running after
//!   [`Settings::time_limit`] agent steps (2500: the paper's Table A.1) is truncated (`is_last`, not
//!   `is_terminal`). Freeway ends itself on its 2501st step, as the reference does (its clock counts
//!   2500 frames down and ends the game when it goes below zero), as a game over; under the default
//!   limit of 2500 a freeway episode is therefore truncated at step 2500 instead (the paper's
//!   setting). With `time_limit: None` freeway lasts 2501 steps and ends terminal, as the package.
//! - Randomness: each env owns a seeded [`SplitMix64`]; `reset(seed)` reseeds it. The random
//!   streams cannot equal numpy's; the distributions are the reference's.
//! - Stepping after `is_last` returns the last observation again with reward 0; call `reset`.
//!
//! Beyond the package (deliberately): the time limit, `reset(seed)` reseeding, the action decoding
//! above and the `vision` rendering (the package has none of these); the random streams.
//!
//! **Observations.** `proprio`: the 10×10×C boolean grid as f32 0/1 in H, W, C order (the
//! reference's `state()`), channels in the reference order (`env.env.channels`): [`CHANNELS`].
//! `vision`: a 32×32 RGB u8 image (H, W, C): grid cell (row r, column c) is the 3×3 block of pixels
//! rows `1+3r..4+3r`, columns `1+3c..4+3c`, inside a 1-pixel black border. A cell where several
//! channels are active takes the colour of the one drawn last in its game's [`Game::DRAW_ORDER`]:
//! background marks (bricks, gauges, trails) first, then the objects, the player last, so that the
//! ball in the brick rows or a chicken beside a car's trail stays visible (the orders are listed in
//! the game files). A cell with no active channel is black. Channel colours ([`PALETTE`], the
//! Tableau-10 colours, by channel index):
//!
//! | channel | RGB | | channel | RGB |
//! |---|---|---|---|---|
//! | 0 | (31, 119, 180) blue | | 5 | (140, 86, 75) brown |
//! | 1 | (255, 127, 14) orange | | 6 | (227, 119, 194) pink |
//! | 2 | (44, 160, 44) green | | 7 | (127, 127, 127) grey |
//! | 3 | (214, 39, 40) red | | 8 | (188, 189, 34) olive |
//! | 4 | (148, 103, 189) purple | | 9 | (23, 190, 207) cyan |
use proto::config::ObsMode;
use proto::control::{ActionSpec, ObsSpec};
use proto::rng::SplitMix64;

use super::{Env, EnvError, Observation, Step, StepInfo};

mod asterix;
mod breakout;
mod freeway;
mod seaquest;
mod space_invaders;
#[cfg(test)]
mod trajectory_check;

pub use asterix::Asterix;
pub use breakout::Breakout;
pub use freeway::Freeway;
pub use seaquest::Seaquest;
pub use space_invaders::SpaceInvaders;

/// Env ids of this family that this build hosts.
pub const IDS: &[&str] = &["minatar/asterix", "minatar/breakout", "minatar/freeway", "minatar/seaquest", "minatar/space_invaders"];

/// Channel names per game, in the reference order, by game name.
pub const CHANNELS: &[(&str, &[&str])] = &[
    ("asterix", Asterix::CHANNELS),
    ("breakout", Breakout::CHANNELS),
    ("freeway", Freeway::CHANNELS),
    ("seaquest", Seaquest::CHANNELS),
    ("space_invaders", SpaceInvaders::CHANNELS),
];

/// The grid is `GRID` × `GRID` cells.
pub const GRID: usize = 10;
/// Side of the `vision` image in pixels: 10 cells of 3 pixels and a 1-pixel border.
pub const IMAGE_SIZE: usize = 32;
/// Pixels per cell side in the `vision` image.
const CELL_PIXELS: usize = 3;
/// `vision` colour of each channel index (Tableau 10).
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// Makes `minatar/<name>` with the reference defaults; `None` if this family has no env of that name.
pub fn make(name: &str, obs: ObsMode) -> Option<Result<Box<dyn Env>, EnvError>> {
    let settings = Settings::default();
    let env: Box<dyn Env> = match name {
        "asterix" => Box::new(MinAtar::<Asterix>::new(settings, obs)),
        "breakout" => Box::new(MinAtar::<Breakout>::new(settings, obs)),
        "freeway" => Box::new(MinAtar::<Freeway>::new(settings, obs)),
        "seaquest" => Box::new(MinAtar::<Seaquest>::new(settings, obs)),
        "space_invaders" => Box::new(MinAtar::<SpaceInvaders>::new(settings, obs)),
        _ => return None,
    };
    Some(Ok(env))
}

/// The reference's action set, in its index order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Noop,
    Left,
    Up,
    Right,
    Down,
    Fire,
}

impl Action {
    pub const ALL: [Action; 6] = [Action::Noop, Action::Left, Action::Up, Action::Right, Action::Down, Action::Fire];

    /// The move as (columns, rows), rows growing downwards: one cell for left, right, up and
    /// down, none otherwise. A table, so that games move without a branch on the action (a
    /// random policy's action is a branch no predictor learns).
    #[inline(always)]
    pub(crate) fn offset(self) -> (i32, i32) {
        const OFFSETS: [(i32, i32); 6] = [(0, 0), (-1, 0), (0, -1), (1, 0), (0, 1), (0, 0)];
        OFFSETS[self as usize]
    }

    /// The action of index `action[0]`, rounded and clamped into `0..=5` (NaN or empty: no-op).
    pub fn from_env_action(action: &[f32]) -> Action {
        let i = action.first().copied().unwrap_or(0.0);
        if i.is_nan() {
            return Action::Noop;
        }
        Action::ALL[round_clamped(i)]
    }
}

/// `i.round().clamp(0.0, 5.0) as usize` for a non-NaN `i`, without the libm call `round` is on
/// baseline x86-64 (a per-step cost): `i as i32` truncates (exact for |i| < 2³¹; larger values
/// saturate and clamp the same way) and `i − trunc(i)` is exact, so rounding half away from zero
/// is a comparison of that fraction with ±0.5. Equal to the `round` form on every f32 (checked on
/// all 2³² bit patterns when written; `the_fast_rounding_equals_round_then_clamp` keeps a sample).
fn round_clamped(i: f32) -> usize {
    let t = i as i32;
    let frac = i - t as f32;
    t.saturating_add((frac >= 0.5) as i32 - (frac <= -0.5) as i32).clamp(0, 5) as usize
}

/// How a MinAtar env behaves beyond its game rules; `Default` is the reference's (and the paper's).
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// Probability that the previous action is applied instead of the chosen one. Reference: 0.1.
    pub sticky_action_prob: f64,
    /// Whether the game speeds up as it goes. Reference: on.
    pub difficulty_ramping: bool,
    /// Agent steps after which a running episode is truncated; `None`: only the game ends it.
    /// Default 2500 (the paper, Table A.1).
    pub time_limit: Option<u32>,
}

impl Default for Settings {
    fn default() -> Self {
        Self { sticky_action_prob: 0.1, difficulty_ramping: true, time_limit: Some(2500) }
    }
}

/// The game's random source: a seeded SplitMix64.
pub struct Dice {
    rng: SplitMix64,
    /// Every draw, for the trajectory check against the reference (tests only).
    #[cfg(test)]
    log: Option<Vec<Draw>>,
}

/// One random draw, as the trajectory check replays it into the reference.
#[cfg(test)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Draw {
    Uniform(f64),
    Below(usize),
}

impl Dice {
    pub(crate) fn new(seed: u64) -> Self {
        Self {
            rng: SplitMix64::new(seed),
            #[cfg(test)]
            log: None,
        }
    }

    /// Uniform in `[0, 1)` with 53 bits.
    pub(crate) fn uniform(&mut self) -> f64 {
        let u = (self.rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        #[cfg(test)]
        if let Some(log) = &mut self.log {
            log.push(Draw::Uniform(u));
        }
        u
    }

    /// True with probability `p`.
    pub(crate) fn chance(&mut self, p: f64) -> bool {
        self.uniform() < p
    }

    /// Uniform in `0..n`.
    pub(crate) fn below(&mut self, n: usize) -> usize {
        let k = self.rng.below(n);
        #[cfg(test)]
        if let Some(log) = &mut self.log {
            log.push(Draw::Below(k));
        }
        k
    }
}

/// Where a game draws itself: 10×10 cells of C channels, H, W, C order.
pub trait Canvas {
    /// Marks `(row, col)` in `channel`; cells off the grid are ignored (callers draw trails
    /// that may fall off it).
    fn set(&mut self, row: i32, col: i32, channel: usize);

    /// Marks, in `channel`, the cells of `row` whose bit in `cols` is set (bit c: column c).
    fn mark_bits(&mut self, row: usize, channel: usize, cols: u16) {
        for col in 0..GRID {
            if cols & (1 << col) != 0 {
                self.set(row as i32, col as i32, channel);
            }
        }
    }
}

/// The 10×10×C boolean grid a game draws itself on, H, W, C order.
pub struct Grid {
    channels: usize,
    cells: Vec<bool>,
}

impl Grid {
    pub(crate) fn new(channels: usize) -> Self {
        Self { channels, cells: vec![false; GRID * GRID * channels] }
    }

    pub(crate) fn clear(&mut self) {
        self.cells.fill(false);
    }

    pub fn get(&self, row: usize, col: usize, channel: usize) -> bool {
        self.cells[(row * GRID + col) * self.channels + channel]
    }

    pub fn channels(&self) -> usize {
        self.channels
    }

    /// All cells, H, W, C order.
    pub fn cells(&self) -> &[bool] {
        &self.cells
    }

    /// The active cells of `channel` as (row, col), row-major.
    pub fn active(&self, channel: usize) -> Vec<(usize, usize)> {
        (0..GRID * GRID).filter(|i| self.cells[i * self.channels + channel]).map(|i| (i / GRID, i % GRID)).collect()
    }

    /// The `vision` rendering (see the module header), channels drawn in `order`, back to front.
    fn render(&self, order: &[usize], out: &mut Vec<u8>) {
        out.clear();
        out.resize(IMAGE_SIZE * IMAGE_SIZE * 3, 0);
        for cell in 0..GRID * GRID {
            let flags = &self.cells[cell * self.channels..(cell + 1) * self.channels];
            let Some(&channel) = order.iter().rev().find(|&&c| flags[c]) else { continue };
            let (row, col) = (cell / GRID, cell % GRID);
            for py in 1 + CELL_PIXELS * row..1 + CELL_PIXELS * (row + 1) {
                for px in 1 + CELL_PIXELS * col..1 + CELL_PIXELS * (col + 1) {
                    out[(py * IMAGE_SIZE + px) * 3..][..3].copy_from_slice(&PALETTE[channel]);
                }
            }
        }
    }
}

impl Canvas for Grid {
    fn set(&mut self, row: i32, col: i32, channel: usize) {
        if (0..GRID as i32).contains(&row) && (0..GRID as i32).contains(&col) {
            self.cells[(row as usize * GRID + col as usize) * self.channels + channel] = true;
        }
    }
}

/// The `proprio` observation kept as the bytes of a step record: the grid as f32 0/1
/// little-endian, H, W, C order (what [`Observation::write_bytes`] makes of the grid's vector,
/// without the vector). A step draws the game as bit planes ([`Planes`]: 100 bits per channel)
/// and rewrites only the values whose bit changed since the bytes were last written, so a step
/// touches the cells that changed, not all 4·100·C bytes.
struct ProprioBytes {
    /// The observation; always the values of `shown`.
    bytes: Vec<u8>,
    /// What `bytes` shows, as bit planes.
    shown: Planes,
}

impl ProprioBytes {
    fn new(channels: usize) -> Self {
        assert!(channels <= MAX_CHANNELS, "a MinAtar grid has at most {MAX_CHANNELS} channels");
        Self { bytes: vec![0; 4 * GRID * GRID * channels], shown: Planes::default() }
    }

    /// Draws `game` and brings the bytes up to date with the drawing.
    #[inline]
    fn redraw<G: Game>(&mut self, game: &G) {
        let channels = G::CHANNELS.len();
        let mut now = Planes::default();
        game.draw(&mut now);
        for (channel, (now, shown)) in now.0.iter().zip(&mut self.shown.0).enumerate().take(channels) {
            for (word, (&now, shown)) in now.iter().zip(shown).enumerate() {
                let mut changed = now ^ *shown;
                while changed != 0 {
                    let bit = changed.trailing_zeros();
                    changed &= changed - 1;
                    let value = 4 * ((64 * word + bit as usize) * channels + channel);
                    let on = (now >> bit) as u32 & 1;
                    self.bytes[value..value + 4].copy_from_slice(&(on * 1.0f32.to_bits()).to_le_bytes());
                }
                *shown = now;
            }
        }
    }
}

/// The most channels a MinAtar game has (seaquest's 10).
const MAX_CHANNELS: usize = 10;

/// A drawing as one bit plane per channel: cell (row, col) of channel `c` is bit `i % 64` of
/// word `i / 64` of plane `c`, `i = row * GRID + col` (two 64-bit words, not one `u128`, so that a
/// mark is one OR into one word).
#[derive(Default, Clone, Copy)]
struct Planes([[u64; 2]; MAX_CHANNELS]);

impl Canvas for Planes {
    #[inline(always)]
    fn set(&mut self, row: i32, col: i32, channel: usize) {
        if (0..GRID as i32).contains(&row) && (0..GRID as i32).contains(&col) {
            let cell = row as usize * GRID + col as usize;
            self.0[channel][cell / 64] |= 1 << (cell % 64);
        }
    }

    #[inline(always)]
    fn mark_bits(&mut self, row: usize, channel: usize, cols: u16) {
        if row < GRID {
            // A row's 10 bits may straddle the two words.
            let bits = ((cols & ROW_BITS) as u128) << (row * GRID);
            let plane = &mut self.0[channel];
            plane[0] |= bits as u64;
            plane[1] |= (bits >> 64) as u64;
        }
    }
}

/// The bits of a row's columns in a [`Canvas::mark_bits`] mask.
pub(crate) const ROW_BITS: u16 = (1 << GRID) - 1;

/// One MinAtar game: its state and rules, without sticky actions or time limits.
pub trait Game: Send + Sized + 'static {
    /// Channel names in the reference order (`env.env.channels`).
    const CHANNELS: &'static [&'static str];
    /// Channel indices back to front, for the `vision` rendering.
    const DRAW_ORDER: &'static [usize];
    /// A new game, as the reference's `reset`.
    fn new(ramping: bool, dice: &mut Dice) -> Self;
    /// One frame under `action`: the reward, and whether the game is over.
    fn act(&mut self, action: Action, dice: &mut Dice) -> (u32, bool);
    /// Marks the game's objects on `grid` (cleared by the caller).
    fn draw(&self, grid: &mut impl Canvas);
}

/// A MinAtar game as an [`Env`]: sticky actions, the time limit and the observation.
pub struct MinAtar<G: Game> {
    /// Sticky actions, ramping and the time limit; read at `reset` and at each step.
    pub settings: Settings,
    obs: ObsMode,
    game: G,
    /// The game's random draws.
    dice: Dice,
    /// Whether an action sticks; separate from the game's draws, as in the reference.
    sticky: Dice,
    /// The action applied last; kept across `reset`, as the reference does.
    last_action: Action,
    /// Agent steps since `reset`.
    steps: u32,
    /// `Some(terminal)` once the episode has ended.
    ended: Option<bool>,
    grid: Grid,
    /// The `proprio` observation bytes [`Env::step_into`] returns, kept between steps.
    proprio: ProprioBytes,
}

impl<G: Game> MinAtar<G> {
    pub fn new(settings: Settings, obs: ObsMode) -> Self {
        let mut dice = Dice::new(0);
        let game = G::new(settings.difficulty_ramping, &mut dice);
        Self {
            settings,
            obs,
            game,
            dice,
            sticky: Dice::new(1),
            last_action: Action::Noop,
            steps: 0,
            ended: None,
            grid: Grid::new(G::CHANNELS.len()),
            proprio: ProprioBytes::new(G::CHANNELS.len()),
        }
    }

    /// The game's current 10×10×C grid.
    pub fn grid(&mut self) -> &Grid {
        self.grid.clear();
        self.game.draw(&mut self.grid);
        &self.grid
    }

    /// The game itself, for tests that inspect its state.
    pub fn game(&self) -> &G {
        &self.game
    }

    /// The observation as the bytes of a step record (equal to `self.observation().write_bytes`):
    /// `proprio` redrawn in the env's own bytes, `vision` rendered into `scratch`.
    #[inline]
    fn observation_bytes<'a>(&'a mut self, scratch: &'a mut Vec<u8>) -> &'a [u8] {
        match self.obs {
            ObsMode::Proprio => {
                self.proprio.redraw(&self.game);
                &self.proprio.bytes
            }
            ObsMode::Vision => {
                self.grid.clear();
                self.game.draw(&mut self.grid);
                self.grid.render(G::DRAW_ORDER, scratch);
                scratch
            }
        }
    }

    fn observation(&mut self) -> Observation {
        self.grid.clear();
        self.game.draw(&mut self.grid);
        match self.obs {
            ObsMode::Proprio => Observation::Vector(self.grid.cells.iter().map(|&on| on as u8 as f32).collect()),
            ObsMode::Vision => {
                let mut pixels = Vec::new();
                self.grid.render(G::DRAW_ORDER, &mut pixels);
                Observation::Image(pixels)
            }
        }
    }

    /// `reset` but for the observation.
    fn start(&mut self, seed: u64) -> StepInfo {
        let mut seeds = SplitMix64::new(seed);
        #[cfg(test)]
        let logging = self.dice.log.is_some();
        self.dice = Dice::new(seeds.next_u64());
        self.sticky = Dice::new(seeds.next_u64());
        #[cfg(test)]
        if logging {
            self.dice.log = Some(Vec::new());
        }
        self.game = G::new(self.settings.difficulty_ramping, &mut self.dice);
        self.steps = 0;
        self.ended = None;
        StepInfo { reward: 0.0, discount: 1.0, is_first: true, is_last: false, is_terminal: false, success: None }
    }

    /// `step` but for the observation.
    #[inline]
    fn advance(&mut self, action: &[f32]) -> StepInfo {
        if let Some(terminal) = self.ended {
            let discount = if terminal { 0.0 } else { 1.0 };
            return StepInfo { reward: 0.0, discount, is_first: false, is_last: true, is_terminal: terminal, success: None };
        }
        let chosen = Action::from_env_action(action);
        let action = if self.sticky.chance(self.settings.sticky_action_prob) { self.last_action } else { chosen };
        self.last_action = action;
        let (reward, over) = self.game.act(action, &mut self.dice);
        self.steps += 1;
        let truncated = !over && self.settings.time_limit.is_some_and(|limit| self.steps >= limit);
        if over || truncated {
            self.ended = Some(over);
        }
        StepInfo {
            reward: reward as f32,
            discount: if over { 0.0 } else { 1.0 },
            is_first: false,
            is_last: over || truncated,
            is_terminal: over,
            success: None,
        }
    }
}

impl<G: Game> Env for MinAtar<G> {
    fn obs_spec(&self) -> ObsSpec {
        match self.obs {
            ObsMode::Proprio => ObsSpec::Vector { dim: (GRID * GRID * G::CHANNELS.len()) as u32 },
            ObsMode::Vision => ObsSpec::Image { height: IMAGE_SIZE as u32, width: IMAGE_SIZE as u32, channels: 3 },
        }
    }

    fn action_spec(&self) -> ActionSpec {
        ActionSpec::Discrete { n: Action::ALL.len() as u32 }
    }

    fn reset(&mut self, seed: u64) -> Step {
        let info = self.start(seed);
        info.with_obs(self.observation())
    }

    fn step(&mut self, action: &[f32]) -> Step {
        let info = self.advance(action);
        info.with_obs(self.observation())
    }

    fn reset_into<'a>(&'a mut self, seed: u64, scratch: &'a mut Vec<u8>) -> (StepInfo, &'a [u8]) {
        let info = self.start(seed);
        (info, self.observation_bytes(scratch))
    }

    fn step_into<'a>(&'a mut self, action: &[f32], scratch: &'a mut Vec<u8>) -> (StepInfo, &'a [u8]) {
        let info = self.advance(action);
        (info, self.observation_bytes(scratch))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn breakout(settings: Settings, obs: ObsMode) -> MinAtar<Breakout> {
        MinAtar::new(settings, obs)
    }

    fn no_sticky() -> Settings {
        Settings { sticky_action_prob: 0.0, ..Settings::default() }
    }

    #[test]
    fn the_registry_makes_five_games_with_six_actions_and_the_reference_channel_counts() {
        for (id, channels) in IDS.iter().zip([4, 4, 7, 10, 6]) {
            let name = id.strip_prefix("minatar/").unwrap();
            let env = make(name, ObsMode::Proprio).unwrap().unwrap();
            assert_eq!(env.obs_spec(), ObsSpec::Vector { dim: 100 * channels }, "{id}");
            assert_eq!(env.action_spec(), ActionSpec::Discrete { n: 6 }, "{id}");
            let env = make(name, ObsMode::Vision).unwrap().unwrap();
            assert_eq!(env.obs_spec(), ObsSpec::Image { height: 32, width: 32, channels: 3 }, "{id}");
            assert_eq!(CHANNELS.iter().find(|(g, _)| *g == name).unwrap().1.len(), channels as usize);
        }
        assert!(make("pong", ObsMode::Proprio).is_none());
    }

    #[test]
    fn action_indices_are_rounded_and_clamped_and_nan_is_a_no_op() {
        let cases = [(&[0.4f32][..], Action::Noop), (&[0.6], Action::Left), (&[4.9], Action::Fire), (&[17.0], Action::Fire)];
        for (a, expect) in cases {
            assert_eq!(Action::from_env_action(a), expect, "{a:?}");
        }
        assert_eq!(Action::from_env_action(&[-3.0]), Action::Noop);
        assert_eq!(Action::from_env_action(&[f32::NAN]), Action::Noop);
        assert_eq!(Action::from_env_action(&[]), Action::Noop);
    }

    #[test]
    fn step_into_gives_the_bytes_of_step_s_observation_in_every_game_and_mode_across_episodes() {
        fn check<G: Game>(obs: ObsMode) {
            let mut by_value = MinAtar::<G>::new(Settings::default(), obs);
            let mut into = MinAtar::<G>::new(Settings::default(), obs);
            let (mut rng, mut expected) = (SplitMix64::new(5), Vec::new());
            let (mut last, mut episodes, mut ends_seen, mut after_end) = (true, 0, 0, 0);
            for t in 0..6000 {
                // The scratch buffer holds no earlier output: fresh, or garbage of any length.
                let mut scratch = vec![0xab; rng.below(5000)];
                let (step, info, bytes) = if last {
                    let seed = rng.next_u64();
                    episodes += 1;
                    ends_seen = 0;
                    let (info, bytes) = into.reset_into(seed, &mut scratch);
                    (by_value.reset(seed), info, bytes.to_vec())
                } else {
                    let action = [rng.below(6) as f32];
                    after_end += by_value.ended.is_some() as u32;
                    if t % 7 == 0 {
                        // A by-value step between fast ones leaves the fast path's bytes right.
                        let step = into.step(&action);
                        let mut bytes = Vec::new();
                        step.obs.write_bytes(&mut bytes);
                        (by_value.step(&action), step.info(), bytes)
                    } else {
                        let (info, bytes) = into.step_into(&action, &mut scratch);
                        (by_value.step(&action), info, bytes.to_vec())
                    }
                };
                step.obs.write_bytes(&mut expected);
                assert_eq!((info, &bytes), (step.info(), &expected), "{:?} {obs:?} step {t}", G::CHANNELS);
                // Every other episode, a step after its end, which repeats the last observation.
                ends_seen += step.is_last as u32;
                last = ends_seen > episodes % 2;
            }
            assert!(episodes >= 3 && after_end >= 1, "{:?}: {episodes} episodes, {after_end} steps after an end", G::CHANNELS);
        }
        for obs in [ObsMode::Proprio, ObsMode::Vision] {
            check::<Asterix>(obs);
            check::<Breakout>(obs);
            check::<Freeway>(obs);
            check::<Seaquest>(obs);
            check::<SpaceInvaders>(obs);
        }
    }

    #[test]
    fn proprio_step_into_gives_the_env_s_own_bytes_and_leaves_the_scratch_alone() {
        let mut env = MinAtar::<Seaquest>::new(Settings::default(), ObsMode::Proprio);
        let mut scratch = Vec::new();
        let (_, bytes) = env.reset_into(0, &mut scratch);
        assert_eq!(bytes.len(), 4000);
        for t in 0..100 {
            let (_, bytes) = env.step_into(&[(t % 6) as f32], &mut scratch);
            assert_eq!(bytes.len(), 4000);
        }
        assert!(scratch.is_empty());
    }

    #[test]
    fn the_fast_rounding_equals_round_then_clamp() {
        let mut xs: Vec<f32> = (-400..=400).map(|k| k as f32 / 16.0).collect();
        xs.extend([f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN, f32::MIN_POSITIVE, -0.0]);
        xs.extend([2147483648.0, -2147483904.0, 8388609.0, 4194304.5, -4194304.5]);
        for k in -8..=8 {
            let half = k as f32 + 0.5;
            xs.extend([half, f32::from_bits(half.to_bits() + 1), f32::from_bits(half.to_bits() - 1)]);
        }
        for x in xs {
            assert_eq!(round_clamped(x), x.round().clamp(0.0, 5.0) as usize, "{x:e}");
        }
    }

    #[test]
    fn reset_starts_an_episode_and_the_same_seed_replays_it() {
        let play = |seed| {
            let mut env = MinAtar::<Asterix>::new(Settings::default(), ObsMode::Proprio);
            let first = env.reset(seed);
            assert!(first.is_first && !first.is_last && first.reward == 0.0 && first.discount == 1.0);
            (0..200).map(|t| env.step(&[(t % 6) as f32])).collect::<Vec<_>>()
        };
        assert_eq!(play(7), play(7));
        assert_ne!(play(7), play(8));
    }

    #[test]
    fn a_game_over_is_terminal_with_discount_0_and_later_steps_repeat_the_end() {
        let mut env = breakout(no_sticky(), ObsMode::Proprio);
        env.reset(0);
        let start_col = env.game.ball_col();
        let mut steps = 0;
        let last = loop {
            let s = env.step(&[0.0]);
            steps += 1;
            if s.is_last {
                break s;
            }
            assert!(s.discount == 1.0 && !s.is_terminal);
        };
        // From column 0 the ball misses the idle paddle on its 6th step; from column 9 it comes
        // down onto it, breaks a brick and misses on the 16th (as in the package).
        let expected = if start_col == 0 { 6 } else { 16 };
        assert_eq!((steps, last.is_terminal, last.discount), (expected, true, 0.0));
        let again = env.step(&[0.0]);
        assert_eq!((again.is_last, again.is_terminal, again.reward, &again.obs), (true, true, 0.0, &last.obs));
    }

    #[test]
    fn episodes_are_truncated_after_2500_steps_and_freeway_ends_itself_on_its_2501st() {
        let length = |time_limit| {
            let mut env = MinAtar::<Freeway>::new(Settings { time_limit, ..Settings::default() }, ObsMode::Proprio);
            env.reset(3);
            let mut t = 0;
            loop {
                let s = env.step(&[0.0]);
                t += 1;
                if s.is_last {
                    return (t, s.is_terminal, s.discount);
                }
            }
        };
        assert_eq!(length(Some(2500)), (2500, false, 1.0));
        assert_eq!(length(None), (2501, true, 0.0));
        assert_eq!(length(Some(10)), (10, false, 1.0));
    }

    #[test]
    fn a_sticky_action_repeats_the_previous_one_even_across_reset() {
        let mut env = breakout(no_sticky(), ObsMode::Proprio);
        env.reset(0);
        env.step(&[3.0]);
        assert_eq!(env.game.paddle(), 5);
        env.settings.sticky_action_prob = 1.0;
        env.reset(1);
        env.step(&[1.0]);
        assert_eq!(env.game.paddle(), 5, "the right from the last episode stuck");
        let mut fresh = breakout(Settings { sticky_action_prob: 1.0, ..Settings::default() }, ObsMode::Proprio);
        fresh.reset(0);
        fresh.step(&[1.0]);
        assert_eq!(fresh.game.paddle(), 4, "the first action ever sticks as a no-op");
    }

    #[test]
    fn actions_stick_with_probability_0_1_by_default() {
        let mut env = breakout(Settings::default(), ObsMode::Proprio);
        env.reset(0);
        let trials = 40_000;
        let mut stuck = 0;
        for t in 0..trials {
            if t % 5 == 0 {
                env.reset(t);
            }
            env.last_action = Action::Noop;
            env.step(&[2.0]);
            stuck += (env.last_action == Action::Noop) as u32;
        }
        let p = stuck as f64 / trials as f64;
        assert!((p - 0.1).abs() < 0.006, "sticky fraction {p}");
    }

    #[test]
    fn proprio_observations_are_the_grid_as_0_or_1_in_hwc_order() {
        let mut env = breakout(no_sticky(), ObsMode::Proprio);
        let Observation::Vector(v) = env.reset(0).obs else { panic!("a vector") };
        assert_eq!(v.len(), 400);
        assert!(v.iter().all(|&x| x == 0.0 || x == 1.0));
        let at = |row: usize, col: usize, ch: usize| v[(row * 10 + col) * 4 + ch];
        assert_eq!(at(9, 4, 0), 1.0, "paddle");
        assert!(at(3, 0, 1) + at(3, 9, 1) == 1.0, "ball");
        assert!((0..10).all(|c| at(1, c, 3) == 1.0 && at(4, c, 3) == 0.0), "bricks");
        assert_eq!(v.iter().sum::<f32>(), 33.0);
    }

    #[test]
    fn vision_draws_each_cell_as_a_3x3_block_in_its_channel_colour_with_the_player_on_top() {
        let mut env = breakout(no_sticky(), ObsMode::Vision);
        let Observation::Image(px) = env.reset(0).obs else { panic!("an image") };
        assert_eq!(px.len(), 32 * 32 * 3);
        let pixel = |y: usize, x: usize| [px[(y * 32 + x) * 3], px[(y * 32 + x) * 3 + 1], px[(y * 32 + x) * 3 + 2]];
        let cell = |row: usize, col: usize| {
            let c = pixel(1 + 3 * row, 1 + 3 * col);
            for dy in 0..3 {
                for dx in 0..3 {
                    assert_eq!(pixel(1 + 3 * row + dy, 1 + 3 * col + dx), c, "cell ({row}, {col}) is one colour");
                }
            }
            c
        };
        assert_eq!(cell(9, 4), PALETTE[0], "paddle");
        assert_eq!(cell(1, 0), PALETTE[3], "brick");
        assert_eq!(cell(5, 5), [0, 0, 0], "empty");
        let ball_col = if env.game.ball_col() == 0 { 0 } else { 9 };
        assert_eq!(cell(3, ball_col), PALETTE[1], "the ball is drawn over its trail and the brick it starts in");
        for i in 0..32 {
            for p in [pixel(0, i), pixel(31, i), pixel(i, 0), pixel(i, 31)] {
                assert_eq!(p, [0, 0, 0], "border");
            }
        }
        // Seaquest: the submarine's front over a diver, a diver over a trail.
        let mut grid = Grid::new(10);
        grid.set(4, 4, 9);
        grid.set(4, 4, 0);
        grid.set(5, 5, 3);
        grid.set(5, 5, 9);
        let mut out = Vec::new();
        grid.render(Seaquest::DRAW_ORDER, &mut out);
        let colour = |row: usize, col: usize| &out[((1 + 3 * row) * 32 + 1 + 3 * col) * 3..][..3];
        assert_eq!((colour(4, 4), colour(5, 5)), (&PALETTE[0][..], &PALETTE[9][..]));
    }

    #[test]
    fn each_draw_order_covers_every_channel_once_with_the_player_last() {
        fn check<G: Game>() {
            let mut order = G::DRAW_ORDER.to_vec();
            assert_eq!(order.last(), Some(&0), "{:?}", G::CHANNELS);
            order.sort();
            assert_eq!(order, (0..G::CHANNELS.len()).collect::<Vec<_>>(), "{:?}", G::CHANNELS);
        }
        check::<Asterix>();
        check::<Breakout>();
        check::<Freeway>();
        check::<Seaquest>();
        check::<SpaceInvaders>();
    }
}
