//! `kgrl ros2-bridge` end to end: the real bridge process between a fleet session and a Zenoh
//! router standing in for `rmw_zenohd` (rmw_zenoh's router is a plain Zenoh router), both opened
//! by this test over loopback. What a ROS 2 Jazzy node on rmw_zenoh would see is checked on the
//! router's side: the node's and each publisher's liveliness token, the data keys, the CDR
//! payloads and the attachments (sequence numbers counting from 1, the publisher's gid). Bad
//! fleet messages are refused with their reason and counted; on SIGTERM the bridge exits 0 and
//! its tokens go away.
//!
//! No ROS 2 installation runs here: the byte layouts are pinned against independent
//! implementations in `deploy/src/ros2/{cdr,rmw_zenoh}.rs`.

use std::io::Read;
use std::process::Stdio;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use kgrl_protocol::{
    encode, AgentState, Body, Command, CommandKind, CommandTarget, Envelope, Header, Phase,
    PoseWithCovariance,
};
use kgrl_ros2::cdr::{PoseStamped, PoseWithCovarianceStamped, RosHeader, RosPose, Time};
use kgrl_ros2::rmw_zenoh::{self, NodeIdentity, PublisherQos};
use kgrl_tests::{bin, wait_until, Proc};
use zenoh::sample::SampleKind;
use zenoh::Wait;

#[derive(Debug, Clone)]
struct RosSample {
    key: String,
    payload: Vec<u8>,
    attachment: Option<Vec<u8>>,
}

fn estimate(stamp_ns: u64) -> PoseWithCovariance {
    let mut covariance = vec![0.0; 36];
    for (i, v) in [1e-4, 4e-4, 9e-4, 0.01, 0.04, 0.09].into_iter().enumerate() {
        covariance[i * 7] = v;
    }
    covariance[1] = 2e-5;
    covariance[6] = 2e-5;
    PoseWithCovariance {
        frame_id: "robot_base".into(),
        stamp_ns,
        position: [0.5, -0.02, 0.11],
        orientation: [0.0, 0.0, 0.0, 1.0],
        covariance,
        frames_used: 10,
        camera_id: "cam-0".into(),
        object_id: "rj45".into(),
    }
}

fn agent_state(commanded_pose: Vec<f64>) -> AgentState {
    AgentState {
        agent_id: "a0".into(),
        episode_id: 2,
        step: 40,
        pose: commanded_pose.clone(),
        commanded_pose,
        wrench: None,
        zeta: vec![0.0; 6],
        phase: Phase::Running,
    }
}

fn wire(header: Header, body: Body) -> Vec<u8> {
    encode(&Envelope::new(header, body)).unwrap()
}

