//! Non-negative QPs `min_{α ≥ 0} ½ αᵀ P α + qᵀ α` (the duals (LC-QP) and (LCNS-QP), §6, §8).
//!
//! Two solvers:
//! * [`ActiveSetQp`]: a warm-started primal active-set method (Lawson–Hanson style) with a
//!   Cholesky factorisation of the free block, lightly regularised and iteratively refined.
//!   All storage is preallocated for a maximum size: [`ActiveSetQp::solve`] never allocates.
//! * [`solve_clarabel`]: the interior-point solver clarabel (allocates; reference path).
//!
//! `P` is symmetric PSD, possibly singular (box constraints make columns of `Ḡ` dependent):
//! `α` is then not unique, the primal output is. Compare outputs, never `α`.
//!
//! Tolerances: the slack `Pα + q` is in output units (it is `Ḡᵀη − c`, §6). Both solvers stop
//! when the KKT residual `max_i |min(α_i, (Pα+q)_i)|` is below `tol = abs_tol + rel_tol·‖q‖∞`,
//! which bounds the constraint violation of the output.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus};

/// Which QP solver the receding-horizon evaluator uses per step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum QpSolverKind {
    /// [`ActiveSetQp`], warm-started, allocation-free (default).
    #[default]
    ActiveSet,
    /// clarabel (allocates per step; for cross-checks).
    Clarabel,
}

/// Solver tolerances (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpSettings {
    /// Absolute slack tolerance (output units). Default `1e-10`.
    pub abs_tol: f64,
    /// Relative slack tolerance w.r.t. `‖q‖∞`. Default `1e-10`.
    pub rel_tol: f64,
    /// Iteration cap of the active-set method; `0` = `3m + 50`.
    pub max_iter: usize,
}

impl Default for QpSettings {
    fn default() -> Self {
        Self { abs_tol: 1e-10, rel_tol: 1e-10, max_iter: 0 }
    }
}

/// Outcome of one QP solve.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct QpStats {
    /// Active-set changes (or interior-point iterations).
    pub iterations: usize,
    /// Number of strictly positive `α_i`.
    pub active: usize,
    /// KKT residual `max_i |min(α_i, (Pα+q)_i)|` (output units).
    pub kkt: f64,
    /// Tolerance the residual was compared with.
    pub tol: f64,
    /// Whether `kkt ≤ tol`.
    pub converged: bool,
}

/// Failure of a QP solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum QpFailure {
    /// The dual is unbounded below: the constraints are infeasible.
    Unbounded,
    /// The solver gave up; the KKT residual reached.
    NotConverged(f64),
}

/// KKT residual `max_i |min(α_i, s_i)|` for slack `s = Pα + q`.
pub fn kkt_residual(alpha: &[f64], slack: &[f64]) -> f64 {
    alpha.iter().zip(slack).fold(0.0f64, |acc, (&a, &s)| acc.max(a.min(s).abs()))
}

/// `slack = P α + q` for a column-major `m × m` `P`.
pub fn slack_of(p: &[f64], q: &[f64], alpha: &[f64], slack: &mut [f64]) {
    let m = q.len();
    slack.copy_from_slice(q);
    for (j, &a) in alpha.iter().enumerate() {
        if a != 0.0 {
            let col = &p[j * m..(j + 1) * m];
            for (s, &pj) in slack.iter_mut().zip(col) {
                *s += a * pj;
            }
        }
    }
}

/// Warm-started active-set solver with preallocated storage for QPs of size `≤ max_m`.
#[derive(Debug, Clone)]
pub struct ActiveSetQp {
    max_m: usize,
    free: Vec<bool>,
    fidx: Vec<usize>,
    chol: Vec<f64>,
    rhs: Vec<f64>,
    z: Vec<f64>,
    res: Vec<f64>,
    dz: Vec<f64>,
    settings: QpSettings,
}

impl ActiveSetQp {
    /// Preallocates for QPs with at most `max_m` variables.
    pub fn new(max_m: usize, settings: QpSettings) -> Self {
        Self {
            max_m,
            free: vec![false; max_m],
            fidx: vec![0; max_m],
            chol: vec![0.0; max_m * max_m],
            rhs: vec![0.0; max_m],
            z: vec![0.0; max_m],
            res: vec![0.0; max_m],
            dz: vec![0.0; max_m],
            settings,
        }
    }

