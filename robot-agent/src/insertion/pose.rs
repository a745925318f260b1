//! 6-D poses `[x y z a_z a_y a_x]` (m, rad): position plus intrinsic Z-Y-X Euler angles, the
//! layout of the thesis's insertion demonstrations (method.md §14.2), and the frame changes the
//! insertion task needs.
//!
//! `R = R_z(a_z) · R_y(a_y) · R_x(a_x)` (yaw, pitch, roll about the moving axes). Angles coming out
//! of a rotation are in `(−π, π]`; along a time series they are unwrapped ([`unwrap_angles`]) so a
//! demonstration that turns through ±π stays continuous.

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The pose `[x y z a_z a_y a_x]` as an isometry (frame of the pose → its parent frame).
pub fn isometry(p: &[f64]) -> Isometry3<f64> {
    let r = Rotation3::from_euler_angles(p[5], p[4], p[3]);
    Isometry3::from_parts(Translation3::new(p[0], p[1], p[2]), UnitQuaternion::from_rotation_matrix(&r))
}

/// The isometry as `[x y z a_z a_y a_x]`, angles in `(−π, π]` (pitch `a_y` in `[−π/2, π/2]`).
///
/// Our own Z-Y-X decomposition, not nalgebra's `euler_angles`: at a pitch of exactly −π/2
/// (`R₂₀ = 1`, which the thesis's target orientation is) nalgebra 0.35 returns the roll with the
/// wrong sign, so `isometry(pose6(r))` came back up to 180° off whenever rounding put a rotation
/// exactly there. Here the pitch is `atan2(−R₂₀, √(R₀₀² + R₁₀²))` (accurate near ±π/2, where an
/// `asin` loses half the digits); at the lock (`cos a_y` below 1e−12) yaw and roll are no longer
/// separate, so the yaw is set to 0 and the roll carries their combination, which rebuilds the
/// same rotation.
pub fn pose6(iso: &Isometry3<f64>) -> [f64; 6] {
    let m = iso.rotation.to_rotation_matrix().into_inner();
    let cos_pitch = m[(0, 0)].hypot(m[(1, 0)]);
    let pitch = (-m[(2, 0)]).atan2(cos_pitch);
    let (yaw, roll) = if cos_pitch > 1e-12 {
        (m[(1, 0)].atan2(m[(0, 0)]), m[(2, 1)].atan2(m[(2, 2)]))
    } else if pitch > 0.0 {
        // R = R_y(π/2) R_x(a_x): first row (0, sin a_x, cos a_x).
        (0.0, m[(0, 1)].atan2(m[(0, 2)]))
    } else {
        // R = R_y(−π/2) R_x(a_x): first row (0, −sin a_x, −cos a_x).
        (0.0, (-m[(0, 1)]).atan2(-m[(0, 2)]))
    };
    let t = iso.translation.vector;
    [t.x, t.y, t.z, yaw, pitch, roll]
}

/// `angle + 2πk` closest to `reference`.
pub fn nearest_branch(angle: f64, reference: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    angle - two_pi * ((angle - reference) / two_pi).round()
}

/// Unwraps the angle columns (`3..6`) of a pose series in place: each sample takes the 2π
/// branch closest to the previous one (numpy's `unwrap`), then the whole series is shifted by
/// whole turns so that its **last** sample lies in `(−π, π]` (the target frame's convention: the
/// last pose is the origin of the target frame, so its angles are about zero).
pub fn unwrap_angles(poses: &mut [[f64; 6]]) {
    for j in 3..6 {
        for i in 1..poses.len() {
            poses[i][j] = nearest_branch(poses[i][j], poses[i - 1][j]);
        }
        if let Some(last) = poses.last().map(|p| p[j]) {
            let shift = nearest_branch(last, 0.0) - last;
            for p in poses.iter_mut() {
                p[j] += shift;
            }
        }
    }
}

/// Expresses world poses in the frame of `target` (`X_TP = X_WT⁻¹ X_WP`), angles unwrapped
/// along the series.
pub fn in_target_frame(target: &Isometry3<f64>, world: &[[f64; 6]]) -> Vec<[f64; 6]> {
    let inv = target.inverse();
    let mut out: Vec<[f64; 6]> = world.iter().map(|p| pose6(&(inv * isometry(p)))).collect();
    unwrap_angles(&mut out);
    out
}

