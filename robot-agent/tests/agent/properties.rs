//! The properties of method.md §16 (GMR/EM, kernel vs. weight space, β → 0, variance shaping,
//! EU-KGRL identities, solver agreement, infeasibility).

use crate::common;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT};
use common::*;
use kgrl_robot_agent::primitives::kmp::{kmp_mean, KmpSolution};
use kgrl_robot_agent::primitives::*;
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

// ---------------------------------------------------------------- GMM / GMR

#[test]
fn gmr_of_one_component_equals_gaussian_conditional() {
    let m = DVector::from_vec(vec![0.4, 1.0, -2.0]);
    let a = DMatrix::from_row_slice(3, 3, &[0.3, 0.1, -0.2, 0.0, 0.5, 0.1, 0.2, 0.0, 0.4]);
    let s_cov = &a * a.transpose() + DMatrix::identity(3, 3) * 0.05;
    let gmm = Gmm::new(vec![1.0], vec![m.clone()], vec![s_cov.clone()]).unwrap();
    let grid = [0.0, 0.3, 0.77, 1.0, 5.0];
    let r = gmr(&gmm, &grid).unwrap();
    let sss = s_cov[(0, 0)];
    let ses = s_cov.view((1, 0), (2, 1)).into_owned();
    let cond = s_cov.view((1, 1), (2, 2)).into_owned() - &ses * ses.transpose() / sss;
    for (n, &t) in grid.iter().enumerate() {
        let mean = m.rows(1, 2).into_owned() + &ses * ((t - m[0]) / sss);
        for d in 0..2 {
            assert!((r.mu[(n, d)] - mean[d]).abs() < 1e-12, "mean at {t}");
        }
        assert!((&r.sigma[n] - &cond).amax() < 1e-12, "covariance at {t}");
    }
}

#[test]
fn gmr_far_from_all_components_stays_finite() {
    // Log-domain weights: plain densities underflow at s = 60.
    let gmm = Gmm::new(
        vec![0.5, 0.5],
        vec![DVector::from_vec(vec![0.0, 0.0]), DVector::from_vec(vec![1.0, 2.0])],
        vec![DMatrix::identity(2, 2) * 1e-3, DMatrix::identity(2, 2) * 1e-3],
    )
    .unwrap();
    let r = gmr(&gmm, &[60.0]).unwrap();
    assert!(r.mu.iter().all(|v| v.is_finite()));
    assert!((r.mu[(0, 0)] - 2.0).abs() < 1e-9, "the nearer component (m_s = 1) dominates");
}

fn clusters(seed: u64) -> (DMatrix<f64>, Vec<[f64; 3]>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centers = vec![[0.1, 0.0, 1.0], [0.5, 2.0, -1.0], [0.9, -2.0, 0.5]];
    let mut rows = Vec::new();
    for c in &centers {
        for _ in 0..150 {
            rows.push([
                c[0] + 0.02 * rng.random_range(-1.0..1.0),
                c[1] + 0.1 * rng.random_range(-1.0..1.0),
                c[2] + 0.1 * rng.random_range(-1.0..1.0),
            ]);
        }
    }
    (DMatrix::from_fn(rows.len(), 3, |i, j| rows[i][j]), centers)
}

#[test]
fn em_lower_bound_never_decreases_and_recovers_clusters() {
    for seed in 0..5 {
        let (x, centers) = clusters(seed);
        let fit = fit_gmm(&x, &GmmFitConfig { n_components: 3, seed, ..Default::default() }).unwrap();
        assert!(fit.lower_bounds.len() >= 2);
        for w in fit.lower_bounds.windows(2) {
            assert!(
                w[1] >= w[0] - 1e-10 * w[0].abs().max(1.0),
                "seed {seed}: L decreased {} → {}",
                w[0],
                w[1]
            );
        }
        assert!(fit.converged);
        for c in &centers {
            let best = fit
                .gmm
                .means
                .iter()
                .map(|m| ((m[0] - c[0]).powi(2) + (m[1] - c[1]).powi(2) + (m[2] - c[2]).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min);
            assert!(best < 0.05, "seed {seed}: cluster {c:?} not recovered ({best})");
        }
        for w in &fit.gmm.weights {
            assert!((w - 1.0 / 3.0).abs() < 0.02);
        }
        // Final L equals the model's mean log-likelihood at the penultimate parameters' update ≤ final.
        let ll = fit.gmm.mean_log_likelihood(&x).unwrap();
        assert!(ll >= *fit.lower_bounds.last().unwrap() - 1e-9);
    }
}

#[test]
fn em_on_noisy_data_is_monotone_with_many_components() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let x = DMatrix::from_fn(400, 3, |i, j| {
        if j == 0 {
            i as f64 / 399.0
        } else {
            (6.0 * i as f64 / 399.0 + j as f64).sin() + 0.05 * rng.random_range(-1.0..1.0)
        }
    });
    // Pure EM (reg_covar = 0): monotone up to round-off.
    let fit = fit_gmm(
        &x,
        &GmmFitConfig { n_components: 7, tol: 1e-10, max_iter: 60, reg_covar: 0.0, ..Default::default() },
    )
    .unwrap();
    assert!(fit.lower_bounds.len() > 5);
    for w in fit.lower_bounds.windows(2) {
        assert!(w[1] >= w[0] - 1e-12 * w[0].abs().max(1.0), "L decreased {} → {}", w[0], w[1]);
    }
    // With reg_covar the M-step is a regularised maximiser: L may dip by O(reg_covar) only.
    let fit = fit_gmm(&x, &GmmFitConfig { n_components: 7, tol: 1e-10, max_iter: 60, ..Default::default() })
        .unwrap();
    for w in fit.lower_bounds.windows(2) {
        assert!(w[1] >= w[0] - 1e-5 * w[0].abs().max(1.0), "L decreased {} → {}", w[0], w[1]);
    }
    assert!(
        fit.lower_bounds.last().unwrap() > &fit.lower_bounds[0],
        "EM did not improve on the k-means initialisation"
    );
}