    /// Maximum problem size.
    pub fn capacity(&self) -> usize {
        self.max_m
    }

    /// Solves `min_{α≥0} ½αᵀPα + qᵀα`. `p`: column-major `m × m` (symmetric PSD), `q`: `m`,
    /// `alpha`: `m`, on entry the warm start (negative entries are clamped to 0), on exit the
    /// solution; `slack`: `m`, on exit `Pα + q`. Panics if `m > capacity()`. No allocation.
    pub fn solve(
        &mut self,
        p: &[f64],
        q: &[f64],
        alpha: &mut [f64],
        slack: &mut [f64],
    ) -> Result<QpStats, QpFailure> {
        let m = q.len();
        assert!(m <= self.max_m && p.len() == m * m && alpha.len() == m && slack.len() == m);
        let qmax = q.iter().fold(0.0f64, |a, &v| a.max(v.abs()));
        let tol = self.settings.abs_tol + self.settings.rel_tol * qmax;
        if m == 0 {
            return Ok(QpStats { tol, converged: true, ..QpStats::default() });
        }
        let dmax = (0..m).fold(0.0f64, |a, j| a.max(p[j * m + j]));
        let reg = 1e-13 * dmax.max(f64::MIN_POSITIVE);
        let max_iter = if self.settings.max_iter == 0 { 3 * m + 50 } else { self.settings.max_iter };
        let mut nf = 0;
        for j in 0..m {
            if alpha[j] > 0.0 && p[j * m + j] > 0.0 {
                self.free[j] = true;
                self.fidx[nf] = j;
                nf += 1;
            } else {
                alpha[j] = 0.0;
                self.free[j] = false;
            }
        }
        let mut iter = 0;
        let mut optimal = false;
        'outer: loop {
            // Inner loop: move towards the minimiser on the free set, keeping α ≥ 0.
            while nf > 0 {
                self.solve_free(p, q, m, nf, reg);
                let mut all_pos = true;
                for k in 0..nf {
                    if self.z[k] <= 0.0 {
                        all_pos = false;
                        break;
                    }
                }
                if all_pos {
                    for k in 0..nf {
                        alpha[self.fidx[k]] = self.z[k];
                    }
                    break;
                }
                let mut t = 1.0f64;
                let mut kmin = usize::MAX;
                for k in 0..nf {
                    let z = self.z[k];
                    if z <= 0.0 {
                        let a = alpha[self.fidx[k]];
                        let tk = if a - z > 0.0 { a / (a - z) } else { 0.0 };
                        if tk < t || kmin == usize::MAX {
                            t = tk.min(t);
                            kmin = k;
                        }
                    }
                }
                for k in 0..nf {
                    let j = self.fidx[k];
                    alpha[j] += t * (self.z[k] - alpha[j]);
                }
                alpha[self.fidx[kmin]] = 0.0;
                // Drop every free variable that reached the bound.
                let mut w = 0;
                for k in 0..nf {
                    let j = self.fidx[k];
                    if alpha[j] > 0.0 {
                        self.fidx[w] = j;
                        w += 1;
                    } else {
                        alpha[j] = 0.0;
                        self.free[j] = false;
                    }
                }
                nf = w;
                iter += 1;
                if iter > max_iter {
                    break 'outer;
                }
            }
            // Unboundedness: α grows without bound only when the constraints conflict.
            let amax = (0..nf).fold(0.0f64, |a, k| a.max(alpha[self.fidx[k]]));
            if amax * dmax > 1e12 * qmax.max(1e-300) {
                return Err(QpFailure::Unbounded);
            }
            slack_of(p, q, alpha, slack);
            let mut jmin = usize::MAX;
            let mut smin = -tol;
            for j in 0..m {
                if !self.free[j] && slack[j] < smin && p[j * m + j] > 0.0 {
                    smin = slack[j];
                    jmin = j;
                }
            }
            if jmin == usize::MAX {
                optimal = true;
                break;
            }
            self.free[jmin] = true;
            self.fidx[nf] = jmin;
            nf += 1;
            iter += 1;
            if iter > max_iter {
                break;
            }
        }
        slack_of(p, q, alpha, slack);
        let kkt = kkt_residual(alpha, slack);
        // A zero column of P (constraint independent of α) with negative slack is infeasible.
        for j in 0..m {
            if p[j * m + j] <= 0.0 && slack[j] < -tol {
                return Err(QpFailure::Unbounded);
            }
        }
        // `optimal`: the loop found no violated constraint; the reported flag is the KKT test
        // itself (the iteration cap may also stop at a point within tolerance).
        let _ = optimal;
        let converged = kkt <= tol;
        let stats = QpStats { iterations: iter, active: nf, kkt, tol, converged };
        if converged || kkt <= 1e4 * tol.max(1e-12) {
            Ok(stats)
        } else {
            Err(QpFailure::NotConverged(kkt))
        }
    }

    /// Solves `(P_FF + reg I) z = −q_F` by Cholesky with two steps of iterative refinement
    /// against the unregularised `P_FF`. Result in `self.z[..nf]`.
    fn solve_free(&mut self, p: &[f64], q: &[f64], m: usize, nf: usize, reg: f64) {
        let l = &mut self.chol[..nf * nf];
        // Lower Cholesky, column-major nf × nf.
        for jc in 0..nf {
            let gj = self.fidx[jc];
            for ic in jc..nf {
                let gi = self.fidx[ic];
                l[ic + jc * nf] = p[gi + gj * m];
            }
            l[jc + jc * nf] += reg;
        }
        for j in 0..nf {
            for k in 0..j {
                let ljk = l[j + k * nf];
                if ljk != 0.0 {
                    for i in j..nf {
                        l[i + j * nf] -= l[i + k * nf] * ljk;
                    }
                }
            }
            let mut d = l[j + j * nf];
            if d <= reg {
                d = reg;
            }
            let d = d.sqrt();
            for i in j..nf {
                l[i + j * nf] /= d;
            }
        }
        for k in 0..nf {
            self.rhs[k] = -q[self.fidx[k]];
        }
        self.z[..nf].copy_from_slice(&self.rhs[..nf]);
        chol_solve(l, nf, &mut self.z[..nf]);
        for _ in 0..2 {
            for ic in 0..nf {
                let gi = self.fidx[ic];
                let mut acc = self.rhs[ic];
                for kc in 0..nf {
                    acc -= p[gi + self.fidx[kc] * m] * self.z[kc];
                }
                self.res[ic] = acc;
            }
            self.dz[..nf].copy_from_slice(&self.res[..nf]);
            chol_solve(&self.chol[..nf * nf], nf, &mut self.dz[..nf]);
            for k in 0..nf {
                self.z[k] += self.dz[k];
            }
        }
    }
}

