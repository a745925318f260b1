//! The `external` adapter over real processes: `robot-agent run --adapter external` drives the
//! reference controller `robot-agent point-mass` (an impedance-controlled point mass at 1 kHz in
//! its own process) through `TargetPose` / `RobotStateReport` on a real Zenoh session.
//!
//! Checked: the agent's executed poses are the controller's measurements (they trail the
//! commanded targets, as an impedance law does, but stay close); killing the controller makes the
//! agent report `Fault` (stale state) and stop commanding; a restarted controller plus the
//! operator's `Start` lets the agent finish its episodes and exit cleanly.

use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::{decode, encode, Body, CommandKind, CommandTarget, Envelope, Header, Phase};
use kgrl_tests::{bin, wait_until, Proc};
use zenoh::Wait;

/// The controller connects to the agent; it also listens on `own` so that the test can see its
/// reports (peers do not forward each other's traffic).
fn controller(agent: &str, own: &str) -> Proc {
    Proc(
        Command::new(bin("robot-agent"))
            .args(["point-mass", "--robot-id", "r7", "--connect", agent, "--listen", own, "--prefix", "ext"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

#[derive(Default)]
struct Seen {
    episodes: Vec<kgrl_protocol::EpisodeSummary>,
    targets: u64,
    reports: u64,
    /// Largest and smallest |measured − commanded| over the agent's states.
    max_lag: f64,
    min_lag: f64,
    states: u64,
    phase: Option<Phase>,
    fault: Option<String>,
}

#[test]
fn the_agent_drives_an_impedance_controller_and_stops_on_a_stale_state() {
    let port = kgrl_session::free_loopback_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let ctrl_endpoint = format!("tcp/127.0.0.1:{}", kgrl_session::free_loopback_port().unwrap());
    let mut agent = Proc(
        Command::new(bin("robot-agent"))
            .args(["run", "--adapter", "external", "--robot-id", "r7", "--agent-id", "x1", "--episodes", "3"])
            // KGRL: the random policy's offsets stay within a few cm (EU-KGRL's reach ~0.5 m after t_s).
            .args(["--method", "kgrl"])
            .args(["--rate-hz", "200", "--free-running", "--status-every-s", "0.1", "--ack-grace-s", "0"])
            .args(["--listen", &endpoint, "--prefix", "ext"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut ctrl = controller(&endpoint, &ctrl_endpoint);
    let mut cfg = kgrl_session::ConnectArgs::connecting(&endpoint);
    cfg.connect.push(ctrl_endpoint.clone());
    cfg.prefix = "ext".into();
    let keys = cfg.key_space().unwrap();
    let session = cfg.open_blocking().unwrap();
    let seen = Arc::new(Mutex::new(Seen { min_lag: f64::INFINITY, ..Seen::default() }));
    let mut subs = Vec::new();
    for key in [
        keys.agent_episodes("x1").unwrap(),
        keys.agent_status("x1").unwrap(),
        keys.agent_state("x1").unwrap(),
        keys.robot_target("r7").unwrap(),
        keys.robot_state("r7").unwrap(),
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
                            s.fault = st.fault;
                        }
                        Body::AgentState(st) => {
                            let lag = st
                                .pose
                                .iter()
                                .zip(&st.commanded_pose)
                                .map(|(p, c)| (p - c).powi(2))
                                .sum::<f64>()
                                .sqrt();
                            s.max_lag = s.max_lag.max(lag);
                            s.min_lag = s.min_lag.min(lag);
                            s.states += 1;
                        }
                        Body::TargetPose(_) => s.targets += 1,
                        Body::RobotStateReport(_) => s.reports += 1,
                        _ => {}
                    }
                })
                .wait()
                .unwrap(),
        );
    }

    wait_until("the first episode", Duration::from_secs(60), || !seen.lock().unwrap().episodes.is_empty());
    {
        let s = seen.lock().unwrap();
        let e = &s.episodes[0];
        assert!(e.length > 0 && e.length <= 450, "episode length {}", e.length);
        assert_eq!(e.target_estimate.len(), 2);
        assert!(s.reports > 500, "only {} robot state reports", s.reports);
        assert!(s.targets as u32 >= e.length, "{} targets for a {}-step episode", s.targets, e.length);
        assert!(s.states > 0);
        // Measured poses come from the controller: they trail the targets (each is measured one
        // 5 ms period after its target was sent, by an impedance law with D/K = 0.04 s), but stay
        // within a few centimetres of them.
        assert!(s.min_lag > 0.0, "executed pose equals the commanded one exactly: not a measurement");
        assert!(s.max_lag < 0.15, "the point mass trails its targets by {:.3} m", s.max_lag);
        eprintln!("lag of the measured pose behind the target: {:.2e} … {:.3} m", s.min_lag, s.max_lag);
    }

    // Kill the controller mid-run: a stale state is a fault; the agent stops commanding.
    ctrl.0.kill().unwrap();
    ctrl.0.wait().unwrap();
    wait_until("a Fault status", Duration::from_secs(10), || {
        seen.lock().unwrap().phase == Some(Phase::Fault)
    });
    let fault = seen.lock().unwrap().fault.clone().unwrap_or_default();
    assert!(fault.contains("stale"), "fault text: {fault}");
    std::thread::sleep(Duration::from_millis(300));
    let targets = seen.lock().unwrap().targets;
    std::thread::sleep(Duration::from_millis(700));
    assert_eq!(seen.lock().unwrap().targets, targets, "targets were sent after the fault");
    assert!(agent.0.try_wait().unwrap().is_none(), "a faulted agent waits for the operator");

    // A new controller and the operator's Start: the agent resets the robot and finishes.
    let ctrl = controller(&endpoint, &ctrl_endpoint);
    let start = Envelope::new(
        Header::new("operator", 1),
        Body::Command(kgrl_protocol::Command {
            target: CommandTarget::Agent("x1".into()),
            kind: CommandKind::Start,
        }),
    );
    session.put(keys.agent_command("x1").unwrap(), encode(&start).unwrap()).wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(90);
    let status = loop {
        if let Some(st) = agent.0.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < deadline, "agent did not finish after the restart");
        std::thread::sleep(Duration::from_millis(50));
    };
    drop(ctrl);
    assert!(status.success(), "agent exited with {status}");
    let s = seen.lock().unwrap();
    assert_eq!(s.episodes.len(), 3, "three finished episodes are summarised");
    let ids: Vec<u64> = s.episodes.iter().map(|e| e.episode_id).collect();
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "episode ids {ids:?}");
    assert_eq!(ids, [0, 2, 3], "the faulted episode 1 keeps its id and is not summarised");
}
