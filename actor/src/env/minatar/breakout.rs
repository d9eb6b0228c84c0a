//! Breakout. Channels: paddle, ball, trail, brick; `vision` draws brick, trail, ball, paddle (back
//! to front).
//!
//! Rules (written from the paper, the README and the package's observed behaviour):
//! - The paddle sits on the bottom row (row 9), starting in column 4; left/right move it one column,
//!   within the grid. Other actions do nothing.
//! - Bricks fill rows 1–3. The ball starts in row 3 in column 0 or 9 (even odds), heading down and
//!   towards the middle; it moves one cell diagonally per frame. The trail marks where it was a frame
//!   ago (at the start: where it is).
//! - Each frame the paddle moves first, then the ball takes its diagonal step to a target cell:
//!   - beyond a side wall: the target is kept in the outermost column and the horizontal direction
//!     flips (then the rules below still apply to the new row);
//!   - above the top row: the target is row 0 and the vertical direction flips;
//!   - otherwise, onto a brick: the brick breaks for reward 1, the ball stays in its row (it still
//!     moves sideways) and the vertical direction flips. If the ball broke a brick the frame before,
//!     it passes through this brick instead (no reward, the brick stays): the package's behaviour;
//!   - otherwise, onto the bottom row: if no bricks are left, rows 1–3 refill. If the paddle is under
//!     the ball's column before the step, the ball bounces straight back up (vertical flip); else if
//!     the paddle is in the target column, the ball goes back the way it came (both flip); either way
//!     the ball stays in its row. Otherwise the ball lands on the bottom row and the game is over.
use super::{Action, Canvas, Dice, Game, GRID, ROW_BITS};

const LAST: i32 = GRID as i32 - 1;
const BRICK_ROWS: std::ops::RangeInclusive<usize> = 1..=3;

pub struct Breakout {
    /// Column of the paddle on the bottom row.
    paddle: i32,
    /// Ball column and row.
    ball: (i32, i32),
    /// Ball direction per frame, each ±1: (columns, rows); rows grow downwards.
    velocity: (i32, i32),
    /// Where the ball was a frame ago (the trail channel).
    trail: (i32, i32),
    /// `bricks[row]`: bit c is the brick in column c.
    bricks: [u16; GRID],
    /// The ball broke a brick in the previous frame.
    struck: bool,
}

impl Breakout {
    #[cfg(test)]
    pub(crate) fn paddle(&self) -> i32 {
        self.paddle
    }

    #[cfg(test)]
    pub(crate) fn ball_col(&self) -> i32 {
        self.ball.0
    }

    fn refill(&mut self) {
        for row in BRICK_ROWS {
            self.bricks[row] = ROW_BITS;
        }
    }

    fn brick(&self, col: i32, row: i32) -> bool {
        self.bricks[row as usize] & (1 << col) != 0
    }
}

