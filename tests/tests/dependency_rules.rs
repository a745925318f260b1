//! Crate-boundary rules from `cargo metadata`: the launcher sits on top (no process crate depends
//! on it), the robot agent stays pure Rust and lean (no libtorch, OpenCV, ONNX Runtime, Rerun,
//! plotting, MCAP or progress bars anywhere in its dependency tree), and `protocol` stays light.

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

/// The crates of the running system's processes and the libraries below them.
const BELOW_THE_LAUNCHER: [&str; 9] = [
    "kgrl-protocol",
    "kgrl-session",
    "kgrl-log",
    "kgrl-robot-agent",
    "kgrl-learner",
    "kgrl-vision",
    "kgrl-viz",
    "kgrl-ros2",
    "kgrl-sim-arm",
];

#[test]
fn robot_agent_never_pulls_in_heavy_or_offline_crates() {
    let meta = metadata();
    let deps = closure(&meta, "kgrl-robot-agent");
    assert!(deps.contains("nalgebra"), "sanity: the closure walk found the agent's own deps: {deps:?}");
    assert!(deps.contains("kgrl-session"), "sanity: the agent joins the fleet through kgrl-session");
    for banned in [
        "tch",
        "torch-sys",
        "opencv",
        "opencv-binding-generator",
        "ort",
        "ort-sys",
        "rerun",
        "plotters",
        "mcap",
        "indicatif",
        "kgrl-deploy",
        "mujoco-rs",
        "kgrl-sim-arm",
    ] {
        assert!(!deps.contains(banned), "robot-agent depends on {banned}");
    }
    // And the banned crates really are in the workspace, so this test can fail.
    assert!(closure(&meta, "kgrl-learner").contains("tch"));
    assert!(closure(&meta, "kgrl-sim-arm").contains("mujoco-rs"), "sanity: the arm's controller has MuJoCo");
    assert!(closure(&meta, "kgrl-vision").contains("opencv"));
    let launcher = closure(&meta, "kgrl-deploy");
    for present in ["plotters", "mcap", "indicatif"] {
        assert!(launcher.contains(present), "sanity: the launcher's tree has {present}");
    }
}

#[test]
fn nothing_depends_on_the_launcher() {
    let meta = metadata();
    for krate in BELOW_THE_LAUNCHER {
        let deps = closure(&meta, krate);
        assert!(!deps.contains("kgrl-deploy"), "{krate} depends on the launcher crate kgrl-deploy");
    }
    // The walk follows the workspace's path dependencies (so a process depending on the launcher
    // would be seen): the launcher's tree holds the libraries below it.
    let launcher = closure(&meta, "kgrl-deploy");
    for lib in ["kgrl-session", "kgrl-log", "kgrl-ros2", "kgrl-protocol"] {
        assert!(launcher.contains(lib), "sanity: the launcher's tree has {lib}");
    }
}

#[test]
fn protocol_has_no_heavy_dependencies() {
    let deps = closure(&metadata(), "kgrl-protocol");
    for banned in ["tch", "opencv", "ort", "zenoh", "tokio", "rerun", "nalgebra"] {
        assert!(!deps.contains(banned), "protocol depends on {banned}");
    }
}
