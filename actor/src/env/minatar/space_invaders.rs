//! Space Invaders. Channels: cannon, alien, alien_left, alien_right, friendly_bullet, enemy_bullet;
//! `vision` draws alien, alien_left/right (an alien shows in its direction's colour), friendly
//! bullet, enemy bullet, cannon (back to front).
//!
//! Rules (written from the paper, the README and the package's observed behaviour):
//! - The cannon sits on the bottom row, starting in column 5; left/right move it one column. Fire
//!   puts a bullet in the cannon's cell if the cannon has cooled down (5 frames after a shot).
//! - A wave is 4 rows × 6 columns of aliens (rows 0–3, columns 2–7), marching left first.
//! - Each frame, after the cannon acts: friendly bullets rise one row (leaving at the top), enemy
//!   bullets fall one row (leaving at the bottom); an enemy bullet or an alien in the cannon's cell
//!   ends the game. When the march timer runs out the aliens step: sideways, or, if one of them is in
//!   the edge column they are marching towards, one row down with the direction reversed (the game is
//!   over if an alien was already on the bottom row). An alien stepping into the cannon ends the game.
//!   The timer restarts at the smaller of the number of aliens and the wave's march interval (12
//!   frames for the first wave), so few aliens march faster and a lone alien every frame. Every 10
//!   frames the alien nearest the cannon's column (ties: the lower column; in that column the lowest
//!   alien) drops a bullet in its own cell. Then every alien sharing a cell with a friendly bullet is
//!   shot: reward 1 each, both removed.
//! - When a wave is cleared a new one starts at once; with ramping its march interval is one frame
//!   shorter than the last (down to 6).
use super::{Action, Canvas, Dice, Game, GRID};

const LAST: i32 = GRID as i32 - 1;
const SHOT_COOLDOWN: u32 = 5;
const FIRST_MARCH_INTERVAL: u32 = 12;
const FASTEST_MARCH_INTERVAL: u32 = 6;
const ALIEN_SHOT_INTERVAL: u32 = 10;

/// One bit per column (bit c: column c), one word per row.
type Rows = [u16; GRID];

fn bit(col: i32) -> u16 {
    1 << col
}

pub struct SpaceInvaders {
    ramping: bool,
    /// Column of the cannon on the bottom row.
    cannon: i32,
    aliens: Rows,
    friendly_bullets: Rows,
    enemy_bullets: Rows,
    /// -1 marching left, +1 right.
    direction: i32,
    /// Frames between alien steps for this wave (before the few-aliens speed-up).
    march_interval: u32,
    march_timer: u32,
    alien_shot_timer: u32,
    /// Frames until the cannon can fire again.
    cooldown: u32,
}

impl SpaceInvaders {
    fn new_wave(&mut self) {
        self.aliens = [0; GRID];
        for row in &mut self.aliens[0..4] {
            *row = 0b00_1111_1100;
        }
    }

    fn alien_count(&self) -> u32 {
        self.aliens.iter().map(|r| r.count_ones()).sum()
    }

    /// Where the alien nearest the cannon's column is: (row, col).
    fn nearest_alien(&self) -> Option<(usize, i32)> {
        let mut cols: Vec<i32> = (0..GRID as i32).collect();
        cols.sort_by_key(|c| (c - self.cannon).abs());
        cols.into_iter().find_map(|c| (0..GRID).rev().find(|&r| self.aliens[r] & bit(c) != 0).map(|r| (r, c)))
    }
}

