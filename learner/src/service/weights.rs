//! [`ExportedActor`] → protocol [`PolicyWeights`] (names and shapes of
//! [`PolicyArchitecture::expected_tensors`]: the library's `mu.*` head is the protocol's `mean.*`).

use kgrl_protocol::{Activation, NamedTensor, PolicyArchitecture, PolicyWeights, Validate, ValidationError};

use crate::export::ExportedActor;

/// Why an exported actor has no protocol message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WeightsError {
    #[error("activation `{0}` has no protocol name")]
    Activation(String),
    #[error("exported actor without layer sizes")]
    NoLayers,
    #[error("exported actor lacks `{0}`")]
    MissingTensor(String),
    #[error("`{name}` has shape {got:?}, expected {expected:?}")]
    Shape { name: String, got: Vec<u32>, expected: Vec<u32> },
    #[error("exported policy weights: {0}")]
    Invalid(#[from] ValidationError),
}

/// The protocol message for an exported actor after `updates` gradient steps, validated.
pub fn policy_weights(actor: &ExportedActor, updates: u64) -> Result<PolicyWeights, WeightsError> {
    if actor.activation != "relu" {
        return Err(WeightsError::Activation(actor.activation.clone()));
    }
    if actor.layer_sizes.is_empty() {
        return Err(WeightsError::NoLayers);
    }
    let architecture = PolicyArchitecture {
        obs_dim: actor.obs_dim as u32,
        act_dim: actor.act_dim as u32,
        hidden: actor.layer_sizes[1..].iter().map(|&h| h as u32).collect(),
        activation: Activation::Relu,
        action_low: actor.action_low.clone(),
        action_high: actor.action_high.clone(),
    };
    let tensors = architecture
        .expected_tensors()
        .into_iter()
        .map(|(name, shape)| {
            let source = match name.strip_prefix("mean.") {
                Some(rest) => format!("mu.{rest}"),
                None => name.clone(),
            };
            let (src_shape, data) =
                actor.tensor(&source).ok_or_else(|| WeightsError::MissingTensor(source.clone()))?;
            let src_shape: Vec<u32> = src_shape.iter().map(|&d| d as u32).collect();
            if src_shape != shape {
                return Err(WeightsError::Shape { name: source, got: src_shape, expected: shape });
            }
            Ok(NamedTensor { name, shape, data: data.to_vec() })
        })
        .collect::<Result<Vec<_>, WeightsError>>()?;
    let w = PolicyWeights::new(actor.version, updates, architecture, tensors);
    w.validate()?;
    Ok(w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TqcConfig;
    use crate::learner::{EnvSpec, Learner};

    /// `tanh(mean(h))` from the protocol tensors alone (what a libtorch-free agent computes).
    fn act(w: &PolicyWeights, obs: &[f32]) -> Vec<f32> {
        let affine = |name: &str, x: &[f32]| -> Vec<f32> {
            let wt = w.tensor(&format!("{name}.weight")).unwrap();
            let b = w.tensor(&format!("{name}.bias")).unwrap();
            let n_in = wt.shape[1] as usize;
            (0..wt.shape[0] as usize)
                .map(|o| b.data[o] + (0..n_in).map(|i| wt.data[o * n_in + i] * x[i]).sum::<f32>())
                .collect()
        };
        let mut h = obs.to_vec();
        for i in 0..w.architecture.hidden.len() {
            h = affine(&format!("trunk.{i}"), &h).into_iter().map(|v| v.max(0.0)).collect();
        }
        affine("mean", &h).into_iter().map(f32::tanh).collect()
    }

    #[test]
    fn exported_actor_becomes_valid_protocol_weights() {
        let cfg =
            TqcConfig { net_arch: vec![8, 4], device: crate::DeviceChoice::Cpu, ..TqcConfig::thesis_sim() };
        let spec =
            EnvSpec { action_low: vec![-2.0, 0.0], action_high: vec![2.0, 1.0], ..EnvSpec::unit_box(3, 2) };
        let mut l = Learner::new(cfg, spec).unwrap();
        let exported = l.export_policy();
        let w = policy_weights(&exported, 42).unwrap();
        assert_eq!((w.version, w.updates), (1, 42));
        assert_eq!(w.architecture.hidden, vec![8, 4]);
        assert_eq!(w.architecture.action_low, vec![-2.0, 0.0]);
        let names: Vec<_> = w.tensors.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names[4..], ["mean.weight", "mean.bias", "log_std.weight", "log_std.bias"]);
        assert_eq!(w.tensor("mean.weight").unwrap().data, exported.tensor("mu.weight").unwrap().1);
        let obs = [0.3, -0.7, 1.1];
        let (a, b) = (act(&w, &obs), exported.deterministic_action(&obs));
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-6), "{a:?} vs {b:?}");
    }
}
