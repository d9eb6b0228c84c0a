//! Asterix. Channels: player, enemy, trail, gold; `vision` draws trail, enemy, gold, player (back
//! to front).
//!
//! Rules (written from the paper, the README and the package's observed behaviour):
//! - The player starts at row 5, column 5 and moves one cell in the four directions, within rows 1–8
//!   and columns 0–9. Fire does nothing.
//! - Rows 1–8 are lanes, each holding at most one entity: an enemy, or gold (1 in 3). An entity enters
//!   at the left edge heading right or at the right edge heading left (even odds) in a lane drawn
//!   uniformly from the free ones (nothing spawns if none is free); the odds and the side are drawn
//!   even then. The trail marks the cell behind each entity.
//! - Each frame: if the spawn timer has run out an entity spawns and the timer restarts at the spawn
//!   interval (10 frames at first); the player moves; an entity in the player's cell is collected
//!   (gold: reward 1, removed) or ends the game (enemy). If the move timer has run out (every 5 frames
//!   at first) it restarts and every entity steps one cell along its lane, leaving at the far edge, with
//!   the same collection rule after the step.
//! - Ramping: every 102 frames (a 100-frame countdown that triggers when it has passed zero) the spawn
//!   interval shrinks by one frame, and on every second ramp the move interval too, both down to 1;
//!   the first spawn comes at frame 11 and the first moves at frame 6.
use super::{Action, Canvas, Dice, Game, GRID};

const LAST: i32 = GRID as i32 - 1;
const LANES: usize = 8;
const FIRST_SPAWN_INTERVAL: u32 = 10;
const FIRST_MOVE_INTERVAL: u32 = 5;
const RAMP_INTERVAL: i32 = 100;

#[derive(Debug, Clone, Copy)]
struct Entity {
    col: i32,
    rightward: bool,
    gold: bool,
}

pub struct Asterix {
    ramping: bool,
    /// Player column and row.
    player: (i32, i32),
    /// `lanes[i]` is row `i + 1`.
    lanes: [Option<Entity>; LANES],
    spawn_interval: u32,
    spawn_timer: u32,
    move_interval: u32,
    move_timer: u32,
    /// Counts down to the next ramp; the ramp happens on the frame after it passes zero.
    ramp_timer: i32,
    /// Ramps so far (the move interval shrinks on odd ones).
    ramps: u32,
}

impl Asterix {
    /// Collects or collides with whatever is in the player's cell; true if that ends the game.
    fn meet(&mut self, reward: &mut u32) -> bool {
        let (col, row) = self.player;
        let lane = &mut self.lanes[(row - 1) as usize];
        // Whether the lane holds an entity is a coin flip to a branch predictor; whether one is in
        // the player's cell is rare: test the latter only.
        let here = lane.map_or(-1, |e| e.col) == col;
        if !here {
            return false;
        }
        let gold = lane.is_some_and(|e| e.gold);
        if gold {
            *lane = None;
            *reward += 1;
        }
        !gold
    }

    fn spawn(&mut self, dice: &mut Dice) {
        let rightward = dice.chance(0.5);
        let gold = dice.chance(1.0 / 3.0);
        let (mut free, mut n) = ([0; LANES], 0);
        for i in (0..LANES).filter(|&i| self.lanes[i].is_none()) {
            free[n] = i;
            n += 1;
        }
        if n == 0 {
            return;
        }
        let lane = free[dice.below(n)];
        self.lanes[lane] = Some(Entity { col: if rightward { 0 } else { LAST }, rightward, gold });
    }
}

