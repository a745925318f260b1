//! The ONNX YOLO detector for real: the constructed bright-region "detectors" of
//! scripts/make_onnx_models.py (bright_v8.onnx: [1, 4 + C, A], bright_v5.onnx: [1, A, 5 + C];
//! input [1, 3, 384, 640]) run through `ort`, letterboxing, decoding, NMS and the way back to
//! frame pixels checked against a rectangle drawn with OpenCV.

use std::path::Path;

use kgrl_vision::detector::{Detection, Detector};
use kgrl_vision::yolo::{OnnxYoloDetector, YoloConfig, YoloLayout};
use opencv::core::{Mat, Rect, Scalar, CV_32FC3, CV_8UC1, CV_8UC3};
use opencv::imgproc;

use crate::common;
use common::models;

fn config(dir: &Path, model: &str) -> YoloConfig {
    YoloConfig::new(dir.join(model), vec!["plate".into(), "other".into()])
}

/// A `width`×`height` frame of grey level 30 with a filled 255 rectangle; `rect` is
/// `[x_min, y_min, x_max, y_max]` in pixel edges (the last bright pixel is `x_max - 1`).
fn frame(typ: i32, width: i32, height: i32, rect: [i32; 4]) -> Mat {
    let mut img = Mat::new_rows_cols_with_default(height, width, typ, Scalar::all(30.0)).unwrap();
    let r = Rect::new(rect[0], rect[1], rect[2] - rect[0], rect[3] - rect[1]);
    imgproc::rectangle(&mut img, r, Scalar::all(255.0), imgproc::FILLED, imgproc::LINE_8, 0).unwrap();
    img
}

/// Exactly two detections: class 0 (anchor 0; anchors 1 and 2, shifted copies, suppressed) then
/// class 1 (anchor 3, the same box: class-aware NMS keeps it), both on `rect` within 3 px.
fn assert_rectangle_found(dets: &[Detection], rect: [i32; 4], scores: [f32; 2], what: &str) {
    assert_eq!(dets.len(), 2, "{what}: {dets:?}");
    for (d, (class_id, score)) in dets.iter().zip([(0, scores[0]), (1, scores[1])]) {
        assert_eq!(d.class_id, class_id, "{what}: {dets:?}");
        assert!((d.score - score).abs() < 1e-5, "{what}: score {} != {score}", d.score);
        for (got, want) in d.bbox.iter().zip(rect) {
            assert!((got - want as f32).abs() <= 3.0, "{what}: box {:?} vs rectangle {rect:?}", d.bbox);
        }
    }
}

#[test]
fn both_layouts_find_the_bright_rectangle_with_one_box_per_class() {
    let dir = models();
    // Off-centre, odd edges: 1280×720 → scale 0.5, 640×360 with 12 px bars above and below.
    let rect = [301, 151, 503, 274];
    let bright = frame(CV_8UC3, 1280, 720, rect);
    let dark = frame(CV_8UC3, 1280, 720, [0, 0, 0, 0]);
    // v8: class scores 0.9 and 0.6; v5: objectness 0.95 × (0.9, 0.6).
    for (model, layout, scores) in
        [("bright_v8.onnx", YoloLayout::V8, [0.9, 0.6]), ("bright_v5.onnx", YoloLayout::V5, [0.855, 0.57])]
    {
        let mut det = OnnxYoloDetector::new(config(dir.path(), model)).unwrap();
        assert_eq!(
            (det.layout(), det.input_size()),
            (layout, [640, 384]),
            "{model}: auto layout, static size"
        );
        let dets = det.detect(&bright).unwrap();
        assert_rectangle_found(&dets, rect, scores, model);
        assert_eq!(det.class_name(dets[0].class_id), Some("plate"));
        assert!(det.detect(&dark).unwrap().is_empty(), "{model}: no bright pixel, no detection");
        assert_eq!(det.non_finite_skipped(), 0);

        // The explicit layout works the same; max_detections and conf_threshold apply.
        let mut one =
            OnnxYoloDetector::new(YoloConfig { layout, max_detections: 1, ..config(dir.path(), model) })
                .unwrap();
        let dets = one.detect(&bright).unwrap();
        assert_eq!((dets.len(), dets[0].class_id), (1, 0), "{model}: {dets:?}");
        assert!((dets[0].score - scores[0]).abs() < 1e-5, "{model}: {dets:?}");
        let mut strict =
            OnnxYoloDetector::new(YoloConfig { conf_threshold: 0.7, ..config(dir.path(), model) }).unwrap();
        let dets = strict.detect(&bright).unwrap();
        assert_eq!(dets.iter().map(|d| d.class_id).collect::<Vec<_>>(), vec![0], "{model}: {dets:?}");
        // Without NMS (IoU threshold 1) the shifted copies come through, best first.
        let mut all =
            OnnxYoloDetector::new(YoloConfig { iou_threshold: 1.0, ..config(dir.path(), model) }).unwrap();
        assert_eq!(all.detect(&bright).unwrap().len(), 4, "{model}: anchors 0..3 above 0.25");
    }
}