/// The rotation-vector (axis · angle, rad) of `R_a R_bᵀ`: the rotation that takes `b` to `a`,
/// in the parent frame. Used by the impedance law.
pub fn rotation_error(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> Vector3<f64> {
    (a * b.inverse()).scaled_axis()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_layout_round_trips_and_matches_zyx() {
        let p = [0.1, -0.2, 0.3, 0.4, -0.3, 0.2];
        let iso = isometry(&p);
        let back = pose6(&iso);
        for i in 0..6 {
            assert!((back[i] - p[i]).abs() < 1e-12, "{i}: {} vs {}", back[i], p[i]);
        }
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), 0.4)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), -0.3)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), 0.2);
        assert!((iso.rotation.to_rotation_matrix().matrix() - r.matrix()).norm() < 1e-12);
    }

    #[test]
    fn a_yaw_turning_through_pi_is_unwrapped_and_ends_near_zero() {
        // World yaw goes 170° → 190° (atan2 wraps it to −170°); the target is the last pose.
        let world: Vec<[f64; 6]> = (0..=20)
            .map(|k| {
                let yaw = (170.0 + k as f64).to_radians();
                pose6(&isometry(&[0.5, 0.0, 0.1 - 0.005 * k as f64, yaw, 0.0, 0.0]))
            })
            .collect();
        assert!(world.iter().any(|p| p[3] < 0.0), "the raw world series wraps");
        let mut unwrapped = world.clone();
        unwrap_angles(&mut unwrapped);
        for w in unwrapped.windows(2) {
            assert!((w[1][3] - w[0][3] - 1f64.to_radians()).abs() < 1e-9, "{} → {}", w[0][3], w[1][3]);
        }
        assert!((unwrapped[20][3] - (-170f64).to_radians()).abs() < 1e-9, "last in (−π, π]");
        let target = isometry(world.last().unwrap());
        let local = in_target_frame(&target, &world);
        for (k, p) in local.iter().enumerate() {
            assert!((p[3] - (k as f64 - 20.0).to_radians()).abs() < 1e-9, "{k}: {}", p[3]);
        }
        assert!(local[20].iter().all(|v| v.abs() < 1e-12), "the last pose is the target frame's origin");
    }

    /// `isometry(pose6(r))` rebuilds `r` everywhere, the gimbal lock (pitch ±π/2) and its
    /// neighbourhood included: the thesis's target orientation is exactly there.
    #[test]
    fn poses_round_trip_at_and_near_the_gimbal_lock() {
        let target = crate::insertion::task::thesis_target();
        let mut worst: f64 = 0.0;
        for &small in &[0.0, 1e-15, 1e-12, 1e-9, 1e-6, 1e-3] {
            for axis in [Vector3::x_axis(), Vector3::y_axis(), Vector3::z_axis()] {
                for sign in [-1.0, 1.0] {
                    let turn = UnitQuaternion::from_axis_angle(&axis, sign * small);
                    for base in [target.rotation, target.rotation.inverse(), UnitQuaternion::identity()] {
                        let r = base * turn;
                        let iso = Isometry3::from_parts(Translation3::new(0.1, 0.2, 0.3), r);
                        let p = pose6(&iso);
                        assert!(p.iter().all(|v| v.is_finite()));
                        let back = isometry(&p);
                        worst = worst.max(back.rotation.angle_to(&r));
                        assert!((back.translation.vector - iso.translation.vector).norm() < 1e-15);
                    }
                }
            }
        }
        assert!(worst < 1e-9, "worst round-trip error {worst:e} rad");
        // Exactly at the lock, both signs of the pitch, with a roll folded in.
        for pitch in [std::f64::consts::FRAC_PI_2, -std::f64::consts::FRAC_PI_2] {
            for roll in [-2.0, -0.3, 0.0, 0.7, 3.0] {
                let r = Rotation3::from_euler_angles(roll, pitch, 0.0);
                let p = pose6(&Isometry3::from_parts(
                    Translation3::identity(),
                    UnitQuaternion::from_rotation_matrix(&r),
                ));
                let back = Rotation3::from_euler_angles(p[5], p[4], p[3]);
                assert!((back.matrix() - r.matrix()).norm() < 1e-12, "pitch {pitch}, roll {roll}: {p:?}");
            }
        }
    }

    #[test]
    fn nearest_branch_picks_the_closest_turn() {
        assert!((nearest_branch(3.1, -3.1) - (3.1 - std::f64::consts::TAU)).abs() < 1e-12);
        assert_eq!(nearest_branch(0.5, 0.4), 0.5);
    }
}
