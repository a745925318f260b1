//! OpenCV for real: undistort a synthetic image, recover a known pose with solvePnP.

use kgrl_vision::camera::{PinholeCamera, Undistorter};
use kgrl_vision::pnp::{project, solve_pose, CameraPose, PnpSolver};
use opencv::core::{Mat, Point, Scalar, CV_8UC1};
use opencv::prelude::*;
use opencv::{core, imgproc};

fn camera() -> PinholeCamera {
    PinholeCamera {
        fx: 500.0,
        fy: 505.0,
        cx: 320.0,
        cy: 240.0,
        distortion: vec![-0.2, 0.05, 0.001, -0.001, 0.0],
        size: (640, 480),
    }
}

/// Points on a plane 1 m in front of the camera, as a 7×5 grid.
fn grid_points() -> Vec<[f64; 3]> {
    let mut pts = Vec::new();
    for i in 0..7 {
        for j in 0..5 {
            pts.push([-0.45 + 0.15 * i as f64, -0.3 + 0.15 * j as f64, 1.0]);
        }
    }
    pts
}

/// Intensity-weighted centroid of the 11×11 patch around `(x, y)`.
fn centroid(img: &Mat, x: f64, y: f64) -> Option<(f64, f64)> {
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for v in (y.round() as i32 - 5)..=(y.round() as i32 + 5) {
        for u in (x.round() as i32 - 5)..=(x.round() as i32 + 5) {
            if u < 0 || v < 0 || u >= img.cols() || v >= img.rows() {
                return None;
            }
            let w = *img.at_2d::<u8>(v, u).ok()? as f64;
            sw += w;
            sx += w * u as f64;
            sy += w * v as f64;
        }
    }
    (sw > 0.0).then(|| (sx / sw, sy / sw))
}

#[test]
fn undistortion_moves_dots_to_their_pinhole_positions() {
    let cam = camera();
    let k = cam.k_matrix().unwrap();
    let dist = cam.dist_coeffs().unwrap();
    let identity = CameraPose { rvec: [0.0; 3], tvec: [0.0; 3] };
    let points = grid_points();
    // Draw dots where the distorting lens images the grid.
    let distorted = project(&points, &identity, &k, &dist).unwrap();
    let mut img = Mat::new_rows_cols_with_default(480, 640, CV_8UC1, Scalar::all(0.0)).unwrap();
    for p in &distorted {
        imgproc::circle(
            &mut img,
            Point::new(p[0].round() as i32, p[1].round() as i32),
            2,
            Scalar::all(255.0),
            -1,
            imgproc::LINE_8,
            0,
        )
        .unwrap();
    }
    let und = Undistorter::new(&cam, 0.0).unwrap();
    let out = und.undistort(&img).unwrap();
    assert_eq!((out.cols(), out.rows()), (640, 480));
    // Where an ideal pinhole camera with the new matrix would see the grid.
    let zero = Mat::zeros(1, 5, core::CV_64F).unwrap().to_mat().unwrap();
    let ideal = project(&points, &identity, und.new_camera_matrix(), &zero).unwrap();
    let mut checked = 0;
    let mut worst: f64 = 0.0;
    let mut moved: f64 = 0.0;
    for (p, d) in ideal.iter().zip(&distorted) {
        if let Some((x, y)) = centroid(&out, p[0], p[1]) {
            worst = worst.max(((x - p[0]).powi(2) + (y - p[1]).powi(2)).sqrt());
            moved = moved.max(((d[0] - p[0]).powi(2) + (d[1] - p[1]).powi(2)).sqrt());
            checked += 1;
        }
    }
    assert!(checked >= 20, "only {checked} dots inside the undistorted frame");
    // Dots were drawn at pixel-rounded positions: ~0.5 px quantisation plus interpolation.
    assert!(worst < 1.0, "undistorted dot off its pinhole position by {worst} px");
    assert!(moved > 5.0, "the test distortion is too weak to prove anything ({moved} px)");
}

#[test]
fn solve_pnp_recovers_a_known_pose() {
    let cam = camera();
    let k = cam.k_matrix().unwrap();
    let dist = cam.dist_coeffs().unwrap();
    let truth = CameraPose { rvec: [0.1, -0.2, 0.05], tvec: [-0.1, 0.05, 1.5] };
    // Non-coplanar model points of a small box (m).
    let model: Vec<[f64; 3]> = (0..12)
        .map(|i| {
            let f = i as f64;
            [0.1 * (f * 0.7).sin(), 0.08 * (f * 1.3).cos(), 0.05 * ((f * 0.5).sin() + 1.0)]
        })
        .collect();
    let pixels = project(&model, &truth, &k, &dist).unwrap();
    for solver in [PnpSolver::SqPnp, PnpSolver::EPnp] {
        let est = solve_pose(&model, &pixels, &k, &dist, solver).unwrap();
        let err = est
            .rvec
            .iter()
            .zip(&truth.rvec)
            .chain(est.tvec.iter().zip(&truth.tvec))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-6, "{solver:?}: pose error {err}");
    }
    // Bad input is refused with a named problem.
    assert!(solve_pose(&model[..3], &pixels[..3], &k, &dist, PnpSolver::EPnp).is_err());
    let mut nan = pixels.clone();
    nan[0][0] = f64::NAN;
    assert!(solve_pose(&model, &nan, &k, &dist, PnpSolver::SqPnp)
        .unwrap_err()
        .to_string()
        .contains("non-finite"));
}

#[test]
fn bad_cameras_are_refused() {
    let mut c = camera();
    c.fx = -1.0;
    assert!(Undistorter::new(&c, 0.0).is_err());
    let mut c = camera();
    c.distortion = vec![0.1, 0.2, 0.3];
    assert!(Undistorter::new(&c, 0.0).unwrap_err().to_string().contains("distortion"));
}
