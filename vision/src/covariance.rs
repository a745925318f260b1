//! Pose covariances in the ROS convention.
//!
//! A 6×6 pose covariance here is always in ROS order `(x, y, z, rot-x, rot-y, rot-z)`: position
//! in metres, orientation as a small rotation `δθ` (rad) **about the parent frame's fixed axes**,
//! i.e. the perturbed orientation is `Exp(δθ) · R`. Units of the blocks: m², m·rad, rad².
//!
//! * [`ros_covariance_from_rvec_tvec`]: from a covariance of OpenCV's `(rvec, tvec)` parameters.
//! * [`body_to_parent_covariance`]: from a covariance whose perturbations are expressed in the
//!   body frame (`p + R δp_b`, `R · Exp(δθ_b)`).
//! * [`rotate_covariance`]: re-express a covariance in another frame (camera → robot base).
//! * [`EstimateWindow`]: the empirical covariance of the last N estimates (`numpy.cov`
//!   semantics: unbiased, divisor N − 1).

use std::collections::VecDeque;

use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};

use crate::geometry::so3_left_jacobian;
use crate::pnp::CameraPose;

/// Maps a covariance of the parameters `(rvec, tvec)` (6×6 in that order; rad, m) to the ROS
/// convention: `δt` stays, `δθ = J_l(rvec) δrvec` (see [`so3_left_jacobian`]).
pub fn ros_covariance_from_rvec_tvec(pose: &CameraPose, cov_rvec_tvec: &Matrix6<f64>) -> Matrix6<f64> {
    let jl = so3_left_jacobian(&Vector3::from(pose.rvec));
    // [δt; δθ] = T [δr; δt]
    let mut t = Matrix6::zeros();
    t.fixed_view_mut::<3, 3>(0, 3).copy_from(&Matrix3::identity());
    t.fixed_view_mut::<3, 3>(3, 0).copy_from(&jl);
    symmetrize(&(t * cov_rvec_tvec * t.transpose()))
}

/// Re-expresses a ROS-convention covariance given in frame `c` in frame `p`, where `p_from_c`
/// rotates `c` coordinates into `p` (translation does not change a covariance):
/// `Σ_p = B Σ_c Bᵀ`, `B = diag(R, R)`.
pub fn rotate_covariance(p_from_c: &Rotation3<f64>, cov: &Matrix6<f64>) -> Matrix6<f64> {
    let mut b = Matrix6::zeros();
    b.fixed_view_mut::<3, 3>(0, 0).copy_from(p_from_c.matrix());
    b.fixed_view_mut::<3, 3>(3, 3).copy_from(p_from_c.matrix());
    symmetrize(&(b * cov * b.transpose()))
}

/// Converts a covariance of body-frame perturbations (`p + R δp_b`, orientation `R Exp(δθ_b)`)
/// of a pose with orientation `orientation` into the ROS convention (parent's fixed axes). Since
/// `R Exp(δθ_b) = Exp(R δθ_b) R`, this is [`rotate_covariance`] by the pose's own rotation.
pub fn body_to_parent_covariance(orientation: &Rotation3<f64>, cov_body: &Matrix6<f64>) -> Matrix6<f64> {
    rotate_covariance(orientation, cov_body)
}

/// `(A + Aᵀ) / 2`.
pub fn symmetrize(a: &Matrix6<f64>) -> Matrix6<f64> {
    (a + a.transpose()) * 0.5
}

/// Row-major copy of a 6×6 (the protocol's layout).
pub fn row_major(a: &Matrix6<f64>) -> Vec<f64> {
    (0..36).map(|k| a[(k / 6, k % 6)]).collect()
}

/// Unbiased sample covariance of 3-D points (`numpy.cov(points.T)`), m². `None` for < 2 points.
pub fn numpy_cov(points: &[Vector3<f64>]) -> Option<Matrix3<f64>> {
    if points.len() < 2 {
        return None;
    }
    let mean = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    let s: Matrix3<f64> = points.iter().map(|p| (p - mean) * (p - mean).transpose()).sum();
    Some(s / (points.len() - 1) as f64)
}

