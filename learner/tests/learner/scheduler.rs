//! The scheduler reproduces sb3's off-policy loop (`collect_rollouts` + `train`).

use kgrl_learner::UpdateScheduler;

/// sb3 `OffPolicyAlgorithm.learn` with `train_freq = (f, "step")`, literally: the total number of
/// gradient steps after each env step.
fn sb3_loop(f: u64, gradient_steps: i64, learning_starts: u64, total: u64) -> Vec<u64> {
    let mut num_timesteps = 0u64;
    let mut grads = 0u64;
    let mut after_step = Vec::new();
    while num_timesteps < total {
        let mut collected = 0u64;
        while collected < f && num_timesteps < total {
            num_timesteps += 1;
            collected += 1;
            after_step.push(grads);
        }
        if num_timesteps > 0 && num_timesteps > learning_starts && collected == f {
            let gs = if gradient_steps >= 0 { gradient_steps as u64 } else { collected };
            grads += gs;
            *after_step.last_mut().unwrap() = grads;
        }
    }
    after_step
}

#[test]
fn matches_sb3_schedule() {
    for &(f, gs, ls) in &[(1, 1, 100), (8, 8, 100), (8, -1, 100), (5, 2, 0), (3, 1, 7), (4, 0, 2), (1, 3, 0)]
    {
        let expected = sb3_loop(f, gs, ls, 500);
        let mut s = UpdateScheduler::new(f, gs, ls);
        for (n, &want) in expected.iter().enumerate() {
            s.on_ingest(1);
            assert_eq!(s.entitled(), want, "f={f} gs={gs} ls={ls} after {} steps", n + 1);
            assert_eq!(s.in_warmup(), (n as u64 + 1) < ls);
        }
    }
}

#[test]
fn owed_tracks_done_and_keeps_the_ratio() {
    let mut s = UpdateScheduler::new(8, 8, 100);
    s.on_ingest(99);
    assert_eq!(s.owed(), 0, "nothing before learning_starts");
    s.on_ingest(1000 - 99);
    // Rollouts ending at 104..=1000: 125 − 12 = 113, × 8 steps.
    assert_eq!(s.owed(), 113 * 8);
    s.on_updates(100);
    assert_eq!(s.owed(), 113 * 8 - 100);
    s.on_ingest(8000);
    let ratio = (s.owed() + s.done) as f64 / s.ingested as f64;
    assert!((ratio - 1.0).abs() < 0.02, "update-to-data ratio {ratio}");
}

#[test]
fn resume_forgives_debt_only() {
    let mut s = UpdateScheduler::new(2, 1, 0);
    s.on_ingest(40);
    s.on_updates(3);
    assert_eq!(s.owed(), 17);
    s.on_resume();
    assert_eq!(s.owed(), 0);
    s.on_ingest(1);
    assert_eq!(s.owed(), 0);
    s.on_ingest(1);
    assert_eq!(s.owed(), 1);
    let json = serde_json::to_string(&s).unwrap();
    assert_eq!(serde_json::from_str::<UpdateScheduler>(&json).unwrap(), s);
}

/// sb3's loop again, recording for every gradient step how many transitions it had collected.
fn sb3_collected_per_step(f: u64, gradient_steps: i64, learning_starts: u64, total: u64) -> Vec<u64> {
    let (mut num_timesteps, mut seen) = (0u64, Vec::new());
    while num_timesteps + f <= total {
        num_timesteps += f;
        if num_timesteps > learning_starts {
            let gs = if gradient_steps >= 0 { gradient_steps as u64 } else { f };
            seen.extend(std::iter::repeat_n(num_timesteps, gs as usize));
        }
    }
    seen
}

#[test]
fn each_step_sees_only_what_sb3_had_collected_when_it_ran() {
    for &(f, gs, ls) in &[(1, 1, 100), (8, 8, 100), (8, -1, 100), (5, 2, 0), (3, 1, 7), (1, 3, 0)] {
        let expected = sb3_collected_per_step(f, gs, ls, 500);
        // All 500 arrive at once (one network batch): step k must still see sb3's prefix.
        let mut s = UpdateScheduler::new(f, gs, ls);
        s.on_ingest(500);
        assert_eq!(s.owed(), expected.len() as u64, "f={f} gs={gs} ls={ls}");
        for (k, &want) in expected.iter().enumerate() {
            assert_eq!(s.visible_for_next_step(), want, "f={f} gs={gs} ls={ls} step {k}");
            s.on_updates(1);
        }
    }
    // Never more than what was ingested.
    let mut s = UpdateScheduler::new(8, 8, 0);
    s.on_ingest(3);
    assert_eq!(s.visible_for_next_step(), 3);
}

use crate::common;

#[test]
fn training_does_not_depend_on_how_the_transitions_were_batched() {
    use rand::SeedableRng;
    let cfg = common::small_cfg(4);
    let spec = kgrl_learner::EnvSpec::unit_box(3, 2);
    let data: Vec<_> = {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        (0..96).map(|_| common::random_transition(&mut rng, 3, 2)).collect()
    };
    // One at a time, training whatever is owed after each (sb3's own loop) …
    let mut one_by_one = kgrl_learner::Learner::new(cfg.clone(), spec.clone()).unwrap();
    for t in &data {
        one_by_one.ingest(t);
        one_by_one.train_owed(None);
    }
    // … against batches of 40 (a network delivering several rollouts at once).
    let mut batched = kgrl_learner::Learner::new(cfg, spec).unwrap();
    for chunk in data.chunks(40) {
        chunk.iter().for_each(|t| batched.ingest(t));
        batched.train_owed(None);
    }
    assert_eq!(one_by_one.counters.updates, batched.counters.updates);
    assert!(one_by_one.counters.updates > 0);
    let d = common::max_abs_diff(&common::all_params(&one_by_one), &common::all_params(&batched));
    assert_eq!(d, 0.0, "parameters differ by {d}");
}
