//! The movement primitive of the 2-D simulation: demonstrations → GMM → GMR → LC-NS-KMP with the
//! restricted-zone constraints, as [`RecedingHorizon`] for each method.
//!
//! The thesis leaves `λ, β, ℓ, h` and the number of GMM components unstated (method.md §15.1).
//! Our values ([`Sim2dPrimitiveParams::default`]) were chosen with the one-point closed form of
//! §7 and checked with `cargo run --release -p kgrl-robot-agent --example sim2d_explore -- 50 200
//! 0.1 0 5` (the exploration bound along the null trajectory):
//!
//! | where | demo σ | KGRL bound `|Δp|/|ζ|` | EU-KGRL bound |
//! |---|---|---|---|
//! | obstacle, step 140 | ≈ 3 cm | ≈ 3.8 / 2.8 cm | same (before `t_s`) |
//! | passage, step 284 | ≈ 1 cm | ≈ 1.3 / 0.2 cm | same |
//! | goal, steps 350–450 | ≈ 0.3–1 cm | ≈ 0.2–0.4 / < 0.1 cm | ≈ 53 / 27 cm |
//!
//! so KGRL can steer around the obstacle but cannot reach goals σ_x ≈ 3 cm away, while EU-KGRL's
//! exploration covers the whole goal region (requirement 5); the EU-KGRL null trajectory jumps
//! left after `t_s` (x ≈ 0.47 → 0.16), the "abrupt offset" the thesis reports, and the corrected
//! variant keeps KGRL's null trajectory.

use nalgebra::{DMatrix, DVector};

use crate::primitives::demos::DemoSet;
use crate::primitives::gmm::GmmFitConfig;
use crate::primitives::{
    ConstraintSet, ExternalCovariance, Method, PrimitiveRecipe, RecedingHorizon, Reference, Result, SigmaE,
};

use kgrl_protocol::PrimitiveSummary;

use super::geometry::Sim2dGeometry;

/// The committed demonstrations (`robot-agent/data/sim2d/demo_*.csv`, from `demos::write_demos`).
pub const DEMO_CSV: [&str; 9] = [
    include_str!("../../data/sim2d/demo_1.csv"),
    include_str!("../../data/sim2d/demo_2.csv"),
    include_str!("../../data/sim2d/demo_3.csv"),
    include_str!("../../data/sim2d/demo_4.csv"),
    include_str!("../../data/sim2d/demo_5.csv"),
    include_str!("../../data/sim2d/demo_6.csv"),
    include_str!("../../data/sim2d/demo_7.csv"),
    include_str!("../../data/sim2d/demo_8.csv"),
    include_str!("../../data/sim2d/demo_9.csv"),
];

/// Hyperparameters of the simulation's primitive (defaults: see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct Sim2dPrimitiveParams {
    /// `λ, β, ℓ, h`, the GMM, `t_s` (thesis: 284) and `C_mod` (thesis: 40).
    pub recipe: PrimitiveRecipe,
    /// External covariance `Σ_E` (2×2, m²); `None`: the simulation's `Σ_g` (thesis).
    pub sigma_e: Option<ExternalCovariance<2>>,
    /// The demonstrations (`robot-agent run --demos DIR`, e.g. recorded with `robot-agent
    /// record`); `None`: the committed ones.
    pub demos: Option<DemoSet>,
}

impl Default for Sim2dPrimitiveParams {
    fn default() -> Self {
        Self {
            recipe: PrimitiveRecipe {
                lambda: 50.0,
                beta: 200.0,
                length_scale: 0.1,
                h: 0,
                gmm_components: 5,
                gmm_seed: 0,
                gmm_reg_covar: GmmFitConfig::default().reg_covar,
                t_s: 284,
                c_mod: 40.0,
            },
            sigma_e: None,
            demos: None,
        }
    }
}

/// Parses the committed CSV demonstrations.
pub fn committed_demos() -> DemoSet {
    DemoSet::committed_csv(&DEMO_CSV, "robot-agent/data/sim2d")
}

impl Sim2dPrimitiveParams {
    /// The demonstrations the primitive is fitted on.
    pub fn demo_set(&self) -> DemoSet {
        self.demos.clone().unwrap_or_else(committed_demos)
    }
}

/// GMR reference of the demonstrations (`params.demos`, default the committed ones).
pub fn reference(params: &Sim2dPrimitiveParams) -> Result<Reference> {
    params.recipe.reference(&params.demo_set())
}

/// What the agent publishes about its primitive (`PrimitiveSummary`): the demonstrations, the
/// GMM, the GMR reference, the null trajectory over the task's `horizon` (steps past `N` reuse
/// index `N`) and the exploration bound per step (`S_r` and its singular values).
pub fn primitive_summary(
    agent_id: &str,
    method: kgrl_protocol::Method,
    params: &Sim2dPrimitiveParams,
    primitive: &RecedingHorizon,
    horizon: usize,
) -> Result<PrimitiveSummary> {
    let demos = params.demo_set();
    let gmm = params.recipe.fit(&demos)?;
    crate::summary::primitive_summary(agent_id, method, &demos, &gmm, primitive, horizon, params.recipe.t_s)
}

/// The restricted zone's constraints on `n` reference indices.
pub fn zone_constraints(geometry: &Sim2dGeometry, n: usize) -> Result<ConstraintSet> {
    let per = (1..=n)
        .map(|i| {
            geometry
                .zone_constraint(i)
                .map(|(g, c)| (DMatrix::from_row_slice(1, 2, &g), DVector::from_element(1, c)))
        })
        .collect();
    ConstraintSet::per_step(2, per)
}

/// The receding-horizon primitive for `method`, with `Σ_E = params.sigma_e` (default: the
/// simulation's `Σ_g`).
pub fn build(
    method: Method,
    params: &Sim2dPrimitiveParams,
    geometry: &Sim2dGeometry,
    reference: Reference,
) -> Result<RecedingHorizon> {
    let constraints = zone_constraints(geometry, reference.n())?;
    let sigma_e = match &params.sigma_e {
        Some(s) => s.sigma_e(),
        None => SigmaE::Constant(DMatrix::from_row_slice(2, 2, &geometry.sigma_g)),
    };
    params.recipe.build(method, reference, constraints, sigma_e)
}
