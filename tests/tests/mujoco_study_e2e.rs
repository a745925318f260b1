//! Training on the Franka Emika Panda in MuJoCo through the real processes: `kgrl experiment
//! insertion --robot mujoco-panda` starts, per run, a real learner, `sim-arm run` (the arm under
//! its impedance controller, paced at `--time-scale` simulated seconds per wall second) and
//! `robot-agent run --adapter external-insertion`, all over Zenoh.
//!
//! Checked: a short EU-KGRL training seats the plug on the arm (the learner trains on its
//! transitions between episodes) and is recorded for Rerun with the arm's links, the tool's
//! wrench and the arm's port; the runs record `sim-arm` in their provenance and its log; R2
//! on the arm takes its estimates from a vision host whose camera sees the arm's port (errors at
//! the camera's level) and KGRL replays them; the flags that do not fit the arm are refused by
//! name.
//!
//! Needs the workspace binaries (`kgrl`, `learner`, `robot-agent`, `sim-arm`, `vision`) in the
//! target folder and MuJoCo and the Panda's assets (`scripts/setup.sh`, `scripts/env.sh`).

use std::path::Path;
use std::process::Command;

use kgrl_tests::bin;

fn arm_study(out: &Path, settings: &Path, args: &[&str]) {
    let status = Command::new(bin("kgrl"))
        .args(["experiment", "insertion", "--robot", "mujoco-panda", "--time-scale", "3", "--seeds", "1"])
        .args(args)
        .arg("--out")
        .arg(out)
        .arg("--learner-settings")
        .arg(settings)
        .env("RUST_LOG", "info,zenoh=warn")
        .status()
        .unwrap();
    assert!(status.success(), "kgrl experiment insertion --robot mujoco-panda {args:?} exited with {status}");
}

#[test]
fn a_short_training_on_the_arm_seats_the_plug() {
    let tmp = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_insertion_learner_settings(tmp.path(), "learning_starts = 100\n");
    let out = tmp.path().join("r1");
    arm_study(
        &out,
        &settings,
        &["--study", "r1", "--methods", "eu-kgrl", "--episodes", "3", "--offsets-mm", "0", "--recording"],
    );
    let run = out.join("eu-kgrl/seed-0");
    let rows = kgrl_tests::csv_numbers(&run.join("episodes.csv"));
    assert_eq!(rows.len(), 3, "three episodes");
    // success (column 3), the port of sim-arm's scene as the truth (goal_x, goal_y, goal_z).
    let seated = rows.iter().filter(|r| r[3] == 1.0).count();
    assert!(seated >= 1, "no episode seated the plug: {rows:?}");
    for r in &rows {
        assert_eq!([r[9], r[10], r[17]], [0.31, 0.0, 0.285], "the arm's port is the truth");
        assert!(r[6] > -1.0, "no collision (terminal reward {}): the reflex did not trip", r[6]);
    }
    // The learner trained between the episodes, and the later episodes ran its weights.
    let run_json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("run.json")).unwrap()).unwrap();
    let updates = run_json["learner_updates"].as_u64().unwrap_or(0);
    assert!(updates > 0, "the learner made no update: {run_json}");
    assert!(rows[2][11] > 0.0, "episode 2 ran policy version {}", rows[2][11]);
    // The controller is part of the run: its digest in the provenance, its log in the folder.
    assert!(run_json["provenance"]["binaries"]["sim-arm"].is_string(), "{run_json}");
    let arm_log = std::fs::read_to_string(run.join("sim-arm.log")).unwrap();
    assert!(arm_log.contains("3× real time") && arm_log.contains("sim-arm stopped"), "{arm_log}");
    let agent = std::fs::read_to_string(run.join("agent-a0.toml")).unwrap();
    for key in ["adapter = \"external-insertion\"", "robot_id = \"panda\"", "time_scale = 3.0"] {
        assert!(agent.contains(key), "the agent's settings lack `{key}`:\n{agent}");
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["robot"], "mujoco-panda");
    assert_eq!(summary["time_scale"], 3.0);
    assert_eq!(summary["methods"]["eu-kgrl"]["episodes"], 3);
    // What the controller's clock did, per run and in the summary.
    let clock: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("sim-arm.json")).unwrap()).unwrap();
    assert_eq!(clock["time_scale_asked"], 3.0);
    let rtf = clock["real_time_factor"].as_f64().unwrap();
    assert!(rtf > 0.5 && rtf < 3.3, "real-time factor {rtf} for 3 asked");
    assert_eq!(summary["methods"]["eu-kgrl"]["controller_real_time_factor_per_seed"][0].as_f64(), Some(rtf));

    // The recording has the arm: its model (asked of sim-arm once), its links moving, the tool's
    // wrench, beside the arm's port drawn from `sim-arm geometry`.
    let viz = std::fs::read_to_string(run.join("viz.log")).unwrap();
    let count = |what: &str| -> u64 {
        viz.split(what)
            .next()
            .and_then(|s| s.rsplit(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no `{what}` count in viz's log:\n{viz}"))
    };
    assert_eq!(count(" robot model(s)"), 1, "{viz}");
    // Three episodes of 20 simulated seconds at 30 link poses per simulated second.
    assert!(count(" link pose(s)") > 300, "{viz}");
    assert!(count(" tool pose(s)") > 100, "{viz}");
    let scene: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("insertion-scene.json")).unwrap()).unwrap();
    assert_eq!(scene["clearance"], 0.0004, "the arm's port (sim-arm geometry), not the simulator's");
    let text = kgrl_tests::rrd_print(&run.join("recording.rrd"));
    for entity in [
        "/arm/panda/links/link7",
        "/arm/panda/links/link7/visual_0",
        "/arm/panda/links/plug",
        "/arm/panda/links/port",
        "/arm/panda/tool/force",
        "/world/scene/port/pocket",
    ] {
        assert!(text.contains(entity), "{entity} missing from the recording");
    }
    assert!(text.contains("Mesh3D") && text.contains("Boxes3D"), "the arm's meshes and the port's boxes");
    // The links moved: a pose per link-pose message, not only the first.
    let rows = kgrl_tests::rrd_rows_per_entity(&text);
    assert!(rows.get("/arm/panda/links/link7").is_some_and(|n| *n > 300), "{rows:?}");
}

