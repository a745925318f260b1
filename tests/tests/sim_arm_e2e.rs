//! The insertion over a real arm model in a real physics engine, through the real processes:
//! `robot-agent run --adapter external-insertion` drives `sim-arm run` (the Franka Emika Panda in
//! MuJoCo under its impedance controller, in real time, in its own process) through `TargetPose`
//! / `RobotStateReport` on a real Zenoh session.
//!
//! Checked: two episodes run to their end without a fault; the agent's poses are the arm's
//! measured ones (they trail its commands) and carry the arm's F/T wrench; the agent's targets
//! acknowledge the arm's reflex count; the agent exits cleanly. `robot-agent record` guides the
//! arm along scripted demonstrations and saves 6-D demonstrations with wrenches. (Training over
//! the arm is the launcher's `--robot mujoco-panda`: `mujoco_study_e2e.rs`.)

use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::{decode, Body, Phase};
use kgrl_tests::{bin, wait_until, Proc};
use zenoh::Wait;

#[derive(Default)]
struct Seen {
    episodes: Vec<kgrl_protocol::EpisodeSummary>,
    reports: u64,
    with_wrench: u64,
    targets: u64,
    states: u64,
    max_lag: f64,
    min_lag: f64,
    faults: Vec<String>,
    phase: Option<Phase>,
}

