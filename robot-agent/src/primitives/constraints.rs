//! Linear output constraints `g_{n,f}ᵀ η(s_n) ≥ c_{n,f}` per reference index (method.md §6).

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus};
use nalgebra::{DMatrix, DVector};

use super::error::{invalid, PrimitiveError, Result};

/// Constraints of every reference index `n = 1..N`, stored flat in index order.
///
/// Index `n` owns rows `offsets[n−1] .. offsets[n]` of `g` (each row a `gᵀ ∈ ℝ^O`, row-major
/// flat storage) and of `c`. This is the column order of `Ḡ` and of `c` in §6.
#[derive(Debug, Clone, PartialEq)]
pub struct ConstraintSet {
    o: usize,
    offsets: Vec<usize>,
    g: Vec<f64>,
    c: Vec<f64>,
}

impl ConstraintSet {
    /// No constraints on `n` indices, output dimension `o`.
    pub fn none(n: usize, o: usize) -> Self {
        Self { o, offsets: vec![0; n + 1], g: Vec::new(), c: Vec::new() }
    }

    /// The same constraints `G c` (`G`: `F × O`, rows `g_fᵀ`; `c`: length `F`) at the 1-based
    /// indices `steps` (all `1..=n` when `None`).
    pub fn uniform(n: usize, g: &DMatrix<f64>, c: &DVector<f64>, steps: Option<&[usize]>) -> Result<Self> {
        let mut per: Vec<Option<(DMatrix<f64>, DVector<f64>)>> = vec![None; n];
        match steps {
            None => per.iter_mut().for_each(|p| *p = Some((g.clone(), c.clone()))),
            Some(st) => {
                for &i in st {
                    if i == 0 || i > n {
                        return Err(invalid("constraints.steps", format!("index {i} outside 1..={n}")));
                    }
                    per[i - 1] = Some((g.clone(), c.clone()));
                }
            }
        }
        Self::per_step(g.ncols(), per)
    }

    /// Per-index constraints: entry `n−1` is `Some((G_n, c_n))` (`G_n`: `F_n × O`) or `None`.
    pub fn per_step(o: usize, per: Vec<Option<(DMatrix<f64>, DVector<f64>)>>) -> Result<Self> {
        let mut offsets = vec![0usize];
        let mut g = Vec::new();
        let mut c = Vec::new();
        for (i, p) in per.iter().enumerate() {
            if let Some((gm, cv)) = p {
                if gm.ncols() != o {
                    return Err(invalid(
                        "constraints.G",
                        format!("index {}: {} columns, expected O = {o}", i + 1, gm.ncols()),
                    ));
                }
                if gm.nrows() != cv.len() {
                    return Err(invalid(
                        "constraints.c",
                        format!("index {}: {} entries but G has {} rows", i + 1, cv.len(), gm.nrows()),
                    ));
                }
                if gm.iter().chain(cv.iter()).any(|v| !v.is_finite()) {
                    return Err(invalid("constraints", format!("index {}: non-finite value", i + 1)));
                }
                for f in 0..gm.nrows() {
                    for d in 0..o {
                        g.push(gm[(f, d)]);
                    }
                    c.push(cv[f]);
                }
            }
            offsets.push(c.len());
        }
        Ok(Self { o, offsets, g, c })
    }

