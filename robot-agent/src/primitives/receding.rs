//! Receding-horizon evaluation of (EU-)KGRL / LC-NS-KMP (method.md §10, thesis Algorithm 1).
//!
//! [`RecedingHorizon::new`] precomputes, for every reference index `r = 1..N`, the §10 table
//! (everything that does not depend on ζ). [`RecedingHorizon::step`] then costs the affine QP
//! offset `q = q₀_r + Q_r ζ`, one small non-negative QP warm-started from the previous step's α
//! (mapped onto the shifted window), and `p = b_r + R_r α + S_r ζ` — with no heap allocation.
//!
//! Construction per `r` (window `W = r..min(r+h, N)`, `L Lᵀ = K_W + ρΣ_W`, `ρ` from
//! [`NsVariant`]) uses `M = K A Σ = Σ − ρ Σ A Σ` (exact; equivalent to `K − KAK = ρKAΣ`):
//! with `Z = L^{-1}[Σ E₁ | Σ Ḡ]`,
//! `P = ḠᵀΣḠ − ρ Z_Ḡᵀ Z_Ḡ`, `R = E₁ᵀΣḠ − ρ Z_1ᵀ Z_Ḡ`, `M₁₁ = Σ₁ − ρ Z_1ᵀ Z_1`,
//! `S = (βρ/γ) M₁₁ / k₀`, `Q = (βρ/γ) [MḠ]ᵀ_{1} / k₀ = (βρ/γ) Rᵀ / k₀`; for the corrected
//! variant `S, Q` come from the same formulas with `Σ'` and its own factor.

use nalgebra::{Cholesky, DMatrix, DVector};
use std::sync::Arc;

use super::constraints::ConstraintSet;
use super::error::{invalid, PrimitiveError, Result};
use super::eu::{modified_sigma, EuConfig, SigmaE};
use super::kernel::{kron_eye, Kernel};
use super::kmp::{qp_err, stack_rows, NsVariant};
use super::qp::{solve_clarabel, ActiveSetQp, QpSettings, QpSolverKind};
use super::reference::Reference;

/// The policy-in-the-loop variant (§9, §11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// KGRL: LC-NS-KMP with the GMR covariances (§9).
    #[default]
    Kgrl,
    /// EU-KGRL: `Σ'` of eq. 5.2 everywhere (§11.2). Needs [`RecedingConfig::eu`].
    EuKgrl,
    /// EU-KGRL with null-trajectory correction (§11.3): LC part with `Σ̂`, NS part with `Σ'`.
    EuKgrlCorrected,
    /// Residual baseline `k*Aμ + ζ` (§9), no constraints (any given are ignored).
    Residual,
    /// Constrained residual baseline `k*Aμ + k*AΣḠα + ζ` (§9).
    ResidualConstrained,
}

/// Configuration of [`RecedingHorizon::new`].
#[derive(Debug, Clone)]
pub struct RecedingConfig {
    /// Reference trajectory (`N` points, output dimension `O`).
    pub reference: Reference,
    /// Scalar kernel (§4), e.g. [`super::kernel::Rbf`].
    pub kernel: Arc<dyn Kernel>,
    /// Mean regulariser `λ > 0`.
    pub lambda: f64,
    /// Null-space weight `β ≥ 0` (`γ = λ + β`).
    pub beta: f64,
    /// Horizon `h ≥ 0`: window `r..min(r+h, N)`.
    pub h: usize,
    /// `thesis` (default) or `exact` NS form (§7).
    pub ns_variant: NsVariant,
    /// Constraints per reference index (`N` indices, output dimension `O`).
    pub constraints: ConstraintSet,
    /// Which variant.
    pub method: Method,
    /// EU-KGRL parameters (required for [`Method::EuKgrl`] / [`Method::EuKgrlCorrected`]).
    pub eu: Option<EuConfig>,
    /// Per-step QP solver.
    pub solver: QpSolverKind,
    /// QP tolerances.
    pub qp: QpSettings,
}

