//! Printed boards as the pose stage (`kgrl_vision::board`): on OpenCV's real sample images
//! against OpenCV's own per-view poses, and on the synthetic board camera against the truth, with
//! the estimated covariance's 1σ/2σ coverage; and ChArUco calibration from synthetic views.

use kgrl_vision::board::{render_board_view, BoardDetector, BoardEstimator, BoardEstimatorParams, BoardSpec};
use kgrl_vision::calibration::load_calibration;
use kgrl_vision::camera::Undistorter;
use kgrl_vision::estimator::{CameraEstimate, PoseEstimator};
use kgrl_vision::geometry::isometry_from_pose;
use kgrl_vision::intrinsics::{calibrate_images, CalibrationOptions};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
use opencv::core::{FileStorage, FileStorage_READ};
use opencv::imgcodecs;
use opencv::prelude::*;
use rand::{Rng, SeedableRng};

use crate::common::opencv_samples as samples;

/// The 6-D error of `est` against `truth` in the ROS convention of the estimate's covariance:
/// `[δt; δθ]` with `δt = t̂ − t` (m) and `R̂ = Exp(δθ) R` (rad, camera axes).
fn pose_error(est: &CameraEstimate, truth: &Isometry3<f64>) -> Vector6<f64> {
    let e = isometry_from_pose(&est.pose);
    let dt = e.translation.vector - truth.translation.vector;
    let dr = (e.rotation * truth.rotation.inverse()).scaled_axis();
    Vector6::new(dt.x, dt.y, dt.z, dr.x, dr.y, dr.z)
}

/// Coverage of a set of errors by their covariances: per axis the share within 1σ and 2σ, and
/// jointly the share whose squared Mahalanobis distance is within χ²₆'s 68.27 % and 95.45 %
/// quantiles (7.04 and 12.85).
struct Coverage {
    axis_1s: f64,
    axis_2s: f64,
    joint_1s: f64,
    joint_2s: f64,
}

fn coverage(errors: &[(Vector6<f64>, nalgebra::Matrix6<f64>)]) -> Coverage {
    let n = errors.len() as f64;
    let (mut a1, mut a2, mut j1, mut j2) = (0usize, 0usize, 0usize, 0usize);
    for (e, c) in errors {
        for i in 0..6 {
            let s = c[(i, i)].sqrt();
            a1 += (e[i].abs() <= s) as usize;
            a2 += (e[i].abs() <= 2.0 * s) as usize;
        }
        let d2 = (e.transpose() * c.try_inverse().expect("an invertible covariance") * e)[(0, 0)];
        j1 += (d2 <= 7.04) as usize;
        j2 += (d2 <= 12.85) as usize;
    }
    Coverage {
        axis_1s: a1 as f64 / (6.0 * n),
        axis_2s: a2 as f64 / (6.0 * n),
        joint_1s: j1 as f64 / n,
        joint_2s: j2 as f64 / n,
    }
}

