//! Pieces of the TQC update in isolation: separation of parameter stores, the loss, the target,
//! the policy's log-probability, init and Polyak averaging.

use crate::common;

use common::host;
use kgrl_learner::actor::LOG_STD_MAX;
use kgrl_learner::buffer::Batch;
use kgrl_learner::config::{DeviceChoice, TqcConfig};
use kgrl_learner::device;
use kgrl_learner::tqc::{
    quantile_huber_loss, quantile_huber_loss_and_grad, quantile_huber_loss_and_grad_tensor, Tqc,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

const OBS: usize = 4;
const ACT: usize = 2;

fn cfg() -> TqcConfig {
    TqcConfig {
        net_arch: vec![24, 24],
        n_quantiles: 7,
        top_quantiles_to_drop_per_net: 2,
        batch_size: 12,
        learning_rate: 1e-2,
        device: DeviceChoice::Cpu,
        ..TqcConfig::default()
    }
}

fn tqc(seed: u64) -> Tqc {
    Tqc::new(&cfg(), OBS, ACT, Device::Cpu, &mut ChaCha8Rng::seed_from_u64(seed))
}

fn batch(rng: &mut ChaCha8Rng, b: usize, done_every: usize) -> Batch {
    let mut v = |n: usize, s: f32| (0..n).map(|_| rng.random_range(-s..s)).collect::<Vec<f32>>();
    Batch {
        size: b,
        obs: v(b * OBS, 1.5),
        actions: v(b * ACT, 1.0),
        rewards: v(b, 2.0),
        next_obs: v(b * OBS, 1.5),
        dones: (0..b).map(|i| if i % done_every == 0 { 1.0 } else { 0.0 }).collect(),
    }
}

fn snapshot(ts: Vec<Tensor>) -> Vec<Vec<f32>> {
    ts.iter().map(host).collect()
}

#[test]
fn actor_step_does_not_move_critic_weights() {
    let mut t = tqc(1);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let b = batch(&mut rng, 12, 4).to_device(OBS, ACT, Device::Cpu);
    let noise = t.sample_noise(&mut rng, 12);
    let critics = snapshot(t.critic.params());
    let targets = snapshot(t.critic_target.params());
    let actor = snapshot(t.actor.params());
    let log_alpha = host(&t.ent.as_ref().unwrap().log_ent_coef);

    let (a_pi, log_prob) = t.actor.sample(&b.obs, &noise.pi);
    let alpha = t.ent_coef();
    let loss = t.actor_step(&b.obs, &a_pi, &log_prob.view([-1, 1]), &alpha);
    assert!(loss.double_value(&[]).is_finite());

    assert_eq!(snapshot(t.critic.params()), critics, "critic weights moved");
    assert_eq!(snapshot(t.critic_target.params()), targets, "target critics moved");
    assert_eq!(host(&t.ent.as_ref().unwrap().log_ent_coef), log_alpha);
    assert_ne!(snapshot(t.actor.params()), actor, "the actor step must move the actor");
    assert_eq!(t.critic_optimizer.step, 0);
    assert_eq!(t.actor_optimizer.step, 1);
}

#[test]
fn critic_step_does_not_move_actor_or_targets() {
    let mut t = tqc(3);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let b = batch(&mut rng, 12, 4).to_device(OBS, ACT, Device::Cpu);
    let noise = t.sample_noise(&mut rng, 12);
    let actor = snapshot(t.actor.params());
    let targets = snapshot(t.critic_target.params());
    let critics = snapshot(t.critic.params());
    let y = t.critic_target_values(&b, &noise.next, &t.ent_coef());
    assert!(t.critic_step(&b, &y).double_value(&[]).is_finite());
    assert_eq!(snapshot(t.actor.params()), actor);
    assert_eq!(snapshot(t.critic_target.params()), targets);
    assert_ne!(snapshot(t.critic.params()), critics);
}

#[test]
fn quantile_huber_loss_matches_naive_loops() {
    let (b, c, q, k) = (5usize, 3usize, 4usize, 6usize);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let cur: Vec<f32> = (0..b * c * q).map(|_| rng.random_range(-3.0..3.0)).collect();
    let tgt: Vec<f32> = (0..b * k).map(|_| rng.random_range(-3.0..3.0)).collect();
    let loss = quantile_huber_loss(
        &Tensor::from_slice(&cur).view([b as i64, c as i64, q as i64]),
        &Tensor::from_slice(&tgt).view([b as i64, k as i64]),
    )
    .double_value(&[]);
    let mut sum = 0.0f64;
    for bi in 0..b {
        for ci in 0..c {
            for i in 0..q {
                let tau = (i as f64 + 0.5) / q as f64;
                let z = cur[(bi * c + ci) * q + i] as f64;
                for j in 0..k {
                    let d = tgt[bi * k + j] as f64 - z;
                    let h = if d.abs() <= 1.0 { 0.5 * d * d } else { d.abs() - 0.5 };
                    let w = (tau - if d < 0.0 { 1.0 } else { 0.0 }).abs();
                    sum += w * h;
                }
            }
        }
    }
    let naive = sum / (b * c * q * k) as f64;
    assert!((loss - naive).abs() < 1e-5, "{loss} vs {naive}");
}

#[test]
fn target_keeps_lowest_atoms_and_respects_done() {
    let t = tqc(6);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let hb = batch(&mut rng, 9, 3);
    let b = hb.to_device(OBS, ACT, Device::Cpu);
    let noise = t.sample_noise(&mut rng, 9);
    let alpha = t.ent_coef();
    let y = host(&t.critic_target_values(&b, &noise.next, &alpha));
    // Recompute by hand from the target critics' raw quantiles.
    let (a_next, logp_next) = tch::no_grad(|| t.actor.sample(&b.next_obs, &noise.next));
    let z = host(&tch::no_grad(|| t.critic_target.forward(&b.next_obs, &a_next)));
    let logp = host(&logp_next);
    let a = alpha.double_value(&[0]) as f32;
    let per = t.cfg.n_critics * t.cfg.n_quantiles;
    let keep = t.cfg.n_target_quantiles();
    assert_eq!(keep, (7 - 2) * 2);
    for i in 0..9 {
        let mut atoms = z[i * per..(i + 1) * per].to_vec();
        atoms.sort_by(|x, y| x.partial_cmp(y).unwrap());
        for j in 0..keep {
            let boot = (1.0 - hb.dones[i]) * t.cfg.gamma as f32 * (atoms[j] - a * logp[i]);
            let want = hb.rewards[i] + boot;
            let got = y[i * keep + j];
            assert!((got - want).abs() < 1e-5, "y[{i},{j}] = {got}, want {want}");
        }
        if hb.dones[i] == 1.0 {
            assert!(y[i * keep..(i + 1) * keep].iter().all(|&v| v == hb.rewards[i]));
        }
    }
}

#[test]
#[allow(clippy::needless_range_loop)] // indexes five parallel arrays
fn log_prob_is_squashed_gaussian() {
    let t = tqc(8);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let obs = Tensor::from_slice(&(0..3 * OBS).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>())
        .view([3, OBS as i64]);
    let eps = t.sample_noise(&mut rng, 3).pi;
    let (a, logp) = tch::no_grad(|| t.actor.sample(&obs, &eps));
    let (mean, log_std) = tch::no_grad(|| t.actor.mean_log_std(&obs));
    let (a, logp, mean, log_std, eps) = (host(&a), host(&logp), host(&mean), host(&log_std), host(&eps));
    for i in 0..3 {
        let mut want = 0.0f64;
        for d in 0..ACT {
            let k = i * ACT + d;
            let std = (log_std[k] as f64).exp();
            let u = mean[k] as f64 + std * eps[k] as f64;
            assert!((a[k] as f64 - u.tanh()).abs() < 1e-6);
            want += -0.5 * (eps[k] as f64).powi(2)
                - log_std[k] as f64
                - 0.5 * (2.0 * std::f64::consts::PI).ln()
                - (1.0 - u.tanh().powi(2) + 1e-6).ln();
        }
        assert!((logp[i] as f64 - want).abs() < 1e-4, "{} vs {want}", logp[i]);
    }
    let det = host(&tch::no_grad(|| t.actor.deterministic(&obs)));
    for (d, m) in det.iter().zip(&mean) {
        assert!((d - m.tanh()).abs() < 1e-7);
    }
}

#[test]
fn log_std_is_clamped() {
    let t = tqc(10);
    tch::no_grad(|| {
        let _ = t.actor.log_std.bias.shallow_clone().fill_(100.0);
    });
    let (_, log_std) =
        tch::no_grad(|| t.actor.mean_log_std(&Tensor::zeros([2, OBS as i64], (Kind::Float, Device::Cpu))));
    assert!(host(&log_std).iter().all(|&v| v == LOG_STD_MAX as f32));
}

#[test]
fn pytorch_default_linear_init_bounds() {
    let t = tqc(11);
    for (name, p) in t.actor.named_params() {
        let fan_in = if name.starts_with("trunk.0") { OBS } else { 24 };
        let bound = 1.0 / (fan_in as f32).sqrt();
        let v = host(p);
        let max = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        assert!(max <= bound, "{name}: {max} > {bound}");
        if v.len() >= 48 {
            assert!(max > 0.8 * bound, "{name}: uniform up to the bound, got max {max}");
        }
    }
    // Same seed, same weights; targets start equal to the critics.
    assert_eq!(snapshot(tqc(11).critic.params()), snapshot(t.critic.params()));
    assert_eq!(snapshot(t.critic_target.params()), snapshot(t.critic.params()));
    assert!(t.critic_target.params().iter().all(|p| !p.requires_grad()));
}

#[test]
fn polyak_update_moves_targets_by_tau() {
    let mut t = tqc(12);
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let b = batch(&mut rng, 12, 4).to_device(OBS, ACT, Device::Cpu);
    let noise = t.sample_noise(&mut rng, 12);
    let before = snapshot(t.critic_target.params());
    t.update(&b, &noise);
    let online = snapshot(t.critic.params());
    let after = snapshot(t.critic_target.params());
    let tau = t.cfg.tau as f32;
    for ((b, o), a) in before.iter().zip(&online).zip(&after) {
        for ((b, o), a) in b.iter().zip(o).zip(a) {
            assert!((a - ((1.0 - tau) * b + tau * o)).abs() < 1e-6);
        }
    }
    assert_ne!(before, after);
}

#[test]
fn device_choice() {
    assert_eq!(device::select(DeviceChoice::Cpu).unwrap(), Device::Cpu);
    let auto = device::select(DeviceChoice::Auto).unwrap();
    assert_eq!(auto.is_cuda(), tch::Cuda::is_available());
    assert_eq!(device::select(DeviceChoice::Cuda).is_ok(), tch::Cuda::is_available());
}

#[test]
fn closed_form_loss_gradient_equals_autograd() {
    let (b, c, q, k) = (6i64, 2i64, 5i64, 8i64);
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let cur: Vec<f32> = (0..b * c * q).map(|_| rng.random_range(-3.0..3.0)).collect();
    let tgt: Vec<f32> = (0..b * k).map(|_| rng.random_range(-3.0..3.0)).collect();
    let z = Tensor::from_slice(&cur).view([b, c, q]).set_requires_grad(true);
    let y = Tensor::from_slice(&tgt).view([b, k]);
    let loss = quantile_huber_loss(&z, &y);
    let grad = Tensor::run_backward(&[&loss], &[&z], false, false).remove(0);
    let g1 = host(&grad);
    assert!(g1.iter().any(|&g| g != 0.0));
    // Both closed forms: the host loop the CPU uses and the tensor form other devices use.
    for (form, (loss2, grad2)) in [
        ("host", quantile_huber_loss_and_grad(&z.detach(), &y)),
        ("tensor", quantile_huber_loss_and_grad_tensor(&z.detach(), &y)),
    ] {
        assert!((loss.double_value(&[]) - loss2.double_value(&[])).abs() < 1e-6, "{form}");
        assert_eq!(grad2.size(), [b, c, q], "{form}");
        for (a, b) in g1.iter().zip(&host(&grad2)) {
            assert!((a - b).abs() < 1e-8, "{form}: {a} vs {b}");
        }
    }
}

#[test]
fn host_and_tensor_loss_forms_agree_at_the_thesis_size() {
    // B = 256, 2 critics × 25 quantiles, 2 × (25 − 2) kept target atoms; values spread so that
    // both Huber branches and both signs of δ occur.
    let (b, c, q, k) = (256i64, 2i64, 25i64, 46i64);
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    let cur: Vec<f32> = (0..b * c * q).map(|_| rng.random_range(-4.0..4.0)).collect();
    let tgt: Vec<f32> = (0..b * k).map(|_| rng.random_range(-4.0..4.0)).collect();
    let z = Tensor::from_slice(&cur).view([b, c, q]);
    let y = Tensor::from_slice(&tgt).view([b, k]);
    let (l_host, g_host) = quantile_huber_loss_and_grad(&z, &y);
    let (l_tensor, g_tensor) = quantile_huber_loss_and_grad_tensor(&z, &y);
    let (l_host, l_tensor) = (l_host.double_value(&[]), l_tensor.double_value(&[]));
    assert!(l_host > 0.1, "{l_host}");
    assert!((l_host - l_tensor).abs() <= 1e-6 * l_tensor, "{l_host} vs {l_tensor}");
    let (g_host, g_tensor) = (host(&g_host), host(&g_tensor));
    let scale = g_tensor.iter().fold(0.0f32, |m, g| m.max(g.abs()));
    assert!(scale > 0.0);
    for (a, b) in g_host.iter().zip(&g_tensor) {
        assert!((a - b).abs() <= 1e-5 * scale, "{a} vs {b}");
    }
}
