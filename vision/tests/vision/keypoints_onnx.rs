//! The ONNX keypoint pose stage for real: the constructed corner-heatmap network of
//! scripts/make_onnx_models.py (corner_heatmaps.onnx: input [1, 1, 256, 256], output heatmaps
//! [1, 4, 64, 64], one channel per corner type TL, TR, BR, BL of a bright quadrilateral) run
//! through `ort`, heatmap decoding, the way back to frame pixels, SQPnP and the covariance,
//! checked against a square drawn with OpenCV at a known pose.

use std::path::Path;

use kgrl_vision::covariance::row_major;
use kgrl_vision::estimator::PoseEstimator;
use kgrl_vision::keypoints::{KeypointConfig, KeypointOutput, OnnxKeypointEstimator};
use kgrl_vision::pnp::{project, CameraPose};
use kgrl_vision::VisionError;
use nalgebra::{Matrix2, Matrix3, Rotation3, Vector2, Vector3};
use opencv::core::{Mat, Point, Rect, Scalar, Vector, CV_64F, CV_8UC1};
use opencv::imgproc;
use opencv::prelude::*;

use crate::common;
use common::models;

const SIDE: f64 = 0.10;

/// The square's corners (m, z = 0) in the model's keypoint order: TL, TR, BR, BL as seen by a
/// camera looking along +z with the model's x to the right and y down.
fn square() -> Vec<[f64; 3]> {
    let h = SIDE / 2.0;
    vec![[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]]
}

fn config(dir: &Path) -> KeypointConfig {
    KeypointConfig::new(dir.join("corner_heatmaps.onnx"), square(), KeypointOutput::Heatmaps)
}