impl RecedingConfig {
    /// KGRL defaults: no constraints, thesis NS form, active-set solver.
    pub fn new(reference: Reference, kernel: Arc<dyn Kernel>, lambda: f64, beta: f64, h: usize) -> Self {
        let (n, o) = (reference.n(), reference.o());
        Self {
            reference,
            kernel,
            lambda,
            beta,
            h,
            ns_variant: NsVariant::Thesis,
            constraints: ConstraintSet::none(n, o),
            method: Method::Kgrl,
            eu: None,
            solver: QpSolverKind::ActiveSet,
            qp: QpSettings::default(),
        }
    }
}

/// What one control step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Reference index used, `r = min(n, N)` (1-based).
    pub r: usize,
    /// Window length `W`.
    pub window_len: usize,
    /// Number of window constraints `m_r`.
    pub m: usize,
    /// Number of strictly positive `α_i`.
    pub active: usize,
    /// QP iterations (active-set changes).
    pub iterations: usize,
    /// KKT residual (output units; bounds the constraint violation).
    pub kkt: f64,
    /// `max (c − gᵀη)` over all window constraints of the modulated output (≤ 0 when met);
    /// `None` without constraints in the window.
    pub max_violation: Option<f64>,
    /// Whether the QP met its tolerance.
    pub converged: bool,
}

/// The exploration bound at one index: the soft projector `S_r` (`τ₃ = S_r ζ`).
#[derive(Debug, Clone)]
pub struct ExplorationBound {
    /// `S_r`, `O × O`.
    pub s: DMatrix<f64>,
    /// Singular values of `S_r`, descending (max output offset per unit ζ along each axis).
    pub singular_values: DVector<f64>,
}

/// Read-only view of the §10 table at one reference index (all column-major).
#[derive(Debug, Clone, Copy)]
pub struct TableRow<'a> {
    /// Window `(start, end)`, 1-based inclusive.
    pub window: (usize, usize),
    /// `b_r` (`O`).
    pub b: &'a [f64],
    /// `R_r` (`O × m_r`, column-major).
    pub r: &'a [f64],
    /// `S_r` (`O × O`, column-major).
    pub s: &'a [f64],
    /// `P_r` (`m_r × m_r`, column-major).
    pub p: &'a [f64],
    /// `q₀_r` (`m_r`).
    pub q0: &'a [f64],
    /// `Q_r` (`m_r × O`, **row-major**: row `j` is the ζ-slope of constraint `j`).
    pub q: &'a [f64],
}

/// Receding-horizon LC-NS-KMP evaluator with precomputed per-index tables (§10).
#[derive(Debug, Clone)]
pub struct RecedingHorizon {
    cfg: RecedingConfig,
    n: usize,
    o: usize,
    sigma_mod: Option<Vec<DMatrix<f64>>>,
    win_end: Vec<usize>,
    m_r: Vec<usize>,
    off_r: Vec<usize>,
    off_p: Vec<usize>,
    b: Vec<f64>,
    s_tab: Vec<f64>,
    r_tab: Vec<f64>,
    q_tab: Vec<f64>,
    q0_tab: Vec<f64>,
    p_tab: Vec<f64>,
    qp: ActiveSetQp,
    alpha: Vec<f64>,
    alpha_prev: Vec<f64>,
    q: Vec<f64>,
    slack: Vec<f64>,
    prev_r: Option<usize>,
    null: DMatrix<f64>,
}

fn forward_sub(l: &[f64], n: usize, start: usize, x: &mut [f64]) {
    for j in start..n {
        let xj = x[j] / l[j + j * n];
        x[j] = xj;
        if xj != 0.0 {
            let col = &l[j * n..(j + 1) * n];
            for i in j + 1..n {
                x[i] -= col[i] * xj;
            }
        }
    }
}

