//! The whole pipeline with an ONNX detector in front of the markerless estimator, built from a
//! `vision.toml` the way the service builds it: synthetic frame → undistortion → YOLO (v8 layout,
//! letterboxed) → search inside the detected box → pose.

use kgrl_vision::analysis::{analysis_camera, analysis_pose, analysis_robot_from_camera, AnalysisConfig};
use kgrl_vision::config::VisionConfig;
use kgrl_vision::model::TargetModel;
use kgrl_vision::render::{RenderSettings, SyntheticCamera};
use kgrl_vision::service::build_pipeline;
use kgrl_vision::VisionError;

use crate::common;
use common::{models, root};

#[test]
fn a_detector_box_guides_the_estimator_to_the_same_pose() {
    let dir = models();
    std::fs::write(dir.path().join("cam.yaml"), "").unwrap();
    let toml = format!(
        r#"
[[camera]]
id = "cam0"
calibration = "cam.yaml"
source = {{ kind = "images", path = "frames" }}
[[camera.object]]
id = "board"
detector = {{ model = "{}", classes = ["plate", "other"], class = "plate" }}
"#,
        dir.path().join("bright_v8.onnx").display()
    );
    std::fs::write(dir.path().join("vision.toml"), toml).unwrap();
    let cfg = VisionConfig::load(&dir.path().join("vision.toml")).unwrap();
    let object = &cfg.cameras[0].objects[0];

    let cam = analysis_camera();
    let robot_from_camera = analysis_robot_from_camera();
    let mut with_detector = build_pipeline(&cam, 0.0, robot_from_camera, object).unwrap();
    let mut plain = object.clone();
    plain.detector = None;
    let mut without = build_pipeline(&cam, 0.0, robot_from_camera, &plain).unwrap();

    let model = TargetModel::pi_board_on_plate();
    let mut render = SyntheticCamera::new(cam.clone(), model, RenderSettings::default(), 5).unwrap();
    let config = AnalysisConfig::default();
    for i in [0, 4, 9] {
        let truth = robot_from_camera * analysis_pose(&config, &cam, i);
        let frame = render.render(&analysis_pose(&config, &cam, i)).unwrap();
        let a = with_detector.process(&frame).unwrap();
        let b = without.process(&frame).unwrap();
        let err = (a.pose.translation.vector - truth.translation.vector).norm();
        assert!(err < 1e-3, "position {i}: {:.3} mm with the detector", err * 1e3);
        // The box only narrows the search: same corners, same pose.
        let d = (a.pose.translation.vector - b.pose.translation.vector).norm();
        assert!(d < 1e-6, "position {i}: detector changed the pose by {d} m");
        assert!(a.timings.detect_us > 0.0 && b.timings.detect_us < a.timings.detect_us);
    }
    // A frame where the detector finds nothing: a named no-estimate.
    let dark = opencv::core::Mat::new_rows_cols_with_default(
        720,
        1280,
        opencv::core::CV_8UC3,
        opencv::core::Scalar::all(20.0),
    )
    .unwrap();
    match with_detector.process(&dark) {
        Err(VisionError::NoEstimate(why)) => assert!(why.contains("detector found no object"), "{why}"),
        other => panic!("expected NoEstimate, got {other:?}"),
    }
}

