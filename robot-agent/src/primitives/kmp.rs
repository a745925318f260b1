//! KMP, LC-KMP, NS-KMP and LC-NS-KMP by their direct kernel formulas (method.md §5–§8).
//!
//! This is the straightforward ("slow") path on an arbitrary set of reference points: it builds
//! `K`, `K̂`, `K̲`, `k*`, `k̂*` explicitly and factors `K + ρΣ` by Cholesky. The receding-horizon
//! evaluator ([`super::receding`]) uses the §10 simplifications instead; the tests check that both
//! agree and that both equal direct weight-space solves.

use nalgebra::{Cholesky, DMatrix, DVector, Dyn};

use super::error::{invalid, PrimitiveError, Result};
use super::kernel::{block_gram, Kernel};
use super::qp::{solve_clarabel, ActiveSetQp, QpFailure, QpSettings, QpSolverKind, QpStats};

/// Which `A` the NS term uses (§7): `Thesis` = `(K + λΣ)^{-1}` (normative), `Exact` =
/// `(K + γΣ)^{-1}` in both terms (exact minimiser of the stated objective), `γ = λ + β`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NsVariant {
    /// `A = (K + λΣ)^{-1}` (thesis / KGRL form, eq. (NS)).
    #[default]
    Thesis,
    /// `A = (K + γΣ)^{-1}` everywhere (`ns_lambda_in_A = gamma`).
    Exact,
}

impl NsVariant {
    /// The regulariser `ρ` inside `A = (K + ρΣ)^{-1}`: `λ` or `γ = λ + β`.
    pub fn rho(self, lambda: f64, beta: f64) -> f64 {
        match self {
            NsVariant::Thesis => lambda,
            NsVariant::Exact => lambda + beta,
        }
    }
}

/// `blockdiag(Σ_1, …, Σ_W)` (`WO × WO`) from `W` blocks of size `O × O`.
pub fn block_diag(blocks: &[DMatrix<f64>]) -> DMatrix<f64> {
    let o = blocks.first().map_or(0, |b| b.nrows());
    let mut out = DMatrix::zeros(blocks.len() * o, blocks.len() * o);
    for (i, b) in blocks.iter().enumerate() {
        out.view_mut((i * o, i * o), (o, o)).copy_from(b);
    }
    out
}

/// Point-major stacking of an `N × O` matrix into a length-`NO` vector (§1).
pub fn stack_rows(m: &DMatrix<f64>) -> DVector<f64> {
    DVector::from_iterator(
        m.nrows() * m.ncols(),
        (0..m.nrows()).flat_map(|i| (0..m.ncols()).map(move |j| m[(i, j)])),
    )
}

/// Inverse of [`stack_rows`]: length-`NO` vector to `N × O`.
pub fn unstack(v: &DVector<f64>, o: usize) -> DMatrix<f64> {
    DMatrix::from_fn(v.len() / o, o, |i, j| v[i * o + j])
}

fn chol(m: DMatrix<f64>, what: &str) -> Result<Cholesky<f64, Dyn>> {
    let m = (&m + m.transpose()) * 0.5;
    Cholesky::new(m).ok_or_else(|| PrimitiveError::NotPositiveDefinite(what.to_string()))
}

/// (KMP-mean) `E[η(s*)] = k*(s*) (K + λΣ)^{-1} μ` at every query input.
/// `s`: `N` reference inputs, `mu`: `N × O`, `sigma`: `N` blocks `O × O`, `lambda > 0`,
/// `s_query`: `Q` inputs. Returns `Q × O`.
pub fn kmp_mean(
    kernel: &dyn Kernel,
    s: &[f64],
    mu: &DMatrix<f64>,
    sigma: &[DMatrix<f64>],
    lambda: f64,
    s_query: &[f64],
) -> Result<DMatrix<f64>> {
    let o = mu.ncols();
    let k = block_gram(kernel, s, s, o);
    let c = chol(k + block_diag(sigma) * lambda, "K + λΣ")?;
    let a_mu = c.solve(&stack_rows(mu));
    let ks = block_gram(kernel, s_query, s, o);
    Ok(unstack(&(ks * a_mu), o))
}