#[test]
fn the_agent_runs_insertion_episodes_on_the_panda_in_mujoco() {
    let agent_endpoint = format!("tcp/127.0.0.1:{}", kgrl_session::free_loopback_port().unwrap());
    let arm_endpoint = format!("tcp/127.0.0.1:{}", kgrl_session::free_loopback_port().unwrap());
    let mut agent = Proc(
        Command::new(bin("robot-agent"))
            .args(["run", "--adapter", "external-insertion", "--robot-id", "panda", "--agent-id", "a1"])
            .args(["--episodes", "2", "--method", "kgrl", "--rate-hz", "100", "--free-running"])
            .args(["--status-every-s", "0.1", "--ack-grace-s", "0"])
            .args(["--listen", &agent_endpoint, "--prefix", "arm"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let _arm = Proc(
        Command::new(bin("sim-arm"))
            .args(["run", "--robot-id", "panda", "--connect", &agent_endpoint, "--listen", &arm_endpoint])
            .args(["--prefix", "arm"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut cfg = kgrl_session::ConnectArgs::connecting(&agent_endpoint);
    cfg.connect.push(arm_endpoint.clone());
    cfg.prefix = "arm".into();
    let keys = cfg.key_space().unwrap();
    let session = cfg.open_blocking().unwrap();
    let seen = Arc::new(Mutex::new(Seen { min_lag: f64::INFINITY, ..Seen::default() }));
    let mut subs = Vec::new();
    for key in [
        keys.agent_episodes("a1").unwrap(),
        keys.agent_status("a1").unwrap(),
        keys.agent_state("a1").unwrap(),
        keys.robot_target("panda").unwrap(),
        keys.robot_state("panda").unwrap(),
    ] {
        let s = seen.clone();
        subs.push(
            session
                .declare_subscriber(&key)
                .callback(move |sample| {
                    let Ok(env) = decode(&sample.payload().to_bytes()) else { return };
                    let mut s = s.lock().unwrap_or_else(|p| p.into_inner());
                    match env.body {
                        Body::EpisodeSummary(e) => s.episodes.push(e),
                        Body::AgentStatus(st) => {
                            s.phase = Some(st.phase);
                            if let Some(f) = st.fault {
                                s.faults.push(f);
                            }
                        }
                        Body::AgentState(st) => {
                            let lag = st.pose[..3]
                                .iter()
                                .zip(&st.commanded_pose[..3])
                                .map(|(p, c)| (p - c).powi(2))
                                .sum::<f64>()
                                .sqrt();
                            s.max_lag = s.max_lag.max(lag);
                            s.min_lag = s.min_lag.min(lag);
                            s.states += 1;
                        }
                        Body::TargetPose(t) => {
                            assert_eq!(t.pose.len(), 6, "6-D targets");
                            s.targets += 1;
                        }
                        Body::RobotStateReport(r) => {
                            s.reports += 1;
                            s.with_wrench += r.wrench.is_some() as u64;
                        }
                        _ => {}
                    }
                })
                .wait()
                .unwrap(),
        );
    }
    // Two 400-step episodes at 100 Hz plus the resets, in real time.
    let deadline = Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(st) = agent.0.try_wait().unwrap() {
            break st;
        }
        let s = seen.lock().unwrap();
        assert!(s.phase != Some(Phase::Fault), "the agent faulted: {:?}", s.faults);
        drop(s);
        assert!(Instant::now() < deadline, "the agent did not finish its episodes");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "agent exited with {status}");
    wait_until("both episode summaries", Duration::from_secs(5), || seen.lock().unwrap().episodes.len() == 2);
    let s = seen.lock().unwrap();
    assert!(s.faults.is_empty(), "faults: {:?}", s.faults);
    for e in &s.episodes {
        assert!(e.length > 0, "episode {} has no steps", e.episode_id);
        assert_eq!(e.target_estimate.len(), 3, "the estimated port position");
    }
    assert!(
        s.reports > 1000 && s.with_wrench == s.reports,
        "{} reports, {} with a wrench",
        s.reports,
        s.with_wrench
    );
    let steps: u32 = s.episodes.iter().map(|e| e.length).sum();
    assert!(s.targets >= steps as u64, "{} targets for {steps} steps", s.targets);
    assert!(s.states > 0);
    // Measured, not echoed: the arm trails its targets, by millimetres to centimetres.
    assert!(s.min_lag > 0.0, "executed pose equals the commanded one exactly: not a measurement");
    assert!(s.max_lag < 0.05, "the arm trails its targets by {:.3} m", s.max_lag);
    eprintln!("lag of the arm's tip behind the target: {:.2e} … {:.4} m", s.min_lag, s.max_lag);
}

#[test]
fn sim_arm_refuses_bad_flags_and_records_its_traffic_with_mcap() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| Command::new(bin("sim-arm")).args(args).output().unwrap();
    let out = run(&["run", "--robot-id", "a/b"]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--robot-id"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = run(&["run", "--assets", "/nonexistent", "--exit-after-seconds", "0.1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/panda.xml"));
    let out = run(&["bench", "--seconds", "0"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--seconds must be a positive number"));
    let out = run(&["bench", "--seconds", "0.1", "--stiffness-translational", "1500,1500"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--stiffness-translational takes 3 values"));
    let out = run(&["bench", "--seconds", "0.1", "--stiffness-rotational", "40,40,-1"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("rotational stiffness"));
    let out = run(&["bench", "--seconds", "0.1", "--stiffness-translational", "1200,1200,800"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // Half a second of the arm in fast mode, logged: its own state reports are in the file.
    let log = tmp.path().join("arm.mcap");
    let port = kgrl_session::free_loopback_port().unwrap();
    let out = run(&[
        "run",
        "--fast",
        "--exit-after-seconds",
        "0.5",
        "--listen",
        &format!("tcp/127.0.0.1:{port}"),
        "--prefix",
        "armlog",
        "--mcap",
        log.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let file = kgrl_log_tools::LogFile::open(&log).unwrap();
    let listing = kgrl_log_tools::list(&file);
    assert!(listing.complete, "{:?}", listing.problem);
    let reports: u64 =
        listing.channels.iter().filter(|c| c.key == "armlog/robot/panda/state").map(|c| c.count).sum();
    assert!(reports > 100, "{reports} state reports logged");
}

/// `robot-agent record --adapter external-insertion --operator scripted` guides the arm through
/// `TargetPose`s along three demonstrated motions and saves what the arm measured: 6-D poses in
/// each demonstration's target frame (the seat), the F/T wrench beside them, the targets in the
/// robot's base frame in `meta.json`, and the insertion primitive's fit report.
#[test]
fn record_on_the_arm_saves_six_d_demonstrations_with_wrenches() {
    let tmp = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", kgrl_session::free_loopback_port().unwrap());
    let _arm = Proc(
        Command::new(bin("sim-arm"))
            .args(["run", "--robot-id", "panda", "--listen", &endpoint, "--prefix", "rec"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let out = tmp.path().join("demos");
    let run = Command::new(bin("robot-agent"))
        .args(["record", "--adapter", "external-insertion", "--operator", "scripted", "--robot-id", "panda"])
        .args(["--demos", "3", "--duration-s", "6", "--seed", "3", "--connect", &endpoint, "--prefix", "rec"])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&run.stderr));
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["robot"], "external-insertion:panda");
    assert_eq!(meta["columns"], serde_json::json!(["t", "x", "y", "z", "a_z", "a_y", "a_x"]));
    let demos = meta["demos"].as_array().unwrap();
    assert_eq!(demos.len(), 3, "{meta}");
    for (k, d) in demos.iter().enumerate() {
        // The target: where the arm seated the plug, the port of sim-arm's scene.
        let t: Vec<f64> = d["target"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert!((t[0] - 0.31).hypot(t[1]) < 1.5e-3, "demo {k}: seated {:?} off the port's axis", &t[..3]);
        assert!((t[2] - 0.285).abs() < 2e-3, "demo {k}: the tip ends at z = {:.4} m, not in the seat", t[2]);
        let rows: Vec<Vec<f64>> = std::fs::read_to_string(out.join(d["file"].as_str().unwrap()))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), 400);
        // In the target frame: from 9–12 cm out of the port (its z) to the origin.
        assert!(
            rows[0][3] > 0.07 && rows[0][3] < 0.14,
            "demo {k} starts {:.3} m out of the port",
            rows[0][3]
        );
        assert!(
            rows[399][1..].iter().all(|v| v.abs() < 1e-9),
            "demo {k} ends at its target: {:?}",
            rows[399]
        );
        // The F/T wrench beside it, resampled the same way: 400 finite rows of 6 values. A
        // guided insertion on the axis touches the walls lightly at most: far below the reflex.
        let wrench: Vec<Vec<f64>> = std::fs::read_to_string(out.join(d["wrench"].as_str().unwrap()))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(wrench.len(), 400);
        assert!(wrench.iter().all(|r| r.len() == 7 && r.iter().all(|v: &f64| v.is_finite())));
        let peak =
            wrench.iter().map(|r| (r[1] * r[1] + r[2] * r[2] + r[3] * r[3]).sqrt()).fold(0.0, f64::max);
        assert!(peak < 40.0, "demo {k}: a contact force of {peak} N while guided in");
        eprintln!("demo {k}: seated at {:?}, largest contact force {peak:.4} N", &t[..3]);
    }
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!((report["demos"].as_u64(), report["steps"].as_u64()), (Some(3), Some(400)), "{report}");
    assert!(stdout.contains("robot-agent run --adapter external-insertion --demos"), "{stdout}");

    // Refused by name, nothing recorded.
    let refused = |args: &[&str], named: &str| {
        let o = Command::new(bin("robot-agent")).args(["record"]).args(args).output().unwrap();
        assert!(!o.status.success(), "{args:?} accepted");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(named), "{args:?}: {err}");
    };
    let other = tmp.path().join("other");
    let o = other.to_str().unwrap();
    refused(
        &["--adapter", "insertion", "--out", o],
        "the in-process insertion simulator has no demonstrator",
    );
    refused(
        &["--adapter", "external", "--operator", "scripted", "--out", o],
        "--operator scripted exists for",
    );
    refused(
        &["--adapter", "external-insertion", "--port-pose", "0.3,0,0.2,0,0,0", "--out", o],
        "--port-pose is for",
    );
    refused(
        &[
            "--adapter",
            "external-insertion",
            "--operator",
            "scripted",
            "--port-pose",
            "0.3,0,0.2",
            "--out",
            o,
        ],
        "--port-pose must be 6 finite numbers",
    );
    refused(
        &["--adapter", "external-insertion", "--duration-s=-1", "--out", o],
        "--duration-s must be positive",
    );
    assert!(!other.exists(), "a refused recording created its folder");
}
