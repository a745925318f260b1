//! One TQC gradient step, exactly as sb3-contrib's `TQC.train` (method.md §12).
//!
//! Per step, on a minibatch `(s, a, r, s', d)` and standard-normal noise `ε_π, ε'`:
//! 1. `(a_π, log π) ← actor(s, ε_π)`
//! 2. α from `log α` *before* this step; `ℒ_α = −mean(log α · (log π + H̄))`, one Adam step on log α
//! 3. no grad: `(a', log π') ← actor(s', ε')`, `Z' = Z_target(s', a')` flattened, sorted, lowest
//!    `n_keep` atoms kept; `y = r + (1 − d)·γ·(Z' − α log π')`
//! 4. `ℒ_Z` = quantile Huber (κ = 1) of `Z(s, a)` against `y`, mean over all axes; Adam on critics
//! 5. `ℒ_π = mean(α log π − mean_{c,i} Z_{c,i}(s, a_π))` with the *updated* critics; Adam on actor
//! 6. Polyak update of the target critics (every `target_update_interval` steps)
//!
//! Gradients are taken with `Tensor::run_backward` w.r.t. exactly one network's parameters, so the
//! actor step cannot touch critic weights (and no `.grad` buffers need zeroing). Nothing here
//! synchronises with the device: the returned losses stay tensors until someone reads them.

use crate::actor::Actor;
use crate::adam::Adam;
use crate::buffer::TensorBatch;
use crate::config::{EntCoef, TqcConfig};
use crate::critic::Critics;
use rand_chacha::ChaCha8Rng;
use tch::{nn, no_grad, Device, Kind, Tensor};

/// Standard-normal noise for the two actor samples of one step, each `[B, A]`.
pub struct UpdateNoise {
    /// ε for `actor(s)` (the actor and α losses).
    pub pi: Tensor,
    /// ε' for `actor(s')` (the critic target).
    pub next: Tensor,
}

/// Scalars of one step, still on the device (0-dim tensors).
pub struct UpdateStats {
    pub critic_loss: Tensor,
    pub actor_loss: Tensor,
    /// `None` when α is fixed.
    pub ent_coef_loss: Option<Tensor>,
    /// α used in this step (before its own update).
    pub ent_coef: Tensor,
}

/// Host copies of [`UpdateStats`] (one sync).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateScalars {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub ent_coef_loss: Option<f64>,
    pub ent_coef: f64,
}

impl UpdateStats {
    pub fn to_host(&self) -> UpdateScalars {
        UpdateScalars {
            critic_loss: self.critic_loss.double_value(&[]),
            actor_loss: self.actor_loss.double_value(&[]),
            ent_coef_loss: self.ent_coef_loss.as_ref().map(|t| t.double_value(&[])),
            ent_coef: self.ent_coef.double_value(&[]),
        }
    }
}

/// The learned entropy coefficient: `log α` in its own VarStore with its own Adam.
pub struct EntropyTuner {
    pub vs: nn::VarStore,
    pub log_ent_coef: Tensor,
    pub optimizer: Adam,
    pub target_entropy: f64,
}

pub struct Tqc {
    pub cfg: TqcConfig,
    pub device: Device,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub actor: Actor,
    pub critic: Critics,
    pub critic_target: Critics,
    pub actor_optimizer: Adam,
    pub critic_optimizer: Adam,
    /// `Some` for `ent_coef = "auto…"`, `None` for a fixed α.
    pub ent: Option<EntropyTuner>,
    /// Gradient steps taken (sb3 `_n_updates`).
    pub n_updates: u64,
}

/// Quantile Huber loss (κ = 1) of `current [B, C, Q]` against `target [B, K]`, averaged over
/// batch, critics, quantiles and target atoms (sb3-contrib `quantile_huber_loss`,
/// `sum_over_quantiles = False`).
pub fn quantile_huber_loss(current: &Tensor, target: &Tensor) -> Tensor {
    let n_quantiles = current.size()[2];
    let tau = (Tensor::arange(n_quantiles, (Kind::Float, current.device())) + 0.5) / n_quantiles as f64;
    let tau = tau.view([1, 1, n_quantiles, 1]);
    // δ[b, c, i, j] = y[b, j] − Z[b, c, i]
    let delta = target.unsqueeze(1).unsqueeze(1) - current.unsqueeze(-1);
    let abs_delta = delta.abs();
    let huber = (&abs_delta - 0.5).where_self(&abs_delta.gt(1.0), &(delta.square() * 0.5));
    let below = delta.detach().lt(0.0).to_kind(Kind::Float);
    ((tau - below).abs() * huber).mean(Kind::Float)
}