/// The chordal mean of rotations: the rotation nearest (Frobenius) to their arithmetic mean.
pub fn mean_rotation(rotations: &[UnitQuaternion<f64>]) -> UnitQuaternion<f64> {
    let m: Matrix3<f64> = rotations.iter().map(|q| *q.to_rotation_matrix().matrix()).sum();
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.unwrap_or_else(Matrix3::identity), svd.v_t.unwrap_or_else(Matrix3::identity));
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(u * d * vt))
}

/// The last `capacity` pose estimates of a static target, for the empirical covariance (the
/// thesis: 50 frames).
#[derive(Debug, Clone)]
pub struct EstimateWindow {
    capacity: usize,
    poses: VecDeque<Isometry3<f64>>,
}

impl EstimateWindow {
    pub fn new(capacity: usize) -> Self {
        Self { capacity: capacity.max(2), poses: VecDeque::with_capacity(capacity.max(2)) }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn len(&self) -> usize {
        self.poses.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    pub fn is_full(&self) -> bool {
        self.poses.len() == self.capacity
    }

    pub fn clear(&mut self) {
        self.poses.clear();
    }

    /// Adds one estimate (dropping the oldest when full).
    pub fn push(&mut self, pose: Isometry3<f64>) {
        if self.poses.len() == self.capacity {
            self.poses.pop_front();
        }
        self.poses.push_back(pose);
    }

    /// Mean pose (mean position, chordal-mean rotation) and the 6×6 ROS-convention covariance of
    /// the 6-vectors `(p_i, Log(R_i R̄ᵀ))` with `numpy.cov` semantics. `None` for < 2 estimates.
    pub fn mean_and_covariance(&self) -> Option<(Isometry3<f64>, Matrix6<f64>)> {
        let n = self.poses.len();
        if n < 2 {
            return None;
        }
        let mean_p = self.poses.iter().map(|p| p.translation.vector).sum::<Vector3<f64>>() / n as f64;
        let rots: Vec<UnitQuaternion<f64>> = self.poses.iter().map(|p| p.rotation).collect();
        let mean_r = mean_rotation(&rots);
        let x: Vec<Vector6<f64>> = self
            .poses
            .iter()
            .map(|p| {
                let d = (p.rotation * mean_r.inverse()).scaled_axis();
                let t = p.translation.vector;
                Vector6::new(t.x, t.y, t.z, d.x, d.y, d.z)
            })
            .collect();
        let xm = x.iter().sum::<Vector6<f64>>() / n as f64;
        let s: Matrix6<f64> = x.iter().map(|v| (v - xm) * (v - xm).transpose()).sum();
        Some((Isometry3::from_parts(Translation3::from(mean_p), mean_r), symmetrize(&(s / (n - 1) as f64))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn sample(l: &Matrix6<f64>, rng: &mut rand_chacha::ChaCha8Rng) -> Vector6<f64> {
        let z = Vector6::from_fn(|_, _| StandardNormal.sample(rng));
        l * z
    }

    fn sample_cov(xs: &[Vector6<f64>]) -> Matrix6<f64> {
        let m = xs.iter().sum::<Vector6<f64>>() / xs.len() as f64;
        xs.iter().map(|v| (v - m) * (v - m).transpose()).sum::<Matrix6<f64>>() / (xs.len() - 1) as f64
    }

    fn anisotropic() -> Matrix6<f64> {
        Matrix6::from_diagonal(&Vector6::new(9e-6, 1e-6, 4e-6, 4e-4, 1e-4, 2.5e-5))
    }

    #[test]
    fn rvec_tvec_covariance_matches_monte_carlo_in_the_ros_convention() {
        let pose = CameraPose { rvec: [0.4, -1.1, 0.7], tvec: [0.1, -0.05, 0.6] };
        let mut c = anisotropic();
        c[(0, 3)] = 1e-6; // a little correlation between δr_x and δt_x
        c[(3, 0)] = 1e-6;
        let predicted = ros_covariance_from_rvec_tvec(&pose, &c);
        let l = c.cholesky().unwrap().l();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let r0 = Rotation3::from_scaled_axis(Vector3::from(pose.rvec));
        let xs: Vec<Vector6<f64>> = (0..40_000)
            .map(|_| {
                let d = sample(&l, &mut rng);
                let r = Rotation3::from_scaled_axis(Vector3::from(pose.rvec) + d.fixed_rows::<3>(0));
                let th = (r * r0.inverse()).scaled_axis();
                Vector6::new(d[3], d[4], d[5], th.x, th.y, th.z)
            })
            .collect();
        let mc = sample_cov(&xs);
        for i in 0..6 {
            for j in 0..6 {
                let scale = (predicted[(i, i)] * predicted[(j, j)]).sqrt();
                assert!(
                    (mc[(i, j)] - predicted[(i, j)]).abs() < 0.05 * scale,
                    "({i},{j}) {} vs {}",
                    mc[(i, j)],
                    predicted[(i, j)]
                );
            }
        }
        // The orientation block is not the raw rvec block (the Jacobian matters at this angle).
        assert!((predicted[(3, 3)] - c[(0, 0)]).abs() > 0.1 * c[(0, 0)]);
    }

    #[test]
    fn body_frame_covariance_is_rotated_into_the_parent_frame() {
        // 90° about z: body x is parent y, body y is parent −x.
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        let cb = anisotropic();
        let cp = body_to_parent_covariance(&r, &cb);
        assert!((cp[(1, 1)] - cb[(0, 0)]).abs() < 1e-18 && (cp[(0, 0)] - cb[(1, 1)]).abs() < 1e-18);
        assert!((cp[(4, 4)] - cb[(3, 3)]).abs() < 1e-15 && (cp[(3, 3)] - cb[(4, 4)]).abs() < 1e-15);
        assert!((cp[(2, 2)] - cb[(2, 2)]).abs() < 1e-18 && (cp[(5, 5)] - cb[(5, 5)]).abs() < 1e-15);
        // And for a general rotation, against sampling body-frame perturbations.
        let r = Rotation3::from_euler_angles(0.3, -0.8, 1.9);
        let cp = body_to_parent_covariance(&r, &cb);
        let l = cb.cholesky().unwrap().l();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let xs: Vec<Vector6<f64>> = (0..40_000)
            .map(|_| {
                let d = sample(&l, &mut rng);
                let dp = r * d.fixed_rows::<3>(0).into_owned();
                let rb = r * Rotation3::from_scaled_axis(d.fixed_rows::<3>(3).into_owned());
                let th = (rb * r.inverse()).scaled_axis();
                Vector6::new(dp.x, dp.y, dp.z, th.x, th.y, th.z)
            })
            .collect();
        let mc = sample_cov(&xs);
        for i in 0..6 {
            for j in 0..6 {
                let scale = (cp[(i, i)] * cp[(j, j)]).sqrt();
                assert!((mc[(i, j)] - cp[(i, j)]).abs() < 0.05 * scale, "({i},{j})");
            }
        }
    }

    #[test]
    fn window_covariance_has_numpy_semantics() {
        let mut w = EstimateWindow::new(4);
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 2.0], [2.0, 1.0, 1.0], [3.0, 1.0, 3.0], [4.0, 5.0, 0.0]];
        for p in pts {
            w.push(Isometry3::translation(p[0], p[1], p[2]));
        }
        assert_eq!(w.len(), 4); // oldest dropped
        let (mean, c) = w.mean_and_covariance().unwrap();
        assert!((mean.translation.vector - Vector3::new(2.5, 1.75, 1.5)).norm() < 1e-12);
        // numpy.cov([[1,2,3,4],[0,1,1,5],[2,1,3,0]])[0] = [1.6667, 2.5, -0.6667]
        let np = numpy_cov(&pts[1..].iter().map(|p| Vector3::from(*p)).collect::<Vec<_>>()).unwrap();
        assert!(
            (np[(0, 0)] - 5.0 / 3.0).abs() < 1e-12
                && (np[(0, 1)] - 2.5).abs() < 1e-12
                && (np[(0, 2)] + 2.0 / 3.0).abs() < 1e-12
        );
        assert!((c.fixed_view::<3, 3>(0, 0) - np).norm() < 1e-12);
        assert!(c.fixed_view::<3, 3>(3, 3).norm() < 1e-24);
    }
}
