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
//!
//! **Shared directions.** Constraints of one point whose normals are parallel (a box's opposite
//! faces: `g' = −g`) give columns of `Z`, `P`, `R` and `Q` that differ only by the signed scale
//! `s` (`g_j = s_j ĝ_u`). [`Precompute::Faer`] keeps one column per direction `u` and, per
//! constraint, `(u_j, s_j)`; `P̃` (`d × d`) is stored as a packed upper triangle. The QP reads
//! `P[i, j] = s_i s_j P̃[u_i, u_j]` through [`super::qp::SharedDirections`]. For the ±2 cm box of
//! §14.2 this halves the columns of `Z` and quarters `P`.

use nalgebra::{Cholesky, DMatrix, DVector};
use std::sync::Arc;

use super::constraints::ConstraintSet;
use super::error::{invalid, PrimitiveError, Result};
use super::eu::{modified_sigma, EuConfig, SigmaE};
use super::kernel::{kron_eye, Kernel};
use super::kmp::{qp_err, stack_rows, NsVariant};
use super::qp::{packed_index, solve_clarabel, ActiveSetQp, QpSettings, QpSolverKind, SharedDirections};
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

/// How [`RecedingHorizon::new`] computes the §10 tables. Both give the same tables to rounding;
/// the per-step evaluation is the same code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precompute {
    /// faer's blocked Cholesky, triangular solve and matrix product, with constraints of
    /// parallel normals sharing one table column (see the module docs). Default.
    #[default]
    Faer,
    /// The reference path: nalgebra's Cholesky, column-by-column forward substitution, one
    /// table column per constraint (the implementation before faer; kept for cross-checks and
    /// as the peer of `examples/bench_primitives.rs`).
    Nalgebra,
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
    /// How the tables are computed.
    pub precompute: Precompute,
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
            precompute: Precompute::default(),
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

/// The §10 table at one reference index, expanded to one column per constraint (all
/// column-major unless noted). Built by [`RecedingHorizon::table`] for inspection (allocates).
#[derive(Debug, Clone, PartialEq)]
pub struct TableRow {
    /// Window `(start, end)`, 1-based inclusive.
    pub window: (usize, usize),
    /// `b_r` (`O`).
    pub b: Vec<f64>,
    /// `R_r` (`O × m_r`).
    pub r: Vec<f64>,
    /// `S_r` (`O × O`).
    pub s: Vec<f64>,
    /// `P_r` (`m_r × m_r`).
    pub p: Vec<f64>,
    /// `q₀_r` (`m_r`).
    pub q0: Vec<f64>,
    /// `Q_r` (`m_r × O`, **row-major**: row `j` is the ζ-slope of constraint `j`).
    pub q: Vec<f64>,
    /// `d_r`, the number of distinct constraint directions the table stores (`≤ m_r`).
    pub directions: usize,
}

