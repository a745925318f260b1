//! The agent's target-estimate subscription over a real Zenoh session: estimates that fail the
//! protocol's checks (garbage, the wrong kind, a non-finite position, a covariance that is not
//! positive semi-definite, one that is not symmetric) are refused and counted — the count the
//! agent's status adds to `rejected_messages` — and never replace the latest good estimate.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use kgrl_protocol::{
    encode, encode_unvalidated, Body, Command, CommandKind, CommandTarget, Envelope, Header, KeySpace,
    PoseWithCovariance,
};
use kgrl_robot_agent::target::TargetEstimates;
use zenoh::Wait;

fn estimate(x: f64) -> PoseWithCovariance {
    let mut covariance = vec![0.0; 36];
    for i in 0..6 {
        covariance[i * 7] = 1e-4;
    }
    PoseWithCovariance {
        frame_id: "robot_base".into(),
        stamp_ns: 1,
        position: [x, 0.0, 0.1],
        orientation: [0.0, 0.0, 0.0, 1.0],
        covariance,
        frames_used: 5,
        camera_id: "cam0".into(),
        object_id: "port".into(),
    }
}

fn raw(body: Body) -> Vec<u8> {
    encode_unvalidated(&Envelope::new(Header::new("mallory", 1), body)).unwrap()
}

#[test]
fn bad_estimates_are_refused_counted_and_never_taken() {
    let session = zenoh::open(kgrl_deploy::ConnectArgs::default().zenoh_config().unwrap()).wait().unwrap();
    let keys = KeySpace::new("targets").unwrap();
    let estimates = TargetEstimates::subscribe(&session, &keys, Some("cam0"), "port").unwrap();
    let key = estimates.key().to_string();
    let good =
        encode(&Envelope::new(Header::new("vision", 1), Body::PoseWithCovariance(estimate(0.5)))).unwrap();
    session.put(&key, good).wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while estimates.fresh(Duration::from_secs(60)).is_none() {
        assert!(Instant::now() < deadline, "the good estimate never arrived");
        std::thread::sleep(Duration::from_millis(10));
    }

    let mut not_psd = estimate(0.7);
    not_psd.covariance[7] = -1e-4;
    let mut not_symmetric = estimate(0.7);
    not_symmetric.covariance[1] = 1e-5;
    let mut nan = estimate(0.7);
    nan.position[1] = f64::NAN;
    let bad = [
        b"\x05not an estimate".to_vec(),
        raw(Body::Command(Command { target: CommandTarget::All, kind: CommandKind::Stop })),
        raw(Body::PoseWithCovariance(nan)),
        raw(Body::PoseWithCovariance(not_psd)),
        raw(Body::PoseWithCovariance(not_symmetric)),
    ];
    for b in &bad {
        session.put(&key, b.clone()).wait().unwrap();
    }
    let rejected = estimates.rejected();
    let deadline = Instant::now() + Duration::from_secs(10);
    while rejected.load(Ordering::Relaxed) < bad.len() as u64 {
        assert!(
            Instant::now() < deadline,
            "only {} of {} refused",
            rejected.load(Ordering::Relaxed),
            bad.len()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(
        estimates.fresh(Duration::from_secs(60)).unwrap().position[0],
        0.5,
        "a refused estimate was taken"
    );
    // A last good one after them: all were handled in order by then, none counted twice.
    let last =
        encode(&Envelope::new(Header::new("vision", 2), Body::PoseWithCovariance(estimate(0.6)))).unwrap();
    session.put(&key, last).wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while estimates.fresh(Duration::from_secs(60)).unwrap().position[0] != 0.6 {
        assert!(Instant::now() < deadline, "the last good estimate never arrived");
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(rejected.load(Ordering::Relaxed), bad.len() as u64);
}