#[test]
fn poses_reach_the_ros_side_as_rmw_zenoh_topics_and_bad_input_is_refused() {
    let port = || kgrl_session::free_loopback_port().unwrap();
    let (fleet_port, ros_port) = (port(), port());

    // The ROS 2 side: a Zenoh router on loopback, as `rmw_zenohd` is.
    let mut ros_config = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"router\"".to_string()),
        ("listen/endpoints", format!("[\"tcp/127.0.0.1:{ros_port}\"]")),
        ("scouting/multicast/enabled", "false".into()),
    ] {
        ros_config.insert_json5(k, &v).unwrap();
    }
    let ros = zenoh::open(ros_config).wait().unwrap();
    let samples: Arc<Mutex<Vec<RosSample>>> = Arc::default();
    let tokens: Arc<Mutex<Vec<(SampleKind, String)>>> = Arc::default();
    let (s, t) = (samples.clone(), tokens.clone());
    let _data = ros
        .declare_subscriber("0/**")
        .callback(move |x| {
            s.lock().unwrap().push(RosSample {
                key: x.key_expr().to_string(),
                payload: x.payload().to_bytes().to_vec(),
                attachment: x.attachment().map(|a| a.to_bytes().to_vec()),
            })
        })
        .wait()
        .unwrap();
    let _graph = ros
        .liveliness()
        .declare_subscriber("@ros2_lv/0/**")
        .history(true)
        .callback(move |x| t.lock().unwrap().push((x.kind(), x.key_expr().to_string())))
        .wait()
        .unwrap();

    // The fleet: a peer the bridge connects to, under the prefix `rosbr`.
    let mut fleet_args = kgrl_session::ConnectArgs::listening(&format!("tcp/127.0.0.1:{fleet_port}"));
    fleet_args.prefix = "rosbr".into();
    let keys = fleet_args.key_space().unwrap();
    let fleet = fleet_args.open_blocking().unwrap();

    let mut bridge = Proc::spawn(
        std::process::Command::new(bin("kgrl"))
            .args(["ros2-bridge", "--prefix", "rosbr", "--agent-frame-id", "task"])
            .args(["--connect", &format!("tcp/127.0.0.1:{fleet_port}")])
            .args(["--ros-connect", &format!("tcp/127.0.0.1:{ros_port}")])
            .env("RUST_LOG", "info,zenoh=warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    );

    // The node appears in the ROS graph.
    let node_token = || {
        tokens
            .lock()
            .unwrap()
            .iter()
            .find(|(k, t)| *k == SampleKind::Put && t.contains("/NN/"))
            .map(|(_, t)| t.clone())
    };
    wait_until("the bridge's node token", Duration::from_secs(30), || node_token().is_some());
    let node_token = node_token().unwrap();
    let parts: Vec<&str> = node_token.split('/').collect();
    assert_eq!(parts.len(), 9, "{node_token}");
    let identity = NodeIdentity {
        domain_id: 0,
        zid: parts[2].to_string(),
        node_id: 0,
        namespace: "/rosbr".into(),
        name: "kgrl_bridge".into(),
        enclave: "/".into(),
    };
    assert_eq!(node_token, identity.node_token());
    assert_eq!(node_token, format!("@ros2_lv/0/{}/0/0/NN/%/%rosbr/kgrl_bridge", parts[2]));

    // A vision estimate, put until the bridge (which subscribes after declaring its node) has
    // forwarded one.
    let target_key = keys.vision_target("cam-0", "rj45").unwrap();
    let stamp = 1_765_636_800_250_000_000;
    let mut seq = 0;
    wait_until("the first pose on the ROS side", Duration::from_secs(30), || {
        seq += 1;
        fleet
            .put(&target_key, wire(Header::new("vision", seq), Body::PoseWithCovariance(estimate(stamp))))
            .wait()
            .unwrap();
        !samples.lock().unwrap().is_empty()
    });

    // Refused: garbage on the vision key, the wrong kind on an agent key, a pose no ROS message
    // of the bridge carries. Then a 6-D commanded pose and one more estimate.
    let state_key = keys.agent_state("a0").unwrap();
    fleet.put(&target_key, vec![0xde, 0xad, 0xbe, 0xef]).wait().unwrap();
    let wrong_kind = Command { target: CommandTarget::All, kind: CommandKind::Stop };
    fleet.put(&state_key, wire(Header::new("operator", 1), Body::Command(wrong_kind))).wait().unwrap();
    fleet
        .put(&state_key, wire(Header::new("a0", 2), Body::AgentState(agent_state(vec![0.1; 3]))))
        .wait()
        .unwrap();
    let commanded = vec![0.4, 0.05, 0.2, 0.3, -0.1, 0.05];
    let mut state_header = Header::new("a0", 3);
    state_header.stamp_ns = 1_765_636_801_000_000_007;
    fleet
        .put(&state_key, wire(state_header, Body::AgentState(agent_state(commanded.clone()))))
        .wait()
        .unwrap();
    fleet
        .put(
            &target_key,
            wire(Header::new("vision", seq + 1), Body::PoseWithCovariance(estimate(stamp + 1_000_000_000))),
        )
        .wait()
        .unwrap();

    let vision_topic = "/rosbr/vision/cam_0/rj45/pose";
    let agent_topic = "/rosbr/agent/a0/commanded_pose";
    let vision_key = rmw_zenoh::topic_key(0, vision_topic, &rmw_zenoh::POSE_WITH_COVARIANCE_STAMPED);
    let agent_key = rmw_zenoh::topic_key(0, agent_topic, &rmw_zenoh::POSE_STAMPED);
    assert_eq!(
        agent_key,
        "0/rosbr/agent/a0/commanded_pose/geometry_msgs::msg::dds_::PoseStamped_/\
         RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    );
    let on = |key: &str| -> Vec<RosSample> {
        samples.lock().unwrap().iter().filter(|s| s.key == key).cloned().collect()
    };
    wait_until("the commanded pose on the ROS side", Duration::from_secs(10), || !on(&agent_key).is_empty());
    let n_vision = seq as usize + 1;
    // The last estimate has its own stamp; estimates arrive in the order they were put (the two
    // subscriptions interleave in any order, so the agent's pose may come after it).
    let is_last = |s: &RosSample| {
        PoseWithCovarianceStamped::from_cdr(&s.payload).is_ok_and(|m| m.header.stamp.sec == 1_765_636_801)
    };
    wait_until("the last estimate on the ROS side", Duration::from_secs(10), || {
        on(&vision_key).iter().any(is_last)
    });
    let all = samples.lock().unwrap().clone();
    assert!(
        all.iter().all(|s| s.key == vision_key || s.key == agent_key),
        "{:?}",
        all.iter().map(|s| &s.key).collect::<Vec<_>>()
    );

    // Payloads: the fleet messages, field for field.
    let vision = on(&vision_key);
    assert!(vision.len() <= n_vision);
    assert!(is_last(vision.last().unwrap()), "the last estimate put is the last one forwarded");
    for (i, s) in vision.iter().enumerate() {
        let msg = PoseWithCovarianceStamped::from_cdr(&s.payload).unwrap();
        let est = estimate(stamp);
        let sec = if i + 1 == vision.len() { 1_765_636_801 } else { 1_765_636_800 };
        assert_eq!(
            msg.header,
            RosHeader { stamp: Time { sec, nanosec: 250_000_000 }, frame_id: "robot_base".into() }
        );
        assert_eq!(msg.pose, RosPose { position: est.position, orientation: est.orientation });
        assert_eq!(msg.covariance.to_vec(), est.covariance);
    }
    let agent = on(&agent_key);
    assert_eq!(agent.len(), 1);
    let msg = PoseStamped::from_cdr(&agent[0].payload).unwrap();
    assert_eq!(
        msg.header,
        RosHeader { stamp: Time { sec: 1_765_636_801, nanosec: 7 }, frame_id: "task".into() }
    );
    assert_eq!(msg.pose.position, [0.4, 0.05, 0.2]);
    assert_eq!(msg.pose.orientation, kgrl_ros2::bridge::quaternion_zyx(0.3, -0.1, 0.05));

    // Publisher tokens, and attachments carrying each publisher's gid and a count from 1.
    let qos = PublisherQos::default();
    let tokens_now: Vec<String> = tokens.lock().unwrap().iter().map(|(_, t)| t.clone()).collect();
    let vision_token =
        identity.publisher_token(1, vision_topic, &rmw_zenoh::POSE_WITH_COVARIANCE_STAMPED, &qos);
    let agent_token = identity.publisher_token(2, agent_topic, &rmw_zenoh::POSE_STAMPED, &qos);
    assert!(tokens_now.contains(&vision_token), "{vision_token} not in {tokens_now:?}");
    assert!(tokens_now.contains(&agent_token), "{agent_token} not in {tokens_now:?}");
    for (samples, token) in [(&vision, &vision_token), (&agent, &agent_token)] {
        for (i, s) in samples.iter().enumerate() {
            let (n, source_ns, gid) =
                rmw_zenoh::parse_attachment(s.attachment.as_ref().expect("an attachment")).unwrap();
            assert_eq!(n, i as i64 + 1, "sequence numbers count from 1 without gaps");
            assert!(source_ns > 1_700_000_000_000_000_000, "source timestamp is wall-clock ns: {source_ns}");
            assert_eq!(gid, rmw_zenoh::gid(token));
        }
    }

    // SIGTERM: a clean exit, the refusals counted and named, the tokens gone.
    bridge.terminate();
    let status = bridge.wait_exit(Duration::from_secs(20));
    let (mut out, mut err) = (String::new(), String::new());
    bridge.0.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    bridge.0.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    assert!(status.success(), "bridge exited {status}\n{out}\n{err}");
    let log = format!("{out}{err}");
    let refusals: Vec<&str> = log.lines().filter(|l| l.contains("ros2-bridge refused a message")).collect();
    assert_eq!(refusals.len(), 3, "{log}");
    assert!(refusals.iter().any(|l| l.contains("not a valid protocol message")), "{log}");
    assert!(refusals.iter().any(|l| l.contains("Command where AgentState belongs")), "{log}");
    assert!(refusals.iter().any(|l| l.contains("commanded pose has 3 entries")), "{log}");
    let forwarded = vision.len() + agent.len();
    assert!(err.contains(&format!("ros2-bridge: {forwarded} forwarded, 3 refused, 2 topic(s)")), "{err}");
    wait_until("the bridge's tokens to be withdrawn", Duration::from_secs(10), || {
        let t = tokens.lock().unwrap();
        [&node_token, &vision_token, &agent_token]
            .iter()
            .all(|tok| t.iter().any(|(k, x)| *k == SampleKind::Delete && x == *tok))
    });
}
