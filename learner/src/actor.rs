//! The squashed-Gaussian actor (sb3 `Actor` with `SquashedDiagGaussianDistribution`).
//!
//! `obs → [Linear → ReLU]×L → (mean head, log_std head)`, `log_std` clamped to `[−20, 2]`,
//! `u = mean + exp(log_std)·ε`, action `a = tanh(u)`,
//! `log π(a|s) = Σ_i [log 𝒩(u_i; mean_i, std_i) − log(1 − a_i² + 1e-6)]`,
//! deterministic action `tanh(mean)`. The parameters live in the actor's own `VarStore`.

use crate::init;
use rand_chacha::ChaCha8Rng;
use tch::{nn, Device, Tensor};

pub const LOG_STD_MIN: f64 = -20.0;
pub const LOG_STD_MAX: f64 = 2.0;
/// sb3's `SquashedDiagGaussianDistribution.epsilon` in the tanh log-det correction.
pub const TANH_EPS: f64 = 1e-6;

/// A dense layer in PyTorch layout: `weight` is `[out, in]`, `bias` is `[out]`.
pub struct Linear {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl Linear {
    /// Registers `weight`/`bias` under `path`, PyTorch default init.
    pub fn new(path: nn::Path, fan_in: usize, fan_out: usize, rng: &mut ChaCha8Rng) -> Self {
        let bound = init::linear_bound(fan_in);
        let device = path.device();
        let (i, o) = (fan_in as i64, fan_out as i64);
        let w = init::uniform(rng, &[o, i], bound, device);
        let b = init::uniform(rng, &[o], bound, device);
        Linear { weight: path.var_copy("weight", &w), bias: path.var_copy("bias", &b) }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.linear(&self.weight, Some(&self.bias))
    }
}

pub struct Actor {
    pub vs: nn::VarStore,
    pub trunk: Vec<Linear>,
    pub mu: Linear,
    pub log_std: Linear,
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl Actor {
    pub fn new(
        device: Device,
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let mut trunk = Vec::new();
        let mut fan_in = obs_dim;
        for (i, &h) in hidden.iter().enumerate() {
            trunk.push(Linear::new(&root / "trunk" / i, fan_in, h, rng));
            fan_in = h;
        }
        let mu = Linear::new(&root / "mu", fan_in, act_dim, rng);
        let log_std = Linear::new(&root / "log_std", fan_in, act_dim, rng);
        Actor { vs, trunk, mu, log_std, obs_dim, act_dim }
    }

    /// Parameters in a fixed order with stable names (checkpoint keys, export names).
    pub fn named_params(&self) -> Vec<(String, &Tensor)> {
        let mut out = Vec::new();
        for (i, l) in self.trunk.iter().enumerate() {
            out.push((format!("trunk.{i}.weight"), &l.weight));
            out.push((format!("trunk.{i}.bias"), &l.bias));
        }
        out.push(("mu.weight".into(), &self.mu.weight));
        out.push(("mu.bias".into(), &self.mu.bias));
        out.push(("log_std.weight".into(), &self.log_std.weight));
        out.push(("log_std.bias".into(), &self.log_std.bias));
        out
    }

    pub fn params(&self) -> Vec<Tensor> {
        self.named_params().into_iter().map(|(_, t)| t.shallow_clone()).collect()
    }

    /// `(mean, clamped log_std)`, each `[B, A]`.
    pub fn mean_log_std(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let mut h = obs.shallow_clone();
        for l in &self.trunk {
            h = l.forward(&h).relu();
        }
        let mean = self.mu.forward(&h);
        let log_std = self.log_std.forward(&h).clamp(LOG_STD_MIN, LOG_STD_MAX);
        (mean, log_std)
    }

    /// Reparameterised sample with the given standard-normal noise `eps` (`[B, A]`):
    /// returns `(action = tanh(u), log π(action|obs))` with shapes `[B, A]` and `[B]`.
    pub fn sample(&self, obs: &Tensor, eps: &Tensor) -> (Tensor, Tensor) {
        let (mean, log_std) = self.mean_log_std(obs);
        let std = log_std.exp();
        let u = &mean + &std * eps;
        let action = u.tanh();
        // torch.distributions.Normal.log_prob, written out as PyTorch does it.
        let var = std.square();
        let log_scale = std.log();
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let gauss = (-(&u - &mean).square() / (var * 2.0) - log_scale - half_log_2pi)
            .sum_dim_intlist(-1, false, None);
        // (1 − a²) + 1e-6, rounded in the same order as PyTorch.
        let log_det = ((action.square().neg() + 1.0) + TANH_EPS).log().sum_dim_intlist(-1, false, None);
        (action, gauss - log_det)
    }

    /// `tanh(mean)`.
    pub fn deterministic(&self, obs: &Tensor) -> Tensor {
        self.mean_log_std(obs).0.tanh()
    }
}
