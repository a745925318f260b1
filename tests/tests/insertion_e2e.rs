//! The connector insertion end to end: `kgrl experiment insertion --study r1` starts a real
//! learner (19-D observation, 6-D action) and a real `robot-agent run --adapter insertion` as
//! separate processes over Zenoh, with the thesis's R1 estimate cycle.
//!
//! KGRL's exploration bound is micrometres, so whatever its (barely trained) policy does, its
//! plug follows the null trajectory: the ±1 mm episodes are caught by the chamfer and seat, the
//! ±2 mm ones jam on the rim with a force cost — the thesis's three-successes-two-failures
//! pattern. EU-KGRL's commanded poses move millimetres off the null trajectory after `t_s`, along
//! the port's `y` (world `x`) only.
//!
//! R2 adds a `vision` host with the synthetic camera.
//!
//! Needs the workspace binaries (`kgrl`, `learner`, `robot-agent`, `vision`) in the target folder.

use kgrl_tests::bin;
use std::path::Path;
use std::process::Command;

/// `kgrl experiment insertion` with 1 seed, the small learner settings and `args`.
fn run_study(out: &Path, settings: &Path, args: &[&str]) {
    let status = Command::new(bin("kgrl"))
        .args(["experiment", "insertion", "--seeds", "1"])
        .args(args)
        .arg("--out")
        .arg(out)
        .arg("--learner-settings")
        .arg(settings)
        .env("RUST_LOG", "info,zenoh=warn")
        .status()
        .unwrap();
    assert!(status.success(), "kgrl experiment insertion {args:?} exited with {status}");
}

fn run_r1(out: &Path, settings: &Path, methods: &str) {
    run_study(out, settings, &["--study", "r1", "--methods", methods, "--episodes", "5"]);
}

/// The binary `name` with `args` must fail and name `named` on stderr.
fn fails_naming(name: &str, args: &[&str], named: &str) {
    let out = Command::new(bin(name)).args(args).output().unwrap();
    assert!(!out.status.success(), "{name} {args:?} was accepted");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(named), "{name} {args:?}: {err}");
}

/// `kgrl experiment insertion` (one seed, one episode, into a scratch folder) with `args` must
/// fail and name `named`.
fn study_fails_naming(args: &[&str], named: &str) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let base = ["experiment", "insertion", "--seeds", "1", "--episodes", "1", "--out", out];
    fails_naming("kgrl", &[&base[..], args].concat(), named);
}

/// The agent's log of one KGRL episode of R1 run as a study with `extra` flags.
fn r1_agent_log(extra: &[&str]) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_insertion_learner_settings(tmp.path(), "");
    let out = tmp.path().join("r1");
    let base = ["--study", "r1", "--methods", "kgrl", "--episodes", "1"];
    run_study(&out, &settings, &[&base[..], extra].concat());
    std::fs::read_to_string(out.join("kgrl/seed-0/agent-a0.log")).unwrap()
}

