//! The insertion over a real arm model in a real physics engine, through the real processes:
//! `robot-agent run --adapter external-insertion` drives `sim-arm run` (the Franka Emika Panda in
//! MuJoCo under its impedance controller, in real time, in its own process) through `TargetPose`
//! / `RobotStateReport` on a real Zenoh session.
//!
//! Checked: two episodes run to their end without a fault; the agent's poses are the arm's
//! measured ones (they trail its commands) and carry the arm's F/T wrench; the agent's targets
//! acknowledge the arm's reflex count; the agent exits cleanly. (Training over the arm is the
//! launcher's `--robot mujoco-panda`, not here.)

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
