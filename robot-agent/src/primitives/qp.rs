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

/// The symmetric PSD matrix `P` of a non-negative QP, read by [`ActiveSetQp::solve_with`]
/// entry by entry and as the product `Pα`. Two layouts: [`DenseColumnMajor`] (a full `m × m`
/// array) and the receding-horizon table's [`SharedDirections`].
pub trait QpMatrix {
    /// `m`, the number of variables.
    fn dim(&self) -> usize;
    /// `P[i, j]`.
    fn entry(&self, i: usize, j: usize) -> f64;
    /// `slack = Pα + q` (all length `m`). `scratch` holds at least `2m` values; its contents
    /// on entry and exit are unspecified. No allocation.
    fn slack(&self, q: &[f64], alpha: &[f64], slack: &mut [f64], scratch: &mut [f64]);
}

/// A column-major `m × m` array.
#[derive(Debug, Clone, Copy)]
pub struct DenseColumnMajor<'a> {
    p: &'a [f64],
    m: usize,
}

impl<'a> DenseColumnMajor<'a> {
    /// `p`: `m × m`, column-major. Panics if `p.len() != m²`.
    pub fn new(p: &'a [f64], m: usize) -> Self {
        assert_eq!(p.len(), m * m, "P must hold m² = {} values", m * m);
        Self { p, m }
    }
}

impl QpMatrix for DenseColumnMajor<'_> {
    fn dim(&self) -> usize {
        self.m
    }
    #[inline]
    fn entry(&self, i: usize, j: usize) -> f64 {
        self.p[i + j * self.m]
    }
    fn slack(&self, q: &[f64], alpha: &[f64], slack: &mut [f64], _scratch: &mut [f64]) {
        slack_of(self.p, q, alpha, slack);
    }
}

/// `P[i, j] = s_i s_j P̃[u_i, u_j]`: constraints whose normals are parallel at one point (a
/// box's opposite faces, `g = −g'`) share one direction `u` of the table, with the signed scale
/// `s` (`g_j = s_j ĝ_{u_j}`). `P̃` (`d × d`, symmetric) is stored packed: the upper triangle
/// column by column, entry `(a, b)`, `a ≤ b`, at `b(b+1)/2 + a`.
#[derive(Debug, Clone, Copy)]
pub struct SharedDirections<'a> {
    /// Packed upper triangle of `P̃`, `d(d+1)/2` values.
    pub packed: &'a [f64],
    /// `d`, the number of distinct directions.
    pub d: usize,
    /// `u_j` per variable (`m` entries, each `< d`).
    pub direction: &'a [u32],
    /// `s_j` per variable (`m` entries).
    pub scale: &'a [f64],
}

/// Index of `(a, b)` in a packed upper triangle (see [`SharedDirections`]).
#[inline]
pub fn packed_index(a: usize, b: usize) -> usize {
    let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
    hi * (hi + 1) / 2 + lo
}

impl SharedDirections<'_> {
    /// `P̃[a, b]`.
    #[inline]
    pub fn reduced(&self, a: usize, b: usize) -> f64 {
        self.packed[packed_index(a, b)]
    }

    /// The full `m × m` column-major `P` (allocates; for clarabel and for inspection).
    pub fn to_dense(&self) -> Vec<f64> {
        let m = self.dim();
        let mut out = vec![0.0; m * m];
        for j in 0..m {
            for i in 0..m {
                out[i + j * m] = self.entry(i, j);
            }
        }
        out
    }
}

