//! The `external` adapter checks a time scale against the controller's own clock before its first
//! reset moves anything: the reference point-mass controller runs in real time (1 s per wall
//! second), so an agent that assumes 3× is refused by name, one that assumes 1.2× (within
//! `CLOCK_TOLERANCE`) or 1× resets normally.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use kgrl_protocol::KeySpace;
use kgrl_robot_agent::external::{
    run_point_mass, ExternalConfig, ExternalRobot, PointMassConfig, CLOCK_TOLERANCE,
};
use kgrl_robot_agent::task::{AdapterFault, HardwareAdapter};

fn reset_with_time_scale(
    keys: &KeySpace,
    session: &zenoh::Session,
    time_scale: f64,
) -> Result<(), AdapterFault> {
    let mut cfg = ExternalConfig::new("pm", 2);
    cfg.staleness = Duration::from_millis(500);
    cfg.time_scale = time_scale;
    let mut robot = ExternalRobot::connect(session, keys, cfg).unwrap();
    robot.reset(&[0.01, 0.0])
}

#[test]
fn a_time_scale_the_controllers_clock_does_not_keep_is_refused_before_anything_moves() {
    let session = kgrl_session::ConnectArgs::default().open_blocking().unwrap();
    let keys = KeySpace::new("clock").unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let controller = {
        let (session, keys, stop) = (session.clone(), keys.clone(), stop.clone());
        std::thread::spawn(move || run_point_mass(&session, &keys, &PointMassConfig::new("pm", 2), &stop))
    };
    const { assert!(3.0 / CLOCK_TOLERANCE > 1.0, "3× is beyond the tolerance of a real-time clock") };
    let err = reset_with_time_scale(&keys, &session, 3.0).expect_err("3× against a real-time controller");
    let text = err.to_string();
    assert!(matches!(err, AdapterFault::Other(_)), "{err:?}");
    assert!(text.contains("robot `pm`: its clock ran") && text.contains("time scale is 3"), "{text}");
    // The measured rate is the point mass's real time, about 1 s per wall second.
    let rate: f64 =
        text.split("clock ran ").nth(1).and_then(|s| s.split(' ').next()).unwrap().parse().unwrap();
    assert!((0.8..1.2).contains(&rate), "{text}");
    // Within the tolerance, and at 1, the reset goes on and settles at the start.
    reset_with_time_scale(&keys, &session, 1.2).expect("1.2× is within the tolerance");
    reset_with_time_scale(&keys, &session, 1.0).expect("real time against real time");
    stop.store(true, Ordering::Relaxed);
    controller.join().unwrap().unwrap();
}