#[test]
fn a_chessboard_on_opencvs_real_images_gives_opencvs_pose_per_view_with_a_covariance() {
    let dir = samples();
    let calib = load_calibration(&dir.join("left_intrinsics.yml")).unwrap();
    let fs = FileStorage::new(dir.join("left_intrinsics.yml"), FileStorage_READ, "").unwrap();
    let m = fs.get("extrinsic_parameters").unwrap().mat().unwrap();
    let theirs: Vec<[f64; 6]> =
        (0..m.rows()).map(|r| std::array::from_fn(|c| *m.at_2d::<f64>(r, c as i32).unwrap())).collect();
    let names: Vec<String> =
        [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14].iter().map(|i| format!("left{i:02}.jpg")).collect();
    assert_eq!(theirs.len(), names.len());
    // The pipeline's way: undistort (alpha 0), then the board in the undistorted frame; the
    // undistorted camera frame is the original one (no rectifying rotation).
    let undistorter = Undistorter::new(&calib.camera, 0.0).unwrap();
    let k = undistorter.new_k().unwrap();
    let spec: BoardSpec = "chessboard:9x6:0.025".parse().unwrap();
    // OpenCV's sample refines the corners with an 11 px half-window; the estimator's default
    // keeps the window under 0.4 × the corner spacing.
    for (window, label) in [(Some(11), "11 px window (OpenCV's sample)"), (None, "default window")] {
        let params = BoardEstimatorParams { subpix_half_window_px: window, ..Default::default() };
        let mut estimator = BoardEstimator::new(spec, params).unwrap();
        let (mut worst_t, mut worst_r) = (0.0f64, 0.0f64);
        let mut deviations = Vec::new();
        let mut far = Vec::new();
        for (name, t) in names.iter().zip(&theirs) {
            let raw = imgcodecs::imread(dir.join(name), imgcodecs::IMREAD_GRAYSCALE).unwrap();
            let grey = undistorter.undistort(&raw).unwrap();
            let est = estimator.estimate(&grey, &k, None).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(est.corners.len(), 54);
            let c = est.covariance;
            assert!((c - c.transpose()).abs().max() < 1e-18, "{name}: symmetric");
            assert!(c.symmetric_eigenvalues().min() > 0.0, "{name}: positive definite");
            let truth = Isometry3::from_parts(
                Translation3::new(t[3], t[4], t[5]),
                UnitQuaternion::from_rotation_matrix(&Rotation3::new(Vector3::new(t[0], t[1], t[2]))),
            );
            let e = pose_error(&est, &truth);
            let (dt, dr) = (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm().to_degrees());
            let sd: Vec<f64> = (0..6).map(|i| c[(i, i)].sqrt()).collect();
            println!(
                "{label}: {name}: {:.3} mm, {dr:.4}° from OpenCV's pose; σ_xyz {:.3} {:.3} {:.3} mm, σ_rot {:.3} {:.3} {:.3}°; RMS {:.3} px, σ {:.3} px",
                dt * 1e3,
                sd[0] * 1e3,
                sd[1] * 1e3,
                sd[2] * 1e3,
                sd[3].to_degrees(),
                sd[4].to_degrees(),
                sd[5].to_degrees(),
                est.rms_px,
                est.sigma_px
            );
            if dt < 2e-3 && dr < 0.2 {
                (worst_t, worst_r) = (worst_t.max(dt), worst_r.max(dr));
            } else {
                far.push((name.clone(), dt, dr, est.rms_px));
            }
            deviations.push((e, c));
        }
        // OpenCV's poses are not the truth (they come from its corners through its calibration's
        // own fit), so this is how far the two estimates lie apart in our σ, not a coverage of
        // the truth: that is the synthetic test below.
        let cov = coverage(&deviations);
        println!(
            "{label}: {} of 13 views within 2 mm and 0.2° of OpenCV's poses (at most {:.3} mm, {worst_r:.4}°), apart: {far:?}; \
             within 1σ/2σ of our covariance per axis {:.2}/{:.2}, jointly {:.2}/{:.2}",
            13 - far.len(),
            worst_t * 1e3,
            cov.axis_1s,
            cov.axis_2s,
            cov.joint_1s,
            cov.joint_2s
        );
        match window {
            // The same corner refinement as OpenCV's calibration: every view agrees.
            Some(_) => assert!(far.is_empty(), "{label}: {far:?}"),
            // left02.jpg is the view OpenCV's calibration fits worst (1.18 px per-view error):
            // with the smaller window its corners fit far better, and its pose moves.
            None => {
                assert!(far.iter().all(|(n, ..)| n == "left02.jpg"), "{label}: {far:?}");
                assert!(far.iter().all(|f| f.3 < 0.5), "{label}: {far:?}");
            }
        }
    }
}

/// A camera 640×480, fx = fy = 600 px.
fn synthetic_k() -> Matrix3<f64> {
    Matrix3::new(600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0)
}

