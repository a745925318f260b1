//! Gaussian mixture model fitted by EM with k-means++ / Lloyd initialisation (method.md §2),
//! following scikit-learn's `GaussianMixture(covariance_type="full", init_params="kmeans")`.

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::error::{invalid, PrimitiveError, Result};

/// A full-covariance GMM on `x = [s; η] ∈ ℝ^D` (time first, `D = 1 + O`).
#[derive(Debug, Clone, PartialEq)]
pub struct Gmm {
    /// Mixing weights `π_c` (`C`, sum 1).
    pub weights: Vec<f64>,
    /// Means `m_c` (`C` vectors of length `D`).
    pub means: Vec<DVector<f64>>,
    /// Covariances `S_c` (`C` SPD matrices `D × D`).
    pub covariances: Vec<DMatrix<f64>>,
}

impl Gmm {
    /// Validated constructor (equal dimensions, weights ≥ 0 summing to 1 within 1e-6 — they are
    /// renormalised — and SPD covariances). Errors name `gmm.weights` / `gmm.means` / `gmm.covariances`.
    pub fn new(weights: Vec<f64>, means: Vec<DVector<f64>>, covariances: Vec<DMatrix<f64>>) -> Result<Self> {
        let c = weights.len();
        if c == 0 {
            return Err(invalid("gmm.weights", "no components"));
        }
        if means.len() != c || covariances.len() != c {
            return Err(invalid(
                "gmm",
                format!("{} weights, {} means, {} covariances", c, means.len(), covariances.len()),
            ));
        }
        let d = means[0].len();
        if d < 2 {
            return Err(invalid("gmm.means", "need dimension D = 1 + O ≥ 2 (time first)"));
        }
        let sum: f64 = weights.iter().sum();
        if weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) || (sum - 1.0).abs() > 1e-6 {
            return Err(invalid("gmm.weights", format!("must be ≥ 0 and sum to 1 (sum {sum})")));
        }
        for (i, (m, s)) in means.iter().zip(&covariances).enumerate() {
            if m.len() != d || m.iter().any(|v| !v.is_finite()) {
                return Err(invalid(
                    "gmm.means",
                    format!("component {i}: length {} (expected {d}) or non-finite", m.len()),
                ));
            }
            if s.nrows() != d || s.ncols() != d || s.clone().cholesky().is_none() {
                return Err(invalid("gmm.covariances", format!("component {i}: not a {d}×{d} SPD matrix")));
            }
        }
        let weights = weights.iter().map(|w| w / sum).collect();
        Ok(Self { weights, means, covariances })
    }

    /// Number of components `C`.
    pub fn n_components(&self) -> usize {
        self.weights.len()
    }

    /// Dimension `D`.
    pub fn dim(&self) -> usize {
        self.means[0].len()
    }

    /// Mean log-likelihood `(1/n) Σ_i log Σ_c π_c 𝒩(x_i | m_c, S_c)` of the rows of `data` (`n × D`).
    pub fn mean_log_likelihood(&self, data: &DMatrix<f64>) -> Result<f64> {
        let (lp, _) = log_resp(self, data)?;
        Ok(lp)
    }
}

/// EM settings (sklearn defaults, §2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GmmFitConfig {
    /// Number of components `C` (default 5).
    pub n_components: usize,
    /// `reg_covar` added to every diagonal entry (default `1e-5`).
    pub reg_covar: f64,
    /// EM iterations (default 100).
    pub max_iter: usize,
    /// EM tolerance on the change of the lower bound (default `1e-3`).
    pub tol: f64,
    /// RNG seed of the k-means++ seeding.
    pub seed: u64,
}

impl Default for GmmFitConfig {
    fn default() -> Self {
        Self { n_components: 5, reg_covar: 1e-5, max_iter: 100, tol: 1e-3, seed: 0 }
    }
}

/// A fitted GMM with its EM history.
#[derive(Debug, Clone)]
pub struct GmmFit {
    /// The model.
    pub gmm: Gmm,
    /// The lower bound `L_k` of every EM iteration (non-decreasing up to round-off).
    pub lower_bounds: Vec<f64>,
    /// Whether `|L_k − L_{k−1}| < tol` was reached.
    pub converged: bool,
    /// k-means labels of the initialisation (`n`).
    pub kmeans_labels: Vec<usize>,
}

