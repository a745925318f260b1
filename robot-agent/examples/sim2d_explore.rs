//! Checks a hyperparameter set for the 2-D simulation before training anything (method.md §14.1
//! "Choosing the unstated λ, β, ℓ, h"): null-trajectory landmarks and the exploration bound.
//! `cargo run --release -p kgrl-robot-agent --example sim2d_explore -- LAMBDA BETA ELL H`
use std::sync::Arc;

use kgrl_robot_agent::primitives::demos::DemoSet;
use kgrl_robot_agent::primitives::gmm::{fit_gmm, GmmFitConfig};
use kgrl_robot_agent::primitives::gmr::gmr;
use kgrl_robot_agent::primitives::*;
use kgrl_robot_agent::sim2d::demos::generate;
use kgrl_robot_agent::sim2d::Sim2dGeometry;
use nalgebra::DMatrix;

fn main() -> anyhow::Result<()> {
    let a: Vec<f64> = std::env::args().skip(1).map(|s| s.parse().unwrap()).collect();
    let (lambda, beta, ell, h) = (a[0], a[1], a[2], a[3] as usize);
    let demos = generate(9, 400, 2024);
    let mean140: Vec<f64> = (1..3).map(|k| demos.iter().map(|d| d[139][k]).sum::<f64>() / 9.0).collect();
    println!("demo mean at step 140: {mean140:?}");
    let arrays = demos.iter().map(|d| DMatrix::from_fn(400, 3, |i, j| d[i][j])).collect();
    let set = DemoSet::from_arrays(arrays, "gen")?;
    let c = a.get(4).map(|&c| c as usize).unwrap_or(5);
    let fit = fit_gmm(&set.data_matrix(), &GmmFitConfig { seed: 0, n_components: c, ..Default::default() })?;
    let reference = gmr(&fit.gmm, &set.time_grid())?;
    for n in [1, 100, 140, 200, 270, 284, 300, 350, 400] {
        let s = &reference.sigma[n - 1];
        println!(
            "GMR n={n:3} mu=({:.4},{:.4}) sd=({:.4},{:.4})",
            reference.mu[(n - 1, 0)],
            reference.mu[(n - 1, 1)],
            s[(0, 0)].sqrt(),
            s[(1, 1)].sqrt()
        );
    }
    let geom = Sim2dGeometry::default();
    let kernel: Arc<dyn Kernel> = Arc::new(Rbf::new(ell, 1.0)?);
    let sig_e = DMatrix::from_row_slice(2, 2, &geom.sigma_g);
    for method in [Method::Kgrl, Method::EuKgrl, Method::EuKgrlCorrected] {
        let mut cfg = RecedingConfig::new(reference.clone(), kernel.clone(), lambda, beta, h);
        cfg.method = method;
        cfg.eu = Some(EuConfig {
            t_s: 284,
            c_mod: 40.0,
            sigma_e: SigmaE::Constant(sig_e.clone()),
            mode: EuMode::Replace,
        });
        let rh = RecedingHorizon::new(cfg)?;
        let null = rh.null_trajectory();
        let cross =
            (1..null.nrows()).find(|&i| null[(i - 1, 1)] > 0.25 && null[(i, 1)] <= 0.25).map(|i| i + 1);
        let dmin = (0..null.nrows())
            .map(|i| {
                ((null[(i, 0)] - geom.obstacle[0]).powi(2) + (null[(i, 1)] - geom.obstacle[1]).powi(2)).sqrt()
            })
            .fold(f64::INFINITY, f64::min);
        println!(
            "{method:?}: rows {} crossing y=0.25 at step {cross:?}, min obstacle dist {dmin:.4}",
            null.nrows()
        );
        for n in [1, 100, 140, 200, 270, 280, 284, 285, 290, 300, 320, 350, 380, 400] {
            let b = rh.exploration_bound(n);
            println!(
                "  n={n:3} null=({:.4},{:.4}) bound sv=({:.4},{:.4})",
                null[(n - 1, 0)],
                null[(n - 1, 1)],
                b.singular_values[0],
                b.singular_values[1]
            );
        }
    }
    Ok(())
}
