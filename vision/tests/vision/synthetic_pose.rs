//! The markerless estimator against the synthetic camera's ground truth (real OpenCV rendering,
//! undistortion, contours, PnP).

use kgrl_vision::camera::PinholeCamera;
use kgrl_vision::estimator::{EstimatorParams, QuadFeatureEstimator};
use kgrl_vision::geometry::look_at;
use kgrl_vision::model::TargetModel;
use kgrl_vision::pipeline::PosePipeline;
use kgrl_vision::render::{RenderSettings, SyntheticCamera};
use kgrl_vision::VisionError;
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use opencv::core::{Mat, Scalar, CV_8UC3};

/// The analysis's RealSense-like camera (1280×720, with distortion).
fn camera() -> PinholeCamera {
    kgrl_vision::analysis::analysis_camera()
}

/// The model at `distance` along a ray through pixel `(u, v)`, tilted so the camera sees it at an angle.
fn scene_pose(cam: &PinholeCamera, u: f64, v: f64, distance: f64, yaw: f64, tilt: f64) -> Isometry3<f64> {
    let ray = Vector3::new((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0).normalize();
    let centre = ray * distance;
    // Model z towards the camera, then yaw about the model's z and a tilt about its x.
    let facing = look_at(Vector3::zeros(), -ray, Vector3::y()).rotation;
    let r = facing * UnitQuaternion::from_euler_angles(tilt, 0.0, yaw);
    // look_at's z points along −ray (out of the plate towards the camera).
    Isometry3::from_parts(centre.into(), r)
}

/// The markerless pipeline of `cam` in the camera frame (identity extrinsics).
fn pipeline(cam: &PinholeCamera, features: kgrl_vision::model::QuadFeatures) -> PosePipeline {
    PosePipeline::new(
        cam,
        0.0,
        QuadFeatureEstimator::new(features, EstimatorParams::default()),
        Isometry3::identity(),
    )
    .unwrap()
}

#[test]
fn poses_are_recovered_across_the_working_range() {
    let cam = camera();
    let model = TargetModel::pi_board_on_plate();
    let features = model.features.clone().unwrap();
    let features_points = features.points();
    let mut render = SyntheticCamera::new(cam.clone(), model, RenderSettings::default(), 7).unwrap();
    let mut pipe = pipeline(&cam, features);
    let cases = [
        (640.0, 360.0, 0.30, 0.2, 0.35),
        (400.0, 250.0, 0.45, -0.7, 0.5),
        (900.0, 480.0, 0.60, 2.4, -0.4),
        (700.0, 300.0, 0.75, -2.0, 0.3),
    ];
    for (u, v, d, yaw, tilt) in cases {
        let truth = scene_pose(&cam, u, v, d, yaw, tilt);
        let frame = render.render(&truth).unwrap();
        let est = pipe.process(&frame).unwrap_or_else(|e| panic!("case {d} m: {e}"));
        let dp = (est.pose.translation.vector - truth.translation.vector).norm();
        let dr = est.pose.rotation.angle_to(&truth.rotation).to_degrees();
        let k = pipe.new_camera_matrix();
        // Every measured corner (undistorted frame) is where the ideal pinhole camera with the
        // undistorter's new matrix sees the model corner: sub-pixel edges, no distortion left.
        for (i, (c, m)) in est.camera.corners.iter().zip(features_points.iter()).enumerate() {
            let q = truth * nalgebra::Point3::from(Vector3::from(*m));
            let u = k * q.coords;
            let err = ((c[0] - u.x / u.z).powi(2) + (c[1] - u.y / u.z).powi(2)).sqrt();
            // (The board's pale 1.6 mm cut edge beside its dark top shifts its corners by up to
            // ~0.7 px at grazing views: a systematic error the bias correction partly absorbs.)
            assert!(err < 1.0, "case {d} m, corner {i}: {err:.3} px from its true image");
        }
        println!(
            "d {d}: position error {:.3} mm, rotation {:.3}°, rms {:.3} px, {:.0} µs",
            dp * 1e3,
            dr,
            est.camera.rms_px,
            est.timings.total_us
        );
        assert!(dp < 1e-3, "case {d} m: position error {:.3} mm", dp * 1e3);
        assert!(dr < 0.5, "case {d} m: rotation error {dr:.3}°");
        assert!(est.camera.rms_px < 0.5);
    }
}

#[test]
fn bad_frames_give_no_estimate_with_a_reason() {
    let cam = camera();
    let model = TargetModel::pi_board_on_plate();
    let mut pipe = PosePipeline::new(
        &cam,
        0.0,
        QuadFeatureEstimator::new(model.features.unwrap(), EstimatorParams::default()),
        Isometry3::identity(),
    )
    .unwrap();
    let reason = |r: Result<_, VisionError>| match r {
        Err(VisionError::NoEstimate(why)) => why,
        other => panic!("expected NoEstimate, got {other:?}"),
    };
    assert!(reason(pipe.process(&Mat::default())).contains("empty"));
    let small = Mat::new_rows_cols_with_default(480, 640, CV_8UC3, Scalar::all(80.0)).unwrap();
    assert!(reason(pipe.process(&small)).contains("640×480"));
    let blank = Mat::new_rows_cols_with_default(720, 1280, CV_8UC3, Scalar::all(80.0)).unwrap();
    let r = reason(pipe.process(&blank));
    assert!(r.contains("plate"), "{r}");
}

#[test]
fn a_mesh_file_is_rendered_where_it_projects() {
    // A 10 cm cube from an OBJ file (mm), 0.5 m in front of the camera: its pixels differ from the
    // background inside its projected footprint and nowhere far outside it.
    let dir = tempfile::tempdir().unwrap();
    let obj = dir.path().join("cube.obj");
    let mut text = String::new();
    for k in 0..8 {
        let c = |b: usize| if k & b == 0 { -50.0 } else { 50.0 };
        text.push_str(&format!("v {} {} {}\n", c(1), c(2), c(4)));
    }
    for f in ["5 6 8 7", "1 3 4 2", "1 2 6 5", "3 7 8 4", "1 5 7 3", "2 4 8 6"] {
        text.push_str(&format!("f {f}\n"));
    }
    std::fs::write(&obj, text).unwrap();
    let spec = kgrl_vision::render::SyntheticSpec {
        model: obj.display().to_string(),
        mesh_scale: 0.001,
        position: [0.0, 0.0, 0.5],
        rpy_deg: [0.0, 0.0, 0.0],
        seed: 1,
        frames: Some(1),
        render: RenderSettings {
            noise_std: 0.0,
            gain_jitter: 0.0,
            gradient: 0.0,
            ..RenderSettings::default()
        },
    };
    let cam = camera();
    let mut source = kgrl_vision::render::SyntheticSource::new(
        &spec,
        cam.clone(),
        &Isometry3::identity(),
        std::path::Path::new("."),
    )
    .unwrap();
    use kgrl_vision::source::FrameSource;
    let frame = source.next_frame().unwrap().unwrap();
    assert!(source.next_frame().unwrap().is_none(), "frames = 1");
    let grey = {
        let mut g = Mat::default();
        opencv::imgproc::cvt_color_def(&frame.image, &mut g, opencv::imgproc::COLOR_BGR2GRAY).unwrap();
        g
    };
    use opencv::prelude::*;
    let px = |u: i32, v: i32| *grey.at_2d::<u8>(v, u).unwrap() as i32;
    let bg = px(20, 20);
    // The front face (z = 0.45 m) spans ±0.05·fx/0.45 ≈ ±101 px around the principal point.
    let (cu, cv) = (cam.cx.round() as i32, cam.cy.round() as i32);
    for (du, dv) in [(0, 0), (60, 40), (-60, -40), (80, -70)] {
        assert!((px(cu + du, cv + dv) - bg).abs() > 10, "({du}, {dv}) inside the cube looks like background");
    }
    for (du, dv) in [(200, 0), (0, 180), (-220, 150)] {
        assert!((px(cu + du, cv + dv) - bg).abs() <= 2, "({du}, {dv}) outside the cube is not background");
    }
}

#[test]
fn pose_jitter_scatters_the_estimates_by_its_std_per_camera_axis() {
    let cam = camera();
    let model = TargetModel::pi_board_on_plate();
    let features = model.features.clone().unwrap();
    let jitter = [0.3, 0.3, 0.9]; // mm: lateral, lateral, depth
    let settings = RenderSettings { pose_jitter_mm: jitter, ..RenderSettings::default() };
    let mut render = SyntheticCamera::new(cam.clone(), model, settings, 11).unwrap();
    let mut pipe = pipeline(&cam, features);
    let truth = scene_pose(&cam, 640.0, 360.0, 0.63, 0.3, 0.3);
    let n = 60;
    let errors: Vec<Vector3<f64>> = (0..n)
        .map(|_| {
            let est = pipe.process(&render.render(&truth).unwrap()).unwrap();
            (est.pose.translation.vector - truth.translation.vector) * 1e3
        })
        .collect();
    let mean = errors.iter().sum::<Vector3<f64>>() / n as f64;
    for axis in 0..3 {
        let var = errors.iter().map(|e| (e[axis] - mean[axis]).powi(2)).sum::<f64>() / (n - 1) as f64;
        let std = var.sqrt();
        // The std of 60 draws is within ±25 % of the true one with overwhelming probability;
        // the estimator itself adds only micrometres at this range.
        assert!(
            (std - jitter[axis]).abs() < 0.25 * jitter[axis],
            "axis {axis}: estimate std {std:.3} mm, jitter {} mm",
            jitter[axis]
        );
    }
    // The jitter is zero-mean: the estimates centre on what the estimator sees without it (its
    // own small systematic error at this view), within 4 standard errors per axis.
    let mut still =
        SyntheticCamera::new(cam.clone(), TargetModel::pi_board_on_plate(), RenderSettings::default(), 11)
            .unwrap();
    let reference: Vector3<f64> = (0..5)
        .map(|_| {
            (pipe.process(&still.render(&truth).unwrap()).unwrap().pose.translation.vector
                - truth.translation.vector)
                * 1e3
        })
        .sum::<Vector3<f64>>()
        / 5.0;
    for axis in 0..3 {
        let se = jitter[axis] / (n as f64).sqrt();
        assert!(
            (mean[axis] - reference[axis]).abs() < 4.0 * se,
            "axis {axis}: mean {:.3} mm vs {:.3} mm without jitter",
            mean[axis],
            reference[axis]
        );
    }
    // Bad settings are named.
    let bad = RenderSettings { pose_jitter_mm: [0.0, f64::NAN, 0.0], ..RenderSettings::default() };
    let err = SyntheticCamera::new(cam, TargetModel::pi_board_on_plate(), bad, 1).err().unwrap();
    assert!(err.to_string().contains("pose_jitter_mm"), "{err}");
}
