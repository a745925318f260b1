//! Adam over plain tensors, with its state in the open so it can be checkpointed exactly.
//!
//! This is PyTorch's single-tensor `torch.optim.Adam` (the CPU default), element by element:
//!
//! ```text
//! step += 1
//! m ← m + (1 − β1)·(g − m)                       (m.lerp_(g, 1 − β1))
//! v ← v·β2 + ((1 − β2)·g)·g                       (v.mul_(β2).addcmul_(g, g, value = 1 − β2))
//! denom = √v / √(1 − β2^step) + eps
//! θ ← θ + (m · (−lr / (1 − β1^step))) / denom     (θ.addcdiv_(m, denom, value = −step_size))
//! ```
//!
//! No weight decay, no amsgrad. Two implementations of the same arithmetic:
//!
//! - **host** (CPU, f32, contiguous: the learner's case on a CPU): one pass over each tensor in
//!   plain Rust ([`adam_update_host`]), every operation in f32 and rounded in the order above.
//!   libtorch runs the same step as nine kernels per tensor (15 tensors: about 135 kernels per
//!   gradient step), each a dispatch and a parallel region on its own; see BENCHMARKS.md,
//!   "Learner: Adam in one pass".
//! - **tensor** (anything else, e.g. CUDA): the nine libtorch operations per tensor. (`addcmul_`
//!   /`addcdiv_` in tch take no `value`, so the scalar is folded into the first factor, which is
//!   the same float rounding as ATen's `self + value * t1 * t2` / `self + value * t1 / t2`.)
//!
//! The two agree to float rounding, not bit for bit: libtorch's vectorised `lerp` uses a fused
//! multiply-add, which the host pass does not.

use tch::{no_grad, Device, Kind, Tensor};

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

    /// One Adam step on `params` (updated in place) with gradients `grads`, one per parameter
    /// and of its shape. On the host pass where a tensor allows it, libtorch's kernels otherwise.
    pub fn step(&mut self, params: &[Tensor], grads: &[Tensor]) {
        self.step_with(params, grads, true)
    }

    /// [`Adam::step`], with the host pass allowed or not (`host = false`: libtorch's kernels
    /// for every tensor, what the tests compare the host pass with).
    fn step_with(&mut self, params: &[Tensor], grads: &[Tensor], host: bool) {
        assert_eq!(params.len(), self.exp_avg.len(), "Adam: parameter count changed");
        assert_eq!(params.len(), grads.len(), "Adam: one gradient per parameter");
        self.step += 1;
        let t = self.step as f64;
        let bias_correction1 = 1.0 - self.beta1.powf(t);
        let bias_correction2 = 1.0 - self.beta2.powf(t);
        let step_size = self.lr / bias_correction1;
        let bias_correction2_sqrt = bias_correction2.sqrt();
        let c = HostCoefficients {
            one_minus_beta1: (1.0 - self.beta1) as f32,
            beta2: self.beta2 as f32,
            one_minus_beta2: (1.0 - self.beta2) as f32,
            bias_correction2_sqrt: bias_correction2_sqrt as f32,
            eps: self.eps as f32,
            neg_step_size: -step_size as f32,
        };
        no_grad(|| {
            for (((p, g), m), v) in
                params.iter().zip(grads).zip(self.exp_avg.iter_mut()).zip(self.exp_avg_sq.iter_mut())
            {
                assert_eq!(p.size(), g.size(), "Adam: gradient shape differs from its parameter's");
                if host
                    && is_host_f32(p)
                    && is_host_f32(m)
                    && is_host_f32(v)
                    && g.device() == Device::Cpu
                    && g.kind() == Kind::Float
                {
                    let g = g.contiguous();
                    let n = p.numel();
                    // SAFETY: p, m, v and g are distinct contiguous f32 CPU tensors of n elements
                    // (checked above; m and v were made as zeros_like(p) and are only ever copied
                    // into), and nothing else touches them during this call: the training thread
                    // owns the networks, and autograd has no saved tensor of these that a later
                    // backward would read (each network steps after its own backward).
                    let (p, m, v, g) = unsafe {
                        (
                            std::slice::from_raw_parts_mut(p.data_ptr() as *mut f32, n),
                            std::slice::from_raw_parts_mut(m.data_ptr() as *mut f32, n),
                            std::slice::from_raw_parts_mut(v.data_ptr() as *mut f32, n),
                            std::slice::from_raw_parts(g.data_ptr() as *const f32, n),
                        )
                    };
                    adam_update_host(p, m, v, g, &c);
                } else {
                    let _ = m.lerp_(g, 1.0 - self.beta1);
                    let _ = v.g_mul_scalar_(self.beta2);
                    let _ = v.addcmul_(&(g * (1.0 - self.beta2)), g);
                    let denom = v.sqrt() / bias_correction2_sqrt + self.eps;
                    let _ = p.shallow_clone().addcdiv_(&(&*m * -step_size), &denom);
                }
            }
        });
    }
}

