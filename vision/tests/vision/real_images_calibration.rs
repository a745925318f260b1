//! Intrinsic calibration on real camera images: OpenCV's own sample views of a 9×6 chessboard
//! with 25 mm squares (`left01.jpg` … `left14.jpg`, 640×480, from Debian's `opencv-doc`, which
//! `scripts/setup.sh` installs; `KGRL_OPENCV_SAMPLES` from `scripts/env.sh` points at them), and
//! OpenCV's calibration of them (`left_intrinsics.yml`: 13 views, `fx = fy`, RMS 0.39 px, the
//! views' board poses).

use std::path::PathBuf;

use kgrl_vision::board::BoardSpec;
use kgrl_vision::calibration::load_calibration;
use kgrl_vision::intrinsics::{calibrate_images, images_in, CalibrationOptions};
use nalgebra::{Rotation3, Vector3};
use opencv::core::{FileStorage, FileStorage_READ};
use opencv::prelude::*;

use crate::common::opencv_samples as samples;

fn left_images() -> Vec<PathBuf> {
    let dir = samples();
    let all = images_in(&dir).unwrap();
    let left: Vec<PathBuf> = all
        .into_iter()
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy().to_string();
            n.starts_with("left") && n[4..].trim_end_matches(".jpg").parse::<u32>().is_ok()
        })
        .collect();
    assert_eq!(left.len(), 13, "left01–09 and left11–14: {left:?}");
    left
}

/// OpenCV's RMS reprojection error from `left_intrinsics.yml` (0.39 px).
fn opencv_rms() -> f64 {
    let fs = FileStorage::new(samples().join("left_intrinsics.yml"), FileStorage_READ, "").unwrap();
    fs.get("avg_reprojection_error").unwrap().real().unwrap()
}

/// OpenCV's per-view board poses `[rx ry rz tx ty tz]` (m) from `left_intrinsics.yml`.
fn opencv_extrinsics() -> Vec<[f64; 6]> {
    let fs = FileStorage::new(samples().join("left_intrinsics.yml"), FileStorage_READ, "").unwrap();
    let m = fs.get("extrinsic_parameters").unwrap().mat().unwrap();
    (0..m.rows()).map(|r| std::array::from_fn(|c| *m.at_2d::<f64>(r, c as i32).unwrap())).collect()
}

#[test]
fn opencvs_sample_views_calibrate_to_opencvs_own_result() {
    let reference = load_calibration(&samples().join("left_intrinsics.yml")).expect("OpenCV's file loads");
    let r = reference.camera;
    let pattern: BoardSpec = "chessboard:9x6:0.025".parse().unwrap();
    // OpenCV's sample settings: fx = fy, every view kept.
    let opts = CalibrationOptions { fix_aspect_ratio: true, outlier_factor: 10.0, ..Default::default() };
    let c = calibrate_images(&left_images(), &pattern, &opts, |_| {}).unwrap();
    assert_eq!(c.image_size, (640, 480));
    assert_eq!(c.used(), 13, "{:?}", c.views);
    for (name, ours, theirs) in
        [("fx", c.fx, r.fx), ("fy", c.fy, r.fy), ("cx", c.cx, r.cx), ("cy", c.cy, r.cy)]
    {
        let rel = (ours - theirs).abs() / theirs;
        println!("{name}: {ours:.3} px against OpenCV's {theirs:.3} px ({:.4} %)", rel * 100.0);
        assert!(rel < 0.01, "{name} {ours} vs {theirs}");
    }
    let rms = opencv_rms();
    let sd = c.std_intrinsics;
    println!(
        "RMS {:.4} px against OpenCV's {rms:.4} px; standard deviations fy {:.3}, cx {:.3}, cy {:.3} px",
        c.rms_px, sd[1], sd[2], sd[3]
    );
    assert!((c.rms_px - rms).abs() < 0.1, "RMS {} vs {rms}", c.rms_px);
    // With fx = fy held, OpenCV estimates fy and reports no deviation of its own for fx.
    assert_eq!(sd[0], 0.0, "{sd:?}");
    assert!(sd[1..4].iter().all(|s| s.is_finite() && *s > 0.0 && *s < 5.0), "{sd:?}");
    // Every view's board pose against OpenCV's: translation within 2 mm, rotation within 0.2°.
    let theirs = opencv_extrinsics();
    assert_eq!(theirs.len(), 13);
    let (mut worst_t, mut worst_r) = (0.0f64, 0.0f64);
    for (v, t) in c.views.iter().zip(&theirs) {
        let p = v.board_pose.expect("a pose for each view used");
        let dt = (Vector3::new(p[3], p[4], p[5]) - Vector3::new(t[3], t[4], t[5])).norm();
        let (ra, rb) =
            (Rotation3::new(Vector3::new(p[0], p[1], p[2])), Rotation3::new(Vector3::new(t[0], t[1], t[2])));
        let dr = ra.angle_to(&rb).to_degrees();
        assert!(
            dt < 2e-3 && dr < 0.2,
            "{}: {:.2} mm, {dr:.3}° from OpenCV's pose",
            v.image.display(),
            dt * 1e3
        );
        (worst_t, worst_r) = (worst_t.max(dt), worst_r.max(dr));
    }
    println!("board poses: at most {:.3} mm and {worst_r:.4}° from OpenCV's", worst_t * 1e3);
}

