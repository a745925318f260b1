//! Hostile input at the vision host and the Rerun recorder, the two processes `hostile_input_e2e`
//! does not attack: the real `vision` (a synthetic camera) and `viz --save` over loopback Zenoh,
//! and this test with a direct link to each. Vision's "estimate now" queryable gets garbage,
//! another protocol version, the wrong kind and an oversized request: each is answered with an
//! error naming the problem, and vision goes on publishing. Viz, which hears everything under the
//! prefix, gets garbage, truncated, non-finite and non-PSD messages on the keys it records: it
//! refuses exactly those (its exit line counts them), goes on recording vision's estimates, and
//! both exit 0.

use std::io::Read;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use kgrl_protocol::{
    decode, encode, encode_unvalidated, AgentState, Body, Command as Cmd, CommandKind, CommandTarget,
    Envelope, EstimateRequest, Header, Phase, PoseWithCovariance, PROTOCOL_VERSION,
};
use kgrl_tests::{bin, wait_for_port, wait_until, Proc};
use zenoh::Wait;

#[path = "common/synthetic_camera.rs"]
mod synthetic_camera;

fn raw(body: Body) -> Vec<u8> {
    encode_unvalidated(&Envelope::new(Header::new("mallory", 1), body)).unwrap()
}

fn estimate() -> PoseWithCovariance {
    let mut covariance = vec![0.0; 36];
    for i in 0..6 {
        covariance[i * 7] = 1e-4;
    }
    PoseWithCovariance {
        frame_id: "robot_base".into(),
        stamp_ns: 1,
        position: [0.4, 0.1, 0.0],
        orientation: [0.0, 0.0, 0.0, 1.0],
        covariance,
        frames_used: 1,
        camera_id: "cam0".into(),
        object_id: "board".into(),
    }
}

