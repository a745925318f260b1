//! The `PrimitiveSummary` message an agent publishes about its movement primitive, for viewers
//! and logs: the demonstrations, the GMM, the GMR reference, the null trajectory, and the
//! exploration bound per step. Shared by every task (2-D simulation, insertion).

use kgrl_protocol::{GmmComponent, Matrix, PrimitiveSummary};
use nalgebra::DMatrix;

use crate::primitives::{gmr, DemoSet, Gmm, RecedingHorizon, Result};

fn matrix(m: &DMatrix<f64>) -> Matrix {
    // Row-major, as the protocol's Matrix is.
    Matrix::new(m.nrows() as u32, m.ncols() as u32, m.transpose().as_slice().to_vec())
}

/// The summary of `primitive`, fitted as `gmm` on `demos`: the null trajectory over the task's
/// `horizon` (steps past `N` reuse index `N`), the exploration bound per step (`S_r`, `O × O`,
/// and its singular values), and `t_s` (EU-KGRL's switch index; `N` for the other methods).
pub fn primitive_summary(
    agent_id: &str,
    method: kgrl_protocol::Method,
    demos: &DemoSet,
    gmm: &Gmm,
    primitive: &RecedingHorizon,
    horizon: usize,
    t_s: usize,
) -> Result<PrimitiveSummary> {
    let reference = gmr(gmm, &demos.time_grid())?;
    let (n, o) = (reference.n(), reference.o());
    let null = primitive.null_trajectory();
    let null_rows: Vec<f64> =
        (1..=horizon).flat_map(|h| (0..o).map(move |d| null[(h.min(n) - 1, d)])).collect();
    let bounds: Vec<_> = (1..=horizon).map(|h| primitive.exploration_bound(h)).collect();
    let bound: Vec<f64> = bounds.iter().flat_map(|b| b.singular_values.iter().copied()).collect();
    // S_r row-major, one O × O block per step.
    let map: Vec<f64> = bounds.iter().flat_map(|b| b.s.transpose().as_slice().to_vec()).collect();
    let mut cov = Vec::with_capacity(n * o * o);
    for s in &reference.sigma {
        cov.extend_from_slice(s.transpose().as_slice());
    }
    let t_s = match method {
        kgrl_protocol::Method::EuKgrl | kgrl_protocol::Method::EuKgrlCorrected => t_s,
        _ => n,
    };
    Ok(PrimitiveSummary {
        agent_id: agent_id.to_owned(),
        method,
        output_dim: o as u32,
        demos: demos.demos.iter().map(matrix).collect(),
        gmm: (0..gmm.n_components())
            .map(|c| GmmComponent {
                weight: gmm.weights[c],
                mean: gmm.means[c].as_slice().to_vec(),
                covariance: matrix(&gmm.covariances[c]),
            })
            .collect(),
        reference_mean: matrix(&reference.mu),
        reference_cov: Matrix::new((n * o) as u32, o as u32, cov),
        null_trajectory: Matrix::new(horizon as u32, o as u32, null_rows),
        exploration_bound: Matrix::new(horizon as u32, o as u32, bound),
        exploration_map: Matrix::new((horizon * o) as u32, o as u32, map),
        t_s: t_s as u32,
    })
}
