//! Checkpoint / resume: (a) K + K updates across a save/restore equal 2K uninterrupted,
//! (b) the actor's outputs survive save/load, (c) a corrupt newest checkpoint falls back to the
//! previous one; plus rotation and the no-catch-up-burst rule.

use crate::common;

use common::{all_params, filled_learner, max_abs_diff, random_transition};
use kgrl_learner::checkpoint::{self, CheckpointManager};
use kgrl_learner::{EnvSpec, Learner, TimeLimit};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::Tensor;

const OBS: usize = 5;
const ACT: usize = 2;
const K: usize = 6;

fn train(l: &mut Learner, n: usize) {
    for _ in 0..n {
        l.train_step();
    }
}

#[test]
fn resume_equals_uninterrupted_training() {
    // Uninterrupted: 2K updates.
    let mut straight = filled_learner(21, OBS, ACT, 200);
    train(&mut straight, 2 * K);

    // Interrupted: K updates, checkpoint, fresh process state (different seed!), restore, K more.
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::new(dir.path(), 3).unwrap();
    let mut first = filled_learner(21, OBS, ACT, 200);
    train(&mut first, K);
    mgr.save(&first).unwrap();
    drop(first);
    let mut resumed = filled_learner(99, OBS, ACT, 7);
    assert!(mgr.restore_latest(&mut resumed).unwrap().is_some());
    train(&mut resumed, K);

    let (a, b) = (all_params(&straight), all_params(&resumed));
    let diff = max_abs_diff(&a, &b);
    assert_eq!(diff, 0.0, "resumed training differs from uninterrupted by {diff:e}");
    assert_eq!(straight.counters, resumed.counters);
    assert_eq!(straight.tqc.n_updates, resumed.tqc.n_updates);
    assert_eq!(straight.buffer.obs, resumed.buffer.obs);
    assert_eq!(straight.buffer.pos, resumed.buffer.pos);
    assert_eq!(checkpoint::RngState::of(&straight.rng), checkpoint::RngState::of(&resumed.rng));
    assert_eq!(straight.tqc.actor_optimizer.step, 2 * K as u64);
}

#[test]
fn a_checkpoint_does_not_resume_under_another_time_limit() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::new(dir.path(), 2).unwrap();
    let mut l = filled_learner(41, OBS, ACT, 50);
    train(&mut l, 1);
    let path = mgr.save(&l).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let spec = EnvSpec { time_limit: TimeLimit::Terminal, ..EnvSpec::unit_box(OBS, ACT) };
    let mut other = Learner::new(common::small_cfg(41), spec).unwrap();
    let err = format!("{:#}", checkpoint::decode_into(&mut other, &bytes).unwrap_err());
    assert!(err.contains("Terminal") && err.contains("Bootstrap"), "{err}");
    assert!(mgr.restore_latest(&mut other).unwrap().is_none(), "no checkpoint of this spec");
    // The same spec resumes, and a restored buffer keeps the learner's handling.
    let mut same = filled_learner(42, OBS, ACT, 0);
    assert!(mgr.restore_latest(&mut same).unwrap().is_some());
    assert!(!same.buffer.truncation_ends_episode);
}

#[test]
fn actor_outputs_identical_after_load() {
    let mut l = filled_learner(31, OBS, ACT, 100);
    train(&mut l, 3);
    let obs = Tensor::from_slice(&(0..8 * OBS).map(|i| (i as f32 * 0.37).sin()).collect::<Vec<_>>())
        .view([8, OBS as i64]);
    let eps = Tensor::from_slice(&(0..8 * ACT).map(|i| (i as f32 * 0.91).cos()).collect::<Vec<_>>())
        .view([8, ACT as i64]);
    let before_det = common::host(&tch::no_grad(|| l.tqc.actor.deterministic(&obs)));
    let (a, lp) = tch::no_grad(|| l.tqc.actor.sample(&obs, &eps));
    let before_sample = (common::host(&a), common::host(&lp));

    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::new(dir.path(), 2).unwrap();
    mgr.save(&l).unwrap();
    let mut fresh = filled_learner(32, OBS, ACT, 0);
    let det_fresh = common::host(&tch::no_grad(|| fresh.tqc.actor.deterministic(&obs)));
    assert_ne!(det_fresh, before_det, "a differently seeded actor should differ before loading");
    mgr.restore_latest(&mut fresh).unwrap().unwrap();
    let after_det = common::host(&tch::no_grad(|| fresh.tqc.actor.deterministic(&obs)));
    let (a, lp) = tch::no_grad(|| fresh.tqc.actor.sample(&obs, &eps));
    assert_eq!(after_det, before_det);
    assert_eq!((common::host(&a), common::host(&lp)), before_sample);
}

