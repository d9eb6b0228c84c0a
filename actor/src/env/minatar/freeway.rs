//! Freeway. Channels: chicken, car, speed1 … speed5; `vision` draws the speed trails, car, chicken
//! (back to front).
//!
//! Rules (written from the paper, the README and the package's observed behaviour):
//! - The chicken lives in column 4 and starts on the bottom row (row 9). Up/down move it one row if
//!   its move cooldown is over; a move restarts the cooldown, so it moves at most every 3 frames.
//! - Rows 1–8 hold one car each. A car has a speed s in 1..=5 and a direction, drawn uniformly; it
//!   steps one column every s + 1 frames (its timer counts s down to 0, then it steps and the timer
//!   restarts at s), wrapping around the edges. All cars start in column 0 with a full timer. The
//!   trail is drawn behind each car (wrapping around the edges too) in channel `speed<s>`.
//! - Each frame, after the chicken acts: reaching row 0 gives reward 1, redraws every car's speed and
//!   direction (cars keep their columns; timers restart) and puts the chicken back on row 9. Then the
//!   cars are taken in lane order: a car in the chicken's cell sends the chicken back to row 9, then
//!   the car's timer runs (it may step), and a car stepping into the chicken's cell sends it back too.
//! - The game lasts 2500 frames: a clock counts down from 2500 each frame and the game is over on the
//!   frame it goes below zero, the 2501st (the package's episode length). There is no other end.
//!   (The README says cars move "from once every frame to once every 5 frames"; the package moves
//!   them every 2 to 6 frames, as here.)
use super::{Action, Canvas, Dice, Game, GRID};

const LAST: i32 = GRID as i32 - 1;
const CHICKEN_COL: i32 = 4;
const LANES: usize = 8;
const MOVE_COOLDOWN: u32 = 3;
const FRAMES: i32 = 2500;

#[derive(Debug, Clone, Copy, Default)]
struct Car {
    col: i32,
    /// Frames until the car steps.
    timer: u32,
    /// Columns per step, signed: +1..=+5 rightwards, -1..=-5 leftwards; the magnitude is the speed.
    speed: i32,
}

pub struct Freeway {
    /// The chicken's row.
    chicken: i32,
    /// Frames until the chicken may move.
    cooldown: u32,
    /// `cars[i]` drives on row `i + 1`.
    cars: [Car; LANES],
    /// Frames left; the game ends when it goes below zero.
    clock: i32,
}

impl Freeway {
    /// Draws every car's speed and direction and restarts its timer; columns are kept.
    fn redraw_cars(&mut self, dice: &mut Dice) {
        let mut speeds = [0i32; LANES];
        for s in &mut speeds {
            *s = 1 + dice.below(5) as i32;
        }
        for (car, s) in self.cars.iter_mut().zip(speeds) {
            car.speed = if dice.chance(0.5) { -s } else { s };
            car.timer = s as u32;
        }
    }
}

