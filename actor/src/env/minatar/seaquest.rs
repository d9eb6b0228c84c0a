//! Seaquest. Channels: sub_front, sub_back, friendly_bullet, trail, enemy_bullet, enemy_fish,
//! enemy_sub, oxygen_guage, diver_guage, diver (the package's spelling); `vision` draws the gauges,
//! trail, diver, fish, enemy sub, enemy bullet, friendly bullet, sub back, sub front (back to
//! front).
//!
//! Rules (written from the paper, the README and the package's observed behaviour):
//! - The submarine is two cells, front and back (the back is behind the front, away from where it
//!   faces). It starts at the surface (row 0), column 5, facing left. Left/right move it one column and
//!   turn it that way, up/down one row within rows 0–8; fire launches a bullet from the front cell,
//!   heading where the submarine faces, if the gun has cooled down (5 frames after a shot).
//! - Enemies (fish, or with odds 1 in 3 enemy submarines) enter at the left edge heading right or the
//!   right edge heading left (even odds) in a row drawn from 1–8; the spawn is dropped if an enemy
//!   heading the other way is already in that row (enemies never meet head-on). One is attempted every 20 frames at first. Divers enter the same way every
//!   30 frames, in any row. Enemies step one column every `move interval + 1` frames (their timer
//!   counts the interval, 5 at first, down to 0, then they step), divers every 6 frames; all leave at
//!   the far edge. Enemy submarines fire a bullet from their own cell every 11 frames (their gun
//!   timer starts at 10); enemy bullets move one column a frame, as do friendly ones.
//! - Each frame: spawns; the submarine acts; friendly bullets move and shoot a fish, else an enemy
//!   submarine, in their cell (reward 1, both removed); divers are picked up when they share the
//!   submarine's cell (at most 6 held), before and after their step; enemy submarines, enemy bullets
//!   and fish, in that order, end the game if they share the submarine's cell, before or after their
//!   step, and enemies stepping onto a friendly bullet are shot (reward 1). Newest entities are
//!   updated first. Then the timers run down and the oxygen is accounted for.
//! - Oxygen starts at 200 and drops by one each frame spent below the surface. The game is over on
//!   a frame that starts with no oxygen left (the 201st frame under water, or surfacing on the frame
//!   after it ran out). Coming back to the surface after being under water with no diver ends the
//!   game; with 6 divers the reward is the oxygen bar's length (oxygen × 10 / 200, rounded down) and
//!   the count drops to 0, and in every case one diver then leaves. So after a surfacing with 6 the
//!   count is -1, as in the package: the next surfacings are free (the count keeps dropping) until
//!   divers picked up bring it above 0 again. Either way the oxygen refills, and, with ramping, the
//!   game speeds up: the enemy spawn interval shrinks by one frame (down to 1) and, on every second
//!   surfacing, the enemy move interval too (down to 2).
//! - The submarine's back is drawn only where it is on the grid. (The package would wrap it to
//!   column 9, or fail, for a submarine in column 0 facing right or in column 9 facing left; no
//!   sequence of moves leads there: turning right is a step right, off column 0, and likewise left.)
//! - The oxygen bar is on the bottom row from column 0, one cell per 20 oxygen (rounded down); the
//!   diver bar is on the bottom row ending at column 8, one cell per diver held (none if the count
//!   is 0 or below).
use super::{Action, Canvas, Dice, Game, GRID};

const LAST: i32 = GRID as i32 - 1;
const LOWEST_ROW: i32 = GRID as i32 - 2;
const MAX_OXYGEN: i32 = 200;
const MAX_DIVERS: i32 = 6;
const SHOT_COOLDOWN: u32 = 5;
const FIRST_ENEMY_SPAWN_INTERVAL: u32 = 20;
const DIVER_SPAWN_INTERVAL: u32 = 30;
const FIRST_ENEMY_MOVE_INTERVAL: u32 = 5;
const DIVER_MOVE_INTERVAL: u32 = 5;
const ENEMY_SHOT_INTERVAL: u32 = 10;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Bullet {
    col: i32,
    row: i32,
    rightward: bool,
}