fn camera() -> (Matrix3<f64>, Mat) {
    let k = Matrix3::new(600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0);
    let m = Mat::from_slice_2d(&[[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]).unwrap();
    (k, m)
}

/// How far OpenCV's anti-aliased polygon fill reaches beyond the polygon's edges, px: `LINE_AA`
/// draws anti-aliased lines along the edges on top of the fill, so the bright region is the
/// polygon grown by about 0.7 px on every side (measured against a supersampled rendering of
/// these quadrilaterals: 0.69–0.70 px; the excess area per perimeter length is checked below).
const OPENCV_AA_GROWTH_PX: f64 = 0.7;

/// `quad` (clockwise on screen) with every edge moved outward by `d` px (inward for `d < 0`).
fn offset_quad(quad: &[[f64; 2]], d: f64) -> Vec<[f64; 2]> {
    let lines: Vec<(Vector2<f64>, f64)> = (0..4)
        .map(|i| {
            let (a, b) = (Vector2::from(quad[i]), Vector2::from(quad[(i + 1) % 4]));
            let t = (b - a).normalize();
            let n = Vector2::new(t.y, -t.x); // outward for a clockwise-on-screen quad (y down)
            (n, n.dot(&a) + d)
        })
        .collect();
    (0..4)
        .map(|i| {
            let ((n1, c1), (n2, c2)) = (lines[(i + 3) % 4], lines[i]);
            let p = Matrix2::new(n1.x, n1.y, n2.x, n2.y).try_inverse().unwrap() * Vector2::new(c1, c2);
            [p.x, p.y]
        })
        .collect()
}

fn area(quad: &[[f64; 2]]) -> f64 {
    (0..4).map(|i| quad[i][0] * quad[(i + 1) % 4][1] - quad[(i + 1) % 4][0] * quad[i][1]).sum::<f64>().abs()
        / 2.0
}

/// A 640×480 frame of grey 25 with the square at `pose` filled with 230 (OpenCV, `LINE_AA`,
/// corners at 1/16 px, drawn [`OPENCV_AA_GROWTH_PX`] inside the projection so the bright region
/// is the projected square), the projected corners (px) and the ROI: their bounding box grown
/// by 20 px.
fn draw(pose: &CameraPose) -> (Mat, Vec<[f64; 2]>, Rect) {
    let (_, km) = camera();
    let no_dist = Mat::zeros(1, 5, CV_64F).unwrap().to_mat().unwrap();
    let corners = project(&square(), pose, &km, &no_dist).unwrap();
    let mut img = Mat::new_rows_cols_with_default(480, 640, CV_8UC1, Scalar::all(25.0)).unwrap();
    let pts: Vector<Point> = offset_quad(&corners, -OPENCV_AA_GROWTH_PX)
        .iter()
        .map(|c| Point::new((c[0] * 16.0).round() as i32, (c[1] * 16.0).round() as i32))
        .collect();
    imgproc::fill_convex_poly(&mut img, &pts, Scalar::all(230.0), imgproc::LINE_AA, 4).unwrap();
    // The bright region has the projected square's area (to 0.05 px of edge position).
    let bright: f64 = img.data_bytes().unwrap().iter().map(|&v| (v as f64 - 25.0) / 205.0).sum();
    let perimeter: f64 =
        (0..4).map(|i| (Vector2::from(corners[i]) - Vector2::from(corners[(i + 1) % 4])).norm()).sum();
    let excess_px = (bright - area(&corners)) / perimeter;
    assert!(excess_px.abs() < 0.05, "drawn region's edges are {excess_px:.3} px off the projection");
    let (x0, x1) = corners.iter().fold((f64::MAX, f64::MIN), |(a, b), c| (a.min(c[0]), b.max(c[0])));
    let (y0, y1) = corners.iter().fold((f64::MAX, f64::MIN), |(a, b), c| (a.min(c[1]), b.max(c[1])));
    let roi = Rect::new(
        x0.floor() as i32 - 20,
        y0.floor() as i32 - 20,
        (x1.ceil() - x0.floor()) as i32 + 41,
        (y1.ceil() - y0.floor()) as i32 + 41,
    );
    (img, corners, roi)
}

fn rotation_error_deg(a: &CameraPose, b: &CameraPose) -> f64 {
    let ra = Rotation3::from_scaled_axis(Vector3::from(a.rvec));
    let rb = Rotation3::from_scaled_axis(Vector3::from(b.rvec));
    (ra * rb.inverse()).angle().to_degrees()
}

#[test]
fn corner_network_and_pnp_recover_a_drawn_square() {
    let dir = models();
    let mut est = OnnxKeypointEstimator::new(config(dir.path())).unwrap();
    assert_eq!((est.channels(), est.input_size(), est.output_shape()), (1, [256, 256], &[1, 4, 64, 64][..]));
    let (k, _) = camera();
    // Mildly tilted views (a non-rectangular quadrilateral each), ~110 to 170 px across.
    let poses = [
        CameraPose { rvec: [0.25, -0.20, 0.10], tvec: [0.02, -0.01, 0.45] },
        CameraPose { rvec: [-0.30, 0.15, -0.12], tvec: [-0.04, 0.03, 0.55] },
        CameraPose { rvec: [0.10, 0.30, 0.05], tvec: [0.05, 0.04, 0.38] },
    ];
    let (mut worst_px, mut worst_t, mut worst_deg): (f64, f64, f64) = (0.0, 0.0, 0.0);
    for truth in &poses {
        let (img, corners, roi) = draw(truth);
        let e = est.estimate(&img, &k, Some(roi)).unwrap();
        assert_eq!(e.corners.len(), 4, "all four corners used");
        for (i, (got, want)) in e.corners.iter().zip(&corners).enumerate() {
            let err = ((got[0] - want[0]).powi(2) + (got[1] - want[1]).powi(2)).sqrt();
            worst_px = worst_px.max(err);
            assert!(err < 2.0, "{truth:?}: keypoint {i} at {got:?}, projected corner {want:?} ({err:.2} px)");
        }
        // The keypoints are the found ones with their heatmap peaks (contrast 205/255 ≈ 0.8).
        let kps = est.keypoints(&img, Some(roi)).unwrap();
        assert!(kps.iter().all(|k| (0.4..=1.0).contains(&k.confidence)), "{kps:?}");
        let dt = Vector3::from(e.pose.tvec) - Vector3::from(truth.tvec);
        worst_t = worst_t.max(dt.norm());
        worst_deg = worst_deg.max(rotation_error_deg(&e.pose, truth));
        // The covariance is of the right size: the position error is within a few of its σ.
        let sigma_t = (e.covariance[(0, 0)] + e.covariance[(1, 1)] + e.covariance[(2, 2)]).sqrt();
        assert!(dt.norm() < 4.0 * sigma_t, "error {:.2} mm, σ {:.2} mm", dt.norm() * 1e3, sigma_t * 1e3);
        // 4 points, 8 residuals, 6 unknowns: the residuals are the keypoint errors left after the
        // fit, below the keypoint errors themselves.
        assert!(e.rms_px < 1.5 && e.sigma_px >= 0.05, "rms {} sigma {}", e.rms_px, e.sigma_px);
        let c = row_major(&e.covariance);
        kgrl_protocol::check_covariance("keypoints.covariance", &c, 6).unwrap();
        assert!((0..6).all(|i| e.covariance[(i, i)] > 0.0), "{}", e.covariance);
        // Depth is the least certain axis of a fronto-parallel-ish square.
        assert!(e.covariance[(2, 2)] > e.covariance[(0, 0)] && e.covariance[(2, 2)] > e.covariance[(1, 1)]);
        eprintln!(
            "tvec error {:.2} mm, rotation error {:.3} deg, rms {:.3} px, sigma {:.3} px, σ_z {:.2} mm",
            dt.norm() * 1e3,
            rotation_error_deg(&e.pose, truth),
            e.rms_px,
            e.sigma_px,
            e.covariance[(2, 2)].sqrt() * 1e3
        );
    }
    eprintln!(
        "worst: keypoint {worst_px:.2} px, translation {:.2} mm, rotation {worst_deg:.3} deg",
        worst_t * 1e3
    );
    // Measured: keypoints within 0.70 px, translation within 1.47 mm, rotation within 1.08°. The
    // keypoint error (0.3–0.7 px: the 9×9 axis-aligned kernels on tilted corners and the parabola
    // on a cone-shaped peak, 4 input px per heatmap px at ~1.4 input px per frame px) gives about
    // 1 mm at 0.4–0.55 m (the covariance's σ_z is 0.5–1.0 mm); the bounds leave ~2.5× margin.
    assert!(worst_t < 0.004, "translation error {:.2} mm", worst_t * 1e3);
    assert!(worst_deg < 2.0, "rotation error {worst_deg:.3} deg");

    // Without a ROI the whole frame is resized to 256×256: coarser, still found.
    let (img, corners, _) = draw(&poses[0]);
    let e = est.estimate(&img, &k, None).unwrap();
    for (got, want) in e.corners.iter().zip(&corners) {
        assert!((got[0] - want[0]).abs() < 4.0 && (got[1] - want[1]).abs() < 4.0, "{got:?} vs {want:?}");
    }
}

#[test]
fn frames_without_the_square_give_no_estimate_naming_the_missing_keypoints() {
    let dir = models();
    let mut est = OnnxKeypointEstimator::new(config(dir.path())).unwrap();
    let (k, _) = camera();
    let dark = Mat::new_rows_cols_with_default(480, 640, CV_8UC1, Scalar::all(25.0)).unwrap();
    match est.estimate(&dark, &k, Some(Rect::new(200, 150, 240, 180))) {
        Err(VisionError::NoEstimate(why)) => {
            assert!(why.contains("0 of 4 keypoints found") && why.contains("missing"), "{why}");
            for i in 0..4 {
                assert!(why.contains(&format!("{i} (0.000)")), "keypoint {i} not named: {why}");
            }
        }
        other => panic!("expected NoEstimate, got {other:?}"),
    }
    // A square whose corners are all found, but a threshold above every peak: all missing.
    let (img, _, roi) = draw(&CameraPose { rvec: [0.25, -0.20, 0.10], tvec: [0.02, -0.01, 0.45] });
    let mut strict =
        OnnxKeypointEstimator::new(KeypointConfig { min_confidence: 1.5, ..config(dir.path()) }).unwrap();
    let err = strict.estimate(&img, &k, Some(roi)).unwrap_err();
    assert!(
        matches!(&err, VisionError::NoEstimate(why) if why.contains("0 of 4") && why.contains("below 1.5")),
        "{err}"
    );
    // A ROI outside the frame and an empty frame are no estimates too.
    let err = est.estimate(&img, &k, Some(Rect::new(700, 500, 50, 50))).unwrap_err();
    assert!(matches!(&err, VisionError::NoEstimate(why) if why.contains("outside the frame")), "{err}");
    let err = est.estimate(&Mat::default(), &k, None).unwrap_err();
    assert!(matches!(&err, VisionError::NoEstimate(why) if why.contains("empty frame")), "{err}");
}

#[test]
fn construction_checks_the_model_against_the_config() {
    let dir = models();
    let err = |cfg: KeypointConfig| {
        let what = format!("{cfg:?}");
        OnnxKeypointEstimator::new(cfg)
            .err()
            .unwrap_or_else(|| panic!("construction must fail: {what}"))
            .to_string()
    };
    // Five model points for a model with K = 4.
    let mut five = square();
    five.push([0.0, 0.0, 0.02]);
    let e = err(KeypointConfig { model_points: five, ..config(dir.path()) });
    assert!(
        e.contains("model_points has 5") && e.contains("K = 4") && e.contains("corner_heatmaps.onnx"),
        "{e}"
    );
    // A missing file.
    let e = err(KeypointConfig { model: dir.path().join("missing.onnx"), ..config(dir.path()) });
    assert!(e.contains("does not exist") && e.contains("missing.onnx"), "{e}");
    // The coordinates layout on a heatmap model.
    let e = err(KeypointConfig { output: KeypointOutput::Coordinates, ..config(dir.path()) });
    assert!(e.contains("`coordinates`") && e.contains("[1, 4, 64, 64]"), "{e}");
    // A model whose input is not an image, and a config value out of range.
    let e = err(KeypointConfig { model: dir.path().join("dense_relu.onnx"), ..config(dir.path()) });
    assert!(e.contains("static [1, C, H, W]") && e.contains("dense_relu.onnx"), "{e}");
    let e = err(KeypointConfig { min_keypoints: 2, ..config(dir.path()) });
    assert!(e.contains("min_keypoints"), "{e}");
}