/// A board pose in view of [`synthetic_k`]: the board's centre `(cx, cy)` (m, board frame) at
/// 0.35–0.65 m, tilted up to 30° about a random axis in the board's plane, turned up to 20°.
fn random_view(rng: &mut impl Rng, centre: (f64, f64)) -> Isometry3<f64> {
    let distance = rng.random_range(0.35..0.65);
    let (ax, tilt) =
        (rng.random_range(0.0..std::f64::consts::TAU), rng.random_range(0.0f64..30.0).to_radians());
    let axis = Vector3::new(ax.cos(), ax.sin(), 0.0);
    let spin = rng.random_range(-20.0f64..20.0).to_radians();
    let rotation =
        UnitQuaternion::from_scaled_axis(axis * tilt) * UnitQuaternion::from_scaled_axis(Vector3::z() * spin);
    let shift = Vector3::new(rng.random_range(-0.04..0.04), rng.random_range(-0.03..0.03), distance);
    // camera_from_board: the board's centre lands at `shift`.
    let centre_b = Vector3::new(centre.0, centre.1, 0.0);
    Isometry3::from_parts(Translation3::from(shift - rotation * centre_b), rotation)
}

fn board_centre(spec: &BoardSpec) -> (f64, f64) {
    match *spec {
        BoardSpec::Chessboard { cols, rows, square_m } => {
            ((cols - 1) as f64 * square_m / 2.0, (rows - 1) as f64 * square_m / 2.0)
        }
        BoardSpec::Charuco { squares_x, squares_y, square_m, .. } => {
            (squares_x as f64 * square_m / 2.0, squares_y as f64 * square_m / 2.0)
        }
        BoardSpec::ArucoGrid { markers_x, markers_y, marker_m, separation_m, .. } => (
            (markers_x as f64 * marker_m + (markers_x - 1) as f64 * separation_m) / 2.0,
            (markers_y as f64 * marker_m + (markers_y - 1) as f64 * separation_m) / 2.0,
        ),
    }
}

#[test]
fn every_board_kind_recovers_a_known_pose_and_its_covariance_covers_the_error() {
    // Blur σ 0.8 px and grey-level noise σ 3 are fixed before looking at any result.
    const VIEWS: usize = 40;
    for (spec, seed) in [
        ("chessboard:9x6:0.025", 1u64),
        ("charuco:7x5:0.03:0.022:DICT_5X5_100", 2),
        ("aruco-grid:5x4:0.03:0.008:DICT_6X6_250", 3),
    ] {
        let spec: BoardSpec = spec.parse().unwrap();
        let mut detector = BoardDetector::new(spec).unwrap();
        let mut estimator = BoardEstimator::new(spec, BoardEstimatorParams::default()).unwrap();
        let k = synthetic_k();
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let (mut found, mut errors) = (0usize, Vec::new());
        let (mut worst_t, mut worst_r, mut sum_t) = (0.0f64, 0.0f64, 0.0f64);
        for i in 0..VIEWS {
            let truth = random_view(&mut rng, board_centre(&spec));
            let img =
                render_board_view(&mut detector, &k, &truth, (640, 480), 0.8, 3.0, seed * 1000 + i as u64)
                    .unwrap();
            let Ok(est) = estimator.estimate(&img, &k, None) else { continue };
            found += 1;
            let e = pose_error(&est, &truth);
            let (dt, dr) = (e.fixed_rows::<3>(0).norm(), e.fixed_rows::<3>(3).norm().to_degrees());
            (worst_t, worst_r, sum_t) = (worst_t.max(dt), worst_r.max(dr), sum_t + dt);
            errors.push((e, est.covariance));
        }
        let cov = coverage(&errors);
        println!(
            "{spec}: {found}/{VIEWS} views; position error mean {:.3} mm, worst {:.3} mm, rotation worst {worst_r:.3}°; \
             within 1σ/2σ per axis {:.2}/{:.2} (Gaussian: 0.68/0.95), jointly {:.2}/{:.2}",
            sum_t / found.max(1) as f64 * 1e3,
            worst_t * 1e3,
            cov.axis_1s,
            cov.axis_2s,
            cov.joint_1s,
            cov.joint_2s
        );
        assert!(found >= VIEWS * 9 / 10, "{spec}: the board was found in only {found} of {VIEWS} views");
        assert!(worst_t < 2e-3 && worst_r < 1.0, "{spec}: worst {:.3} mm, {worst_r:.3}°", worst_t * 1e3);
        // A covariance that is honest about the noise: neither far too small nor far too large.
        assert!((0.5..=0.9).contains(&cov.axis_1s), "{spec}: 1σ coverage {:.2}", cov.axis_1s);
        assert!(cov.axis_2s >= 0.85, "{spec}: 2σ coverage {:.2}", cov.axis_2s);
        match spec {
            BoardSpec::ArucoGrid { .. } => {
                // A marker's corners are convex (L) corners, which blur pulls inwards: the board
                // looks smaller and farther away. That bias is not noise and the per-frame
                // covariance does not hold it (README: "Printed boards as the target").
                assert!(
                    sum_t / (found as f64) < 1.5e-3,
                    "{spec}: mean error {:.3} mm",
                    sum_t / found as f64 * 1e3
                );
            }
            // Chessboard and ChArUco corners are saddle points, unbiased under symmetric blur.
            _ => assert!(cov.joint_2s >= 0.8, "{spec}: jointly within 2σ {:.2}", cov.joint_2s),
        }
    }
}

