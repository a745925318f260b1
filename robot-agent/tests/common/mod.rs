//! Shared fixtures for the primitives integration tests.
#![allow(dead_code)]

use kgrl_robot_agent::primitives::*;
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// A smooth 2-D or 6-D reference with covariance growing along time, random SPD blocks.
pub fn reference(n: usize, o: usize, seed: u64) -> Reference {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = reference::linspace01(n);
    let mu = DMatrix::from_fn(n, o, |i, d| {
        let t = s[i];
        0.3 * (3.0 * t + d as f64).sin() + 0.1 * d as f64 * t
    });
    let sigma = (0..n)
        .map(|i| {
            let a = DMatrix::from_fn(o, o, |_, _| rng.random_range(-1.0..1.0));
            let scale = 1e-4 + 2e-2 * s[i];
            (&a * a.transpose()) * (0.2 * scale) + DMatrix::identity(o, o) * scale
        })
        .collect();
    Reference::new(Some(s), mu, sigma).unwrap()
}

/// Box `|x_d| ≤ half` on the first two outputs plus a half-plane, at every index.
pub fn box_halfplane(n: usize, o: usize, half: f64, with_halfplane: bool) -> ConstraintSet {
    let f = if with_halfplane { 5 } else { 4 };
    let mut g = DMatrix::zeros(f, o);
    g[(0, 0)] = 1.0;
    g[(1, 0)] = -1.0;
    g[(2, 1)] = 1.0;
    g[(3, 1)] = -1.0;
    let mut c = DVector::from_element(f, -half);
    if with_halfplane {
        g[(4, 0)] = 1.0;
        g[(4, 1)] = 1.0;
        c[4] = -0.8 * half;
    }
    ConstraintSet::uniform(n, &g, &c, None).unwrap()
}

pub fn config(reference: Reference, lambda: f64, beta: f64, h: usize) -> RecedingConfig {
    RecedingConfig::new(reference, Arc::new(Rbf::new(0.1, 1.0).unwrap()), lambda, beta, h)
}

/// The slow direct-formula LC-NS-KMP on the window of step `n`, mirroring the method.
pub fn slow_window<'a>(rh: &RecedingHorizon, kernel: &'a dyn Kernel, n: usize) -> LcNsKmp<'a> {
    let cfg = rh.config();
    let (a, e) = rh.window(n);
    let s = &cfg.reference.s[a - 1..e];
    let mu = cfg.reference.mu.rows(a - 1, e - a + 1).into_owned();
    let sig_lc = &rh.sigma_lc()[a - 1..e];
    let sig_ns = &rh.sigma_ns()[a - 1..e];
    let mut cons = Vec::new();
    let cs = &cfg.constraints;
    for i in a..=e {
        for k in cs.offset(i)..cs.offset(i + 1) {
            cons.push(PointConstraint { point: i - a, g: cs.g_row(k).to_vec(), c: cs.c(k) });
        }
    }
    let residual = matches!(cfg.method, Method::Residual | Method::ResidualConstrained);
    let ns = if residual { NullSpace::Residual(vec![0]) } else { NullSpace::Projector(vec![s[0]]) };
    let corrected = cfg.method == Method::EuKgrlCorrected;
    let params = KmpParams {
        lambda: cfg.lambda,
        beta: cfg.beta,
        variant: if residual { NsVariant::Thesis } else { cfg.ns_variant },
    };
    LcNsKmp::new(kernel, s, &mu, sig_lc, if corrected { Some(sig_ns) } else { None }, &cons, ns, params)
        .unwrap()
}

pub fn rand_zeta(rng: &mut impl Rng, o: usize) -> Vec<f64> {
    (0..o).map(|_| rng.random_range(-1.0..=1.0)).collect()
}