#[test]
fn by_default_the_sample_sets_outlier_view_is_refused_by_name_and_the_rest_agree() {
    let reference = load_calibration(&samples().join("left_intrinsics.yml")).unwrap().camera;
    let pattern: BoardSpec = "chessboard:9x6:0.025".parse().unwrap();
    let c = calibrate_images(&left_images(), &pattern, &CalibrationOptions::default(), |_| {}).unwrap();
    // left02.jpg's corners reproject at 1.18 px in OpenCV's own run, six times the others'.
    let refused: Vec<_> = c.views.iter().filter(|v| v.refused.is_some()).collect();
    assert_eq!(refused.len(), 1, "{:?}", c.views);
    assert!(refused[0].image.ends_with("left02.jpg"), "{:?}", refused[0]);
    assert!(
        refused[0].refused.as_deref().unwrap().starts_with("outlier: reprojection error"),
        "{:?}",
        refused[0]
    );
    assert!(c.rms_px < 0.3, "without it the RMS falls: {}", c.rms_px);
    for (ours, theirs) in
        [(c.fx, reference.fx), (c.fy, reference.fy), (c.cx, reference.cx), (c.cy, reference.cy)]
    {
        assert!((ours - theirs).abs() / theirs < 0.01, "{ours} vs {theirs}");
    }
    // Written and read back, in both formats.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("left.yaml");
    let ros = c.save(&out, Some("left")).unwrap();
    for path in [&out, &ros] {
        let back = load_calibration(path).unwrap();
        assert!(
            (back.camera.fx - c.fx).abs() < 1e-9 && (back.camera.cy - c.cy).abs() < 1e-9,
            "{}",
            path.display()
        );
        assert_eq!(back.camera.size, (640, 480));
    }
    let text = std::fs::read_to_string(&out).unwrap();
    for key in
        ["camera_matrix", "distortion_coefficients", "avg_reprojection_error", "image_width", "image_height"]
    {
        assert!(text.contains(key), "{key} missing from\n{text}");
    }
}

#[test]
fn bad_calibration_inputs_are_named() {
    let pattern: BoardSpec = "chessboard:9x6:0.025".parse().unwrap();
    let empty = tempfile::tempdir().unwrap();
    assert!(images_in(empty.path()).unwrap_err().to_string().contains("no image files"));
    // A board of the wrong size is found in none of the views: too few, each refusal named.
    let wrong: BoardSpec = "chessboard:7x5:0.025".parse().unwrap();
    let images = left_images();
    let err = calibrate_images(&images[..6], &wrong, &CalibrationOptions::default(), |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("only 0 of 6 images show the board") && err.contains("no 7×5 chessboard found"),
        "{err}"
    );
    // Images of two sizes.
    let dir = tempfile::tempdir().unwrap();
    let small = dir.path().join("small.png");
    let img = opencv::imgcodecs::imread(&images[0], opencv::imgcodecs::IMREAD_GRAYSCALE).unwrap();
    let mut half = opencv::core::Mat::default();
    opencv::imgproc::resize(
        &img,
        &mut half,
        opencv::core::Size::new(320, 240),
        0.0,
        0.0,
        opencv::imgproc::INTER_AREA,
    )
    .unwrap();
    opencv::imgcodecs::imwrite(&small, &half, &opencv::core::Vector::new()).unwrap();
    let mixed = vec![images[0].clone(), small];
    let err =
        calibrate_images(&mixed, &pattern, &CalibrationOptions::default(), |_| {}).unwrap_err().to_string();
    assert!(err.contains("320×240") && err.contains("640×480") && err.contains("one size"), "{err}");
}

/// `vision calibrate` end to end: the three files written (the OpenCV calibration loads), every
/// view listed, and a bad pattern refused by name before anything is read.
#[test]
fn the_cli_writes_the_calibration_the_ros_file_and_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cams/left.yaml");
    let run = |pattern: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_vision"))
            .args(["calibrate", "--pattern", pattern, "--out"])
            .arg(&out)
            .arg("--images")
            .args(left_images())
            .output()
            .unwrap()
    };
    let ok = run("chessboard:9x6:0.025");
    let stdout = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success(), "{stdout}{}", String::from_utf8_lossy(&ok.stderr));
    assert!(stdout.contains("12 of 13 views") && stdout.contains("left02.jpg: outlier"), "{stdout}");
    let back = load_calibration(&out).unwrap();
    assert_eq!(back.camera.size, (640, 480));
    assert!(load_calibration(&dir.path().join("cams/left.camera_info.yaml")).is_ok());
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("cams/left.report.json")).unwrap()).unwrap();
    assert_eq!(report["views"].as_array().map(Vec::len), Some(13));
    assert_eq!(report["pattern"], "chessboard:9x6:0.025");
    let bad = run("chessboard:9x6");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr)
        .contains("--pattern: board `chessboard:9x6`: wrong number of fields"));
}
