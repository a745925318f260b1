//! The launcher's command line: bad input gets a clear error and nothing is started.

use std::process::Command;

fn kgrl(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_kgrl")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn unknown_method_is_named() {
    let (ok, err) = kgrl(&["run", "--method", "ppo", "--episodes", "1"]);
    assert!(!ok);
    assert!(err.contains("ppo"), "{err}");
}

#[test]
fn zero_episodes_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("x");
    let (ok, err) = kgrl(&["run", "--episodes", "0", "--out", out.to_str().unwrap()]);
    assert!(!ok);
    assert!(err.contains("--episodes must be at least 1"), "{err}");
    assert!(!out.exists(), "nothing may be written for a refused command");
}

#[test]
fn plot_of_an_empty_folder_says_what_is_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let (ok, err) = kgrl(&["plot", tmp.path().to_str().unwrap()]);
    assert!(!ok);
    assert!(err.contains("no runs with an episodes.csv"), "{err}");
}
