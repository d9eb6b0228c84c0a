//! `toy/maze`: a native grid maze with a sparse goal, for studying why offline model-based agents
//! degrade where online ones do not.
//!
//! The agent starts on `S` in the top-left corner of the fixed [`LAYOUT`] ([`WIDTH`] × [`HEIGHT`]
//! cells, `#` wall, `.` free) and moves one cell per step: action 0 up, 1 right, 2 down, 3 left. A
//! move into a wall or off the grid keeps the cell. Entering `G` in the bottom-right corner gives
//! reward 1 and ends the episode as terminal (discount 0); every other step gives 0. Episodes are
//! truncated (`is_last`, not terminal) after [`TIME_LIMIT`] steps.
//!
//! - Actions: the index `i` in `action[0]` (the discrete convention of every env here, as
//!   MinAtar's), rounded and clamped into `0..=3`; NaN or an empty action moves nowhere (the step
//!   still counts).
//! - Observation: the one-hot of the agent's cell over all `WIDTH * HEIGHT` cells (row-major, index
//!   `y * WIDTH + x`; wall cells are never set), then the fraction of time left
//!   `(TIME_LIMIT - t) / TIME_LIMIT`, as the corridor's: `WIDTH * HEIGHT + 1` = 31 values.
//! - `reset` always starts on `S` (the seed is not used). Stepping after `is_last` changes nothing
//!   and returns the last observation with reward 0; call `reset`.
//!
//! **Why this shape.** The hypothesis under study (paper Sec. 4.1): offline model-based RL degrades
//! when the state space is larger than what a converged online agent's data covers, and the goal is
//! sparse. A converged online agent walks a shortest path and ends the episode at `G`, so its late
//! data holds almost only the path's cells; the cells off it stay reachable, but it has stopped
//! visiting them. An offline agent trained on those data whose policy drifts by one wrong turn
//! leaves the path and meets states its world model has seen only in the early, exploratory data.
//! - The first wrong turn is at `S` itself: right, into a 5-cell branch ending in a dead end at
//!   (4, 1); a second dead end, (0, 4), hangs off the middle of the path.
//! - From (1, 3) on there are two routes of equal length to `G` (a loop of 8 cells, and a square
//!   of 4 before `G`), so the
//!   Active's data ends up concentrated on whichever one its policy settles on.
//! - Shortest path [`SHORTEST_PATH`] = 9 moves; 20 free cells, 6 of them on no shortest path.
//! - The reward is sparse (only at `G`) but must be findable by chance, or no agent learns anything
//!   at CPU scale: a uniformly random policy reaches `G` within [`TIME_LIMIT`] = 50 steps in 10.0 %
//!   of episodes (exact, from the walk's distribution over the cells; 10.2 % in 20,000 Monte Carlo
//!   episodes of seed `0x6d617a65`; both checked in
//!   `a_random_policy_reaches_the_goal_in_about_one_episode_in_ten`), about 2 goal visits per
//!   1000 random steps — the rate of `toy/corridor` (2.0), which the `tiny` agent solves in under
//!   2000 env steps.
//!
//! The first layout tried (variant v1, docs/results.md) was a 9 × 9 tree with a 16-move path and
//! a 300-step limit: its goal rate per random step is 6 times lower, and no Active pilot learned it
//! within 8000 env steps.
//!
//! ```text
//! S...#
//! .##..
//! ..###
//! #...#
//! ..#..
//! #...G
//! ```
//!
//! A shortest path: down 2, right, down, right 2, down, right, down.
use proto::control::{ActionSpec, ObsSpec};

use super::{Env, Observation, Step};

pub const WIDTH: usize = 5;
pub const HEIGHT: usize = 6;
pub const TIME_LIMIT: u32 = 50;

/// The maze, row by row from the top (`y` = 0): `#` wall, `.` free, `S` start, `G` goal.
pub const LAYOUT: [&str; HEIGHT] = [
    "S...#", //
    ".##..", //
    "..###", //
    "#...#", //
    "..#..", //
    "#...G", //
];

