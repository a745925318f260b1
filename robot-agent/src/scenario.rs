//! One contract per world the agent drives (copper-style: one trait, one implementation per
//! world, wired by configuration). A [`Scenario`] owns its primitive's parameters; it takes the
//! settings every scenario shares (EU-KGRL's `t_s` and `C_mod`, the demonstrations, `Σ_E` from a
//! flag or from a live estimate), checks each once, builds the primitive and says what the agent
//! publishes about it. The run path of `robot-agent run` is written once against this trait; a
//! new world (the MuJoCo arm) is one more implementation.
//!
//! | scenario | output | `Σ_E` from an estimate | live estimates' frame | default rate |
//! |---|---|---|---|---|
//! | [`Sim2dScenario`] | `O = 2`, the plane (m) | its `x, y` block | `robot_base` | as fast as possible (the `external` adapter: 100 Hz, its controller's) |
//! | [`InsertionScenario`] | `O = 6`, `[x y z a_z a_y a_x]` in the target frame (m, rad) | its position block with the thesis's `1e−6 I₃` for the angles (R2), rotated into the target frame | `world` | as fast as possible (each agent step advances the simulated arm by 50 ms: 20 Hz of arm time) |

use std::path::PathBuf;

use kgrl_protocol::{PoseWithCovariance, PrimitiveSummary};
use nalgebra::Isometry3;

use crate::insertion::setup::InsertionPrimitiveParams;
use crate::insertion::task::{covariance_in_target, thesis_sigma_world, thesis_target};
use crate::primitives::demos::DemoSet;
use crate::primitives::{ExternalCovariance, Method, PrimitiveError, RecedingHorizon, SigmaEError};
use crate::sim2d::setup::Sim2dPrimitiveParams;
use crate::sim2d::Sim2dGeometry;

/// A scenario setting that is refused, by the flag that gave it.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("--t-s {t_s}: must be at most the reference length {n}")]
    SwitchIndex { t_s: usize, n: usize },
    #[error("--c-mod must be a positive number, got {0}")]
    CovarianceModifier(f64),
    #[error("--sigma-e {0}")]
    SigmaEFlag(SigmaEError),
    #[error("Σ_E from {camera}'s estimate of `{object}` {source}")]
    SigmaEEstimate {
        camera: String,
        object: String,
        #[source]
        source: SigmaEError,
    },
    #[error("--demos {paths:?}: {problem}")]
    Demos { paths: Vec<PathBuf>, problem: String },
}

