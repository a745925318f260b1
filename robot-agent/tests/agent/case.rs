//! Case files and the `robot-agent-tools primitive eval` CLI.

use kgrl_robot_agent::primitives::case::evaluate_case_str;
use kgrl_robot_agent::primitives::PrimitiveError;
use serde_json::{json, Value};

fn base(n: usize) -> Value {
    let mu: Vec<Vec<f64>> = (0..n)
        .map(|i| vec![0.3 * (3.0 * i as f64 / (n - 1) as f64).sin(), 0.1 * i as f64 / n as f64])
        .collect();
    let sigma: Vec<Vec<Vec<f64>>> = (0..n)
        .map(|i| {
            let v = 1e-4 + 1e-2 * i as f64 / n as f64;
            vec![vec![v, 0.0], vec![0.0, v]]
        })
        .collect();
    json!({
        "mode": "rollout",
        "reference": {"mu": mu, "sigma": sigma},
        "kernel": {"type": "rbf", "length_scale": 0.1, "amplitude": 1.0},
        "lambda": 30.0,
        "beta": 10.0,
        "h": 8,
        "constraints": {"G": [[1.0, 0.0], [-1.0, 0.0]], "c": [-0.2, -0.2]}
    })
}

fn key_of(e: PrimitiveError) -> String {
    match e {
        PrimitiveError::Invalid { key, .. } => key,
        other => panic!("expected an Invalid error, got {other:?}"),
    }
}

#[test]
fn rollout_case_keeps_constraints_and_reports_null_trajectory() {
    let n = 40;
    let mut c = base(n);
    let zeta: Vec<Vec<f64>> = (0..n + 5).map(|i| vec![if i % 2 == 0 { 1.0 } else { -1.0 }, 0.5]).collect();
    c["zeta"] = json!(zeta);
    let out = evaluate_case_str(&c.to_string()).unwrap();
    assert_eq!(out.method, "Kgrl");
    assert_eq!(out.trajectory.len(), n + 5);
    assert_eq!(out.null_trajectory.as_ref().unwrap().len(), n + 5);
    assert!(out.max_violation.unwrap() <= 1e-8);
    assert!(out.trajectory.iter().all(|p| p[0] <= 0.2 + 1e-8 && p[0] >= -0.2 - 1e-8));
    // Residual baseline without constraints violates them; the reported max_violation says so.
    c["residual"] = json!(true);
    c.as_object_mut().unwrap().remove("constraints");
    let out = evaluate_case_str(&c.to_string()).unwrap();
    assert_eq!(out.method, "Residual");
    assert!(out.max_violation.is_none());
    c["constraints"] = json!({"G": [[1.0, 0.0], [-1.0, 0.0]], "c": [-0.2, -0.2]});
    let out = evaluate_case_str(&c.to_string()).unwrap();
    assert_eq!(out.method, "ResidualConstrained");
    assert!(out.max_violation.unwrap() <= 1e-8);
}

#[test]
fn window_case_matches_rollout_first_step_and_eu_keys() {
    let n = 30;
    let mut c = base(n);
    c["mode"] = json!("window");
    c.as_object_mut().unwrap().remove("h"); // a rollout key
    c["window"] = json!({"start": 1, "length": 8});
    c["zeta"] = json!([[1.0, -1.0]]);
    let w = evaluate_case_str(&c.to_string()).unwrap();
    assert_eq!(w.window, Some([1, 9]));
    assert_eq!(w.trajectory.len(), 9);
    assert!(w.max_violation.unwrap() <= 1e-8);
    let mut r = base(n);
    r["zeta"] = json!([[1.0, -1.0]]);
    let ro = evaluate_case_str(&r.to_string()).unwrap();
    for d in 0..2 {
        assert!((w.trajectory[0][d] - ro.trajectory[0][d]).abs() < 1e-7);
    }
    // EU with per-step Sigma_E and correction.
    let se: Vec<Vec<Vec<f64>>> = (0..n).map(|_| vec![vec![1e-3, 0.0], vec![0.0, 1e-3]]).collect();
    r["eu"] = json!({"t_s": 10, "C_mod": 40.0, "Sigma_E": se, "null_trajectory_correction": true});
    let eu = evaluate_case_str(&r.to_string()).unwrap();
    assert_eq!(eu.method, "EuKgrlCorrected");
    r["eu"] = json!({"t_s": 10, "C_mod": 40.0, "Sigma_E": [[1e-3, 0.0], [0.0, 1e-3]], "mode": "add"});
    assert_eq!(evaluate_case_str(&r.to_string()).unwrap().method, "EuKgrl");
}

