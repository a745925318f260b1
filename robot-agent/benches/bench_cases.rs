//! Benchmark cases shared by `benches/primitives.rs` and `examples/bench_primitives.rs`.
#![allow(dead_code)]

use kgrl_robot_agent::primitives::*;
use nalgebra::{DMatrix, DVector};
use std::sync::Arc;

pub const N: usize = 400;
pub const LAMBDA: f64 = 20.0;
pub const BETA: f64 = 20.0;

/// O = 2: a passage-like 2-D path, KGRL, box-and-halfplane constraints at every index.
pub fn case_o2(h: usize) -> RecedingConfig {
    let s = reference::linspace01(N);
    let mu = DMatrix::from_fn(N, 2, |i, d| {
        let t = s[i];
        if d == 0 {
            0.5 * t
        } else {
            0.15 * (std::f64::consts::PI * t).sin()
        }
    });
    let sigma = (0..N)
        .map(|i| {
            let t = s[i];
            let v = 1e-4 + 2e-3 * (std::f64::consts::PI * t).sin().powi(2);
            DMatrix::from_row_slice(2, 2, &[v, 0.2 * v, 0.2 * v, 0.6 * v])
        })
        .collect();
    let reference = Reference::new(Some(s), mu, sigma).unwrap();
    // Box x ∈ [−0.01, 0.51], y ∈ [−0.02, 0.155] plus the half-plane y ≥ 0.4 x − 0.12.
    let g = DMatrix::from_row_slice(5, 2, &[1.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, -1.0, -0.4, 1.0]);
    let c = DVector::from_vec(vec![-0.01, -0.51, -0.02, -0.155, -0.12]);
    let mut cfg = RecedingConfig::new(reference, Arc::new(Rbf::new(0.1, 1.0).unwrap()), LAMBDA, BETA, h);
    cfg.constraints = ConstraintSet::uniform(N, &g, &c, None).unwrap();
    cfg
}

/// O = 6: an insertion-like pose trajectory in the target frame, EU-KGRL (t_s = 200,
/// C_mod = 40, Σ̃_g of §14.2 R1), the ±2 cm XY box of §14.2 at every index.
pub fn case_o6(h: usize) -> RecedingConfig {
    let s = reference::linspace01(N);
    let mu = DMatrix::from_fn(N, 6, |i, d| {
        let t = s[i];
        let f = 1.0 - t;
        match d {
            0 => 0.019 * (2.0 * std::f64::consts::PI * t).cos() * f,
            1 => 0.015 * (3.0 * t).sin() * f,
            2 => 0.1 * f,
            _ => 0.05 * (d as f64 * t).sin() * f,
        }
    });
    let sigma = (0..N)
        .map(|i| {
            let f = 1.0 - s[i];
            let v = 1e-6 + 1e-4 * f * f;
            let mut m = DMatrix::identity(6, 6) * v;
            m[(0, 1)] = 0.3 * v;
            m[(1, 0)] = 0.3 * v;
            for k in 3..6 {
                m[(k, k)] = 0.1 * v;
            }
            m
        })
        .collect();
    let reference = Reference::new(Some(s), mu, sigma).unwrap();
    let mut g = DMatrix::zeros(4, 6);
    g[(0, 0)] = 1.0;
    g[(1, 0)] = -1.0;
    g[(2, 1)] = 1.0;
    g[(3, 1)] = -1.0;
    let c = DVector::from_element(4, -0.02);
    let mut cfg = RecedingConfig::new(reference, Arc::new(Rbf::new(0.1, 1.0).unwrap()), LAMBDA, BETA, h);
    cfg.constraints = ConstraintSet::uniform(N, &g, &c, None).unwrap();
    cfg.method = Method::EuKgrl;
    let se = DMatrix::from_diagonal(&DVector::from_vec(vec![1e-3, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6]));
    cfg.eu = Some(EuConfig { t_s: 200, c_mod: 40.0, sigma_e: SigmaE::Constant(se), mode: EuMode::Replace });
    cfg
}