impl RecedingHorizon {
    /// Validates the configuration, checks constraint feasibility per index, precomputes the
    /// §10 tables for `r = 1..N` and the null trajectory (ζ ≡ 0).
    ///
    /// Errors: [`PrimitiveError::Invalid`] naming the parameter, [`PrimitiveError::InfeasibleConstraints`],
    /// [`PrimitiveError::NotPositiveDefinite`].
    pub fn new(config: RecedingConfig) -> Result<Self> {
        let cfg = config;
        let n = cfg.reference.n();
        let o = cfg.reference.o();
        if !(cfg.lambda.is_finite() && cfg.lambda > 0.0) {
            return Err(invalid("lambda", format!("must be finite and > 0, got {}", cfg.lambda)));
        }
        if !(cfg.beta.is_finite() && cfg.beta >= 0.0) {
            return Err(invalid("beta", format!("must be finite and ≥ 0, got {}", cfg.beta)));
        }
        if cfg.constraints.n() != n || (cfg.constraints.o() != o && !cfg.constraints.is_empty()) {
            return Err(invalid(
                "constraints",
                format!(
                    "built for N = {}, O = {}; the reference has N = {n}, O = {o}",
                    cfg.constraints.n(),
                    cfg.constraints.o()
                ),
            ));
        }
        let mut cfg = cfg;
        if cfg.method == Method::Residual {
            cfg.constraints = ConstraintSet::none(n, o);
        }
        let sigma_mod = match cfg.method {
            Method::EuKgrl | Method::EuKgrlCorrected => {
                let eu = cfg.eu.as_ref().ok_or_else(|| invalid("eu", "EU-KGRL needs `eu` parameters"))?;
                Some(modified_sigma(&cfg.reference.sigma, eu)?)
            }
            _ => None,
        };
        cfg.constraints.check_feasible()?;
        let mut win_end = Vec::with_capacity(n);
        let mut m_r = Vec::with_capacity(n);
        let mut off_r = vec![0usize];
        let mut off_p = vec![0usize];
        for r in 1..=n {
            let e = (r + cfg.h).min(n);
            let m = cfg.constraints.offset(e + 1) - cfg.constraints.offset(r);
            win_end.push(e);
            m_r.push(m);
            off_r.push(off_r[r - 1] + m * o);
            off_p.push(off_p[r - 1] + m * m);
        }
        let max_m = m_r.iter().copied().max().unwrap_or(0);
        let mut this = Self {
            n,
            o,
            sigma_mod,
            b: vec![0.0; n * o],
            s_tab: vec![0.0; n * o * o],
            r_tab: vec![0.0; off_r[n]],
            q_tab: vec![0.0; off_r[n]],
            q0_tab: vec![0.0; off_r[n] / o.max(1)],
            p_tab: vec![0.0; off_p[n]],
            win_end,
            m_r,
            off_r,
            off_p,
            qp: ActiveSetQp::new(max_m, cfg.qp),
            alpha: vec![0.0; max_m],
            alpha_prev: vec![0.0; max_m],
            q: vec![0.0; max_m],
            slack: vec![0.0; max_m],
            prev_r: None,
            null: DMatrix::zeros(n, o),
            cfg,
        };
        for r in 1..=n {
            this.build_row(r)?;
        }
        this.compute_null()?;
        Ok(this)
    }

    /// Replaces `Σ_E` (e.g. a live estimate) and rebuilds the tables of the indices whose window
    /// reaches past `t_s`, and the null trajectory. Only for the EU methods. Allocates (not a
    /// per-step call). Also resets the warm start.
    pub fn set_sigma_e(&mut self, sigma_e: SigmaE) -> Result<()> {
        let eu = match (&mut self.cfg.eu, self.cfg.method) {
            (Some(eu), Method::EuKgrl | Method::EuKgrlCorrected) => eu,
            _ => return Err(invalid("eu", "set_sigma_e needs an EU-KGRL method")),
        };
        let old = std::mem::replace(&mut eu.sigma_e, sigma_e);
        let eu = eu.clone();
        match modified_sigma(&self.cfg.reference.sigma, &eu) {
            Ok(s) => self.sigma_mod = Some(s),
            Err(e) => {
                if let Some(eu) = &mut self.cfg.eu {
                    eu.sigma_e = old;
                }
                return Err(e);
            }
        }
        for r in 1..=self.n {
            if self.win_end[r - 1] > eu.t_s {
                self.build_row(r)?;
            }
        }
        self.compute_null()
    }