#[test]
fn gmm_and_demos_reference_sources() {
    let s: Vec<f64> = (0..20).map(|i| i as f64 / 19.0).collect();
    let c = json!({
        "mode": "window", "window": {"start": 3, "length": 5}, "lambda": 10.0, "beta": 1.0,
        "gmm": {"weights": [0.5, 0.5], "means": [[0.2, 0.0, 0.0], [0.8, 1.0, -1.0]],
                "covariances": [[[0.05, 0.01, 0.0], [0.01, 0.02, 0.0], [0.0, 0.0, 0.02]],
                                [[0.05, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.02]]]},
        "s": s
    });
    let out = evaluate_case_str(&c.to_string()).unwrap();
    assert_eq!(out.trajectory.len(), 6);
    assert!(out.max_violation.is_none());
    let demos: Vec<Vec<Vec<f64>>> = (0..3)
        .map(|k| {
            (0..30)
                .map(|i| {
                    let t = i as f64 / 29.0;
                    vec![t, (3.0 * t).sin() + 0.01 * k as f64, t * t]
                })
                .collect()
        })
        .collect();
    let c = json!({"mode": "rollout", "h": 5, "lambda": 10.0, "beta": 1.0, "demos": demos,
                   "gmm_fit": {"n_components": 3, "seed": 4}});
    let out = evaluate_case_str(&c.to_string()).unwrap();
    assert_eq!(out.trajectory.len(), 30);
}

#[test]
fn bad_cases_name_the_key() {
    let n = 10;
    let mut c = base(n);
    c.as_object_mut().unwrap().remove("lambda");
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "lambda");
    let mut c = base(n);
    c["lamda"] = json!(1.0);
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "lamda");
    let mut c = base(n);
    c["mode"] = json!("windowed");
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "mode");
    let mut c = base(n);
    c["reference"]["mu"][3] = json!([0.0]);
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "reference.mu");
    let mut c = base(n);
    c["reference"]["sigma"][2] = json!([[1.0, 0.0]]);
    assert!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()).starts_with("reference.sigma"));
    let mut c = base(n);
    c["constraints"] = json!({"G": [[1.0, 0.0, 0.0]], "c": [0.0]});
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "constraints.G");
    let mut c = base(n);
    c["constraints"] = json!({"G": [[1.0, 0.0]], "c": [0.0], "steps": [0]});
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "constraints.steps");
    let mut c = base(n);
    c["eu"] = json!({"t_s": 3, "C_mod": 1.0, "Sigma_E": [[1.0]]});
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "eu.Sigma_E");
    let mut c = base(n);
    c["kernel"] = json!({"type": "matern"});
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "kernel.type");
    let mut c = base(n);
    c["kernel"] = json!({"length_scale": -1.0});
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "kernel.length_scale");
    let mut c = base(n);
    c["mode"] = json!("window");
    c.as_object_mut().unwrap().remove("h"); // a rollout key
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "window");
    let mut c = base(n);
    c["ns_variant"] = json!("gamma");
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "ns_variant");
    let mut c = base(n);
    c["lambda"] = json!("ten");
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "lambda");
    let mut c = base(n);
    c["zeta"] = json!([[1.0, 2.0, 3.0]]);
    assert_eq!(key_of(evaluate_case_str(&c.to_string()).unwrap_err()), "zeta");
    // Infeasible constraints: a named error.
    let mut c = base(n);
    c["constraints"] = json!({"G": [[1.0, 0.0], [-1.0, 0.0]], "c": [0.5, 0.0], "steps": [3]});
    assert!(matches!(evaluate_case_str(&c.to_string()), Err(PrimitiveError::InfeasibleConstraints(_))));
    assert!(matches!(evaluate_case_str("{not json"), Err(PrimitiveError::Invalid { .. })));
}

/// A rollout's horizon comes from `window.length` (the documented way), equals the same number
/// given as `h`, and keys a mode does not use are refused by name instead of being ignored.
#[test]
fn rollout_horizon_is_window_length_and_foreign_keys_are_refused() {
    let n = 30;
    let mut with_h = base(n);
    with_h["h"] = json!(4);
    let mut with_window = base(n);
    with_window.as_object_mut().unwrap().remove("h");
    with_window["window"] = json!({"start": 1, "length": 4});
    let (a, b) = (
        evaluate_case_str(&with_h.to_string()).unwrap(),
        evaluate_case_str(&with_window.to_string()).unwrap(),
    );
    assert_eq!(a, b, "window.length 4 is the horizon h = 4");
    // And the horizon matters, so the comparison above could fail: a longer one sees further.
    let mut longer = with_window.clone();
    longer["window"] = json!({"start": 1, "length": 12});
    assert_ne!(evaluate_case_str(&longer.to_string()).unwrap().trajectory, b.trajectory);

    let mut both = with_window.clone();
    both["h"] = json!(5);
    let e = evaluate_case_str(&both.to_string()).unwrap_err();
    assert_eq!(key_of(e), "h");
    let mut late = with_window.clone();
    late["window"] = json!({"start": 3, "length": 4});
    assert_eq!(key_of(evaluate_case_str(&late.to_string()).unwrap_err()), "window.start");
    let mut zeta_at = base(n);
    zeta_at["zeta_at"] = json!([1]);
    assert_eq!(key_of(evaluate_case_str(&zeta_at.to_string()).unwrap_err()), "zeta_at");
    let mut window_mode_h = base(n);
    window_mode_h["mode"] = json!("window");
    window_mode_h["window"] = json!({"start": 1, "length": 5});
    let e = evaluate_case_str(&window_mode_h.to_string()).unwrap_err();
    assert!(e.to_string().contains("not used in window mode"), "{e}");
    assert_eq!(key_of(e), "h");
}
