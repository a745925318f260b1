//! # kgrl-vision
//!
//! Turns camera frames into the target's pose with covariance for the agents (method.md §14.3;
//! the thesis's pipeline: frame provider → undistortion → detector → pose estimator → refiner →
//! covariance).
//!
//! * [`source`]: frame providers (image files and folders, video files and V4L2 cameras through
//!   OpenCV's `VideoCapture`, and the [`render::SyntheticCamera`]).
//! * [`calibration`]: intrinsics, distortion and camera-to-robot extrinsics from OpenCV YAML/XML
//!   calibration files and ROS `camera_info` YAML.
//! * [`board`]: printed boards (chessboard, ChArUco, ArUco grid): specs, detection, the
//!   [`board::BoardEstimator`] pose stage with covariance, and a synthetic board camera.
//! * [`hand_eye`]: hand-eye calibration (eye-in-hand, eye-to-hand) from flange and board poses,
//!   with per-pair residuals and a bootstrap covariance (`vision hand-eye`).
//! * [`intrinsics`]: intrinsic calibration from chessboard images (`vision calibrate`), with a
//!   report of every view refused and why.
//! * [`camera`]: pinhole intrinsics + distortion, and the [`camera::Undistorter`] that computes
//!   OpenCV's `getOptimalNewCameraMatrix` and the remap tables once per camera.
//! * [`detector`] / [`yolo`]: the pluggable detection stage; ONNX YOLO detectors through `ort`.
//! * [`model`]: the known target (mesh + estimator features), built in or from OBJ/PLY.
//! * [`render`]: the synthetic camera with ground truth.
//! * [`estimator`]: the model-based markerless pose estimator (sub-pixel edges, PnP, LM).
//! * [`covariance`]: ROS-convention 6×6 covariances (reprojection Jacobian, empirical window).
//! * [`bias`]: Kabsch–Umeyama bias correction.
//! * [`pnp`]: pose from 2-D/3-D correspondences with OpenCV (SQPnP or EPnP, then
//!   `solvePnPRefineLM`; never the broken DLS/UPnP solvers).
//! * [`ros2`]: a camera's calibration from a ROS 2 `CameraInfo` topic over rmw_zenoh.
//! * [`viewer`]: what a camera saw (the image, detections, poses) as `CameraImage`s for `viz`.
//! * [`onnx`]: ONNX models through ONNX Runtime (`ort`, `load-dynamic`: the library is found via
//!   `ORT_DYLIB_PATH`, which `scripts/env.sh` sets to the venv's PyPI `onnxruntime`).

pub mod analysis;
pub mod bench;
pub mod bias;
pub mod board;
pub mod calibration;
pub mod camera;
pub mod config;
pub mod covariance;
pub mod detector;
pub mod estimator;
pub mod geometry;
pub mod hand_eye;
pub mod intrinsics;
pub mod keypoints;
pub mod model;
pub mod onnx;
pub mod pipeline;
pub mod pnp;
pub mod render;
pub mod ros2;
pub mod service;
pub mod source;
pub mod viewer;
pub mod yolo;

/// Errors of the vision pipeline.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("ONNX Runtime: {0}")]
    Ort(String),
    #[error("{0}")]
    Invalid(String),
    /// The frame gave no estimate (empty frame, no detection, outline not found, …): a status,
    /// not a failure of the pipeline.
    #[error("no estimate: {0}")]
    NoEstimate(String),
    #[error("zenoh: {0}")]
    Network(String),
}

impl From<ort::Error> for VisionError {
    fn from(e: ort::Error) -> Self {
        VisionError::Ort(e.to_string())
    }
}