impl Game for SpaceInvaders {
    const CHANNELS: &'static [&'static str] = &["cannon", "alien", "alien_left", "alien_right", "friendly_bullet", "enemy_bullet"];
    /// Alien, its direction (which colours it), friendly bullet, enemy bullet, cannon.
    const DRAW_ORDER: &'static [usize] = &[1, 2, 3, 4, 5, 0];

    fn new(ramping: bool, _dice: &mut Dice) -> Self {
        let mut game = Self {
            ramping,
            cannon: 5,
            aliens: [0; GRID],
            friendly_bullets: [0; GRID],
            enemy_bullets: [0; GRID],
            direction: -1,
            march_interval: FIRST_MARCH_INTERVAL,
            march_timer: FIRST_MARCH_INTERVAL,
            alien_shot_timer: ALIEN_SHOT_INTERVAL,
            cooldown: 0,
        };
        game.new_wave();
        game
    }

    fn act(&mut self, action: Action, _dice: &mut Dice) -> (u32, bool) {
        let bottom = GRID - 1;
        let mut over = false;
        match action {
            Action::Fire if self.cooldown == 0 => {
                self.friendly_bullets[bottom] |= bit(self.cannon);
                self.cooldown = SHOT_COOLDOWN;
            }
            Action::Left => self.cannon = (self.cannon - 1).max(0),
            Action::Right => self.cannon = (self.cannon + 1).min(LAST),
            _ => {}
        }
        self.friendly_bullets.rotate_left(1);
        self.friendly_bullets[bottom] = 0;
        self.enemy_bullets.rotate_right(1);
        self.enemy_bullets[0] = 0;
        let cannon = bit(self.cannon);
        if self.enemy_bullets[bottom] & cannon != 0 || self.aliens[bottom] & cannon != 0 {
            over = true;
        }
        if self.march_timer == 0 {
            self.march_timer = self.alien_count().min(self.march_interval);
            let edge = if self.direction < 0 { bit(0) } else { bit(LAST) };
            if self.aliens.iter().any(|r| r & edge != 0) {
                self.direction = -self.direction;
                if self.aliens[bottom] != 0 {
                    over = true;
                }
                // The bottom row wraps to the top, as the package's grid roll does (the game is
                // over then anyway).
                self.aliens.rotate_right(1);
            } else {
                for row in &mut self.aliens {
                    *row = if self.direction < 0 { *row >> 1 } else { *row << 1 };
                }
            }
            if self.aliens[bottom] & cannon != 0 {
                over = true;
            }
        }
        if self.alien_shot_timer == 0 {
            self.alien_shot_timer = ALIEN_SHOT_INTERVAL;
            if let Some((row, col)) = self.nearest_alien() {
                self.enemy_bullets[row] |= bit(col);
            }
        }
        let mut reward = 0;
        for (aliens, bullets) in self.aliens.iter_mut().zip(&mut self.friendly_bullets) {
            let shot = *aliens & *bullets;
            reward += shot.count_ones();
            *aliens &= !shot;
            *bullets &= !shot;
        }
        self.cooldown = self.cooldown.saturating_sub(1);
        self.march_timer -= 1;
        self.alien_shot_timer -= 1;
        if self.alien_count() == 0 {
            if self.ramping && self.march_interval > FASTEST_MARCH_INTERVAL {
                self.march_interval -= 1;
            }
            self.new_wave();
        }
        (reward, over)
    }

    #[inline]
    fn draw(&self, grid: &mut impl Canvas) {
        grid.set(LAST, self.cannon, 0);
        let direction_channel = if self.direction < 0 { 2 } else { 3 };
        for row in 0..GRID {
            grid.mark_bits(row, 1, self.aliens[row]);
            grid.mark_bits(row, direction_channel, self.aliens[row]);
            grid.mark_bits(row, 4, self.friendly_bullets[row]);
            grid.mark_bits(row, 5, self.enemy_bullets[row]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn game() -> (SpaceInvaders, Dice) {
        let mut dice = Dice::new(0);
        (SpaceInvaders::new(true, &mut dice), dice)
    }

    fn columns(rows: &Rows) -> Vec<i32> {
        (0..GRID as i32).filter(|&c| rows.iter().any(|r| r & bit(c) != 0)).collect()
    }

    #[test]
    fn the_first_wave_is_4_rows_of_6_and_steps_left_on_the_13th_frame() {
        let (mut g, mut dice) = game();
        assert_eq!(g.aliens, [0b00_1111_1100, 0b00_1111_1100, 0b00_1111_1100, 0b00_1111_1100, 0, 0, 0, 0, 0, 0]);
        for _ in 0..12 {
            g.act(Action::Noop, &mut dice);
        }
        assert_eq!(columns(&g.aliens), (2..=7).collect::<Vec<_>>());
        g.act(Action::Noop, &mut dice);
        assert_eq!(columns(&g.aliens), (1..=6).collect::<Vec<_>>());
    }

    #[test]
    fn the_nearest_alien_fires_on_frame_11_and_its_bullet_hits_the_idle_cannon_on_frame_17() {
        // Observed in the package too: a no-op player dies on the 17th frame.
        let (mut g, mut dice) = game();
        for frame in 1..=16 {
            assert_eq!(g.act(Action::Noop, &mut dice), (0, false), "frame {frame}");
            if frame == 11 {
                assert_eq!(g.enemy_bullets[3], bit(5), "fired from the lowest alien of column 5");
            }
        }
        assert_eq!(g.act(Action::Noop, &mut dice), (0, true));
    }

    #[test]
    fn a_shot_rises_a_row_per_frame_and_kills_the_alien_it_meets_for_reward_1() {
        let (mut g, mut dice) = game();
        assert_eq!(g.act(Action::Fire, &mut dice), (0, false));
        assert_eq!(g.friendly_bullets[8], bit(5));
        for _ in 0..4 {
            assert_eq!(g.act(Action::Noop, &mut dice), (0, false));
        }
        assert_eq!(g.act(Action::Noop, &mut dice), (1, false));
        assert_eq!((g.aliens[3] & bit(5), g.friendly_bullets.iter().any(|&r| r != 0)), (0, false));
    }

    #[test]
    fn the_cannon_fires_at_most_every_5_frames() {
        let (mut g, mut dice) = game();
        let mut shots = 0;
        for _ in 0..10 {
            let before = g.cooldown;
            g.act(Action::Fire, &mut dice);
            shots += (before == 0) as u32;
            assert_eq!(g.friendly_bullets[8] != 0, before == 0);
        }
        assert_eq!(shots, 2);
    }

    #[test]
    fn a_cleared_wave_is_replaced_at_once_and_marches_one_frame_faster() {
        let (mut g, mut dice) = game();
        g.aliens = [0; GRID];
        g.aliens[4] = bit(3);
        g.friendly_bullets[5] = bit(3);
        g.march_timer = 5;
        assert_eq!(g.act(Action::Noop, &mut dice), (1, false));
        assert_eq!((g.alien_count(), g.march_interval, g.march_timer, g.direction), (24, 11, 4, -1));
    }

    #[test]
    fn aliens_at_the_edge_step_down_and_turn_and_a_lone_alien_marches_every_frame() {
        let (mut g, mut dice) = game();
        g.aliens = [0; GRID];
        g.aliens[2] = bit(0);
        g.march_timer = 0;
        g.act(Action::Noop, &mut dice);
        assert_eq!((g.aliens[3], g.direction), (bit(0), 1));
        g.act(Action::Noop, &mut dice);
        assert_eq!(g.aliens[3], bit(1));
    }
}