impl Game for Breakout {
    const CHANNELS: &'static [&'static str] = &["paddle", "ball", "trail", "brick"];
    /// Brick, trail, ball, paddle.
    const DRAW_ORDER: &'static [usize] = &[3, 2, 1, 0];

    fn new(_ramping: bool, dice: &mut Dice) -> Self {
        let col = if dice.below(2) == 0 { 0 } else { LAST };
        let mut game = Self { paddle: 4, ball: (col, 3), velocity: (if col == 0 { 1 } else { -1 }, 1), trail: (col, 3), bricks: [0; GRID], struck: false };
        game.refill();
        game
    }

    fn act(&mut self, action: Action, _dice: &mut Dice) -> (u32, bool) {
        // Up and down move nothing: the paddle stays on its row.
        self.paddle = (self.paddle + action.offset().0).clamp(0, LAST);
        let (col, row) = self.ball;
        let (mut dx, mut dy) = self.velocity;
        let (mut next_col, mut next_row) = (col + dx, row + dy);
        let (mut reward, mut over, mut hit) = (0, false, false);
        if !(0..=LAST).contains(&next_col) {
            next_col = next_col.clamp(0, LAST);
            dx = -dx;
        }
        if next_row < 0 {
            next_row = 0;
            dy = -dy;
        } else if self.brick(next_col, next_row) {
            hit = true;
            if !self.struck {
                reward = 1;
                self.bricks[next_row as usize] &= !(1 << next_col);
                next_row = row;
                dy = -dy;
            }
        } else if next_row == LAST {
            if self.bricks.iter().all(|&row| row == 0) {
                self.refill();
            }
            if col == self.paddle {
                dy = -dy;
                next_row = row;
            } else if next_col == self.paddle {
                dx = -dx;
                dy = -dy;
                next_row = row;
            } else {
                over = true;
            }
        }
        self.struck = hit;
        self.trail = self.ball;
        self.ball = (next_col, next_row);
        self.velocity = (dx, dy);
        (reward, over)
    }

    fn draw(&self, grid: &mut impl Canvas) {
        grid.set(LAST, self.paddle, 0);
        grid.set(self.ball.1, self.ball.0, 1);
        grid.set(self.trail.1, self.trail.0, 2);
        for (row, &cols) in self.bricks.iter().enumerate() {
            grid.mark_bits(row, 3, cols);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::minatar::Grid;

    fn game() -> (Breakout, Dice) {
        let mut dice = Dice::new(0);
        (Breakout::new(true, &mut dice), dice)
    }

    /// A board with only the given bricks and the ball at `ball` heading `velocity`.
    fn board(ball: (i32, i32), velocity: (i32, i32), bricks: &[(usize, usize)]) -> (Breakout, Dice) {
        let (mut g, dice) = game();
        g.bricks = [0; GRID];
        for &(row, col) in bricks {
            g.bricks[row] |= 1 << col;
        }
        g.ball = ball;
        g.trail = ball;
        g.velocity = velocity;
        (g, dice)
    }

    #[test]
    fn the_ball_starts_in_row_3_at_a_side_column_heading_down_towards_the_middle() {
        let mut starts = std::collections::BTreeSet::new();
        for seed in 0..32 {
            let g = Breakout::new(true, &mut Dice::new(seed));
            starts.insert((g.ball, g.velocity));
            assert_eq!((g.paddle, g.trail, g.struck), (4, g.ball, false));
            assert_eq!(g.bricks, [0, ROW_BITS, ROW_BITS, ROW_BITS, 0, 0, 0, 0, 0, 0]);
        }
        assert_eq!(starts.into_iter().collect::<Vec<_>>(), vec![((0, 3), (1, 1)), ((9, 3), (-1, 1))]);
    }

    #[test]
    fn the_paddle_moves_one_column_per_left_or_right_and_stops_at_the_wall() {
        let (mut g, mut dice) = board((5, 5), (1, -1), &[]);
        g.act(Action::Left, &mut dice);
        assert_eq!(g.paddle, 3);
        for a in [Action::Up, Action::Down, Action::Fire, Action::Noop] {
            g.act(a, &mut dice);
            assert_eq!(g.paddle, 3, "{a:?} does not move the paddle");
        }
        g.act(Action::Right, &mut dice);
        assert_eq!(g.paddle, 4);
        g.paddle = 9;
        g.act(Action::Right, &mut dice);
        assert_eq!(g.paddle, 9);
    }

    #[test]
    fn a_brick_hit_gives_reward_1_removes_the_brick_and_sends_the_ball_back_down() {
        // Ball at (col 4, row 4) heading up-right: its target (5, 3) is a brick.
        let (mut g, mut dice) = board((4, 4), (1, -1), &[(3, 5)]);
        assert_eq!(g.act(Action::Noop, &mut dice), (1, false));
        assert!(!g.brick(5, 3));
        assert_eq!((g.ball, g.velocity, g.trail), ((5, 4), (1, 1), (4, 4)));
    }

    #[test]
    fn a_brick_met_on_the_frame_after_a_hit_is_passed_through_without_reward() {
        // As the package does (observed with the ball at (4, 2) heading up-right and bricks at
        // row 1 col 5 and row 3 col 6): the second brick is entered, not broken, no reward.
        let (mut g, mut dice) = board((4, 2), (1, -1), &[(1, 5), (3, 6)]);
        assert_eq!(g.act(Action::Noop, &mut dice), (1, false));
        assert_eq!((g.ball, g.velocity), ((5, 2), (1, 1)));
        assert_eq!(g.act(Action::Noop, &mut dice), (0, false));
        assert_eq!((g.ball, g.brick(6, 3)), ((6, 3), true));
        assert_eq!(g.act(Action::Noop, &mut dice), (0, false));
        assert_eq!((g.ball, g.struck), ((7, 4), false));
    }

    #[test]
    fn the_side_and_top_walls_reflect_the_ball() {
        let (mut g, mut dice) = board((0, 5), (-1, -1), &[]);
        g.act(Action::Noop, &mut dice);
        assert_eq!((g.ball, g.velocity), ((0, 4), (1, -1)));
        let (mut g, mut dice) = board((3, 0), (1, -1), &[]);
        g.act(Action::Noop, &mut dice);
        assert_eq!((g.ball, g.velocity), ((4, 0), (1, 1)));
    }

    #[test]
    fn the_paddle_under_the_ball_bounces_it_up_beside_it_back_and_a_miss_ends_the_game() {
        for (paddle, expect) in [(3, Some(((4, 8), (1, -1)))), (4, Some(((4, 8), (-1, -1)))), (6, None)] {
            let (mut g, mut dice) = board((3, 8), (1, 1), &[(1, 0)]);
            g.paddle = paddle;
            let (reward, over) = g.act(Action::Noop, &mut dice);
            assert_eq!((reward, over), (0, expect.is_none()), "paddle in column {paddle}");
            assert_eq!(g.ball, expect.map_or((4, 9), |e| e.0));
            if let Some((_, v)) = expect {
                assert_eq!(g.velocity, v);
            }
        }
    }

    #[test]
    fn the_bricks_refill_when_the_ball_reaches_the_bottom_row_with_none_left() {
        let (mut g, mut dice) = board((3, 8), (1, 1), &[]);
        g.paddle = 6;
        assert_eq!(g.act(Action::Noop, &mut dice), (0, true));
        assert_eq!(g.bricks.iter().map(|row| row.count_ones()).sum::<u32>(), 30);
    }

    #[test]
    fn it_draws_paddle_ball_trail_and_bricks_in_their_channels() {
        let (mut g, mut dice) = game();
        g.act(Action::Noop, &mut dice);
        let mut grid = Grid::new(4);
        g.draw(&mut grid);
        assert_eq!(grid.active(0), vec![(9, 4)]);
        assert_eq!(grid.active(1), vec![(g.ball.1 as usize, g.ball.0 as usize)]);
        assert_eq!(grid.active(2), vec![(3, if g.ball.0 == 1 { 0 } else { 9 })]);
        assert_eq!(grid.active(3).len(), 30);
    }
}