impl Bullet {
    fn step(&mut self) {
        self.col += if self.rightward { 1 } else { -1 };
    }
}

/// A fish, a diver or an enemy submarine.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Swimmer {
    col: i32,
    row: i32,
    rightward: bool,
    /// Frames until the next step.
    timer: u32,
    /// Frames until the next shot (enemy submarines only).
    gun: u32,
}

impl Swimmer {
    /// Runs the move timer; true if it stepped.
    fn tick(&mut self, interval: u32) -> bool {
        if self.timer == 0 {
            self.timer = interval;
            self.col += if self.rightward { 1 } else { -1 };
            true
        } else {
            self.timer -= 1;
            false
        }
    }
}

fn on_grid(col: i32) -> bool {
    (0..=LAST).contains(&col)
}

pub struct Seaquest {
    ramping: bool,
    /// Submarine front cell (column, row).
    sub: (i32, i32),
    facing_right: bool,
    oxygen: i32,
    /// Divers on board. After a surfacing with 6 it is -1, as in the package (see the rules).
    divers_held: i32,
    /// At the surface since the last surfacing (or the start): no surfacing to resolve.
    surfaced: bool,
    /// Frames until the submarine can fire again.
    cooldown: u32,
    friendly_bullets: Vec<Bullet>,
    enemy_bullets: Vec<Bullet>,
    fish: Vec<Swimmer>,
    enemy_subs: Vec<Swimmer>,
    divers: Vec<Swimmer>,
    enemy_spawn_interval: u32,
    enemy_spawn_timer: u32,
    diver_spawn_timer: u32,
    enemy_move_interval: u32,
    /// Surfacings that ramped the difficulty (the move interval shrinks on odd ones).
    ramps: u32,
}

impl Seaquest {
    fn at_sub(&self, col: i32, row: i32) -> bool {
        (col, row) == self.sub
    }

    fn spawn_enemy(&mut self, dice: &mut Dice) {
        let rightward = dice.chance(0.5);
        let is_sub = dice.chance(1.0 / 3.0);
        let row = 1 + dice.below(8) as i32;
        if self.enemy_subs.iter().chain(&self.fish).any(|e| e.row == row && e.rightward != rightward) {
            return;
        }
        let col = if rightward { 0 } else { LAST };
        let enemy = Swimmer { col, row, rightward, timer: self.enemy_move_interval, gun: ENEMY_SHOT_INTERVAL };
        if is_sub {
            self.enemy_subs.push(enemy);
        } else {
            self.fish.push(enemy);
        }
    }

    fn spawn_diver(&mut self, dice: &mut Dice) {
        let rightward = dice.chance(0.5);
        let row = 1 + dice.below(8) as i32;
        let col = if rightward { 0 } else { LAST };
        self.divers.push(Swimmer { col, row, rightward, timer: DIVER_MOVE_INTERVAL, gun: 0 });
    }

    /// Removes the first friendly bullet in `(col, row)`; true if there was one.
    fn take_friendly_bullet(&mut self, col: i32, row: i32) -> bool {
        match self.friendly_bullets.iter().position(|b| (b.col, b.row) == (col, row)) {
            Some(i) => {
                self.friendly_bullets.remove(i);
                true
            }
            None => false,
        }
    }

