//! Bad flags of `robot-agent run` and `robot-agent point-mass` stop with a message that names
//! the problem (and nothing runs).

use std::process::Command;

fn agent(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_robot-agent")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn bad_run_flags_are_named() {
    for (args, expect) in [
        (&["run", "--sigma-e", "0.001,0.0002,0.0,0.00025"][..], "not symmetric"),
        (&["run", "--sigma-e", "0.001,0,0,-0.1"][..], "not positive definite"),
        (&["run", "--sigma-e", "0.001,0,0"][..], "sigma-e"),
        (&["run", "--c-mod=-3"][..], "--c-mod"),
        (&["run", "--t-s", "900"][..], "--t-s"),
        (&["run", "--rate-hz", "0"][..], "--rate-hz"),
        (&["run", "--adapter", "robot9000"][..], "robot9000"),
        (&["run", "--agent-id", "a/b"][..], "--agent-id"),
        (&["run", "--adapter", "external", "--robot-id", "r#1"][..], "--robot-id"),
        (&["run", "--target-camera", "cam0"][..], "--target-object"),
    ] {
        let (ok, err) = agent(args);
        assert!(!ok, "{args:?} was accepted");
        assert!(err.contains(expect), "{args:?}: `{expect}` not in: {err}");
    }
}

#[test]
fn bad_point_mass_flags_are_named() {
    for (args, expect) in [
        (&["point-mass", "--dims", "7"][..], "dims"),
        (&["point-mass", "--stiffness-n-m=-1"][..], "stiffness_n_m"),
        (&["point-mass", "--start", "0.1"][..], "start"),
        (&["point-mass", "--robot-id", "r*"][..], "--robot-id"),
    ] {
        let (ok, err) = agent(args);
        assert!(!ok, "{args:?} was accepted");
        assert!(err.contains(expect), "{args:?}: `{expect}` not in: {err}");
    }
}