/// One world's primitive: its parameters, `Σ_E` in its own dimension, the primitive and its
/// summary. See the [module docs](self).
pub trait Scenario {
    /// The scenario's name (its `--adapter` world).
    const NAME: &'static str;
    /// The primitive's output dimension `O`.
    const OUTPUT_DIM: usize;
    /// The reference length `N` the demonstrations are resampled to.
    const REFERENCE_LENGTH: usize;
    /// The frame live target estimates must be expressed in (`--target-frame`'s default).
    const ESTIMATE_FRAME: &'static str;
    /// The control rate without `--rate-hz`, Hz (`None`: as fast as possible, for a world
    /// simulated in this process; an adapter to a real controller sets its own).
    const DEFAULT_RATE_HZ: Option<f64>;
    /// EU-KGRL's switch index `t_s` (1-based) and covariance modifier `C_mod`, in the
    /// scenario's parameters.
    fn eu_mut(&mut self) -> (&mut usize, &mut f64);
    /// Sets `t_s` (at most [`Scenario::REFERENCE_LENGTH`]) and `C_mod` (positive), where given.
    fn set_eu(&mut self, t_s: Option<usize>, c_mod: Option<f64>) -> Result<(), ScenarioError> {
        let n = Self::REFERENCE_LENGTH;
        if let Some(t_s) = t_s.filter(|&t| t > n) {
            return Err(ScenarioError::SwitchIndex { t_s, n });
        }
        if let Some(c) = c_mod.filter(|c| !(c.is_finite() && *c > 0.0)) {
            return Err(ScenarioError::CovarianceModifier(c));
        }
        let (switch, modifier) = self.eu_mut();
        *switch = t_s.unwrap_or(*switch);
        *modifier = c_mod.unwrap_or(*modifier);
        Ok(())
    }
    /// `Σ_E` from `--sigma-e`'s numbers (`O` for a diagonal or `O × O`), in the scenario's
    /// flag frame (the 2-D scene: the plane; the insertion: the world).
    fn set_sigma_e_flag(&mut self, numbers: &[f64]) -> Result<(), ScenarioError>;
    /// `Σ_E` from the estimate collected before training (method.md §11.2).
    fn set_sigma_e_estimate(&mut self, estimate: &PoseWithCovariance) -> Result<(), ScenarioError>;
    /// The demonstrations the primitive is fitted on (`--demos`; `paths` name them in errors).
    fn set_demos(&mut self, demos: DemoSet, paths: &[PathBuf]) -> Result<(), ScenarioError>;
    /// `Σ_E` as the primitive will use it, row-major `O × O` (m², rad²), for logs.
    fn sigma_e_row_major(&self) -> Vec<f64>;
    /// Builds the receding-horizon primitive for `method`.
    fn build_primitive(&self, method: Method) -> Result<RecedingHorizon, PrimitiveError>;
    /// What the agent publishes about `primitive` (`PrimitiveSummary`), over `horizon` steps.
    fn summary(
        &self,
        agent_id: &str,
        method: kgrl_protocol::Method,
        primitive: &RecedingHorizon,
        horizon: usize,
    ) -> Result<PrimitiveSummary, PrimitiveError>;
}

fn estimate_error(e: &PoseWithCovariance) -> impl FnOnce(SigmaEError) -> ScenarioError + '_ {
    |source| ScenarioError::SigmaEEstimate {
        camera: e.camera_id.clone(),
        object: e.object_id.clone(),
        source,
    }
}

/// The thesis's 2-D simulation (and a robot in the plane through the `external` adapter).
#[derive(Debug, Clone, Default)]
pub struct Sim2dScenario {
    pub params: Sim2dPrimitiveParams,
    pub geometry: Sim2dGeometry,
}

impl Scenario for Sim2dScenario {
    const NAME: &'static str = "sim2d";
    const OUTPUT_DIM: usize = 2;
    const REFERENCE_LENGTH: usize = 400;
    const ESTIMATE_FRAME: &'static str = "robot_base";
    const DEFAULT_RATE_HZ: Option<f64> = None;

    fn eu_mut(&mut self) -> (&mut usize, &mut f64) {
        (&mut self.params.recipe.t_s, &mut self.params.recipe.c_mod)
    }

    fn set_sigma_e_flag(&mut self, numbers: &[f64]) -> Result<(), ScenarioError> {
        self.params.sigma_e =
            Some(ExternalCovariance::from_flag(numbers).map_err(ScenarioError::SigmaEFlag)?);
        Ok(())
    }

    fn set_sigma_e_estimate(&mut self, e: &PoseWithCovariance) -> Result<(), ScenarioError> {
        self.params.sigma_e = Some(crate::target::planar_covariance(e).map_err(estimate_error(e))?);
        Ok(())
    }

    fn set_demos(&mut self, demos: DemoSet, paths: &[PathBuf]) -> Result<(), ScenarioError> {
        let (o, n) = (demos.o(), demos.demos[0].nrows());
        let problem = if o != 2 {
            Some(format!("the 2-D scene needs 2-D positions [x y], got {o} columns"))
        } else if n < self.params.recipe.t_s {
            Some(format!(
                "demonstrations have {n} steps, fewer than t_s = {} (resample them to 400, as `robot-agent record` does)",
                self.params.recipe.t_s
            ))
        } else {
            None
        };
        if let Some(problem) = problem {
            return Err(ScenarioError::Demos { paths: paths.to_vec(), problem });
        }
        self.params.demos = Some(demos);
        Ok(())
    }

