//! EU-KGRL modified reference covariances `Σ'_n` (method.md §11.1, eq. 5.2).

use nalgebra::DMatrix;
use std::fmt;
use std::sync::Arc;

use super::error::{invalid, Result};

/// The external covariance `Σ_E`, possibly time dependent (beyond the thesis, which uses one
/// constant matrix): later work feeds live or state-dependent estimates through
/// [`SigmaE::PerStep`] / [`SigmaE::Function`] and rebuilds the tables with
/// [`RecedingHorizon::set_sigma_e`](super::receding::RecedingHorizon::set_sigma_e).
#[derive(Clone)]
pub enum SigmaE {
    /// One `O × O` matrix for every index (the thesis).
    Constant(DMatrix<f64>),
    /// One `O × O` matrix per reference index; entry `n−1` is `Σ_E(n)`, length `N`.
    PerStep(Vec<DMatrix<f64>>),
    /// `Σ_E(n)` as a function of the 1-based reference index `n`.
    Function(Arc<dyn Fn(usize) -> DMatrix<f64> + Send + Sync>),
}

impl fmt::Debug for SigmaE {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SigmaE::Constant(m) => f.debug_tuple("Constant").field(m).finish(),
            SigmaE::PerStep(v) => f.debug_tuple("PerStep").field(&v.len()).finish(),
            SigmaE::Function(_) => f.write_str("Function(..)"),
        }
    }
}

impl SigmaE {
    /// `Σ_E(n)` for 1-based `n` (a `PerStep` list shorter than `n` reuses its last entry).
    pub fn at(&self, n: usize) -> DMatrix<f64> {
        match self {
            SigmaE::Constant(m) => m.clone(),
            SigmaE::PerStep(v) => v[(n - 1).min(v.len() - 1)].clone(),
            SigmaE::Function(f) => f(n),
        }
    }
}

/// How `Σ'_n` is formed after the switch index.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EuMode {
    /// `Σ'_n = C_mod Σ_E` for `n > t_s` (eq. 5.2, default).
    #[default]
    Replace,
    /// `Σ'_n = Σ̂_n + C_mod Σ_E` for `n > t_s` (the thesis's alternative).
    Add,
}

/// EU-KGRL parameters (§11).
#[derive(Debug, Clone)]
pub struct EuConfig {
    /// Switch index `t_s` (1-based; `n ≤ t_s` keeps `Σ̂_n`; `t_s ≥ N` is KGRL, `0` switches from the start).
    pub t_s: usize,
    /// Scalar covariance modifier `C_mod ≥ 0`.
    pub c_mod: f64,
    /// External covariance `Σ_E` (`O × O`, symmetric PSD; output units squared).
    pub sigma_e: SigmaE,
    /// `replace` (default) or `add`.
    pub mode: EuMode,
}

/// `Σ'_n` of eq. 5.2 for every `n = 1..N` (each `O × O`, symmetrised). Validates `Σ_E(n)` for
/// the indices that use it (shape `O × O`, finite, symmetric, PSD); errors name `eu.Sigma_E`.
pub fn modified_sigma(sigma_hat: &[DMatrix<f64>], eu: &EuConfig) -> Result<Vec<DMatrix<f64>>> {
    if !(eu.c_mod.is_finite() && eu.c_mod >= 0.0) {
        return Err(invalid("eu.C_mod", format!("must be finite and ≥ 0, got {}", eu.c_mod)));
    }
    if let SigmaE::PerStep(v) = &eu.sigma_e {
        if v.is_empty() {
            return Err(invalid("eu.Sigma_E", "per-step list is empty"));
        }
    }
    let o = sigma_hat.first().map_or(0, |m| m.nrows());
    let mut out = Vec::with_capacity(sigma_hat.len());
    for (i, sh) in sigma_hat.iter().enumerate() {
        let n = i + 1;
        if n <= eu.t_s {
            out.push(sh.clone());
            continue;
        }
        let se = eu.sigma_e.at(n);
        if se.nrows() != o || se.ncols() != o {
            return Err(invalid(
                "eu.Sigma_E",
                format!("index {n}: {}×{}, expected {o}×{o}", se.nrows(), se.ncols()),
            ));
        }
        if se.iter().any(|v| !v.is_finite()) {
            return Err(invalid("eu.Sigma_E", format!("index {n}: non-finite value")));
        }
        if (se.clone() - se.transpose()).amax() > 1e-8 * se.amax().max(1e-300) {
            return Err(invalid("eu.Sigma_E", format!("index {n}: not symmetric")));
        }
        let se = (se.clone() + se.transpose()) * 0.5;
        if se.symmetric_eigenvalues().min() < -1e-12 * se.amax().max(1e-300) {
            return Err(invalid("eu.Sigma_E", format!("index {n}: not positive semi-definite")));
        }
        out.push(match eu.mode {
            EuMode::Replace => se * eu.c_mod,
            EuMode::Add => sh + se * eu.c_mod,
        });
    }
    Ok(out)
}