// ------------------------------------------------- kernel formulas vs weight space

/// A kernel with an explicit finite feature map: B Gaussian bumps, `k(s,t) = φ(s)ᵀφ(t)`.
#[derive(Debug)]
struct FeatureKernel {
    centers: Vec<f64>,
    width: f64,
}

impl FeatureKernel {
    fn phi(&self, s: f64) -> DVector<f64> {
        DVector::from_iterator(
            self.centers.len(),
            self.centers.iter().map(|c| (-(s - c).powi(2) / (2.0 * self.width * self.width)).exp() + 0.1 * s),
        )
    }
    /// Θ(s) = blockdiag(φ(s), …, φ(s)) ∈ ℝ^{BO×O}.
    fn theta(&self, s: f64, o: usize) -> DMatrix<f64> {
        let p = self.phi(s);
        let b = p.len();
        let mut t = DMatrix::zeros(b * o, o);
        for d in 0..o {
            t.view_mut((d * b, d), (b, 1)).copy_from(&p);
        }
        t
    }
}

impl Kernel for FeatureKernel {
    fn eval(&self, s: f64, t: f64) -> f64 {
        self.phi(s).dot(&self.phi(t))
    }
}

struct WsProblem {
    s: Vec<f64>,
    mu: DMatrix<f64>,
    sigma: Vec<DMatrix<f64>>,
    cons: Vec<PointConstraint>,
    s_hat: Vec<f64>,
    zeta: DMatrix<f64>,
}

fn ws_problem(o: usize, with_constraints: bool) -> WsProblem {
    let n = 12;
    let r = reference(n, o, 2);
    let s: Vec<f64> = r.s.clone();
    let mut cons = Vec::new();
    if with_constraints {
        for i in [2usize, 3, 4, 8, 9] {
            let mut g = vec![0.0; o];
            g[0] = -1.0;
            cons.push(PointConstraint { point: i, g: g.clone(), c: -0.05 }); // x ≤ 0.05
            g[0] = 1.0;
            cons.push(PointConstraint { point: i, g: g.clone(), c: -0.3 }); // x ≥ −0.3 (box pair)
            let mut g2 = vec![0.0; o];
            g2[0] = 1.0;
            g2[1] = 1.0;
            cons.push(PointConstraint { point: i, g: g2, c: 0.1 });
        }
    }
    let zeta = DMatrix::from_fn(2, o, |h, d| if (h + d) % 2 == 0 { 0.8 } else { -0.6 });
    WsProblem { s, mu: r.mu, sigma: r.sigma, cons, s_hat: vec![0.35, 0.7], zeta }
}