/// Receding-horizon LC-NS-KMP evaluator with precomputed per-index tables (§10).
#[derive(Debug, Clone)]
pub struct RecedingHorizon {
    cfg: RecedingConfig,
    n: usize,
    o: usize,
    sigma_mod: Option<Vec<DMatrix<f64>>>,
    win_end: Vec<usize>,
    /// Constraints `m_r` and directions `d_r` per index, and their prefix sums: `off_m` over
    /// `m_r` (q₀, direction, scale), `off_d` over `d_r` (R̃, Q̃ in units of `O`), `off_p` over
    /// `d_r(d_r+1)/2` (packed P̃).
    m_r: Vec<usize>,
    d_r: Vec<usize>,
    off_m: Vec<usize>,
    off_d: Vec<usize>,
    off_p: Vec<usize>,
    b: Vec<f64>,
    s_tab: Vec<f64>,
    /// R̃: `O × d_r` per index, column-major.
    r_tab: Vec<f64>,
    /// Q̃: `d_r × O` per index, row-major.
    q_tab: Vec<f64>,
    q0_tab: Vec<f64>,
    p_tab: Vec<f64>,
    dir_tab: Vec<u32>,
    scale_tab: Vec<f64>,
    qp: ActiveSetQp,
    alpha: Vec<f64>,
    alpha_prev: Vec<f64>,
    q: Vec<f64>,
    qd: Vec<f64>,
    slack: Vec<f64>,
    prev_r: Option<usize>,
    null: DMatrix<f64>,
    /// `k(s_i, s_{i+δ})` for `δ = 0..=h` (`N × (h+1)`, row-major): every window's `K_W` is read
    /// from it instead of evaluating the kernel `W²` times per index.
    kernel_band: Vec<f64>,
    /// `min(h, N − 1) + 1`, the row length of `kernel_band`.
    band_width: usize,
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
        let share = cfg.precompute == Precompute::Faer;
        let mut win_end = Vec::with_capacity(n);
        let (mut m_r, mut d_r) = (Vec::with_capacity(n), Vec::with_capacity(n));
        let (mut off_m, mut off_d, mut off_p) = (vec![0usize], vec![0usize], vec![0usize]);
        let (mut dir_tab, mut scale_tab) = (Vec::new(), Vec::new());
        for r in 1..=n {
            let e = (r + cfg.h).min(n);
            let layout = WindowLayout::new(&cfg.constraints, r, e, share);
            let (m, d) = (layout.constraints.len(), layout.directions.len());
            win_end.push(e);
            m_r.push(m);
            d_r.push(d);
            off_m.push(off_m[r - 1] + m);
            off_d.push(off_d[r - 1] + d);
            off_p.push(off_p[r - 1] + d * (d + 1) / 2);
            for &(_, _, u, sc) in &layout.constraints {
                dir_tab.push(u as u32);
                scale_tab.push(sc);
            }
        }
        let max_m = m_r.iter().copied().max().unwrap_or(0);
        let max_d = d_r.iter().copied().max().unwrap_or(0);
        let band_width = cfg.h.min(n.saturating_sub(1)) + 1;
        let mut this = Self {
            n,
            o,
            sigma_mod,
            b: vec![0.0; n * o],
            s_tab: vec![0.0; n * o * o],
            r_tab: vec![0.0; off_d[n] * o],
            q_tab: vec![0.0; off_d[n] * o],
            q0_tab: vec![0.0; off_m[n]],
            p_tab: vec![0.0; off_p[n]],
            dir_tab,
            scale_tab,
            win_end,
            m_r,
            d_r,
            off_m,
            off_d,
            off_p,
            qp: ActiveSetQp::new(max_m, cfg.qp),
            alpha: vec![0.0; max_m],
            alpha_prev: vec![0.0; max_m],
            q: vec![0.0; max_m],
            qd: vec![0.0; max_d],
            slack: vec![0.0; max_m],
            prev_r: None,
            null: DMatrix::zeros(n, o),
            kernel_band: (0..n)
                .flat_map(|i| (0..band_width).map(move |dl| (i, i + dl)))
                .map(
                    |(i, j)| {
                        if j < n {
                            cfg.kernel.eval(cfg.reference.s[i], cfg.reference.s[j])
                        } else {
                            0.0
                        }
                    },
                )
                .collect(),
            band_width,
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
        let cfg = &self.cfg;
        let refc = &cfg.reference;
        let cons = &cfg.constraints;
        let layout = WindowLayout::new(cons, r, e, cfg.precompute == Precompute::Faer);
        let (m, d) = (layout.constraints.len(), layout.directions.len());
        debug_assert_eq!((m, d), (self.m_r[r - 1], self.d_r[r - 1]));
        let band = |i: usize, j: usize| {
            let (lo, hi) = (i.min(j), i.max(j));
            self.kernel_band[(r - 1 + lo) * self.band_width + hi - lo]
        };
        let kw = DMatrix::from_fn(w, w, band);
        let k0 = band(0, 0);
        let residual = matches!(cfg.method, Method::Residual | Method::ResidualConstrained);
        let rho = if residual { cfg.lambda } else { cfg.ns_variant.rho(cfg.lambda, cfg.beta) };
        let gamma = cfg.lambda + cfg.beta;
        let cs = cfg.beta * rho / gamma / k0;
        let sig_lc: &[DMatrix<f64>] = if cfg.method == Method::EuKgrl {
            &self.sigma_mod.as_ref().expect("eu")[r - 1..e]
        } else {
            &refc.sigma[r - 1..e]
        };
        let normals: Vec<(usize, &[f64])> =
            layout.directions.iter().map(|&(pt, k)| (pt, cons.g_row(k))).collect();
        let mu_w = stack_rows(&refc.mu.rows(r - 1, w).into_owned());
        let gram = WindowSystem { kw: &kw, sig: sig_lc, rho, normals: &normals }
            .gram(cfg.precompute, Some(mu_w.as_slice()))
            .map_err(|()| {
                PrimitiveError::NotPositiveDefinite(format!("K_W + ρΣ_W at reference index {r}"))
            })?;
        let mean = gram.mean.as_ref().expect("asked for the mean terms");
        let kk = o + d;
        let ztz = |i: usize, j: usize| gram.ztz[i + j * kk];
        let sym_quad = |sig: &DMatrix<f64>, ga: &[f64], gb: &[f64]| -> f64 {
            (0..o).map(|a| ga[a] * (0..o).map(|b| sig[(a, b)] * gb[b]).sum::<f64>()).sum()
        };
        // b_r
        self.b[(r - 1) * o..r * o].copy_from_slice(&mean.b);
        // P̃ (packed), q₀ per constraint, R̃ per direction.
        let p = &mut self.p_tab[self.off_p[r - 1]..self.off_p[r]];
        for (v, &(ptv, _)) in layout.directions.iter().enumerate() {
            for (u, &(ptu, _)) in layout.directions.iter().enumerate().take(v + 1) {
                let mut val = -rho * 0.5 * (ztz(o + u, o + v) + ztz(o + v, o + u));
                if ptu == ptv {
                    val += sym_quad(&sig_lc[ptu], normals[u].1, normals[v].1);
                }
                p[packed_index(u, v)] = val;
            }
        }
        let q0 = &mut self.q0_tab[self.off_m[r - 1]..self.off_m[r]];
        for (j, &(_, k, u, sc)) in layout.constraints.iter().enumerate() {
            q0[j] = sc * mean.along[u] - cons.c(k);
        }
        let rt = &mut self.r_tab[self.off_d[r - 1] * o..self.off_d[r] * o];
        for (u, &(pt, _)) in layout.directions.iter().enumerate() {
            let g = normals[u].1;
            for a in 0..o {
                let mut v = -rho * ztz(a, o + u);
                if pt == 0 {
                    v += (0..o).map(|b| sig_lc[0][(a, b)] * g[b]).sum::<f64>();
                }
                rt[a + u * o] = v;
            }
        }
        let s = &mut self.s_tab[(r - 1) * o * o..r * o * o];
        let qt = &mut self.q_tab[self.off_d[r - 1] * o..self.off_d[r] * o];
        if residual {
            // S = I; Q places ζ on the constraints of the current point.
            for a in 0..o {
                for b in 0..o {
                    s[a + b * o] = if a == b { 1.0 } else { 0.0 };
                }
            }
            for (u, &(pt, _)) in layout.directions.iter().enumerate() {
                for a in 0..o {
                    qt[u * o + a] = if pt == 0 { normals[u].1[a] } else { 0.0 };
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
                            - rho * 0.5 * (ztz(a, b) + ztz(b, a)));
                }
            }
            for u in 0..d {
                for a in 0..o {
                    qt[u * o + a] = cs * rt[a + u * o];
                }
            }
        } else {
            let sig_ns = &self.sigma_mod.as_ref().expect("eu")[r - 1..e];
            let g2 = WindowSystem { kw: &kw, sig: sig_ns, rho, normals: &normals }
                .gram(cfg.precompute, None)
                .map_err(|()| {
                    PrimitiveError::NotPositiveDefinite(format!("K_W + ρΣ'_W at reference index {r}"))
                })?;
            let g2 = |i: usize, j: usize| g2.ztz[i + j * kk];
            for a in 0..o {
                for b in 0..o {
                    s[a + b * o] = cs
                        * (0.5 * (sig_ns[0][(a, b)] + sig_ns[0][(b, a)]) - rho * 0.5 * (g2(a, b) + g2(b, a)));
                }
            }
            for (u, &(pt, _)) in layout.directions.iter().enumerate() {
                let g = normals[u].1;
                for a in 0..o {
                    let mut v = -rho * g2(a, o + u);
                    if pt == 0 {
                        v += (0..o).map(|b| sig_ns[0][(a, b)] * g[b]).sum::<f64>();
                    }
                    qt[u * o + a] = cs * v;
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
        let d = self.d_r[r - 1];
        let q0 = &self.q0_tab[self.off_m[r - 1]..self.off_m[r]];
        let dir = &self.dir_tab[self.off_m[r - 1]..self.off_m[r]];
        let scale = &self.scale_tab[self.off_m[r - 1]..self.off_m[r]];
        // q = q₀ + Qζ, one slope per direction: q_j = q₀_j + s_j (Q̃_{u_j} · ζ).
        let qz = &self.q_tab[self.off_d[r - 1] * o..self.off_d[r] * o];
        for (u, qd) in self.qd[..d].iter_mut().enumerate() {
            let row = &qz[u * o..(u + 1) * o];
            let mut v = 0.0;
            for k in 0..o {
                v += row[k] * zeta[k];
            }
            *qd = v;
        }
        for j in 0..m {
            self.q[j] = q0[j] + scale[j] * self.qd[dir[j] as usize];
        }
        let p = SharedDirections {
            packed: &self.p_tab[self.off_p[r - 1]..self.off_p[r]],
            d,
            direction: dir,
            scale,
        };
        let stats = match self.cfg.solver {
            QpSolverKind::ActiveSet => self
                .qp
                .solve_with(&p, &self.q[..m], &mut self.alpha[..m], &mut self.slack[..m])
                .map_err(|e| qp_err(e, r))?,
            QpSolverKind::Clarabel => {
                let dense = p.to_dense();
                let (a, st) = solve_clarabel(&dense, &self.q[..m], &self.cfg.qp).map_err(|e| qp_err(e, r))?;
                self.alpha[..m].copy_from_slice(&a);
                super::qp::slack_of(&dense, &self.q[..m], &self.alpha[..m], &mut self.slack[..m]);
                st
            }
        };
        let b = &self.b[(r - 1) * o..r * o];
        let s = &self.s_tab[(r - 1) * o * o..r * o * o];
        let rt = &self.r_tab[self.off_d[r - 1] * o..self.off_d[r] * o];
        out.copy_from_slice(b);
        for k in 0..o {
            let col = &s[k * o..(k + 1) * o];
            let z = zeta[k];
            for a in 0..o {
                out[a] += col[a] * z;
            }
        }
        for j in 0..m {
            let a = self.alpha[j];
            if a != 0.0 {
                let u = dir[j] as usize;
                let col = &rt[u * o..(u + 1) * o];
                let sa = scale[j] * a;
                for k in 0..o {
                    out[k] += col[k] * sa;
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

    /// The §10 table of step `n` (`r = min(n, N)`), expanded to one column per constraint
    /// (allocates; for inspection and tests).
    pub fn table(&self, n: usize) -> TableRow {
        let r = n.clamp(1, self.n);
        let o = self.o;
        let (m, d) = (self.m_r[r - 1], self.d_r[r - 1]);
        let dir = &self.dir_tab[self.off_m[r - 1]..self.off_m[r]];
        let scale = &self.scale_tab[self.off_m[r - 1]..self.off_m[r]];
        let rt = &self.r_tab[self.off_d[r - 1] * o..self.off_d[r] * o];
        let qt = &self.q_tab[self.off_d[r - 1] * o..self.off_d[r] * o];
        let p = SharedDirections {
            packed: &self.p_tab[self.off_p[r - 1]..self.off_p[r]],
            d,
            direction: dir,
            scale,
        };
        let column = |tab: &[f64], j: usize| -> Vec<f64> {
            let u = dir[j] as usize;
            tab[u * o..(u + 1) * o].iter().map(|v| scale[j] * v).collect()
        };
        TableRow {
            window: (r, self.win_end[r - 1]),
            b: self.b[(r - 1) * o..r * o].to_vec(),
            r: (0..m).flat_map(|j| column(rt, j)).collect(),
            s: self.s_tab[(r - 1) * o * o..r * o * o].to_vec(),
            p: p.to_dense(),
            q0: self.q0_tab[self.off_m[r - 1]..self.off_m[r]].to_vec(),
            q: (0..m).flat_map(|j| column(qt, j)).collect(),
            directions: d,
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

    /// Total bytes of the precomputed tables (values, directions, their index arrays and the
    /// kernel band).
    pub fn table_bytes(&self) -> usize {
        let f64s = self.b.len()
            + self.s_tab.len()
            + self.r_tab.len()
            + self.q_tab.len()
            + self.q0_tab.len()
            + self.p_tab.len()
            + self.scale_tab.len();
        let f64s = f64s + self.kernel_band.len();
        let usizes = self.win_end.len()
            + self.m_r.len()
            + self.d_r.len()
            + self.off_m.len()
            + self.off_d.len()
            + self.off_p.len();
        8 * f64s + 4 * self.dir_tab.len() + std::mem::size_of::<usize>() * usizes
    }
}

/// The constraints of one window and the directions their normals share.
struct WindowLayout {
    /// Per window constraint (window order): point offset in the window, global constraint
    /// index, direction `u`, scale `s` (`g = s ĝ_u`).
    constraints: Vec<(usize, usize, usize, f64)>,
    /// Per direction: point offset in the window and the global index of the constraint whose
    /// normal is the direction's `ĝ_u`.
    directions: Vec<(usize, usize)>,
}

impl WindowLayout {
    /// `share`: group constraints of one point whose normals are parallel (relative residual
    /// `‖g − s ĝ‖∞ ≤ 1e-12 ‖g‖∞`); otherwise every constraint is its own direction.
    fn new(cons: &ConstraintSet, r: usize, e: usize, share: bool) -> Self {
        let mut constraints = Vec::new();
        let mut directions: Vec<(usize, usize)> = Vec::new();
        for i in r..=e {
            let first = directions.len();
            for k in cons.offset(i)..cons.offset(i + 1) {
                let g = cons.g_row(k);
                let shared = share
                    .then(|| {
                        directions[first..].iter().enumerate().find_map(|(du, &(_, kr))| {
                            parallel_scale(g, cons.g_row(kr)).map(|sc| (first + du, sc))
                        })
                    })
                    .flatten();
                let (u, sc) = shared.unwrap_or_else(|| {
                    directions.push((i - r, k));
                    (directions.len() - 1, 1.0)
                });
                constraints.push((i - r, k, u, sc));
            }
        }
        Self { constraints, directions }
    }
}

/// `s` with `g = s ĝ` when `g` and `ĝ` are parallel (to `1e-12` of `‖g‖∞`), else `None`.
fn parallel_scale(g: &[f64], g_hat: &[f64]) -> Option<f64> {
    let nn: f64 = g_hat.iter().map(|v| v * v).sum();
    let gmax = g.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    if nn <= 0.0 || gmax <= 0.0 {
        return None;
    }
    let s = g.iter().zip(g_hat).map(|(a, b)| a * b).sum::<f64>() / nn;
    let res = g.iter().zip(g_hat).fold(0.0f64, |a, (x, y)| a.max((x - s * y).abs()));
    (s != 0.0 && res <= 1e-12 * gmax).then_some(s)
}

/// The window products every table entry is read from: with `L Lᵀ = K_W ⊗ I_O + ρ sym(Σ_W)`
/// (`WO × WO`) and `Z = L⁻¹ [Σ_1 E₁ | Σ_{pt(u)} ĝ_u …]` (`WO × (O + d)`), the Gram matrix
/// `ZᵀZ` (column-major, `(O + d)²`) and, when `μ_W` is given, the mean terms.
struct WindowGram {
    ztz: Vec<f64>,
    mean: Option<MeanTerms>,
}

/// The mean part of the table, from `m = (K_W ⊗ I)(K_W ⊗ I + ρΣ_W)⁻¹ μ_W` (point-major, `WO`):
/// `b = m_1` (`O`) and, per direction, `ĝ_uᵀ m_{pt(u)}` (`d`), so that `q₀_j = s_j ĝ_uᵀ m − c_j`.
struct MeanTerms {
    b: Vec<f64>,
    along: Vec<f64>,
}

/// One window's system `K_W ⊗ I_O + ρ sym(Σ_W)` and the directions of its right-hand side.
struct WindowSystem<'a> {
    /// `W × W` scalar kernel matrix `K_W`.
    kw: &'a DMatrix<f64>,
    /// The `W` blocks `Σ_i` (`O × O`).
    sig: &'a [DMatrix<f64>],
    /// `ρ` (§7).
    rho: f64,
    /// Per direction: its point offset in the window and `ĝ_u` (length `O`).
    normals: &'a [(usize, &'a [f64])],
}

impl WindowSystem<'_> {
    /// [`WindowGram`] of this window, with the mean terms when `mu` (`μ_W`, length `WO`) is
    /// given. `Err(())` when `K_W + ρΣ_W` is not positive definite.
    fn gram(&self, how: Precompute, mu: Option<&[f64]>) -> std::result::Result<WindowGram, ()> {
        match how {
            Precompute::Faer => self.gram_faer(mu),
            Precompute::Nalgebra => self.gram_nalgebra(mu),
        }
    }

    /// The right-hand side's column `c` (`c < O`: `Σ_1 e_c`; else direction `c − O`), written
    /// into `col` (length `WO`, zero on entry); returns the first row that can be non-zero.
    fn rhs_column(&self, c: usize, col: &mut [f64]) -> usize {
        let (sig, normals) = (self.sig, self.normals);
        let o = sig[0].nrows();
        if c < o {
            for a in 0..o {
                col[a] = sig[0][(a, c)];
            }
            0
        } else {
            let (pt, g) = normals[c - o];
            for a in 0..o {
                col[pt * o + a] = (0..o).map(|b| sig[pt][(a, b)] * g[b]).sum();
            }
            pt * o
        }
    }

    fn gram_faer(&self, mu: Option<&[f64]>) -> std::result::Result<WindowGram, ()> {
        let (kw, sig, rho, normals) = (self.kw, self.sig, self.rho, self.normals);
        use faer::dyn_stack::{MemBuffer, MemStack};
        use faer::linalg::cholesky::llt::factor::{
            cholesky_in_place, cholesky_in_place_scratch, LltParams, LltRegularization,
        };
        use faer::linalg::matmul::triangular::{matmul, BlockStructure};
        use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
        use faer::{Accum, Mat, Par, Spec};
        let (w, o) = (kw.nrows(), sig[0].nrows());
        let wo = w * o;
        let kk = o + normals.len();
        // Lower triangle of K_W ⊗ I_O + ρ sym(Σ_W): the Kronecker factor only on the diagonals
        // of its O × O blocks.
        let mut l = Mat::<f64>::zeros(wo, wo);
        for bj in 0..w {
            for bi in bj..w {
                let k = kw[(bi, bj)];
                for a in 0..o {
                    l[(bi * o + a, bj * o + a)] = k;
                }
            }
            let sb = &sig[bj];
            for c in 0..o {
                for a in c..o {
                    l[(bj * o + a, bj * o + c)] += rho * 0.5 * (sb[(a, c)] + sb[(c, a)]);
                }
            }
        }
        let params = Spec::new(<LltParams as faer::Auto<f64>>::auto());
        let mut buf = MemBuffer::new(cholesky_in_place_scratch::<f64>(wo, Par::Seq, params));
        cholesky_in_place(
            l.as_mut(),
            LltRegularization::default(),
            Par::Seq,
            MemStack::new(&mut buf),
            params,
        )
        .map_err(|_| ())?;
        let l = l.as_ref();
        // Z = L⁻¹ B. A direction's column is zero above its point's rows, so the columns (in
        // point order) are solved in groups of POINTS points, each on the trailing part of L
        // from its first row; μ_W's column on the whole of L.
        const POINTS: usize = 8;
        let kz = kk + usize::from(mu.is_some());
        let mut z = Mat::<f64>::zeros(wo, kz);
        let mut start = vec![0usize; kk];
        for (c, first) in start.iter_mut().enumerate() {
            *first =
                self.rhs_column(c, z.col_mut(c).try_as_col_major_mut().expect("contiguous").as_slice_mut());
        }
        if let Some(mu) = mu {
            z.col_mut(kk).try_as_col_major_mut().expect("contiguous").as_slice_mut().copy_from_slice(mu);
        }
        if mu.is_some() {
            solve_lower_triangular_in_place(l, z.as_mut().subcols_mut(kk, 1), Par::Seq);
        }
        let mut c0 = 0;
        while c0 < kk {
            let r0 = start[c0];
            let mut c1 = c0 + 1;
            while c1 < kk && start[c1] < r0 + POINTS * o {
                c1 += 1;
            }
            solve_lower_triangular_in_place(
                l.submatrix(r0, r0, wo - r0, wo - r0),
                z.as_mut().submatrix_mut(r0, c0, wo - r0, c1 - c0),
                Par::Seq,
            );
            c0 = c1;
        }
        // ZᵀZ: the lower triangle.
        let mut g = Mat::<f64>::zeros(kz, kz);
        matmul(
            g.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Replace,
            z.transpose(),
            BlockStructure::Rectangular,
            z.as_ref(),
            BlockStructure::Rectangular,
            1.0,
            Par::Seq,
        );
        let ztz = (0..kk)
            .flat_map(|j| (0..kk).map(move |i| (i.max(j), i.min(j))))
            .map(|(i, j)| g[(i, j)])
            .collect();
        // The mean terms through (K ⊗ I)A⁻¹ = I − ρ sym(Σ) A⁻¹, with μ_W as Z's last column:
        // b_a = μ_1,a − ρ Z_aᵀ Z_μ and ĝ_uᵀ m_pt = ĝ_uᵀ μ_pt − ρ Z_uᵀ Z_μ.
        let mean = mu.map(|mu| MeanTerms {
            b: (0..o).map(|a| mu[a] - rho * g[(kk, a)]).collect(),
            along: normals
                .iter()
                .enumerate()
                .map(|(u, &(pt, gu))| {
                    (0..o).map(|a| gu[a] * mu[pt * o + a]).sum::<f64>() - rho * g[(kk, o + u)]
                })
                .collect(),
        });
        Ok(WindowGram { ztz, mean })
    }

    fn gram_nalgebra(&self, mu: Option<&[f64]>) -> std::result::Result<WindowGram, ()> {
        let (kw, sig, rho, normals) = (self.kw, self.sig, self.rho, self.normals);
        let o = sig[0].nrows();
        let wo = kw.nrows() * o;
        let kk = o + normals.len();
        let kbig = kron_eye(kw, o);
        let mut a = kbig.clone();
        for (i, sb) in sig.iter().enumerate() {
            for c in 0..o {
                for rr in 0..o {
                    a[(i * o + rr, i * o + c)] += rho * 0.5 * (sb[(rr, c)] + sb[(c, rr)]);
                }
            }
        }
        let ch = Cholesky::new(a).ok_or(())?;
        let l = ch.l();
        let ls = l.as_slice();
        let mut z = DMatrix::zeros(wo, kk);
        for c in 0..kk {
            let col = &mut z.as_mut_slice()[c * wo..(c + 1) * wo];
            let start = self.rhs_column(c, col);
            forward_sub(ls, wo, start, col);
        }
        let ztz = z.tr_mul(&z);
        let mean = mu.map(|mu| {
            let ka_mu = &kbig * ch.solve(&DVector::from_column_slice(mu));
            MeanTerms {
                b: ka_mu.as_slice()[..o].to_vec(),
                along: normals
                    .iter()
                    .map(|&(pt, g)| (0..o).map(|a| g[a] * ka_mu[pt * o + a]).sum())
                    .collect(),
            }
        });
        Ok(WindowGram { ztz: ztz.as_slice().to_vec(), mean })
    }
}
