//! Covariances as ellipsoids: half-axes along the eigenvectors, lengths `k·√eigenvalue`.

/// Principal axes of a symmetric PSD 3×3 covariance (row-major): returns the half sizes
/// `k·√λ_i` (same unit as the square root of the covariance) and the rotation as a unit
/// quaternion `[x, y, z, w]` whose columns are the eigenvectors. Negative round-off
/// eigenvalues are clamped to 0.
pub fn covariance_ellipsoid(cov: &[f64; 9], k: f64) -> ([f32; 3], [f32; 4]) {
    let (vals, vecs) = eigen_sym3(cov);
    let half = [0, 1, 2].map(|i| (k * vals[i].max(0.0).sqrt()) as f32);
    (half, rotation_to_quaternion(&vecs))
}

/// 2×2 version for planar covariances (sim2d): half sizes and the angle (rad) of the first axis.
pub fn covariance_ellipse(cov: &[f64; 4], k: f64) -> ([f32; 2], f64) {
    let (a, b, c) = (cov[0], 0.5 * (cov[1] + cov[2]), cov[3]);
    let mean = 0.5 * (a + c);
    let r = (0.25 * (a - c) * (a - c) + b * b).sqrt();
    let (l1, l2) = (mean + r, mean - r);
    let angle = 0.5 * (2.0 * b).atan2(a - c);
    ([(k * l1.max(0.0).sqrt()) as f32, (k * l2.max(0.0).sqrt()) as f32], angle)
}

/// Jacobi eigen-decomposition of a symmetric 3×3 matrix: eigenvalues and eigenvectors (columns
/// of the returned row-major matrix), right-handed.
#[allow(clippy::needless_range_loop)] // row/column index symmetry reads clearer than iterators
fn eigen_sym3(m: &[f64; 9]) -> ([f64; 3], [f64; 9]) {
    let mut a = [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]];
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _ in 0..50 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        if off < 1e-300 {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q] == 0.0 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            for row in a.iter_mut() {
                let (x, y) = (row[p], row[q]);
                row[p] = c * x - s * y;
                row[q] = s * x + c * y;
            }
            for k in 0..3 {
                let (x, y) = (a[p][k], a[q][k]);
                a[p][k] = c * x - s * y;
                a[q][k] = s * x + c * y;
            }
            for row in v.iter_mut() {
                let (x, y) = (row[p], row[q]);
                row[p] = c * x - s * y;
                row[q] = s * x + c * y;
            }
        }
    }
    // Right-handed: third column = first × second.
    let c0 = [v[0][0], v[1][0], v[2][0]];
    let c1 = [v[0][1], v[1][1], v[2][1]];
    let c2 = [c0[1] * c1[2] - c0[2] * c1[1], c0[2] * c1[0] - c0[0] * c1[2], c0[0] * c1[1] - c0[1] * c1[0]];
    ([a[0][0], a[1][1], a[2][2]], [c0[0], c1[0], c2[0], c0[1], c1[1], c2[1], c0[2], c1[2], c2[2]])
}

fn rotation_to_quaternion(r: &[f64; 9]) -> [f32; 4] {
    let (m00, m01, m02, m10, m11, m12, m20, m21, m22) =
        (r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]);
    let tr = m00 + m11 + m22;
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s]
    } else if m00 > m11 && m00 > m22 {
        let s = (1.0 + m00 - m11 - m22).sqrt() * 2.0;
        [0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s]
    } else if m11 > m22 {
        let s = (1.0 + m11 - m00 - m22).sqrt() * 2.0;
        [(m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s]
    } else {
        let s = (1.0 + m22 - m00 - m11).sqrt() * 2.0;
        [(m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s]
    };
    q.map(|x| x as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagonal_covariance_gives_axis_aligned_half_sizes() {
        let (mut h, q) = covariance_ellipsoid(&[4.0, 0.0, 0.0, 0.0, 9.0, 0.0, 0.0, 0.0, 1.0], 2.0);
        h.sort_by(f32::total_cmp);
        assert_eq!(h, [2.0, 4.0, 6.0]);
        let n: f32 = q.iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-6);
    }

    #[test]
    fn rotated_ellipse_axes_and_angle() {
        // cov = R diag(4, 1) Rᵀ with R a 30° rotation.
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let cov = [4.0 * c * c + s * s, 3.0 * c * s, 3.0 * c * s, 4.0 * s * s + c * c];
        let (h, angle) = covariance_ellipse(&cov, 1.0);
        assert!((h[0] - 2.0).abs() < 1e-6 && (h[1] - 1.0).abs() < 1e-6, "{h:?}");
        assert!((angle - 30f64.to_radians()).abs() < 1e-9, "{angle}");
    }

    /// Rotation matrix (row-major) of a unit quaternion `[x, y, z, w]`.
    fn rotation(q: [f32; 4]) -> [[f64; 3]; 3] {
        let [x, y, z, w] = q.map(f64::from);
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
            [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
            [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
        ]
    }

    #[test]
    fn rotated_anisotropic_covariance_gives_its_axes_and_a_proper_rotation() {
        // Σ = R diag(9, 4, 0.25) Rᵀ with R = R_z(40°) R_x(25°).
        let (a, b) = (40f64.to_radians(), 25f64.to_radians());
        let rz = [[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]];
        let rx = [[1.0, 0.0, 0.0], [0.0, b.cos(), -b.sin()], [0.0, b.sin(), b.cos()]];
        let r: [[f64; 3]; 3] =
            std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| rz[i][k] * rx[k][j]).sum()));
        let d = [9.0, 4.0, 0.25];
        let cov: [f64; 9] = std::array::from_fn(|ij| {
            let (i, j) = (ij / 3, ij % 3);
            (0..3).map(|k| r[i][k] * d[k] * r[j][k]).sum()
        });
        let k = 2.0;
        let (half, q) = covariance_ellipsoid(&cov, k);
        let m = rotation(q);
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        assert!((det - 1.0).abs() < 1e-5, "det {det}");
        // Half-axes are k·√λ, and the quaternion's rotation maps the ellipsoid back onto Σ:
        // M diag(half/k)² Mᵀ = Σ.
        let mut sorted = half;
        sorted.sort_by(f32::total_cmp);
        for (h, want) in sorted.iter().zip([k * 0.5, k * 2.0, k * 3.0]) {
            assert!((*h as f64 - want).abs() < 1e-5, "half sizes {half:?}");
        }
        for i in 0..3 {
            for j in 0..3 {
                let back: f64 = (0..3).map(|c| m[i][c] * (half[c] as f64 / k).powi(2) * m[j][c]).sum();
                assert!((back - cov[i * 3 + j]).abs() < 1e-4, "({i},{j}): {back} vs {}", cov[i * 3 + j]);
            }
        }
    }

    #[test]
    fn eigenvectors_reconstruct_the_covariance() {
        let m = [2.0, 0.5, 0.1, 0.5, 1.0, -0.3, 0.1, -0.3, 3.0];
        let (vals, v) = eigen_sym3(&m);
        for i in 0..3 {
            for j in 0..3 {
                let r: f64 = (0..3).map(|k| v[i * 3 + k] * vals[k] * v[j * 3 + k]).sum();
                assert!((r - m[i * 3 + j]).abs() < 1e-10, "({i},{j}) {r} vs {}", m[i * 3 + j]);
            }
        }
    }
}
