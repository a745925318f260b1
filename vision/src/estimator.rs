//! The model-based markerless pose estimator: no trained weights, only the known model.
//!
//! Per frame (undistorted, so the camera matrix is the undistorter's new one and there is no
//! distortion left):
//!
//! 1. **Outline.** Otsu's threshold separates the bright plate from the table; the largest
//!    external contour is approximated by a polygon and must be a quadrilateral.
//! 2. **Inner feature.** Inside the plate, a second Otsu threshold separates the darker board;
//!    again the largest contour must be a quadrilateral.
//! 3. **Sub-pixel edges.** Each side of both quadrilaterals is re-measured on the grey image: along
//!    the side, the intensity profile across the edge is sampled (bilinear) and the point where it
//!    crosses the mid-level between the two sides is found by interpolation; a total-least-squares
//!    line through those points replaces the side, and the corners are the intersections of
//!    adjacent lines. This is unbiased for a symmetric blur and averages sensor noise over
//!    hundreds of samples per side.
//! 4. **Correspondence.** The plate alone is symmetric; the off-centre board is not. Each of the 4
//!    cyclic assignments of plate corners is solved (SQPnP on the 4 coplanar corners), the model
//!    board corners are projected, and the assignment whose board corners land closest wins.
//! 5. **Refinement.** SQPnP on all 8 corners, then Levenberg–Marquardt on the reprojection error
//!    (`solvePnPRefineLM`).
//! 6. **Covariance.** From the reprojection Jacobian `J` with respect to `(rvec, tvec)`:
//!    `A Jᵀ Σ_C J A`, `A = (JᵀJ)⁻¹`, which is `σ² (JᵀJ)⁻¹` when the corners' noise is i.i.d.
//!    (`Σ_C = σ² I`); here `Σ_C` is the corners' full covariance, because adjacent corners share
//!    a side. It is measured, not assumed: the grey-level noise `σ_I` on the plateaus beside each
//!    edge, each edge point's noise `σ_I / slope`, the line fit's offset and angle variances
//!    (`s²/m`, `s²/Σt²`), carried through the line intersections to the corners (floored at [`EstimatorParams::min_sigma_px`]); converted to the ROS
//!    convention by [`crate::covariance::ros_covariance_from_rvec_tvec`]. This is the
//!    *noise-propagated* uncertainty (precision). Systematic errors (what the reprojection RMS
//!    also contains, and what a bias correction removes) are not in it.

use nalgebra::{DMatrix, Matrix2, Matrix3, Matrix6, Vector2, Vector3};
use opencv::core::{Mat, Point, Point2d, Point3d, Rect, Scalar, Vector, CV_8UC1};
use opencv::prelude::*;
use opencv::{calib3d, core, imgproc};
use serde::{Deserialize, Serialize};

use crate::covariance::ros_covariance_from_rvec_tvec;
use crate::model::QuadFeatures;
use crate::pnp::{solve_pose, CameraPose, PnpSolver};
use crate::VisionError;

/// Tuning of [`QuadFeatureEstimator`]; the defaults suit the built-in model from 0.25 m to 1 m.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorParams {
    /// Smallest plate area that counts as a detection, px².
    pub min_area_px: f64,
    /// Share of each side left out at both ends when measuring edges (corners are rounded by
    /// blur and anti-aliasing).
    pub edge_trim: f64,
    /// Half-length of the intensity profile across an edge, px.
    pub profile_half_px: f64,
    /// Spacing of the profiles along an edge, px.
    pub sample_step_px: f64,
    /// Smallest grey-level step across an edge for a profile to count.
    pub min_contrast: f64,
    /// Floor of the per-frame reprojection noise used for the covariance, px.
    pub min_sigma_px: f64,
    /// Largest RMS reprojection error of an accepted pose, px.
    pub max_rms_px: f64,
}