#[test]
fn vision_and_viz_refuse_bad_input_name_it_and_keep_running() {
    let dir = tempfile::tempdir().unwrap();
    let cam0 = synthetic_camera::cam0_seeing_the_board(dir.path(), 20.0, [0.47, 0.1, 0.0], 20.0);
    std::fs::write(dir.path().join("vision.toml"), cam0).unwrap();
    let port = || kgrl_session::free_loopback_port().unwrap();
    let (vision_port, viz_port) = (port(), port());
    let (vision_ep, viz_ep) = (format!("tcp/127.0.0.1:{vision_port}"), format!("tcp/127.0.0.1:{viz_port}"));
    let mut vision = Proc::spawn(
        Command::new(bin("vision"))
            .arg("--settings")
            .arg(dir.path().join("vision.toml"))
            .args(["--listen", &vision_ep, "--prefix", "hv"])
            .current_dir(dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    );
    wait_for_port(vision_port, Duration::from_secs(30));
    let rrd = dir.path().join("hostile.rrd");
    let mut viz = Proc::spawn(
        Command::new(bin("viz"))
            .arg("--save")
            .arg(&rrd)
            .args(["--listen", &viz_ep, "--connect", &vision_ep, "--prefix", "hv"])
            .env("RUST_LOG", "info,zenoh=warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    );
    wait_for_port(viz_port, Duration::from_secs(30));

    let mut args = kgrl_session::ConnectArgs::connecting(&vision_ep);
    args.connect.push(viz_ep.clone());
    args.prefix = "hv".into();
    let keys = args.key_space().unwrap();
    let session = args.open_blocking().unwrap();
    let estimates: Arc<Mutex<usize>> = Arc::default();
    let e = estimates.clone();
    let target_key = keys.vision_target("cam0", "board").unwrap();
    let _sub = session
        .declare_subscriber(&target_key)
        .callback(move |s| {
            if let Ok(Envelope { body: Body::PoseWithCovariance(p), .. }) = decode(&s.payload().to_bytes()) {
                if p.camera_id == "cam0" {
                    *e.lock().unwrap() += 1;
                }
            }
        })
        .wait()
        .unwrap();
    wait_until("vision's estimates", Duration::from_secs(60), || *estimates.lock().unwrap() >= 5);

    // ---- vision's queryable ----------------------------------------------------------------------
    let estimate_key = keys.vision_estimate("cam0", "board").unwrap();
    let mut other_version = Envelope::new(
        Header::new("mallory", 1),
        Body::EstimateRequest(EstimateRequest { frames: 3, timeout_ms: 500 }),
    );
    other_version.header.version = PROTOCOL_VERSION + 1;
    let queries: Vec<(&str, Vec<u8>)> = vec![
        ("garbage", b"\x09\x09 not a request".to_vec()),
        ("another protocol version", encode_unvalidated(&other_version).unwrap()),
        ("the wrong kind", raw(Body::Command(Cmd { target: CommandTarget::All, kind: CommandKind::Stop }))),
        (
            "too many frames",
            raw(Body::EstimateRequest(EstimateRequest { frames: u32::MAX, timeout_ms: 500 })),
        ),
    ];
    for (what, payload) in &queries {
        let replies = session.get(&estimate_key).payload(payload.clone()).wait().unwrap();
        let reply = replies.recv_timeout(Duration::from_secs(10)).unwrap().expect("a reply");
        let err = reply.result().err().map(|e| e.payload().try_to_string().unwrap().into_owned());
        assert!(err.as_deref().is_some_and(|e| e.starts_with("bad request")), "{what}: {err:?}");
    }
    // A good request still gets an estimate.
    let good = encode(&Envelope::new(
        Header::new("tester", 1),
        Body::EstimateRequest(EstimateRequest { frames: 3, timeout_ms: 5000 }),
    ))
    .unwrap();
    let reply =
        session.get(&estimate_key).payload(good).wait().unwrap().recv_timeout(Duration::from_secs(10));
    let ok = reply.unwrap().expect("a reply").into_result().expect("an estimate");
    assert!(matches!(decode(&ok.payload().to_bytes()).unwrap().body, Body::PoseWithCovariance(_)));

    // ---- what viz records ----------------------------------------------------------------------
    let mut nan = estimate();
    nan.position[2] = f64::NAN;
    let mut not_psd = estimate();
    not_psd.covariance[14] = -1e-4;
    let state = AgentState {
        agent_id: "a0".into(),
        episode_id: 0,
        step: 1,
        pose: vec![0.0; 2],
        commanded_pose: vec![0.0; 2],
        wrench: None,
        zeta: vec![0.0; 2],
        phase: Phase::Running,
    };
    let state_bytes = encode(&Envelope::new(Header::new("a0", 1), Body::AgentState(state))).unwrap();
    let to_viz: Vec<(String, Vec<u8>)> = vec![
        (target_key.replace("cam0", "cam9"), raw(Body::PoseWithCovariance(nan))),
        (target_key.replace("cam0", "cam9"), raw(Body::PoseWithCovariance(not_psd))),
        (keys.agent_state("a0").unwrap(), state_bytes[..state_bytes.len() - 3].to_vec()),
        (keys.learner_metrics(), b"\x00\x01\x02 garbage".to_vec()),
        (keys.agent_status("a0").unwrap(), Vec::new()),
    ];
    for (key, bytes) in &to_viz {
        // Put once viz's subscription to the key has reached this session.
        let publisher = session.declare_publisher(key.clone()).wait().unwrap();
        wait_until(&format!("viz subscribed to {key}"), Duration::from_secs(20), || {
            publisher.matching_status().wait().unwrap().matching()
        });
        publisher.put(bytes.clone()).wait().unwrap();
    }
    let before = *estimates.lock().unwrap();
    wait_until("vision's estimates after the attack", Duration::from_secs(20), || {
        *estimates.lock().unwrap() >= before + 5
    });

    viz.terminate();
    let st = viz.wait_exit(Duration::from_secs(30));
    let mut out = String::new();
    viz.0.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    assert!(st.success(), "viz exited with {st}\n{out}");
    assert!(out.contains(&format!("refused {} message(s)", to_viz.len())), "{out}");
    let logged: u64 = out
        .split(" estimate(s)")
        .next()
        .and_then(|s| s.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no estimate count in viz's log:\n{out}"));
    assert!(logged >= 10, "viz recorded {logged} estimates\n{out}");
    assert!(std::fs::metadata(&rrd).unwrap().len() > 0);
    vision.terminate();
    assert!(vision.wait_exit(Duration::from_secs(30)).success(), "vision exits cleanly");
}
