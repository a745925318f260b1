//! The `external` adapter keeps the control thread allocation-free: whole episodes of the 2-D
//! scene at 500 Hz against the reference point-mass controller (on its own thread, over a real
//! Zenoh session), counting only the control thread's allocations (Zenoh's own threads allocate
//! as they please).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crossbeam_queue::ArrayQueue;
use kgrl_protocol::KeySpace;
use kgrl_robot_agent::control::{ControlLoop, LoopConfig, Rate, WeightMailbox};
use kgrl_robot_agent::external::{run_point_mass, ExternalConfig, ExternalRobot, PointMassConfig};
use kgrl_robot_agent::policy::ActMode;
use kgrl_robot_agent::primitives::Method;
use kgrl_robot_agent::sim2d::setup::{build, reference, Sim2dPrimitiveParams};
use kgrl_robot_agent::sim2d::{Sim2dGeometry, Sim2dRules, Sim2dSceneTask};

#[path = "common/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::{count_this_thread, ALLOCS};

#[test]
fn external_episodes_allocate_nothing_on_the_control_thread() {
    let cfg = kgrl_session::ConnectArgs::default();
    let session = cfg.open_blocking().unwrap();
    let keys = KeySpace::new("alloc").unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let controller = {
        let (session, keys, stop) = (session.clone(), keys.clone(), stop.clone());
        std::thread::spawn(move || run_point_mass(&session, &keys, &PointMassConfig::new("pm", 2), &stop))
    };
    let mut ext = ExternalConfig::new("pm", 2);
    ext.staleness = Duration::from_millis(500);
    let robot = ExternalRobot::connect(&session, &keys, ext).unwrap();
    let g = Sim2dGeometry::default();
    let p = Sim2dPrimitiveParams::default();
    let prim = build(Method::Kgrl, &p, &g, reference(&p).unwrap()).unwrap();
    let task = Sim2dSceneTask::new(robot, g, Sim2dRules::default(), 5).unwrap();
    let queue = Arc::new(ArrayQueue::new(8192));
    let loop_cfg =
        LoopConfig { mode: ActMode::Stochastic, rate: Rate::Fixed(500.0), weight_staleness: None, seed: 2 };
    let mut lp = ControlLoop::new(task, prim, loop_cfg, queue.clone(), WeightMailbox::default());
    lp.run_episode(0).expect("warm-up episode");
    while queue.pop().is_some() {}

    // The counter sees this thread's allocations (the episodes below run on it).
    count_this_thread(true);
    drop(std::hint::black_box(Box::new(7u64)));
    count_this_thread(false);
    assert_eq!(ALLOCS.swap(0, Ordering::SeqCst), 1, "the thread-local counter missed an allocation");

    let mut steps = 0u64;
    count_this_thread(true);
    for e in 1..=2 {
        let rec = lp.run_episode(e).expect("episode against the controller");
        steps += rec.length as u64;
        while queue.pop().is_some() {}
    }
    count_this_thread(false);
    let allocs = ALLOCS.load(Ordering::SeqCst);
    stop.store(true, Ordering::Relaxed);
    let ticks = controller.join().unwrap().unwrap();
    let sent = lp.task.adapter().counters().targets_sent.load(Ordering::Relaxed);
    assert!(steps > 100, "episodes ran {steps} steps");
    assert_eq!(allocs, 0, "{allocs} allocations on the control thread over {steps} steps");
    assert!(ticks > 500 && sent as f64 > 0.5 * steps as f64, "{ticks} controller ticks, {sent} targets sent");
}