    /// Moves friendly bullets; a bullet meeting a fish, else an enemy submarine, shoots it.
    fn update_friendly_bullets(&mut self) -> u32 {
        let mut reward = 0;
        for i in (0..self.friendly_bullets.len()).rev() {
            let bullet = &mut self.friendly_bullets[i];
            bullet.step();
            let (col, row) = (bullet.col, bullet.row);
            if !on_grid(col) {
                self.friendly_bullets.remove(i);
                continue;
            }
            let target = if let Some(f) = self.fish.iter().position(|f| (f.col, f.row) == (col, row)) {
                self.fish.remove(f);
                true
            } else if let Some(s) = self.enemy_subs.iter().position(|s| (s.col, s.row) == (col, row)) {
                self.enemy_subs.remove(s);
                true
            } else {
                false
            };
            if target {
                self.friendly_bullets.remove(i);
                reward += 1;
            }
        }
        reward
    }

    fn update_divers(&mut self) {
        for i in (0..self.divers.len()).rev() {
            let d = self.divers[i];
            if self.at_sub(d.col, d.row) && self.divers_held < MAX_DIVERS {
                self.divers.remove(i);
                self.divers_held += 1;
                continue;
            }
            let stepped = self.divers[i].tick(DIVER_MOVE_INTERVAL);
            let d = self.divers[i];
            if stepped {
                if !on_grid(d.col) {
                    self.divers.remove(i);
                } else if self.at_sub(d.col, d.row) && self.divers_held < MAX_DIVERS {
                    self.divers.remove(i);
                    self.divers_held += 1;
                }
            }
        }
    }

    /// Moves and fires the enemy submarines; returns (reward, game over).
    fn update_enemy_subs(&mut self) -> (u32, bool) {
        let (mut reward, mut over) = (0, false);
        for i in (0..self.enemy_subs.len()).rev() {
            let s = self.enemy_subs[i];
            over |= self.at_sub(s.col, s.row);
            let stepped = self.enemy_subs[i].tick(self.enemy_move_interval);
            let s = self.enemy_subs[i];
            let mut removed = false;
            if stepped {
                if !on_grid(s.col) {
                    removed = true;
                } else if self.at_sub(s.col, s.row) {
                    over = true;
                } else if self.take_friendly_bullet(s.col, s.row) {
                    removed = true;
                    reward += 1;
                }
            }
            let gun_ready = s.gun == 0;
            if gun_ready {
                self.enemy_bullets.push(Bullet { col: s.col, row: s.row, rightward: s.rightward });
            }
            if removed {
                self.enemy_subs.remove(i);
            } else {
                let s = &mut self.enemy_subs[i];
                s.gun = if gun_ready { ENEMY_SHOT_INTERVAL } else { s.gun - 1 };
            }
        }
        (reward, over)
    }

    fn update_enemy_bullets(&mut self) -> bool {
        let mut over = false;
        for i in (0..self.enemy_bullets.len()).rev() {
            let b = self.enemy_bullets[i];
            over |= self.at_sub(b.col, b.row);
            self.enemy_bullets[i].step();
            let b = self.enemy_bullets[i];
            if !on_grid(b.col) {
                self.enemy_bullets.remove(i);
            } else {
                over |= self.at_sub(b.col, b.row);
            }
        }
        over
    }

    fn update_fish(&mut self) -> (u32, bool) {
        let (mut reward, mut over) = (0, false);
        for i in (0..self.fish.len()).rev() {
            let f = self.fish[i];
            over |= self.at_sub(f.col, f.row);
            if !self.fish[i].tick(self.enemy_move_interval) {
                continue;
            }
            let f = self.fish[i];
            if !on_grid(f.col) {
                self.fish.remove(i);
            } else if self.at_sub(f.col, f.row) {
                over = true;
            } else if self.take_friendly_bullet(f.col, f.row) {
                self.fish.remove(i);
                reward += 1;
            }
        }
        (reward, over)
    }

    /// Back at the surface with at least one diver: the reward for the divers brought back.
    fn surface(&mut self) -> u32 {
        self.surfaced = true;
        let mut reward = 0;
        if self.divers_held == MAX_DIVERS {
            self.divers_held = 0;
            reward = (self.oxygen * 10 / MAX_OXYGEN) as u32;
        }
        self.divers_held -= 1;
        self.oxygen = MAX_OXYGEN;
        if self.ramping && (self.enemy_spawn_interval > 1 || self.enemy_move_interval > 2) {
            if self.ramps % 2 == 1 && self.enemy_move_interval > 2 {
                self.enemy_move_interval -= 1;
            }
            if self.enemy_spawn_interval > 1 {
                self.enemy_spawn_interval -= 1;
            }
            self.ramps += 1;
        }
        reward
    }
}