    fn compute_null(&mut self) -> Result<()> {
        self.reset();
        let zero = vec![0.0; self.o];
        let mut out = vec![0.0; self.o];
        for n in 1..=self.n {
            self.step(n, &zero, &mut out)?;
            for d in 0..self.o {
                self.null[(n - 1, d)] = out[d];
            }
        }
        self.reset();
        Ok(())
    }

    /// Builds the §10 table of 1-based index `r`.
    fn build_row(&mut self, r: usize) -> Result<()> {
        let o = self.o;
        let e = self.win_end[r - 1];
        let w = e - r + 1;
        let wo = w * o;
        let m = self.m_r[r - 1];
        let cfg = &self.cfg;
        let refc = &cfg.reference;
        let s_w = &refc.s[r - 1..e];
        let mut kw = DMatrix::zeros(w, w);
        for i in 0..w {
            for j in 0..w {
                kw[(i, j)] = cfg.kernel.eval(s_w[i], s_w[j]);
            }
        }
        let k0 = cfg.kernel.eval(s_w[0], s_w[0]);
        let kbig = kron_eye(&kw, o);
        let residual = matches!(cfg.method, Method::Residual | Method::ResidualConstrained);
        let rho = if residual { cfg.lambda } else { cfg.ns_variant.rho(cfg.lambda, cfg.beta) };
        let gamma = cfg.lambda + cfg.beta;
        let cs = cfg.beta * rho / gamma / k0;
        let eu_lc = matches!(cfg.method, Method::EuKgrl);
        let sig_lc: &[DMatrix<f64>] =
            if eu_lc { &self.sigma_mod.as_ref().expect("eu")[r - 1..e] } else { &refc.sigma[r - 1..e] };
        // Local constraints: (point, global index).
        let c0 = cfg.constraints.offset(r);
        let mut points = Vec::with_capacity(m);
        for i in r..=e {
            for k in cfg.constraints.offset(i)..cfg.constraints.offset(i + 1) {
                points.push((i - r, k));
            }
        }
        debug_assert_eq!(points.len(), m);
        let _ = c0;
        let cons = &cfg.constraints;
        // Factor K + ρΣ and form Z = L^{-1}[Σ E₁ | Σ Ḡ].
        let zmat = |sig: &[DMatrix<f64>]| -> Result<(DMatrix<f64>, Cholesky<f64, nalgebra::Dyn>)> {
            let mut a = kbig.clone();
            for (i, sb) in sig.iter().enumerate() {
                for c in 0..o {
                    for rr in 0..o {
                        a[(i * o + rr, i * o + c)] += rho * 0.5 * (sb[(rr, c)] + sb[(c, rr)]);
                    }
                }
            }
            let ch = Cholesky::new(a).ok_or_else(|| {
                PrimitiveError::NotPositiveDefinite(format!("K_W + ρΣ_W at reference index {r}"))
            })?;
            let l = ch.l();
            let ls = l.as_slice();
            let mut z = DMatrix::zeros(wo, o + m);
            for d in 0..o {
                for rr in 0..o {
                    z[(rr, d)] = sig[0][(rr, d)];
                }
                forward_sub(ls, wo, 0, &mut z.as_mut_slice()[d * wo..(d + 1) * wo]);
            }
            for (j, &(pt, k)) in points.iter().enumerate() {
                let g = cons.g_row(k);
                let col = &mut z.as_mut_slice()[(o + j) * wo..(o + j + 1) * wo];
                for rr in 0..o {
                    col[pt * o + rr] = (0..o).map(|d| sig[pt][(rr, d)] * g[d]).sum();
                }
                forward_sub(ls, wo, pt * o, col);
            }
            Ok((z, ch))
        };
        let (z, ch) = zmat(sig_lc)?;
        // KAμ (WO).
        let mu_w = stack_rows(&refc.mu.rows(r - 1, w).into_owned());
        let a_mu = ch.solve(&mu_w);
        let ka_mu = &kbig * a_mu;
        let gsig = |sig: &[DMatrix<f64>], pt: usize, gk: &[f64], gj: &[f64]| -> f64 {
            let mut acc = 0.0;
            for a in 0..o {
                for b in 0..o {
                    acc += gk[a] * sig[pt][(a, b)] * gj[b];
                }
            }
            acc
        };
        let ztz = z.tr_mul(&z);
        // b_r
        let bslot = &mut self.b[(r - 1) * o..r * o];
        bslot.copy_from_slice(&ka_mu.as_slice()[..o]);
        // P, q0, R
        let p = &mut self.p_tab[self.off_p[r - 1]..self.off_p[r]];
        let q0 = &mut self.q0_tab[self.off_r[r - 1] / o..self.off_r[r] / o];
        let rt = &mut self.r_tab[self.off_r[r - 1]..self.off_r[r]];
        for (j, &(ptj, kj)) in points.iter().enumerate() {
            let gj = cons.g_row(kj);
            for (i, &(pti, ki)) in points.iter().enumerate() {
                let mut v = -rho * 0.5 * (ztz[(o + i, o + j)] + ztz[(o + j, o + i)]);
                if pti == ptj {
                    v += gsig(sig_lc, pti, cons.g_row(ki), gj);
                }
                p[i + j * m] = v;
            }
            q0[j] = (0..o).map(|d| gj[d] * ka_mu[ptj * o + d]).sum::<f64>() - cons.c(kj);
            for d in 0..o {
                let mut v = -rho * ztz[(d, o + j)];
                if ptj == 0 {
                    v += (0..o).map(|a| sig_lc[0][(d, a)] * gj[a]).sum::<f64>();
                }
                rt[d + j * o] = v;
            }
        }
        let s = &mut self.s_tab[(r - 1) * o * o..r * o * o];
        let qt = &mut self.q_tab[self.off_r[r - 1]..self.off_r[r]];
        if residual {
            // S = I; Q places ζ on the constraints of the current point.
            for a in 0..o {
                for b in 0..o {
                    s[a + b * o] = if a == b { 1.0 } else { 0.0 };
                }
            }
            for (j, &(ptj, kj)) in points.iter().enumerate() {
                let gj = cons.g_row(kj);
                for d in 0..o {
                    qt[j * o + d] = if ptj == 0 { gj[d] } else { 0.0 };
                }
            }
            return Ok(());
        }
        let corrected = cfg.method == Method::EuKgrlCorrected && cfg.eu.as_ref().is_some_and(|eu| e > eu.t_s);
        if !corrected {
            for a in 0..o {
                for b in 0..o {
                    s[a + b * o] = cs
                        * (0.5 * (sig_lc[0][(a, b)] + sig_lc[0][(b, a)])
                            - rho * 0.5 * (ztz[(a, b)] + ztz[(b, a)]));
                }
            }
            for j in 0..m {
                for d in 0..o {
                    qt[j * o + d] = cs * rt[d + j * o];
                }
            }
        } else {
            let sig_ns = &self.sigma_mod.as_ref().expect("eu")[r - 1..e];
            let (z2, _) = zmat(sig_ns)?;
            let z1 = z2.columns(0, o);
            let g2 = z1.tr_mul(&z2);
            for a in 0..o {
                for b in 0..o {
                    s[a + b * o] = cs
                        * (0.5 * (sig_ns[0][(a, b)] + sig_ns[0][(b, a)])
                            - rho * 0.5 * (g2[(a, b)] + g2[(b, a)]));
                }
            }
            for (j, &(ptj, kj)) in points.iter().enumerate() {
                let gj = cons.g_row(kj);
                for d in 0..o {
                    let mut v = -rho * g2[(d, o + j)];
                    if ptj == 0 {
                        v += (0..o).map(|a| sig_ns[0][(d, a)] * gj[a]).sum::<f64>();
                    }
                    qt[j * o + d] = cs * v;
                }
            }
        }
        Ok(())
    }

