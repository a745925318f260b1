//! Scalar kernels and the block kernel matrices `k(S, S') ⊗ I_O` of method.md §4.

use nalgebra::DMatrix;
use std::fmt::Debug;

use super::error::{invalid, Result};

/// A scalar positive semi-definite kernel `k(s, s')` on the (time) input.
///
/// The matrix-valued kernel used everywhere is `k(s, s') I_O` (§4).
pub trait Kernel: Send + Sync + Debug {
    /// `k(s, t)`; `s`, `t` in the units of the reference time grid.
    fn eval(&self, s: f64, t: f64) -> f64;
}

/// RBF kernel `k(s, s') = a_k² exp(−(s − s')² / (2ℓ²))` (§4). Defaults `ℓ = 0.1`, `a_k = 1`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rbf {
    /// Length scale `ℓ > 0` (time units).
    pub length_scale: f64,
    /// Amplitude `a_k > 0`; `k(s, s) = a_k²`.
    pub amplitude: f64,
}

impl Default for Rbf {
    fn default() -> Self {
        Self { length_scale: 0.1, amplitude: 1.0 }
    }
}

impl Rbf {
    /// Validated constructor (`ℓ > 0`, `a_k > 0`, both finite).
    pub fn new(length_scale: f64, amplitude: f64) -> Result<Self> {
        if !(length_scale.is_finite() && length_scale > 0.0) {
            return Err(invalid(
                "kernel.length_scale",
                format!("must be finite and > 0, got {length_scale}"),
            ));
        }
        if !(amplitude.is_finite() && amplitude > 0.0) {
            return Err(invalid("kernel.amplitude", format!("must be finite and > 0, got {amplitude}")));
        }
        Ok(Self { length_scale, amplitude })
    }
}

impl Kernel for Rbf {
    #[inline]
    fn eval(&self, s: f64, t: f64) -> f64 {
        let d = s - t;
        self.amplitude * self.amplitude * (-(d * d) / (2.0 * self.length_scale * self.length_scale)).exp()
    }
}

/// Scalar Gram matrix `k(a, b)`, shape `|a| × |b|`.
pub fn gram(kernel: &dyn Kernel, a: &[f64], b: &[f64]) -> DMatrix<f64> {
    DMatrix::from_fn(a.len(), b.len(), |i, j| kernel.eval(a[i], b[j]))
}

/// Kronecker product `k ⊗ I_O`: block `(i, j)` is `k[(i, j)] I_O`; shape `(|a|·O) × (|b|·O)`.
/// Point-major stacking as in §1.
pub fn kron_eye(k: &DMatrix<f64>, o: usize) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(k.nrows() * o, k.ncols() * o);
    for j in 0..k.ncols() {
        for i in 0..k.nrows() {
            let v = k[(i, j)];
            for d in 0..o {
                out[(i * o + d, j * o + d)] = v;
            }
        }
    }
    out
}

/// Block kernel matrix `k(a, b) ⊗ I_O` (the thesis's `K`, `k*`, `K̂`, `K̲`, §4, §7).
pub fn block_gram(kernel: &dyn Kernel, a: &[f64], b: &[f64], o: usize) -> DMatrix<f64> {
    kron_eye(&gram(kernel, a, b), o)
}