/// Direct weight-space solution: min ½ data + ½ρ‖w − κ ŵ‖² (+ constraints) by clarabel; returns
/// outputs at `query`, the Hessian `H`, the linear term `f` and the constraint rows `C`, `c`.
#[allow(clippy::type_complexity)]
fn weight_space(
    kern: &FeatureKernel,
    p: &WsProblem,
    params: KmpParams,
    query: &[f64],
) -> (DMatrix<f64>, DMatrix<f64>, DVector<f64>, DMatrix<f64>, DVector<f64>) {
    let o = p.mu.ncols();
    let bo = kern.centers.len() * o;
    let gamma = params.lambda + params.beta;
    // ŵ = Φ̂ K̲^{-1} ζ̂.
    let h = p.s_hat.len();
    let mut phi_hat = DMatrix::zeros(bo, h * o);
    for (k, &sh) in p.s_hat.iter().enumerate() {
        phi_hat.view_mut((0, k * o), (bo, o)).copy_from(&kern.theta(sh, o));
    }
    let kbar = phi_hat.transpose() * &phi_hat;
    let zst = DVector::from_iterator(
        h * o,
        (0..h).flat_map(|k| (0..o).map(move |d| (k, d))).map(|(k, d)| p.zeta[(k, d)]),
    );
    let w_hat = &phi_hat * kbar.clone().cholesky().unwrap().solve(&zst);
    let mut hm = DMatrix::zeros(bo, bo);
    let mut f = DVector::zeros(bo);
    for (i, &si) in p.s.iter().enumerate() {
        let th = kern.theta(si, o);
        let sinv = p.sigma[i].clone().try_inverse().unwrap();
        hm += &th * &sinv * th.transpose();
        f += &th * &sinv * p.mu.row(i).transpose();
    }
    match params.variant {
        NsVariant::Thesis => {
            hm += DMatrix::identity(bo, bo) * params.lambda;
            f += &w_hat * (params.lambda * params.beta / gamma);
        }
        NsVariant::Exact => {
            hm += DMatrix::identity(bo, bo) * gamma;
            f += &w_hat * params.beta;
        }
    }
    let m = p.cons.len();
    let mut cm = DMatrix::zeros(m, bo);
    let mut cv = DVector::zeros(m);
    for (j, pc) in p.cons.iter().enumerate() {
        let g = DVector::from_vec(pc.g.clone());
        cm.row_mut(j).copy_from(&(kern.theta(p.s[pc.point], o) * g).transpose());
        cv[j] = pc.c;
    }
    let w = if m == 0 {
        hm.clone().cholesky().unwrap().solve(&f)
    } else {
        let hs = (&hm + hm.transpose()) * 0.5;
        let mut colptr = vec![0];
        let mut rowval = vec![];
        let mut nz = vec![];
        for j in 0..bo {
            for i in 0..=j {
                rowval.push(i);
                nz.push(hs[(i, j)]);
            }
            colptr.push(rowval.len());
        }
        let pm = CscMatrix::new(bo, bo, colptr, rowval, nz);
        let rows: Vec<Vec<f64>> = (0..m).map(|j| (0..bo).map(|k| -cm[(j, k)]).collect()).collect();
        let mut colptr = vec![0];
        let mut rowval = vec![];
        let mut nz = vec![];
        for k in 0..bo {
            for (j, r) in rows.iter().enumerate() {
                if r[k] != 0.0 {
                    rowval.push(j);
                    nz.push(r[k]);
                }
            }
            colptr.push(rowval.len());
        }
        let am = CscMatrix::new(m, bo, colptr, rowval, nz);
        let q: Vec<f64> = f.iter().map(|v| -v).collect();
        let b: Vec<f64> = cv.iter().map(|v| -v).collect();
        let st = DefaultSettings {
            verbose: false,
            tol_gap_abs: 1e-12,
            tol_gap_rel: 1e-12,
            tol_feas: 1e-12,
            ..DefaultSettings::default()
        };
        let mut solver = DefaultSolver::new(&pm, &q, &am, &b, &[NonnegativeConeT(m)], st).unwrap();
        solver.solve();
        DVector::from_vec(solver.solution.x.clone())
    };
    let out = DMatrix::from_fn(query.len(), o, |qi, d| (kern.theta(query[qi], o).transpose() * &w)[d]);
    (out, hm, f, cm, cv)
}

fn check_against_weight_space(variant: NsVariant, with_constraints: bool, beta: f64) {
    let o = 2;
    let kern = FeatureKernel { centers: (0..7).map(|i| i as f64 / 6.0).collect(), width: 0.2 };
    let p = ws_problem(o, with_constraints);
    let params = KmpParams { lambda: 0.5, beta, variant };
    let prob = LcNsKmp::new(
        &kern,
        &p.s,
        &p.mu,
        &p.sigma,
        None,
        &p.cons,
        NullSpace::Projector(p.s_hat.clone()),
        params,
    )
    .unwrap();
    let sol = prob.solve(&p.zeta, QpSolverKind::ActiveSet, &QpSettings::default()).unwrap();
    let query: Vec<f64> = (0..25).map(|i| i as f64 / 24.0).collect();
    let kernel_out = prob.predict(&query, &sol);
    let (ws_out, hm, f, cm, cv) = weight_space(&kern, &p, params, &query);
    let d = (&kernel_out - &ws_out).amax();
    assert!(
        d < 1e-6 * (1.0 + ws_out.amax()),
        "{variant:?} constraints={with_constraints} β={beta}: kernel vs weight space differ by {d:e}"
    );
    // Primal KKT with the kernel α: w = H^{-1}(f + Cᵀα) reproduces the kernel output, is feasible,
    // and complementary.
    let w = hm.clone().cholesky().unwrap().solve(&(&f + cm.transpose() * &sol.alpha));
    let out_w = DMatrix::from_fn(query.len(), o, |qi, dd| (kern.theta(query[qi], o).transpose() * &w)[dd]);
    assert!((&out_w - &kernel_out).amax() < 1e-7, "w(α) output differs");
    if with_constraints {
        let slack = &cm * &w - &cv;
        assert!(slack.min() > -1e-8, "primal infeasible {:e}", slack.min());
        assert!(sol.alpha.min() >= 0.0);
        let comp = slack.component_mul(&sol.alpha).amax();
        assert!(comp < 1e-8, "complementarity {comp:e}");
        assert!(sol.alpha.amax() > 0.0, "the test must activate constraints");
    }
}