/// The start cell `S`, as (x, y).
pub const START: (usize, usize) = (0, 0);
/// The goal cell `G`, as (x, y).
pub const GOAL: (usize, usize) = (4, 5);
/// Moves on a shortest path from [`START`] to [`GOAL`].
pub const SHORTEST_PATH: u32 = 9;
/// Free cells other than `S` and `G` with a single free neighbour.
pub const DEAD_ENDS: usize = 2;

/// The maze's rows ([`LAYOUT`]).
pub fn layout() -> &'static [&'static str] {
    &LAYOUT
}

/// Whether (x, y) is inside the grid and not a wall.
pub fn is_free(x: i64, y: i64) -> bool {
    (0..WIDTH as i64).contains(&x) && (0..HEIGHT as i64).contains(&y) && LAYOUT[y as usize].as_bytes()[x as usize] != b'#'
}

/// The moves of actions 0 up, 1 right, 2 down, 3 left, as (dx, dy) with y growing downwards.
pub const MOVES: [(i64, i64); 4] = [(0, -1), (1, 0), (0, 1), (-1, 0)];

#[derive(Debug, Clone)]
pub struct Maze {
    cell: (usize, usize),
    t: u32,
    /// The episode has ended (`is_last` was returned): further steps change nothing.
    over: bool,
}

impl Default for Maze {
    fn default() -> Self {
        Self { cell: START, t: 0, over: false }
    }
}

impl Maze {
    fn observation(&self) -> Observation {
        let mut v = vec![0.0f32; WIDTH * HEIGHT + 1];
        v[self.cell.1 * WIDTH + self.cell.0] = 1.0;
        v[WIDTH * HEIGHT] = TIME_LIMIT.saturating_sub(self.t) as f32 / TIME_LIMIT as f32;
        Observation::Vector(v)
    }

    /// The move of `action[0]`, rounded and clamped into `0..=3`; `None` for NaN or no value.
    fn decode(action: &[f32]) -> Option<(i64, i64)> {
        let i = *action.first()?;
        if i.is_nan() {
            return None;
        }
        Some(MOVES[i.round().clamp(0.0, 3.0) as usize])
    }
}

impl Env for Maze {
    fn obs_spec(&self) -> ObsSpec {
        ObsSpec::Vector { dim: (WIDTH * HEIGHT + 1) as u32 }
    }

    fn action_spec(&self) -> ActionSpec {
        ActionSpec::Discrete { n: 4 }
    }

    fn reset(&mut self, _seed: u64) -> Step {
        *self = Self::default();
        Step { obs: self.observation(), reward: 0.0, discount: 1.0, is_first: true, is_last: false, is_terminal: false }
    }

