//! Gymnasium `Pendulum-v1`, exactly (with its 200-step `TimeLimit`).
//!
//! State `(θ, θ̇)`, observation `[cos θ, sin θ, θ̇]`, torque `u ∈ [−2, 2]`,
//! cost `angle_normalize(θ)² + 0.1 θ̇² + 0.001 u²`, semi-implicit Euler with `dt = 0.05`,
//! `θ̇` clipped to `±8`. Reset draws `θ ~ U(−π, π)`, `θ̇ ~ U(−1, 1)`. Never terminates; the
//! episode is truncated after 200 steps.

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

pub const MAX_SPEED: f64 = 8.0;
pub const MAX_TORQUE: f64 = 2.0;
pub const DT: f64 = 0.05;
pub const G: f64 = 10.0;
pub const M: f64 = 1.0;
pub const L: f64 = 1.0;
pub const MAX_EPISODE_STEPS: usize = 200;

/// `((x + π) mod 2π) − π` with Python's floor modulo.
pub fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

pub struct Step {
    pub obs: [f32; 3],
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
}

pub struct Pendulum {
    pub theta: f64,
    pub theta_dot: f64,
    pub elapsed: usize,
    rng: ChaCha8Rng,
}

impl Pendulum {
    pub fn new(seed: u64) -> Self {
        Pendulum { theta: 0.0, theta_dot: 0.0, elapsed: 0, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    pub fn obs(&self) -> [f32; 3] {
        [self.theta.cos() as f32, self.theta.sin() as f32, self.theta_dot as f32]
    }

    pub fn reset(&mut self) -> [f32; 3] {
        self.theta = self.rng.random_range(-PI..PI);
        self.theta_dot = self.rng.random_range(-1.0..1.0);
        self.elapsed = 0;
        self.obs()
    }

    /// Apply torque `u` (clipped to ±2).
    pub fn step(&mut self, u: f64) -> Step {
        let u = u.clamp(-MAX_TORQUE, MAX_TORQUE);
        let (th, thdot) = (self.theta, self.theta_dot);
        let cost = angle_normalize(th).powi(2) + 0.1 * thdot.powi(2) + 0.001 * u.powi(2);
        let new_thdot = (thdot + (3.0 * G / (2.0 * L) * th.sin() + 3.0 / (M * L * L) * u) * DT)
            .clamp(-MAX_SPEED, MAX_SPEED);
        self.theta = th + new_thdot * DT;
        self.theta_dot = new_thdot;
        self.elapsed += 1;
        Step {
            obs: self.obs(),
            reward: -cost as f32,
            terminated: false,
            truncated: self.elapsed >= MAX_EPISODE_STEPS,
        }
    }
}
