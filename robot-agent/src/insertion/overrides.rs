//! The insertion's settings that flags override, shared by `robot-agent run --adapter insertion`
//! and `robot-agent-tools insertion bound | check`: the primitive's hyperparameters, the task's
//! rules (Σ_E is the scenario's: [`crate::scenario::Scenario::set_sigma_e_flag`]). Each value is checked here, once, and a bad one is named by its flag.

use clap::builder::TypedValueParser as _;

use super::setup::InsertionPrimitiveParams;
use super::task::InsertionRules;
use super::ObservationScaling;

/// A flag value these settings refuse.
#[derive(Debug, thiserror::Error)]
pub enum OverrideError {
    #[error("{flag} must be a positive number, got {value}")]
    NotPositive { flag: &'static str, value: f64 },
    #[error("--success-depth-mm must be a positive number of at most the 12 mm seated depth, got {0}")]
    SuccessDepth(f64),
    #[error("--force-weight must be a non-negative number, got {0}")]
    ForceWeight(f64),
}

/// The insertion primitive's hyperparameters the thesis does not state (method.md §14.1: choose
/// them so the reported behaviour can appear, and check the bound before training); unset
/// flags keep the defaults of [`InsertionPrimitiveParams`].
#[derive(clap::Args, Debug, Clone, Default, serde::Serialize)]
pub struct PrimitiveOverrides {
    /// `insertion`: the KMP regulariser λ (default 0.1).
    #[arg(long)]
    pub lambda: Option<f64>,
    /// `insertion`: the null-space gain β (default 1).
    #[arg(long)]
    pub beta: Option<f64>,
    /// `insertion`: the GMM's covariance floor `reg_covar`, m² (default 1e-5).
    #[arg(long)]
    pub reg_covar: Option<f64>,
}

impl PrimitiveOverrides {
    /// Whether any flag is given.
    pub fn any(&self) -> bool {
        self.lambda.is_some() || self.beta.is_some() || self.reg_covar.is_some()
    }

    /// Puts the given values into `params`; a value that is not a positive finite number is an
    /// error that names its flag.
    pub fn apply(&self, params: &mut InsertionPrimitiveParams) -> Result<(), OverrideError> {
        for (flag, v, slot) in [
            ("--lambda", self.lambda, &mut params.recipe.lambda),
            ("--beta", self.beta, &mut params.recipe.beta),
            ("--reg-covar", self.reg_covar, &mut params.recipe.gmm_reg_covar),
        ] {
            if let Some(v) = v {
                if !(v.is_finite() && v > 0.0) {
                    return Err(OverrideError::NotPositive { flag, value: v });
                }
                *slot = v;
            }
        }
        Ok(())
    }
}

/// The insertion task's settings the thesis does not give (method.md §15.9: the success
/// threshold; §14.2: the observation's units) or that study its reward; unset flags keep
/// [`InsertionRules::default`].
#[derive(clap::Args, Debug, Clone, Default, serde::Serialize)]
pub struct RuleOverrides {
    /// `insertion`: success needs the plug's tip within this distance of the true seat along the
    /// port's axis, mm (default 0.5).
    #[arg(long)]
    pub success_depth_mm: Option<f64>,
    /// `insertion`: the observation's position and force units: `linear` (cm, 10 N), `coarse`
    /// (10 cm, 10 N: the pose tells the phase, not the millimetre; README "R2, measured") or
    /// `log` (`sign · ln(1 + |v| / v₀)` with 1 mm and 1 N).
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(ObservationScaling::NAMES)
        .map(|s| s.parse::<ObservationScaling>().expect("a listed name")))]
    pub observation: Option<ObservationScaling>,
    /// `insertion`: the force cost's weight `w` in `r_f = −w fᵀf` (default the thesis's 0.01;
    /// another value studies the reward, not the thesis).
    #[arg(long)]
    pub force_weight: Option<f64>,
}

impl RuleOverrides {
    /// The task's rules with the given values; a depth that is not a positive finite number up to
    /// the seated depth, or a weight that is not a non-negative finite number, is an error that
    /// names its flag.
    pub fn rules(&self) -> Result<InsertionRules, OverrideError> {
        let mut rules = InsertionRules::default();
        if let Some(mm) = self.success_depth_mm {
            if !(mm.is_finite() && mm > 0.0 && mm <= 12.0) {
                return Err(OverrideError::SuccessDepth(mm));
            }
            rules.success_depth = mm * 1e-3;
        }
        if let Some(w) = self.force_weight {
            if !(w.is_finite() && w >= 0.0) {
                return Err(OverrideError::ForceWeight(w));
            }
            rules.force_weight = w;
        }
        if let Some(o) = self.observation {
            rules.observation = o;
        }
        Ok(rules)
    }
}
