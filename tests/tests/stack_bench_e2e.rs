//! `kgrl bench stack` end to end: the same short EU-KGRL run by this system (learner and agent
//! processes over Zenoh) and by the Python peer (sb3-contrib TQC + the NumPy primitive step,
//! `deploy/benches/sb3_sim2d.py`, in the project's `.venv`). Checks that both sides trained, that
//! they ran the same episodes (the same seeded goals, in order) and that the peer refuses a
//! primitive that is not the Rust one.
//!
//! Needs the workspace binaries and `.venv` (`scripts/setup.sh`; sb3-contrib and gymnasium are
//! in `scripts/requirements.txt`).

use std::path::PathBuf;
use std::process::Command;

use kgrl_tests::{bin, repo_root};

fn python() -> PathBuf {
    let p = repo_root().join(".venv/bin/python");
    assert!(p.is_file(), "{} missing: run scripts/setup.sh", p.display());
    p
}

/// `(goal_x, goal_y)` per row of an episodes CSV, from the named columns.
fn goals(csv: &std::path::Path) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(csv).unwrap_or_else(|e| panic!("{}: {e}", csv.display()));
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col =
        |name: &str| head.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no {name} in {head:?}"));
    let (x, y) = (col("goal_x"), col("goal_y"));
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[x].parse().unwrap(), f[y].parse().unwrap())
        })
        .collect()
}

#[test]
fn both_stacks_train_the_same_episodes_and_the_report_holds_both_wall_clocks() {
    let tmp = tempfile::tempdir().unwrap();
    let (out, work) = (tmp.path().join("stack.json"), tmp.path().join("work"));
    let episodes = 3u64;
    let status = Command::new(bin("kgrl"))
        .current_dir(repo_root())
        .args(["bench", "stack", "--method", "eu-kgrl", "--seed", "2", "--episodes", &episodes.to_string()])
        .arg("--python")
        .arg(python())
        .arg("--out")
        .arg(&out)
        .arg("--work-dir")
        .arg(&work)
        .env("RUST_LOG", "info,zenoh=warn")
        .status()
        .unwrap();
    assert!(status.success(), "kgrl bench stack exited with {status}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    for side in ["rust", "python"] {
        let s = &r[side];
        assert_eq!(s["episodes"].as_u64(), Some(episodes), "{side}: {r:#}");
        let transitions = s["transitions"].as_u64().unwrap();
        let steps = s["gradient_steps"].as_u64().unwrap();
        // learning_starts 100, then 8 gradient steps per 8 transitions.
        assert!(transitions > 100 && steps > 0 && steps <= transitions, "{side}: {r:#}");
        assert!(s["wall_clock_s"].as_f64().unwrap() > 0.0, "{side}: {r:#}");
    }
    let ratio = r["ratio"].as_f64().unwrap();
    let expected =
        r["python"]["wall_clock_s"].as_f64().unwrap() / r["rust"]["wall_clock_s"].as_f64().unwrap();
    assert!((ratio - expected).abs() < 1e-9, "{r:#}");
    assert!(r["python_report"]["primitive_max_abs_diff"].as_f64().unwrap() < 1e-6, "{r:#}");

    // The same goals in the same order on both sides (the agent's seeded sampler).
    let rust = goals(&work.join("rust/eu-kgrl/seed-2/episodes.csv"));
    let py = goals(&work.join("python/episodes.csv"));
    assert_eq!(rust.len(), episodes as usize);
    assert_eq!(py.len(), rust.len());
    for (a, b) in rust.iter().zip(&py) {
        assert!((a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9, "goals differ: {rust:?} vs {py:?}");
    }
}

#[test]
fn the_python_peer_refuses_a_primitive_that_is_not_the_rust_one() {
    let tmp = tempfile::tempdir().unwrap();
    let case = tmp.path().join("case.json");
    let st = Command::new(bin("robot-agent-tools"))
        .args(["sim2d", "case", "--method", "kgrl", "--episodes", "2", "--out"])
        .arg(&case)
        .status()
        .unwrap();
    assert!(st.success());
    let mut c: serde_json::Value = serde_json::from_slice(&std::fs::read(&case).unwrap()).unwrap();
    // Shift the reference by 1 mm: the outputs no longer match `rust_out`.
    for row in c["mu"].as_array_mut().unwrap() {
        row[0] = (row[0].as_f64().unwrap() + 1e-3).into();
    }
    std::fs::write(&case, c.to_string()).unwrap();
    let out = Command::new(python())
        .arg(repo_root().join("deploy/benches/sb3_sim2d.py"))
        .arg("--case")
        .arg(&case)
        .arg("--out")
        .arg(tmp.path().join("py"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the peer trained on a different primitive");
    assert!(err.contains("differs from the Rust one"), "{err}");
    assert!(!tmp.path().join("py/episodes.csv").exists());

    // A method without a NumPy peer is refused by name.
    let out = Command::new(bin("robot-agent-tools"))
        .args(["sim2d", "case", "--method", "residual", "--out"])
        .arg(tmp.path().join("r.json"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no NumPy peer"));
}
