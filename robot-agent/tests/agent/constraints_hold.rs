//! For ≥ 10⁵ random ζ ∈ [−1, 1]^O over whole rollouts every constraint holds at every window
//! point and at every executed point; with the constraints removed the same runs violate them
//! (method.md §16).

use crate::common;

use common::*;
use kgrl_robot_agent::primitives::*;
use nalgebra::DMatrix;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const TOL: f64 = 1e-8;

struct Tally {
    steps: usize,
    worst_window: f64,
    worst_exec: f64,
    active: usize,
}

fn rollouts(cfg: RecedingConfig, constraints: &ConstraintSet, episodes: usize, seed: u64) -> Tally {
    let mut rh = RecedingHorizon::new(cfg).unwrap();
    let n = rh.n_ref();
    let o = rh.o();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = vec![0.0; o];
    let mut t = Tally { steps: 0, worst_window: f64::NEG_INFINITY, worst_exec: f64::NEG_INFINITY, active: 0 };
    for _ in 0..episodes {
        rh.reset();
        for step in 1..=n + 10 {
            let z = rand_zeta(&mut rng, o);
            let info = rh.step(step, &z, &mut out).unwrap();
            t.steps += 1;
            if info.active > 0 {
                t.active += 1;
            }
            if let Some(v) = info.max_violation {
                t.worst_window = t.worst_window.max(v);
            }
            if let Some(v) = constraints.violation(info.r, &out) {
                t.worst_exec = t.worst_exec.max(v);
            }
        }
    }
    t
}

/// Window-point check by an independent computation: the direct formulas on the window with the
/// step's α give the outputs at all window points; every constraint must hold there.
fn window_points_direct(method: Method, o: usize) {
    let n = 50;
    let mut cfg = config(reference(n, o, 21), 30.0, 10.0, 8);
    cfg.method = method;
    cfg.constraints = box_halfplane(n, o, 0.22, o == 2);
    cfg.eu = Some(EuConfig {
        t_s: 25,
        c_mod: 20.0,
        sigma_e: SigmaE::Constant(DMatrix::identity(o, o) * 3e-3),
        mode: EuMode::Replace,
    });
    let mut rh = RecedingHorizon::new(cfg).unwrap();
    let kernel = Rbf::new(0.1, 1.0).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut out = vec![0.0; o];
    let mut checked = 0;
    for ep in 0..5 {
        rh.reset();
        for step in 1..=n {
            let z = rand_zeta(&mut rng, o);
            rh.step(step, &z, &mut out).unwrap();
            if (step + ep) % 3 != 0 {
                continue;
            }
            let slow = slow_window(&rh, &kernel, step);
            let sol = kgrl_robot_agent::primitives::kmp::KmpSolution {
                zeta: nalgebra::DVector::from_vec(z.clone()),
                alpha: nalgebra::DVector::from_vec(rh.alpha().to_vec()),
                qp: Default::default(),
            };
            let (a, e) = rh.window(step);
            let s_w: Vec<f64> = rh.config().reference.s[a - 1..e].to_vec();
            let traj = slow.predict(&s_w, &sol);
            let v = slow.max_violation(&traj);
            if let Some(v) = v {
                assert!(v <= 1e-7, "{method:?} O={o} step {step}: window violation {v:e}");
                checked += 1;
            }
            // The executed point is the window's first point.
            let d: f64 = (0..o).map(|k| (traj[(0, k)] - out[k]).abs()).fold(0.0, f64::max);
            assert!(d < 1e-7, "executed output differs from the direct window output by {d:e}");
        }
    }
    assert!(checked > 50);
}

