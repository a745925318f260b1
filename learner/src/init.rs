//! PyTorch's default `nn.Linear` initialisation, drawn from a seeded ChaCha stream.
//!
//! `nn.Linear.reset_parameters` uses `kaiming_uniform_(a = √5)` for the weight, i.e.
//! `U(−1/√fan_in, 1/√fan_in)`, and the same bound for the bias. (tch's `LinearConfig::default()`
//! uses a different Kaiming gain, so we do not use it.) The values are drawn on the host from our
//! own RNG, so initialisation is identical on CPU and CUDA and independent of libtorch's global
//! generator (which parallel tests would race on).

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

/// Bound of PyTorch's default Linear init for a layer with `fan_in` inputs.
pub fn linear_bound(fan_in: usize) -> f32 {
    1.0 / (fan_in as f32).sqrt()
}

/// A tensor of shape `dims` with entries `U(−bound, bound)`.
pub fn uniform(rng: &mut ChaCha8Rng, dims: &[i64], bound: f32, device: Device) -> Tensor {
    let n: i64 = dims.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
    Tensor::from_slice(&data).view(dims).to_kind(Kind::Float).to_device(device)
}