#[test]
fn kmp_equals_weight_space() {
    check_against_weight_space(NsVariant::Thesis, false, 0.0);
}

#[test]
fn lc_kmp_equals_weight_space() {
    check_against_weight_space(NsVariant::Thesis, true, 0.0);
}

#[test]
fn ns_kmp_thesis_equals_weight_space() {
    check_against_weight_space(NsVariant::Thesis, false, 2.0);
}

#[test]
fn ns_kmp_exact_equals_weight_space() {
    check_against_weight_space(NsVariant::Exact, false, 2.0);
}

#[test]
fn lc_ns_kmp_both_variants_equal_weight_space() {
    check_against_weight_space(NsVariant::Thesis, true, 2.0);
    check_against_weight_space(NsVariant::Exact, true, 2.0);
}

#[test]
fn receding_with_feature_kernel_equals_weight_space_on_full_window() {
    // n = 1 with h = N − 1 is the plain full-trajectory problem with ŝ = s_1.
    let o = 2;
    let kern = FeatureKernel { centers: (0..7).map(|i| i as f64 / 6.0).collect(), width: 0.2 };
    let mut p = ws_problem(o, true);
    p.s_hat = vec![p.s[0]];
    p.zeta = DMatrix::from_row_slice(1, o, &[0.9, -0.4]);
    let n = p.s.len();
    let per: Vec<Option<(DMatrix<f64>, DVector<f64>)>> = (0..n)
        .map(|i| {
            let cs: Vec<&PointConstraint> = p.cons.iter().filter(|c| c.point == i).collect();
            if cs.is_empty() {
                None
            } else {
                Some((
                    DMatrix::from_fn(cs.len(), o, |f, d| cs[f].g[d]),
                    DVector::from_iterator(cs.len(), cs.iter().map(|c| c.c)),
                ))
            }
        })
        .collect();
    let reference = Reference::new(Some(p.s.clone()), p.mu.clone(), p.sigma.clone()).unwrap();
    for variant in [NsVariant::Thesis, NsVariant::Exact] {
        let mut cfg = RecedingConfig::new(
            reference.clone(),
            Arc::new(FeatureKernel { centers: kern.centers.clone(), width: 0.2 }),
            0.5,
            2.0,
            n - 1,
        );
        cfg.constraints = ConstraintSet::per_step(o, per.clone()).unwrap();
        cfg.ns_variant = variant;
        let mut rh = RecedingHorizon::new(cfg).unwrap();
        let mut out = vec![0.0; o];
        rh.step(1, &[0.9, -0.4], &mut out).unwrap();
        let (ws, ..) = weight_space(&kern, &p, KmpParams { lambda: 0.5, beta: 2.0, variant }, &[p.s[0]]);
        for d in 0..o {
            assert!((ws[(0, d)] - out[d]).abs() < 1e-6, "{variant:?}: receding {out:?} vs weight space {ws}");
        }
    }
}

// ------------------------------------------------- KMP properties

#[test]
fn kmp_interpolates_with_small_sigma_and_shrinks_to_zero_with_large() {
    let n = 30;
    let r = reference(n, 2, 1);
    let k = Rbf::new(0.1, 1.0).unwrap();
    let small: Vec<DMatrix<f64>> = r.sigma.iter().map(|s| s * 1e-8).collect();
    let out = kmp_mean(&k, &r.s, &r.mu, &small, 1.0, &r.s).unwrap();
    assert!((&out - &r.mu).amax() < 1e-4, "no interpolation: {:e}", (&out - &r.mu).amax());
    let large: Vec<DMatrix<f64>> = r.sigma.iter().map(|s| s * 1e8).collect();
    let out = kmp_mean(&k, &r.s, &r.mu, &large, 1.0, &r.s).unwrap();
    assert!(out.amax() < 1e-3 * r.mu.amax(), "not shrunk to zero: {}", out.amax());
}