fn logsumexp(v: &[f64]) -> f64 {
    let m = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}

/// E-step: returns `(L, log r)` with `log r` `n × C`.
fn log_resp(gmm: &Gmm, x: &DMatrix<f64>) -> Result<(f64, DMatrix<f64>)> {
    let n = x.nrows();
    let d = x.ncols();
    let c = gmm.n_components();
    let mut lr = DMatrix::zeros(n, c);
    let ln2pi = (2.0 * std::f64::consts::PI).ln();
    for k in 0..c {
        let ch = gmm.covariances[k]
            .clone()
            .cholesky()
            .ok_or_else(|| PrimitiveError::NotPositiveDefinite(format!("GMM covariance of component {k}")))?;
        let l = ch.l();
        let logdet: f64 = 2.0 * (0..d).map(|i| l[(i, i)].ln()).sum::<f64>();
        let lw = gmm.weights[k].ln();
        for i in 0..n {
            let diff = x.row(i).transpose() - &gmm.means[k];
            let y = l.solve_lower_triangular(&diff).expect("triangular");
            lr[(i, k)] = lw - 0.5 * (d as f64 * ln2pi + logdet + y.norm_squared());
        }
    }
    let mut total = 0.0;
    let mut row = vec![0.0; c];
    for i in 0..n {
        for k in 0..c {
            row[k] = lr[(i, k)];
        }
        let lse = logsumexp(&row);
        total += lse;
        for k in 0..c {
            lr[(i, k)] -= lse;
        }
    }
    Ok((total / n as f64, lr))
}

/// M-step from responsibilities `r` (`n × C`), §2 item 2.
fn m_step(x: &DMatrix<f64>, r: &DMatrix<f64>, reg: f64) -> Gmm {
    let (n, d) = (x.nrows(), x.ncols());
    let c = r.ncols();
    let eps = 10.0 * f64::EPSILON;
    let mut weights = Vec::with_capacity(c);
    let mut means = Vec::with_capacity(c);
    let mut covs = Vec::with_capacity(c);
    for k in 0..c {
        let nk: f64 = r.column(k).sum() + eps;
        let mut m = DVector::zeros(d);
        for i in 0..n {
            m += x.row(i).transpose() * r[(i, k)];
        }
        m /= nk;
        let mut s = DMatrix::zeros(d, d);
        for i in 0..n {
            let diff = x.row(i).transpose() - &m;
            s += (&diff * diff.transpose()) * r[(i, k)];
        }
        s /= nk;
        for j in 0..d {
            s[(j, j)] += reg;
        }
        weights.push(nk / n as f64);
        means.push(m);
        covs.push((&s + s.transpose()) * 0.5);
    }
    // sklearn normalises the weights by n (they then sum to 1 up to the 10ε terms).
    let sw: f64 = weights.iter().sum();
    weights.iter_mut().for_each(|w| *w /= sw);
    Gmm { weights, means, covariances: covs }
}