/// A tensor a host pass may read and write as a slice: CPU, f32, contiguous.
pub(crate) fn is_host_f32(t: &Tensor) -> bool {
    t.device() == Device::Cpu && t.kind() == Kind::Float && t.is_contiguous()
}

/// The step's scalars, in f32 as libtorch applies them to f32 tensors.
#[derive(Debug, Clone, Copy)]
pub struct HostCoefficients {
    pub one_minus_beta1: f32,
    pub beta2: f32,
    pub one_minus_beta2: f32,
    /// `√(1 − β2^step)`.
    pub bias_correction2_sqrt: f32,
    pub eps: f32,
    /// `−lr / (1 − β1^step)`.
    pub neg_step_size: f32,
}

/// One Adam step over one tensor's elements, in place: `p` parameters, `m`/`v` first and second
/// moments, `g` gradients, all of the same length (panics otherwise). The arithmetic of the
/// module docs, in f32, in that order; with AVX2 where the CPU has it (the same results: every
/// operation is a correctly rounded IEEE one, and none is fused).
pub fn adam_update_host(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], c: &HostCoefficients) {
    assert!(
        p.len() == m.len() && p.len() == v.len() && p.len() == g.len(),
        "Adam: parameter, moments and gradient lengths differ ({}, {}, {}, {})",
        p.len(),
        m.len(),
        v.len(),
        g.len()
    );
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        unsafe { adam_update_avx2(p, m, v, g, c) };
        return;
    }
    adam_update_portable(p, m, v, g, c);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn adam_update_avx2(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], c: &HostCoefficients) {
    adam_update_portable(p, m, v, g, c)
}