    /// Number of reference indices `N`.
    pub fn n(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Output dimension `O`.
    pub fn o(&self) -> usize {
        self.o
    }

    /// Total number of constraints `Σ_n F_n`.
    pub fn total(&self) -> usize {
        self.c.len()
    }

    /// Whether no index carries a constraint.
    pub fn is_empty(&self) -> bool {
        self.c.is_empty()
    }

    /// Offset of the first constraint of 1-based index `n` (`n = N+1` gives the total).
    #[inline]
    pub fn offset(&self, n: usize) -> usize {
        self.offsets[n - 1]
    }

    /// `F_n` for 1-based `n`.
    #[inline]
    pub fn count(&self, n: usize) -> usize {
        self.offsets[n] - self.offsets[n - 1]
    }

    /// Row `gᵀ` (length `O`) of global constraint `k` (0-based, index order).
    #[inline]
    pub fn g_row(&self, k: usize) -> &[f64] {
        &self.g[k * self.o..(k + 1) * self.o]
    }

    /// Bound `c` of global constraint `k`.
    #[inline]
    pub fn c(&self, k: usize) -> f64 {
        self.c[k]
    }

    /// The constraints `(gᵀ, c)` of 1-based index `n` (`gᵀ` of length `O`).
    pub fn rows(&self, n: usize) -> impl Iterator<Item = (&[f64], f64)> + '_ {
        (self.offset(n)..self.offset(n + 1)).map(|k| (self.g_row(k), self.c(k)))
    }

    /// `max_f (c_{n,f} − g_{n,f}ᵀ η)` at 1-based index `n` (≤ 0 when met), `None` without
    /// constraints at `n`. `eta`: length `O`.
    pub fn violation(&self, n: usize, eta: &[f64]) -> Option<f64> {
        let r = self.offsets[n - 1]..self.offsets[n];
        if r.is_empty() {
            return None;
        }
        let mut v = f64::NEG_INFINITY;
        for k in r {
            let gx: f64 = self.g_row(k).iter().zip(eta).map(|(a, b)| a * b).sum();
            v = v.max(self.c[k] - gx);
        }
        Some(v)
    }

    /// Checks that every index's polytope `{η : G_n η ≥ c_n}` is non-empty (with the RBF kernel
    /// the outputs at distinct reference points can be set independently, so this is exactly
    /// feasibility of the LC-KMP problem). Returns [`PrimitiveError::InfeasibleConstraints`]
    /// naming the first infeasible index.
    pub fn check_feasible(&self) -> Result<()> {
        let o = self.o;
        // Identical consecutive blocks are checked once.
        let mut last: Option<(usize, usize)> = None;
        for n in 1..=self.n() {
            let (a, b) = (self.offsets[n - 1], self.offsets[n]);
            if a == b {
                continue;
            }
            if let Some((la, lb)) = last {
                if lb - la == b - a
                    && self.g[la * o..lb * o] == self.g[a * o..b * o]
                    && self.c[la..lb] == self.c[a..b]
                {
                    continue;
                }
            }
            last = Some((a, b));
            let f = b - a;
            // min ½‖η‖² s.t. −G η + s = −c, s ≥ 0.
            let p = CscMatrix::identity(o);
            let q = vec![0.0; o];
            let mut dense = vec![vec![0.0; o]; f];
            for (i, row) in dense.iter_mut().enumerate() {
                for (d, x) in row.iter_mut().enumerate() {
                    *x = -self.g[(a + i) * o + d];
                }
            }
            let am = csc_from_rows(&dense, o);
            let bv: Vec<f64> = (a..b).map(|k| -self.c[k]).collect();
            let settings = DefaultSettings { verbose: false, ..DefaultSettings::default() };
            let mut solver = DefaultSolver::new(&p, &q, &am, &bv, &[NonnegativeConeT(f)], settings)
                .map_err(|e| invalid("constraints", format!("index {n}: {e}")))?;
            solver.solve();
            match solver.solution.status {
                SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                    return Err(PrimitiveError::InfeasibleConstraints(format!(
                        "the constraints at reference index {n} admit no output"
                    )))
                }
                _ => {}
            }
        }
        Ok(())
    }
}

/// Dense row list (`rows × cols`) to CSC.
pub(crate) fn csc_from_rows(rows: &[Vec<f64>], cols: usize) -> CscMatrix<f64> {
    let m = rows.len();
    let mut colptr = vec![0usize];
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    for j in 0..cols {
        for (i, r) in rows.iter().enumerate() {
            if r[j] != 0.0 {
                rowval.push(i);
                nzval.push(r[j]);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(m, cols, colptr, rowval, nzval)
}
