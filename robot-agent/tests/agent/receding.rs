//! Receding-horizon evaluator vs. the direct formulas (method.md §10, §16).

use crate::common;

use common::*;
use kgrl_robot_agent::primitives::*;
use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Every policy-in-the-loop variant.
const METHODS: [Method; 5] =
    [Method::Kgrl, Method::EuKgrl, Method::EuKgrlCorrected, Method::ResidualConstrained, Method::Residual];

/// EU-KGRL with a constant `Σ_E`, `C_mod = 10`, from `t_s` on.
fn eu(sigma_e: DMatrix<f64>, t_s: usize) -> Option<EuConfig> {
    Some(EuConfig { t_s, c_mod: 10.0, sigma_e: SigmaE::Constant(sigma_e), mode: EuMode::Replace })
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).fold(0.0, |m, (x, y)| f64::max(m, (x - y).abs()))
}

#[test]
fn fast_step_equals_direct_window_formulas_all_methods() {
    let n = 40;
    for o in [2usize, 6] {
        for method in METHODS {
            for variant in [NsVariant::Thesis, NsVariant::Exact] {
                let reference = reference(n, o, 7);
                let mut cfg = config(reference, 20.0, 5.0, 6);
                cfg.ns_variant = variant;
                cfg.method = method;
                cfg.constraints = box_halfplane(n, o, 0.25, o == 2);
                let mut se = DMatrix::identity(o, o) * 1e-3;
                se[(0, 0)] = 4e-3;
                cfg.eu = eu(se, 22);
                let mut rh = RecedingHorizon::new(cfg).unwrap();
                let kernel = Rbf::new(0.1, 1.0).unwrap();
                let mut rng = ChaCha8Rng::seed_from_u64(3);
                let mut out = vec![0.0; o];
                for step in 1..=n + 3 {
                    let z = rand_zeta(&mut rng, o);
                    let info = rh.step(step, &z, &mut out).unwrap();
                    let slow = slow_window(&rh, &kernel, step);
                    let zm = DMatrix::from_row_slice(1, o, &z);
                    let sol = slow.solve(&zm, QpSolverKind::Clarabel, &QpSettings::default()).unwrap();
                    let pred = slow.predict(&[rh.config().reference.s[info.r - 1]], &sol);
                    let d = max_abs_diff(pred.as_slice(), &out);
                    assert!(d < 1e-7, "{method:?} {variant:?} O={o} step {step}: fast {out:?} vs direct {pred} (diff {d:e})");
                    // Table pieces equal the direct matrices.
                    let t = rh.table(step);
                    assert!(max_abs_diff(&t.q0, slow.q0.as_slice()) < 1e-9);
                    let pd = max_abs_diff(&t.p, slow.p.as_slice());
                    assert!(pd < 1e-9 * (1.0 + slow.p.amax()), "P differs by {pd:e}");
                    let qd = (0..slow.m())
                        .flat_map(|j| (0..o).map(move |dd| (j, dd)))
                        .fold(0.0f64, |acc, (j, dd)| {
                            acc.max((t.q[j * o + dd] - slow.q_slope[(j, dd)]).abs())
                        });
                    assert!(qd < 1e-9, "Q differs by {qd:e}");
                    if let (Some(v1), Some(v2)) =
                        (info.max_violation, slow.max_violation(&slow.reference_output(&sol)))
                    {
                        assert!(v1 <= 1e-8 && v2 <= 1e-7, "violations {v1:e} {v2:e}");
                    }
                }
            }
        }
    }
}

/// issue 32 item 7: the faer precompute (shared directions, packed P̃) gives the reference
/// nalgebra path's tables and trajectories, for every method, both NS forms and a long window.
#[test]
fn faer_precompute_equals_the_nalgebra_reference_path() {
    let n = 60;
    for (o, h) in [(2usize, 6usize), (6, 6), (6, 25)] {
        for method in METHODS {
            for variant in [NsVariant::Thesis, NsVariant::Exact] {
                let mut cfg = config(reference(n, o, 11), 20.0, 5.0, h);
                cfg.ns_variant = variant;
                cfg.method = method;
                cfg.constraints = box_halfplane(n, o, 0.25, o == 2);
                let mut se = DMatrix::identity(o, o) * 1e-3;
                se[(0, 1)] = 5e-4;
                se[(1, 0)] = 5e-4;
                cfg.eu = eu(se, 30);
                cfg.precompute = Precompute::Nalgebra;
                let mut reference_path = RecedingHorizon::new(cfg.clone()).unwrap();
                cfg.precompute = Precompute::Faer;
                let mut fast = RecedingHorizon::new(cfg).unwrap();
                let label = format!("{method:?} {variant:?} O={o} h={h}");
                // Tables, expanded to one column per constraint.
                for step in [1, n / 2, n - h, n] {
                    let (a, b) = (reference_path.table(step), fast.table(step));
                    assert_eq!(a.window, b.window);
                    assert_eq!(a.directions, a.q0.len(), "{label}: the reference path shares nothing");
                    for (what, x, y) in [
                        ("b", &a.b, &b.b),
                        ("R", &a.r, &b.r),
                        ("S", &a.s, &b.s),
                        ("P", &a.p, &b.p),
                        ("q0", &a.q0, &b.q0),
                        ("Q", &a.q, &b.q),
                    ] {
                        let scale = x.iter().fold(1e-300f64, |m, v| m.max(v.abs()));
                        let d = max_abs_diff(x, y);
                        assert!(
                            d <= 1e-9 * scale,
                            "{label} step {step}: {what} differs by {d:e} (scale {scale:e})"
                        );
                    }
                }
                // Trajectories under the same ζ sequence.
                let mut rng = ChaCha8Rng::seed_from_u64(5);
                let (mut out_a, mut out_b) = (vec![0.0; o], vec![0.0; o]);
                let mut worst = 0.0f64;
                let mut scale = 1e-300f64;
                for step in 1..=n {
                    let z = rand_zeta(&mut rng, o);
                    reference_path.step(step, &z, &mut out_a).unwrap();
                    fast.step(step, &z, &mut out_b).unwrap();
                    worst = worst.max(max_abs_diff(&out_a, &out_b));
                    scale = out_a.iter().fold(scale, |m, v| m.max(v.abs()));
                }
                assert!(worst <= 1e-9 * scale, "{label}: trajectories differ by {worst:e} (scale {scale:e})");
            }
        }
    }
}

/// A box's opposite faces share one table column: 4 constraints per point give 2 directions
/// per point, the half-plane of the O = 2 case a third; the table shrinks accordingly.
#[test]
fn parallel_constraint_normals_share_one_table_column() {
    let n = 30;
    for (o, with_halfplane, per_point) in [(6usize, false, 2usize), (2, true, 3)] {
        let mut cfg = config(reference(n, o, 2), 20.0, 5.0, 8);
        cfg.constraints = box_halfplane(n, o, 0.25, with_halfplane);
        let fast = RecedingHorizon::new(cfg.clone()).unwrap();
        cfg.precompute = Precompute::Nalgebra;
        let full = RecedingHorizon::new(cfg).unwrap();
        let t = fast.table(1);
        assert_eq!(t.q0.len(), 9 * if with_halfplane { 5 } else { 4 });
        assert_eq!(t.directions, 9 * per_point, "O = {o}");
        assert!(
            fast.table_bytes() < full.table_bytes() / 2,
            "{} vs {}",
            fast.table_bytes(),
            full.table_bytes()
        );
    }
}
