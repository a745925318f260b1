//! `robot-agent run --adapter ros2` against a fake ROS 2 robot that shares no code with the agent:
//! a Python node (`tests/ros2/fake_robot.py`) whose messages and type hashes are the `rosbags`
//! package's and whose transport is the `eclipse-zenoh` package's (implementations nobody here
//! wrote), with rmw_zenoh's keys, attachments and liveliness tokens written in it from rmw_zenoh's
//! format, around a point mass under an impedance law, a Zenoh peer as rmw_zenoh's nodes are, and the
//! agent as a client of a Zenoh router on loopback standing in for `rmw_zenohd`. A training run
//! goes through ROS 2 messages end to end.
//!
//! Checked: the agent's episodes run on the poses the node publishes (they trail the targets);
//! every target the node receives deserialises with rosbags and serialises back to the very
//! bytes sent, carries rmw_zenoh's attachment with a growing sequence number, is in `base_link`
//! at the height and orientation the robot had; the agent's node, subscription and publisher are
//! in the ROS graph as rmw_zenoh declares them; poses in the wrong frame and truncated CDR from a
//! hostile publisher are refused by name; a node that goes silent is a stale state (`Fault`, no
//! more targets), and a new node plus the operator's `Start` lets the agent finish.
//!
//! What this does not check: a real ROS 2 installation (`ros2 topic echo` on a Jazzy host with
//! rmw_zenoh); none was available here.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::{decode, encode, Body, CommandKind, CommandTarget, Envelope, Header, Phase};
use kgrl_tests::{bin, wait_until, Proc};
use zenoh::Wait;

/// A Zenoh router on loopback, standing in for `rmw_zenohd`, and its endpoint.
fn ros_router() -> (zenoh::Session, String) {
    let endpoint = format!("tcp/127.0.0.1:{}", kgrl_session::free_loopback_port().unwrap());
    let mut config = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"router\"".to_string()),
        ("listen/endpoints", format!("[\"{endpoint}\"]")),
        ("scouting/multicast/enabled", "false".into()),
    ] {
        config.insert_json5(k, &v).unwrap();
    }
    (zenoh::open(config).wait().unwrap(), endpoint)
}

/// Starts `tests/ros2/fake_robot.py` (with `extra` flags: `--junk`, `--wrench`, `--camera-info`)
/// behind `router`; returns it with its stop file and report path.
fn fake_robot(router: &str, dir: &Path, name: &str, extra: &[&str]) -> (Proc, PathBuf, PathBuf) {
    let root = kgrl_tests::repo_root();
    let (stop, report) = (dir.join(format!("{name}.stop")), dir.join(format!("{name}.json")));
    let mut cmd = Command::new(root.join(".venv/bin/python"));
    cmd.arg(root.join("tests/ros2/fake_robot.py"))
        .args(["--connect", router, "--stop-file"])
        .arg(&stop)
        .arg("--report")
        .arg(&report)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    let p = Proc(cmd.spawn().expect(
        "running tests/ros2/fake_robot.py with the venv's python (scripts/setup.sh installs rosbags and eclipse-zenoh)",
    ));
    (p, stop, report)
}

/// Asks the node to stop and reads its report.
fn stop(mut node: Proc, stop: &Path, report: &Path) -> serde_json::Value {
    std::fs::write(stop, b"").unwrap();
    let status = node.wait_exit(Duration::from_secs(30));
    assert!(status.success(), "fake_robot.py exited with {status}");
    serde_json::from_slice(&std::fs::read(report).unwrap()).unwrap()
}

#[derive(Default)]
struct Seen {
    episodes: Vec<kgrl_protocol::EpisodeSummary>,
    phase: Option<Phase>,
    fault: Option<String>,
    /// Largest and smallest |measured − commanded| over the agent's states, and the largest
    /// |measured| (a pose from the hostile publisher would be 5 m out).
    max_lag: f64,
    min_lag: f64,
    max_reach: f64,
    states: u64,
    targets: u64,
}