#[test]
fn r1_through_the_real_processes_shows_kgrls_pattern_and_eu_kgrls_room() {
    let tmp = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_insertion_learner_settings(tmp.path(), "");
    let out = tmp.path().join("r1");
    run_r1(&out, &settings, "kgrl,eu-kgrl");

    // episodes.csv: episode,agent_id,return,success,action_cost,obstacle_cost,terminal_reward,
    // length,truncated,goal_x,goal_y,policy_version,zone,force_cost,estimate_x,estimate_y,
    // estimate_z,goal_z
    let kgrl = kgrl_tests::csv_numbers(&out.join("kgrl/seed-0/episodes.csv"));
    assert_eq!(kgrl.len(), 5, "{kgrl:?}");
    let offsets: Vec<f64> = kgrl.iter().map(|r| ((r[14] - r[9]) * 1e4).round() / 10.0).collect();
    assert_eq!(offsets, vec![0.0, 1.0, -1.0, 2.0, -2.0], "the R1 cycle (eq. 6.12) along the world x");
    let success: Vec<f64> = kgrl.iter().map(|r| r[3]).collect();
    assert_eq!(success, vec![1.0, 1.0, 1.0, 0.0, 0.0], "KGRL: 0 and ±1 mm seat, ±2 mm jam");
    for r in &kgrl {
        assert_eq!(r[6], if r[3] == 1.0 { 60.0 } else { 0.0 }, "terminal reward {r:?}");
        assert!(r[13] < 0.0, "every episode has a force cost: {r:?}");
    }
    assert!(kgrl[3][13] < 10.0 * kgrl[0][13], "jamming costs force: {} vs {}", kgrl[3][13], kgrl[0][13]);
    assert_eq!((kgrl[3][7], kgrl[3][8]), (400.0, 1.0), "a jam runs to the horizon (truncated)");

    // Commanded poses against the null trajectory (trajectories.csv: episode,step,x,y,cmd_x,cmd_y;
    // null_trajectory.csv: step,x,y), after t_s = 200.
    let deviation = |method: &str| {
        let run = out.join(method).join("seed-0");
        let null = kgrl_tests::csv_numbers(&run.join("null_trajectory.csv"));
        assert_eq!(null.len(), 400);
        let (mut dx, mut dy) = (0.0f64, 0.0f64);
        for p in kgrl_tests::csv_numbers(&run.join("trajectories.csv")) {
            let step = p[1] as usize;
            if step > 200 {
                assert_eq!(null[step - 1][0] as usize, step);
                dx = dx.max((p[4] - null[step - 1][1]).abs());
                dy = dy.max((p[5] - null[step - 1][2]).abs());
            }
        }
        (dx, dy)
    };
    let (kx, ky) = deviation("kgrl");
    assert!(kx < 5e-5 && ky < 5e-5, "KGRL stays on its null trajectory: {kx} {ky} m");

    // states.csv: the same kept steps in 6-D (pose, commanded pose, wrench, ζ), agreeing with
    // trajectories.csv on the first two coordinates.
    let run = out.join("kgrl/seed-0");
    let header = std::fs::read_to_string(run.join("states.csv")).unwrap();
    assert_eq!(header.lines().next().unwrap().split(',').count(), 26);
    let states = kgrl_tests::csv_numbers(&run.join("states.csv"));
    let traj = kgrl_tests::csv_numbers(&run.join("trajectories.csv"));
    assert_eq!(states.len(), traj.len(), "one 6-D row per kept step");
    for (s, t) in states.iter().zip(&traj) {
        assert_eq!((s[0], s[1]), (t[0], t[1]));
        assert_eq!([s[2], s[3], s[8], s[9]], [t[2], t[3], t[4], t[5]], "step {s:?}");
        assert!(s[20..26].iter().all(|z| z.abs() <= 1.0), "ζ in [-1, 1]: {s:?}");
    }
    let jam: Vec<&Vec<f64>> = states.iter().filter(|s| s[0] == 3.0).collect();
    assert_eq!(jam.len(), 400, "the +2 mm episode runs to the horizon");
    let peak_axial = jam.iter().map(|s| s[16].abs()).fold(0.0, f64::max);
    assert!(peak_axial > 2.0, "it jams on the rim with an axial force: {peak_axial} N");
    assert!(jam[399][4] > 5e-3, "… short of the seat: tip at {} mm", jam[399][4] * 1e3);
    // Its recorded actions replayed through the simulator with the same +2 mm error jam again
    // (the true port's y is the world x).
    let replay = Command::new(bin("robot-agent"))
        .args(["insertion", "check", "--estimate-error-mm=0,2,0", "--replay-episode", "3", "--replay"])
        .arg(run.join("states.csv"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&replay.stdout);
    assert!(replay.status.success(), "{text} {}", String::from_utf8_lossy(&replay.stderr));
    let line: Vec<&str> = text.lines().nth(1).unwrap().split_whitespace().collect();
    assert_eq!((line[1], line[2]), ("false", "400"), "{text}");
    let (ex, ey) = deviation("eu-kgrl");
    assert!(ey > 1e-3, "EU-KGRL explores millimetres along the uncertain axis: {ey} m");
    assert!(ey < 0.0040 && ex < 0.0005, "within its exploration bound (3.6 / 0.36 mm): {ex} {ey}");

    // The summary the issue names, per method.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    let k = &summary["methods"]["kgrl"];
    assert_eq!(k["seeds"], 1);
    assert_eq!(k["episodes"], 5);
    assert_eq!(k["final10_success_mean"].as_f64(), Some(0.6));
    for (off, want) in [("0", 1.0), ("1", 1.0), ("-1", 1.0), ("2", 0.0), ("-2", 0.0)] {
        assert_eq!(k["success_by_offset_mm"][off].as_f64(), Some(want), "offset {off}: {k}");
    }
    assert!(k["force_cost_first10_mean"].as_f64().unwrap() < 0.0);
    assert!(k["force_cost_last10_mean"].as_f64().unwrap() < 0.0);
    assert_eq!(summary["methods"]["eu-kgrl"]["episodes"], 5, "{summary}");
    let png = std::fs::read(out.join("learning_curves.png")).unwrap();
    assert!(png.len() > 1000 && png.starts_with(b"\x89PNG"), "learning curves drawn");
}

#[test]
fn bad_insertion_flags_are_named() {
    let run =
        |extra: &[&'static str]| [&["run", "--adapter", "insertion", "--episodes", "1"][..], extra].concat();
    fails_naming("robot-agent", &run(&["--sigma-e", "1e-3,1e-4"]), "6 numbers (a diagonal) or 36");
    fails_naming(
        "robot-agent",
        &run(&["--sigma-e", "1e-3,1e-4,-1e-4,1e-6,1e-6,1e-6"]),
        "not positive definite",
    );
    fails_naming("robot-agent", &run(&["--method", "residual"]), "kgrl, eu-kgrl or eu-kgrl-corrected");
    study_fails_naming(&["--offsets-mm", "0,25"], "±20 mm");
}

/// R2 through the real processes: a `vision` host renders the port's housing through the
/// synthetic camera; EU-KGRL's agent asks it for an estimate over 50 frames (Σ_g, bias
/// correction), then takes a new estimate from a new frame every episode; KGRL replays exactly
/// the estimates EU-KGRL logged.
#[test]
fn r2_trains_eu_kgrl_on_vision_estimates_and_kgrl_on_the_same_logged_ones() {
    let tmp = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_insertion_learner_settings(tmp.path(), "");
    let out = tmp.path().join("r2");
    run_study(&out, &settings, &["--study", "r2", "--episodes", "4", "--recording"]);

    let eu = kgrl_tests::csv_numbers(&out.join("eu-kgrl/seed-0/episodes.csv"));
    let kgrl = kgrl_tests::csv_numbers(&out.join("kgrl/seed-0/episodes.csv"));
    assert_eq!((eu.len(), kgrl.len()), (4, 4));
    let estimate = |r: &Vec<f64>| [r[14], r[15], r[16]];
    let truth = |r: &Vec<f64>| [r[9], r[10], r[17]];
    for (k, (e, g)) in eu.iter().zip(&kgrl).enumerate() {
        assert_eq!(estimate(e), estimate(g), "episode {k}: KGRL replays EU-KGRL's estimate bit for bit");
        let err: f64 = estimate(e).iter().zip(truth(e)).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
        // The camera's scatter is set to the thesis's error level (σ ≈ 0.7 mm along its axis).
        assert!(err > 0.0 && err < 5e-3, "episode {k}: the estimate is {:.2} mm from the truth", err * 1e3);
    }
    for w in eu.windows(2) {
        assert_ne!(estimate(&w[0]), estimate(&w[1]), "every episode gets a new frame's estimate");
    }
    // The agent's own account: Σ_g and the correction from 50 frames.
    let log = std::fs::read_to_string(out.join("eu-kgrl/seed-0/agent-a0.log")).unwrap();
    assert!(log.contains("over 50 frames") && log.contains("bias correction"), "{log}");
    // The whole Σ̃_g, in the form `--sigma-e` takes: symmetric, the angles' 1e-6 on the diagonal,
    // and accepted by the check that replays an episode with it.
    let marker = "for --sigma-e): ";
    let line = log.lines().find(|l| l.contains(marker)).unwrap_or_else(|| panic!("{log}"));
    let sigma: Vec<f64> =
        line.split(marker).nth(1).unwrap().trim().split(',').map(|v| v.parse().unwrap()).collect();
    assert_eq!(sigma.len(), 36, "{line}");
    for i in 0..6 {
        for j in 0..6 {
            let (a, b) = (sigma[i * 6 + j], sigma[j * 6 + i]);
            assert!((a - b).abs() <= 1e-9 * a.abs().max(b.abs()), "symmetric: {line}");
        }
    }
    assert_eq!((sigma[21], sigma[28], sigma[35]), (1e-6, 1e-6, 1e-6), "{line}");
    assert!(sigma[0] > 0.0 && sigma[0] < 1e-5, "a camera's variance, m²: {line}");
    let joined = line.split(marker).nth(1).unwrap().trim().to_string();
    let check = Command::new(bin("robot-agent"))
        .args(["insertion", "check", "--method", "eu-kgrl", "--offsets-mm", "0", "--sigma-e", &joined])
        .output()
        .unwrap();
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    assert!(out.join("eu-kgrl/seed-0/vision.log").is_file() && !out.join("kgrl/seed-0/vision.log").exists());
    // The summary with the estimates' errors (Table 6.17's MPE / MaxPE).
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["study"], "insertion-r2");
    for m in ["kgrl", "eu-kgrl"] {
        let s = &summary["methods"][m];
        assert_eq!((s["seeds"].as_u64(), s["episodes"].as_u64()), (Some(1), Some(4)), "{s}");
        let mpe = s["estimate_mpe_mm_per_seed"][0].as_f64().unwrap();
        let maxpe = s["estimate_maxpe_mm_per_seed"][0].as_f64().unwrap();
        assert!(mpe > 0.0 && maxpe >= mpe && maxpe < 5.0, "{m}: MPE {mpe}, MaxPE {maxpe}");
        // The same errors in the port's frame: across and along the insertion axis.
        let lateral = s["estimate_lateral_max_mm_per_seed"][0].as_f64().unwrap();
        let axial: Vec<f64> = s["estimate_axial_range_mm_per_seed"][0]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert!(lateral > 0.0 && lateral <= maxpe + 1e-9, "{m}: lateral {lateral}, MaxPE {maxpe}");
        assert!(
            axial[0] <= axial[1] && axial.iter().all(|a| a.abs() <= maxpe + 1e-9),
            "{m}: axial {axial:?}"
        );
        assert!(s["success_by_offset_mm"].as_object().unwrap().is_empty(), "no offset grid in R2");
    }
    assert_eq!(
        summary["methods"]["kgrl"]["estimate_mpe_mm_per_seed"],
        summary["methods"]["eu-kgrl"]["estimate_mpe_mm_per_seed"],
        "the same estimates"
    );

    // The recording has the vision host's per-frame estimates (vision connects to viz), drawn in
    // the port frame: within millimetres of the origin, not at the port's world position
    // (0.44, 0.85, 0.38) m.
    let estimates = recorded_positions(&out.join("eu-kgrl/seed-0/recording.rrd"), "/world/target/estimate");
    // Σ_g's 50 frames at 2 Hz alone take 25 s: dozens of frames.
    assert!(estimates.len() >= 20, "{} estimates recorded", estimates.len());
    for p in &estimates {
        let r = p.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(r < 5e-3, "an estimate {:.2} mm from the port frame's origin: {p:?}", r * 1e3);
    }
    assert!(estimates.iter().any(|p| p.iter().any(|v| *v != 0.0)), "every estimate at the origin");
    assert!(
        recorded_positions(&out.join("kgrl/seed-0/recording.rrd"), "/world/target/estimate").is_empty(),
        "KGRL's run has no vision host"
    );
}

/// The `Points3D` positions (one per row) logged to `entity` in `rrd`, from the installed
/// viewer's `rerun rrd print -vvv` tables (rows `│ │ row_… ┆ … ┆ [[x, y, z]] ┆ …`).
fn recorded_positions(rrd: &Path, entity: &str) -> Vec<[f64; 3]> {
    let out = Command::new(kgrl_tests::repo_root().join(".venv/bin/rerun"))
        .args(["rrd", "print", "-vvv"])
        .arg(rrd)
        .output()
        .unwrap();
    assert!(out.status.success(), "rrd print {}: {}", rrd.display(), String::from_utf8_lossy(&out.stderr));
    let mut current = String::new();
    let mut positions = Vec::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        if line.starts_with("Chunk(") {
            current = line.split(" - ").nth(1).unwrap_or("").trim().to_string();
        } else if current == entity && line.trim_start_matches(['│', ' ']).starts_with("row_") {
            let inner = line.split("[[").nth(1).and_then(|r| r.split("]]").next()).expect(line);
            let v: Vec<f64> = inner.split(',').map(|x| x.trim().parse().expect(line)).collect();
            positions.push([v[0], v[1], v[2]]);
        }
    }
    positions
}