    /// One control step (allocation-free with [`QpSolverKind::ActiveSet`]).
    ///
    /// * `n`: 1-based step; `n > N` reuses index `N` (`n = 0` is an error).
    /// * `zeta`: the null-space action ζ_n, length `O` (policy output, `[−1, 1]^O`, unscaled).
    /// * `out`: length `O`, receives the output `p_n = b_r + R_r α + S_r ζ` (output units).
    ///
    /// The QP is warm-started from the previous step's α mapped onto this window.
    pub fn step(&mut self, n: usize, zeta: &[f64], out: &mut [f64]) -> Result<StepInfo> {
        let o = self.o;
        if n == 0 {
            return Err(PrimitiveError::Dimension { what: "step n (1-based)", expected: 1, got: 0 });
        }
        if zeta.len() != o {
            return Err(PrimitiveError::Dimension { what: "zeta", expected: o, got: zeta.len() });
        }
        if out.len() != o {
            return Err(PrimitiveError::Dimension { what: "out", expected: o, got: out.len() });
        }
        let r = n.min(self.n);
        let m = self.m_r[r - 1];
        let cons = &self.cfg.constraints;
        // Warm start: previous α on the overlapping constraints.
        let g0 = cons.offset(r);
        match self.prev_r {
            Some(pr) => {
                let pg0 = cons.offset(pr);
                let pm = self.m_r[pr - 1];
                for j in 0..m {
                    let g = g0 + j;
                    self.alpha[j] = if g >= pg0 && g < pg0 + pm { self.alpha_prev[g - pg0] } else { 0.0 };
                }
            }
            None => self.alpha[..m].iter_mut().for_each(|a| *a = 0.0),
        }
        let q0 = &self.q0_tab[self.off_r[r - 1] / o.max(1)..self.off_r[r] / o.max(1)];
        let qz = &self.q_tab[self.off_r[r - 1]..self.off_r[r]];
        for j in 0..m {
            let row = &qz[j * o..(j + 1) * o];
            let mut v = q0[j];
            for d in 0..o {
                v += row[d] * zeta[d];
            }
            self.q[j] = v;
        }
        let p = &self.p_tab[self.off_p[r - 1]..self.off_p[r]];
        let stats = match self.cfg.solver {
            QpSolverKind::ActiveSet => self
                .qp
                .solve(p, &self.q[..m], &mut self.alpha[..m], &mut self.slack[..m])
                .map_err(|e| qp_err(e, r))?,
            QpSolverKind::Clarabel => {
                let (a, st) = solve_clarabel(p, &self.q[..m], &self.cfg.qp).map_err(|e| qp_err(e, r))?;
                self.alpha[..m].copy_from_slice(&a);
                super::qp::slack_of(p, &self.q[..m], &self.alpha[..m], &mut self.slack[..m]);
                st
            }
        };
        let b = &self.b[(r - 1) * o..r * o];
        let s = &self.s_tab[(r - 1) * o * o..r * o * o];
        let rt = &self.r_tab[self.off_r[r - 1]..self.off_r[r]];
        out.copy_from_slice(b);
        for d in 0..o {
            let col = &s[d * o..(d + 1) * o];
            let z = zeta[d];
            for a in 0..o {
                out[a] += col[a] * z;
            }
        }
        for j in 0..m {
            let a = self.alpha[j];
            if a != 0.0 {
                let col = &rt[j * o..(j + 1) * o];
                for d in 0..o {
                    out[d] += col[d] * a;
                }
            }
        }
        let max_violation = if m == 0 {
            None
        } else {
            Some(self.slack[..m].iter().fold(f64::NEG_INFINITY, |acc, &v| acc.max(-v)))
        };
        std::mem::swap(&mut self.alpha, &mut self.alpha_prev);
        self.prev_r = Some(r);
        Ok(StepInfo {
            r,
            window_len: self.win_end[r - 1] - r + 1,
            m,
            active: stats.active,
            iterations: stats.iterations,
            kkt: stats.kkt,
            max_violation,
            converged: stats.converged,
        })
    }

