//! The reference trajectory `T_r = {s_n, μ̂_n, Σ̂_n}` (method.md §1, §3).

use nalgebra::{DMatrix, DVector};

use super::error::{invalid, Result};

/// Reference trajectory on a time grid: `N` points, output dimension `O`.
///
/// * `s`: time inputs, length `N`, strictly increasing (units of the kernel length scale;
///   default grid `linspace(0, 1, N)`, §3).
/// * `mu`: `N × O`, row `n−1` is `μ̂_n` (output units: m / rad).
/// * `sigma`: `N` symmetric PSD `O × O` covariances `Σ̂_n` (output units squared).
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    /// Time grid, length `N`.
    pub s: Vec<f64>,
    /// Means, `N × O`.
    pub mu: DMatrix<f64>,
    /// Covariances, `N` matrices `O × O`.
    pub sigma: Vec<DMatrix<f64>>,
}

/// `linspace(0, 1, n)` (the default reference grid, §3). `n = 1` gives `[0]`.
pub fn linspace01(n: usize) -> Vec<f64> {
    if n == 1 {
        return vec![0.0];
    }
    (0..n).map(|i| i as f64 / (n - 1) as f64).collect()
}

impl Reference {
    /// Builds and validates a reference. `s = None` uses `linspace(0, 1, N)`.
    /// Errors name the key (`reference.s`, `reference.mu`, `reference.sigma`).
    pub fn new(s: Option<Vec<f64>>, mu: DMatrix<f64>, sigma: Vec<DMatrix<f64>>) -> Result<Self> {
        let n = mu.nrows();
        let o = mu.ncols();
        if n == 0 || o == 0 {
            return Err(invalid("reference.mu", "must be a non-empty N×O array"));
        }
        let s = s.unwrap_or_else(|| linspace01(n));
        if s.len() != n {
            return Err(invalid("reference.s", format!("length {} but mu has N = {n} rows", s.len())));
        }
        for (i, w) in s.windows(2).enumerate() {
            if !(w[1] > w[0]) {
                return Err(invalid("reference.s", format!("not strictly increasing at index {}", i + 2)));
            }
        }
        if s.iter().any(|v| !v.is_finite()) {
            return Err(invalid("reference.s", "non-finite value"));
        }
        if mu.iter().any(|v| !v.is_finite()) {
            return Err(invalid("reference.mu", "non-finite value"));
        }
        if sigma.len() != n {
            return Err(invalid(
                "reference.sigma",
                format!("has {} matrices, expected N = {n}", sigma.len()),
            ));
        }
        let mut sigma = sigma;
        for (i, m) in sigma.iter_mut().enumerate() {
            if m.nrows() != o || m.ncols() != o {
                return Err(invalid(
                    "reference.sigma",
                    format!("entry {} is {}×{}, expected {o}×{o}", i + 1, m.nrows(), m.ncols()),
                ));
            }
            if m.iter().any(|v| !v.is_finite()) {
                return Err(invalid("reference.sigma", format!("entry {} has a non-finite value", i + 1)));
            }
            let asym = (m.clone() - m.transpose()).amax();
            if asym > 1e-8 * m.amax().max(1e-300) {
                return Err(invalid("reference.sigma", format!("entry {} is not symmetric", i + 1)));
            }
            *m = (m.clone() + m.transpose()) * 0.5;
            if m.symmetric_eigenvalues().min() < -1e-12 * m.amax().max(1e-300) {
                return Err(invalid(
                    "reference.sigma",
                    format!("entry {} is not positive semi-definite", i + 1),
                ));
            }
        }
        Ok(Self { s, mu, sigma })
    }

    /// Number of reference points `N`.
    pub fn n(&self) -> usize {
        self.mu.nrows()
    }

    /// Output dimension `O`.
    pub fn o(&self) -> usize {
        self.mu.ncols()
    }

    /// `μ̂_n` for 1-based `n`, length `O`.
    pub fn mean(&self, n: usize) -> DVector<f64> {
        self.mu.row(n - 1).transpose()
    }
}
