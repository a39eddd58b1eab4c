//! The study's gridworlds: one layout, a family of tasks on it (goal and reward), exact action
//! values by value iteration.
//!
//! Layout (9 × 9): the agent starts in the top-left corner; a wall runs down column 4 from the
//! top, open only in its two lowest cells, so that the base goal in the top-right corner is 16
//! steps away around it. Four actions (up, down, left, right); moving into a wall or the border
//! stays. Reaching the goal ends the episode.

/// Actions: up, down, left, right.
pub const ACTIONS: usize = 4;

/// The layout.
#[derive(Debug, Clone)]
pub struct Grid {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    walls: Vec<bool>,
    /// The start state.
    pub start: usize,
}

impl Default for Grid {
    fn default() -> Self {
        let (width, height) = (9, 9);
        let mut walls = vec![false; width * height];
        for row in 0..height - 2 {
            walls[row * width + 4] = true;
        }
        Self {
            width,
            height,
            walls,
            start: 0,
        }
    }
}

impl Grid {
    /// Number of states (cells, walls included: they are never entered).
    pub fn states(&self) -> usize {
        self.width * self.height
    }

    /// The cell at (row, column).
    pub fn cell(&self, row: usize, col: usize) -> usize {
        row * self.width + col
    }

    /// Where action `a` leads from `s` (deterministic).
    pub fn next(&self, s: usize, a: usize) -> usize {
        let (row, col) = (s / self.width, s % self.width);
        let (r, c) = match a {
            0 if row > 0 => (row - 1, col),
            1 if row + 1 < self.height => (row + 1, col),
            2 if col > 0 => (row, col - 1),
            3 if col + 1 < self.width => (row, col + 1),
            _ => (row, col),
        };
        let to = self.cell(r, c);
        if self.walls[to] {
            s
        } else {
            to
        }
    }

    /// Whether `s` is a wall.
    pub fn is_wall(&self, s: usize) -> bool {
        self.walls[s]
    }

    /// Shortest-path distances to `goal` (breadth-first; `usize::MAX` where unreachable).
    pub fn distances_to(&self, goal: usize) -> Vec<usize> {
        let mut dist = vec![usize::MAX; self.states()];
        let mut queue = std::collections::VecDeque::from([goal]);
        dist[goal] = 0;
        while let Some(s) = queue.pop_front() {
            for a in 0..ACTIONS {
                // Moves are symmetric on a grid: a neighbour of s reaches s in one step.
                let n = self.next(s, a);
                if dist[n] == usize::MAX {
                    dist[n] = dist[s] + 1;
                    queue.push_back(n);
                }
            }
        }
        dist
    }
}

/// How a task rewards.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reward {
    /// −1 per step until the goal.
    Base,
    /// The base reward times a positive factor.
    Scaled(f64),
    /// The base reward plus potential-based shaping γΦ(s') − Φ(s), Φ(s) = −`weight`·(distance
    /// to the goal), Φ = 0 at the goal (Ng et al.: the same optimal policy).
    Shaped(f64),
}

/// A task of the family.
#[derive(Debug, Clone)]
pub struct Task {
    /// The goal cell.
    pub goal: usize,
    /// Its reward.
    pub reward: Reward,
    distances: Vec<usize>,
}

impl Task {
    /// The task of `goal` with `reward` on `grid`.
    pub fn new(grid: &Grid, goal: usize, reward: Reward) -> Self {
        Self {
            goal,
            reward,
            distances: grid.distances_to(goal),
        }
    }

    /// Reward of the step s → s2 (γ for the shaping term).
    pub fn reward(&self, s: usize, s2: usize, gamma: f64) -> f64 {
        match self.reward {
            Reward::Base => -1.0,
            Reward::Scaled(k) => -k,
            Reward::Shaped(w) => {
                let phi = |x: usize| -w * self.distances[x] as f64;
                -1.0 + gamma * phi(s2) - phi(s)
            }
        }
    }

    /// Whether the episode ends on entering `s`.
    pub fn terminal(&self, s: usize) -> bool {
        s == self.goal
    }

    /// Steps of the shortest path from `s` to the goal.
    pub fn distance(&self, s: usize) -> usize {
        self.distances[s]
    }

    /// Q* by value iteration (row-major `[states, ACTIONS]`, 0 at the goal and at walls).
    pub fn optimal_q(&self, grid: &Grid, gamma: f64) -> Vec<f64> {
        let n = grid.states();
        let mut v = vec![0.0f64; n];
        let mut q = vec![0.0f64; n * ACTIONS];
        for _ in 0..10_000 {
            let mut change = 0.0f64;
            for s in (0..n).filter(|&s| !grid.is_wall(s) && !self.terminal(s)) {
                for a in 0..ACTIONS {
                    let s2 = grid.next(s, a);
                    let future = if self.terminal(s2) { 0.0 } else { v[s2] };
                    q[s * ACTIONS + a] = self.reward(s, s2, gamma) + gamma * future;
                }
                let best = q[s * ACTIONS..(s + 1) * ACTIONS]
                    .iter()
                    .copied()
                    .fold(f64::NEG_INFINITY, f64::max);
                change = change.max((best - v[s]).abs());
                v[s] = best;
            }
            if change < 1e-12 {
                break;
            }
        }
        q
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_layout_forces_the_detour_and_q_star_follows_it() {
        let grid = Grid::default();
        let goal = grid.cell(0, 8);
        let task = Task::new(&grid, goal, Reward::Base);
        assert_eq!(
            task.distance(grid.start),
            7 + 8 + 7,
            "down 7, across 8, up 7"
        );
        let gamma = 0.95;
        let q = task.optimal_q(&grid, gamma);
        // From the start, down and right both begin a shortest path; up and left waste a step.
        let row = &q[..ACTIONS];
        assert_eq!(row[1], row[3]);
        assert!(row[0] < row[1] && row[2] < row[1], "{row:?}");
        // V*(start) = −(1 − γ^d)/(1 − γ) for d steps.
        let d = task.distance(grid.start) as i32;
        let v = (1.0 - gamma.powi(d)) / (1.0 - gamma);
        assert!((row[1] + v).abs() < 1e-9, "{} vs {}", row[1], -v);
    }

    #[test]
    fn scaling_and_shaping_keep_the_ranking_of_actions_in_every_state() {
        let grid = Grid::default();
        let goal = grid.cell(0, 8);
        let gamma = 0.95;
        let base = Task::new(&grid, goal, Reward::Base).optimal_q(&grid, gamma);
        for reward in [Reward::Scaled(10.0), Reward::Shaped(0.5)] {
            let other = Task::new(&grid, goal, reward).optimal_q(&grid, gamma);
            for s in 0..grid.states() {
                let (b, o) = (
                    &base[s * ACTIONS..][..ACTIONS],
                    &other[s * ACTIONS..][..ACTIONS],
                );
                let p = cash::kendall::pairs_quadratic(b, o);
                assert_eq!(
                    p.distance(0.5),
                    0.0,
                    "{reward:?} at state {s}: {b:?} vs {o:?}"
                );
            }
        }
    }
}
