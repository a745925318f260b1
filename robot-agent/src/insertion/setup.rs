//! The insertion primitive: the five demonstrations → 7-component GMM → GMR → LC-NS-KMP with the
//! thesis's `|x| ≤ 2 cm, |y| ≤ 2 cm` constraints in the estimated target frame (method.md §14.2),
//! as a [`RecedingHorizon`] for each method, with `Σ_E = Σ̃_g` expressed in the target frame.
//!
//! The thesis does not state `λ, β, ℓ, h` for the robot. With `h = 0` the exploration gain along
//! a principal axis of variance `σ²` is `(β/γ)·λσ²/(k₀ + λσ²)` per unit `ζ` (§7), and we pick
//! `λ = 0.1, β = 1` (`γ = 1.1`):
//!
//! | where | variance (m²) | gain per unit ζ |
//! |---|---|---|
//! | KGRL, anywhere (demo spread ≤ 1 cm, GMM floor `reg_covar`) | ≤ 1e−4 | ≤ 9 µm |
//! | EU-KGRL after `t_s`, port `y` (world `x`): `C_mod · 1e−3` | 0.04 | ≈ 3.6 mm |
//! | EU-KGRL after `t_s`, port `x`, `z`: `C_mod · 1e−4` | 0.004 | ≈ 0.36 mm |
//! | EU-KGRL after `t_s`, angles: `C_mod · 1e−6` | 4e−5 | ≈ 4 µrad |
//!
//! so KGRL cannot move the plug by the ±2 mm the R1 estimates are off, while EU-KGRL can along
//! exactly the axis the estimate is uncertain in — and, being the null space of the
//! constraints, never outside the ±2 cm tube. `robot-agent-tools insertion bound` prints the bound
//! along the null trajectory.

use nalgebra::{DMatrix, DVector};

use super::task::{covariance_in_target, thesis_sigma_world, thesis_target};
use crate::primitives::demos::DemoSet;
use crate::primitives::gmm::{Gmm, GmmFitConfig};
use crate::primitives::{
    ConstraintSet, ExternalCovariance, Method, PrimitiveRecipe, RecedingHorizon, Reference, Result,
};

/// The committed demonstrations (`robot-agent/data/insertion/demo_*.csv`, from
/// `demos::write_demos`).
pub const DEMO_CSV: [&str; 5] = [
    include_str!("../../data/insertion/demo_1.csv"),
    include_str!("../../data/insertion/demo_2.csv"),
    include_str!("../../data/insertion/demo_3.csv"),
    include_str!("../../data/insertion/demo_4.csv"),
    include_str!("../../data/insertion/demo_5.csv"),
];

/// Hyperparameters of the insertion primitive (defaults: see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct InsertionPrimitiveParams {
    /// `λ, β, ℓ, h`, the GMM (thesis: 7 components; its floor `gmm_reg_covar` in m², rad²),
    /// `t_s` (thesis: 200) and `C_mod` (thesis: 40).
    pub recipe: PrimitiveRecipe,
    /// `Σ_E` in the target frame (m², rad²; layout `[x y z a_z a_y a_x]`); default: the
    /// thesis's `Σ̃_g` rotated from the world into the target frame.
    pub sigma_e: ExternalCovariance<6>,
    /// The lateral constraint `|x|, |y| ≤ limit` (m; thesis 0.02).
    pub lateral_limit: f64,
    /// The demonstrations; `None`: the committed ones.
    pub demos: Option<DemoSet>,
}

impl Default for InsertionPrimitiveParams {
    fn default() -> Self {
        Self {
            recipe: PrimitiveRecipe {
                lambda: 0.1,
                beta: 1.0,
                length_scale: 0.1,
                h: 0,
                gmm_components: 7,
                gmm_seed: 0,
                gmm_reg_covar: GmmFitConfig::default().reg_covar,
                t_s: 200,
                c_mod: 40.0,
            },
            sigma_e: covariance_in_target(&thesis_target(), &thesis_sigma_world())
                .expect("the thesis's Σ̃_g rotated is a covariance"),
            lateral_limit: 0.02,
            demos: None,
        }
    }
}

/// Parses the committed CSV demonstrations.
pub fn committed_demos() -> DemoSet {
    DemoSet::committed_csv(&DEMO_CSV, "robot-agent/data/insertion")
}

impl InsertionPrimitiveParams {
    /// The demonstrations the primitive is fitted on.
    pub fn demo_set(&self) -> DemoSet {
        self.demos.clone().unwrap_or_else(committed_demos)
    }

