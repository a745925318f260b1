//! The agent's target-estimate subscription over a real Zenoh session: estimates that fail the
//! protocol's checks (garbage, the wrong kind, a non-finite position, a covariance that is not
//! positive semi-definite, one that is not symmetric, one whose entries overflow a naive PSD
//! check) and estimates the agent's filter refuses (another frame, a capture time far in the
//! future, a replay of an earlier capture) are refused and counted — the count the agent's status
//! adds to `rejected_messages` — and never replace the latest good estimate.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use kgrl_protocol::{
    encode, encode_unvalidated, Body, Command, CommandKind, CommandTarget, Envelope, Header, KeySpace,
    PoseWithCovariance,
};
use kgrl_robot_agent::target::{EstimateFilter, TargetEstimates};
use zenoh::Wait;

fn estimate(x: f64) -> PoseWithCovariance {
    stamped(x, kgrl_protocol::now_ns())
}

fn stamped(x: f64, stamp_ns: u64) -> PoseWithCovariance {
    let mut covariance = vec![0.0; 36];
    for i in 0..6 {
        covariance[i * 7] = 1e-4;
    }
    PoseWithCovariance {
        frame_id: "robot_base".into(),
        stamp_ns,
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
    let session = kgrl_session::ConnectArgs::default().open_blocking().unwrap();
    let keys = KeySpace::new("targets").unwrap();
    let filter = EstimateFilter { frame_id: "robot_base".into(), max_clock_skew: Duration::from_secs(5) };
    let estimates = TargetEstimates::subscribe(&session, &keys, Some("cam0"), "port", filter).unwrap();
    let key = estimates.key().to_string();
    let first = estimate(0.5);
    let good =
        encode(&Envelope::new(Header::new("vision", 1), Body::PoseWithCovariance(first.clone()))).unwrap();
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
    // Symmetric, eigenvalues ±1e200: the sums of a check on the raw entries overflow to inf.
    let mut huge = estimate(0.7);
    huge.covariance[0] = 0.0;
    huge.covariance[1] = 1e200;
    huge.covariance[6] = 1e200;
    huge.covariance[7] = 0.0;
    let mut other_frame = estimate(0.7);
    other_frame.frame_id = "camera_optical".into();
    let future = stamped(0.7, kgrl_protocol::now_ns() + 3_600_000_000_000);
    let replayed = stamped(0.7, first.stamp_ns);
    let wire = |p: PoseWithCovariance| {
        encode(&Envelope::new(Header::new("vision", 9), Body::PoseWithCovariance(p))).unwrap()
    };
    let bad = [
        b"\x05not an estimate".to_vec(),
        raw(Body::Command(Command { target: CommandTarget::All, kind: CommandKind::Stop })),
        raw(Body::PoseWithCovariance(nan)),
        raw(Body::PoseWithCovariance(not_psd)),
        raw(Body::PoseWithCovariance(not_symmetric)),
        raw(Body::PoseWithCovariance(huge)),
        wire(other_frame),
        wire(future),
        wire(replayed),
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
