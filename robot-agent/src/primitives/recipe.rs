//! What every scenario's primitive is made of, in one place: the demonstrations' GMM (its size,
//! seed and covariance floor), the GMR reference over the demonstrations' time grid, and the
//! receding-horizon LC-NS-KMP with its kernel, `λ`, `β`, `h` and EU-KGRL's switch (method.md
//! §4–§11). A scenario ([`crate::scenario`]) adds only what is its own: the demonstrations, the
//! constraints and `Σ_E`. The 2-D scene's and the insertion's parameters
//! ([`crate::sim2d::setup::Sim2dPrimitiveParams`], [`crate::insertion::setup::InsertionPrimitiveParams`])
//! each hold one [`PrimitiveRecipe`].

use std::sync::Arc;

use super::{
    fit_gmm, gmr, ConstraintSet, DemoSet, EuConfig, EuMode, Gmm, GmmFitConfig, Method, Rbf, RecedingConfig,
    RecedingHorizon, Reference, Result, SigmaE,
};

/// The hyperparameters a scenario's primitive is built with.
#[derive(Debug, Clone, PartialEq)]
pub struct PrimitiveRecipe {
    /// KMP regulariser `λ` (dimensionless).
    pub lambda: f64,
    /// Null-space gain `β` (dimensionless).
    pub beta: f64,
    /// RBF kernel length scale `ℓ` over the reference's normalised time (the kernel's amplitude
    /// is 1).
    pub length_scale: f64,
    /// Receding-horizon look-ahead `h` (points past the current index; 0: the one-point closed
    /// form of method.md §7).
    pub h: usize,
    /// GMM components fitted to the demonstrations.
    pub gmm_components: usize,
    /// Seed of the GMM's k-means++ initialisation.
    pub gmm_seed: u64,
    /// The GMM's covariance floor, added to every diagonal entry (the outputs' units squared,
    /// e.g. m², rad², and the time's). Near a target it, not the demonstrations' spread, can be
    /// the reference's variance.
    pub gmm_reg_covar: f64,
    /// EU-KGRL's switch index `t_s` (1-based reference index).
    pub t_s: usize,
    /// EU-KGRL's covariance modifier `C_mod` (positive).
    pub c_mod: f64,
}

impl PrimitiveRecipe {
    /// The GMM fit's settings: `n_components`, `seed` and `reg_covar` from this recipe, the
    /// others the fit's defaults.
    pub fn gmm_config(&self) -> GmmFitConfig {
        GmmFitConfig {
            n_components: self.gmm_components,
            seed: self.gmm_seed,
            reg_covar: self.gmm_reg_covar,
            ..Default::default()
        }
    }

    /// The GMM of `demos` ([`Self::gmm_config`]).
    pub fn fit(&self, demos: &DemoSet) -> Result<Gmm> {
        Ok(fit_gmm(&demos.data_matrix(), &self.gmm_config())?.gmm)
    }

    /// The GMR reference of `demos` over their time grid (`N` points, `O` outputs).
    pub fn reference(&self, demos: &DemoSet) -> Result<Reference> {
        gmr(&self.fit(demos)?, &demos.time_grid())
    }

    /// The receding-horizon primitive for `method` over `reference` (`N × O`), with the
    /// scenario's `constraints` (on all `N` indices) and `Σ_E` (`O × O`, the outputs' units
    /// squared) replacing the reference's covariance after `t_s`.
    pub fn build(
        &self,
        method: Method,
        reference: Reference,
        constraints: ConstraintSet,
        sigma_e: SigmaE,
    ) -> Result<RecedingHorizon> {
        let kernel = Arc::new(Rbf::new(self.length_scale, 1.0)?);
        let mut cfg = RecedingConfig::new(reference, kernel, self.lambda, self.beta, self.h);
        cfg.method = method;
        cfg.constraints = constraints;
        cfg.eu = Some(EuConfig { t_s: self.t_s, c_mod: self.c_mod, sigma_e, mode: EuMode::Replace });
        RecedingHorizon::new(cfg)
    }
}