impl Default for EstimatorParams {
    fn default() -> Self {
        Self {
            min_area_px: 1500.0,
            edge_trim: 0.12,
            profile_half_px: 4.0,
            sample_step_px: 1.5,
            min_contrast: 20.0,
            min_sigma_px: 1e-4,
            max_rms_px: 2.0,
        }
    }
}

/// One frame's estimate in the camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraEstimate {
    /// `camera_from_model`.
    pub pose: CameraPose,
    /// 6×6 covariance, ROS order `x, y, z, rot-x, rot-y, rot-z` about the camera frame's axes
    /// (m², m·rad, rad²).
    pub covariance: Matrix6<f64>,
    /// RMS reprojection error, px.
    pub rms_px: f64,
    /// RMS corner noise behind the covariance (propagated from the edge fits, with
    /// [`EstimatorParams::min_sigma_px`] added in quadrature), px.
    pub sigma_px: f64,
    /// The measured image points (px) in model-point order (the markerless estimator: 8
    /// corners, plate then board).
    pub corners: Vec<[f64; 2]>,
}

/// The pluggable pose stage: a model pose from an undistorted grey frame.
pub trait PoseEstimator: Send {
    /// Estimates `camera_from_model` in an undistorted 8-bit grey frame whose camera matrix is
    /// `k` (3×3, px; no distortion left). `roi` (px, e.g. a detector's box) limits the search.
    /// A frame without a usable view of the object gives [`VisionError::NoEstimate`].
    fn estimate(
        &mut self,
        grey: &Mat,
        k: &Matrix3<f64>,
        roi: Option<Rect>,
    ) -> Result<CameraEstimate, VisionError>;
}

impl PoseEstimator for QuadFeatureEstimator {
    fn estimate(
        &mut self,
        grey: &Mat,
        k: &Matrix3<f64>,
        roi: Option<Rect>,
    ) -> Result<CameraEstimate, VisionError> {
        QuadFeatureEstimator::estimate(self, grey, k, roi)
    }
}

/// The model-based markerless estimator (see the module docs).
#[derive(Debug, Clone)]
pub struct QuadFeatureEstimator {
    features: QuadFeatures,
    params: EstimatorParams,
}

/// A grey image borrowed as a byte slice, for fast bilinear sampling.
struct GreyView<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    stride: usize,
}

impl<'a> GreyView<'a> {
    fn new(m: &'a Mat) -> Result<Self, VisionError> {
        let stride = m.step1(0)?;
        let data = unsafe { std::slice::from_raw_parts(m.data(), stride * m.rows() as usize) };
        Ok(Self { data, width: m.cols() as usize, height: m.rows() as usize, stride })
    }

