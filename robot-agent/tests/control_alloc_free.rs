//! The control loop allocates nothing per step in steady state: whole episodes of the 2-D
//! simulation with a loaded 2×256 policy (stochastic) and the EU-KGRL primitive, counted by a
//! counting global allocator.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use crossbeam_queue::ArrayQueue;
use kgrl_protocol::{Activation, PolicyArchitecture, PolicyWeights};
use kgrl_robot_agent::control::{ControlLoop, LoopConfig, QueueWaker, Rate, WeightMailbox};
use kgrl_robot_agent::policy::ActMode;
use kgrl_robot_agent::primitives::Method;
use kgrl_robot_agent::sim2d::setup::{build, reference, Sim2dPrimitiveParams};
use kgrl_robot_agent::sim2d::{Sim2dGeometry, Sim2dRules};
use kgrl_robot_agent::task::Sim2dTask;

#[path = "common/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::{ALLOCS, COUNTING};

fn actor(version: u64) -> PolicyWeights {
    let arch = PolicyArchitecture::unit_range(2, 2, &[256, 256], Activation::Relu);
    PolicyWeights::from_fn(version, 0, arch, |_, i| ((i * 7919) % 101) as f32 / 1000.0 - 0.05)
}

#[test]
fn whole_episodes_allocate_nothing_per_step() {
    let g = Sim2dGeometry::default();
    let p = Sim2dPrimitiveParams::default();
    let prim = build(Method::EuKgrl, &p, &g, reference(&p).unwrap()).unwrap();
    let task = Sim2dTask::new(g, Sim2dRules::default(), 5);
    let queue = Arc::new(ArrayQueue::new(8192));
    let mailbox = WeightMailbox::default();
    let cfg = LoopConfig {
        mode: ActMode::Stochastic,
        rate: Rate::AsFastAsPossible,
        weight_staleness: None,
        seed: 2,
    };
    let mut lp = ControlLoop::new(task, prim, cfg, queue.clone(), mailbox.clone());
    // Waking the queue's consumer (here this thread) allocates nothing either.
    lp.set_queue_waker(QueueWaker::new(std::thread::current(), 64));
    mailbox.post(actor(1));
    assert_eq!(lp.swap_weights(), Some(Ok(1)));
    // Warm-up episode (first-touch of lazily grown buffers, if any).
    lp.run_episode(0).unwrap();
    while queue.pop().is_some() {}

    let mut steps = 0u64;
    COUNTING.store(true, Ordering::SeqCst);
    for e in 1..=5 {
        let rec = lp.run_episode(e).unwrap();
        steps += rec.length as u64;
        // Drain without allocating (records are Copy).
        while queue.pop().is_some() {}
    }
    COUNTING.store(false, Ordering::SeqCst);
    let allocs = ALLOCS.load(Ordering::SeqCst);
    assert!(steps > 100, "episodes ran {steps} steps");
    assert_eq!(allocs, 0, "{allocs} allocations over {steps} control steps");
}