impl Game for Seaquest {
    const CHANNELS: &'static [&'static str] =
        &["sub_front", "sub_back", "friendly_bullet", "trail", "enemy_bullet", "enemy_fish", "enemy_sub", "oxygen_guage", "diver_guage", "diver"];
    /// Gauges, trail, diver, fish, enemy sub, enemy bullet, friendly bullet, sub back, sub front.
    const DRAW_ORDER: &'static [usize] = &[7, 8, 3, 9, 5, 6, 4, 2, 1, 0];

    fn new(ramping: bool, _dice: &mut Dice) -> Self {
        Self {
            ramping,
            sub: (5, 0),
            facing_right: false,
            oxygen: MAX_OXYGEN,
            divers_held: 0,
            surfaced: true,
            cooldown: 0,
            friendly_bullets: Vec::new(),
            enemy_bullets: Vec::new(),
            fish: Vec::new(),
            enemy_subs: Vec::new(),
            divers: Vec::new(),
            enemy_spawn_interval: FIRST_ENEMY_SPAWN_INTERVAL,
            enemy_spawn_timer: FIRST_ENEMY_SPAWN_INTERVAL,
            diver_spawn_timer: DIVER_SPAWN_INTERVAL,
            enemy_move_interval: FIRST_ENEMY_MOVE_INTERVAL,
            ramps: 0,
        }
    }

    fn act(&mut self, action: Action, dice: &mut Dice) -> (u32, bool) {
        if self.enemy_spawn_timer == 0 {
            self.spawn_enemy(dice);
            self.enemy_spawn_timer = self.enemy_spawn_interval;
        }
        if self.diver_spawn_timer == 0 {
            self.spawn_diver(dice);
            self.diver_spawn_timer = DIVER_SPAWN_INTERVAL;
        }
        if action == Action::Fire && self.cooldown == 0 {
            let (col, row) = self.sub;
            self.friendly_bullets.push(Bullet { col, row, rightward: self.facing_right });
            self.cooldown = SHOT_COOLDOWN;
        }
        // Moves without a branch on the action; left and right also turn the submarine.
        let ((col, row), (dcol, drow)) = (self.sub, action.offset());
        self.sub = ((col + dcol).clamp(0, LAST), (row + drow).clamp(0, LOWEST_ROW));
        self.facing_right = if dcol == 0 { self.facing_right } else { dcol > 0 };
        let mut reward = self.update_friendly_bullets();
        self.update_divers();
        let (r, mut over) = self.update_enemy_subs();
        reward += r;
        over |= self.update_enemy_bullets();
        let (r, o) = self.update_fish();
        reward += r;
        over |= o;
        self.enemy_spawn_timer = self.enemy_spawn_timer.saturating_sub(1);
        self.diver_spawn_timer = self.diver_spawn_timer.saturating_sub(1);
        self.cooldown = self.cooldown.saturating_sub(1);
        over |= self.oxygen <= 0;
        if self.sub.1 > 0 {
            self.oxygen -= 1;
            self.surfaced = false;
        } else if !self.surfaced {
            if self.divers_held == 0 {
                over = true;
            } else {
                reward += self.surface();
            }
        }
        (reward, over)
    }

    #[inline]
    fn draw(&self, grid: &mut impl Canvas) {
        let (col, row) = self.sub;
        grid.set(row, col, 0);
        grid.set(row, if self.facing_right { col - 1 } else { col + 1 }, 1);
        for b in &self.friendly_bullets {
            grid.set(b.row, b.col, 2);
        }
        for b in &self.enemy_bullets {
            grid.set(b.row, b.col, 4);
        }
        let swimmers = [(&self.fish, 5), (&self.enemy_subs, 6), (&self.divers, 9)];
        for (list, channel) in swimmers {
            for s in list {
                grid.set(s.row, s.col, channel);
                grid.set(s.row, s.col + if s.rightward { -1 } else { 1 }, 3);
            }
        }
        // The gauges on the bottom row as row masks: oxygen fills columns 0.., the divers held the
        // columns left of the last one (none for the package's count of -1).
        let oxygen = (self.oxygen.clamp(0, MAX_OXYGEN) * 10 / MAX_OXYGEN) as u32;
        grid.mark_bits(LAST as usize, 7, ((1u32 << oxygen) - 1) as u16);
        let held = self.divers_held.clamp(0, LAST) as u32;
        grid.mark_bits(LAST as usize, 8, (((1u32 << held) - 1) << (LAST as u32 - held)) as u16);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::minatar::Grid;

    /// A game with no spawns.
    fn calm() -> (Seaquest, Dice) {
        let mut dice = Dice::new(0);
        let mut g = Seaquest::new(true, &mut dice);
        g.enemy_spawn_timer = u32::MAX;
        g.diver_spawn_timer = u32::MAX;
        (g, dice)
    }

    fn swimmer(col: i32, row: i32, rightward: bool, timer: u32) -> Swimmer {
        Swimmer { col, row, rightward, timer, gun: ENEMY_SHOT_INTERVAL }
    }

    #[test]
    fn the_submarine_moves_turns_and_stays_between_the_surface_and_row_8() {
        let (mut g, mut dice) = calm();
        assert_eq!((g.sub, g.facing_right), ((5, 0), false));
        g.act(Action::Up, &mut dice);
        assert_eq!(g.sub, (5, 0));
        g.act(Action::Right, &mut dice);
        assert_eq!((g.sub, g.facing_right), ((6, 0), true));
        g.sub = (6, 8);
        g.act(Action::Down, &mut dice);
        assert_eq!(g.sub, (6, 8));
        g.act(Action::Left, &mut dice);
        assert_eq!((g.sub, g.facing_right), ((5, 8), false));
        let mut grid = Grid::new(10);
        g.draw(&mut grid);
        assert_eq!((grid.active(0), grid.active(1)), (vec![(8, 5)], vec![(8, 6)]), "the back trails the front");
    }

    #[test]
    fn oxygen_runs_out_on_the_201st_frame_under_water() {
        let (mut g, mut dice) = calm();
        for frame in 1..=200 {
            let a = if frame == 1 { Action::Down } else { Action::Noop };
            assert_eq!(g.act(a, &mut dice), (0, false), "frame {frame}");
        }
        assert_eq!(g.oxygen, 0);
        assert_eq!(g.act(Action::Noop, &mut dice), (0, true));
        // Surfacing on the frame after the oxygen ran out is too late, as in the package.
        let (mut g, mut dice) = calm();
        (g.sub, g.surfaced, g.oxygen, g.divers_held) = ((5, 1), false, 0, 2);
        assert_eq!(g.act(Action::Up, &mut dice), (0, true));
    }

    #[test]
    fn surfacing_without_a_diver_ends_the_game() {
        let (mut g, mut dice) = calm();
        g.act(Action::Down, &mut dice);
        assert_eq!(g.act(Action::Up, &mut dice), (0, true));
    }

    #[test]
    fn surfacing_with_6_divers_pays_the_oxygen_bar_and_leaves_the_count_at_minus_1() {
        let (mut g, mut dice) = calm();
        (g.sub, g.surfaced, g.oxygen, g.divers_held) = ((5, 1), false, 137, 6);
        assert_eq!(g.act(Action::Up, &mut dice), (6, false));
        assert_eq!((g.divers_held, g.oxygen, g.surfaced), (-1, 200, true));
        // With the count below zero, surfacing needs no diver.
        g.act(Action::Down, &mut dice);
        assert_eq!(g.act(Action::Up, &mut dice), (0, false));
        assert_eq!(g.divers_held, -2);
        let mut grid = Grid::new(10);
        g.draw(&mut grid);
        assert_eq!((grid.active(7).len(), grid.active(8).len()), (10, 0));
    }

    #[test]
    fn each_surfacing_with_divers_drops_one_and_ramps_spawns_and_enemy_speed() {
        let (mut g, mut dice) = calm();
        let mut ramps = Vec::new();
        for _ in 0..20 {
            (g.sub, g.surfaced, g.oxygen, g.divers_held) = ((5, 1), false, 50, 3);
            assert_eq!(g.act(Action::Up, &mut dice), (0, false));
            assert_eq!((g.divers_held, g.oxygen), (2, 200));
            ramps.push((g.enemy_spawn_interval, g.enemy_move_interval));
        }
        // Observed in the package: (19, 5), (18, 4), (17, 4), (16, 3), (15, 3), (14, 2), …, (1, 2).
        assert_eq!(ramps[..6], [(19, 5), (18, 4), (17, 4), (16, 3), (15, 3), (14, 2)]);
        assert_eq!(ramps[18..], [(1, 2), (1, 2)]);
    }

    #[test]
    fn an_enemy_spawn_is_dropped_in_a_row_with_an_enemy_heading_the_other_way() {
        for (existing_rightward, spawn_rightward, kept) in [(true, true, true), (true, false, false), (false, true, false), (false, false, true)] {
            let (mut g, _) = calm();
            g.enemy_subs.push(swimmer(5, 6, existing_rightward, 3));
            // A seed whose draws (direction, kind, row) give this direction and row 6.
            let seed = (0..)
                .find(|&s| {
                    let mut d = Dice::new(s);
                    let rightward = d.chance(0.5);
                    let _sub = d.chance(1.0 / 3.0);
                    rightward == spawn_rightward && 1 + d.below(8) == 6
                })
                .unwrap();
            g.spawn_enemy(&mut Dice::new(seed));
            assert_eq!(g.fish.len() + g.enemy_subs.len() == 2, kept, "{existing_rightward} vs {spawn_rightward}");
        }
    }

    #[test]
    fn a_bullet_shoots_a_fish_for_reward_1_and_divers_are_picked_up() {
        let (mut g, mut dice) = calm();
        g.sub = (5, 3);
        g.fish.push(swimmer(3, 3, true, 3));
        assert_eq!(g.act(Action::Fire, &mut dice), (0, false));
        assert_eq!(g.friendly_bullets, vec![Bullet { col: 4, row: 3, rightward: false }]);
        assert_eq!(g.act(Action::Noop, &mut dice), (1, false));
        assert!(g.fish.is_empty() && g.friendly_bullets.is_empty());
        g.divers.push(swimmer(4, 3, true, 2));
        g.act(Action::Left, &mut dice);
        assert_eq!((g.divers.len(), g.divers_held), (0, 1));
        let mut grid = Grid::new(10);
        g.draw(&mut grid);
        assert_eq!(grid.active(8), vec![(9, 8)]);
    }

    #[test]
    fn enemy_submarines_fire_from_their_cell_and_their_bullets_end_the_game() {
        let (mut g, mut dice) = calm();
        g.sub = (2, 4);
        g.enemy_subs.push(Swimmer { col: 7, row: 4, rightward: false, timer: 9, gun: 0 });
        g.act(Action::Noop, &mut dice);
        assert_eq!(g.enemy_bullets, vec![Bullet { col: 6, row: 4, rightward: false }]);
        let mut over = false;
        for _ in 0..4 {
            over = g.act(Action::Noop, &mut dice).1;
        }
        assert!(over, "the bullet reached the submarine's cell");
    }
}