#[test]
fn zero_zeta_without_constraints_and_full_window_is_plain_kmp() {
    let n = 40;
    let r = reference(n, 2, 3);
    let k = Rbf::new(0.1, 1.0).unwrap();
    let mut rh = RecedingHorizon::new(config(r.clone(), 20.0, 5.0, n - 1)).unwrap();
    let full = kmp_mean(&k, &r.s, &r.mu, &r.sigma, 20.0, &r.s).unwrap();
    let mut out = vec![0.0; 2];
    rh.step(1, &[0.0, 0.0], &mut out).unwrap();
    for d in 0..2 {
        assert!((out[d] - full[(0, d)]).abs() < 1e-10);
    }
    // Every step n with ζ = 0: the window KMP at s_n.
    let mut rh = RecedingHorizon::new(config(r.clone(), 20.0, 5.0, 7)).unwrap();
    for step in 1..=n {
        rh.step(step, &[0.0, 0.0], &mut out).unwrap();
        let (a, e) = rh.window(step);
        let w = kmp_mean(
            &k,
            &r.s[a - 1..e],
            &r.mu.rows(a - 1, e - a + 1).into_owned(),
            &r.sigma[a - 1..e],
            20.0,
            &[r.s[step - 1]],
        )
        .unwrap();
        for d in 0..2 {
            assert!((out[d] - w[(0, d)]).abs() < 1e-10, "step {step}");
        }
    }
}

#[test]
fn beta_to_zero_removes_tau3() {
    let n = 40;
    let o = 2;
    let cons = box_halfplane(n, o, 0.22, true);
    let make = |beta: f64| {
        let mut cfg = config(reference(n, o, 6), 20.0, beta, 6);
        cfg.constraints = cons.clone();
        RecedingHorizon::new(cfg).unwrap()
    };
    let mut rh0 = make(0.0);
    let mut rh_small = make(1e-9);
    let mut rh_big = make(10.0);
    let null = rh0.null_trajectory().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (mut o0, mut o1, mut o2) = (vec![0.0; o], vec![0.0; o], vec![0.0; o]);
    let mut moved = 0.0f64;
    for step in 1..=n {
        let z = rand_zeta(&mut rng, o);
        rh0.step(step, &z, &mut o0).unwrap();
        rh_small.step(step, &z, &mut o1).unwrap();
        rh_big.step(step, &z, &mut o2).unwrap();
        // β = 0: the LC-KMP output, independent of ζ.
        for d in 0..o {
            assert!((o0[d] - null[(step - 1, d)]).abs() < 1e-9, "step {step}: β = 0 output depends on ζ");
            assert!((o1[d] - o0[d]).abs() < 1e-8, "β → 0 does not converge");
            moved = moved.max((o2[d] - o0[d]).abs());
        }
        assert!(rh0.exploration_bound(step).singular_values.amax() == 0.0);
    }
    assert!(moved > 1e-3, "β = 10 should move the output ({moved})");
}

fn growing_variance_reference(n: usize) -> Reference {
    let s = reference::linspace01(n);
    let mu = DMatrix::from_fn(n, 2, |i, d| (s[i] + d as f64).sin());
    let sigma = (0..n).map(|i| DMatrix::identity(2, 2) * (1e-5 * (1e4f64).powf(s[i]))).collect();
    Reference::new(Some(s), mu, sigma).unwrap()
}

#[test]
fn zeta_moves_output_more_where_covariance_is_larger() {
    let n = 60;
    let (lambda, beta) = (20.0, 5.0);
    let r = growing_variance_reference(n);
    // h = 0: the closed form (β/γ) λΣ̂ (k₀ I + λΣ̂)^{-1} of §7.
    let rh = RecedingHorizon::new(config(r.clone(), lambda, beta, 0)).unwrap();
    let mut prev = 0.0;
    for step in 1..=n {
        let b = rh.exploration_bound(step);
        let sig = r.sigma[step - 1][(0, 0)];
        let closed = beta / (lambda + beta) * lambda * sig / (1.0 + lambda * sig);
        assert!(
            (b.singular_values[0] - closed).abs() < 1e-12,
            "step {step}: {} vs {closed}",
            b.singular_values[0]
        );
        assert!(b.singular_values[0] > prev, "not monotone in the variance");
        prev = b.singular_values[0];
    }
    // Wider windows: same shape in kind.
    let mut rh = RecedingHorizon::new(config(r.clone(), lambda, beta, 10)).unwrap();
    let mut out = vec![0.0; 2];
    let disp: Vec<f64> = (1..=n)
        .map(|step| {
            rh.step(step, &[1.0, 0.0], &mut out).unwrap();
            (out[0] - rh.null_trajectory()[(step - 1, 0)]).abs()
        })
        .collect();
    let early: f64 = disp[..15].iter().sum::<f64>() / 15.0;
    let late: f64 = disp[n - 25..n - 10].iter().sum::<f64>() / 15.0;
    assert!(late > 10.0 * early, "late displacement {late} vs early {early}");
}

// ------------------------------------------------- EU-KGRL identities