/// KMP covariance (§5, IJRR eq. 26): `D[η(s*)] = (N/λ_c)(k(s*,s*) I − k*(K + λ_cΣ)^{-1}k*ᵀ)`
/// for every query input; returns `Q` symmetric `O × O` matrices (output units squared).
pub fn kmp_covariance(
    kernel: &dyn Kernel,
    s: &[f64],
    sigma: &[DMatrix<f64>],
    lambda_c: f64,
    s_query: &[f64],
) -> Result<Vec<DMatrix<f64>>> {
    let o = sigma.first().map_or(0, |m| m.nrows());
    let n = s.len() as f64;
    let k = block_gram(kernel, s, s, o);
    let c = chol(k + block_diag(sigma) * lambda_c, "K + λ_cΣ")?;
    s_query
        .iter()
        .map(|&sq| {
            let ks = block_gram(kernel, &[sq], s, o);
            let x = c.solve(&ks.transpose());
            let d = (DMatrix::identity(o, o) * kernel.eval(sq, sq) - &ks * x) * (n / lambda_c);
            Ok((&d + d.transpose()) * 0.5)
        })
        .collect()
}

/// One linear constraint `gᵀ η(s_point) ≥ c` at local reference point `point` (0-based).
#[derive(Debug, Clone, PartialEq)]
pub struct PointConstraint {
    /// 0-based index into the problem's reference points.
    pub point: usize,
    /// `g ∈ ℝ^O`.
    pub g: Vec<f64>,
    /// Bound `c`.
    pub c: f64,
}

/// How the null-space action enters.
#[derive(Debug, Clone, PartialEq)]
pub enum NullSpace {
    /// Soft null-space projector (§7) with inputs `Ŝ` (length `H`, any times).
    Projector(Vec<f64>),
    /// Residual baseline (§9): `ζ̂_h` is added directly to the output at the local reference
    /// points `points[h]` (0-based); no projector, no variance shaping.
    Residual(Vec<usize>),
}

/// An LC-NS-KMP problem on `W` reference points, all matrices built by the direct formulas.
///
/// * τ₁ = `k*Aμ`, τ₂ = `k*AΣḠα`, τ₃ = `(β/γ)(k̂* − k*A'K̂)K̲^{-1}ζ̂` (LC-NS);
///   `A = (K + ρΣ)^{-1}`, `A' = (K + ρΣ')^{-1}` (`Σ' = Σ` unless the null-trajectory
///   correction of §11.3 is used), `ρ` from [`NsVariant`].
/// * α from (LCNS-QP): `P = ḠᵀKAΣḠ`, `q(ζ̂) = Ḡᵀ(KAμ + Tζ̂) − c`, `T = (β/γ)(K̂ − KA'K̂)K̲^{-1}`.
#[derive(Debug)]
pub struct LcNsKmp<'a> {
    kernel: &'a dyn Kernel,
    s: Vec<f64>,
    o: usize,
    beta_over_gamma: f64,
    rho: f64,
    null_space: NullSpace,
    chol_a: Cholesky<f64, Dyn>,
    chol_a2: Cholesky<f64, Dyn>,
    sigma: DMatrix<f64>,
    kbar_chol: Option<Cholesky<f64, Dyn>>,
    a_mu: DVector<f64>,
    gbar: DMatrix<f64>,
    c: DVector<f64>,
    /// QP matrix `P` (`m × m`).
    pub p: DMatrix<f64>,
    /// QP offset `q₀ = ḠᵀKAμ − c` (`m`).
    pub q0: DVector<f64>,
    /// QP slope `Q = ḠᵀT` (`m × HO`).
    pub q_slope: DMatrix<f64>,
    /// `T` (`WO × HO`): τ₃ at the reference points per unit `ζ̂`.
    pub t: DMatrix<f64>,
    /// `K A μ` (`WO`): τ₁ at the reference points.
    pub k_a_mu: DVector<f64>,
    /// `K A Σ Ḡ` (`WO × m`): τ₂ at the reference points per unit `α`.
    pub m_g: DMatrix<f64>,
}

/// Parameters of [`LcNsKmp::new`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KmpParams {
    /// Mean regulariser `λ > 0`.
    pub lambda: f64,
    /// Null-space weight `β ≥ 0`.
    pub beta: f64,
    /// Which `A` (§7).
    pub variant: NsVariant,
}