#[test]
fn corrupt_newest_checkpoint_falls_back_to_previous() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::new(dir.path(), 3).unwrap();
    let mut l = filled_learner(41, OBS, ACT, 100);
    train(&mut l, 2);
    mgr.save(&l).unwrap();
    let older = all_params(&l);
    let older_counters = l.counters;
    train(&mut l, 2);
    let newest = mgr.save(&l).unwrap();
    assert_ne!(all_params(&l), older);

    // Flip one byte in the middle of the newest file.
    let mut bytes = std::fs::read(&newest).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&newest, &bytes).unwrap();
    assert!(checkpoint::verify(&newest).is_err());

    let mut fresh = filled_learner(42, OBS, ACT, 0);
    let used = mgr.restore_latest(&mut fresh).unwrap().unwrap();
    assert_ne!(used, newest);
    assert_eq!(max_abs_diff(&all_params(&fresh), &older), 0.0);
    assert_eq!(fresh.counters, older_counters);

    // A torn (truncated) newest file is also skipped.
    std::fs::write(&newest, &bytes[..bytes.len() / 3]).unwrap();
    let mut fresh = filled_learner(43, OBS, ACT, 0);
    assert_eq!(mgr.restore_latest(&mut fresh).unwrap().unwrap(), used);
}

#[test]
fn keeps_last_k_and_leaves_no_temp_files() {
    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::new(dir.path(), 2).unwrap();
    let l = filled_learner(51, OBS, ACT, 30);
    let paths: Vec<_> = (0..4).map(|_| mgr.save(&l).unwrap()).collect();
    let listed = mgr.list().unwrap();
    assert_eq!(listed, paths[2..].to_vec());
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    assert!(names.iter().all(|n| n.ends_with(".kgrl")));
    for p in &listed {
        checkpoint::verify(p).unwrap();
    }
    // Nothing to restore from an empty directory.
    let empty = tempfile::tempdir().unwrap();
    let mut fresh = filled_learner(52, OBS, ACT, 0);
    assert!(CheckpointManager::new(empty.path(), 1).unwrap().restore_latest(&mut fresh).unwrap().is_none());
}

#[test]
fn no_catch_up_burst_after_resume() {
    // train_freq 8 / gradient_steps 8 (thesis), learning_starts 20.
    let mut l = filled_learner(61, OBS, ACT, 0);
    l.cfg.train_freq = 8;
    l.cfg.gradient_steps = 8;
    l.scheduler = kgrl_learner::UpdateScheduler::new(8, 8, 20);
    let mut rng = ChaCha8Rng::seed_from_u64(62);
    for _ in 0..64 {
        l.ingest(&random_transition(&mut rng, OBS, ACT));
    }
    // sb3 would have trained after rollouts ending at 24, 32, …, 64: 6 rollouts × 8 steps.
    assert_eq!(l.scheduler.owed(), 48);
    let (ran, _) = l.train_owed(Some(5));
    assert_eq!(ran, 5);
    assert_eq!(l.scheduler.owed(), 43, "the service is behind: 43 steps still owed");

    let dir = tempfile::tempdir().unwrap();
    let mgr = CheckpointManager::new(dir.path(), 1).unwrap();
    mgr.save(&l).unwrap();
    let mut resumed = filled_learner(63, OBS, ACT, 0);
    resumed.scheduler = kgrl_learner::UpdateScheduler::new(8, 8, 20);
    mgr.restore_latest(&mut resumed).unwrap().unwrap();
    assert_eq!(resumed.counters.updates, 5);
    assert_eq!(resumed.scheduler.owed(), 0, "no catch-up burst after resume");
    assert_eq!(resumed.train_owed(None).0, 0);
    // New data earns new steps at the configured ratio.
    for _ in 0..7 {
        resumed.ingest(&random_transition(&mut rng, OBS, ACT));
        assert_eq!(resumed.scheduler.owed(), 0);
    }
    resumed.ingest(&random_transition(&mut rng, OBS, ACT));
    assert_eq!(resumed.scheduler.owed(), 8);
    assert_eq!(resumed.train_owed(None).0, 8);
    assert_eq!(resumed.counters.updates, 13);
}

