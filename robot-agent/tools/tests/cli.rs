//! `robot-agent-tools` as a user runs it.

use serde_json::{json, Value};
use std::process::Command;

fn tools() -> Command {
    Command::new(env!("CARGO_BIN_EXE_robot-agent-tools"))
}

/// A rollout case of `n` reference points on a straight line, constant covariance, one
/// half-plane constraint `x ≥ −0.2`.
fn base(n: usize) -> Value {
    let mu: Vec<[f64; 2]> = (0..n).map(|i| [0.01 * i as f64, 0.5]).collect();
    let sigma: Vec<[[f64; 2]; 2]> = vec![[[1e-3, 0.0], [0.0, 1e-3]]; n];
    json!({
        "mode": "rollout",
        "reference": {"mu": mu, "sigma": sigma},
        "kernel": {"type": "rbf", "length_scale": 0.2, "amplitude": 1.0},
        "lambda": 10.0,
        "beta": 5.0,
        "h": 6,
        "constraints": {"G": [[1.0, 0.0]], "c": [-0.2]}
    })
}

#[test]
fn cli_primitive_eval_writes_output_json() {
    let dir = tempfile::tempdir().unwrap();
    let case = dir.path().join("case.json");
    let out = dir.path().join("out.json");
    std::fs::write(&case, base(20).to_string()).unwrap();
    let st = tools()
        .args(["primitive", "eval", case.to_str().unwrap(), "-o", out.to_str().unwrap()])
        .status()
        .unwrap();
    assert!(st.success());
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["trajectory"].as_array().unwrap().len(), 20);
    assert!(v["max_violation"].as_f64().unwrap() <= 1e-8);
    // A bad case fails with a message naming the key.
    std::fs::write(&case, "{\"mode\": \"rollout\"}").unwrap();
    let o = tools().args(["primitive", "eval", case.to_str().unwrap()]).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("reference"), "{err}");
}

#[test]
fn the_scenes_geometry_is_json() {
    for (scene, key) in [("sim2d", "t_s"), ("insertion", "seat_depth")] {
        let o = tools().args([scene, "geometry"]).output().unwrap();
        assert!(o.status.success(), "{scene}: {}", String::from_utf8_lossy(&o.stderr));
        let v: Value = serde_json::from_slice(&o.stdout).unwrap();
        assert!(v[key].is_number(), "{scene} geometry has no number `{key}`: {v}");
    }
}