/// Solution of [`LcNsKmp::solve`].
#[derive(Debug, Clone)]
pub struct KmpSolution {
    /// Null-space references `ζ̂` stacked (`HO`).
    pub zeta: DVector<f64>,
    /// Dual `α ≥ 0` (`m`); not unique when `P` is singular.
    pub alpha: DVector<f64>,
    /// Solver statistics.
    pub qp: QpStats,
}

impl<'a> LcNsKmp<'a> {
    /// Builds the problem. `s`: `W` strictly increasing inputs, `mu`: `W × O`, `sigma`: `W`
    /// blocks (the covariance of the KMP/LC part), `sigma_ns`: the blocks of `A'` (`None` = the
    /// same as `sigma`), `constraints` on the points, `null_space` as described.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        kernel: &'a dyn Kernel,
        s: &[f64],
        mu: &DMatrix<f64>,
        sigma: &[DMatrix<f64>],
        sigma_ns: Option<&[DMatrix<f64>]>,
        constraints: &[PointConstraint],
        null_space: NullSpace,
        params: KmpParams,
    ) -> Result<Self> {
        let o = mu.ncols();
        let w = s.len();
        if mu.nrows() != w || sigma.len() != w || sigma_ns.is_some_and(|v| v.len() != w) {
            return Err(invalid("reference", "s, mu and sigma lengths differ"));
        }
        if !(params.lambda > 0.0) || !(params.beta >= 0.0) {
            return Err(invalid("lambda/beta", "need lambda > 0 and beta ≥ 0"));
        }
        let gamma = params.lambda + params.beta;
        let rho = params.variant.rho(params.lambda, params.beta);
        let k = block_gram(kernel, s, s, o);
        let sig = block_diag(sigma);
        let sig2 = sigma_ns.map(block_diag).unwrap_or_else(|| sig.clone());
        let chol_a = chol(&k + &sig * rho, "K + ρΣ")?;
        let chol_a2 = chol(&k + &sig2 * rho, "K + ρΣ'")?;
        let mu_st = stack_rows(mu);
        let a_mu = chol_a.solve(&mu_st);
        let k_a_mu = &k * &a_mu;
        let m = constraints.len();
        let mut gbar = DMatrix::zeros(w * o, m);
        let mut c = DVector::zeros(m);
        for (j, pc) in constraints.iter().enumerate() {
            if pc.point >= w || pc.g.len() != o {
                return Err(invalid("constraints", format!("constraint {j} out of range or wrong length")));
            }
            for d in 0..o {
                gbar[(pc.point * o + d, j)] = pc.g[d];
            }
            c[j] = pc.c;
        }
        let m_g = &k * chol_a.solve(&(&sig * &gbar));
        let p = gbar.transpose() * &m_g;
        let p = (&p + p.transpose()) * 0.5;
        let q0 = gbar.transpose() * &k_a_mu - &c;
        let (t, kbar_chol) = match &null_space {
            NullSpace::Projector(sh) => {
                let khat = block_gram(kernel, s, sh, o);
                let kbar = block_gram(kernel, sh, sh, o);
                let kbar_chol = chol(kbar, "K̲")?;
                let inner = &khat - &k * chol_a2.solve(&khat);
                // T = (β/γ) inner K̲^{-1}  ⇔  Tᵀ = (β/γ) K̲^{-1} innerᵀ.
                let t = kbar_chol.solve(&inner.transpose()).transpose() * (params.beta / gamma);
                (t, Some(kbar_chol))
            }
            NullSpace::Residual(points) => {
                let mut t = DMatrix::zeros(w * o, points.len() * o);
                for (h, &pt) in points.iter().enumerate() {
                    if pt >= w {
                        return Err(invalid("zeta_at", format!("point {pt} outside the window")));
                    }
                    for d in 0..o {
                        t[(pt * o + d, h * o + d)] = 1.0;
                    }
                }
                (t, None)
            }
        };
        let q_slope = gbar.transpose() * &t;
        Ok(Self {
            kernel,
            s: s.to_vec(),
            o,
            beta_over_gamma: params.beta / gamma,
            rho,
            null_space,
            chol_a,
            chol_a2,
            sigma: sig,
            kbar_chol,
            a_mu,
            gbar,
            c,
            p,
            q0,
            q_slope,
            t,
            k_a_mu,
            m_g,
        })
    }

    /// Number of constraints `m`.
    pub fn m(&self) -> usize {
        self.c.len()
    }

    /// Number of null-space inputs `H`.
    pub fn h(&self) -> usize {
        self.t.ncols() / self.o
    }

    /// Solves (LCNS-QP) for the null-space references `zeta` (`H × O`, row `h` = `ζ̂_h`).
    pub fn solve(
        &self,
        zeta: &DMatrix<f64>,
        solver: QpSolverKind,
        settings: &QpSettings,
    ) -> Result<KmpSolution> {
        if zeta.nrows() != self.h() || zeta.ncols() != self.o {
            return Err(invalid(
                "zeta",
                format!("expected {}×{}, got {}×{}", self.h(), self.o, zeta.nrows(), zeta.ncols()),
            ));
        }
        let z = stack_rows(zeta);
        let q = &self.q0 + &self.q_slope * &z;
        let m = self.m();
        let p: Vec<f64> = self.p.as_slice().to_vec();
        let (alpha, qp) = match solver {
            QpSolverKind::ActiveSet => {
                let mut qp = ActiveSetQp::new(m, *settings);
                let mut alpha = vec![0.0; m];
                let mut slack = vec![0.0; m];
                let st = qp.solve(&p, q.as_slice(), &mut alpha, &mut slack).map_err(|e| qp_err(e, 0))?;
                (alpha, st)
            }
            QpSolverKind::Clarabel => solve_clarabel(&p, q.as_slice(), settings).map_err(|e| qp_err(e, 0))?,
        };
        Ok(KmpSolution { zeta: z, alpha: DVector::from_vec(alpha), qp })
    }

    /// Output `E[η(s*)]` at every query input (`Q × O`) by (LC-NS) — or, for the residual
    /// baseline, `k*Aμ + k*AΣḠα` plus `ζ̂_h` where a query equals the input of point `h`.
    pub fn predict(&self, s_query: &[f64], sol: &KmpSolution) -> DMatrix<f64> {
        let o = self.o;
        let ks = block_gram(self.kernel, s_query, &self.s, o);
        let lc = &self.a_mu + self.chol_a.solve(&(&self.sigma * (&self.gbar * &sol.alpha)));
        let mut out = &ks * lc;
        match &self.null_space {
            NullSpace::Projector(sh) => {
                let khs = block_gram(self.kernel, s_query, sh, o);
                let khat = block_gram(self.kernel, &self.s, sh, o);
                let kz = self.kbar_chol.as_ref().expect("projector").solve(&sol.zeta);
                let tau3 = (&khs * &kz - &ks * self.chol_a2.solve(&(&khat * &kz))) * self.beta_over_gamma;
                out += tau3;
            }
            NullSpace::Residual(points) => {
                for (qi, &sq) in s_query.iter().enumerate() {
                    for (h, &pt) in points.iter().enumerate() {
                        if sq == self.s[pt] {
                            for d in 0..o {
                                out[qi * o + d] += sol.zeta[h * o + d];
                            }
                        }
                    }
                }
            }
        }
        unstack(&out, o)
    }

    /// The output at the reference points from the precomputed pieces:
    /// `KAμ + KAΣḠα + Tζ̂` (`W × O`).
    pub fn reference_output(&self, sol: &KmpSolution) -> DMatrix<f64> {
        unstack(&(&self.k_a_mu + &self.m_g * &sol.alpha + &self.t * &sol.zeta), self.o)
    }

    /// `max_j (c_j − g_jᵀη)` over the constraints for the reference-point output `eta` (`W × O`);
    /// `None` without constraints.
    pub fn max_violation(&self, eta: &DMatrix<f64>) -> Option<f64> {
        if self.m() == 0 {
            return None;
        }
        let st = stack_rows(eta);
        let gx = self.gbar.transpose() * st;
        Some((0..self.m()).map(|j| self.c[j] - gx[j]).fold(f64::NEG_INFINITY, f64::max))
    }

    /// The regulariser `ρ` used inside `A`.
    pub fn rho(&self) -> f64 {
        self.rho
    }
}

pub(crate) fn qp_err(e: QpFailure, index: usize) -> PrimitiveError {
    match e {
        QpFailure::Unbounded => PrimitiveError::InfeasibleConstraints(format!(
            "the dual QP is unbounded (reference index {index}): the constraints admit no output"
        )),
        QpFailure::NotConverged(kkt) => PrimitiveError::QpNotConverged { index, kkt },
    }
}