/// Value and gradient w.r.t. `current` of [`quantile_huber_loss`], in closed form, so that no
/// autograd graph is built over the `[B, C, Q, K]` pairwise tensor (the largest tensor of the
/// update). With `δ = y_j − Z_{c,i}`, `c = clamp(δ, −1, 1)` and `w = |τ_i − 1[δ < 0]|`:
/// `H(δ) = c·(δ − c/2)` and `∂ℒ/∂Z_{c,i} = −Σ_j w·c / N`, `N = B·C·Q·K`.
///
/// `current: [B, C, Q]`, `target: [B, K]`, both f32. Returns `(loss [], grad [B, C, Q])`, both
/// detached, on `current`'s device. On the CPU this is one pass over the pairs in plain Rust
/// ([`quantile_huber_loss_and_grad_host`]): the tensor form below materialises the `[B, C, Q, K]`
/// pairs about ten times over, which was an eighth of a CPU update. Elsewhere it is the tensor
/// form ([`quantile_huber_loss_and_grad_tensor`]).
pub fn quantile_huber_loss_and_grad(current: &Tensor, target: &Tensor) -> (Tensor, Tensor) {
    let on_host = current.device() == Device::Cpu && target.device() == Device::Cpu;
    if on_host && current.kind() == Kind::Float && target.kind() == Kind::Float {
        let size = current.size();
        let (b, c, q) = (size[0] as usize, size[1] as usize, size[2] as usize);
        let k = target.size()[1] as usize;
        let cur = Vec::<f32>::try_from(current.detach().contiguous().view([-1]))
            .expect("quantile Huber: current quantiles are f32");
        let tgt = Vec::<f32>::try_from(target.detach().contiguous().view([-1]))
            .expect("quantile Huber: target atoms are f32");
        let (loss, grad) = quantile_huber_loss_and_grad_host(&cur, &tgt, b, c, q, k);
        let loss = Tensor::from_slice(&[loss as f32]).view([]);
        return (loss, Tensor::from_slice(&grad).view([b as i64, c as i64, q as i64]));
    }
    quantile_huber_loss_and_grad_tensor(current, target)
}

/// [`quantile_huber_loss_and_grad`] on host slices: `current` is `[B, C, Q]` and `target` is
/// `[B, K]`, both row-major. Returns the loss and `∂ℒ/∂current` (`[B, C, Q]`, row-major).
///
/// Per sample, the `C·Q` quantiles are the inner loop (independent accumulators, so it
/// vectorises) and the `K` target atoms the outer one; each quantile's sum over its `K` atoms is
/// accumulated in f32 (as the tensor form does), the loss over everything in f64.
pub fn quantile_huber_loss_and_grad_host(
    current: &[f32],
    target: &[f32],
    b: usize,
    c: usize,
    q: usize,
    k: usize,
) -> (f64, Vec<f32>) {
    let rows = c * q;
    assert_eq!(current.len(), b * rows, "quantile Huber: current is not [B, C, Q]");
    assert_eq!(target.len(), b * k, "quantile Huber: target is not [B, K]");
    // τ_i = (i + 0.5) / Q in f32, as `(arange(Q) + 0.5) / Q`; the weight of a negative δ is 1 − τ.
    let tau: Vec<f32> = (0..rows).map(|r| ((r % q) as f32 + 0.5) / q as f32).collect();
    let one_minus_tau: Vec<f32> = tau.iter().map(|t| 1.0 - t).collect();
    let mut grad = vec![0.0f32; b * rows];
    let mut loss_rows = vec![0.0f32; rows];
    let mut loss = 0.0f64;
    let n = (b * rows * k) as f64;
    for (s, (z, g)) in current.chunks_exact(rows).zip(grad.chunks_exact_mut(rows)).enumerate() {
        loss_rows.fill(0.0);
        for &y in &target[s * k..(s + 1) * k] {
            for ((((&z, g), l), &t), &u) in
                z.iter().zip(g.iter_mut()).zip(loss_rows.iter_mut()).zip(&tau).zip(&one_minus_tau)
            {
                let delta = y - z;
                let clipped = delta.clamp(-1.0, 1.0);
                let weight = if delta < 0.0 { u } else { t };
                let weighted = weight * clipped;
                *g += weighted;
                *l += weighted * (delta - clipped * 0.5);
            }
        }
        loss += loss_rows.iter().map(|&l| l as f64).sum::<f64>();
    }
    for g in &mut grad {
        *g = (-(*g as f64) / n) as f32;
    }
    (loss / n, grad)
}

