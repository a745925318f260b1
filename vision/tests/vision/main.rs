//! The vision crate's integration tests as one binary: a binary per file linked OpenCV, ONNX
//! Runtime and the whole crate once per file (issue 32 item 8).

#[path = "../common/mod.rs"]
mod common;

mod analysis_study;
mod board_targets;
mod calibration_files;
mod frame_sources;
mod hand_eye;
mod keypoints_onnx;
mod onnx_smoke;
mod opencv_smoke;
mod pipeline_onnx;
mod real_images_calibration;
mod synthetic_pose;
mod yolo_onnx;
