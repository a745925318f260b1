//! Calibration files: hand-written fixtures in each format, round trips through the writers, and
//! bad files refused with the problem named.

use std::path::{Path, PathBuf};

use kgrl_vision::calibration::{
    isometry_from_matrix, load_calibration, load_extrinsics, save_opencv, save_ros_camera_info,
    CameraCalibration,
};
use kgrl_vision::camera::PinholeCamera;
use nalgebra::{Isometry3, Matrix4, Point3, Vector3};

fn data(name: &str) -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .join("tests/data")
        .join(name)
}

fn calibration(distortion: Vec<f64>, extrinsics: bool) -> CameraCalibration {
    CameraCalibration {
        camera: PinholeCamera {
            fx: 612.345_678_901_234_5,
            fy: 613.987_654_321_098_7,
            cx: 318.765_432_1,
            cy: 242.123_456_789,
            distortion,
            size: (1280, 720),
        },
        robot_from_camera: extrinsics.then(|| {
            Isometry3::new(Vector3::new(0.412_345, -0.123_456, 0.987_654), Vector3::new(0.3, -1.1, 2.2))
        }),
        name: Some("wrist cam".into()),
    }
}

fn assert_same_transform(a: &Isometry3<f64>, b: &Isometry3<f64>) {
    let err = (a.to_homogeneous() - b.to_homogeneous()).abs().max();
    assert!(err < 1e-12, "transforms differ by {err}");
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn err_of(path: &Path) -> String {
    load_calibration(path).expect_err("the file must be refused").to_string()
}

#[test]
fn opencv_sample_yaml_fixture_loads() {
    let c = load_calibration(&data("opencv_calibration.yml")).unwrap();
    let cam = &c.camera;
    assert_eq!((cam.fx, cam.fy), (9.123_456_789_012_345e2, 9.187_654_321_098_765e2));
    assert_eq!((cam.cx, cam.cy), (6.401_234_567_890_124e2, 3.619_876_543_210_988e2));
    assert_eq!(
        cam.distortion,
        vec![
            -2.663_726_090_966_068e-1,
            8.858_889_892_230_465e-2,
            1.783_194_704_285_296_4e-3,
            -2.812_210_044_111_547e-4,
            -1.383_915_308_087_848_6e-2
        ]
    );
    assert_eq!(cam.size, (1280, 720));
    assert_eq!(c.robot_from_camera, None);
    assert_eq!(c.name, None);
}

#[test]
fn opencv_xml_fixture_loads_with_extrinsics() {
    let c = load_calibration(&data("opencv_calibration.xml")).unwrap();
    let cam = &c.camera;
    assert_eq!((cam.fx, cam.fy, cam.cx, cam.cy), (615.25, 616.5, 319.75, 241.25));
    assert_eq!(cam.distortion, vec![0.125, -0.25, 1e-3, -2e-3, 0.05, 0.15, -0.125, 0.025]);
    assert_eq!(cam.size, (640, 480));
    assert_eq!(c.name.as_deref(), Some("wrist_cam"));
    // Camera 1.2 m above the base at x = 0.5, looking straight down (camera z = robot −z).
    let t = c.robot_from_camera.expect("robot_T_camera");
    let p = t * Point3::new(0.1, 0.2, 1.2);
    assert!((p - Point3::new(0.6, -0.2, 0.0)).norm() < 1e-12, "{p}");
}

#[test]
fn ros_camera_info_fixture_loads() {
    let c = load_calibration(&data("ros_camera_info.yaml")).unwrap();
    let cam = &c.camera;
    assert_eq!((cam.fx, cam.fy, cam.cx, cam.cy), (612.34567, 613.98765, 318.76543, 242.12345));
    assert_eq!(cam.distortion, vec![0.101234, -0.212345, 0.000123, -0.000456, 0.0]);
    assert_eq!(cam.size, (640, 480));
    assert_eq!(c.name.as_deref(), Some("narrow_stereo"));
    assert_eq!(c.robot_from_camera, None);
}

#[test]
fn extrinsics_fixture_maps_camera_points_into_the_robot_frame() {
    let t = load_extrinsics(&data("robot_T_camera.yaml")).unwrap();
    // Looking along robot +x from (−0.1, 0, 0.8): 2 m ahead and 0.5 m to the right of the image
    // centre is robot (1.9, −0.5, 0.8); 0.3 m down in the image is 0.3 m lower.
    let p = t * Point3::new(0.5, 0.3, 2.0);
    assert!((p - Point3::new(1.9, -0.5, 0.5)).norm() < 1e-12, "{p}");
    // A calibration file's robot_T_camera reads the same through load_extrinsics.
    let xml = load_extrinsics(&data("opencv_calibration.xml")).unwrap();
    assert_same_transform(
        &xml,
        &load_calibration(&data("opencv_calibration.xml")).unwrap().robot_from_camera.unwrap(),
    );
    // A file without the key is refused by name.
    let e = load_extrinsics(&data("opencv_calibration.yml")).unwrap_err().to_string();
    assert!(e.contains("opencv_calibration.yml") && e.contains("missing key `robot_T_camera`"), "{e}");
}

#[test]
fn opencv_yaml_round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let original =
        calibration(vec![-0.266_372_609_096_606_8, 0.088_588_898_922_304_65, 1.7e-3, -2.8e-4, 0.1], true);
    for name in ["calib.yaml", "calib.yml"] {
        let p = dir.path().join(name);
        save_opencv(&p, &original).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.starts_with("%YAML") && text.contains("!!opencv-matrix"), "{text}");
        let back = load_calibration(&p).unwrap();
        assert_eq!(back.camera, original.camera);
        assert_eq!(back.name, original.name);
        assert_same_transform(&back.robot_from_camera.unwrap(), &original.robot_from_camera.unwrap());
    }
}

