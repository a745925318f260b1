//! # kgrl-vision
//!
//! Turns camera frames into the target's pose with covariance for the agents. This crate holds
//! the stages built so far on the real native stacks:
//!
//! * [`camera`]: pinhole intrinsics + distortion, and the [`camera::Undistorter`] that computes
//!   OpenCV's `getOptimalNewCameraMatrix` and the remap tables once per camera.
//! * [`pnp`]: pose from 2-D/3-D correspondences with OpenCV (SQPnP or EPnP, then
//!   `solvePnPRefineLM`; never the broken DLS/UPnP solvers).
//! * [`onnx`]: ONNX models through ONNX Runtime (`ort`, `load-dynamic`: the library is found via
//!   `ORT_DYLIB_PATH`, which `scripts/env.sh` sets to the venv's PyPI `onnxruntime`).

pub mod camera;
pub mod onnx;
pub mod pnp;

/// Errors of the vision pipeline.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("ONNX Runtime: {0}")]
    Ort(String),
    #[error("{0}")]
    Invalid(String),
}

impl From<ort::Error> for VisionError {
    fn from(e: ort::Error) -> Self {
        VisionError::Ort(e.to_string())
    }
}
