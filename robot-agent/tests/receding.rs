//! Receding-horizon evaluator vs. the direct formulas (method.md §10, §16).

mod common;

use common::*;
use kgrl_robot_agent::primitives::*;
use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).fold(0.0, |m, (x, y)| f64::max(m, (x - y).abs()))
}

#[test]
fn fast_step_equals_direct_window_formulas_all_methods() {
    let n = 40;
    for o in [2usize, 6] {
        for method in [
            Method::Kgrl,
            Method::EuKgrl,
            Method::EuKgrlCorrected,
            Method::ResidualConstrained,
            Method::Residual,
        ] {
            for variant in [NsVariant::Thesis, NsVariant::Exact] {
                let reference = reference(n, o, 7);
                let mut cfg = config(reference, 20.0, 5.0, 6);
                cfg.ns_variant = variant;
                cfg.method = method;
                cfg.constraints = box_halfplane(n, o, 0.25, o == 2);
                let mut se = DMatrix::identity(o, o) * 1e-3;
                se[(0, 0)] = 4e-3;
                cfg.eu = Some(EuConfig {
                    t_s: 22,
                    c_mod: 10.0,
                    sigma_e: SigmaE::Constant(se),
                    mode: EuMode::Replace,
                });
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
                    assert!(max_abs_diff(t.q0, slow.q0.as_slice()) < 1e-9);
                    let pd = max_abs_diff(t.p, slow.p.as_slice());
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