#[test]
fn opencv_xml_round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("calib.xml");
    for (distortion, extrinsics) in [
        (vec![0.1, -0.2, 1e-3, -2e-3, 0.05, 0.15, -0.125, 0.025], false),
        ((1..=14).map(|i| i as f64 * 1.234_567_890_123e-3).collect(), true),
        (vec![0.1, -0.2, 1e-3, -2e-3], true),
    ] {
        let original = calibration(distortion, extrinsics);
        save_opencv(&p, &original).unwrap();
        assert!(std::fs::read_to_string(&p).unwrap().contains("<opencv_storage>"));
        let back = load_calibration(&p).unwrap();
        assert_eq!(back.camera, original.camera);
        assert_eq!(back.name, original.name);
        match (&back.robot_from_camera, &original.robot_from_camera) {
            (Some(a), Some(b)) => assert_same_transform(a, b),
            (None, None) => {}
            other => panic!("extrinsics lost or invented: {other:?}"),
        }
    }
}

#[test]
fn ros_round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("camera_info.yaml");
    for (distortion, model) in [
        (vec![0.101_234_567_890_1, -0.212_345, 1.23e-4, -4.56e-4, 0.01], "plumb_bob"),
        (vec![0.1, -0.2, 1e-3, -2e-3, 0.05, 0.15, -0.125, 0.025], "rational_polynomial"),
    ] {
        let original = calibration(distortion, false);
        save_ros_camera_info(&p, &original).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        // What ROS tools read: the model, identity R and P = [K | 0].
        let v: serde_yaml::Value = serde_yaml::from_str(&text).unwrap();
        assert_eq!(v["distortion_model"].as_str(), Some(model));
        assert_eq!(v["camera_name"].as_str(), Some("wrist cam"));
        let nums = |key: &str| -> Vec<f64> {
            v[key]["data"].as_sequence().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
        };
        assert_eq!(nums("rectification_matrix"), vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let c = &original.camera;
        assert_eq!(
            nums("projection_matrix"),
            vec![c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        );
        assert_eq!(
            (v["projection_matrix"]["rows"].as_u64(), v["projection_matrix"]["cols"].as_u64()),
            (Some(3), Some(4))
        );
        let back = load_calibration(&p).unwrap();
        assert_eq!(back.camera, original.camera);
        assert_eq!(back.name, original.name);
    }
    // 12 coefficients have no ROS model.
    let e = save_ros_camera_info(&p, &calibration(vec![0.0; 12], false)).unwrap_err().to_string();
    assert!(e.contains("12 distortion coefficients"), "{e}");
}

#[test]
fn round_trips_between_formats() {
    let dir = tempfile::tempdir().unwrap();
    // ROS fixture → OpenCV YAML → ROS → same numbers.
    let ros = load_calibration(&data("ros_camera_info.yaml")).unwrap();
    let cv = dir.path().join("from_ros.yml");
    save_opencv(&cv, &ros).unwrap();
    let via_cv = load_calibration(&cv).unwrap();
    assert_eq!(via_cv, ros);
    let back = dir.path().join("back.yaml");
    save_ros_camera_info(&back, &via_cv).unwrap();
    assert_eq!(load_calibration(&back).unwrap(), ros);
    // OpenCV XML fixture → ROS → OpenCV XML: the camera survives, the extrinsics need their own
    // file (ROS camera_info has none).
    let xml = load_calibration(&data("opencv_calibration.xml")).unwrap();
    let ros_path = dir.path().join("from_xml.yaml");
    save_ros_camera_info(&ros_path, &xml).unwrap();
    let via_ros = load_calibration(&ros_path).unwrap();
    assert_eq!(via_ros.camera, xml.camera);
    assert_eq!(via_ros.robot_from_camera, None);
    let xml_back = dir.path().join("back.xml");
    save_opencv(&xml_back, &CameraCalibration { robot_from_camera: xml.robot_from_camera, ..via_ros })
        .unwrap();
    assert_eq!(load_calibration(&xml_back).unwrap().camera, xml.camera);
}

const CV_HEADER: &str = "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n";

fn cv_matrix(key: &str, rows: usize, cols: usize, data: &str) -> String {
    format!("{key}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {data} ]\n")
}

const K: &str = "500., 0., 320., 0., 500., 240., 0., 0., 1.";
const D: &str = "0.1, -0.05, 0., 0., 0.";

fn ros_file(k: &str, model: &str, d_rows: usize, d_cols: usize, d: &str) -> String {
    format!(
        "image_width: 640\nimage_height: 480\ncamera_name: cam\ncamera_matrix:\n  rows: 3\n  cols: 3\n  \
         data: [{k}]\ndistortion_model: {model}\ndistortion_coefficients:\n  rows: {d_rows}\n  \
         cols: {d_cols}\n  data: [{d}]\n"
    )
}

#[test]
fn bad_opencv_files_are_refused_with_the_problem_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The minimal good file loads (so the failures below are the edits').
    let good = write(
        d,
        "good.yml",
        &format!("{CV_HEADER}{}{}", cv_matrix("camera_matrix", 3, 3, K), cv_matrix("dist_coeffs", 1, 5, D)),
    );
    assert_eq!(load_calibration(&good).unwrap().camera.distortion, vec![0.1, -0.05, 0.0, 0.0, 0.0]);

    let cases: Vec<(&str, String, &[&str])> = vec![
        (
            "short_k.yml",
            format!(
                "{CV_HEADER}{}{}",
                cv_matrix("camera_matrix", 3, 3, "500., 0., 320., 0., 500., 240., 0., 0."),
                cv_matrix("dist_coeffs", 1, 5, D)
            ),
            &["camera_matrix", "3 × 3 = 9", "8 values"],
        ),
        (
            "k_shape.yml",
            format!(
                "{CV_HEADER}{}{}",
                cv_matrix("camera_matrix", 1, 9, K),
                cv_matrix("dist_coeffs", 1, 5, D)
            ),
            &["camera_matrix", "1×9", "expected 3×3"],
        ),
        (
            "k22.yml",
            format!(
                "{CV_HEADER}{}{}",
                cv_matrix("camera_matrix", 3, 3, "500., 0., 320., 0., 500., 240., 0., 0., 2."),
                cv_matrix("dist_coeffs", 1, 5, D)
            ),
            &["camera_matrix", "K[2][2]"],
        ),
        (
            "k10.yml",
            format!(
                "{CV_HEADER}{}{}",
                cv_matrix("camera_matrix", 3, 3, "500., 0., 320., 3., 500., 240., 0., 0., 1."),
                cv_matrix("dist_coeffs", 1, 5, D)
            ),
            &["camera_matrix", "K[1][0]", "must be 0"],
        ),
        (
            "no_height.yml",
            format!(
                "%YAML:1.0\n---\nimage_width: 640\n{}{}",
                cv_matrix("camera_matrix", 3, 3, K),
                cv_matrix("dist_coeffs", 1, 5, D)
            ),
            &["missing key `image_height`"],
        ),
        (
            "no_dist.yml",
            format!("{CV_HEADER}{}", cv_matrix("camera_matrix", 3, 3, K)),
            &["missing key", "distortion_coefficients", "dist_coeffs"],
        ),
        (
            "three_dist.yml",
            format!(
                "{CV_HEADER}{}{}",
                cv_matrix("camera_matrix", 3, 3, K),
                cv_matrix("dist_coeffs", 3, 1, "0.1, 0.2, 0.3")
            ),
            &["dist_coeffs", "3 distortion coefficients"],
        ),
        (
            "dist_2d.yml",
            format!(
                "{CV_HEADER}{}{}",
                cv_matrix("camera_matrix", 3, 3, K),
                cv_matrix("dist_coeffs", 2, 2, "0.1, 0.2, 0.3, 0.4")
            ),
            &["dist_coeffs", "2×2"],
        ),
        (
            "nan.yml",
            format!(
                "{CV_HEADER}{}{}",
                cv_matrix("camera_matrix", 3, 3, "500., 0., .nan, 0., 500., 240., 0., 0., 1."),
                cv_matrix("dist_coeffs", 1, 5, D)
            ),
            &["camera_matrix", "non-finite", "element 2"],
        ),
        (
            "zero_width.yml",
            format!(
                "%YAML:1.0\n---\nimage_width: 0\nimage_height: 480\n{}{}",
                cv_matrix("camera_matrix", 3, 3, K),
                cv_matrix("dist_coeffs", 1, 5, D)
            ),
            &["image_width", "positive"],
        ),
        (
            "scaled_rotation.yml",
            format!(
                "{CV_HEADER}{}{}{}",
                cv_matrix("camera_matrix", 3, 3, K),
                cv_matrix("dist_coeffs", 1, 5, D),
                cv_matrix(
                    "robot_T_camera",
                    4,
                    4,
                    "2., 0., 0., 0.1, 0., 2., 0., 0., 0., 0., 2., 0.5, 0., 0., 0., 1."
                )
            ),
            &["robot_T_camera", "not rigid", "orthonormal"],
        ),
        (
            "reflection.yml",
            format!(
                "{CV_HEADER}{}{}{}",
                cv_matrix("camera_matrix", 3, 3, K),
                cv_matrix("dist_coeffs", 1, 5, D),
                cv_matrix(
                    "robot_T_camera",
                    4,
                    4,
                    "1., 0., 0., 0., 0., 1., 0., 0., 0., 0., -1., 0., 0., 0., 0., 1."
                )
            ),
            &["robot_T_camera", "det", "reflection"],
        ),
        (
            "projective.yml",
            format!(
                "{CV_HEADER}{}{}{}",
                cv_matrix("camera_matrix", 3, 3, K),
                cv_matrix("dist_coeffs", 1, 5, D),
                cv_matrix(
                    "robot_T_camera",
                    4,
                    4,
                    "1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0.5, 1."
                )
            ),
            &["robot_T_camera", "last row"],
        ),
        (
            "t_3x4.yml",
            format!(
                "{CV_HEADER}{}{}{}",
                cv_matrix("camera_matrix", 3, 3, K),
                cv_matrix("dist_coeffs", 1, 5, D),
                cv_matrix("robot_T_camera", 3, 4, "1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0.")
            ),
            &["robot_T_camera", "3×4", "4×4"],
        ),
    ];
    for (name, text, needles) in cases {
        let e = err_of(&write(d, name, &text));
        assert!(e.contains(name), "{name}: the error does not name the file: {e}");
        for n in needles {
            assert!(e.contains(n), "{name}: expected `{n}` in: {e}");
        }
    }
    // XML with a bad matrix length is caught the same way.
    let xml = std::fs::read_to_string(data("opencv_calibration.xml"))
        .unwrap()
        .replace("<rows>1</rows>", "<rows>2</rows>");
    let e = err_of(&write(d, "bad.xml", &xml));
    assert!(e.contains("bad.xml") && e.contains("dist_coeffs") && e.contains("2 × 8 = 16"), "{e}");
    // Extension, missing file, unparsable text.
    assert!(err_of(&write(d, "calib.json", "{}")).contains("unknown calibration file extension `json`"));
    assert!(err_of(&d.join("absent.yml")).contains("does not exist"));
    let e = err_of(&write(d, "garbage.yml", "%YAML:1.0\n---\ncamera_matrix: [ 1, 2\n  : :\n"));
    assert!(e.contains("garbage.yml"), "{e}");
    // load_extrinsics checks rigidity too.
    let e = load_extrinsics(&write(
        d,
        "t_only.yml",
        &format!(
            "%YAML:1.0\n---\n{}",
            cv_matrix(
                "robot_T_camera",
                4,
                4,
                "1., 0.1, 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1."
            )
        ),
    ))
    .unwrap_err()
    .to_string();
    assert!(e.contains("t_only.yml") && e.contains("orthonormal"), "{e}");
}

#[test]
fn bad_ros_files_are_refused_with_the_problem_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = write(d, "good.yaml", &ros_file(K, "plumb_bob", 1, 5, D));
    assert_eq!(load_calibration(&good).unwrap().camera.fx, 500.0);

    let cases: Vec<(&str, String, &[&str])> = vec![
        (
            "fisheye.yaml",
            ros_file(K, "equidistant", 1, 4, "0.1, 0.01, 0., 0."),
            &["distortion_model", "equidistant", "fisheye"],
        ),
        (
            "unknown_model.yaml",
            ros_file(K, "kannala_brandt", 1, 4, "0.1, 0.01, 0., 0."),
            &["distortion_model", "kannala_brandt"],
        ),
        (
            "short_d.yaml",
            ros_file(K, "plumb_bob", 1, 5, "0.1, -0.05, 0., 0."),
            &["distortion_coefficients", "1 × 5 = 5", "4 values"],
        ),
        (
            "rational_5.yaml",
            ros_file(K, "rational_polynomial", 1, 5, D),
            &["distortion_coefficients", "rational_polynomial", "1×8"],
        ),
        (
            "short_k.yaml",
            ros_file("500., 0., 320., 0., 500., 240., 0., 0.", "plumb_bob", 1, 5, D),
            &["camera_matrix", "3 × 3 = 9", "8 values"],
        ),
        (
            "nan.yaml",
            ros_file("500., 0., 320., 0., .nan, 240., 0., 0., 1.", "plumb_bob", 1, 5, D),
            &["camera_matrix", "non-finite", "NaN"],
        ),
        (
            "inf_d.yaml",
            ros_file(K, "plumb_bob", 1, 5, "0.1, .inf, 0., 0., 0."),
            &["distortion_coefficients", "non-finite"],
        ),
        (
            "skew.yaml",
            ros_file("500., 2., 320., 0., 500., 240., 0., 0., 1.", "plumb_bob", 1, 5, D),
            &["camera_matrix", "skew"],
        ),
        (
            "no_k.yaml",
            ros_file(K, "plumb_bob", 1, 5, D).replace("camera_matrix", "camera_matrx"),
            &["camera_matrix", "missing"],
        ),
        (
            "no_model.yaml",
            ros_file(K, "plumb_bob", 1, 5, D).replace("distortion_model: plumb_bob\n", ""),
            &["distortion_model", "missing"],
        ),
        (
            "bad_p.yaml",
            format!(
                "{}projection_matrix:\n  rows: 3\n  cols: 4\n  data: [1., 0., 0.]\n",
                ros_file(K, "plumb_bob", 1, 5, D)
            ),
            &["projection_matrix", "3 × 4 = 12", "3 values"],
        ),
        (
            "negative_height.yaml",
            ros_file(K, "plumb_bob", 1, 5, D).replace("image_height: 480", "image_height: -480"),
            &["image_height", "positive"],
        ),
    ];
    for (name, text, needles) in cases {
        let e = err_of(&write(d, name, &text));
        assert!(e.contains(name), "{name}: the error does not name the file: {e}");
        for n in needles {
            assert!(e.contains(n), "{name}: expected `{n}` in: {e}");
        }
    }
    // A camera_info with a `%YAML` header goes to the OpenCV reader: it still loads, and a
    // fisheye model still does not pass as pinhole distortion.
    let header = "%YAML:1.0\n---\n";
    let fixture = std::fs::read_to_string(data("ros_camera_info.yaml")).unwrap();
    let p = write(d, "headed.yaml", &format!("{header}{fixture}"));
    assert_eq!(load_calibration(&p).unwrap(), load_calibration(&data("ros_camera_info.yaml")).unwrap());
    let fisheye = ros_file(K, "equidistant", 1, 4, "0.1, 0.01, 0., 0.");
    let e = err_of(&write(d, "headed_fisheye.yaml", &format!("{header}{fisheye}")));
    assert!(e.contains("headed_fisheye.yaml") && e.contains("equidistant"), "{e}");
}

#[test]
fn isometry_from_matrix_accepts_rigid_and_names_the_rest() {
    let t = Isometry3::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(-0.4, 0.2, 1.5));
    assert_same_transform(&isometry_from_matrix(&t.to_homogeneous()).unwrap(), &t);
    // Within tolerance: a rotation rounded to 9 digits (as hand-edited files have them).
    let rounded = t.to_homogeneous().map(|x| (x * 1e9).round() / 1e9);
    assert!((isometry_from_matrix(&rounded).unwrap().to_homogeneous() - rounded).abs().max() < 1e-8);
    let mut shear = Matrix4::identity();
    shear[(0, 1)] = 1e-3;
    let e = isometry_from_matrix(&shear).unwrap_err().to_string();
    assert!(e.contains("orthonormal"), "{e}");
}
