//! Shared helpers for the integration tests.
#![allow(dead_code)]

use kgrl_learner::{DeviceChoice, EnvSpec, Learner, TqcConfig, Transition};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;
use tch::Tensor;

/// Repository root: `$KGRL_ROOT` or the parent of this crate.
pub fn repo_root() -> PathBuf {
    std::env::var_os("KGRL_ROOT")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".."))
}

/// The project venv's python.
pub fn venv_python() -> PathBuf {
    repo_root().join(".venv/bin/python")
}

/// A small, fast configuration (CPU).
pub fn small_cfg(seed: u64) -> TqcConfig {
    TqcConfig {
        net_arch: vec![32, 32],
        n_quantiles: 5,
        top_quantiles_to_drop_per_net: 1,
        batch_size: 16,
        buffer_size: 500,
        learning_rate: 3e-3,
        learning_starts: 20,
        tau: 0.05,
        seed,
        device: DeviceChoice::Cpu,
        ..TqcConfig::default()
    }
}

/// A random transition (terminations and truncations sprinkled in).
pub fn random_transition(rng: &mut ChaCha8Rng, obs_dim: usize, act_dim: usize) -> Transition {
    let mut v = |n: usize, s: f32| (0..n).map(|_| rng.random_range(-s..s)).collect::<Vec<f32>>();
    let obs = v(obs_dim, 2.0);
    let action = v(act_dim, 1.0);
    let next_obs = v(obs_dim, 2.0);
    let reward = rng.random_range(-3.0..1.0);
    let u: f32 = rng.random();
    Transition { obs, action, reward, next_obs, terminated: u < 0.1, truncated: (0.1..0.2).contains(&u) }
}

/// A learner on `small_cfg(seed)` with `n` random transitions ingested (data seeded by `seed`).
pub fn filled_learner(seed: u64, obs_dim: usize, act_dim: usize, n: usize) -> Learner {
    let mut l = Learner::new(small_cfg(seed), EnvSpec::unit_box(obs_dim, act_dim)).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
    for _ in 0..n {
        let t = random_transition(&mut rng, obs_dim, act_dim);
        l.ingest(&t);
    }
    l
}

pub fn host(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(&t.detach().to_device(tch::Device::Cpu).contiguous().flatten(0, -1)).unwrap()
}

/// All learnable and optimiser state of a learner, flattened, with names.
pub fn all_params(l: &Learner) -> Vec<(String, Vec<f32>)> {
    let tqc = &l.tqc;
    let mut out = Vec::new();
    for (n, t) in tqc.actor.named_params() {
        out.push((format!("actor.{n}"), host(t)));
    }
    for (n, t) in tqc.critic.named_params() {
        out.push((format!("critic.{n}"), host(t)));
    }
    for (n, t) in tqc.critic_target.named_params() {
        out.push((format!("critic_target.{n}"), host(t)));
    }
    for (i, (m, v)) in tqc
        .actor_optimizer
        .exp_avg
        .iter()
        .zip(&tqc.actor_optimizer.exp_avg_sq)
        .chain(tqc.critic_optimizer.exp_avg.iter().zip(&tqc.critic_optimizer.exp_avg_sq))
        .enumerate()
    {
        out.push((format!("adam.{i}.m"), host(m)));
        out.push((format!("adam.{i}.v"), host(v)));
    }
    if let Some(e) = &tqc.ent {
        out.push(("log_ent_coef".into(), host(&e.log_ent_coef)));
        out.push(("adam.ent.m".into(), host(&e.optimizer.exp_avg[0])));
        out.push(("adam.ent.v".into(), host(&e.optimizer.exp_avg_sq[0])));
    }
    out
}

/// Largest absolute difference between two parameter sets (panics on name/shape mismatch).
pub fn max_abs_diff(a: &[(String, Vec<f32>)], b: &[(String, Vec<f32>)]) -> f32 {
    assert_eq!(a.len(), b.len());
    let mut worst = 0.0f32;
    for ((na, va), (nb, vb)) in a.iter().zip(b) {
        assert_eq!(na, nb);
        assert_eq!(va.len(), vb.len(), "{na}");
        for (x, y) in va.iter().zip(vb) {
            worst = worst.max((x - y).abs());
        }
    }
    worst
}