/// The tensor form of [`quantile_huber_loss_and_grad`] (any device).
pub fn quantile_huber_loss_and_grad_tensor(current: &Tensor, target: &Tensor) -> (Tensor, Tensor) {
    no_grad(|| {
        let size = current.size();
        let n_quantiles = size[2];
        let tau = (Tensor::arange(n_quantiles, (Kind::Float, current.device())) + 0.5) / n_quantiles as f64;
        let tau = tau.view([1, 1, n_quantiles, 1]);
        let delta = target.unsqueeze(1).unsqueeze(1) - current.unsqueeze(-1);
        let clipped = delta.clamp(-1.0, 1.0);
        let weight = (tau.neg() + 1.0).where_self(&delta.lt(0.0), &tau);
        let weighted = weight * &clipped;
        let n = delta.numel() as f64;
        let grad = weighted.sum_dim_intlist(-1, false, None) / -n;
        let loss = (weighted * (delta - clipped * 0.5)).mean(Kind::Float);
        (loss, grad)
    })
}

impl Tqc {
    /// Fresh networks (PyTorch default init from `rng`), target critics = copies.
    pub fn new(
        cfg: &TqcConfig,
        obs_dim: usize,
        act_dim: usize,
        device: Device,
        rng: &mut ChaCha8Rng,
    ) -> Self {
        cfg.validate().expect("invalid TqcConfig");
        let actor = Actor::new(device, obs_dim, act_dim, &cfg.net_arch, rng);
        let critic =
            Critics::new(device, obs_dim, act_dim, &cfg.net_arch, cfg.n_critics, cfg.n_quantiles, rng);
        let critic_target = critic.frozen_copy();
        let adam = |p: &[Tensor]| Adam::new(p, cfg.learning_rate, cfg.adam_betas, cfg.adam_eps);
        let actor_optimizer = adam(&actor.params());
        let critic_optimizer = adam(&critic.params());
        let ent = match cfg.ent_coef {
            EntCoef::Auto { init } => {
                let vs = nn::VarStore::new(device);
                let init_t = Tensor::from_slice(&[(init as f32).ln()]).to_device(device);
                let log_ent_coef = vs.root().var_copy("log_ent_coef", &init_t);
                let optimizer = adam(std::slice::from_ref(&log_ent_coef));
                Some(EntropyTuner {
                    vs,
                    log_ent_coef,
                    optimizer,
                    target_entropy: cfg.target_entropy.resolve(act_dim),
                })
            }
            EntCoef::Fixed(_) => None,
        };
        Tqc {
            cfg: cfg.clone(),
            device,
            obs_dim,
            act_dim,
            actor,
            critic,
            critic_target,
            actor_optimizer,
            critic_optimizer,
            ent,
            n_updates: 0,
        }
    }

    /// Number of target atoms kept after truncation.
    pub fn n_target_quantiles(&self) -> i64 {
        self.cfg.n_target_quantiles() as i64
    }

    /// Current α as a device scalar (shape `[1]`).
    pub fn ent_coef(&self) -> Tensor {
        match &self.ent {
            Some(e) => e.log_ent_coef.detach().exp(),
            None => Tensor::from_slice(&[self.cfg.ent_coef.initial_value() as f32]).to_device(self.device),
        }
    }

    /// Standard-normal noise for one step, drawn from `rng` (host) and moved to the device.
    pub fn sample_noise(&self, rng: &mut ChaCha8Rng, batch_size: usize) -> UpdateNoise {
        let dims = [batch_size as i64, self.act_dim as i64];
        let mut draw = || {
            let v: Vec<f32> = (0..batch_size * self.act_dim)
                .map(|_| rand_distr::Distribution::sample(&rand_distr::StandardNormal, rng))
                .collect();
            Tensor::from_slice(&v).view(dims).to_device(self.device)
        };
        let pi = draw();
        let next = draw();
        UpdateNoise { pi, next }
    }