    fn step(&mut self, action: &[f32]) -> Step {
        if self.over {
            let arrived = self.cell == GOAL;
            let discount = if arrived { 0.0 } else { 1.0 };
            return Step { obs: self.observation(), reward: 0.0, discount, is_first: false, is_last: true, is_terminal: arrived };
        }
        if let Some((dx, dy)) = Self::decode(action) {
            let (x, y) = (self.cell.0 as i64 + dx, self.cell.1 as i64 + dy);
            if is_free(x, y) {
                self.cell = (x as usize, y as usize);
            }
        }
        self.t += 1;
        let arrived = self.cell == GOAL;
        let truncated = !arrived && self.t >= TIME_LIMIT;
        self.over = arrived || truncated;
        Step {
            obs: self.observation(),
            reward: if arrived { 1.0 } else { 0.0 },
            discount: if arrived { 0.0 } else { 1.0 },
            is_first: false,
            is_last: self.over,
            is_terminal: arrived,
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use proto::config::ObsMode;
    use proto::rng::SplitMix64;

    use super::*;

    const UP: f32 = 0.0;
    const RIGHT: f32 = 1.0;
    const DOWN: f32 = 2.0;
    const LEFT: f32 = 3.0;

    /// The one-hot index and the time value of an observation, checking it is a clean one-hot.
    fn decode_obs(step: &Step) -> (usize, f32) {
        let Observation::Vector(v) = &step.obs else { panic!("not a vector: {:?}", step.obs) };
        assert_eq!(v.len(), WIDTH * HEIGHT + 1);
        let ones: Vec<usize> = (0..WIDTH * HEIGHT).filter(|&i| v[i] == 1.0).collect();
        assert_eq!(ones.len(), 1, "exactly one cell set: {v:?}");
        assert!((0..WIDTH * HEIGHT).all(|i| v[i] == 0.0 || v[i] == 1.0));
        (ones[0], v[WIDTH * HEIGHT])
    }

    fn index((x, y): (usize, usize)) -> usize {
        y * WIDTH + x
    }

    /// Free neighbours of a free cell, in action order.
    fn neighbours((x, y): (usize, usize)) -> Vec<(usize, usize)> {
        MOVES.iter().map(|(dx, dy)| (x as i64 + dx, y as i64 + dy)).filter(|&(x, y)| is_free(x, y)).map(|(x, y)| (x as usize, y as usize)).collect()
    }

    fn free_cells() -> Vec<(usize, usize)> {
        (0..HEIGHT).flat_map(|y| (0..WIDTH).map(move |x| (x, y))).filter(|&(x, y)| is_free(x as i64, y as i64)).collect()
    }

    /// BFS from `S` that does not go through `G` (entering it ends the episode): each reached
    /// cell's predecessor.
    fn bfs() -> std::collections::HashMap<(usize, usize), Option<(usize, usize)>> {
        let mut prev = std::collections::HashMap::from([(START, None)]);
        let mut queue = VecDeque::from([START]);
        while let Some(c) = queue.pop_front() {
            if c == GOAL {
                continue;
            }
            for n in neighbours(c) {
                prev.entry(n).or_insert_with(|| {
                    queue.push_back(n);
                    Some(c)
                });
            }
        }
        prev
    }

    /// The shortest path's cells, `S` first, `G` last.
    fn shortest_path() -> Vec<(usize, usize)> {
        let prev = bfs();
        let mut path = vec![GOAL];
        while let Some(Some(p)) = prev.get(path.last().unwrap()) {
            path.push(*p);
        }
        path.reverse();
        path
    }

    /// The action index that moves from `a` to the neighbouring cell `b`.
    fn action_between(a: (usize, usize), b: (usize, usize)) -> f32 {
        let d = (b.0 as i64 - a.0 as i64, b.1 as i64 - a.1 as i64);
        MOVES.iter().position(|m| *m == d).unwrap() as f32
    }

    fn at(cell: (usize, usize), t: u32) -> Maze {
        Maze { cell, t, over: false }
    }

    /// BFS distances from `S` (not through `G`: entering it ends the episode).
    fn distances(from: (usize, usize)) -> std::collections::HashMap<(usize, usize), u32> {
        let mut dist = std::collections::HashMap::from([(from, 0)]);
        let mut queue = VecDeque::from([from]);
        while let Some(c) = queue.pop_front() {
            if c == GOAL && from != GOAL {
                continue;
            }
            for n in neighbours(c) {
                if !dist.contains_key(&n) {
                    dist.insert(n, dist[&c] + 1);
                    queue.push_back(n);
                }
            }
        }
        dist
    }

    #[test]
    fn the_layout_parses_with_one_start_one_goal_and_every_free_cell_reachable() {
        assert_eq!(layout().len(), HEIGHT);
        for row in layout() {
            assert_eq!(row.len(), WIDTH, "rectangular: {row:?}");
            assert!(row.bytes().all(|b| b"#.SG".contains(&b)), "{row:?}");
        }
        let find = |c: u8| -> Vec<(usize, usize)> {
            (0..HEIGHT).flat_map(|y| (0..WIDTH).map(move |x| (x, y))).filter(|&(x, y)| layout()[y].as_bytes()[x] == c).collect()
        };
        assert_eq!(find(b'S'), vec![START]);
        assert_eq!(find(b'G'), vec![GOAL]);
        let free = free_cells();
        assert_eq!(free.len(), 20);
        assert_eq!(bfs().len(), free.len(), "every free cell is reachable from S without passing G");
    }

    #[test]
    fn the_path_dead_ends_and_off_path_cells_are_as_documented() {
        let free = free_cells();
        let (from_s, from_g) = (distances(START), distances(GOAL));
        assert_eq!(from_s[&GOAL], SHORTEST_PATH);
        // A cell lies on some shortest path when its distances to S and to G add up to it.
        let off: Vec<(usize, usize)> = free.iter().copied().filter(|c| from_s[c] + from_g[c] != SHORTEST_PATH).collect();
        assert_eq!(off, vec![(1, 0), (2, 0), (3, 0), (3, 1), (4, 1), (0, 4)]);
        let dead_ends: Vec<(usize, usize)> = free.iter().copied().filter(|&c| c != START && c != GOAL && neighbours(c).len() == 1).collect();
        assert_eq!(dead_ends, vec![(4, 1), (0, 4)]);
        assert_eq!(dead_ends.len(), DEAD_ENDS);
        // Two loops (the two routes from (1, 3), and the square before G): two edges more than a tree.
        let edges: usize = free.iter().map(|&c| neighbours(c).len()).sum::<usize>() / 2;
        assert_eq!(edges, free.len() + 1);
        let on_both_routes = [(1, 3), (4, 5)];
        let route_a = [(2, 3), (3, 3), (3, 4), (4, 4)];
        let route_b = [(1, 4), (1, 5), (2, 5), (3, 5)];
        for c in on_both_routes.iter().chain(&route_a).chain(&route_b) {
            assert_eq!(from_s[c] + from_g[c], SHORTEST_PATH, "{c:?} is on a shortest path");
        }
    }

    #[test]
    fn a_move_into_a_wall_keeps_the_cell_and_the_observation() {
        let mut env = Maze::default();
        env.reset(0);
        let s = env.step(&[RIGHT]);
        assert_eq!(decode_obs(&s).0, index((1, 0)));
        // (1, 1) below is a wall.
        let s = env.step(&[DOWN]);
        assert_eq!(env.cell, (1, 0));
        assert_eq!(decode_obs(&s), (index((1, 0)), (TIME_LIMIT - 2) as f32 / TIME_LIMIT as f32));
        assert_eq!((s.reward, s.discount, s.is_last, s.is_terminal), (0.0, 1.0, false, false));
        // In the middle: (2, 3) has walls above and below.
        for (action, expect) in [(UP, (2, 3)), (DOWN, (2, 3)), (LEFT, (1, 3)), (RIGHT, (3, 3))] {
            let mut env = at((2, 3), 5);
            let s = env.step(&[action]);
            assert_eq!((env.cell, decode_obs(&s).0), (expect, index(expect)), "action {action}");
        }
        // The wall at (4, 0) ends the top corridor.
        let mut env = at((3, 0), 0);
        let s = env.step(&[RIGHT]);
        assert_eq!((env.cell, decode_obs(&s).0), ((3, 0), index((3, 0))));
    }

    #[test]
    fn moving_off_the_grid_edge_stays() {
        let cases = [((0, 0), UP), ((0, 0), LEFT), ((3, 0), UP), ((4, 1), RIGHT), ((0, 4), LEFT), ((1, 5), DOWN), ((4, 4), RIGHT), ((3, 5), DOWN)];
        for (cell, action) in cases {
            let mut env = at(cell, 7);
            let s = env.step(&[action]);
            assert_eq!(env.cell, cell, "{cell:?} action {action}");
            assert_eq!(decode_obs(&s), (index(cell), (TIME_LIMIT - 8) as f32 / TIME_LIMIT as f32));
            assert!(!s.is_last && s.reward == 0.0);
        }
    }

    #[test]
    fn walking_into_a_dead_end_and_back() {
        let mut env = Maze::default();
        env.reset(0);
        // The branch right of S: three cells, down one, right one, then walls.
        let into = [(RIGHT, (1, 0)), (RIGHT, (2, 0)), (RIGHT, (3, 0)), (DOWN, (3, 1)), (RIGHT, (4, 1))];
        for (a, cell) in into {
            let s = env.step(&[a]);
            assert_eq!(decode_obs(&s).0, index(cell));
            assert!(s.reward == 0.0 && !s.is_last);
        }
        assert_eq!(neighbours((4, 1)), vec![(3, 1)], "(4, 1) is a dead end");
        for action in [RIGHT, UP, DOWN] {
            env.step(&[action]);
            assert_eq!(env.cell, (4, 1));
        }
        for (a, cell) in [(LEFT, (3, 1)), (UP, (3, 0)), (LEFT, (2, 0)), (LEFT, (1, 0)), (LEFT, START)] {
            let s = env.step(&[a]);
            assert_eq!(decode_obs(&s).0, index(cell));
            assert!(s.reward == 0.0 && !s.is_last);
        }
        assert_eq!((env.cell, env.t), (START, 13));
    }

    #[test]
    fn a_shortest_action_sequence_reaches_the_goal_in_nine_steps_as_terminal() {
        let path = shortest_path();
        let actions: Vec<f32> = path.windows(2).map(|w| action_between(w[0], w[1])).collect();
        assert_eq!(actions.len() as u32, SHORTEST_PATH);
        let by_hand = [DOWN, DOWN, RIGHT, DOWN, RIGHT, RIGHT, DOWN, RIGHT, DOWN];
        for route in [actions.as_slice(), &by_hand[..]] {
            let mut env = Maze::default();
            assert!(env.reset(0).is_first);
            for (k, a) in route.iter().enumerate() {
                let s = env.step(&[*a]);
                if k + 1 < route.len() {
                    assert_eq!((s.reward, s.discount, s.is_first, s.is_last, s.is_terminal), (0.0, 1.0, false, false, false), "step {}", k + 1);
                } else {
                    assert_eq!((s.reward, s.discount, s.is_first, s.is_last, s.is_terminal), (1.0, 0.0, false, true, true));
                    assert_eq!((env.t, env.cell), (SHORTEST_PATH, GOAL));
                }
            }
        }
    }

    #[test]
    fn a_policy_that_never_reaches_the_goal_is_truncated_at_the_time_limit() {
        let mut env = Maze::default();
        env.reset(0);
        for t in 1..=TIME_LIMIT {
            // Back and forth between S and (1, 0).
            let s = env.step(&[if t % 2 == 1 { RIGHT } else { LEFT }]);
            assert_eq!(s.is_last, t == TIME_LIMIT, "step {t}");
            assert!(!s.is_terminal && s.reward == 0.0 && s.discount == 1.0 && !s.is_first, "step {t}");
            assert_eq!(decode_obs(&s), (index(if t % 2 == 1 { (1, 0) } else { START }), (TIME_LIMIT - t) as f32 / TIME_LIMIT as f32));
        }
        assert_eq!(decode_obs(&env.step(&[RIGHT])).1, 0.0);
    }

    #[test]
    fn the_observation_is_the_one_hot_cell_then_the_time_left() {
        let mut env = Maze::default();
        assert_eq!(env.obs_spec(), ObsSpec::Vector { dim: 31 });
        assert_eq!(env.action_spec(), ActionSpec::Discrete { n: 4 });
        let s = env.reset(0);
        assert_eq!((s.reward, s.discount, s.is_first, s.is_last, s.is_terminal), (0.0, 1.0, true, false, false));
        let mut expect = vec![0.0f32; 31];
        expect[0] = 1.0;
        expect[30] = 1.0;
        assert_eq!(s.obs, Observation::Vector(expect));
        env.step(&[DOWN]);
        env.step(&[DOWN]);
        let s = env.step(&[RIGHT]);
        // (1, 2): index 2 * 5 + 1 = 11, after 3 of 50 steps.
        let mut expect = vec![0.0f32; 31];
        expect[11] = 1.0;
        expect[30] = 47.0 / 50.0;
        assert_eq!(s.obs, Observation::Vector(expect));
        // The bytes a step record carries are the same values.
        let mut scratch = Vec::new();
        let mut env = at((1, 3), 2);
        let (info, bytes) = env.step_into(&[UP], &mut scratch);
        assert!(!info.is_last);
        let values: Vec<f32> = bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        assert_eq!(values.len(), 31);
        assert_eq!((values[11], values[30]), (1.0, 47.0 / 50.0));
    }

    #[test]
    fn actions_are_the_rounded_clamped_index_and_nan_moves_nowhere() {
        let cases: [(&[f32], (usize, usize)); 9] = [
            (&[0.0], (2, 3)),
            (&[1.0], (3, 3)),
            (&[0.6], (3, 3)),
            (&[1.4], (3, 3)),
            (&[3.0], (1, 3)),
            (&[9.0], (1, 3)),
            (&[-4.0], (2, 3)),
            (&[f32::NAN], (2, 3)),
            (&[], (2, 3)),
        ];
        for (action, expect) in cases {
            let mut env = at((2, 3), 0);
            env.step(action);
            assert_eq!((env.cell, env.t), (expect, 1), "{action:?}");
        }
        let mut env = at((3, 3), 0);
        env.step(&[2.0]);
        assert_eq!(env.cell, (3, 4), "2 is down");
    }

    #[test]
    fn stepping_after_the_end_changes_nothing() {
        let mut env = at((4, 4), 40);
        let end = env.step(&[DOWN]);
        assert!(end.is_terminal);
        let again = env.step(&[UP]);
        assert_eq!(again, Step { reward: 0.0, ..end });
        assert_eq!(env.cell, GOAL);
        let mut env = at((2, 3), TIME_LIMIT - 1);
        let end = env.step(&[LEFT]);
        assert!(end.is_last && !end.is_terminal);
        assert_eq!(env.step(&[LEFT]), end);
        assert_eq!(env.cell, (1, 3));
        assert!(env.reset(3).is_first);
        assert_eq!((env.cell, env.t), (START, 0));
    }

    #[test]
    fn the_registry_makes_it_with_the_spec_proto_lists() {
        assert!(super::super::available().contains(&"toy/maze"));
        let env = super::super::make("toy/maze", ObsMode::Proprio).unwrap();
        let spec = proto::envs::spec("toy/maze").unwrap();
        assert_eq!((spec.proprio.clone(), spec.vision.clone(), spec.action.clone()), (env.obs_spec(), None, env.action_spec()));
        assert!(super::super::make("toy/maze", ObsMode::Vision).is_err());
    }

    /// The exact probability that a uniformly random policy reaches `G` within the time limit:
    /// the walk's distribution over the cells, propagated step by step.
    fn exact_random_goal_rate() -> f64 {
        let mut dist = vec![0.0f64; WIDTH * HEIGHT];
        dist[index(START)] = 1.0;
        let mut hit = 0.0;
        for _ in 0..TIME_LIMIT {
            let mut next = vec![0.0f64; WIDTH * HEIGHT];
            for (i, p) in dist.iter().enumerate().filter(|(_, p)| **p > 0.0) {
                let (x, y) = (i % WIDTH, i / WIDTH);
                for (dx, dy) in MOVES {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    let to = if is_free(nx, ny) { (nx as usize, ny as usize) } else { (x, y) };
                    if to == GOAL {
                        hit += p / 4.0;
                    } else {
                        next[index(to)] += p / 4.0;
                    }
                }
            }
            dist = next;
        }
        hit
    }

    #[test]
    fn a_random_policy_reaches_the_goal_in_about_one_episode_in_ten() {
        let exact = exact_random_goal_rate();
        assert!((0.0995..0.1005).contains(&exact), "the documented 10.0 %: {exact}");
        let episodes = 20_000;
        let mut rng = SplitMix64::new(0x6d61_7a65);
        let mut env = Maze::default();
        let mut reached = 0;
        for _ in 0..episodes {
            env.reset(0);
            loop {
                let s = env.step(&[rng.below(4) as f32]);
                if s.is_last {
                    reached += s.is_terminal as u32;
                    assert_eq!(s.reward, s.is_terminal as u32 as f32);
                    break;
                }
            }
        }
        let rate = reached as f64 / episodes as f64;
        let se = (exact * (1.0 - exact) / episodes as f64).sqrt();
        assert!((0.05..=0.20).contains(&rate), "random-policy goal rate {rate} outside 5–20 %");
        assert!((rate - exact).abs() < 4.0 * se, "Monte Carlo {rate} vs exact {exact} (se {se})");
        assert_eq!(reached, 2033, "the documented 10.2 % of this seed's draws");
    }
}