fn eu_cfg(method: Method, t_s: usize, n: usize, o: usize, h: usize) -> RecedingConfig {
    let mut cfg = config(reference(n, o, 13), 30.0, 10.0, h);
    cfg.method = method;
    cfg.constraints = box_halfplane(n, o, 0.22, o == 2);
    let mut se = DMatrix::identity(o, o) * 1e-3;
    se[(0, 0)] = 4e-3;
    cfg.eu = Some(EuConfig { t_s, c_mod: 40.0, sigma_e: SigmaE::Constant(se), mode: EuMode::Replace });
    cfg
}

fn rollout(rh: &mut RecedingHorizon, steps: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let o = rh.o();
    let mut out = vec![0.0; o];
    rh.reset();
    (1..=steps)
        .map(|step| {
            let z = rand_zeta(&mut rng, o);
            rh.step(step, &z, &mut out).unwrap();
            out.clone()
        })
        .collect()
}

#[test]
fn eu_kgrl_with_ts_n_is_bit_identical_to_kgrl() {
    let (n, o, h) = (50, 2, 8);
    let mut kgrl = RecedingHorizon::new(eu_cfg(Method::Kgrl, n, n, o, h)).unwrap();
    let a = rollout(&mut kgrl, n + 5, 4);
    for method in [Method::EuKgrl, Method::EuKgrlCorrected] {
        let mut eu = RecedingHorizon::new(eu_cfg(method, n, n, o, h)).unwrap();
        let b = rollout(&mut eu, n + 5, 4);
        assert_eq!(a, b, "{method:?} with t_s = N differs from KGRL");
        assert_eq!(kgrl.null_trajectory(), eu.null_trajectory());
    }
}

#[test]
fn eu_kgrl_steps_whose_windows_end_before_ts_are_unchanged() {
    let (n, o, h, t_s) = (50, 2, 8, 30);
    let mut kgrl = RecedingHorizon::new(eu_cfg(Method::Kgrl, t_s, n, o, h)).unwrap();
    let a = rollout(&mut kgrl, n, 8);
    for method in [Method::EuKgrl, Method::EuKgrlCorrected] {
        let mut eu = RecedingHorizon::new(eu_cfg(method, t_s, n, o, h)).unwrap();
        let b = rollout(&mut eu, n, 8);
        for step in 1..=n {
            let (_, e) = eu.window(step);
            if e <= t_s {
                assert_eq!(a[step - 1], b[step - 1], "{method:?} step {step} changed");
            }
        }
        let later = (t_s..n).map(|k| (a[k][0] - b[k][0]).abs()).fold(0.0, f64::max);
        assert!(later > 1e-6, "{method:?}: Σ' had no effect after t_s");
    }
}

#[test]
fn corrected_null_trajectory_equals_kgrl_and_uncorrected_moves() {
    let (n, o, h, t_s) = (60, 2, 10, 20);
    let kgrl = RecedingHorizon::new(eu_cfg(Method::Kgrl, t_s, n, o, h)).unwrap();
    let corr = RecedingHorizon::new(eu_cfg(Method::EuKgrlCorrected, t_s, n, o, h)).unwrap();
    let eu = RecedingHorizon::new(eu_cfg(Method::EuKgrl, t_s, n, o, h)).unwrap();
    assert_eq!(kgrl.null_trajectory(), corr.null_trajectory());
    let shift = (kgrl.null_trajectory() - eu.null_trajectory()).amax();
    assert!(shift > 1e-3, "EU-KGRL without correction should shift the null trajectory ({shift})");
    // The corrected variant explores with the modified covariance: larger bound after t_s.
    let b_k = kgrl.exploration_bound(n - 15).singular_values[0];
    let b_c = corr.exploration_bound(n - 15).singular_values[0];
    assert!(b_c > 2.0 * b_k, "{b_c} vs {b_k}");
}

#[test]
fn time_dependent_sigma_e_forms_agree_and_live_update_rebuilds() {
    let (n, o, h, t_s) = (40, 2, 6, 15);
    let se = DMatrix::from_row_slice(2, 2, &[4e-3, 1e-3, 1e-3, 2e-3]);
    let base = eu_cfg(Method::EuKgrl, t_s, n, o, h);
    let mk = |s: SigmaE| {
        let mut c = base.clone();
        c.eu.as_mut().unwrap().sigma_e = s;
        RecedingHorizon::new(c).unwrap()
    };
    let a = mk(SigmaE::Constant(se.clone()));
    let b = mk(SigmaE::PerStep(vec![se.clone(); n]));
    let se2 = se.clone();
    let c = mk(SigmaE::Function(Arc::new(move |_| se2.clone())));
    assert_eq!(a.null_trajectory(), b.null_trajectory());
    assert_eq!(a.null_trajectory(), c.null_trajectory());
    // A genuinely time-dependent Σ_E(n) changes the result, and set_sigma_e reproduces a fresh build.
    let f = |k: usize| DMatrix::identity(2, 2) * (1e-3 * (1.0 + k as f64 / 10.0));
    let fresh = mk(SigmaE::Function(Arc::new(f)));
    assert!((fresh.null_trajectory() - a.null_trajectory()).amax() > 1e-6);
    let mut live = mk(SigmaE::Constant(se));
    live.set_sigma_e(SigmaE::Function(Arc::new(f))).unwrap();
    assert!((live.null_trajectory() - fresh.null_trajectory()).amax() < 1e-12);
    for step in [1, 10, 20, 40] {
        assert!((live.exploration_bound(step).s - fresh.exploration_bound(step).s).amax() < 1e-14);
    }
}

