//! The 2-D simulation's step rules (method.md §14.1), in the order:
//!
//! ```text
//! p_cmd = primitive output at step n
//! if segment p_{n-1} → p_cmd crosses a wall:  p_n = p_{n-1}; blocked += 1   else: p_n = p_cmd; blocked = 0
//! success  = dist(g, segment[p_{n-1}, p_n]) < 0.03
//! r_n      = r_a + r_o + (200 if success else 0)
//! terminal = success or blocked >= 20;   truncated = (n == 450) and not terminal
//! o_{n+1}  = p_n − μ_g
//! ```
//! Decisions where the thesis is silent (§14.1 "Unspecified"): `δp` is the *executed* (wall-
//! clipped) motion, so a blocked step costs no action; touching the obstacle only costs.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::geometry::{segment_distance, Sim2dGeometry};

/// Rule constants of the simulation (thesis values as defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct Sim2dRules {
    /// Episode horizon (steps).
    pub horizon: usize,
    /// Consecutive blocked steps that end the episode as a failure.
    pub block_limit: u32,
    /// `r_a = −action_weight · δpᵀδp`.
    pub action_weight: f64,
    /// `r_o = −obstacle_weight · (d_o − d)` within `d_o`.
    pub obstacle_weight: f64,
    /// `r_T` on success.
    pub success_reward: f64,
}

impl Default for Sim2dRules {
    fn default() -> Self {
        Self {
            horizon: 450,
            block_limit: 20,
            action_weight: 0.1,
            obstacle_weight: 100.0,
            success_reward: 200.0,
        }
    }
}

/// The reward terms and success of one move `prev → p` (m) towards the true goal `goal`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MoveScore {
    pub action_cost: f64,
    pub obstacle_cost: f64,
    pub terminal_reward: f64,
    pub success: bool,
}

impl Sim2dRules {
    /// Scores the executed move `prev → p`: `r_a = −w_a δpᵀδp`, `r_o = −w_o (d_o − d)` within the
    /// obstacle's cost radius `d_o`, and `r_T` when the segment passes within the success radius of
    /// `goal`. Used by the simulation and by the scene task over a measured robot.
    pub fn score(&self, geometry: &Sim2dGeometry, prev: [f64; 2], p: [f64; 2], goal: [f64; 2]) -> MoveScore {
        let dp = [p[0] - prev[0], p[1] - prev[1]];
        let action_cost = -self.action_weight * (dp[0] * dp[0] + dp[1] * dp[1]);
        let d = geometry.obstacle_distance(p);
        let r0 = geometry.obstacle_cost_radius;
        let obstacle_cost = if d <= r0 { -self.obstacle_weight * (r0 - d) } else { 0.0 };
        let success = segment_distance(goal, prev, p) < geometry.success_radius;
        let terminal_reward = if success { self.success_reward } else { 0.0 };
        MoveScore { action_cost, obstacle_cost, terminal_reward, success }
    }
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Sim2dStep {
    /// Position after the step.
    pub p: [f64; 2],
    /// The move was refused by a wall (position reset to the previous one).
    pub blocked: bool,
    pub action_cost: f64,
    pub obstacle_cost: f64,
    pub terminal_reward: f64,
    pub reward: f64,
    pub success: bool,
    pub terminated: bool,
    pub truncated: bool,
    /// The step moved the robot into (or within) the restricted zone active at this step.
    pub in_zone: bool,
}

/// The simulated robot: a point that goes where it is commanded unless a wall is in the way.
#[derive(Debug, Clone)]
pub struct Sim2d {
    pub geometry: Sim2dGeometry,
    pub rules: Sim2dRules,
    p: [f64; 2],
    goal: [f64; 2],
    n: usize,
    blocked: u32,
    done: bool,
}

impl Sim2d {
    pub fn new(geometry: Sim2dGeometry, rules: Sim2dRules) -> Self {
        Self { geometry, rules, p: [0.0; 2], goal: [0.0; 2], n: 0, blocked: 0, done: true }
    }

    /// Starts an episode at `start` with true goal `goal`.
    pub fn reset(&mut self, start: [f64; 2], goal: [f64; 2]) {
        self.p = start;
        self.goal = goal;
        self.n = 0;
        self.blocked = 0;
        self.done = false;
    }

    /// Current position.
    pub fn position(&self) -> [f64; 2] {
        self.p
    }

    /// The true goal of this episode.
    pub fn goal(&self) -> [f64; 2] {
        self.goal
    }

    /// Steps taken in this episode.
    pub fn steps(&self) -> usize {
        self.n
    }

    /// Consecutive blocked steps so far.
    pub fn blocked_count(&self) -> u32 {
        self.blocked
    }

    /// The policy's observation `p − μ_g`.
    pub fn observation(&self) -> [f64; 2] {
        [self.p[0] - self.geometry.mu_g[0], self.p[1] - self.geometry.mu_g[1]]
    }

    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Applies the commanded position `p_cmd` (m). Calling it after the episode ended is a
    /// caller bug and returns a terminated no-op step.
    pub fn step(&mut self, p_cmd: [f64; 2]) -> Sim2dStep {
        if self.done {
            return Sim2dStep { p: self.p, terminated: true, ..Default::default() };
        }
        self.n += 1;
        let prev = self.p;
        let blocked = !p_cmd.iter().all(|x| x.is_finite()) || self.geometry.crosses_wall(prev, p_cmd);
        if blocked {
            self.blocked += 1;
        } else {
            self.p = p_cmd;
            self.blocked = 0;
        }
        let MoveScore { action_cost, obstacle_cost, terminal_reward, success } =
            self.rules.score(&self.geometry, prev, self.p, self.goal);
        let terminated = success || self.blocked >= self.rules.block_limit;
        let truncated = !terminated && self.n >= self.rules.horizon;
        self.done = terminated || truncated;
        Sim2dStep {
            p: self.p,
            blocked,
            action_cost,
            obstacle_cost,
            terminal_reward,
            reward: action_cost + obstacle_cost + terminal_reward,
            success,
            terminated,
            truncated,
            // A move *into* the zone; a wall-refused step does not move (it can only leave the
            // robot where an earlier step, possibly before the zone's first step, put it).
            in_zone: !blocked && self.geometry.zone.contains(self.n, self.p, 1e-6),
        }
    }
}

/// Samples the per-episode true goal `g ~ 𝒩(μ_g, Σ_g)` from a seeded stream: the same seed
/// gives the same goals in the same order.
#[derive(Debug, Clone)]
pub struct GoalSampler {
    rng: ChaCha8Rng,
    mean: [f64; 2],
    /// Lower Cholesky factor of Σ_g.
    l: [f64; 3],
}

impl GoalSampler {
    /// `sigma` row-major 2×2, symmetric positive definite.
    pub fn new(mean: [f64; 2], sigma: [f64; 4], seed: u64) -> Self {
        let l11 = sigma[0].sqrt();
        let l21 = sigma[2] / l11;
        let l22 = (sigma[3] - l21 * l21).max(0.0).sqrt();
        Self { rng: ChaCha8Rng::seed_from_u64(seed), mean, l: [l11, l21, l22] }
    }

    pub fn sample(&mut self) -> [f64; 2] {
        let z0: f64 = StandardNormal.sample(&mut self.rng);
        let z1: f64 = StandardNormal.sample(&mut self.rng);
        [self.mean[0] + self.l[0] * z0, self.mean[1] + self.l[1] * z0 + self.l[2] * z1]
    }
}
