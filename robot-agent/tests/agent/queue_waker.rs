//! The control loop wakes the step queue's consumer: at every full batch and at an episode's
//! end. The consumer here sleeps in `park()` with no timeout and drains only when woken, and the
//! queue holds two batches only, so the episodes finish, and every step is drained, only if
//! the loop wakes it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

use crossbeam_queue::ArrayQueue;
use kgrl_robot_agent::control::{ControlLoop, LoopConfig, QueueWaker, Rate, StepRecord, WeightMailbox};
use kgrl_robot_agent::policy::ActMode;
use kgrl_robot_agent::primitives::Method;
use kgrl_robot_agent::sim2d::setup::{build, reference, Sim2dPrimitiveParams};
use kgrl_robot_agent::sim2d::{Sim2dGeometry, Sim2dRules};
use kgrl_robot_agent::task::Sim2dTask;

const BATCH: usize = 16;

#[test]
fn a_parked_consumer_is_woken_at_every_full_batch_and_at_the_episode_end() {
    woken_consumer_drains_everything(BATCH);
}

#[test]
fn a_batch_larger_than_the_queue_wakes_the_consumer_when_the_queue_is_full() {
    woken_consumer_drains_everything(1000 * BATCH);
}

/// Three episodes through a queue of two batches of `BATCH`, the consumer woken for batches of
/// `waker_batch`.
fn woken_consumer_drains_everything(waker_batch: usize) {
    let queue = Arc::new(ArrayQueue::<StepRecord>::new(2 * BATCH));
    let stop = Arc::new(AtomicBool::new(false));
    // The consumer reports the count drained through each episode's last step.
    let (ends_tx, ends_rx) = mpsc::channel::<u64>();
    let consumer = {
        let (queue, stop) = (queue.clone(), stop.clone());
        std::thread::spawn(move || {
            let mut drained = 0u64;
            loop {
                std::thread::park();
                while let Some(r) = queue.pop() {
                    drained += 1;
                    if r.terminated || r.truncated {
                        let _ = ends_tx.send(drained);
                    }
                }
                if stop.load(Ordering::SeqCst) {
                    break;
                }
            }
        })
    };

    let g = Sim2dGeometry::default();
    let p = Sim2dPrimitiveParams::default();
    let prim = build(Method::EuKgrl, &p, &g, reference(&p).unwrap()).unwrap();
    let task = Sim2dTask::new(g, Sim2dRules::default(), 3);
    let cfg = LoopConfig {
        mode: ActMode::Stochastic,
        rate: Rate::AsFastAsPossible,
        weight_staleness: None,
        seed: 1,
    };
    let mut lp = ControlLoop::new(task, prim, cfg, queue.clone(), WeightMailbox::default());
    lp.set_queue_waker(QueueWaker::new(consumer.thread().clone(), waker_batch));
    let (done_tx, done_rx) = mpsc::channel();
    std::thread::spawn(move || {
        let steps: u64 = (0..3).map(|e| lp.run_episode(e).unwrap().length as u64).sum();
        let dropped = lp.counters.dropped.load(Ordering::SeqCst);
        let _ = done_tx.send((steps, dropped));
    });
    // A loop that never woke the consumer would wait on its full queue for ever.
    let (steps, dropped) = done_rx
        .recv_timeout(Duration::from_secs(120))
        .expect("three episodes finish (the consumer was woken at full batches)");
    assert!(steps > 3 * BATCH as u64, "the episodes ran {steps} steps");
    assert_eq!(dropped, 0, "as fast as possible, nothing is dropped");
    // The last (partial) batch of each episode is drained because its end woke the consumer:
    // it reaches the third episode's last step with every step drained.
    let through: Vec<u64> = (0..3)
        .map(|k| {
            ends_rx
                .recv_timeout(Duration::from_secs(30))
                .unwrap_or_else(|_| panic!("episode {k}'s end was drained (the consumer was woken)"))
        })
        .collect();
    assert_eq!(through[2], steps, "every step drained by the third episode's end: {through:?}");
    assert!(through.windows(2).all(|w| w[0] < w[1]), "{through:?}");
    stop.store(true, Ordering::SeqCst);
    consumer.thread().unpark();
    consumer.join().unwrap();
}