#[test]
fn constraints_hold_for_random_zeta_o2_and_violated_without() {
    let n = 100;
    let o = 2;
    let cons = box_halfplane(n, o, 0.22, true);
    let mut total = 0;
    for method in [Method::Kgrl, Method::EuKgrl, Method::EuKgrlCorrected, Method::ResidualConstrained] {
        let mut cfg = config(reference(n, o, 4), 30.0, 10.0, 10);
        cfg.method = method;
        cfg.constraints = cons.clone();
        cfg.eu = Some(EuConfig {
            t_s: 50,
            c_mod: 20.0,
            sigma_e: SigmaE::Constant(DMatrix::identity(o, o) * 3e-3),
            mode: EuMode::Replace,
        });
        let t = rollouts(cfg.clone(), &cons, 300, 1);
        total += t.steps;
        assert!(t.worst_window <= TOL, "{method:?}: window violation {:e}", t.worst_window);
        assert!(t.worst_exec <= TOL, "{method:?}: executed violation {:e}", t.worst_exec);
        assert!(t.active > 100, "{method:?}: constraints were active in only {} steps", t.active);
        // Without constraints the same runs violate them.
        let mut free = cfg;
        free.constraints = ConstraintSet::none(n, o);
        if free.method == Method::ResidualConstrained {
            free.method = Method::Residual;
        }
        let t = rollouts(free, &cons, 300, 1);
        assert!(t.worst_exec > 1e-3, "{method:?}: unconstrained run never violates ({:e})", t.worst_exec);
    }
    assert!(total >= 100_000, "only {total} steps");
}

#[test]
fn constraints_hold_for_random_zeta_o6_xy_box() {
    // The ±2 cm XY box of §14.2 around a 6-D reference that leaves the box.
    let n = 80;
    let o = 6;
    let mut g = DMatrix::zeros(4, o);
    g[(0, 0)] = 1.0;
    g[(1, 0)] = -1.0;
    g[(2, 1)] = 1.0;
    g[(3, 1)] = -1.0;
    let c = nalgebra::DVector::from_element(4, -0.02);
    let cons = ConstraintSet::uniform(n, &g, &c, None).unwrap();
    let mut r = reference(n, o, 8);
    r.mu.column_mut(0).iter_mut().for_each(|v| *v *= 0.1);
    r.mu.column_mut(1).iter_mut().for_each(|v| *v *= 0.08);
    let mut cfg = config(r, 30.0, 10.0, 12);
    cfg.constraints = cons.clone();
    let t = rollouts(cfg.clone(), &cons, 250, 2);
    assert!(t.steps >= 20_000);
    assert!(
        t.worst_window <= TOL && t.worst_exec <= TOL,
        "violations {:e} {:e}",
        t.worst_window,
        t.worst_exec
    );
    assert!(t.active > 100);
    cfg.constraints = ConstraintSet::none(n, o);
    let t = rollouts(cfg, &cons, 50, 2);
    assert!(t.worst_exec > 1e-3);
}

#[test]
fn window_points_hold_by_direct_formulas() {
    for method in [Method::Kgrl, Method::EuKgrl, Method::EuKgrlCorrected, Method::ResidualConstrained] {
        window_points_direct(method, 2);
    }
    window_points_direct(Method::Kgrl, 6);
}

mod any_weights {
    //! The agent owns its bounds: for any weights message that passes validation (random
    //! architecture within the protocol's limits, random values up to ±f32::MAX, any action box,
    //! any version), what the policy makes of it is either refused by name or acts with
    //! ‖ζ‖∞ ≤ zeta_max ≤ 1 — and every constraint holds for that ζ.

    use super::*;
    use kgrl_protocol::{Activation, PolicyArchitecture, PolicyWeights, Validate};
    use kgrl_robot_agent::policy::{ActMode, PolicyError, PolicyLimits, PolicyMlp};
    use proptest::prelude::*;

    const O: usize = 2;
    const OBS: usize = 3;

