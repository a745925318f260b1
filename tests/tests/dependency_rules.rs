//! Crate-boundary rules from `cargo metadata`: the robot agent stays pure Rust (no libtorch,
//! OpenCV or ONNX Runtime anywhere in its dependency tree), and `protocol` stays light.

use std::collections::{BTreeSet, HashMap};
use std::process::Command;

use serde_json::Value;

fn metadata() -> Value {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1"])
        .current_dir(kgrl_tests::repo_root())
        .output()
        .expect("cargo metadata runs");
    assert!(out.status.success(), "cargo metadata: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("metadata is JSON")
}

/// Names of every package in the normal (non-dev, non-build) dependency closure of `root`.
fn closure(meta: &Value, root: &str) -> BTreeSet<String> {
    let packages: HashMap<&str, &str> = meta["packages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["id"].as_str().unwrap(), p["name"].as_str().unwrap()))
        .collect();
    let nodes: HashMap<&str, &Value> =
        meta["resolve"]["nodes"].as_array().unwrap().iter().map(|n| (n["id"].as_str().unwrap(), n)).collect();
    let root_id = packages.iter().find(|(_, &n)| n == root).map(|(&id, _)| id).expect("root package");
    let mut seen = BTreeSet::new();
    let mut stack = vec![root_id];
    let mut names = BTreeSet::new();
    while let Some(id) = stack.pop() {
        if !seen.insert(id) {
            continue;
        }
        names.insert(packages[id].to_string());
        for dep in nodes[id]["deps"].as_array().unwrap() {
            let normal = dep["dep_kinds"].as_array().unwrap().iter().any(|k| k["kind"].is_null());
            if normal {
                stack.push(dep["pkg"].as_str().unwrap());
            }
        }
    }
    names
}

#[test]
fn robot_agent_never_pulls_in_libtorch_opencv_or_onnx_runtime() {
    let meta = metadata();
    let deps = closure(&meta, "kgrl-robot-agent");
    assert!(deps.contains("nalgebra"), "sanity: the closure walk found the agent's own deps: {deps:?}");
    for banned in ["tch", "torch-sys", "opencv", "opencv-binding-generator", "ort", "ort-sys", "rerun"] {
        assert!(!deps.contains(banned), "robot-agent depends on {banned}");
    }
    // And the heavy crates really are in the workspace, so this test can fail.
    assert!(closure(&meta, "kgrl-learner").contains("tch"));
    assert!(closure(&meta, "kgrl-vision").contains("opencv"));
}

#[test]
fn protocol_has_no_heavy_dependencies() {
    let deps = closure(&metadata(), "kgrl-protocol");
    for banned in ["tch", "opencv", "ort", "zenoh", "tokio", "rerun", "nalgebra"] {
        assert!(!deps.contains(banned), "protocol depends on {banned}");
    }
}