#[test]
fn bad_r2_inputs_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    // KGRL alone has no estimates to replay.
    let out = Command::new(bin("kgrl"))
        .args([
            "experiment",
            "insertion",
            "--study",
            "r2",
            "--methods",
            "kgrl",
            "--seeds",
            "1",
            "--episodes",
            "1",
        ])
        .arg("--out")
        .arg(tmp.path().join("r2"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("add eu-kgrl to --methods"), "{err}");
    // Logged estimates: missing file, fewer episodes than asked, a file without estimates.
    let agent = |csv: &Path, episodes: &str| {
        let out = Command::new(bin("robot-agent"))
            .args(["run", "--adapter", "insertion", "--method", "kgrl", "--episodes", episodes])
            .arg("--estimates-from")
            .arg(csv)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let err = agent(&tmp.path().join("none.csv"), "1");
    assert!(err.contains("none.csv"), "{err}");
    let short = tmp.path().join("short.csv");
    std::fs::write(
        &short,
        "episode,agent_id,return,success,action_cost,obstacle_cost,terminal_reward,length,truncated,goal_x,goal_y,policy_version,restricted_zone_entries,force_cost,estimate_x,estimate_y,estimate_z,goal_z\n\
         0,a0,50,1,-1,0,60,380,0,0.4428,0.8496,0,0,-0.1,0.4431,0.8490,0.3801,0.38\n",
    )
    .unwrap();
    let err = agent(&short, "3");
    assert!(err.contains("1 logged episodes, fewer than --episodes 3"), "{err}");
    let old = tmp.path().join("old.csv");
    std::fs::write(
        &old,
        "episode,agent_id,return,success,action_cost,obstacle_cost,terminal_reward,length,truncated,goal_x,goal_y,policy_version,restricted_zone_entries\n\
         0,a0,50,1,-1,0,60,380,0,0.4428,0.8496,0,0\n",
    )
    .unwrap();
    let err = agent(&old, "1");
    assert!(err.contains("has no target estimate"), "{err}");
    // The bias correction is the insertion's (the simulator knows the truth).
    let out = Command::new(bin("robot-agent"))
        .args(["run", "--adapter", "sim2d", "--episodes", "1", "--target-object", "board"])
        .args(["--estimate-frames", "50", "--align-estimates"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("for the insertion"), "{err}");
}

/// The study summary's port-frame split of the estimate errors uses the agent's own target
/// rotation: for any world offset, `estimate_error_in_port_mm` equals `Rᵀ d` with `R` the
/// rotation of `thesis_target()`.
#[test]
fn the_summarys_port_frame_is_the_agents_target_frame() {
    use kgrl_robot_agent::insertion::task::thesis_target;
    let target = thesis_target();
    for d in [[1e-3, 0.0, 0.0], [0.0, 1e-3, 0.0], [0.0, 0.0, 1e-3], [0.3e-3, -1.7e-3, 0.9e-3]] {
        let t = target.translation.vector;
        let row = kgrl_log::records::EpisodeRow {
            episode: 0,
            agent_id: "a0".into(),
            episode_return: 0.0,
            success: true,
            action_cost: 0.0,
            obstacle_cost: 0.0,
            terminal_reward: 60.0,
            length: 1,
            truncated: false,
            goal_x: t.x,
            goal_y: t.y,
            policy_version: 0,
            restricted_zone_entries: 0,
            force_cost: 0.0,
            estimate_x: t.x + d[0],
            estimate_y: t.y + d[1],
            estimate_z: t.z + d[2],
            goal_z: t.z,
        };
        let port = kgrl_deploy::insertion_study::InsertionRobot::Simulated.port_rotation();
        let got = kgrl_deploy::insertion_study::estimate_error_in_port_mm(&row, &port);
        let want = target.rotation.inverse() * nalgebra::Vector3::from(d) * 1e3;
        for i in 0..3 {
            assert!((got[i] - want[i]).abs() < 1e-9, "world {d:?}: {got:?} vs {want:?}");
        }
    }
}

/// The last row (step 400) of `robot-agent-tools insertion bound ARGS`: KGRL's diagonal (µm) and
/// EU-KGRL's (mm), port x, y, z.
fn bound_at_400(args: &[&str]) -> (Vec<f64>, Vec<f64>) {
    let out =
        Command::new(bin("robot-agent-tools")).args(["insertion", "bound"]).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let row: Vec<f64> = text
        .lines()
        .find(|l| l.split_whitespace().next() == Some("400"))
        .unwrap_or_else(|| panic!("no step 400 in {text}"))
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    // step, null x y z, KGRL x y z, EU-KGRL x y z, KGRL a_z a_y a_x, EU-KGRL a_z a_y a_x.
    assert_eq!(row.len(), 16, "{text}");
    for i in 10..13 {
        assert!(row[i + 3] > row[i] && row[i] >= 0.0, "EU-KGRL has more angular room at the target: {row:?}");
    }
    (row[4..7].to_vec(), row[7..10].to_vec())
}

/// Near the target the reference's variance is the GMM's floor: lowering `--reg-covar` shrinks
/// KGRL's bound there in proportion, and leaves EU-KGRL's (Σ_E replaces the covariance after
/// t_s) as it was. `--lambda`, `--beta` and `--reg-covar` reach every run of a study, and bad
/// values are named.
#[test]
fn the_primitives_hyperparameters_are_flags_and_reach_every_run() {
    let (kgrl, eu) = bound_at_400(&[]);
    let (kgrl_low, eu_low) = bound_at_400(&["--reg-covar", "1e-7"]);
    for i in 0..2 {
        let ratio = kgrl[i] / kgrl_low[i];
        assert!(ratio > 50.0 && ratio < 200.0, "across the port: {kgrl:?} µm vs {kgrl_low:?} µm");
    }
    assert_eq!(eu, eu_low, "EU-KGRL after t_s does not see the GMM's floor");

    for (args, named) in [
        (vec!["insertion", "bound", "--reg-covar", "0"], "--reg-covar must be a positive number"),
        (vec!["insertion", "check", "--beta=-1"], "--beta must be a positive number"),
        (
            vec!["insertion", "check", "--success-depth-mm", "13"],
            "--success-depth-mm must be a positive number",
        ),
        (
            vec!["run", "--adapter", "sim2d", "--success-depth-mm", "0.2", "--episodes", "1"],
            "--success-depth-mm, --observation and --force-weight are for the insertion",
        ),
        (vec!["run", "--adapter", "insertion", "--lambda", "NaN", "--episodes", "1"], "--lambda must be"),
        (
            vec!["run", "--adapter", "sim2d", "--lambda", "10", "--episodes", "1"],
            "are for the insertion's primitive",
        ),
    ] {
        fails_naming("robot-agent", &args, named);
    }
    study_fails_naming(&["--reg-covar=-1e-5"], "--reg-covar must be a positive number");

    // One KGRL episode of R1 with other values: its agent says it built the primitive with them.
    let log = r1_agent_log(&["--lambda", "0.2", "--reg-covar", "2e-5"]);
    assert!(log.contains("λ = 0.2, β = 1, GMM reg_covar = 2e-5"), "{log}");
}

/// The task's settings the thesis leaves open are flags of the check, the agent and a study:
/// with the re-chosen primitive the null trajectory ends a few tenths of a millimetre short of an
/// estimate 0.4 mm outward, which seats within 0.5 mm and not within 0.3 mm; a study's agents
/// say which depth, observation units and force weight they use; bad values are named.
#[test]
fn the_tasks_settings_are_flags_and_reach_every_run() {
    let base = ["--lambda", "1e4", "--beta", "150", "--reg-covar", "1e-8", "--estimate-error-mm=0,0,0.4"];
    let at = |mm: &str| check(&[&base[..], &["--success-depth-mm", mm]].concat());
    let loose = at("0.5");
    assert_eq!((loose[0][1].as_str(), loose[0][8].as_str()), ("true", "false"), "{loose:?}");
    let tight = at("0.3");
    assert_eq!((tight[0][1].as_str(), tight[0][2].as_str()), ("false", "400"), "{tight:?}");
    let depth: f64 = tight[0][5].parse().unwrap();
    assert!(depth > 0.3 && depth < 0.5, "the plug stops between the two depths: {depth} mm");

    study_fails_naming(&["--success-depth-mm=0"], "--success-depth-mm must be a positive number");
    study_fails_naming(&["--force-weight=-1"], "--force-weight must be a non-negative number");
    study_fails_naming(&["--observation", "cm"], "invalid value 'cm' for '--observation");
    let check_args = |extra: &[&'static str]| [&["insertion", "check"][..], extra].concat();
    fails_naming(
        "robot-agent",
        &check_args(&["--force-weight=NaN"]),
        "--force-weight must be a non-negative number",
    );
    fails_naming(
        "robot-agent",
        &check_args(&["--observation", "cm"]),
        "invalid value 'cm' for '--observation",
    );

    let log =
        r1_agent_log(&["--success-depth-mm", "0.2", "--observation", "coarse", "--force-weight", "0.02"]);
    assert!(
        log.contains("success within 0.200 mm of the seat, Coarse observation, force weight 0.02"),
        "{log}"
    );
}

/// `robot-agent-tools insertion check` with its arguments; stdout's result lines (after the header),
/// each split into its columns.
fn check(args: &[&str]) -> Vec<Vec<String>> {
    let out =
        Command::new(bin("robot-agent-tools")).args(["insertion", "check"]).args(args).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{args:?}: {text} {}", String::from_utf8_lossy(&out.stderr));
    text.lines()
        .skip(1)
        .filter(|l| !l.starts_with("  step"))
        .map(|l| l.split_whitespace().map(String::from).collect())
        .collect()
}

/// The check plays EU-KGRL's primitive with exploration, fixed and traced actions: with the
/// re-chosen primitive (λ 1e4, β 150, GMM floor 1e-8) and R2-sized Σ_E, the null trajectory stops
/// short of an estimate 1.5 mm outward along the axis, a fixed push along the axis after t_s
/// seats it, a fixed pull does not, and uniform exploration stays inside the 40 N limit.
#[test]
fn the_check_plays_eu_kgrls_primitive_with_fixed_random_and_traced_actions() {
    let base = [
        "--method",
        "eu-kgrl",
        "--sigma-e",
        "7.8e-8,5.1e-7,5.8e-8,1e-6,1e-6,1e-6",
        "--lambda",
        "1e4",
        "--beta",
        "150",
        "--reg-covar",
        "1e-8",
        "--estimate-error-mm=0,0,1.5",
    ];
    let with = |extra: &[&str]| check(&[&base[..], extra].concat());
    let null = with(&[]);
    assert_eq!((null[0][1].as_str(), null[0][2].as_str()), ("false", "400"), "{null:?}");
    let depth: f64 = null[0][5].parse().unwrap();
    assert!(depth > 1.0, "short of the seat by about the error: {depth} mm");
    let push = with(&["--zeta=0,0,-1,0,0,0", "--zeta-from", "200"]);
    assert_eq!(push[0][1], "true", "pushing along the axis after t_s seats it: {push:?}");
    let pull = with(&["--zeta=0,0,1,0,0,0", "--zeta-from", "200"]);
    assert_eq!(pull[0][1], "false", "{pull:?}");
    let pulled: f64 = pull[0][5].parse().unwrap();
    assert!(pulled > depth + 2.0, "pulled back by the room along the axis (2.5 mm): {pulled} vs {depth}");
    let random = with(&["--random-zeta", "--repeats", "5", "--seed", "3"]);
    assert_eq!(random.len(), 5);
    assert!(random.iter().all(|r| r[8] == "false"), "no collision under exploration: {random:?}");
    // Only the masked component moves: ζ_z alone leaves the plug on the axis.
    let axial_only = with(&["--random-zeta", "--zeta-mask", "0,0,1,0,0,0"]);
    let (x, y): (f64, f64) = (axial_only[0][6].parse().unwrap(), axial_only[0][7].parse().unwrap());
    assert!(x.abs() < 0.05 && y.abs() < 0.05, "ζ_z moves along the axis only: {x} {y} mm");
    // --trace prints every step before the episode's line.
    let out = Command::new(bin("robot-agent"))
        .args(["insertion", "check"])
        .args(base)
        .arg("--trace")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(text.lines().filter(|l| l.starts_with("  step")).count(), 400, "{text}");

    for (args, named) in [
        (vec!["--zeta=1,2"], "--zeta needs 6 numbers in [-1, 1]"),
        (vec!["--zeta-mask", "1,1,1,1,1,1", "--repeats", "2"], "need --random-zeta"),
        (vec!["--zeta-from", "200"], "--zeta-from needs --random-zeta or --zeta"),
        (vec!["--sigma-e", "1e-7,1e-7,1e-7,1e-6,1e-6,1e-6"], "--sigma-e needs --method eu-kgrl"),
        (vec!["--estimate-error-mm=1,2"], "--estimate-error-mm needs 3 finite numbers"),
        (vec!["--estimate-error-mm=0,0,1", "--offsets-mm", "1"], "cannot be used with"),
        (vec!["--random-zeta", "--zeta-mask", "1,1,2,1,1,1"], "--zeta-mask needs 6 flags of 0 or 1"),
        (vec!["--replay", "/nonexistent/states.csv", "--replay-episode", "0"], "/nonexistent/states.csv"),
    ] {
        let out =
            Command::new(bin("robot-agent-tools")).args(["insertion", "check"]).args(&args).output().unwrap();
        assert!(!out.status.success(), "{args:?} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(named), "{args:?}: {err}");
    }
}