/// In-place `L Lᵀ x = b` for a column-major lower-triangular `L` (`n × n`).
fn chol_solve(l: &[f64], n: usize, x: &mut [f64]) {
    for j in 0..n {
        x[j] /= l[j + j * n];
        let xj = x[j];
        for i in j + 1..n {
            x[i] -= l[i + j * n] * xj;
        }
    }
    for j in (0..n).rev() {
        let mut acc = x[j];
        for i in j + 1..n {
            acc -= l[i + j * n] * x[i];
        }
        x[j] = acc / l[j + j * n];
    }
}

/// Solves the same QP with clarabel (`A = −I`, `b = 0`, nonnegative cone). `p`: column-major
/// `m × m`. Returns `(α, stats)`; allocates.
pub fn solve_clarabel(p: &[f64], q: &[f64], settings: &QpSettings) -> Result<(Vec<f64>, QpStats), QpFailure> {
    let m = q.len();
    let qmax = q.iter().fold(0.0f64, |a, &v| a.max(v.abs()));
    let tol = settings.abs_tol + settings.rel_tol * qmax;
    if m == 0 {
        return Ok((Vec::new(), QpStats { tol, converged: true, ..QpStats::default() }));
    }
    // Scale P, q by a common factor so that clarabel's absolute tolerances are meaningful.
    let dmax = (0..m).fold(0.0f64, |a, j| a.max(p[j * m + j]));
    let scale = if dmax > 0.0 { 1.0 / dmax } else { 1.0 };
    let mut colptr = vec![0usize];
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    for j in 0..m {
        for i in 0..=j {
            let v = 0.5 * (p[i + j * m] + p[j + i * m]) * scale;
            if v != 0.0 {
                rowval.push(i);
                nzval.push(v);
            }
        }
        colptr.push(rowval.len());
    }
    let pm = CscMatrix::new(m, m, colptr, rowval, nzval);
    let qs: Vec<f64> = q.iter().map(|v| v * scale).collect();
    let mut a = CscMatrix::identity(m);
    a.nzval.iter_mut().for_each(|v| *v = -1.0);
    let b = vec![0.0; m];
    let st = DefaultSettings {
        verbose: false,
        max_iter: 500,
        tol_gap_abs: 1e-10,
        tol_gap_rel: 1e-10,
        tol_feas: 1e-10,
        ..DefaultSettings::default()
    };
    let mut solver = DefaultSolver::new(&pm, &qs, &a, &b, &[NonnegativeConeT(m)], st)
        .map_err(|_| QpFailure::NotConverged(f64::NAN))?;
    solver.solve();
    let status = solver.solution.status;
    if std::env::var_os("KGRL_QP_DEBUG").is_some() {
        eprintln!(
            "clarabel m={m} status={status:?} iters={} r_prim={:e} r_dual={:e}",
            solver.solution.iterations, solver.solution.r_prim, solver.solution.r_dual
        );
    }
    match status {
        SolverStatus::DualInfeasible | SolverStatus::AlmostDualInfeasible => {
            return Err(QpFailure::Unbounded)
        }
        SolverStatus::Solved
        | SolverStatus::AlmostSolved
        | SolverStatus::InsufficientProgress
        | SolverStatus::MaxIterations => {}
        _ => return Err(QpFailure::NotConverged(f64::NAN)),
    }
    let mut alpha: Vec<f64> = solver.solution.x.iter().map(|v| v.max(0.0)).collect();
    let mut slack = vec![0.0; m];
    slack_of(p, q, &alpha, &mut slack);
    let mut kkt = kkt_residual(&alpha, &slack);
    // Crossover: starting from the active set clarabel identified, solve the equality system
    // on the active set (min-norm, SVD) and repair the set (drop negative, add violated) for a
    // few rounds; keep the result when it is a better KKT point.
    let mut act: Vec<usize> = (0..m).filter(|&j| alpha[j] > slack[j].max(0.0)).collect();
    for _ in 0..4 * m + 10 {
        let k = act.len();
        let mut a2 = vec![0.0; m];
        if k > 0 {
            let paa = nalgebra::DMatrix::from_fn(k, k, |i, j| p[act[i] + act[j] * m]);
            let qa = nalgebra::DVector::from_fn(k, |i, _| -q[act[i]]);
            let Ok(x) = paa.svd(true, true).solve(&qa, 1e-14 * dmax.max(f64::MIN_POSITIVE)) else { break };
            let (imin, xmin) =
                x.iter().enumerate().fold((0, f64::INFINITY), |b, (i, &v)| if v < b.1 { (i, v) } else { b });
            if xmin < 0.0 {
                act.remove(imin);
                continue;
            }
            for (i, &j) in act.iter().enumerate() {
                a2[j] = x[i];
            }
        }
        let mut s2 = vec![0.0; m];
        slack_of(p, q, &a2, &mut s2);
        let k2 = kkt_residual(&a2, &s2);
        if k2 < kkt {
            alpha = a2;
            slack = s2.clone();
            kkt = k2;
        }
        let (jmin, _) = (0..m).filter(|j| !act.contains(j)).fold((usize::MAX, -tol), |b, j| {
            if s2[j] < b.1 {
                (j, s2[j])
            } else {
                b
            }
        });
        if jmin == usize::MAX {
            break;
        }
        act.push(jmin);
    }
    let _ = &slack;
    let active = alpha.iter().filter(|&&v| v > 0.0).count();
    let stats =
        QpStats { iterations: solver.solution.iterations as usize, active, kkt, tol, converged: kkt <= tol };
    if kkt > 1e4 * tol.max(1e-12) {
        return Err(QpFailure::NotConverged(kkt));
    }
    Ok((alpha, stats))
}