#[test]
fn eu_add_mode_adds_to_the_gmr_covariance() {
    let (n, o) = (20, 2);
    let r = reference(n, o, 1);
    let se = DMatrix::identity(2, 2) * 1e-3;
    let eu = EuConfig { t_s: 5, c_mod: 3.0, sigma_e: SigmaE::Constant(se.clone()), mode: EuMode::Add };
    let s = eu::modified_sigma(&r.sigma, &eu).unwrap();
    assert_eq!(s[4], r.sigma[4]);
    assert!((&s[5] - (&r.sigma[5] + &se * 3.0)).amax() < 1e-15);
    let eu = EuConfig { mode: EuMode::Replace, ..eu };
    let s = eu::modified_sigma(&r.sigma, &eu).unwrap();
    assert!((&s[5] - &se * 3.0).amax() < 1e-15);
}

// ------------------------------------------------- solvers, residual, infeasibility

#[test]
fn clarabel_and_active_set_give_the_same_outputs() {
    for (o, method) in [
        (2usize, Method::Kgrl),
        (2, Method::EuKgrlCorrected),
        (2, Method::ResidualConstrained),
        (6, Method::Kgrl),
    ] {
        let n = 40;
        let mut cfg = eu_cfg(method, 20, n, o, 8);
        cfg.solver = QpSolverKind::ActiveSet;
        let mut a = RecedingHorizon::new(cfg.clone()).unwrap();
        cfg.solver = QpSolverKind::Clarabel;
        let mut c = RecedingHorizon::new(cfg).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(77);
        let (mut oa, mut oc) = (vec![0.0; o], vec![0.0; o]);
        let mut active = 0;
        for ep in 0..3 {
            a.reset();
            c.reset();
            for step in 1..=n {
                let z = rand_zeta(&mut rng, o);
                let ia = a.step(step, &z, &mut oa).unwrap();
                c.step(step, &z, &mut oc).unwrap();
                active += ia.active;
                let d = oa.iter().zip(&oc).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                assert!(d < 1e-7, "{method:?} O={o} ep {ep} step {step}: outputs differ by {d:e}");
            }
        }
        assert!(active > 0, "{method:?}: no active constraints, comparison vacuous");
    }
}

#[test]
fn residual_baseline_is_kmp_plus_zeta() {
    let n = 30;
    let o = 2;
    let mut cfg = config(reference(n, o, 2), 20.0, 5.0, 5);
    cfg.method = Method::Residual;
    cfg.constraints = box_halfplane(n, o, 0.22, true);
    let mut rh = RecedingHorizon::new(cfg).unwrap();
    let k = Rbf::new(0.1, 1.0).unwrap();
    let r = rh.config().reference.clone();
    let mut out = vec![0.0; o];
    for step in 1..=n {
        let z = [0.3 * (step as f64).sin(), -0.2];
        let info = rh.step(step, &z, &mut out).unwrap();
        assert_eq!(info.m, 0, "plain residual ignores constraints");
        let (a, e) = rh.window(step);
        let w = kmp_mean(
            &k,
            &r.s[a - 1..e],
            &r.mu.rows(a - 1, e - a + 1).into_owned(),
            &r.sigma[a - 1..e],
            20.0,
            &[r.s[step - 1]],
        )
        .unwrap();
        for d in 0..o {
            assert!((out[d] - (w[(0, d)] + z[d])).abs() < 1e-10);
        }
    }
}

#[test]
fn infeasible_constraints_are_a_named_error() {
    let n = 10;
    let o = 2;
    let g = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, -1.0, 0.0]);
    let c = DVector::from_vec(vec![0.5, 0.0]); // x ≥ 0.5 and x ≤ 0
    let mut cfg = config(reference(n, o, 1), 20.0, 5.0, 3);
    cfg.constraints = ConstraintSet::uniform(n, &g, &c, Some(&[4])).unwrap();
    match RecedingHorizon::new(cfg) {
        Err(PrimitiveError::InfeasibleConstraints(msg)) => assert!(msg.contains("index 4"), "{msg}"),
        other => panic!("expected InfeasibleConstraints, got {other:?}"),
    }
    // The active-set QP detects an unbounded dual directly as well.
    let p = vec![1.0, -1.0, -1.0, 1.0];
    let q = vec![-0.5, 0.0 - 0.1];
    let mut qp = qp::ActiveSetQp::new(2, QpSettings::default());
    let (mut a, mut s) = (vec![0.0; 2], vec![0.0; 2]);
    assert_eq!(qp.solve(&p, &q, &mut a, &mut s), Err(qp::QpFailure::Unbounded));
    assert!(matches!(qp::solve_clarabel(&p, &q, &QpSettings::default()), Err(qp::QpFailure::Unbounded)));
}

