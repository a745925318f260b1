//! Replay buffer: FIFO ring, terminated vs truncated, seeded uniform sampling.

use kgrl_learner::buffer::{ReplayBuffer, Transition};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn tr(i: usize, terminated: bool, truncated: bool) -> Transition {
    let x = i as f32;
    Transition {
        obs: vec![x, -x],
        action: vec![x / 100.0],
        reward: 10.0 * x,
        next_obs: vec![x + 0.5, -x - 0.5],
        terminated,
        truncated,
    }
}

#[test]
fn fifo_ring_overwrites_oldest() {
    let mut b = ReplayBuffer::new(4, 2, 1);
    for i in 0..6 {
        b.push(&tr(i, false, false));
    }
    assert_eq!(b.len, 4);
    assert_eq!(b.pos, 2);
    // Slots 0, 1 hold transitions 4, 5; slots 2, 3 still hold 2, 3.
    let held: Vec<f32> = (0..4).map(|s| b.get(s).reward).collect();
    assert_eq!(held, vec![40.0, 50.0, 20.0, 30.0]);
    assert_eq!(b.get(1), tr(5, false, false));
    // Contiguous storage: obs of slot s at [2s, 2s+2).
    assert_eq!(&b.obs[2..4], &[5.0, -5.0]);
}

#[test]
fn truncation_bootstraps_termination_does_not() {
    let mut b = ReplayBuffer::new(8, 2, 1);
    b.push(&tr(0, true, false));
    b.push(&tr(1, false, true));
    b.push(&tr(2, false, false));
    let batch = b.gather(&[0, 1, 2]);
    assert_eq!(batch.dones, vec![1.0, 0.0, 0.0], "only termination stops bootstrapping");
    assert!(b.get(1).truncated && !b.get(1).terminated);
    assert!(b.get(0).terminated && !b.get(0).truncated);
    assert_eq!(batch.next_obs, vec![0.5, -0.5, 1.5, -1.5, 2.5, -2.5]);
}

#[test]
fn a_terminal_time_limit_ends_the_target_at_truncation_and_keeps_the_flags() {
    let mut b = ReplayBuffer::new(8, 2, 1);
    b.truncation_ends_episode = true;
    b.push(&tr(0, true, false));
    b.push(&tr(1, false, true));
    b.push(&tr(2, false, false));
    let batch = b.gather(&[0, 1, 2]);
    assert_eq!(batch.dones, vec![1.0, 1.0, 0.0], "termination and truncation both stop bootstrapping");
    // The stored flags are what was received: switching back restores sb3's handling.
    assert!(b.get(1).truncated && !b.get(1).terminated);
    b.truncation_ends_episode = false;
    assert_eq!(b.gather(&[0, 1, 2]).dones, vec![1.0, 0.0, 0.0]);
}

#[test]
fn seeded_uniform_sampling() {
    let mut b = ReplayBuffer::new(100, 2, 1);
    for i in 0..10 {
        b.push(&tr(i, false, false));
    }
    let s1 = b.sample(&mut ChaCha8Rng::seed_from_u64(3), 4000);
    let s2 = b.sample(&mut ChaCha8Rng::seed_from_u64(3), 4000);
    assert_eq!(s1, s2, "same seed, same batch");
    let s3 = b.sample(&mut ChaCha8Rng::seed_from_u64(4), 4000);
    assert_ne!(s1, s3);
    // Only filled slots, every one of them, each roughly 1/10 of the time.
    let mut counts = [0usize; 10];
    for r in &s1.rewards {
        let i = (*r / 10.0) as usize;
        assert!(i < 10);
        counts[i] += 1;
    }
    for c in counts {
        assert!((250..=550).contains(&c), "counts {counts:?}");
    }
    // Rows stay aligned across fields.
    for k in 0..s1.size {
        assert_eq!(s1.obs[2 * k] * 10.0, s1.rewards[k]);
        assert!((s1.actions[k] * 1000.0 - s1.rewards[k]).abs() < 1e-3);
    }
}

#[test]
fn sampling_can_leave_out_the_newest_transitions() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    // Not yet full: 7 stored, the newest 3 left out → transitions 0..=3 only.
    let mut b = ReplayBuffer::new(10, 2, 1);
    (0..7).for_each(|i| b.push(&tr(i, false, false)));
    let s = b.sample_excluding_newest(&mut rng, 500, 3);
    assert!(s.rewards.iter().all(|&r| r < 40.0), "{:?}", s.rewards);
    assert!(s.rewards.contains(&0.0) && s.rewards.contains(&30.0), "every allowed slot is drawn");
    // Wrapped: slots hold 5..=14, the newest 4 left out → transitions 5..=10 only.
    (7..15).for_each(|i| b.push(&tr(i, false, false)));
    let s = b.sample_excluding_newest(&mut rng, 500, 4);
    assert!(s.rewards.iter().all(|&r| (50.0..=100.0).contains(&r)), "{:?}", s.rewards);
    assert!(s.rewards.contains(&50.0) && s.rewards.contains(&100.0));
    // Leaving out none draws from every slot of the full ring.
    let s = b.sample_excluding_newest(&mut rng, 500, 0);
    assert!(s.rewards.contains(&50.0) && s.rewards.contains(&140.0), "{:?}", s.rewards);
}