impl QpMatrix for SharedDirections<'_> {
    fn dim(&self) -> usize {
        self.direction.len()
    }
    #[inline]
    fn entry(&self, i: usize, j: usize) -> f64 {
        self.scale[i] * self.scale[j] * self.reduced(self.direction[i] as usize, self.direction[j] as usize)
    }
    fn slack(&self, q: &[f64], alpha: &[f64], slack: &mut [f64], scratch: &mut [f64]) {
        // a_u = Σ_{j: u_j = u} s_j α_j, then t = P̃ a, then slack_j = q_j + s_j t_{u_j}.
        let d = self.d;
        let (a, t) = scratch[..2 * d].split_at_mut(d);
        a.iter_mut().for_each(|v| *v = 0.0);
        for (j, &al) in alpha.iter().enumerate() {
            if al != 0.0 {
                a[self.direction[j] as usize] += self.scale[j] * al;
            }
        }
        t.iter_mut().for_each(|v| *v = 0.0);
        for (u, &au) in a.iter().enumerate() {
            if au != 0.0 {
                let col = u * (u + 1) / 2;
                for (v, tv) in t.iter_mut().enumerate().take(u + 1) {
                    *tv += au * self.packed[col + v];
                }
                for (v, tv) in t.iter_mut().enumerate().skip(u + 1) {
                    *tv += au * self.packed[v * (v + 1) / 2 + u];
                }
            }
        }
        for j in 0..q.len() {
            slack[j] = q[j] + self.scale[j] * t[self.direction[j] as usize];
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
    scratch: Vec<f64>,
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
            scratch: vec![0.0; 2 * max_m],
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
        self.solve_with(&DenseColumnMajor::new(p, q.len()), q, alpha, slack)
    }

    /// [`ActiveSetQp::solve`] for any [`QpMatrix`] layout of `P` (`p.dim() = m`).
    pub fn solve_with<P: QpMatrix>(
        &mut self,
        p: &P,
        q: &[f64],
        alpha: &mut [f64],
        slack: &mut [f64],
    ) -> Result<QpStats, QpFailure> {
        let m = q.len();
        assert!(m <= self.max_m && p.dim() == m && alpha.len() == m && slack.len() == m);
        let qmax = q.iter().fold(0.0f64, |a, &v| a.max(v.abs()));
        let tol = self.settings.abs_tol + self.settings.rel_tol * qmax;
        if m == 0 {
            return Ok(QpStats { tol, converged: true, ..QpStats::default() });
        }
        let dmax = (0..m).fold(0.0f64, |a, j| a.max(p.entry(j, j)));
        let reg = 1e-13 * dmax.max(f64::MIN_POSITIVE);
        let max_iter = if self.settings.max_iter == 0 { 3 * m + 50 } else { self.settings.max_iter };
        let mut nf = 0;
        for j in 0..m {
            if alpha[j] > 0.0 && p.entry(j, j) > 0.0 {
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
                self.solve_free(p, q, nf, reg);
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
            p.slack(q, alpha, slack, &mut self.scratch);
            let mut jmin = usize::MAX;
            let mut smin = -tol;
            for j in 0..m {
                if !self.free[j] && slack[j] < smin && p.entry(j, j) > 0.0 {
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
        p.slack(q, alpha, slack, &mut self.scratch);
        let kkt = kkt_residual(alpha, slack);
        // A zero column of P (constraint independent of α) with negative slack is infeasible.
        for j in 0..m {
            if p.entry(j, j) <= 0.0 && slack[j] < -tol {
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
    fn solve_free<P: QpMatrix>(&mut self, p: &P, q: &[f64], nf: usize, reg: f64) {
        let l = &mut self.chol[..nf * nf];
        // Lower Cholesky, column-major nf × nf.
        for jc in 0..nf {
            let gj = self.fidx[jc];
            for ic in jc..nf {
                let gi = self.fidx[ic];
                l[ic + jc * nf] = p.entry(gi, gj);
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
                    acc -= p.entry(gi, self.fidx[kc]) * self.z[kc];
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

#[cfg(test)]
mod tests {
    use super::*;

    /// `SharedDirections` reads the same `P` and `Pα + q` as its dense expansion.
    #[test]
    fn shared_directions_match_their_dense_expansion() {
        // d = 3 directions, m = 5 variables: 0 and 1 share u = 0 with opposite signs, 3 scales u = 2.
        let reduced = [[4.0, 1.0, -0.5], [1.0, 3.0, 0.25], [-0.5, 0.25, 2.0]];
        let mut packed = vec![0.0; 6];
        for (a, row) in reduced.iter().enumerate() {
            for (b, &v) in row.iter().enumerate() {
                packed[packed_index(a, b)] = v;
            }
        }
        let direction = [0u32, 0, 1, 2, 2];
        let scale = [1.0, -1.0, 1.0, 0.5, -2.0];
        let p = SharedDirections { packed: &packed, d: 3, direction: &direction, scale: &scale };
        let dense = p.to_dense();
        for i in 0..5 {
            for j in 0..5 {
                let want = scale[i] * scale[j] * reduced[direction[i] as usize][direction[j] as usize];
                assert_eq!(dense[i + j * 5], want);
                assert_eq!(dense[i + j * 5], dense[j + i * 5]);
            }
        }
        let q = [-0.1, 0.2, -0.3, 0.4, -0.5];
        let alpha = [0.0, 1.5, 0.0, 2.0, 0.25];
        let (mut a, mut b) = ([0.0; 5], [0.0; 5]);
        p.slack(&q, &alpha, &mut a, &mut [7.0; 10]);
        slack_of(&dense, &q, &alpha, &mut b);
        for k in 0..5 {
            assert!((a[k] - b[k]).abs() < 1e-14, "{a:?} vs {b:?}");
        }
        // The solver gives the same α on both layouts.
        let mut qp = ActiveSetQp::new(5, QpSettings::default());
        let (mut x1, mut s1, mut x2, mut s2) = ([0.0; 5], [0.0; 5], [0.0; 5], [0.0; 5]);
        let st1 = qp.solve_with(&p, &q, &mut x1, &mut s1).unwrap();
        let st2 = qp.solve(&dense, &q, &mut x2, &mut s2).unwrap();
        assert!(st1.converged && st2.converged);
        for k in 0..5 {
            assert!((s1[k] - s2[k]).abs() < 1e-12, "slack {s1:?} vs {s2:?}");
        }
    }
}