#[test]
fn bad_vision_configs_are_refused_with_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let load = |text: &str| {
        std::fs::write(dir.path().join("v.toml"), text).unwrap();
        VisionConfig::load(&dir.path().join("v.toml")).unwrap_err().to_string()
    };
    let cam = |extra: &str, object: &str| {
        format!(
            "[[camera]]\nid = \"cam0\"\ncalibration = \"c.yaml\"\n{extra}source = {{ kind = \"images\", path = \"f\" }}\n{object}"
        )
    };
    let obj = "[[camera.object]]\nid = \"board\"\n";
    assert!(load("").contains("camera"));
    assert!(load(&cam("rate_hz = 0.0\n", obj)).contains("rate_hz must be > 0"));
    assert!(load(&cam("", "")).contains("no [[camera.object]]"));
    assert!(load(&cam("", "[[camera.object]]\nid = \"b/x\"\n")).contains("object id `b/x`"));
    assert!(load(&cam("", "[[camera.object]]\nid = \"board\"\nwindow = 1\n")).contains("window must be ≥ 2"));
    assert!(load(&cam("colour = 1\n", obj)).contains("unknown field"));
    let det = "[[camera.object]]\nid = \"board\"\ndetector = { model = \"m.onnx\", classes = [\"a\"], class = \"plate\" }\n";
    assert!(load(&cam("", det)).contains("detector class `plate` is not in its classes"));
    // Typos inside the flattened tables are refused by name, not passed over.
    let typo = "[[camera.object]]\nid = \"board\"\ndetector = { model = \"m.onnx\", classes = [\"plate\"], class = \"plate\", conf_treshold = 0.5 }\n";
    let e = load(&cam("", typo));
    assert!(e.contains("unknown field") && e.contains("conf_treshold"), "{e}");
    let synthetic = |key: &str| {
        format!(
            "[[camera]]\nid = \"cam0\"\ncalibration = \"c.yaml\"\nsource = {{ kind = \"synthetic\", model = \"pi_board\", {key} = [0.5, 0.1, 0.0] }}\n{obj}"
        )
    };
    let e = load(&synthetic("postion"));
    assert!(e.contains("postion"), "{e}");
    // Printed boards: a spec that does not parse, two pose stages, a board on the synthetic camera.
    let e = load(&cam("", "[[camera.object]]\nid = \"board\"\nboard = \"chessboard:9x6\"\n"));
    assert!(e.contains("board `chessboard:9x6`: wrong number of fields"), "{e}");
    let both = "[[camera.object]]\nid = \"board\"\nboard = \"chessboard:9x6:0.025\"\nkeypoints = { model = \"k.onnx\", output = \"heatmaps\", model_points = [[0.0, 0.0, 0.0]] }\n";
    let e = load(&cam("", both));
    assert!(e.contains("two pose stages"), "{e}");
    let on_synthetic = "[[camera]]\nid = \"cam0\"\ncalibration = \"c.yaml\"\nsource = { kind = \"synthetic\", model = \"pi_board\", position = [0.5, 0.1, 0.0] }\n[[camera.object]]\nid = \"board\"\nboard = \"chessboard:9x6:0.025\"\n";
    let e = load(on_synthetic);
    assert!(e.contains("renders a model, not a printed board"), "{e}");
    let e = load(&cam("", "[[camera.object]]\nid = \"board\"\nboard = \"chessboard:9x6:0.025\"\nboard_estimator = { min_pionts = 4 }\n"));
    assert!(e.contains("min_pionts"), "{e}");
    let two = format!("{}{}", cam("", obj), cam("", obj));
    assert!(load(&two).contains("appears twice"));
    // A calibration without extrinsics is refused when the camera is opened.
    std::fs::write(dir.path().join("v.toml"), cam("", obj)).unwrap();
    let cfg = VisionConfig::load(&dir.path().join("v.toml")).unwrap();
    let calib = kgrl_vision::calibration::CameraCalibration {
        camera: analysis_camera(),
        robot_from_camera: None,
        name: None,
    };
    kgrl_vision::calibration::save_opencv(&dir.path().join("c.yaml"), &calib).unwrap();
    let e = cfg.cameras[0].load_calibration().unwrap_err().to_string();
    assert!(e.contains("no extrinsics"), "{e}");
}

#[test]
fn the_shipped_example_config_loads_and_sees_its_target() {
    let cfg = VisionConfig::load(&root().join("deploy/configs/vision.toml")).unwrap();
    let cam = &cfg.cameras[0];
    let (calib, robot_from_camera) = cam.load_calibration().unwrap();
    assert_eq!(calib.camera, analysis_camera());
    assert!(
        (robot_from_camera.to_homogeneous() - analysis_robot_from_camera().to_homogeneous()).norm() < 1e-12
    );
    let (mut source, paced) =
        kgrl_vision::service::open_camera_source(cam, &calib, &robot_from_camera).unwrap();
    assert!(paced);
    let mut pipe = build_pipeline(&calib.camera, cam.alpha, robot_from_camera, &cam.objects[0]).unwrap();
    let frame = source.next_frame().unwrap().unwrap();
    let est = pipe.process(&frame.image).unwrap();
    let err = (est.pose.translation.vector - nalgebra::Vector3::new(0.47, 0.10, 0.0)).norm();
    assert!(err < 1e-3, "{:.3} mm", err * 1e3);
}