    /// Step 2: α for this step (before its update) and, if learned, one Adam step on log α.
    /// Returns `(α, ℒ_α)`.
    pub fn entropy_step(&mut self, log_prob: &Tensor) -> (Tensor, Option<Tensor>) {
        let ent_coef = self.ent_coef();
        let loss = self.ent.as_mut().map(|e| {
            let err = log_prob.detach() + e.target_entropy;
            let loss = no_grad(|| -(&e.log_ent_coef * &err).mean(Kind::Float));
            // d/d(log α) of −mean(log α · err) is −mean(err).
            let grad = -err.mean(Kind::Float).view([1]);
            e.optimizer.step(std::slice::from_ref(&e.log_ent_coef), &[grad]);
            loss
        });
        (ent_coef, loss)
    }

    /// Step 3: the truncated distributional target `y`, shape `[B, n_keep]` (no gradient).
    pub fn critic_target_values(
        &self,
        batch: &TensorBatch,
        next_noise: &Tensor,
        ent_coef: &Tensor,
    ) -> Tensor {
        no_grad(|| {
            let b = batch.next_obs.size()[0];
            let (next_actions, next_log_prob) = self.actor.sample(&batch.next_obs, next_noise);
            let next_z = self.critic_target.forward(&batch.next_obs, &next_actions);
            let (sorted, _) = next_z.reshape([b, -1]).sort(1, false);
            let kept = sorted.narrow(1, 0, self.n_target_quantiles());
            let soft = kept - ent_coef * next_log_prob.view([-1, 1]);
            &batch.rewards + (1.0 - &batch.dones) * self.cfg.gamma * soft
        })
    }

    /// Step 4: one Adam step of the critics on the quantile Huber loss. Returns `ℒ_Z`.
    /// (The loss gradient w.r.t. the quantiles is taken in closed form, see
    /// [`quantile_huber_loss_and_grad`]; the result equals autograd through
    /// [`quantile_huber_loss`], which the tests check.)
    pub fn critic_step(&mut self, batch: &TensorBatch, target: &Tensor) -> Tensor {
        let current_z = self.critic.forward(&batch.obs, &batch.actions);
        let (loss, grad_z) = quantile_huber_loss_and_grad(&current_z.detach(), target);
        // Back-propagate grad_z through the critics: ∂/∂θ of Σ Z·grad_z (grad_z constant).
        let surrogate = (&current_z * grad_z).sum(Kind::Float);
        let params = self.critic.params();
        let grads = Tensor::run_backward(&[&surrogate], &params, false, false);
        self.critic_optimizer.step(&params, &grads);
        loss
    }

    /// Step 5: one Adam step of the actor against the (updated) critics; gradients are taken
    /// w.r.t. the actor's parameters only. Returns `ℒ_π`.
    pub fn actor_step(
        &mut self,
        obs: &Tensor,
        actions_pi: &Tensor,
        log_prob: &Tensor,
        ent_coef: &Tensor,
    ) -> Tensor {
        let q_pi = self.critic.forward(obs, actions_pi).mean_dim(2, false, None).mean_dim(1, true, None);
        let loss = (ent_coef * log_prob - q_pi).mean(Kind::Float);
        let params = self.actor.params();
        let grads = Tensor::run_backward(&[&loss], &params, false, false);
        self.actor_optimizer.step(&params, &grads);
        loss.detach()
    }

    /// One gradient step on `batch` with the given noise (steps 1–6).
    pub fn update(&mut self, batch: &TensorBatch, noise: &UpdateNoise) -> UpdateStats {
        // 1. Current policy on s; its graph is kept for the actor loss.
        let (actions_pi, log_prob) = self.actor.sample(&batch.obs, &noise.pi);
        let log_prob = log_prob.view([-1, 1]);
        // 2.
        let (ent_coef, ent_coef_loss) = self.entropy_step(&log_prob);
        // 3. + 4.
        let target = self.critic_target_values(batch, &noise.next, &ent_coef);
        let critic_loss = self.critic_step(batch, &target);
        // 5.
        let actor_loss = self.actor_step(&batch.obs, &actions_pi, &log_prob, &ent_coef);
        // 6. (sb3 tests `gradient_step % interval` per train() call; with the default interval 1
        // both readings coincide.)
        self.n_updates += 1;
        if self.n_updates.is_multiple_of(self.cfg.target_update_interval) {
            self.critic_target.polyak_towards(&self.critic, self.cfg.tau);
        }
        UpdateStats { critic_loss, actor_loss, ent_coef_loss, ent_coef: ent_coef.view([]) }
    }
}