impl Game for Freeway {
    const CHANNELS: &'static [&'static str] = &["chicken", "car", "speed1", "speed2", "speed3", "speed4", "speed5"];
    /// Trails, car, chicken.
    const DRAW_ORDER: &'static [usize] = &[2, 3, 4, 5, 6, 1, 0];

    fn new(_ramping: bool, dice: &mut Dice) -> Self {
        let mut game = Self { chicken: LAST, cooldown: MOVE_COOLDOWN, cars: [Car::default(); LANES], clock: FRAMES };
        game.redraw_cars(dice);
        game
    }

    fn act(&mut self, action: Action, dice: &mut Dice) -> (u32, bool) {
        let mut reward = 0;
        if self.cooldown == 0 {
            match action {
                Action::Up => {
                    self.cooldown = MOVE_COOLDOWN;
                    self.chicken = (self.chicken - 1).max(0);
                }
                Action::Down => {
                    self.cooldown = MOVE_COOLDOWN;
                    self.chicken = (self.chicken + 1).min(LAST);
                }
                _ => {}
            }
        }
        if self.chicken == 0 {
            reward = 1;
            self.redraw_cars(dice);
            self.chicken = LAST;
        }
        for (i, car) in self.cars.iter_mut().enumerate() {
            let row = i as i32 + 1;
            if car.col == CHICKEN_COL && row == self.chicken {
                self.chicken = LAST;
            }
            if car.timer == 0 {
                car.timer = car.speed.unsigned_abs();
                car.col = (car.col + car.speed.signum()).rem_euclid(GRID as i32);
                if car.col == CHICKEN_COL && row == self.chicken {
                    self.chicken = LAST;
                }
            } else {
                car.timer -= 1;
            }
        }
        self.cooldown = self.cooldown.saturating_sub(1);
        self.clock -= 1;
        (reward, self.clock < 0)
    }

    #[inline]
    fn draw(&self, grid: &mut impl Canvas) {
        grid.set(self.chicken, CHICKEN_COL, 0);
        for (i, car) in self.cars.iter().enumerate() {
            let row = i as i32 + 1;
            grid.set(row, car.col, 1);
            let behind = (car.col - car.speed.signum()).rem_euclid(GRID as i32);
            grid.set(row, behind, 1 + car.speed.unsigned_abs() as usize);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::minatar::Grid;

    /// A game whose cars all start in column 0 heading left at speed 5: none reaches the chicken's
    /// column before frame 36.
    fn quiet() -> (Freeway, Dice) {
        let mut dice = Dice::new(0);
        let mut g = Freeway::new(true, &mut dice);
        for car in &mut g.cars {
            *car = Car { col: 0, timer: 5, speed: -5 };
        }
        (g, dice)
    }

    #[test]
    fn new_cars_start_in_column_0_with_speeds_1_to_5_both_ways() {
        let mut speeds = std::collections::BTreeSet::new();
        for seed in 0..50 {
            let g = Freeway::new(true, &mut Dice::new(seed));
            assert_eq!((g.chicken, g.cooldown, g.clock), (9, 3, 2500));
            for car in g.cars {
                assert_eq!((car.col, car.timer), (0, car.speed.unsigned_abs()));
                speeds.insert(car.speed);
            }
        }
        assert_eq!(speeds.into_iter().collect::<Vec<_>>(), vec![-5, -4, -3, -2, -1, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn the_chicken_moves_every_third_frame_and_scores_1_at_the_top_on_frame_28() {
        let (mut g, mut dice) = quiet();
        let mut rows = Vec::new();
        for frame in 1..=28 {
            let (reward, over) = g.act(Action::Up, &mut dice);
            assert_eq!((reward, over), ((frame == 28) as u32, false), "frame {frame}");
            rows.push(g.chicken);
        }
        assert_eq!(&rows[..8], &[9, 9, 9, 8, 8, 8, 7, 7]);
        assert_eq!(rows[27], 9, "back at the bottom after scoring");
        let (mut g, mut dice) = quiet();
        g.cooldown = 0;
        g.act(Action::Down, &mut dice);
        assert_eq!((g.chicken, g.cooldown), (9, 2), "down at the bottom stays but restarts the cooldown");
    }

    #[test]
    fn a_car_of_speed_s_steps_every_s_plus_1_frames_and_wraps_around() {
        let (mut g, mut dice) = quiet();
        g.cars[0] = Car { col: 0, timer: 2, speed: 2 };
        g.cars[1] = Car { col: 0, timer: 1, speed: -1 };
        let mut cols = Vec::new();
        for _ in 0..6 {
            g.act(Action::Noop, &mut dice);
            cols.push((g.cars[0].col, g.cars[1].col));
        }
        assert_eq!(cols, vec![(0, 0), (0, 9), (1, 9), (1, 8), (1, 8), (2, 7)]);
    }

    #[test]
    fn a_car_meeting_the_chicken_sends_it_back_to_the_bottom() {
        let (mut g, mut dice) = quiet();
        g.chicken = 5;
        g.cars[4] = Car { col: 3, timer: 0, speed: 1 };
        g.act(Action::Noop, &mut dice);
        assert_eq!(g.chicken, 9, "the car stepped onto the chicken");
        let (mut g, mut dice) = quiet();
        g.chicken = 6;
        g.cooldown = 0;
        g.cars[4] = Car { col: 4, timer: 3, speed: 3 };
        g.act(Action::Up, &mut dice);
        assert_eq!(g.chicken, 9, "the chicken stepped into the car");
    }

    #[test]
    fn the_game_is_over_on_its_2501st_frame() {
        let (mut g, mut dice) = quiet();
        for frame in 1..=2500 {
            assert!(!g.act(Action::Noop, &mut dice).1, "frame {frame}");
        }
        assert!(g.act(Action::Noop, &mut dice).1);
    }

    #[test]
    fn each_car_has_a_trail_behind_it_in_its_speed_channel() {
        let (mut g, _) = quiet();
        g.cars[0] = Car { col: 0, timer: 0, speed: 3 };
        g.cars[1] = Car { col: 9, timer: 0, speed: -1 };
        let mut grid = Grid::new(7);
        g.draw(&mut grid);
        assert_eq!(grid.active(0), vec![(9, 4)]);
        assert!(grid.get(1, 0, 1) && grid.get(1, 9, 4), "speed 3 rightwards: trail in speed3, wrapped");
        assert!(grid.get(2, 9, 1) && grid.get(2, 0, 2), "speed 1 leftwards: trail in speed1, wrapped");
    }
}