    /// Forgets the warm start (e.g. at an episode start). Results do not depend on it beyond
    /// solver tolerance.
    pub fn reset(&mut self) {
        self.prev_r = None;
    }

    /// α of the last step (length `m_r` of its window; in window-constraint order).
    pub fn alpha(&self) -> &[f64] {
        match self.prev_r {
            Some(r) => &self.alpha_prev[..self.m_r[r - 1]],
            None => &[],
        }
    }

    /// Constraint slacks `Pα + q = Ḡᵀη − c` of the last step at every window constraint
    /// (window order; index `i` ascending, then `f`). Negative entries are violations.
    pub fn slack(&self) -> &[f64] {
        match self.prev_r {
            Some(r) => &self.slack[..self.m_r[r - 1]],
            None => &[],
        }
    }

    /// The null trajectory (ζ ≡ 0), `N × O`, row `n−1` = output at step `n`.
    pub fn null_trajectory(&self) -> &DMatrix<f64> {
        &self.null
    }

    /// `S_r` (the soft projector, `τ₃ = S_r ζ`) at step `n` (`r = min(n, N)`) and its singular
    /// values: the exploration bound for visualisation (§14.1).
    pub fn exploration_bound(&self, n: usize) -> ExplorationBound {
        let r = n.clamp(1, self.n);
        let o = self.o;
        let s = DMatrix::from_column_slice(o, o, &self.s_tab[(r - 1) * o * o..r * o * o]);
        let mut sv = s.clone().singular_values();
        sv.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
        ExplorationBound { s, singular_values: sv }
    }