    /// The GMM of the demonstrations.
    pub fn fit(&self, demos: &DemoSet) -> Result<Gmm> {
        self.recipe.fit(demos)
    }

    /// The GMR reference of the demonstrations.
    pub fn reference(&self) -> Result<Reference> {
        self.recipe.reference(&self.demo_set())
    }
}

/// `|x| ≤ limit, |y| ≤ limit` on every one of `n` reference indices: `gᵀη ≥ c` with
/// `g = ±e₁, ±e₂`, `c = −limit`.
pub fn lateral_constraints(n: usize, limit: f64) -> Result<ConstraintSet> {
    let mut g = DMatrix::zeros(4, 6);
    g[(0, 0)] = 1.0;
    g[(1, 0)] = -1.0;
    g[(2, 1)] = 1.0;
    g[(3, 1)] = -1.0;
    ConstraintSet::uniform(n, &g, &DVector::from_element(4, -limit), None)
}

/// The receding-horizon primitive for `method`.
pub fn build(
    method: Method,
    params: &InsertionPrimitiveParams,
    reference: Reference,
) -> Result<RecedingHorizon> {
    let constraints = lateral_constraints(reference.n(), params.lateral_limit)?;
    params.recipe.build(method, reference, constraints, params.sigma_e.sigma_e())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn primitive(method: Method) -> RecedingHorizon {
        let p = InsertionPrimitiveParams::default();
        build(method, &p, p.reference().unwrap()).unwrap()
    }

    #[test]
    fn kgrl_cannot_move_the_plug_but_eu_kgrl_can_along_the_uncertain_axis() {
        let (kgrl, eu) = (primitive(Method::Kgrl), primitive(Method::EuKgrl));
        for n in [250, 300, 350, 400] {
            let k = kgrl.exploration_bound(n).singular_values[0];
            assert!(k < 2e-5, "KGRL bound at {n}: {k} m");
            let b = eu.exploration_bound(n);
            let s = b.s;
            // Port y (index 1) gets a few mm, x and z a fraction of a mm.
            assert!(s[(1, 1)] > 2.5e-3 && s[(1, 1)] < 5e-3, "EU y gain at {n}: {}", s[(1, 1)]);
            assert!(s[(0, 0)] > 2e-4 && s[(0, 0)] < 6e-4, "EU x gain at {n}: {}", s[(0, 0)]);
            assert!(s[(2, 2)] > 2e-4 && s[(2, 2)] < 6e-4, "EU z gain at {n}: {}", s[(2, 2)]);
        }
        // Before t_s both are KGRL.
        let (k, e) = (kgrl.exploration_bound(150), eu.exploration_bound(150));
        assert!((k.s.clone() - e.s.clone()).norm() < 1e-15);
    }

    #[test]
    fn constraints_hold_for_any_null_space_action() {
        let mut eu = primitive(Method::EuKgrl);
        let mut out = [0.0; 6];
        for n in 1..=400 {
            // The worst corner of ζ for the lateral axes, alternating.
            let s = if n % 2 == 0 { 1.0 } else { -1.0 };
            let info = eu.step(n, &[s, s, 0.0, 0.0, 0.0, 0.0], &mut out).unwrap();
            assert!(out[0].abs() <= 0.02 + 1e-6 && out[1].abs() <= 0.02 + 1e-6, "{n}: {out:?}");
            assert!(info.converged, "{n}");
        }
    }

    #[test]
    fn the_null_trajectory_ends_seated_on_the_axis() {
        let prim = primitive(Method::EuKgrl);
        let null = prim.null_trajectory();
        // On the axis and upright; the GMR's last component extrapolates the descent a little, so
        // the target ends up to 2 mm below the bottom (a gentle press on it, K_z · 1.2 mm ≈ 1 N).
        let last = null.row(399);
        assert!(last[0].abs() < 2e-4 && last[1].abs() < 2e-4, "{last}");
        assert!(last[2] < 0.5e-3 && last[2] > -2e-3, "{last}");
        assert!(last.columns(3, 3).iter().all(|a| a.abs() < 1e-3), "{last}");
        // It crosses the port face (z = 12 mm) close to the axis.
        let crossing = (0..400).find(|&i| null[(i, 2)] < 0.012).unwrap();
        assert!(crossing > 250, "enters the pocket after t_s: step {crossing}");
        assert!(
            null[(crossing, 0)].abs() < 3e-4 && null[(crossing, 1)].abs() < 3e-4,
            "{}",
            null.row(crossing)
        );
    }
}