#[inline(always)]
fn adam_update_portable(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], c: &HostCoefficients) {
    for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
        *m += c.one_minus_beta1 * (g - *m);
        *v = *v * c.beta2 + (g * c.one_minus_beta2) * g;
        let denom = v.sqrt() / c.bias_correction2_sqrt + c.eps;
        *p += (*m * c.neg_step_size) / denom;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(rng: &mut ChaCha8Rng, shape: &[i64], scale: f32) -> Tensor {
        let n: i64 = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-scale..scale)).collect();
        Tensor::from_slice(&v).view(shape)
    }

    fn max_rel_diff(a: &Tensor, b: &Tensor) -> f64 {
        let d = (a - b).abs().max().double_value(&[]);
        d / b.abs().max().double_value(&[]).max(1e-30)
    }

    #[test]
    fn the_host_pass_agrees_with_libtorchs_kernels_over_many_steps() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Shapes of the learner's tensors, one with an odd length, and a gradient that is a
        // transposed (non-contiguous) view, as autograd can return for a batched weight.
        let shapes: [&[i64]; 4] = [&[2, 25, 256], &[2, 1, 25], &[257], &[1]];
        let init: Vec<Tensor> = shapes.iter().map(|s| random(&mut rng, s, 0.1)).collect();
        let host_params: Vec<Tensor> = init.iter().map(|t| t.copy().set_requires_grad(true)).collect();
        let ref_params: Vec<Tensor> = init.iter().map(|t| t.copy().set_requires_grad(true)).collect();
        let mut host = Adam::new(&host_params, 3e-4, (0.9, 0.999), 1e-8);
        let mut reference = Adam::new(&ref_params, 3e-4, (0.9, 0.999), 1e-8);
        for step in 0..50 {
            let grads: Vec<Tensor> = shapes
                .iter()
                .map(|s| {
                    if s.len() == 3 && step % 2 == 0 {
                        let (c, a, b) = (s[0], s[1], s[2]);
                        random(&mut rng, &[c, b, a], 1.0).transpose(1, 2)
                    } else {
                        random(&mut rng, s, 1.0)
                    }
                })
                .collect();
            assert_eq!(grads[0].is_contiguous(), step % 2 == 1, "every other gradient is a transposed view");
            host.step(&host_params, &grads);
            reference.step_with(&ref_params, &grads, false);
        }
        assert_eq!(host.step, 50);
        for (i, (h, r)) in host_params.iter().zip(&ref_params).enumerate() {
            // The parameters moved (by ~50 lr), and both paths moved them alike.
            assert!(max_rel_diff(&h.detach(), &init[i]) > 1e-4, "tensor {i} did not move");
            // Within a few f32 rounding steps of the parameters' size, far below how far they
            // moved (about 50·lr = 1.5e-2 at most).
            let moved = (h.detach() - &init[i]).abs().max().double_value(&[]);
            let size = r.detach().abs().max().double_value(&[]);
            let off = (h.detach() - r.detach()).abs().max().double_value(&[]);
            assert!(
                off <= 1e-6 * size,
                "tensor {i}: host and libtorch differ by {off} (size {size}, moved {moved})"
            );
            for (a, b) in
                [(&host.exp_avg[i], &reference.exp_avg[i]), (&host.exp_avg_sq[i], &reference.exp_avg_sq[i])]
            {
                assert!(max_rel_diff(a, b) <= 1e-5, "tensor {i}: moments differ by {}", max_rel_diff(a, b));
            }
        }
    }

    #[test]
    fn the_first_step_moves_every_parameter_by_lr_against_its_gradient_sign() {
        // Step 1: m̂ = g, v̂ = g², so θ ← θ − lr·g / (|g| + eps) ≈ θ − lr·sign(g).
        let p = Tensor::from_slice(&[1.0f32, -2.0, 0.5, 3.0]).set_requires_grad(true);
        let g = Tensor::from_slice(&[0.3f32, -7.0, 1e-3, -0.02]);
        let mut adam = Adam::new(std::slice::from_ref(&p), 0.01, (0.9, 0.999), 1e-8);
        adam.step(std::slice::from_ref(&p), std::slice::from_ref(&g));
        let got = Vec::<f32>::try_from(p.detach()).unwrap();
        for (k, (want, got)) in [0.99f32, -1.99, 0.49, 3.01].iter().zip(&got).enumerate() {
            assert!((want - got).abs() < 2e-6, "element {k}: {got} vs {want}");
        }
    }

    #[test]
    #[should_panic(expected = "lengths differ")]
    fn the_host_pass_refuses_mismatched_lengths() {
        let c = HostCoefficients {
            one_minus_beta1: 0.1,
            beta2: 0.999,
            one_minus_beta2: 0.001,
            bias_correction2_sqrt: 1.0,
            eps: 1e-8,
            neg_step_size: -1e-3,
        };
        adam_update_host(&mut [0.0; 3], &mut [0.0; 3], &mut [0.0; 3], &[0.0; 2], &c);
    }
}
