//! Golden test: losses and parameters after TQC gradient steps equal an independent PyTorch
//! computation written after sb3-contrib's `TQC.train` (tests/golden_tqc.py), to 1e-5.

use crate::common;

use common::{host, venv_python};
use kgrl_learner::buffer::{Batch, TensorBatch};
use kgrl_learner::config::{DeviceChoice, EntCoef, TqcConfig};
use kgrl_learner::tqc::{Tqc, UpdateNoise};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Map, Value};
use std::process::Command;
use tch::{Device, Tensor};

const OBS: usize = 3;
const ACT: usize = 2;
const B: usize = 8;
const STEPS: usize = 2;
const TOL: f64 = 1e-5;

fn params_json(named: Vec<(String, &Tensor)>) -> Value {
    let mut m = Map::new();
    for (n, t) in named {
        m.insert(n, json!({ "shape": t.size(), "data": host(t) }));
    }
    Value::Object(m)
}

fn random_vec(rng: &mut ChaCha8Rng, n: usize, s: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-s..s)).collect()
}

fn normal_vec(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng)).collect()
}

fn close(what: &str, rust: f64, py: f64) {
    let tol = TOL * py.abs().max(1.0);
    assert!((rust - py).abs() <= tol, "{what}: rust {rust} vs pytorch {py} (|Δ| = {:e})", (rust - py).abs());
}

fn run_golden(ent_coef: EntCoef) {
    let cfg = TqcConfig {
        net_arch: vec![16, 16],
        n_quantiles: 5,
        top_quantiles_to_drop_per_net: 1,
        batch_size: B,
        learning_rate: 3e-3,
        tau: 0.05,
        gamma: 0.97,
        ent_coef,
        device: DeviceChoice::Cpu,
        ..TqcConfig::default()
    };
    let mut init_rng = ChaCha8Rng::seed_from_u64(7);
    let mut tqc = Tqc::new(&cfg, OBS, ACT, Device::Cpu, &mut init_rng);
    // Make the target critics differ from the online ones, so the test sees which is used.
    {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        tch::no_grad(|| {
            for t in tqc.critic_target.params() {
                let noise =
                    Tensor::from_slice(&random_vec(&mut rng, t.numel(), 0.05)).view(t.size().as_slice());
                let _ = t.shallow_clone().g_add_(&noise);
            }
        });
    }

    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut steps = Vec::new();
    for _ in 0..STEPS {
        let dones: Vec<f32> = (0..B).map(|i| if i % 3 == 0 { 1.0 } else { 0.0 }).collect();
        let batch = Batch {
            size: B,
            obs: random_vec(&mut rng, B * OBS, 2.0),
            actions: random_vec(&mut rng, B * ACT, 1.0),
            rewards: random_vec(&mut rng, B, 3.0),
            next_obs: random_vec(&mut rng, B * OBS, 2.0),
            dones,
        };
        let eps_pi = normal_vec(&mut rng, B * ACT);
        let eps_next = normal_vec(&mut rng, B * ACT);
        steps.push((batch, eps_pi, eps_next));
    }

    let input = json!({
        "cfg": {
            "n_critics": cfg.n_critics,
            "n_quantiles": cfg.n_quantiles,
            "top_quantiles_to_drop_per_net": cfg.top_quantiles_to_drop_per_net,
            "gamma": cfg.gamma,
            "tau": cfg.tau,
            "learning_rate": cfg.learning_rate,
            "target_entropy": cfg.target_entropy.resolve(ACT),
            "ent_coef_fixed": cfg.ent_coef.initial_value(),
        },
        "obs_dim": OBS,
        "act_dim": ACT,
        "hidden": cfg.net_arch,
        "actor": params_json(tqc.actor.named_params()),
        "critic": params_json(tqc.critic.named_params()),
        "critic_target": params_json(tqc.critic_target.named_params()),
        "log_ent_coef": tqc.ent.as_ref().map(|e| host(&e.log_ent_coef)[0]),
        "steps": steps.iter().map(|(b, e1, e2)| json!({
            "obs": b.obs, "actions": b.actions, "rewards": b.rewards,
            "next_obs": b.next_obs, "dones": b.dones, "eps_pi": e1, "eps_next": e2,
        })).collect::<Vec<_>>(),
    });

    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("input.json"), input.to_string()).unwrap();
    let script = common::repo_root().join("learner/tests/golden_tqc.py");
    let python = venv_python();
    let out = Command::new(&python)
        .arg(&script)
        .arg(dir.path())
        .output()
        .unwrap_or_else(|e| panic!("running {} failed: {e}", python.display()));
    assert!(out.status.success(), "golden_tqc.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let expected: Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("output.json")).unwrap()).unwrap();

    // Rust side: the same steps.
    for (i, (b, e1, e2)) in steps.iter().enumerate() {
        let batch: TensorBatch = b.to_device(OBS, ACT, Device::Cpu);
        let noise = UpdateNoise {
            pi: Tensor::from_slice(e1).view([B as i64, ACT as i64]),
            next: Tensor::from_slice(e2).view([B as i64, ACT as i64]),
        };
        let s = tqc.update(&batch, &noise).to_host();
        let e = &expected["steps"][i];
        close(&format!("step {i} critic_loss"), s.critic_loss, e["critic_loss"].as_f64().unwrap());
        close(&format!("step {i} actor_loss"), s.actor_loss, e["actor_loss"].as_f64().unwrap());
        close(&format!("step {i} ent_coef"), s.ent_coef, e["ent_coef"].as_f64().unwrap());
        match (s.ent_coef_loss, e["ent_coef_loss"].as_f64()) {
            (Some(r), Some(p)) => close(&format!("step {i} ent_coef_loss"), r, p),
            (None, None) => {}
            (r, p) => panic!("ent_coef_loss presence differs: rust {r:?}, pytorch {p:?}"),
        }
    }

    let mut compared = 0usize;
    let mut worst = 0.0f64;
    for (group, named) in [
        ("actor", tqc.actor.named_params()),
        ("critic", tqc.critic.named_params()),
        ("critic_target", tqc.critic_target.named_params()),
    ] {
        for (name, t) in named {
            let py = expected[group][&name]
                .as_array()
                .unwrap_or_else(|| panic!("{group}.{name} missing in output"));
            let rs = host(t);
            assert_eq!(py.len(), rs.len(), "{group}.{name} size");
            for (k, (r, p)) in rs.iter().zip(py).enumerate() {
                let p = p.as_f64().unwrap();
                let d = (*r as f64 - p).abs();
                worst = worst.max(d);
                assert!(d <= TOL, "{group}.{name}[{k}]: rust {r} vs pytorch {p}");
                compared += 1;
            }
        }
    }
    if let Some(e) = &tqc.ent {
        let p = expected["log_ent_coef"].as_f64().unwrap();
        close("log_ent_coef", host(&e.log_ent_coef)[0] as f64, p);
    }
    eprintln!(
        "golden {:?}: {compared} parameters within {TOL:e} (max |Δ| = {worst:e}), torch {}",
        cfg.ent_coef, expected["torch_version"]
    );
    assert!(compared > 1000);
}

#[test]
fn golden_tqc_auto_entropy_matches_pytorch() {
    run_golden(EntCoef::Auto { init: 1.0 });
}

#[test]
fn golden_tqc_auto_init_entropy_matches_pytorch() {
    run_golden(EntCoef::Auto { init: 0.1 });
}

#[test]
fn golden_tqc_fixed_entropy_matches_pytorch() {
    run_golden(EntCoef::Fixed(0.2));
}
