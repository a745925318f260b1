//! The insertion's control path allocates nothing per step in steady state: whole episodes of the
//! contact simulation (1 kHz impedance control, 143-point penalty contact, noisy force–torque
//! sensor) under the EU-KGRL primitive in 6-D with its ±2 cm constraints and a loaded 19→6 policy
//! (2×256, stochastic), the R1 estimate cycle moving the target frame every episode. Counted by a
//! counting global allocator on every thread.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use crossbeam_queue::ArrayQueue;
use kgrl_protocol::{Activation, PolicyArchitecture, PolicyWeights};
use kgrl_robot_agent::control::{ControlLoop, LoopConfig, Rate, WeightMailbox};
use kgrl_robot_agent::insertion::setup::{build, InsertionPrimitiveParams};
use kgrl_robot_agent::insertion::task::{thesis_target, R1_OFFSETS_MM};
use kgrl_robot_agent::insertion::{
    EstimateSchedule, InsertionParams, InsertionRules, InsertionSim, InsertionTask,
};
use kgrl_robot_agent::policy::ActMode;
use kgrl_robot_agent::primitives::Method;

#[path = "common/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::{ALLOCS, COUNTING};

/// A 19-D observation, 6-D action actor with small deterministic weights (the policy's output
/// stays well inside the squashing range, so the plug is steered, not thrown about).
fn actor(version: u64) -> PolicyWeights {
    let arch = PolicyArchitecture::unit_range(19, 6, &[256, 256], Activation::Relu);
    PolicyWeights::from_fn(version, 0, arch, |_, i| ((i * 7919) % 101) as f32 / 5000.0 - 0.01)
}

#[test]
fn insertion_episodes_allocate_nothing_per_step() {
    let params = InsertionPrimitiveParams::default();
    let primitive = build(Method::EuKgrl, &params, params.reference().unwrap()).unwrap();
    let sim = InsertionSim::new(InsertionParams::default(), 3).unwrap();
    let cycle = R1_OFFSETS_MM.iter().map(|d| [d * 1e-3, 0.0, 0.0]).collect();
    let task =
        InsertionTask::new(sim, InsertionRules::default(), thesis_target(), EstimateSchedule::Cycle(cycle))
            .unwrap();
    let queue = Arc::new(ArrayQueue::new(8192));
    let mailbox = WeightMailbox::default();
    let cfg = LoopConfig {
        mode: ActMode::Stochastic,
        rate: Rate::AsFastAsPossible,
        weight_staleness: None,
        seed: 4,
    };
    let mut lp = ControlLoop::new(task, primitive, cfg, queue.clone(), mailbox.clone());
    mailbox.post(actor(1));
    assert_eq!(lp.swap_weights(), Some(Ok(1)));
    // Warm-up episode (first touch of lazily grown buffers, if any).
    lp.run_episode(0).unwrap();
    while queue.pop().is_some() {}

    // The counter sees allocations.
    COUNTING.store(true, Ordering::SeqCst);
    drop(std::hint::black_box(Box::new(7u64)));
    COUNTING.store(false, Ordering::SeqCst);
    assert_eq!(ALLOCS.swap(0, Ordering::SeqCst), 1, "the counting allocator missed an allocation");

    let (mut steps, mut ticks_before) = (0u64, lp.task.adapter().ticks());
    let mut sim_ticks = 0u64;
    COUNTING.store(true, Ordering::SeqCst);
    // Five episodes: one whole R1 cycle of target estimates (0, +1, −1, +2, −2 mm).
    for e in 1..=5 {
        let rec = lp.run_episode(e).unwrap();
        steps += rec.length as u64;
        let ticks = lp.task.adapter().ticks();
        sim_ticks += ticks - ticks_before;
        ticks_before = ticks;
        // Drain without allocating (records are Copy).
        while queue.pop().is_some() {}
    }
    COUNTING.store(false, Ordering::SeqCst);
    let allocs = ALLOCS.load(Ordering::SeqCst);
    assert!(steps > 200, "episodes ran {steps} steps");
    // The adapter integrated its 1 kHz controller between the 20 Hz agent steps.
    assert!(sim_ticks >= 40 * steps, "{sim_ticks} controller ticks over {steps} agent steps");
    assert_eq!(allocs, 0, "{allocs} allocations over {steps} control steps ({sim_ticks} simulator ticks)");
}
