//! Gaussian mixture regression for a time input (method.md §3).

use nalgebra::{DMatrix, DVector};

use super::error::{invalid, Result};
use super::gmm::Gmm;
use super::reference::Reference;

/// GMR of `gmm` (time = dimension 0) at every input of `s` → reference `{s_n, μ̂_n, Σ̂_n}`.
///
/// Conditional means/covariances per component, weights `h_c(s) ∝ π_c 𝒩(s | m_c^s, S_c^{ss})`
/// normalised in the log domain, moment matching; covariances symmetrised. `s`: `N` strictly
/// increasing times (same scaling as the demos' time column).
pub fn gmr(gmm: &Gmm, s: &[f64]) -> Result<Reference> {
    let d = gmm.dim();
    let o = d - 1;
    let c = gmm.n_components();
    if s.is_empty() {
        return Err(invalid("s", "empty time grid"));
    }
    // Per component: slope S^{ηs}/S^{ss} and conditional covariance.
    let mut slope = Vec::with_capacity(c);
    let mut ccov = Vec::with_capacity(c);
    for k in 0..c {
        let sc = &gmm.covariances[k];
        let sss = sc[(0, 0)];
        if !(sss > 0.0) {
            return Err(invalid("gmm.covariances", format!("component {k}: time variance must be > 0")));
        }
        let ses: DVector<f64> = sc.view((1, 0), (o, 1)).column(0).into_owned();
        let see = sc.view((1, 1), (o, o)).into_owned();
        let cc = &see - &ses * ses.transpose() / sss;
        slope.push(ses / sss);
        ccov.push((&cc + cc.transpose()) * 0.5);
    }
    let ln2pi = (2.0 * std::f64::consts::PI).ln();
    let mut mu = DMatrix::zeros(s.len(), o);
    let mut sigma = Vec::with_capacity(s.len());
    let mut lw = vec![0.0; c];
    for (n, &t) in s.iter().enumerate() {
        for k in 0..c {
            let sss = gmm.covariances[k][(0, 0)];
            let dt = t - gmm.means[k][0];
            lw[k] = gmm.weights[k].ln() - 0.5 * (ln2pi + sss.ln() + dt * dt / sss);
        }
        let mx = lw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let tot: f64 = lw.iter().map(|v| (v - mx).exp()).sum();
        let mut m = DVector::zeros(o);
        let mut second = DMatrix::zeros(o, o);
        for k in 0..c {
            let h = (lw[k] - mx).exp() / tot;
            if h == 0.0 {
                continue;
            }
            let mk: DVector<f64> = gmm.means[k].rows(1, o).into_owned() + &slope[k] * (t - gmm.means[k][0]);
            second += (&ccov[k] + &mk * mk.transpose()) * h;
            m += mk * h;
        }
        let cov = second - &m * m.transpose();
        sigma.push((&cov + cov.transpose()) * 0.5);
        mu.row_mut(n).copy_from(&m.transpose());
    }
    Reference::new(Some(s.to_vec()), mu, sigma)
}