#[test]
fn the_agent_trains_over_ros2_topics_of_a_node_it_did_not_write() {
    let (router, router_ep) = ros_router();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("agent.log");
    let mut agent = Proc(
        Command::new(bin("robot-agent"))
            .args(["run", "--adapter", "ros2", "--agent-id", "x1", "--episodes", "3", "--method", "kgrl"])
            .args(["--rate-hz", "100", "--free-running", "--status-every-s", "0.1", "--ack-grace-s", "0"])
            // A client of the ROS side's router, as a Zenoh application beside rmw_zenoh's peers.
            .args(["--connect", &router_ep, "--mode", "client", "--prefix", "r2"])
            .env("RUST_LOG", "info,zenoh=warn")
            .stdout(std::fs::File::create(&log).unwrap())
            .stderr(std::fs::OpenOptions::new().append(true).open(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let (node, node_stop, node_report) = fake_robot(&router_ep, dir.path(), "robot", &["--junk"]);

    let keys = kgrl_protocol::KeySpace::new("r2").unwrap();
    let seen = Arc::new(Mutex::new(Seen { min_lag: f64::INFINITY, ..Seen::default() }));
    let mut subs = Vec::new();
    for key in [
        keys.agent_episodes("x1").unwrap(),
        keys.agent_status("x1").unwrap(),
        keys.agent_state("x1").unwrap(),
    ] {
        let s = seen.clone();
        subs.push(
            router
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
                            let reach = st.pose.iter().map(|p| p * p).sum::<f64>().sqrt();
                            s.max_lag = s.max_lag.max(lag);
                            s.min_lag = s.min_lag.min(lag);
                            s.max_reach = s.max_reach.max(reach);
                            s.states += 1;
                        }
                        _ => {}
                    }
                })
                .wait()
                .unwrap(),
        );
    }
    let s = seen.clone();
    subs.push(
        router
            .declare_subscriber("0/target_frame/**")
            .callback(move |_| s.lock().unwrap_or_else(|p| p.into_inner()).targets += 1)
            .wait()
            .unwrap(),
    );

    let deadline = Instant::now() + Duration::from_secs(90);
    while seen.lock().unwrap().episodes.is_empty() {
        assert!(
            Instant::now() < deadline,
            "no episode over ROS 2 in 90 s; the agent's log:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let report = stop(node, &node_stop, &node_report);
    eprintln!(
        "fake robot: {} targets received, {} poses published, {} refusable messages sent",
        report["targets"], report["poses_published"], report["junk_published"]
    );
    {
        let s = seen.lock().unwrap();
        let e = &s.episodes[0];
        assert!(e.length > 0, "episode length {}", e.length);
        // The executed poses are the node's measurements: they trail the targets but stay close,
        // and none is the hostile publisher's pose 5 m out.
        assert!(s.min_lag > 0.0, "executed pose equals the commanded one: not a measurement");
        assert!(s.max_lag < 0.15, "the robot trails its targets by {:.3} m", s.max_lag);
        assert!(
            s.max_reach < 4.0,
            "an executed pose {:.2} m from the base: a refused pose (5, 5) was used",
            s.max_reach
        );
    }
    // What the ROS side received.
    let n = |k: &str| report[k].as_u64().unwrap();
    assert!(n("targets") as u32 >= seen.lock().unwrap().episodes[0].length, "{report}");
    assert_eq!(n("target_bytes_mismatch"), 0, "rosbags re-serialises every target to the bytes sent");
    assert_eq!(n("target_decode_errors"), 0);
    assert_eq!(n("bad_attachments"), 0);
    assert_eq!(n("sequence_not_increasing"), 0);
    assert_eq!(report["target_frames"], serde_json::json!(["base_link"]));
    // The 2-D scene moves the tool in the base's xy-plane at the height and orientation the
    // robot had when the agent first heard it: z 0.3, the tool pointing down.
    for z in report["target_z"].as_array().unwrap() {
        assert!((z.as_f64().unwrap() - 0.3).abs() < 0.01, "target z {z}");
    }
    for q in report["target_orientations"].as_array().unwrap() {
        let q: Vec<f64> = q.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert!((q[0].abs() - 1.0).abs() < 1e-3 && q[3].abs() < 0.05, "target orientation {q:?}");
    }
    assert!(n("junk_published") > 5, "{report}");
    // The agent's node in the ROS graph, as rmw_zenoh declares a node, a subscription and a
    // publisher (the types and hashes the node computed with rosbags).
    let tokens: Vec<String> =
        report["agent_tokens"].as_array().unwrap().iter().map(|t| t.as_str().unwrap().to_string()).collect();
    let has = |kind: &str, tail: &str| {
        tokens.iter().any(|t| t.contains(&format!("/{kind}/%/%/kgrl_agent_x1")) && t.contains(tail))
    };
    assert!(tokens.iter().any(|t| t.ends_with("/NN/%/%/kgrl_agent_x1")), "{tokens:?}");
    let pose_key = report["keys"]["pose"].as_str().unwrap();
    let hash = pose_key.rsplit('/').next().unwrap();
    assert!(
        has("MS", &format!("%current_pose/geometry_msgs::msg::dds_::PoseStamped_/{hash}/")),
        "{tokens:?}"
    );
    assert!(
        has("MP", &format!("%target_frame/geometry_msgs::msg::dds_::PoseStamped_/{hash}/")),
        "{tokens:?}"
    );
    let agent_log = std::fs::read_to_string(&log).unwrap();
    assert!(
        agent_log
            .contains("refused a message on the pose topic: pose in frame `world`, expected `base_link`"),
        "{agent_log}"
    );
    assert!(
        agent_log.contains("refused a message on the pose topic: PoseStamped does not decode"),
        "{agent_log}"
    );

    // The node went silent: a stale state, the agent stops commanding.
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

    // A new node and the operator's Start: the agent resets the robot and finishes.
    let (node, node_stop, node_report) = fake_robot(&router_ep, dir.path(), "robot2", &[]);
    let start = Envelope::new(
        Header::new("operator", 1),
        Body::Command(kgrl_protocol::Command {
            target: CommandTarget::Agent("x1".into()),
            kind: CommandKind::Start,
        }),
    );
    router.put(keys.agent_command("x1").unwrap(), encode(&start).unwrap()).wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(st) = agent.0.try_wait().unwrap() {
            break st;
        }
        assert!(
            Instant::now() < deadline,
            "agent did not finish after the restart:\n{}",
            std::fs::read_to_string(&log).unwrap()
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let report = stop(node, &node_stop, &node_report);
    assert!(status.success(), "agent exited with {status}");
    assert_eq!(report["target_bytes_mismatch"].as_u64(), Some(0));
    assert_eq!(seen.lock().unwrap().episodes.len(), 3, "three finished episodes are summarised");
}

/// `--adapter ros2-insertion`: the 6-D insertion over the same node publishing a
/// `WrenchStamped` too (its orientation follows the target at once). One episode runs to its end
/// on the node's poses and wrenches; every 6-D target survives rosbags' round trip byte for byte.
#[test]
fn the_insertion_runs_over_ros2_with_a_wrench() {
    let (_router, router_ep) = ros_router();
    let dir = tempfile::tempdir().unwrap();
    let (node, stop_file, report_file) = fake_robot(&router_ep, dir.path(), "robot", &["--wrench"]);
    let log = dir.path().join("agent.log");
    let mut agent = Proc(
        Command::new(bin("robot-agent"))
            .args([
                "run",
                "--adapter",
                "ros2-insertion",
                "--agent-id",
                "x2",
                "--episodes",
                "1",
                "--method",
                "kgrl",
            ])
            .args([
                "--free-running",
                "--ack-grace-s",
                "0",
                "--connect",
                &router_ep,
                "--mode",
                "client",
                "--prefix",
                "r3",
            ])
            .env("RUST_LOG", "info,zenoh=warn")
            .stdout(std::fs::File::create(&log).unwrap())
            .stderr(std::fs::OpenOptions::new().append(true).open(&log).unwrap())
            .spawn()
            .unwrap(),
    );
    let status = agent.wait_exit(Duration::from_secs(120));
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "agent exited with {status}:\n{text}");
    assert!(text.contains("episode 1/1"), "{text}");
    assert!(text.contains("wrench /ft_sensor_wrench in `tool0`"), "{text}");
    let report = stop(node, &stop_file, &report_file);
    assert!(report["targets"].as_u64().unwrap() > 100, "{}", report["targets"]);
    assert_eq!(report["target_bytes_mismatch"].as_u64(), Some(0));
    assert_eq!(report["bad_attachments"].as_u64(), Some(0));
    // The insertion commands orientations too: they change over the episode.
    let qs = report["target_orientations"].as_array().unwrap();
    let w: Vec<f64> = qs.iter().map(|q| q[3].as_f64().unwrap()).collect();
    let spread =
        w.iter().cloned().fold(f64::NEG_INFINITY, f64::max) - w.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(spread > 1e-4, "the targets' orientation never changed (w spread {spread})");
}

/// `vision ros2-camera-info`: a camera's calibration read from the node's
/// `sensor_msgs/msg/CameraInfo` (rosbags' CDR) becomes a calibration file the vision host loads;
/// a topic nobody publishes is named after the timeout.
#[test]
fn a_camera_info_from_ros2_becomes_the_vision_hosts_calibration() {
    let (_router, router_ep) = ros_router();
    let dir = tempfile::tempdir().unwrap();
    let (node, stop_file, report_file) = fake_robot(&router_ep, dir.path(), "robot", &["--camera-info"]);
    let out = dir.path().join("cam0.yaml");
    let run = |topic: &str, timeout: &str| {
        Command::new(bin("vision"))
            .args(["--connect", &router_ep, "--mode", "client"])
            .args(["ros2-camera-info", "--topic", topic, "--timeout-s", timeout, "--out"])
            .arg(&out)
            .output()
            .unwrap()
    };
    let ok = run("/camera/camera_info", "30");
    let stdout = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success(), "{stdout}{}", String::from_utf8_lossy(&ok.stderr));
    let calib = kgrl_vision::calibration::load_calibration(&out).expect("the vision host reads it");
    let c = &calib.camera;
    assert_eq!((c.fx, c.fy, c.cx, c.cy, c.size), (535.92, 535.92, 342.28, 235.57, (640, 480)));
    assert_eq!(c.distortion, vec![-0.2866, 0.0847, 0.0013, -0.0003, 0.0]);
    let missing = run("/nobody/camera_info", "1");
    assert!(!missing.status.success());
    let err = String::from_utf8_lossy(&missing.stderr);
    assert!(err.contains("no sensor_msgs/msg/CameraInfo on /nobody/camera_info"), "{err}");
    stop(node, &stop_file, &report_file);
}