impl Game for Asterix {
    const CHANNELS: &'static [&'static str] = &["player", "enemy", "trail", "gold"];
    /// Trail, enemy, gold, player.
    const DRAW_ORDER: &'static [usize] = &[2, 1, 3, 0];

    fn new(ramping: bool, _dice: &mut Dice) -> Self {
        Self {
            ramping,
            player: (5, 5),
            lanes: [None; LANES],
            spawn_interval: FIRST_SPAWN_INTERVAL,
            spawn_timer: FIRST_SPAWN_INTERVAL,
            move_interval: FIRST_MOVE_INTERVAL,
            move_timer: FIRST_MOVE_INTERVAL,
            ramp_timer: RAMP_INTERVAL,
            ramps: 0,
        }
    }

    fn act(&mut self, action: Action, dice: &mut Dice) -> (u32, bool) {
        let mut reward = 0;
        let mut over = false;
        if self.spawn_timer == 0 {
            self.spawn(dice);
            self.spawn_timer = self.spawn_interval;
        }
        let ((col, row), (dcol, drow)) = (self.player, action.offset());
        self.player = ((col + dcol).clamp(0, LAST), (row + drow).clamp(1, LANES as i32));
        // Every lane is checked in the package, but only the player's lane can hold its cell.
        over |= self.meet(&mut reward);
        if self.move_timer == 0 {
            self.move_timer = self.move_interval;
            for lane in &mut self.lanes {
                if let Some(e) = lane {
                    e.col += if e.rightward { 1 } else { -1 };
                    if !(0..=LAST).contains(&e.col) {
                        *lane = None;
                    }
                }
            }
            over |= self.meet(&mut reward);
        }
        self.spawn_timer -= 1;
        self.move_timer -= 1;
        if self.ramping && (self.spawn_interval > 1 || self.move_interval > 1) {
            if self.ramp_timer >= 0 {
                self.ramp_timer -= 1;
            } else {
                if self.spawn_interval > 1 {
                    self.spawn_interval -= 1;
                }
                if self.ramps % 2 == 1 && self.move_interval > 1 {
                    self.move_interval -= 1;
                }
                self.ramps += 1;
                self.ramp_timer = RAMP_INTERVAL;
            }
        }
        (reward, over)
    }

    #[inline]
    fn draw(&self, grid: &mut impl Canvas) {
        grid.set(self.player.1, self.player.0, 0);
        for (i, lane) in self.lanes.iter().enumerate() {
            if let Some(e) = lane {
                let row = i as i32 + 1;
                grid.set(row, e.col, if e.gold { 3 } else { 1 });
                grid.set(row, e.col + if e.rightward { -1 } else { 1 }, 2);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::minatar::Grid;

    fn game() -> (Asterix, Dice) {
        let mut dice = Dice::new(0);
        (Asterix::new(true, &mut dice), dice)
    }

    fn entities(g: &Asterix) -> usize {
        g.lanes.iter().flatten().count()
    }

    #[test]
    fn the_player_moves_one_cell_in_four_directions_within_rows_1_to_8() {
        let (mut g, mut dice) = game();
        let moves = [(Action::Left, (4, 5)), (Action::Up, (4, 4)), (Action::Right, (5, 4)), (Action::Down, (5, 5))];
        for (a, at) in moves {
            g.act(a, &mut dice);
            assert_eq!(g.player, at, "{a:?}");
        }
        g.act(Action::Fire, &mut dice);
        assert_eq!(g.player, (5, 5));
        g.player = (0, 1);
        g.act(Action::Up, &mut dice);
        g.act(Action::Left, &mut dice);
        assert_eq!(g.player, (0, 1));
        g.player = (9, 8);
        g.act(Action::Down, &mut dice);
        g.act(Action::Right, &mut dice);
        assert_eq!(g.player, (9, 8));
    }

    #[test]
    fn the_first_entity_spawns_on_frame_11_at_an_edge_and_steps_on_frames_11_16_and_21() {
        let (mut g, mut dice) = game();
        g.player = (5, 1);
        for _ in 0..10 {
            g.act(Action::Noop, &mut dice);
        }
        assert_eq!(entities(&g), 0);
        g.act(Action::Noop, &mut dice);
        // Spawned at the edge, it takes its first step in the same frame (the move timer runs out
        // on frames 6, 11, 16, …).
        let (lane, e) = g.lanes.iter().enumerate().find_map(|(i, l)| l.map(|e| (i, e))).expect("a spawn");
        assert_eq!(e.col, if e.rightward { 1 } else { 8 });
        let col = |g: &Asterix| g.lanes[lane].map(|e| e.col);
        for frame in 12..=21 {
            g.player = (5, 1 + ((lane + 1) % 8) as i32);
            g.act(Action::Noop, &mut dice);
            let steps = (frame >= 16) as i32 + (frame >= 21) as i32;
            assert_eq!(col(&g), Some(e.col + if e.rightward { steps } else { -steps }), "frame {frame}");
        }
    }

    #[test]
    fn gold_in_the_players_cell_gives_reward_1_and_an_enemy_ends_the_game() {
        let (mut g, mut dice) = game();
        g.lanes[4] = Some(Entity { col: 4, rightward: true, gold: true });
        assert_eq!(g.act(Action::Left, &mut dice), (1, false));
        assert!(g.lanes[4].is_none());
        g.lanes[4] = Some(Entity { col: 3, rightward: false, gold: false });
        assert_eq!(g.act(Action::Left, &mut dice), (0, true));
    }

    #[test]
    fn ramping_shortens_the_spawn_interval_every_102_frames_and_the_move_interval_every_204() {
        // The package's timers, observed: (frame, spawn interval, move interval) after each ramp.
        let (mut g, mut dice) = game();
        let mut changes = Vec::new();
        let mut last = (g.spawn_interval, g.move_interval);
        for frame in 1..=1200 {
            g.act(Action::Noop, &mut dice);
            g.lanes = [None; LANES];
            if (g.spawn_interval, g.move_interval) != last {
                last = (g.spawn_interval, g.move_interval);
                changes.push((frame, last.0, last.1));
            }
        }
        let expected = [(102, 9, 5), (204, 8, 4), (306, 7, 4), (408, 6, 3), (510, 5, 3)];
        assert_eq!(changes[..5], expected);
        assert_eq!(changes.last(), Some(&(918, 1, 1)));
        let (mut flat, mut dice) = (Asterix::new(false, &mut Dice::new(0)), Dice::new(0));
        for _ in 0..500 {
            flat.act(Action::Noop, &mut dice);
            flat.lanes = [None; LANES];
        }
        assert_eq!((flat.spawn_interval, flat.move_interval), (10, 5));
    }

    #[test]
    fn entities_are_drawn_with_a_trail_behind_them() {
        let (g, _) = {
            let (mut g, d) = game();
            g.lanes[0] = Some(Entity { col: 3, rightward: true, gold: false });
            g.lanes[7] = Some(Entity { col: 0, rightward: false, gold: true });
            (g, d)
        };
        let mut grid = Grid::new(4);
        g.draw(&mut grid);
        assert_eq!(grid.active(0), vec![(5, 5)]);
        assert_eq!(grid.active(1), vec![(1, 3)]);
        assert_eq!(grid.active(2), vec![(1, 2), (8, 1)]);
        assert_eq!(grid.active(3), vec![(8, 0)]);
    }
}