fn sqdist(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// k-means++ (greedy, `2 + ⌊ln k⌋` local trials, as sklearn) then Lloyd (`max_iter = 300`,
/// `tol = 1e-4` relative to the mean feature variance). Returns the labels.
pub fn kmeans(x: &DMatrix<f64>, k: usize, seed: u64) -> Vec<usize> {
    let (n, d) = (x.nrows(), x.ncols());
    let rows: Vec<Vec<f64>> = (0..n).map(|i| x.row(i).iter().copied().collect()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut centers: Vec<Vec<f64>> = Vec::with_capacity(k);
    centers.push(rows[rng.random_range(0..n)].clone());
    let mut closest: Vec<f64> = rows.iter().map(|r| sqdist(r, &centers[0])).collect();
    let trials = 2 + (k as f64).ln().floor() as usize;
    while centers.len() < k {
        let pot: f64 = closest.iter().sum();
        let mut best: Option<(f64, usize, Vec<f64>)> = None;
        for _ in 0..trials {
            let target = rng.random::<f64>() * pot;
            let mut acc = 0.0;
            let mut idx = n - 1;
            for (i, &c) in closest.iter().enumerate() {
                acc += c;
                if acc >= target {
                    idx = i;
                    break;
                }
            }
            let nd: Vec<f64> =
                rows.iter().zip(&closest).map(|(r, &c)| c.min(sqdist(r, &rows[idx]))).collect();
            let p: f64 = nd.iter().sum();
            if best.as_ref().is_none_or(|b| p < b.0) {
                best = Some((p, idx, nd));
            }
        }
        let (_, idx, nd) = best.expect("trial");
        centers.push(rows[idx].clone());
        closest = nd;
    }
    // Tolerance relative to the data variance.
    let mut var_mean = 0.0;
    for j in 0..d {
        let mean = rows.iter().map(|r| r[j]).sum::<f64>() / n as f64;
        var_mean += rows.iter().map(|r| (r[j] - mean).powi(2)).sum::<f64>() / n as f64;
    }
    let tol = 1e-4 * var_mean / d as f64;
    let mut labels = vec![usize::MAX; n];
    for _ in 0..300 {
        let mut changed = false;
        for (i, r) in rows.iter().enumerate() {
            let (mut bi, mut bd) = (0, f64::INFINITY);
            for (c, ce) in centers.iter().enumerate() {
                let dd = sqdist(r, ce);
                if dd < bd {
                    bd = dd;
                    bi = c;
                }
            }
            if labels[i] != bi {
                changed = true;
                labels[i] = bi;
            }
        }
        let mut new = vec![vec![0.0; d]; k];
        let mut cnt = vec![0usize; k];
        for (i, r) in rows.iter().enumerate() {
            cnt[labels[i]] += 1;
            for j in 0..d {
                new[labels[i]][j] += r[j];
            }
        }
        let mut shift = 0.0;
        for c in 0..k {
            if cnt[c] > 0 {
                new[c].iter_mut().for_each(|v| *v /= cnt[c] as f64);
            } else {
                new[c] = centers[c].clone();
            }
            shift += sqdist(&new[c], &centers[c]);
        }
        centers = new;
        if !changed || shift <= tol {
            break;
        }
    }
    // Final assignment to the final centres.
    for (i, r) in rows.iter().enumerate() {
        labels[i] =
            (0..k).min_by(|&a, &b| sqdist(r, &centers[a]).total_cmp(&sqdist(r, &centers[b]))).unwrap_or(0);
    }
    labels
}

/// Fits a GMM to the rows of `data` (`n × D`, time first) by EM (§2).
pub fn fit_gmm(data: &DMatrix<f64>, cfg: &GmmFitConfig) -> Result<GmmFit> {
    let (n, _d) = (data.nrows(), data.ncols());
    if cfg.n_components == 0 || cfg.n_components > n {
        return Err(invalid("gmm_fit.n_components", format!("must be in 1..={n}, got {}", cfg.n_components)));
    }
    if !(cfg.reg_covar >= 0.0) {
        return Err(invalid("gmm_fit.reg_covar", "must be ≥ 0"));
    }
    if !(cfg.tol > 0.0) {
        return Err(invalid("gmm_fit.tol", "must be > 0"));
    }
    if data.iter().any(|v| !v.is_finite()) {
        return Err(invalid("data", "non-finite value"));
    }
    let labels = kmeans(data, cfg.n_components, cfg.seed);
    let mut resp = DMatrix::zeros(n, cfg.n_components);
    for (i, &l) in labels.iter().enumerate() {
        resp[(i, l)] = 1.0;
    }
    let mut gmm = m_step(data, &resp, cfg.reg_covar);
    let mut lower_bounds = Vec::new();
    let mut lb = f64::NEG_INFINITY;
    let mut converged = false;
    for _ in 0..cfg.max_iter {
        let prev = lb;
        let (l, log_r) = log_resp(&gmm, data)?;
        gmm = m_step(data, &log_r.map(f64::exp), cfg.reg_covar);
        lb = l;
        lower_bounds.push(l);
        if (lb - prev).abs() < cfg.tol {
            converged = true;
            break;
        }
    }
    Ok(GmmFit { gmm, lower_bounds, converged, kmeans_labels: labels })
}
