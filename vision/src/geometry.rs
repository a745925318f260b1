//! Rigid-body helpers shared by the pose, covariance and bias stages.
//!
//! Conventions: rotations act on column vectors; `a_from_b` maps coordinates in frame `b` into
//! frame `a`; OpenCV's `(rvec, tvec)` is `camera_from_model` with `rvec` the axis-angle vector
//! (rad) and `tvec` in metres.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::pnp::CameraPose;

/// `[v]×`, the cross-product matrix: `skew(a) * b == a.cross(&b)`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Left Jacobian of SO(3) at the axis-angle vector `phi` (rad): for a small change `δφ` of the
/// axis-angle parameters, `Exp(φ + δφ) ≈ Exp(J_l(φ) δφ) · Exp(φ)`, i.e. `J_l` maps parameter
/// changes to rotations about the parent frame's fixed axes (the ROS covariance convention).
pub fn so3_left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let k = skew(phi);
    if theta < 1e-6 {
        return Matrix3::identity() + 0.5 * k + k * k / 6.0;
    }
    let t2 = theta * theta;
    Matrix3::identity() + (1.0 - theta.cos()) / t2 * k + (theta - theta.sin()) / (t2 * theta) * k * k
}

/// OpenCV's `(rvec, tvec)` as an isometry (`camera_from_model`).
pub fn isometry_from_pose(pose: &CameraPose) -> Isometry3<f64> {
    let r = Rotation3::from_scaled_axis(Vector3::from(pose.rvec));
    Isometry3::from_parts(
        Translation3::from(Vector3::from(pose.tvec)),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// An isometry as OpenCV's `(rvec, tvec)`.
pub fn pose_from_isometry(iso: &Isometry3<f64>) -> CameraPose {
    let r = iso.rotation.scaled_axis();
    CameraPose { rvec: [r.x, r.y, r.z], tvec: [iso.translation.x, iso.translation.y, iso.translation.z] }
}

/// A camera pose that looks from `eye` at `target` (both in the parent frame, m) with the image's
/// "up" as close to `up` as possible. Returns `parent_from_camera` for an OpenCV optical frame
/// (x right, y down, z forward).
pub fn look_at(eye: Vector3<f64>, target: Vector3<f64>, up: Vector3<f64>) -> Isometry3<f64> {
    let z = (target - eye).normalize();
    let mut x = z.cross(&up);
    if x.norm() < 1e-9 {
        x = z.cross(&Vector3::x());
    }
    let x = x.normalize();
    let y = z.cross(&x);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Isometry3::from_parts(Translation3::from(eye), UnitQuaternion::from_rotation_matrix(&r))
}

/// A rotation matrix as a quaternion `[x, y, z, w]` (ROS order).
pub fn quaternion_xyzw(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.i, q.j, q.k, q.w]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn left_jacobian_matches_finite_differences() {
        for phi in [Vector3::new(0.3, -0.2, 0.9), Vector3::new(1e-8, 0.0, 0.0), Vector3::new(-2.0, 1.0, 0.5)]
        {
            let j = so3_left_jacobian(&phi);
            let r0 = UnitQuaternion::from_scaled_axis(phi);
            for a in 0..3 {
                let h = 1e-6;
                let mut d = Vector3::zeros();
                d[a] = h;
                // Exp(φ + δ) R0ᵀ = Exp(J δ) → its axis-angle / h is column a of J.
                // (Quaternions: their log is accurate near the identity, the matrix's is not.)
                let w = (UnitQuaternion::from_scaled_axis(phi + d) * r0.inverse()).scaled_axis() / h;
                assert!(
                    (w - j.column(a)).norm() < 1e-5,
                    "phi {phi:?} column {a}: {w:?} vs {:?}",
                    j.column(a)
                );
            }
        }
    }

    #[test]
    fn look_at_points_the_optical_axis_at_the_target() {
        let eye = Vector3::new(0.4, -0.3, 0.7);
        let target = Vector3::new(0.1, 0.2, 0.0);
        let cam = look_at(eye, target, Vector3::z());
        let in_cam = cam.inverse_transform_point(&target.into());
        assert!(in_cam.x.abs() < 1e-12 && in_cam.y.abs() < 1e-12 && in_cam.z > 0.0);
        // Image "up" (−y) has a positive component along the world's up.
        assert!((cam.rotation * -Vector3::y()).z > 0.0);
        let p = pose_from_isometry(&cam);
        assert!((isometry_from_pose(&p).to_homogeneous() - cam.to_homogeneous()).norm() < 1e-12);
    }
}
