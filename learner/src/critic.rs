//! `n_critics` quantile critics fused into one batched network.
//!
//! Each critic is the MLP `[obs; act] → [Linear → ReLU]×L → Linear(n_quantiles)` of sb3-contrib's
//! `QuantileCritics`. Instead of `n_critics` separate MLPs we stack their layers: layer `l` holds
//! `weight: [C, out, in]` (critic `c`'s PyTorch `[out, in]` matrix in slice `c`) and
//! `bias: [C, 1, out]`, and one `baddbmm` evaluates all critics at once. Mathematically this is
//! exactly the sb3 computation (the critics share nothing); it just issues a third as many kernels.
//!
//! Output layout is sb3's: `Z(s, a)` of shape `[B, C, Q]`.

use crate::adam::is_host_f32;
use crate::init;
use rand_chacha::ChaCha8Rng;
use tch::{nn, no_grad, Device, Tensor};

/// One layer of all critics: `weight [C, out, in]`, `bias [C, 1, out]`.
pub struct StackedLinear {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl StackedLinear {
    fn new(path: nn::Path, n: usize, fan_in: usize, fan_out: usize, rng: &mut ChaCha8Rng) -> Self {
        let bound = init::linear_bound(fan_in);
        let device = path.device();
        let (c, i, o) = (n as i64, fan_in as i64, fan_out as i64);
        // Critic by critic, weight then bias, like n independent nn.Linear's.
        let mut ws = Vec::new();
        let mut bs = Vec::new();
        for _ in 0..n {
            ws.push(init::uniform(rng, &[o, i], bound, device));
            bs.push(init::uniform(rng, &[1, o], bound, device));
        }
        let w = Tensor::stack(&ws, 0);
        let b = Tensor::stack(&bs, 0);
        debug_assert_eq!(w.size(), [c, o, i]);
        StackedLinear { weight: path.var_copy("weight", &w), bias: path.var_copy("bias", &b) }
    }

    /// `x: [C, B, in] → [C, B, out]`.
    fn forward(&self, x: &Tensor) -> Tensor {
        self.bias.baddbmm(x, &self.weight.transpose(1, 2), 1.0, 1.0)
    }
}

pub struct Critics {
    pub vs: nn::VarStore,
    pub layers: Vec<StackedLinear>,
    pub n_critics: usize,
    pub n_quantiles: usize,
}

impl Critics {
    pub fn new(
        device: Device,
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        n_critics: usize,
        n_quantiles: usize,
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let mut layers = Vec::new();
        let mut fan_in = obs_dim + act_dim;
        for (i, &h) in hidden.iter().chain(std::iter::once(&n_quantiles)).enumerate() {
            layers.push(StackedLinear::new(&root / "layer" / i, n_critics, fan_in, h, rng));
            fan_in = h;
        }
        Critics { vs, layers, n_critics, n_quantiles }
    }

    /// A copy with the same weights whose parameters do not require grad (the target critics).
    pub fn frozen_copy(&self) -> Critics {
        let device = self.vs.device();
        let mut vs = nn::VarStore::new(device);
        let root = vs.root();
        let layers = self
            .layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let p = &root / "layer" / i;
                StackedLinear {
                    weight: p.var_copy("weight", &l.weight.detach()),
                    bias: p.var_copy("bias", &l.bias.detach()),
                }
            })
            .collect();
        vs.freeze();
        Critics { vs, layers, n_critics: self.n_critics, n_quantiles: self.n_quantiles }
    }

    pub fn named_params(&self) -> Vec<(String, &Tensor)> {
        let mut out = Vec::new();
        for (i, l) in self.layers.iter().enumerate() {
            out.push((format!("layer.{i}.weight"), &l.weight));
            out.push((format!("layer.{i}.bias"), &l.bias));
        }
        out
    }

    pub fn params(&self) -> Vec<Tensor> {
        self.named_params().into_iter().map(|(_, t)| t.shallow_clone()).collect()
    }

    /// Quantiles `Z(s, a)`, shape `[B, C, Q]`.
    pub fn forward(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        let x = Tensor::cat(&[obs, act], 1);
        let b = x.size()[0];
        let c = self.n_critics as i64;
        let mut h = x.unsqueeze(0).expand([c, b, -1], false);
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h);
            if i < last {
                h = h.relu();
            }
        }
        h.permute([1, 0, 2])
    }

    /// Polyak averaging `θ' ← (1 − τ)θ' + τθ` of `self` (target) towards `online`,
    /// as sb3's `polyak_update` (`mul_(1 − τ)` then `add_(θ, alpha = τ)`): `θ'·(1 − τ) + θ·τ` in
    /// f32, in that order. On the CPU one pass per tensor in plain Rust (the same arithmetic as
    /// the three libtorch kernels per tensor it replaces, see [`crate::adam`]).
    pub fn polyak_towards(&self, online: &Critics, tau: f64) {
        no_grad(|| {
            for (t, p) in self.params().iter_mut().zip(online.params()) {
                assert_eq!(t.size(), p.size(), "Polyak: target and online shapes differ");
                if is_host_f32(t) && is_host_f32(&p) {
                    let n = t.numel();
                    // SAFETY: two distinct contiguous f32 CPU tensors of n elements (the target
                    // critics are copies, never views of the online ones), owned by the training
                    // thread, neither saved by autograd (the target critics do not require grad).
                    let (t, p) = unsafe {
                        (
                            std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, n),
                            std::slice::from_raw_parts(p.data_ptr() as *const f32, n),
                        )
                    };
                    polyak_host(t, p, (1.0 - tau) as f32, tau as f32);
                } else {
                    let _ = t.g_mul_scalar_(1.0 - tau);
                    let _ = t.g_add_(&(p * tau));
                }
            }
        });
    }
}

/// `t ← t·keep + p·tau`, element by element (panics if the lengths differ).
pub fn polyak_host(t: &mut [f32], p: &[f32], keep: f32, tau: f32) {
    assert_eq!(t.len(), p.len(), "Polyak: target and online lengths differ");
    for (t, &p) in t.iter_mut().zip(p) {
        *t = *t * keep + p * tau;
    }
}
