//! Adam over plain tensors, with its state in the open so it can be checkpointed exactly.
//!
//! This is PyTorch's single-tensor `torch.optim.Adam` (the CPU default), operation by operation:
//!
//! ```text
//! step += 1
//! m.lerp_(g, 1 − β1)
//! v.mul_(β2).addcmul_(g, g, value = 1 − β2)
//! denom = v.sqrt() / √(1 − β2^step) + eps
//! θ.addcdiv_(m, denom, value = −lr / (1 − β1^step))
//! ```
//!
//! (`addcmul_`/`addcdiv_` in tch take no `value`, so the scalar is folded into the first factor,
//! which is the same float rounding as ATen's `self + value * t1 * t2` / `self + value * t1 / t2`.)
//! No weight decay, no amsgrad.

use tch::{no_grad, Tensor};

pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Number of steps taken (PyTorch's `state["step"]`, shared by all parameters here).
    pub step: u64,
    /// First moments, one per parameter, same order as the parameter list.
    pub exp_avg: Vec<Tensor>,
    /// Second moments.
    pub exp_avg_sq: Vec<Tensor>,
}

impl Adam {
    pub fn new(params: &[Tensor], lr: f64, betas: (f64, f64), eps: f64) -> Self {
        let zeros = || -> Vec<Tensor> { params.iter().map(|p| p.detach().zeros_like()).collect() };
        Adam { lr, beta1: betas.0, beta2: betas.1, eps, step: 0, exp_avg: zeros(), exp_avg_sq: zeros() }
    }

    /// One Adam step on `params` (updated in place) with gradients `grads`.
    pub fn step(&mut self, params: &[Tensor], grads: &[Tensor]) {
        assert_eq!(params.len(), self.exp_avg.len(), "Adam: parameter count changed");
        assert_eq!(params.len(), grads.len(), "Adam: one gradient per parameter");
        self.step += 1;
        let t = self.step as f64;
        let bias_correction1 = 1.0 - self.beta1.powf(t);
        let bias_correction2 = 1.0 - self.beta2.powf(t);
        let step_size = self.lr / bias_correction1;
        let bias_correction2_sqrt = bias_correction2.sqrt();
        no_grad(|| {
            for (((p, g), m), v) in
                params.iter().zip(grads).zip(self.exp_avg.iter_mut()).zip(self.exp_avg_sq.iter_mut())
            {
                let _ = m.lerp_(g, 1.0 - self.beta1);
                let _ = v.g_mul_scalar_(self.beta2);
                let _ = v.addcmul_(&(g * (1.0 - self.beta2)), g);
                let denom = v.sqrt() / bias_correction2_sqrt + self.eps;
                let _ = p.shallow_clone().addcdiv_(&(&*m * -step_size), &denom);
            }
        });
    }
}