/// `bytes` with a fresh CRC: a crafted file that passes the integrity check.
fn with_crc(mut body: Vec<u8>) -> Vec<u8> {
    let crc = crc32fast::hash(&body);
    body.extend_from_slice(&crc.to_le_bytes());
    body
}

#[test]
fn crafted_checkpoints_give_named_errors_not_panics() {
    let l = filled_learner(61, OBS, ACT, 20);
    let good = checkpoint::encode(&l);
    let body = &good[..good.len() - 4];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ckpt-0000000000.kgrl");
    let verify = |bytes: &[u8]| {
        std::fs::write(&path, bytes).unwrap();
        format!("{:#}", checkpoint::verify(&path).unwrap_err())
    };
    // A header length near 2⁶⁴: `16 + len` would overflow.
    let mut huge = body.to_vec();
    huge[8..16].copy_from_slice(&(u64::MAX - 3).to_le_bytes());
    let e = verify(&with_crc(huge));
    assert!(e.contains("header length"), "{e}");
    // A tensor whose shape product overflows, and one whose offset + len does.
    let hlen = u64::from_le_bytes(body[8..16].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&body[16..16 + hlen]).unwrap().to_string();
    let craft = |from: &str, to: &str| {
        let h = header.replacen(from, to, 1);
        assert_ne!(h, header, "{from} not in the header");
        let mut b = body[..8].to_vec();
        b.extend_from_slice(&(h.len() as u64).to_le_bytes());
        b.extend_from_slice(h.as_bytes());
        b.extend_from_slice(&body[16 + hlen..]);
        with_crc(b)
    };
    let first_shape = header.find("\"shape\":[").unwrap();
    let close = first_shape + header[first_shape..].find(']').unwrap();
    let shape = &header[first_shape..=close];
    let e = verify(&craft(shape, "\"shape\":[4294967296,4294967296,4294967296]"));
    assert!(e.contains("shape"), "{e}");
    let e = verify(&craft("\"offset\":0", &format!("\"offset\":{}", usize::MAX)));
    assert!(e.contains("out of range"), "{e}");
    // The state saved with the learner comes back with it.
    let mgr = CheckpointManager::new(dir.path().join("m"), 1).unwrap();
    let state = serde_json::json!({ "acks": { "a0": 7 } });
    mgr.save_with(&l, Some(&state)).unwrap();
    let mut fresh = filled_learner(62, OBS, ACT, 0);
    let restored = mgr.restore_latest_with(&mut fresh).unwrap().unwrap();
    assert_eq!(restored.service, Some(state));
}

/// Restoring never panics on a damaged file that passes the CRC (as a crafted one would): seeded
/// mutations of the header (noise, digits, truncation) with the CRC recomputed give a named error
/// or a restore, and an error leaves the learner as it was.
#[test]
fn damaged_checkpoints_with_a_valid_crc_give_errors_never_panics() {
    use rand::Rng;
    let l = filled_learner(71, OBS, ACT, 10);
    let good = checkpoint::encode(&l);
    let body = &good[..good.len() - 4];
    let hlen = u64::from_le_bytes(body[8..16].try_into().unwrap()) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(72);
    let mut fresh = filled_learner(73, OBS, ACT, 0);
    let before = all_params(&fresh);
    let mut refused = 0;
    for _ in 0..400 {
        let mut b = body.to_vec();
        for _ in 0..rng.random_range(1..4) {
            let i = rng.random_range(8..16 + hlen);
            b[i] = if rng.random_bool(0.5) { rng.random() } else { b"0123456789"[rng.random_range(0..10)] };
        }
        if rng.random_bool(0.1) {
            b.truncate(rng.random_range(0..b.len()));
        }
        match checkpoint::decode_into(&mut fresh, &with_crc(b)) {
            Err(_) => {
                refused += 1;
                assert_eq!(
                    max_abs_diff(&all_params(&fresh), &before),
                    0.0,
                    "a refused file changed the learner"
                );
            }
            Ok(()) => fresh = filled_learner(73, OBS, ACT, 0),
        }
    }
    assert!(refused > 200, "{refused} of 400 refused");
}