/// R2 on the arm: the vision host's camera (deploy/configs/vision-mujoco.toml) sees the arm's
/// port, so EU-KGRL's estimates are within the camera's error of sim-arm's port, and KGRL
/// replays exactly those.
#[test]
fn r2_on_the_arm_estimates_the_arms_port_through_the_camera() {
    let tmp = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_insertion_learner_settings(tmp.path(), "learning_starts = 100\n");
    let out = tmp.path().join("r2");
    arm_study(&out, &settings, &["--study", "r2", "--episodes", "2"]);
    let eu = kgrl_tests::csv_numbers(&out.join("eu-kgrl/seed-0/episodes.csv"));
    let kgrl = kgrl_tests::csv_numbers(&out.join("kgrl/seed-0/episodes.csv"));
    assert_eq!((eu.len(), kgrl.len()), (2, 2));
    for (k, (e, g)) in eu.iter().zip(&kgrl).enumerate() {
        let est = [e[14], e[15], e[16]];
        assert_eq!(est, [g[14], g[15], g[16]], "episode {k}: KGRL replays EU-KGRL's estimate");
        let err = est.iter().zip([0.31, 0.0, 0.285]).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
        assert!(
            err > 0.0 && err < 5e-3,
            "episode {k}: the estimate is {:.2} mm from the arm's port",
            err * 1e3
        );
    }
    assert!(out.join("vision-mujoco.toml").is_file() && out.join("cam-mujoco.yaml").is_file());
    let log = std::fs::read_to_string(out.join("eu-kgrl/seed-0/agent-a0.log")).unwrap();
    assert!(log.contains("over 50 frames") && log.contains("bias correction"), "{log}");
}

/// The binary `name` with `args` must fail and name `named` on stderr.
fn fails_naming(args: &[&str], named: &str) {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(bin("kgrl"))
        .args(["experiment", "insertion", "--seeds", "1", "--episodes", "1", "--out"])
        .arg(dir.path())
        .args(args)
        .output()
        .unwrap();
    assert!(!out.status.success(), "kgrl {args:?} was accepted");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(named), "kgrl {args:?}: {err}");
    assert!(!dir.path().join("kgrl").exists(), "kgrl {args:?} started a run");
}

#[test]
fn flags_that_do_not_fit_the_arm_are_refused_by_name() {
    fails_naming(&["--time-scale", "3"], "--time-scale is for --robot mujoco-panda");
    for bad in ["0", "-1", "inf", "NaN", "500"] {
        fails_naming(
            &["--robot", "mujoco-panda", &format!("--time-scale={bad}")],
            "--time-scale must be a number in (0, 100]",
        );
    }
    let dir = tempfile::tempdir().unwrap();
    let settings = dir.path().join("agent.toml");
    for key in ["time_scale = 2.0", "robot_id = \"ur5\"", "port_pose = [0.3, 0, 0.2, 0, 0, 0]"] {
        std::fs::write(&settings, key).unwrap();
        let name = key.split(' ').next().unwrap();
        fails_naming(
            &["--robot", "mujoco-panda", "--agent-settings", settings.to_str().unwrap()],
            &format!("`{name}` is set by the study"),
        );
    }
}