#[test]
fn a_partly_hidden_charuco_board_still_gives_a_pose_and_a_chessboard_does_not() {
    let k = synthetic_k();
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    for (spec, expect) in [("charuco:7x5:0.03:0.022:DICT_5X5_100", true), ("chessboard:9x6:0.025", false)] {
        let spec: BoardSpec = spec.parse().unwrap();
        let mut detector = BoardDetector::new(spec).unwrap();
        let truth = random_view(&mut rng, board_centre(&spec));
        let mut img = render_board_view(&mut detector, &k, &truth, (640, 480), 0.8, 2.0, 9).unwrap();
        // Cover the left third of the image.
        let mut left = Mat::roi_mut(&mut img, opencv::core::Rect::new(0, 0, 250, 480)).unwrap();
        left.set_to(&opencv::core::Scalar::all(90.0), &opencv::core::no_array()).unwrap();
        let mut estimator = BoardEstimator::new(spec, BoardEstimatorParams::default()).unwrap();
        match estimator.estimate(&img, &k, None) {
            Ok(est) => {
                assert!(expect, "{spec}: a pose from a partly hidden chessboard");
                assert!(est.corners.len() < spec.point_count(), "{spec}: {} points", est.corners.len());
                let e = pose_error(&est, &truth);
                assert!(e.fixed_rows::<3>(0).norm() < 3e-3, "{spec}: {e:?}");
            }
            Err(e) => {
                assert!(!expect, "{spec}: {e}");
                assert!(e.to_string().contains("no 9×6 chessboard found"), "{e}");
            }
        }
    }
}

#[test]
fn charuco_views_calibrate_to_the_camera_that_made_them() {
    let dir = tempfile::tempdir().unwrap();
    let spec: BoardSpec = "charuco:7x5:0.03:0.022:DICT_5X5_100".parse().unwrap();
    let mut detector = BoardDetector::new(spec).unwrap();
    let k = synthetic_k();
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let mut images = Vec::new();
    for i in 0..14 {
        let truth = random_view(&mut rng, board_centre(&spec));
        let img = render_board_view(&mut detector, &k, &truth, (640, 480), 0.8, 2.0, 100 + i).unwrap();
        let path = dir.path().join(format!("view{i:02}.png"));
        imgcodecs::imwrite(&path, &img, &opencv::core::Vector::new()).unwrap();
        images.push(path);
    }
    let c = calibrate_images(&images, &spec, &CalibrationOptions::default(), |_| {}).unwrap();
    println!(
        "ChArUco: {} of 14 views, RMS {:.3} px, fx {:.2} fy {:.2} cx {:.2} cy {:.2} px, k1 {:.4}",
        c.used(),
        c.rms_px,
        c.fx,
        c.fy,
        c.cx,
        c.cy,
        c.distortion[0]
    );
    assert!(c.used() >= 12, "{:?}", c.views);
    for (name, ours, truth) in
        [("fx", c.fx, 600.0), ("fy", c.fy, 600.0), ("cx", c.cx, 320.0), ("cy", c.cy, 240.0)]
    {
        assert!((ours - truth).abs() / truth < 0.01, "{name}: {ours} vs {truth}");
    }
    assert!(c.rms_px < 0.5, "RMS {}", c.rms_px);
    let saved = dir.path().join("charuco.yaml");
    c.save(&saved, None).unwrap();
    assert_eq!(load_calibration(&saved).unwrap().camera.size, (640, 480));
}