#[test]
fn active_set_solves_random_psd_qps_like_clarabel() {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    for trial in 0..200 {
        let m = rng.random_range(1..25);
        let r = rng.random_range(1..=m);
        let b = DMatrix::from_fn(m, r, |_, _| rng.random_range(-1.0..1.0));
        let p = &b * b.transpose(); // PSD, singular when r < m
        let x0 = DVector::from_fn(r, |_, _| rng.random_range(-1.0..1.0));
        // q in the range of P plus a nonnegative part keeps the QP bounded.
        let q: Vec<f64> = (&b * x0).iter().map(|v| v + rng.random_range(0.0..0.5)).collect();
        let mut qp = qp::ActiveSetQp::new(m, QpSettings::default());
        let (mut a, mut s) = (vec![0.0; m], vec![0.0; m]);
        let st = qp.solve(p.as_slice(), &q, &mut a, &mut s).unwrap();
        assert!(st.kkt <= 1e-8, "trial {trial}: kkt {:e}", st.kkt);
        let (ac, _) = qp::solve_clarabel(p.as_slice(), &q, &QpSettings::default()).unwrap();
        let obj = |x: &[f64]| {
            let xv = DVector::from_column_slice(x);
            0.5 * (xv.transpose() * &p * &xv)[0] + q.iter().zip(x).map(|(a, b)| a * b).sum::<f64>()
        };
        assert!(
            (obj(&a) - obj(&ac)).abs() < 1e-7 * (1.0 + obj(&ac).abs()),
            "trial {trial}: objectives {} vs {}",
            obj(&a),
            obj(&ac)
        );
        // Warm start from the solution: zero changes needed.
        let st2 = qp.solve(p.as_slice(), &q, &mut a, &mut s).unwrap();
        assert!(st2.kkt <= 1e-8);
    }
}

#[test]
fn kgrl_random_zeta_respects_both_sides_of_a_box_with_many_actives() {
    // Tight box around the null trajectory: both sides become active along the rollout.
    let n = 60;
    let o = 2;
    let r = reference(n, o, 3);
    let lo = r.mu.column(0).min() + 0.05;
    let hi = r.mu.column(0).max() - 0.05;
    let g = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, -1.0, 0.0]);
    let c = DVector::from_vec(vec![lo, -hi]);
    let mut cfg = config(r, 30.0, 10.0, 12);
    cfg.constraints = ConstraintSet::uniform(n, &g, &c, None).unwrap();
    let mut rh = RecedingHorizon::new(cfg).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut out = vec![0.0; o];
    let (mut low_hit, mut high_hit) = (false, false);
    for _ in 0..50 {
        rh.reset();
        for step in 1..=n {
            let z = rand_zeta(&mut rng, o);
            let info = rh.step(step, &z, &mut out).unwrap();
            assert!(info.max_violation.unwrap() <= 1e-8);
            assert!(
                out[0] >= lo - 1e-8 && out[0] <= hi + 1e-8,
                "step {step}: {} outside [{lo}, {hi}]",
                out[0]
            );
            // Window order: per index [x ≥ lo, −x ≥ −hi].
            low_hit |= rh.alpha().iter().step_by(2).any(|&a| a > 0.0);
            high_hit |= rh.alpha().iter().skip(1).step_by(2).any(|&a| a > 0.0);
        }
    }
    assert!(low_hit && high_hit, "both bounds should become active");
}

#[test]
fn step_rejects_bad_buffers_and_reuses_last_index() {
    let n = 10;
    let mut rh = RecedingHorizon::new(config(reference(n, 2, 1), 20.0, 5.0, 3)).unwrap();
    let mut out = vec![0.0; 2];
    assert!(matches!(rh.step(1, &[0.0], &mut out), Err(PrimitiveError::Dimension { what: "zeta", .. })));
    assert!(matches!(rh.step(0, &[0.0, 0.0], &mut out), Err(PrimitiveError::Dimension { .. })));
    let mut short = vec![0.0; 1];
    assert!(rh.step(1, &[0.0, 0.0], &mut short).is_err());
    let i = rh.step(n + 7, &[0.5, 0.5], &mut out).unwrap();
    assert_eq!(i.r, n);
    let mut out2 = vec![0.0; 2];
    rh.step(n, &[0.5, 0.5], &mut out2).unwrap();
    assert_eq!(out, out2);
    let _ = KmpSolution { zeta: DVector::zeros(0), alpha: DVector::zeros(0), qp: Default::default() };
}
