//! The actor as plain `f32` tensors, for a pure-Rust agent (no libtorch on the robot side).
//!
//! Layout: `trunk.{i}.weight [out, in]`, `trunk.{i}.bias [out]` for each hidden layer (ReLU after
//! each), then the heads `mu.weight/bias` and `log_std.weight/bias`; row-major, PyTorch layout.
//! The deterministic action is `tanh(mu(h))`, mapped to the env's Box with
//! `low + ½(a + 1)(high − low)`. [`ExportedActor::deterministic_action`] is the reference
//! evaluation (naive matrix-vector products).

use crate::actor::{Actor, LOG_STD_MAX, LOG_STD_MIN};
use crate::learner::EnvSpec;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExportedActor {
    /// Policy version (monotonic per learner).
    pub version: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[obs_dim, hidden_1, …, hidden_L]`; the heads map `hidden_L → act_dim`.
    pub layer_sizes: Vec<usize>,
    /// Activation after each trunk layer (always `"relu"`).
    pub activation: String,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    pub log_std_min: f32,
    pub log_std_max: f32,
    /// `(name, shape, row-major values)`.
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
}

/// Copy the actor's parameters to the host.
pub fn export_actor(actor: &Actor, version: u64, spec: &EnvSpec) -> ExportedActor {
    let tensors = actor
        .named_params()
        .into_iter()
        .map(|(name, t)| {
            let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
            let data =
                Vec::<f32>::try_from(&t.detach().to_device(tch::Device::Cpu).contiguous().flatten(0, -1))
                    .expect("actor parameters are f32");
            (name, shape, data)
        })
        .collect();
    let mut layer_sizes = vec![actor.obs_dim];
    layer_sizes.extend(actor.trunk.iter().map(|l| l.weight.size()[0] as usize));
    ExportedActor {
        version,
        obs_dim: actor.obs_dim,
        act_dim: actor.act_dim,
        layer_sizes,
        activation: "relu".into(),
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        log_std_min: LOG_STD_MIN as f32,
        log_std_max: LOG_STD_MAX as f32,
        tensors,
    }
}

/// `W x + b` with `W` row-major `[out, in]`.
fn affine(w: &[f32], b: &[f32], x: &[f32]) -> Vec<f32> {
    let n_in = x.len();
    b.iter()
        .enumerate()
        .map(|(o, &bo)| {
            let row = &w[o * n_in..(o + 1) * n_in];
            bo + row.iter().zip(x).map(|(wi, xi)| wi * xi).sum::<f32>()
        })
        .collect()
}

impl ExportedActor {
    /// The tensor `name`: `(shape, values)`.
    pub fn tensor(&self, name: &str) -> Option<(&[usize], &[f32])> {
        self.tensors.iter().find(|(n, _, _)| n == name).map(|(_, s, v)| (s.as_slice(), v.as_slice()))
    }

    fn layer(&self, prefix: &str) -> (&[f32], &[f32]) {
        let w = self.tensor(&format!("{prefix}.weight")).expect("weight").1;
        let b = self.tensor(&format!("{prefix}.bias")).expect("bias").1;
        (w, b)
    }

    /// `tanh(mean(obs))` in `[−1, 1]^A`, by naive matrix-vector products.
    pub fn deterministic_action(&self, obs: &[f32]) -> Vec<f32> {
        assert_eq!(obs.len(), self.obs_dim, "obs dimension");
        let mut h = obs.to_vec();
        for i in 0..self.layer_sizes.len() - 1 {
            let (w, b) = self.layer(&format!("trunk.{i}"));
            h = affine(w, b, &h).into_iter().map(|v| v.max(0.0)).collect();
        }
        let (w, b) = self.layer("mu");
        affine(w, b, &h).into_iter().map(f32::tanh).collect()
    }
}
