//! Bias correction: a rigid transform fitted between mean estimates and ground truth
//! (Kabsch–Umeyama with the scale fixed to 1, method.md §14.3), saved to a file and applied to
//! every later estimate.
//!
//! Fit: centre both point sets, `H = Σ (μ_i − μ̄)(g_i − ḡ)ᵀ`, `H = U S Vᵀ`,
//! `R = V diag(1, 1, det(V Uᵀ)) Uᵀ` (so `det R = +1`), `t = ḡ − R μ̄`. Corrected estimate:
//! `g = R μ + t`; orientation `R · R_est`; covariance rotated by `R` (σ̃ and `d_max` are invariant).

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::covariance::rotate_covariance;
use crate::VisionError;

/// A fitted bias correction (`corrected = rotation · estimate + translation`, robot frame, m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BiasCorrection {
    /// Row-major 3×3 rotation (`rotation[i]` is row `i`).
    pub rotation: [[f64; 3]; 3],
    /// Translation, m.
    pub translation: [f64; 3],
    /// Number of (estimate, truth) pairs it was fitted on.
    pub pairs: usize,
    /// RMS residual of the fit, m.
    pub rms_residual_m: f64,
}

impl BiasCorrection {
    /// The identity correction.
    pub fn identity() -> Self {
        Self {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
            pairs: 0,
            rms_residual_m: 0.0,
        }
    }

    /// Fits the correction on pairs `(estimate mean, ground truth)` (m). Needs ≥ 3 pairs that are
    /// not collinear.
    pub fn fit(estimates: &[Vector3<f64>], truths: &[Vector3<f64>]) -> Result<Self, VisionError> {
        if estimates.len() != truths.len() {
            return Err(VisionError::Invalid(format!(
                "bias fit: {} estimates but {} ground truths",
                estimates.len(),
                truths.len()
            )));
        }
        if estimates.len() < 3 {
            return Err(VisionError::Invalid(format!("bias fit: needs ≥ 3 pairs, got {}", estimates.len())));
        }
        if estimates.iter().chain(truths).any(|v| !v.iter().all(|x| x.is_finite())) {
            return Err(VisionError::Invalid("bias fit: non-finite point".into()));
        }
        let n = estimates.len() as f64;
        let mu = estimates.iter().sum::<Vector3<f64>>() / n;
        let g = truths.iter().sum::<Vector3<f64>>() / n;
        let h: Matrix3<f64> = estimates.iter().zip(truths).map(|(e, t)| (e - mu) * (t - g).transpose()).sum();
        let svd = h.svd(true, true);
        if svd.singular_values[1] < 1e-12 * svd.singular_values[0].max(1e-300) {
            return Err(VisionError::Invalid(
                "bias fit: the points are collinear; the rotation is undetermined".into(),
            ));
        }
        let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
        let v = vt.transpose();
        let mut d = Matrix3::identity();
        d[(2, 2)] = (v * u.transpose()).determinant().signum();
        let r = v * d * u.transpose();
        let t = g - r * mu;
        let rms = (estimates.iter().zip(truths).map(|(e, tr)| (r * e + t - tr).norm_squared()).sum::<f64>()
            / n)
            .sqrt();
        Ok(Self {
            rotation: r.transpose().into(),
            translation: t.into(),
            pairs: estimates.len(),
            rms_residual_m: rms,
        })
    }

    /// The rotation as a matrix.
    pub fn rotation_matrix(&self) -> Rotation3<f64> {
        Rotation3::from_matrix_unchecked(Matrix3::from(self.rotation).transpose())
    }