    /// The §10 table of step `n` (`r = min(n, N)`).
    pub fn table(&self, n: usize) -> TableRow<'_> {
        let r = n.clamp(1, self.n);
        let o = self.o;
        TableRow {
            window: (r, self.win_end[r - 1]),
            b: &self.b[(r - 1) * o..r * o],
            r: &self.r_tab[self.off_r[r - 1]..self.off_r[r]],
            s: &self.s_tab[(r - 1) * o * o..r * o * o],
            p: &self.p_tab[self.off_p[r - 1]..self.off_p[r]],
            q0: &self.q0_tab[self.off_r[r - 1] / o..self.off_r[r] / o],
            q: &self.q_tab[self.off_r[r - 1]..self.off_r[r]],
        }
    }

    /// Window `(start, end)` (1-based, inclusive) of step `n`.
    pub fn window(&self, n: usize) -> (usize, usize) {
        let r = n.clamp(1, self.n);
        (r, self.win_end[r - 1])
    }

    /// Number of reference points `N`.
    pub fn n_ref(&self) -> usize {
        self.n
    }

    /// Output dimension `O`.
    pub fn o(&self) -> usize {
        self.o
    }

    /// The configuration.
    pub fn config(&self) -> &RecedingConfig {
        &self.cfg
    }

    /// The covariances the NS part uses (`Σ'` for the EU methods, else `Σ̂`), `N` blocks.
    pub fn sigma_ns(&self) -> &[DMatrix<f64>] {
        self.sigma_mod.as_deref().unwrap_or(&self.cfg.reference.sigma)
    }

    /// The covariances of the KMP/LC part (`Σ'` for [`Method::EuKgrl`], else `Σ̂`), `N` blocks.
    pub fn sigma_lc(&self) -> &[DMatrix<f64>] {
        match self.cfg.method {
            Method::EuKgrl => self.sigma_mod.as_deref().expect("eu"),
            _ => &self.cfg.reference.sigma,
        }
    }

    /// Total bytes of the precomputed tables.
    pub fn table_bytes(&self) -> usize {
        8 * (self.b.len()
            + self.s_tab.len()
            + self.r_tab.len()
            + self.q_tab.len()
            + self.q0_tab.len()
            + self.p_tab.len())
    }
}
