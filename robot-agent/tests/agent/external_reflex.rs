//! The `external` adapter over a real Zenoh session, against a scripted controller: a collision
//! reflex the controller reports is one `Collision` for the agent (not a fault that waits for the
//! operator), acknowledged in the targets that follow; a report without the wrench a
//! force-torque adapter needs is refused.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::{decode_body, encode, Body, Envelope, Header, KeySpace, RobotStateReport};
use kgrl_robot_agent::external::{ExternalConfig, ExternalRobot};
use kgrl_robot_agent::task::{AdapterFault, HardwareAdapter};
use zenoh::Wait;

fn report(reflexes: u64, reflex_force_n: f64, wrench: Option<[f64; 6]>) -> RobotStateReport {
    RobotStateReport {
        robot_id: "arm".into(),
        pose: vec![0.5, 0.0, 0.2, 0.0, 0.0, 3.0],
        velocity: vec![0.0; 6],
        wrench,
        controller_time_s: 1.0,
        last_target_seq: 0,
        fault: None,
        reflexes,
        reflex_force_n,
    }
}

fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(t0.elapsed() < Duration::from_secs(10), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_controller_reflex_is_one_collision_and_is_acknowledged_in_the_next_targets() {
    let session = kgrl_session::ConnectArgs::default().open_blocking().unwrap();
    let keys = KeySpace::new("reflex").unwrap();
    // What the agent sends: the newest target's acknowledged reflex count.
    let acked = Arc::new(AtomicU64::new(u64::MAX));
    let targets = Arc::new(AtomicU64::new(0));
    let _sub = {
        let (acked, targets) = (acked.clone(), targets.clone());
        session
            .declare_subscriber(keys.robot_target("arm").unwrap())
            .callback(move |s| {
                if let Ok(Envelope { body: Body::TargetPose(t), .. }) =
                    decode_body(&s.payload().to_bytes(), "TargetPose")
                {
                    acked.store(t.reflexes_seen, Ordering::Relaxed);
                    targets.fetch_add(1, Ordering::Relaxed);
                }
            })
            .wait()
            .unwrap()
    };
    let mut cfg = ExternalConfig::new("arm", 6);
    cfg.wrench = true;
    cfg.staleness = Duration::from_secs(5);
    let mut robot = ExternalRobot::connect(&session, &keys, cfg).unwrap();
    assert!(robot.capabilities().has_wrench);
    let state_key = keys.robot_state("arm").unwrap();
    let seq = Mutex::new(0u64);
    let publish = |r: RobotStateReport| {
        let mut n = seq.lock().unwrap();
        *n += 1;
        let env = Envelope::new(Header::new("arm", *n), Body::RobotStateReport(r));
        session.put(&state_key, encode(&env).unwrap()).wait().unwrap();
    };

    // Reflexes from before the agent's first report are the controller's history, not a collision.
    publish(report(2, 55.0, Some([0.0; 6])));
    wait_until("the first report", || robot.read_state().is_ok());
    assert!(robot.fault().is_none(), "an old reflex is not this agent's collision");
    robot.command(&[0.5, 0.0, 0.2, 0.0, 0.0, 3.0]).unwrap();
    wait_until("a target acknowledging the old reflexes", || acked.load(Ordering::Relaxed) == 2);

    // A new reflex: one collision with its force, then nothing; the next targets acknowledge it.
    publish(report(3, 47.5, Some([0.0, 0.0, -47.5, 0.0, 0.0, 0.0])));
    wait_until("the reflex report", || robot.read_state().is_ok_and(|s| s.wrench[2] < -47.0));
    match robot.fault() {
        Some(AdapterFault::Collision { force_n }) => assert_eq!(force_n, 47.5),
        other => panic!("expected a collision, got {other:?}"),
    }
    assert!(robot.fault().is_none(), "one reflex is one collision");
    let before = targets.load(Ordering::Relaxed);
    robot.command(&[0.5, 0.0, 0.21, 0.0, 0.0, 3.0]).unwrap();
    wait_until("a target acknowledging the reflex", || {
        targets.load(Ordering::Relaxed) > before && acked.load(Ordering::Relaxed) == 3
    });

    // A report without the wrench this adapter needs is refused (the last good one stays).
    publish(report(3, 47.5, None));
    wait_until("the refusal", || robot.counters().rejected_reports.load(Ordering::Relaxed) == 1);
    assert!(robot.read_state().unwrap().wrench[2] < -47.0);
}