#[test]
fn grey_portrait_frames_work_and_bad_frames_are_named_errors() {
    let dir = models();
    let mut det = OnnxYoloDetector::new(config(dir.path(), "bright_v8.onnx")).unwrap();
    // Portrait 540×720 grey: scale 384/720, 288×384 with 176 px bars left and right.
    let rect = [100, 400, 300, 600];
    let dets = det.detect(&frame(CV_8UC1, 540, 720, rect)).unwrap();
    assert_rectangle_found(&dets, rect, [0.9, 0.6], "grey 540x720");
    // The same rectangle in a BGR frame gives the same boxes.
    let bgr = det.detect(&frame(CV_8UC3, 540, 720, rect)).unwrap();
    assert_eq!(bgr, dets);
    // A rectangle touching the frame corner: boxes stay inside the frame.
    let dets = det.detect(&frame(CV_8UC1, 1280, 720, [0, 0, 200, 100])).unwrap();
    assert_rectangle_found(&dets, [0, 0, 200, 100], [0.9, 0.6], "corner");
    assert!(dets.iter().all(|d| d.bbox[0] >= 0.0 && d.bbox[1] >= 0.0), "{dets:?}");

    let float = Mat::new_rows_cols_with_default(720, 1280, CV_32FC3, Scalar::all(0.5)).unwrap();
    let err = det.detect(&float).unwrap_err().to_string();
    assert!(err.contains("8-bit BGR (CV_8UC3) or grey (CV_8UC1)") && err.contains("CV_32FC3"), "{err}");
    let err = det.detect(&Mat::default()).unwrap_err().to_string();
    assert!(err.contains("empty frame"), "{err}");
}

#[test]
fn construction_checks_the_model_against_classes_layout_and_input_size() {
    let dir = models();
    let err = |cfg: YoloConfig| {
        let what = format!("{cfg:?}");
        OnnxYoloDetector::new(cfg)
            .err()
            .unwrap_or_else(|| panic!("construction must fail: {what}"))
            .to_string()
    };

    // One class: [1, 6, 8] and [1, 8, 7] fit neither [1, 4 + 1, A] nor [1, A, 5 + 1].
    let one = |model| YoloConfig::new(dir.path().join(model), vec!["plate".into()]);
    let e = err(one("bright_v8.onnx"));
    assert!(e.contains("neither") && e.contains("[1, 6, 8]") && e.contains("C = 1"), "{e}");
    let e = err(one("bright_v5.onnx"));
    assert!(e.contains("neither") && e.contains("[1, 8, 7]") && e.contains("bright_v5.onnx"), "{e}");
    // The wrong explicit layout.
    let e = err(YoloConfig { layout: YoloLayout::V8, ..config(dir.path(), "bright_v5.onnx") });
    assert!(e.contains("layout v8") && e.contains("[1, 8, 7]"), "{e}");
    let e = err(YoloConfig { layout: YoloLayout::V5, ..config(dir.path(), "bright_v8.onnx") });
    assert!(e.contains("layout v5") && e.contains("[1, 6, 8]"), "{e}");
    // A configured input size that the static model input contradicts.
    let e = err(YoloConfig { input_size: Some([640, 640]), ..config(dir.path(), "bright_v8.onnx") });
    assert!(e.contains("input_size") && e.contains("[640, 384]"), "{e}");
    let ok = OnnxYoloDetector::new(YoloConfig {
        input_size: Some([640, 384]),
        ..config(dir.path(), "bright_v8.onnx")
    });
    assert_eq!(ok.unwrap().input_size(), [640, 384]);
    // A model with the wrong input rank, a missing file, a bad config value.
    let e = err(config(dir.path(), "dense_relu.onnx"));
    assert!(e.contains("[1, 3, H, W]"), "{e}");
    assert!(err(config(dir.path(), "missing.onnx")).contains("does not exist"));
    let e = err(YoloConfig { iou_threshold: 2.0, ..config(dir.path(), "bright_v8.onnx") });
    assert!(e.contains("iou_threshold"), "{e}");
}