    /// The correction as an isometry.
    pub fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(Vector3::from(self.translation)),
            UnitQuaternion::from_rotation_matrix(&self.rotation_matrix()),
        )
    }

    /// Corrects a position (m).
    pub fn apply_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation_matrix() * p + Vector3::from(self.translation)
    }

    /// Corrects a pose and its ROS-convention covariance (both in the robot frame).
    pub fn apply(&self, pose: &Isometry3<f64>, cov: &Matrix6<f64>) -> (Isometry3<f64>, Matrix6<f64>) {
        (self.isometry() * pose, rotate_covariance(&self.rotation_matrix(), cov))
    }

    /// Writes the correction as TOML.
    pub fn save(&self, path: &Path) -> Result<(), VisionError> {
        let text = toml::to_string_pretty(self)
            .map_err(|e| VisionError::Invalid(format!("bias correction: {e}")))?;
        let tmp = path.with_extension("toml.tmp");
        std::fs::write(
            &tmp,
            format!("# Kabsch–Umeyama bias correction (scale 1), written by kgrl-vision\n{text}"),
        )
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| VisionError::Invalid(format!("bias correction {}: {e}", path.display())))
    }

    /// Reads a correction written by [`BiasCorrection::save`]; the rotation must be proper.
    pub fn load(path: &Path) -> Result<Self, VisionError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| VisionError::Invalid(format!("bias correction {}: {e}", path.display())))?;
        let c: Self = toml::from_str(&text)
            .map_err(|e| VisionError::Invalid(format!("bias correction {}: {e}", path.display())))?;
        let r = Matrix3::from(c.rotation);
        let orth = (r * r.transpose() - Matrix3::identity()).norm();
        if !c.translation.iter().chain(c.rotation.iter().flatten()).all(|x| x.is_finite())
            || orth > 1e-6
            || (r.determinant() - 1.0).abs() > 1e-6
        {
            return Err(VisionError::Invalid(format!(
                "bias correction {}: rotation is not a proper rotation (‖RRᵀ − I‖ = {orth:.2e}, det = {:.6})",
                path.display(),
                r.determinant()
            )));
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn points() -> Vec<Vector3<f64>> {
        (0..10)
            .map(|i| {
                let f = i as f64;
                Vector3::new(0.3 + 0.05 * f, 0.1 * (f * 0.7).sin(), 0.2 + 0.03 * (f * 1.3).cos())
            })
            .collect()
    }

    #[test]
    fn recovers_a_known_rigid_offset_exactly() {
        let truth = points();
        let offset = Isometry3::from_parts(
            Translation3::new(0.004, -0.003, 0.006),
            UnitQuaternion::from_euler_angles(0.004, -0.002, 0.01),
        );
        // Biased estimates: est = offset⁻¹ · truth, so the correction must be `offset`.
        let est: Vec<Vector3<f64>> =
            truth.iter().map(|t| offset.inverse_transform_point(&(*t).into()).coords).collect();
        let c = BiasCorrection::fit(&est, &truth).unwrap();
        assert!((c.isometry().to_homogeneous() - offset.to_homogeneous()).norm() < 1e-12);
        assert!(c.rms_residual_m < 1e-12);
        assert!((c.rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-12);
        for (e, t) in est.iter().zip(&truth) {
            assert!((c.apply_point(e) - t).norm() < 1e-12);
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bias.toml");
        c.save(&path).unwrap();
        let back = BiasCorrection::load(&path).unwrap();
        assert!((back.isometry().to_homogeneous() - c.isometry().to_homogeneous()).norm() < 1e-15);
        assert!(
            (BiasCorrection::identity().isometry().to_homogeneous() - nalgebra::Matrix4::identity()).norm()
                == 0.0
        );
    }

    #[test]
    fn a_reflection_is_never_returned() {
        // Mirror-image truths: the best orthogonal map is a reflection; Kabsch must fix det = +1.
        let est = points();
        let truth: Vec<Vector3<f64>> = est.iter().map(|p| Vector3::new(-p.x, p.y, p.z)).collect();
        let c = BiasCorrection::fit(&est, &truth).unwrap();
        assert!((c.rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn bad_inputs_are_named() {
        let p = points();
        assert!(BiasCorrection::fit(&p[..2], &p[..2]).unwrap_err().to_string().contains("≥ 3 pairs"));
        assert!(BiasCorrection::fit(&p, &p[..5]).unwrap_err().to_string().contains("5 ground truths"));
        let line: Vec<Vector3<f64>> = (0..5).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        assert!(BiasCorrection::fit(&line, &line).unwrap_err().to_string().contains("collinear"));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.toml");
        std::fs::write(
            &path,
            "rotation = [[2.0,0,0],[0,1,0],[0,0,1]]\ntranslation=[0,0,0]\npairs=3\nrms_residual_m=0\n",
        )
        .unwrap();
        assert!(BiasCorrection::load(&path).unwrap_err().to_string().contains("not a proper rotation"));
    }
}