    fn sigma_e_row_major(&self) -> Vec<f64> {
        match &self.params.sigma_e {
            Some(s) => s.row_major(),
            None => self.geometry.sigma_g.to_vec(),
        }
    }

    fn build_primitive(&self, method: Method) -> Result<RecedingHorizon, PrimitiveError> {
        let reference = crate::sim2d::setup::reference(&self.params)?;
        crate::sim2d::setup::build(method, &self.params, &self.geometry, reference)
    }

    fn summary(
        &self,
        agent_id: &str,
        method: kgrl_protocol::Method,
        primitive: &RecedingHorizon,
        horizon: usize,
    ) -> Result<PrimitiveSummary, PrimitiveError> {
        crate::sim2d::setup::primitive_summary(agent_id, method, &self.params, primitive, horizon)
    }
}

/// R2's `Σ̃_g = blockdiag(Σ_g, 1e−6 I₃)` in the world, row-major 6×6 (m², rad²): the estimate's
/// position block with the thesis's angle variances (the form `--sigma-e` takes).
pub fn r2_sigma_world(e: &PoseWithCovariance) -> Vec<f64> {
    let mut world = thesis_sigma_world().row_major();
    for i in 0..3 {
        for j in 0..3 {
            world[i * 6 + j] = e.covariance[i * 6 + j];
        }
    }
    world
}

/// The connector insertion: the plug's 6-D pose in the (estimated) target frame.
#[derive(Debug, Clone)]
pub struct InsertionScenario {
    pub params: InsertionPrimitiveParams,
    /// The true target in the world: `Σ_E` is rotated from the world into its frame.
    pub truth: Isometry3<f64>,
}

impl Default for InsertionScenario {
    fn default() -> Self {
        Self { params: InsertionPrimitiveParams::default(), truth: thesis_target() }
    }
}

impl Scenario for InsertionScenario {
    const NAME: &'static str = "insertion";
    const OUTPUT_DIM: usize = 6;
    const REFERENCE_LENGTH: usize = 400;
    const ESTIMATE_FRAME: &'static str = "world";
    const DEFAULT_RATE_HZ: Option<f64> = None;

    fn eu_mut(&mut self) -> (&mut usize, &mut f64) {
        (&mut self.params.recipe.t_s, &mut self.params.recipe.c_mod)
    }

    fn set_sigma_e_flag(&mut self, numbers: &[f64]) -> Result<(), ScenarioError> {
        let world = ExternalCovariance::from_flag(numbers).map_err(ScenarioError::SigmaEFlag)?;
        self.params.sigma_e = covariance_in_target(&self.truth, &world).map_err(ScenarioError::SigmaEFlag)?;
        Ok(())
    }

    /// R2: `Σ̃_g = blockdiag(Σ_g, 1e−6 I₃)` (method.md §14.2, §15.10), `Σ_g` the estimate's
    /// position block (world), then into the target frame.
    fn set_sigma_e_estimate(&mut self, e: &PoseWithCovariance) -> Result<(), ScenarioError> {
        let world = ExternalCovariance::<6>::symmetric_part(&r2_sigma_world(e)).map_err(estimate_error(e))?;
        self.params.sigma_e = covariance_in_target(&self.truth, &world).map_err(estimate_error(e))?;
        Ok(())
    }

    fn set_demos(&mut self, demos: DemoSet, paths: &[PathBuf]) -> Result<(), ScenarioError> {
        if demos.o() != 6 {
            let problem =
                format!("the insertion needs 6-D poses [x y z a_z a_y a_x], got {} columns", demos.o());
            return Err(ScenarioError::Demos { paths: paths.to_vec(), problem });
        }
        self.params.demos = Some(demos);
        Ok(())
    }

