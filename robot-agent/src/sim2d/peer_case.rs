//! The 2-D run as a case file for a Python peer (`robot-agent-tools sim2d case`): everything a NumPy
//! re-implementation of one (method, seed) training run needs to do the *same* run as
//! `kgrl run --method M --seed S`, without re-fitting the primitive.
//!
//! The Python stack it feeds (`deploy/benches/sb3_sim2d.py`, the thesis's kind of stack:
//! sb3-contrib TQC plus a NumPy primitive step) is the peer of `kgrl bench stack`. The file holds:
//!
//! * the primitive as `robot-agent/benches/numpy_step.py` evaluates it: `s` (N), `mu` (N × 2, m),
//!   `sigma_lc` (N × 2 × 2, m², the covariances the method's step uses: EU-KGRL's replaced ones
//!   from `t_s` on), `constraints` (per index: `[[g, c], …]` with `gᵀη ≥ c`), `lambda`, `beta`,
//!   `h`, `length_scale`, `amplitude`;
//! * `start` (m): the null trajectory at step 1, where every episode starts (method.md §13);
//! * `goals` (episodes × 2, m): the true goals in order, from the same seeded sampler as the agent;
//! * `geometry` (walls, obstacle, zone, `μ_g`, `Σ_g`, success radius) and `rules` (horizon, block
//!   limit, reward weights) of method.md §14.1;
//! * `n`, `zeta`, `rust_out`: a fidelity check, the Rust primitive's output at `n[k]` for
//!   `zeta[k]`, which the peer must reproduce before it trains.
//!
//! Only the kernel-regression methods whose step is `numpy_step.py`'s formula are exported (KGRL,
//! EU-KGRL); the others are refused by name.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

use crate::primitives::Method;

use super::setup::{build, reference, Sim2dPrimitiveParams};
use super::{GoalSampler, Sim2dGeometry, Sim2dRules};

/// Why a case cannot be written.
#[derive(Debug, thiserror::Error)]
pub enum PeerCaseError {
    #[error("method {0:?} has no NumPy peer (its step is not the kernel-regression formula of numpy_step.py); use kgrl or eu-kgrl")]
    Unsupported(Method),
    #[error("the primitive: {0}")]
    Primitive(#[from] crate::primitives::PrimitiveError),
}

/// The case of one (method, seed) run of `episodes` episodes with the default scene and
/// primitive; `check_steps` fidelity samples (evenly spread over the horizon, random ζ ∈ [−1, 1]²).
pub fn peer_case(
    method: Method,
    seed: u64,
    episodes: usize,
    check_steps: usize,
) -> Result<Value, PeerCaseError> {
    if !matches!(method, Method::Kgrl | Method::EuKgrl) {
        return Err(PeerCaseError::Unsupported(method));
    }
    let params = Sim2dPrimitiveParams::default();
    let geometry = Sim2dGeometry::default();
    let rules = Sim2dRules::default();
    let reference = reference(&params)?;
    let mut primitive = build(method, &params, &geometry, reference)?;
    let cfg = primitive.config().clone();
    let (n_ref, o) = (primitive.n_ref(), primitive.o());
    let rows = |m: &nalgebra::DMatrix<f64>| -> Vec<Vec<f64>> {
        (0..m.nrows()).map(|i| m.row(i).iter().copied().collect()).collect()
    };
    let sigma_lc: Vec<Vec<Vec<f64>>> = primitive.sigma_lc().iter().map(rows).collect();
    let constraints: Vec<Vec<(Vec<f64>, f64)>> =
        (1..=n_ref).map(|i| cfg.constraints.rows(i).map(|(g, c)| (g.to_vec(), c)).collect()).collect();
    let start: Vec<f64> = primitive.null_trajectory().row(0).iter().copied().collect();
    let mut sampler = GoalSampler::new(geometry.mu_g, geometry.sigma_g, seed);
    let goals: Vec<[f64; 2]> = (0..episodes).map(|_| sampler.sample()).collect();

    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_cafe);
    let (mut ns, mut zetas, mut outs) = (Vec::new(), Vec::new(), Vec::new());
    let mut out = vec![0.0; o];
    for k in 0..check_steps {
        let n = 1 + k * rules.horizon / check_steps.max(1);
        let z: Vec<f64> = (0..o).map(|_| rng.random_range(-1.0..=1.0)).collect();
        primitive.reset();
        primitive.step(n, &z, &mut out)?;
        ns.push(n);
        zetas.push(z);
        outs.push(out.clone());
    }
    Ok(json!({
        "method": format!("{method:?}"),
        "seed": seed,
        "episodes": episodes,
        "s": cfg.reference.s,
        "mu": rows(&cfg.reference.mu),
        "sigma_lc": sigma_lc,
        "lambda": cfg.lambda,
        "beta": cfg.beta,
        "h": cfg.h,
        "length_scale": params.recipe.length_scale,
        "amplitude": 1.0,
        "constraints": constraints,
        "t_s": params.recipe.t_s,
        "start": start,
        "goals": goals,
        "geometry": geometry,
        "rules": {
            "horizon": rules.horizon,
            "block_limit": rules.block_limit,
            "action_weight": rules.action_weight,
            "obstacle_weight": rules.obstacle_weight,
            "success_reward": rules.success_reward,
        },
        "n": ns,
        "zeta": zetas,
        "rust_out": outs,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_case_holds_the_agents_goals_and_start() {
        let c = peer_case(Method::EuKgrl, 3, 4, 5).unwrap();
        let mut s = GoalSampler::new(Sim2dGeometry::default().mu_g, Sim2dGeometry::default().sigma_g, 3);
        let first = s.sample();
        assert_eq!(c["goals"][0][0].as_f64(), Some(first[0]));
        assert_eq!(c["goals"].as_array().unwrap().len(), 4);
        assert_eq!(c["mu"].as_array().unwrap().len(), 400);
        assert_eq!(c["sigma_lc"].as_array().unwrap().len(), 400);
        assert_eq!(c["rust_out"].as_array().unwrap().len(), 5);
        // EU-KGRL's covariances from t_s on are the inflated Σ_E (x-variance C_mod·0.001 = 0.04).
        let after = c["sigma_lc"][300][0][0].as_f64().unwrap();
        let before = c["sigma_lc"][100][0][0].as_f64().unwrap();
        assert!((after - 0.04).abs() < 1e-9 && before < 0.01, "{before} {after}");
    }

    #[test]
    fn methods_without_a_numpy_peer_are_refused_by_name() {
        let e = peer_case(Method::Residual, 0, 1, 1).unwrap_err().to_string();
        assert!(e.contains("Residual") && e.contains("kgrl or eu-kgrl"), "{e}");
    }
}
