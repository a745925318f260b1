//! The Rerun recording of a short real run: `viz --save` subscribed to a `robot-agent run` over a
//! real Zenoh session, read back with the installed viewer's CLI (`rerun rrd verify`, `rerun rrd
//! print`): every documented entity path is there, the GMM has one ellipsoid entity per component,
//! and each episode curve has one scalar row per episode. Then the browser check: the recording
//! served by `rerun --serve-web`, loaded in headless Chromium (`scripts/web_viewer_screenshot.py`),
//! gives a screenshot whose 3-D view is not blank.

use kgrl_tests::{bin, repo_root, wait_for_port, wait_until, Proc};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

fn rerun_cli() -> PathBuf {
    repo_root().join(".venv/bin/rerun")
}

/// Records one agent run with `viz --save rrd <scene_flag> <scene>` (the scene JSON from
/// `robot-agent <geometry>`, returned parsed), the agent started with `agent_args` on the same
/// prefix; viz is stopped once the agent is done.
fn record_run(
    dir: &std::path::Path,
    geometry: &[&str],
    scene_flag: &str,
    rrd: &std::path::Path,
    agent_args: &[&str],
) -> serde_json::Value {
    let scene = dir.join("scene.json");
    let out = Command::new(bin("robot-agent-tools")).args(geometry).output().unwrap();
    assert!(out.status.success(), "robot-agent-tools {geometry:?}: {}", String::from_utf8_lossy(&out.stderr));
    std::fs::write(&scene, &out.stdout).unwrap();
    let viz_port = kgrl_session::free_loopback_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{viz_port}");
    let mut viz = Proc(
        Command::new(bin("viz"))
            .arg("--save")
            .arg(rrd)
            .arg(scene_flag)
            .arg(&scene)
            .args(["--listen", &endpoint, "--prefix", "vz"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_for_port(viz_port, Duration::from_secs(30));
    let mut agent = Proc(
        Command::new(bin("robot-agent"))
            .args(agent_args)
            .args(["--connect", &endpoint, "--prefix", "vz"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    assert!(agent.wait_exit(Duration::from_secs(120)).success());
    // SIGTERM right away: viz takes in what has arrived until its input is quiet, then flushes.
    viz.terminate();
    let st = viz.wait_exit(Duration::from_secs(30));
    assert!(st.success(), "viz exited with {st}");
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn a_short_run_is_recorded_with_every_documented_entity() {
    const EPISODES: u64 = 3;
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("run.rrd");
    let episodes = EPISODES.to_string();
    record_run(
        dir.path(),
        &["sim2d", "geometry"],
        "--sim2d-scene",
        &rrd,
        &["run", "--episodes", &episodes, "--free-running", "--agent-id", "a1", "--rate-hz", "2000"]
            .into_iter()
            .chain(["--status-every-s", "0.2", "--ack-grace-s", "0"])
            .collect::<Vec<_>>(),
    );
    let verify = Command::new(rerun_cli()).args(["rrd", "verify"]).arg(&rrd).output().unwrap();
    assert!(verify.status.success(), "rrd verify: {}", String::from_utf8_lossy(&verify.stderr));
    let rows = kgrl_tests::rrd_rows_per_entity(&kgrl_tests::rrd_print(&rrd));
    let mut missing = Vec::new();
    for e in [
        "/world/scene/walls",
        "/world/scene/obstacle",
        "/world/scene/zone_boundary",
        "/world/target/estimate",
        "/world/target/cov_1sigma",
        "/world/target/cov_2sigma",
        "/world/target/true_goals",
        "/world/agents/a1/demos",
        "/world/agents/a1/reference/mean",
        "/world/agents/a1/reference/band_2sigma",
        "/world/agents/a1/null_trajectory",
        "/world/agents/a1/exploration_bound",
        "/world/agents/a1/episode/before_ts",
        "/world/agents/a1/episode/after_ts",
        "/world/agents/a1/recent/0",
        "/status/a1/loop_rate_hz",
        "/status/a1/deadline_misses",
        "/status/a1/weight_version",
        "/status/a1/learner_link",
    ] {
        if !rows.contains_key(e) {
            missing.push(e);
        }
    }
    assert!(missing.is_empty(), "missing entities {missing:?} in {:?}", rows.keys().collect::<Vec<_>>());
    // One ellipsoid entity per GMM component (the simulation's primitive has 5).
    let gmm = rows.keys().filter(|k| k.starts_with("/world/agents/a1/gmm_2sigma/")).count();
    assert_eq!(gmm, 5, "GMM ellipsoids");
    // One scalar row per episode on every episode curve.
    for curve in
        ["return", "success", "success_ma", "length", "terms/action", "terms/obstacle", "terms/terminal"]
    {
        assert_eq!(rows.get(&format!("/curves/a1/{curve}")), Some(&EPISODES), "rows of /curves/a1/{curve}");
    }
    // The blueprint travels with the recording.
    assert!(rows.contains_key("/viewport"), "no blueprint in the recording");

    // The web viewer renders it (software WebGL in headless Chromium).
    assert_drawn_in_browser(&[rrd.as_os_str().to_str().unwrap()], &dir.path().join("viewer.png"));
}

/// The insertion over viz: `viz --insertion-scene` (from `robot-agent-tools insertion geometry`) draws
/// the port, every episode's true port relative to the estimate, and the measured wrench as
/// arrows from the agent's `AgentState`s.
#[test]
fn an_insertion_run_is_recorded_with_the_port_and_the_wrench() {
    const EPISODES: u64 = 2;
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("insertion.rrd");
    let episodes = EPISODES.to_string();
    // Estimates 0 and +2 mm off (the second episode jams on the rim: a wrench to draw).
    let json = record_run(
        dir.path(),
        &["insertion", "geometry"],
        "--insertion-scene",
        &rrd,
        &[
            "run",
            "--adapter",
            "insertion",
            "--method",
            "kgrl",
            "--episodes",
            &episodes,
            "--offsets-mm",
            "0,2",
        ]
        .into_iter()
        .chain(["--free-running", "--agent-id", "a1", "--state-every", "1", "--ack-grace-s", "0"])
        .collect::<Vec<_>>(),
    );
    assert_eq!(json["seat_depth"], 0.012, "{json}");
    // The pocket drawn is the simulator's: 4 mm + half the 0.3 mm clearance, + the 1.2 mm chamfer.
    assert_eq!(json["pocket_half_bottom"][0].as_f64().map(|v| (v * 1e5).round()), Some(415.0), "{json}");
    assert_eq!(json["pocket_half_face"][0].as_f64().map(|v| (v * 1e5).round()), Some(535.0), "{json}");

    let rows = kgrl_tests::rrd_rows_per_entity(&kgrl_tests::rrd_print(&rrd));
    for e in [
        "/world/scene/port/pocket",
        "/world/scene/port/face",
        "/world/agents/a1/demos",
        "/world/agents/a1/null_trajectory",
        "/world/agents/a1/episode/before_ts",
    ] {
        assert!(rows.contains_key(e), "missing {e} in {:?}", rows.keys().collect::<Vec<_>>());
    }
    // One true port and one truth offset per episode; an arrow pair per state.
    assert_eq!(rows.get("/world/scene/port/true"), Some(&EPISODES), "{rows:?}");
    assert_eq!(rows.get("/world/target/true_goals"), Some(&EPISODES), "{rows:?}");
    let arrows = rows.get("/world/agents/a1/wrench/force").copied().unwrap_or(0);
    assert!(arrows > 2 * 100, "{arrows} force arrows for {EPISODES} episodes of states");
    assert_eq!(rows.get("/world/agents/a1/wrench/torque"), Some(&arrows));
}

/// Headless Chromium runs one at a time here (two at once on two cores starve each other).
static BROWSER: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Screenshots the web viewer (`source`: a recording path, or `--url URL`) with
/// `scripts/web_viewer_screenshot.py` and asserts the canvas was drawn: many colours and a 3-D
/// view that is not one colour. A still-loading page is retried once with a longer wait.
fn assert_drawn_in_browser(source: &[&str], png: &std::path::Path) {
    let _one = BROWSER.lock().unwrap_or_else(|p| p.into_inner());
    let root = repo_root();
    let mut report = serde_json::Value::Null;
    for wait in ["25", "60"] {
        let shot = Command::new(root.join(".venv/bin/python"))
            .arg(root.join("scripts/web_viewer_screenshot.py"))
            .args(source)
            .arg(png)
            .args(["--wait-s", wait])
            .output()
            .unwrap();
        assert!(shot.status.success(), "screenshot failed: {}", String::from_utf8_lossy(&shot.stderr));
        report = serde_json::from_slice(&shot.stdout).expect("one JSON line");
        if report["distinct_colors"].as_u64().unwrap() > 1000
            && report["scene_nonbackground"].as_f64().unwrap() > 0.1
        {
            return;
        }
        eprintln!("web viewer not drawn after {wait} s ({report}); retrying");
    }
    panic!("the web viewer's canvas looks blank: {report}");
}

/// `viz --serve`: the recorder starts the installed viewer's web server and streams to it live;
/// a browser sees the run while `viz` is still up; SIGTERM ends both.
#[test]
fn viz_serves_a_live_run_to_a_browser() {
    let dir = tempfile::tempdir().unwrap();
    let free = || kgrl_session::free_loopback_port().unwrap();
    let (endpoint, grpc, web) = (format!("tcp/127.0.0.1:{}", free()), free(), free());
    // The viewer's version is checked first: `rerun` from the venv.
    let venv_bin = repo_root().join(".venv/bin");
    let path = format!("{}:{}", venv_bin.display(), std::env::var("PATH").unwrap_or_default());
    let mut viz = Proc(
        Command::new(bin("viz"))
            .args(["--serve", "--grpc-port", &grpc.to_string(), "--web-port", &web.to_string()])
            .args(["--listen", &endpoint, "--prefix", "vs"])
            .env("PATH", &path)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_for_port(web, Duration::from_secs(30));
    assert!(viz.is_running(), "viz exited early");
    let mut agent = Proc(
        Command::new(bin("robot-agent"))
            .args(["run", "--episodes", "2", "--free-running", "--agent-id", "a2", "--rate-hz", "2000"])
            .args(["--ack-grace-s", "0", "--connect", &endpoint, "--prefix", "vs"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    assert!(agent.wait_exit(Duration::from_secs(60)).success());
    let url = format!("http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy");
    assert_drawn_in_browser(&["--url", &url], &dir.path().join("live.png"));
    viz.terminate();
    assert!(viz.wait_exit(Duration::from_secs(30)).success());
    // The served viewer (the venv's wrapper and the native viewer under it) is gone with viz.
    let pattern = format!("web-viewer-port {web}");
    wait_until("the served viewer to be gone with viz", Duration::from_secs(5), || {
        Command::new("pgrep").args(["-f", &pattern]).output().unwrap().stdout.is_empty()
    });
}

/// A viewer whose version differs from the SDK's is refused with both versions named.
#[test]
fn a_viewer_version_mismatch_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let fake = dir.path().join("rerun");
    std::fs::write(&fake, "#!/bin/sh\necho 'rerun-cli 0.35.1 (fake)'\n").unwrap();
    std::process::Command::new("chmod").arg("+x").arg(&fake).status().unwrap();
    let out = Command::new(bin("viz")).arg("--spawn").arg("--rerun").arg(&fake).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("0.35.1") && err.contains("0.36.3"), "{err}");
}