    fn sigma_e_row_major(&self) -> Vec<f64> {
        self.params.sigma_e.row_major()
    }

    fn build_primitive(&self, method: Method) -> Result<RecedingHorizon, PrimitiveError> {
        crate::insertion::setup::build(method, &self.params, self.params.reference()?)
    }

    fn summary(
        &self,
        agent_id: &str,
        method: kgrl_protocol::Method,
        primitive: &RecedingHorizon,
        horizon: usize,
    ) -> Result<PrimitiveSummary, PrimitiveError> {
        let demos = self.params.demo_set();
        let gmm = self.params.fit(&demos)?;
        crate::summary::primitive_summary(
            agent_id,
            method,
            &demos,
            &gmm,
            primitive,
            horizon,
            self.params.recipe.t_s,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn estimate(cov: Vec<f64>) -> PoseWithCovariance {
        PoseWithCovariance {
            frame_id: "world".into(),
            stamp_ns: 0,
            position: [0.0; 3],
            orientation: [0.0, 0.0, 0.0, 1.0],
            covariance: cov,
            frames_used: 5,
            camera_id: "cam0".into(),
            object_id: "port".into(),
        }
    }

    /// Every scenario refuses the shared settings alike, by flag, and keeps what it had.
    fn refuses_alike<S: Scenario + Default>() {
        let mut s = S::default();
        let before = s.sigma_e_row_major();
        assert!(matches!(s.set_eu(Some(401), None), Err(ScenarioError::SwitchIndex { t_s: 401, n: 400 })));
        assert!(matches!(s.set_eu(None, Some(f64::NAN)), Err(ScenarioError::CovarianceModifier(_))));
        let e = s.set_sigma_e_flag(&[1.0; 3]).unwrap_err().to_string();
        assert!(e.starts_with("--sigma-e needs"), "{}: {e}", S::NAME);
        let mut bad = vec![0.0; 36];
        bad[0] = -1.0;
        let e = s.set_sigma_e_estimate(&estimate(bad)).unwrap_err().to_string();
        assert!(e.contains("cam0's estimate of `port`") && e.contains("not positive definite"), "{e}");
        assert_eq!(s.sigma_e_row_major(), before, "{}: a refused Σ_E leaves the old one", S::NAME);
        assert_eq!(before.len(), S::OUTPUT_DIM * S::OUTPUT_DIM);
        s.set_eu(Some(100), Some(7.0)).unwrap();
        assert_eq!(s.eu_mut(), (&mut 100, &mut 7.0));
    }

    #[test]
    fn shared_settings_are_checked_once_for_every_scenario() {
        refuses_alike::<Sim2dScenario>();
        refuses_alike::<InsertionScenario>();
    }

    /// The estimate's block lands where each scenario's primitive reads it.
    #[test]
    fn sigma_e_from_an_estimate_is_in_the_scenarios_own_dimension_and_frame() {
        let mut cov = vec![0.0; 36];
        for (i, v) in [4e-6, 1e-6, 9e-6, 1.0, 1.0, 1.0].iter().enumerate() {
            cov[i * 6 + i] = *v;
        }
        let mut planar = Sim2dScenario::default();
        planar.set_sigma_e_estimate(&estimate(cov.clone())).unwrap();
        assert_eq!(planar.sigma_e_row_major(), [4e-6, 0.0, 0.0, 1e-6]);
        let mut insertion = InsertionScenario::default();
        insertion.set_sigma_e_estimate(&estimate(cov)).unwrap();
        let s = insertion.sigma_e_row_major();
        // The thesis target: the port's x, y, z are the world's z, x, y; the angles keep 1e−6
        // (the estimate's own 1.0 rad² is not used).
        let diag: Vec<f64> = (0..6).map(|i| s[i * 6 + i]).collect();
        assert_eq!(diag, [9e-6, 4e-6, 1e-6, 1e-6, 1e-6, 1e-6]);
    }
}