    fn weights() -> impl Strategy<Value = PolicyWeights> {
        let value = prop_oneof![
            -2.0f32..2.0,
            prop::sample::select(vec![f32::MAX, -f32::MAX, 1e30, -1e30, 0.0, 1e-30]),
        ];
        (
            prop::collection::vec(1u32..24, 0..3),
            any::<bool>(),
            prop::collection::vec(value, 64),
            prop_oneof![Just((-1.0f32, 1.0f32)), (-30.0f32..0.0, 0.01f32..30.0)],
            prop_oneof![1u64..10, Just(1u64 << 40), Just(u64::MAX)],
        )
            .prop_map(|(hidden, relu, pool, (low, high), version)| {
                let act = if relu { Activation::Relu } else { Activation::Tanh };
                let mut arch = PolicyArchitecture::unit_range(OBS as u32, O as u32, &hidden, act);
                arch.action_low = vec![low; O];
                arch.action_high = vec![high; O];
                PolicyWeights::from_fn(version, 0, arch, |t, i| pool[(7 * t + i) % pool.len()])
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]
        #[test]
        fn any_valid_weights_act_inside_the_box_and_the_constraints(
            w in weights(),
            zeta_max in prop_oneof![Just(1.0f64), 0.05f64..1.0],
            obs in prop::collection::vec(-1e3f32..1e3, OBS),
            seed in any::<u64>(),
        ) {
            prop_assume!(w.validate().is_ok());
            let limits = PolicyLimits::new(zeta_max, None, PolicyLimits::DEFAULT_MAX_VERSION_JUMP).unwrap();
            let mut policy = PolicyMlp::with_limits(OBS, O, limits);
            let unit_box = w.architecture.action_low.iter().all(|&l| l == -1.0)
                && w.architecture.action_high.iter().all(|&h| h == 1.0);
            match policy.load(&w) {
                Err(PolicyError::ActionBox { .. }) => prop_assert!(!unit_box),
                Err(PolicyError::VersionJump { .. }) => prop_assert!(w.version > PolicyLimits::DEFAULT_MAX_VERSION_JUMP),
                Err(e) => prop_assert!(false, "refused for another reason: {e}"),
                Ok(()) => {
                    prop_assert!(unit_box && w.version <= PolicyLimits::DEFAULT_MAX_VERSION_JUMP);
                    let n = 30;
                    let mut cfg = config(reference(n, O, 5), 30.0, 10.0, 6);
                    let constraints = box_halfplane(n, O, 0.22, true);
                    cfg.constraints = constraints.clone();
                    let mut rh = RecedingHorizon::new(cfg).unwrap();
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    let (mut a, mut zeta, mut out) = ([0f32; O], [0f64; O], [0f64; O]);
                    for step in 1..=n {
                        let mode = if step % 2 == 0 { ActMode::Stochastic } else { ActMode::Deterministic };
                        policy.act(&obs, mode, &mut rng, &mut a);
                        policy.rescale(&mut a, &mut zeta);
                        prop_assert!(zeta.iter().all(|z| z.abs() <= zeta_max), "ζ = {zeta:?}");
                        prop_assert!(a.iter().all(|x| x.abs() <= 1.0), "stored action {a:?}");
                        let info = rh.step(step, &zeta, &mut out).unwrap();
                        prop_assert!(info.max_violation.unwrap_or(0.0) <= TOL);
                        if let Some(v) = constraints.violation(info.r, &out) {
                            prop_assert!(v <= TOL, "step {step}: violation {v}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn configured_hidden_widths_are_enforced_by_name() {
        let arch = PolicyArchitecture::unit_range(OBS as u32, O as u32, &[8, 8], Activation::Relu);
        let w = PolicyWeights::from_fn(1, 0, arch, |_, _| 0.1);
        let limits = PolicyLimits::new(1.0, Some(vec![256, 256]), 10).unwrap();
        let mut policy = PolicyMlp::with_limits(OBS, O, limits);
        let e = policy.load(&w).unwrap_err();
        assert!(matches!(&e, PolicyError::Hidden { found, .. } if found == &vec![8, 8]), "{e}");
        assert!(e.to_string().contains("[256, 256]"), "{e}");
        assert!(PolicyLimits::new(0.0, None, 1).is_err());
        assert!(PolicyLimits::new(1.5, None, 1).is_err());
        assert!(PolicyLimits::new(f64::NAN, None, 1).is_err());
        assert!(PolicyLimits::new(1.0, Some(vec![0]), 1).is_err());
        assert!(PolicyLimits::new(1.0, None, 0).is_err());
    }
}