    /// Bilinear intensity at pixel-centre coordinates `(x, y)`; `None` outside the image.
    fn sample(&self, x: f64, y: f64) -> Option<f64> {
        if !(x >= 0.0 && y >= 0.0 && x < (self.width - 1) as f64 && y < (self.height - 1) as f64) {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let p = |u: usize, v: usize| self.data[v * self.stride + u] as f64;
        let top = p(x0, y0) * (1.0 - fx) + p(x0 + 1, y0) * fx;
        let bottom = p(x0, y0 + 1) * (1.0 - fx) + p(x0 + 1, y0 + 1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
    }
}

/// A 2-D line `n · p = c` with unit normal `n`, fitted through points around `centroid`, with
/// the variances of its offset along `n` (px²) and of its angle (rad²) from the fit residuals.
#[derive(Debug, Clone, Copy)]
struct Line {
    n: Vector2<f64>,
    c: f64,
    centroid: Vector2<f64>,
    var_offset: f64,
    var_angle: f64,
}

impl Line {
    fn intersect(&self, o: &Line) -> Option<Vector2<f64>> {
        let m = Matrix2::new(self.n.x, self.n.y, o.n.x, o.n.y);
        m.try_inverse().map(|inv| inv * Vector2::new(self.c, o.c))
    }

    /// The line turned by `dphi` (rad) about its centroid and moved by `de` (px) along its normal.
    fn perturbed(&self, dphi: f64, de: f64) -> Line {
        let (s, c) = dphi.sin_cos();
        let n = Vector2::new(c * self.n.x - s * self.n.y, s * self.n.x + c * self.n.y);
        Line { n, c: n.dot(&self.centroid) + de, ..*self }
    }

    /// Total-least-squares fit through `pts` (at least 3 distinct points), each with position
    /// noise of variance `point_var` (px²) across the line.
    fn fit(pts: &[Vector2<f64>], point_var: f64) -> Option<Line> {
        if pts.len() < 3 {
            return None;
        }
        let m = pts.len() as f64;
        let mean = pts.iter().sum::<Vector2<f64>>() / m;
        let mut s = Matrix2::zeros();
        for p in pts {
            let d = p - mean;
            s += d * d.transpose();
        }
        let eig = s.symmetric_eigen();
        let k = if eig.eigenvalues[0] < eig.eigenvalues[1] { 0 } else { 1 };
        let n = eig.eigenvectors.column(k).into_owned();
        let c = n.dot(&mean);
        let dir = Vector2::new(-n.y, n.x);
        let spread: f64 = pts.iter().map(|p| dir.dot(&(p - mean)).powi(2)).sum();
        let var = point_var;
        Some(Line { n, c, centroid: mean, var_offset: var / m, var_angle: var / spread.max(1e-12) })
    }
}

/// `Cov(corner a, corner b)` (2×2, px²) of one quadrilateral's 4 corners.
type CornerCovariance = [[Matrix2<f64>; 4]; 4];

/// Covariances between the corners of a quadrilateral whose sides are `lines` (corner `i + 1`
/// is `lines[i] ∩ lines[i + 1]`), propagated from the lines' independent angle and offset
/// variances by central differences: `out[a][b] = Cov(corner a, corner b)` (2×2, px²). Adjacent
/// corners share a side, so they are correlated.
fn quad_corner_covariance(lines: &[Line; 4]) -> Option<CornerCovariance> {
    // jac[c][k]: d corner c / d parameter k; parameters (angle, offset) of line 0..3.
    let mut jac = [[Vector2::zeros(); 8]; 4];
    let mut var = [0.0; 8];
    for (l, line) in lines.iter().enumerate() {
        var[2 * l] = line.var_angle;
        var[2 * l + 1] = line.var_offset;
    }
    for i in 0..4 {
        let (ia, ib) = (i, (i + 1) % 4);
        let corner = ib;
        for (which, h) in [(0usize, 1e-6), (1, 1e-4)] {
            let bump = |l: &Line, d: f64| if which == 0 { l.perturbed(d, 0.0) } else { l.perturbed(0.0, d) };
            let ga = (bump(&lines[ia], h).intersect(&lines[ib])?
                - bump(&lines[ia], -h).intersect(&lines[ib])?)
                / (2.0 * h);
            let gb = (lines[ia].intersect(&bump(&lines[ib], h))?
                - lines[ia].intersect(&bump(&lines[ib], -h))?)
                / (2.0 * h);
            jac[corner][2 * ia + which] = ga;
            jac[corner][2 * ib + which] = gb;
        }
    }
    let mut out = [[Matrix2::zeros(); 4]; 4];
    for a in 0..4 {
        for b in 0..4 {
            out[a][b] = (0..8).map(|k| jac[a][k] * jac[b][k].transpose() * var[k]).sum();
        }
    }
    Some(out)
}

/// Otsu's threshold of a 256-bin histogram (the level that maximises between-class variance).
fn otsu_level(hist: &[f64; 256]) -> f64 {
    let total: f64 = hist.iter().sum();
    let sum_all: f64 = hist.iter().enumerate().map(|(i, h)| i as f64 * h).sum();
    let (mut w0, mut sum0, mut best, mut level) = (0.0, 0.0, -1.0, 0.0);
    for (i, h) in hist.iter().enumerate() {
        w0 += h;
        sum0 += i as f64 * h;
        let w1 = total - w0;
        if w0 == 0.0 || w1 == 0.0 {
            continue;
        }
        let (m0, m1) = (sum0 / w0, (sum_all - sum0) / w1);
        let between = w0 * w1 * (m0 - m1) * (m0 - m1);
        if between > best {
            best = between;
            level = i as f64;
        }
    }
    level
}

fn no_estimate(why: impl Into<String>) -> VisionError {
    VisionError::NoEstimate(why.into())
}

/// The largest external contour of a binary image, approximated by a quadrilateral.
fn largest_quad(
    binary: &impl core::ToInputArray,
    offset: Point,
    min_area: f64,
    what: &str,
) -> Result<[Vector2<f64>; 4], VisionError> {
    let mut contours: Vector<Vector<Point>> = Vector::new();
    imgproc::find_contours(
        binary,
        &mut contours,
        imgproc::RETR_EXTERNAL,
        imgproc::CHAIN_APPROX_SIMPLE,
        offset,
    )?;
    let mut best: Option<(f64, Vector<Point>)> = None;
    for c in contours {
        let a = imgproc::contour_area(&c, false)?;
        if best.as_ref().is_none_or(|(b, _)| a > *b) {
            best = Some((a, c));
        }
    }
    let Some((area, contour)) = best else {
        return Err(no_estimate(format!("no {what} in the frame")));
    };
    if area < min_area {
        return Err(no_estimate(format!("no {what}: largest region is {area:.0} px², needs {min_area:.0}")));
    }
    let perimeter = imgproc::arc_length(&contour, true)?;
    let mut n_found = 0;
    for eps in [0.02, 0.01, 0.035, 0.05] {
        let mut approx: Vector<Point> = Vector::new();
        imgproc::approx_poly_dp(&contour, &mut approx, eps * perimeter, true)?;
        n_found = approx.len();
        if approx.len() == 4 && imgproc::is_contour_convex(&approx)? {
            let p: Vec<Vector2<f64>> = approx.iter().map(|p| Vector2::new(p.x as f64, p.y as f64)).collect();
            return Ok([p[0], p[1], p[2], p[3]]);
        }
    }
    Err(no_estimate(format!("{what} outline is not a quadrilateral ({n_found} vertices)")))
}

fn signed_area(q: &[Vector2<f64>; 4]) -> f64 {
    (0..4).map(|i| q[i].x * q[(i + 1) % 4].y - q[(i + 1) % 4].x * q[i].y).sum::<f64>() / 2.0
}

impl QuadFeatureEstimator {
    pub fn new(features: QuadFeatures, params: EstimatorParams) -> Self {
        Self { features, params }
    }

    pub fn params(&self) -> &EstimatorParams {
        &self.params
    }

    /// Re-measures the 4 sides of a coarse quadrilateral on the grey image (see the module docs).
    fn refine_quad(
        &self,
        grey: &GreyView,
        coarse: &[Vector2<f64>; 4],
        what: &str,
    ) -> Result<([Vector2<f64>; 4], CornerCovariance), VisionError> {
        let p = &self.params;
        let centre = coarse.iter().sum::<Vector2<f64>>() / 4.0;
        let mut corners = *coarse;
        let mut fitted = [Line {
            n: Vector2::zeros(),
            c: 0.0,
            centroid: Vector2::zeros(),
            var_offset: 0.0,
            var_angle: 0.0,
        }; 4];
        for _pass in 0..2 {
            let mut lines = [Line {
                n: Vector2::zeros(),
                c: 0.0,
                centroid: Vector2::zeros(),
                var_offset: 0.0,
                var_angle: 0.0,
            }; 4];
            for (i, line) in lines.iter_mut().enumerate() {
                let (a, b) = (corners[i], corners[(i + 1) % 4]);
                let len = (b - a).norm();
                let d = (b - a) / len;
                let mut n = Vector2::new(-d.y, d.x);
                if n.dot(&(a - centre)) < 0.0 {
                    n = -n; // outward
                }
                let mut pts = Vec::new();
                // Per accepted profile: the slope at the crossing (grey levels / px) and the two
                // plateau samples, for the image-noise estimate below.
                let mut slopes = Vec::new();
                let mut plateaus: Vec<(f64, f64)> = Vec::new();
                let (t0, t1) = (p.edge_trim * len, (1.0 - p.edge_trim) * len);
                let mut t = t0;
                let h = p.profile_half_px;
                let steps = (2.0 * h / 0.5) as usize;
                let mut prof = Vec::with_capacity(steps + 1);
                while t <= t1 {
                    let base = a + d * t;
                    t += p.sample_step_px;
                    prof.clear();
                    for k in 0..=steps {
                        let s = -h + k as f64 * 0.5;
                        match grey.sample(base.x + n.x * s, base.y + n.y * s) {
                            Some(v) => prof.push(v),
                            None => break,
                        }
                    }
                    if prof.len() != steps + 1 {
                        continue;
                    }
                    let inside = (prof[0] + prof[1] + prof[2]) / 3.0;
                    let outside = (prof[steps] + prof[steps - 1] + prof[steps - 2]) / 3.0;
                    if (inside - outside).abs() < p.min_contrast {
                        continue;
                    }
                    let mid = 0.5 * (inside + outside);
                    // The crossing of `mid` nearest to the coarse edge.
                    let mut best: Option<(f64, f64)> = None;
                    for k in 0..steps {
                        let (u, v) = (prof[k] - mid, prof[k + 1] - mid);
                        if u == 0.0 || u.signum() != v.signum() {
                            let s = -h + 0.5 * (k as f64 + if u == v { 0.0 } else { u / (u - v) });
                            if best.is_none_or(|(b, _)| s.abs() < b.abs()) {
                                best = Some((s, (v - u).abs() / 0.5));
                            }
                        }
                    }
                    if let Some((s, slope)) = best {
                        pts.push(base + n * s);
                        slopes.push(slope.max(1e-6));
                        plateaus.push((prof[0], prof[steps]));
                    }
                }
                if pts.len() < 8 {
                    return Err(no_estimate(format!("{what} edge {i}: only {} usable profiles", pts.len())));
                }
                // Image noise of one (bilinear) sample from successive plateau samples along the
                // edge (differences cancel slow illumination changes), then the crossing's noise
                // σ_I·sqrt(1 + 1/3)/slope (the mid-level is itself an average of 6 samples).
                let diffs: f64 =
                    plateaus.windows(2).map(|w| (w[1].0 - w[0].0).powi(2) + (w[1].1 - w[0].1).powi(2)).sum();
                let var_i = diffs / (4.0 * (plateaus.len() - 1) as f64);
                let point_var =
                    slopes.iter().map(|g| var_i * (4.0 / 3.0) / (g * g)).sum::<f64>() / slopes.len() as f64;
                *line = Line::fit(&pts, point_var).ok_or_else(|| no_estimate("edge fit failed"))?;
            }
            for i in 0..4 {
                corners[(i + 1) % 4] = lines[i]
                    .intersect(&lines[(i + 1) % 4])
                    .ok_or_else(|| no_estimate("parallel adjacent edges"))?;
            }
            fitted = lines;
        }
        let cov = quad_corner_covariance(&fitted).ok_or_else(|| no_estimate("parallel adjacent edges"))?;
        Ok((corners, cov))
    }

    /// Estimates the model pose in an undistorted 8-bit grey frame with camera matrix `k`
    /// (3×3, px). `roi` (px, e.g. from a detector) limits the search for the outline.
    pub fn estimate(
        &self,
        grey: &Mat,
        k: &Matrix3<f64>,
        roi: Option<Rect>,
    ) -> Result<CameraEstimate, VisionError> {
        if grey.empty() {
            return Err(no_estimate("empty frame"));
        }
        if grey.typ() != CV_8UC1 {
            return Err(VisionError::Invalid(format!(
                "estimator: expects an 8-bit grey frame, got type {}",
                grey.typ()
            )));
        }
        let full = Rect::new(0, 0, grey.cols(), grey.rows());
        let region = match roi {
            Some(r) => {
                let (mx, my) = (r.width / 8 + 4, r.height / 8 + 4);
                let grown = Rect::new(r.x - mx, r.y - my, r.width + 2 * mx, r.height + 2 * my);
                let clipped = grown & full;
                if clipped.width < 8 || clipped.height < 8 {
                    return Err(no_estimate("detection box outside the frame"));
                }
                clipped
            }
            None => full,
        };
        let view = GreyView::new(grey)?;
        let sub = Mat::roi(grey, region)?;

        // 1. Plate outline.
        let mut bin = Mat::default();
        imgproc::threshold(&sub, &mut bin, 0.0, 255.0, imgproc::THRESH_BINARY | imgproc::THRESH_OTSU)?;
        let coarse_outer = largest_quad(&bin, region.tl(), self.params.min_area_px, "plate")?;
        let margin = 3.0;
        let touches = |p: &Vector2<f64>| {
            p.x < region.x as f64 + margin
                || p.y < region.y as f64 + margin
                || p.x > (region.x + region.width) as f64 - 1.0 - margin
                || p.y > (region.y + region.height) as f64 - 1.0 - margin
        };
        if coarse_outer.iter().any(touches) {
            return Err(no_estimate("plate touches the edge of the search region (not fully in view)"));
        }
        let (outer, outer_cov) = self.refine_quad(&view, &coarse_outer, "plate")?;

        // 2. Board inside the plate: Otsu over the plate's interior only, all within the plate's
        //    bounding box.
        let c = outer.iter().sum::<Vector2<f64>>() / 4.0;
        let shrunk: Vector<Point> = outer
            .iter()
            .map(|p| {
                let d = p - c;
                let q = p - d * (5.0 / d.norm().max(1e-9));
                Point::new(q.x.round() as i32, q.y.round() as i32)
            })
            .collect();
        let bb = imgproc::bounding_rect(&shrunk)? & full;
        if bb.width < 4 || bb.height < 4 {
            return Err(no_estimate("plate too small for the board search"));
        }
        let mut mask = Mat::new_rows_cols_with_default(bb.height, bb.width, CV_8UC1, Scalar::all(0.0))?;
        let local: Vector<Point> = shrunk.iter().map(|p| Point::new(p.x - bb.x, p.y - bb.y)).collect();
        imgproc::fill_convex_poly(&mut mask, &local, Scalar::all(255.0), imgproc::LINE_8, 0)?;
        let mut hist = [0.0f64; 256];
        let mask_view = GreyView::new(&mask)?;
        for y in 0..bb.height as usize {
            let row = (y + bb.y as usize) * view.stride + bb.x as usize;
            for x in 0..bb.width as usize {
                if mask_view.data[y * mask_view.stride + x] != 0 {
                    hist[view.data[row + x] as usize] += 1.0;
                }
            }
        }
        let level = otsu_level(&hist);
        let mut dark = Mat::default();
        imgproc::threshold(&Mat::roi(grey, bb)?, &mut dark, level, 255.0, imgproc::THRESH_BINARY_INV)?;
        let mut board_roi = Mat::default();
        core::bitwise_and(&dark, &mask, &mut board_roi, &core::no_array())?;
        let coarse_inner = largest_quad(&board_roi, bb.tl(), self.params.min_area_px / 8.0, "board")?;
        let (inner, inner_cov) = self.refine_quad(&view, &coarse_inner, "board")?;
        // Where each measured corner came from (quad, index), to carry its covariance through
        // the re-orderings below.
        let source: Vec<(usize, usize, Vector2<f64>)> =
            (0..4).map(|i| (0, i, outer[i])).chain((0..4).map(|i| (1, i, inner[i]))).collect();

        // 3. Correspondence and pose.
        let kmat = Mat::from_slice_2d(&[
            [k[(0, 0)], k[(0, 1)], k[(0, 2)]],
            [k[(1, 0)], k[(1, 1)], k[(1, 2)]],
            [k[(2, 0)], k[(2, 1)], k[(2, 2)]],
        ])?;
        let no_dist = Mat::zeros(1, 5, core::CV_64F)?.to_mat()?;
        let (outer, inner) = self.orient_like_model(outer, inner, k);
        let model_outer: Vec<[f64; 3]> = self.features.outer.iter().map(|p| [p.x, p.y, p.z]).collect();
        let model_inner: Vec<[f64; 3]> = self.features.inner.iter().map(|p| [p.x, p.y, p.z]).collect();
        let mut best: Option<(f64, usize, usize)> = None;
        for shift in 0..4 {
            let px: Vec<[f64; 2]> = (0..4).map(|i| outer[(i + shift) % 4]).map(|p| [p.x, p.y]).collect();
            let Ok(pose) = solve_pose(&model_outer, &px, &kmat, &no_dist, PnpSolver::SqPnp) else { continue };
            let Ok(proj) = crate::pnp::project(&model_inner, &pose, &kmat, &no_dist) else { continue };
            for ishift in 0..4 {
                let err: f64 = (0..4)
                    .map(|i| {
                        let q = inner[(i + ishift) % 4];
                        (proj[i][0] - q.x).powi(2) + (proj[i][1] - q.y).powi(2)
                    })
                    .sum();
                if best.is_none_or(|(b, _, _)| err < b) {
                    best = Some((err, shift, ishift));
                }
            }
        }
        let Some((_, shift, ishift)) = best else {
            return Err(no_estimate("no corner assignment gives a pose"));
        };
        let corners: Vec<[f64; 2]> = (0..4)
            .map(|i| outer[(i + shift) % 4])
            .chain((0..4).map(|i| inner[(i + ishift) % 4]))
            .map(|p| [p.x, p.y])
            .collect();
        let model = self.features.points();
        let pose = solve_pose(&model, &corners, &kmat, &no_dist, PnpSolver::SqPnp)?;

        // 4. Residuals, Jacobian, covariance: Σ_rt = A Jᵀ Σ_C J A with A = (JᵀJ)⁻¹ (the
        //    first-order covariance of the least-squares pose for corner covariance Σ_C; with
        //    i.i.d. corners, Σ_C = σ² I, this is σ² (JᵀJ)⁻¹).
        let (rms_px, _residual_sigma_px, j) =
            reprojection_statistics(&model, &corners, &pose, &kmat, &no_dist)?;
        if rms_px > self.params.max_rms_px {
            return Err(no_estimate(format!(
                "reprojection error {rms_px:.2} px exceeds {:.2} px",
                self.params.max_rms_px
            )));
        }
        let origin: Vec<(usize, usize)> = corners
            .iter()
            .map(|c| {
                source
                    .iter()
                    .find(|(_, _, p)| p.x == c[0] && p.y == c[1])
                    .map(|&(q, i, _)| (q, i))
                    .expect("every corner comes from a measured quad")
            })
            .collect();
        let floor = self.params.min_sigma_px.powi(2);
        let sigma_c = DMatrix::from_fn(16, 16, |r, c| {
            let ((qa, ia), (qb, ib)) = (origin[r / 2], origin[c / 2]);
            if qa != qb {
                return 0.0;
            }
            let blocks = if qa == 0 { &outer_cov } else { &inner_cov };
            blocks[ia][ib][(r % 2, c % 2)] + if r == c { floor } else { 0.0 }
        });
        let sigma_px = (sigma_c.trace() / 16.0).sqrt();
        let jtj: DMatrix<f64> = j.transpose() * &j;
        let a = jtj.try_inverse().ok_or_else(|| no_estimate("degenerate pose: JᵀJ is singular"))?;
        let cov_rt = &a * j.transpose() * &sigma_c * &j * &a;
        let cov_rt = Matrix6::from_fn(|r, c| cov_rt[(r, c)]);
        let covariance = ros_covariance_from_rvec_tvec(&pose, &cov_rt);
        Ok(CameraEstimate { pose, covariance, rms_px, sigma_px, corners })
    }

    /// Puts both image quadrilaterals in the winding a front view of the model gives.
    fn orient_like_model(
        &self,
        mut outer: [Vector2<f64>; 4],
        mut inner: [Vector2<f64>; 4],
        k: &Matrix3<f64>,
    ) -> ([Vector2<f64>; 4], [Vector2<f64>; 4]) {
        // Front view: model z towards the camera (rotation by π about x), 1 m away.
        let project = |p: &Vector3<f64>| {
            let q = Vector3::new(p.x, -p.y, 1.0 - p.z);
            let u = k * q;
            Vector2::new(u.x / u.z, u.y / u.z)
        };
        let f = &self.features;
        let front = [project(&f.outer[0]), project(&f.outer[1]), project(&f.outer[2]), project(&f.outer[3])];
        let sign = signed_area(&front).signum();
        if signed_area(&outer).signum() != sign {
            outer.reverse();
        }
        if signed_area(&inner).signum() != sign {
            inner.reverse();
        }
        (outer, inner)
    }
}

/// RMS reprojection error (px), residual noise `σ = sqrt(Σ r² / (2n − 6))` (px) and the
/// reprojection Jacobian `J` (2n×6, rows `u_0, v_0, u_1, …`, columns `rvec, tvec`) of `pose` for
/// the correspondences.
pub fn reprojection_statistics(
    model: &[[f64; 3]],
    pixels: &[[f64; 2]],
    pose: &CameraPose,
    k: &Mat,
    dist: &Mat,
) -> Result<(f64, f64, DMatrix<f64>), VisionError> {
    let n = model.len();
    if n != pixels.len() || n < 4 {
        return Err(VisionError::Invalid(format!("reprojection: {n} model points, {} pixels", pixels.len())));
    }
    let obj: Vector<Point3d> = model.iter().map(|p| Point3d::new(p[0], p[1], p[2])).collect();
    let rvec = Mat::from_slice(&pose.rvec)?.try_clone()?;
    let tvec = Mat::from_slice(&pose.tvec)?.try_clone()?;
    let mut img: Vector<Point2d> = Vector::new();
    let mut jac = Mat::default();
    calib3d::project_points(&obj, &rvec, &tvec, k, dist, &mut img, &mut jac, 0.0)?;
    let mut ss = 0.0;
    let mut j = DMatrix::zeros(2 * n, 6);
    for (i, px) in pixels.iter().enumerate() {
        let p = img.get(i)?;
        ss += (p.x - px[0]).powi(2) + (p.y - px[1]).powi(2);
        for row in [2 * i, 2 * i + 1] {
            for c in 0..6 {
                j[(row, c)] = *jac.at_2d::<f64>(row as i32, c as i32)?;
            }
        }
    }
    let rms = (ss / n as f64).sqrt();
    let dof = (2 * n).saturating_sub(6).max(1) as f64;
    Ok((rms, (ss / dof).sqrt(), j))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn otsu_splits_two_modes() {
        let mut h = [0.0; 256];
        h[40] = 100.0;
        h[200] = 50.0;
        let t = otsu_level(&h);
        assert!((40.0..200.0).contains(&t), "{t}");
    }

    #[test]
    fn tls_line_fit_and_intersection() {
        let pts: Vec<Vector2<f64>> = (0..10).map(|i| Vector2::new(i as f64, 2.0 * i as f64 + 1.0)).collect();
        let l = Line::fit(&pts, 0.01).unwrap();
        for p in &pts {
            assert!((l.n.dot(p) - l.c).abs() < 1e-9);
        }
        let v = Line::fit(&[Vector2::new(3.0, 0.0), Vector2::new(3.0, 5.0), Vector2::new(3.0, 9.0)], 0.01)
            .unwrap();
        let x = l.intersect(&v).unwrap();
        assert!((x - Vector2::new(3.0, 7.0)).norm() < 1e-9);
    }
}
