//! One camera's pose pipeline: frame → grey → undistortion → (detector) → markerless pose →
//! covariance → robot frame → bias correction.

use std::time::Instant;

use nalgebra::{Isometry3, Matrix3, Matrix6};
use opencv::core::{Mat, Rect, CV_8UC1, CV_8UC3};
use opencv::imgproc;
use opencv::prelude::*;

use kgrl_protocol::PoseWithCovariance;

use crate::bias::BiasCorrection;
use crate::camera::{PinholeCamera, Undistorter};
use crate::covariance::{rotate_covariance, row_major, symmetrize};
use crate::detector::Detector;
use crate::estimator::{CameraEstimate, PoseEstimator};
use crate::geometry::{isometry_from_pose, quaternion_xyzw};
use crate::VisionError;

/// Wall time of each stage of [`PosePipeline::process`], µs.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    pub grey_us: f64,
    pub undistort_us: f64,
    pub detect_us: f64,
    pub estimate_us: f64,
    pub total_us: f64,
}

/// One frame's estimate in the robot frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseEstimate {
    /// `robot_from_model` (m), bias-corrected when a correction is loaded.
    pub pose: Isometry3<f64>,
    /// 6×6 ROS-convention covariance in the robot frame (m², m·rad, rad²).
    pub covariance: Matrix6<f64>,
    /// The estimate in the camera frame, before the extrinsics and the correction.
    pub camera: CameraEstimate,
    pub timings: StageTimings,
}

/// A detector plus the class index whose best box the pose stage searches.
pub struct DetectionStage {
    pub detector: Box<dyn Detector>,
    pub class_id: usize,
}

/// One camera's pipeline (see the module docs).
pub struct PosePipeline {
    undistorter: Undistorter,
    new_k: Matrix3<f64>,
    estimator: Box<dyn PoseEstimator>,
    detection: Option<DetectionStage>,
    robot_from_camera: Isometry3<f64>,
    correction: Option<BiasCorrection>,
    size: (i32, i32),
    grey: Mat,
    undistorted: Mat,
}

impl PosePipeline {
    /// `alpha` as in `getOptimalNewCameraMatrix` (0: only valid pixels).
    pub fn new(
        camera: &PinholeCamera,
        alpha: f64,
        estimator: impl PoseEstimator + 'static,
        robot_from_camera: Isometry3<f64>,
    ) -> Result<Self, VisionError> {
        let undistorter = Undistorter::new(camera, alpha)?;
        let new_k = undistorter.new_k()?;
        Ok(Self {
            undistorter,
            new_k,
            estimator: Box::new(estimator),
            detection: None,
            robot_from_camera,
            correction: None,
            size: camera.size,
            grey: Mat::default(),
            undistorted: Mat::default(),
        })
    }

    /// Adds a detection stage in front of the pose stage.
    pub fn with_detector(mut self, stage: DetectionStage) -> Self {
        self.detection = Some(stage);
        self
    }

    /// Applies `correction` to every later estimate.
    pub fn with_correction(mut self, correction: Option<BiasCorrection>) -> Self {
        self.correction = correction;
        self
    }

    pub fn robot_from_camera(&self) -> &Isometry3<f64> {
        &self.robot_from_camera
    }

    /// Replaces the extrinsics (e.g. to inject a calibration error in a study).
    pub fn set_robot_from_camera(&mut self, robot_from_camera: Isometry3<f64>) {
        self.robot_from_camera = robot_from_camera;
    }

    /// The camera matrix of undistorted frames (px).
    pub fn new_camera_matrix(&self) -> &Matrix3<f64> {
        &self.new_k
    }

    /// The last undistorted grey frame (for viewers).
    pub fn undistorted(&self) -> &Mat {
        &self.undistorted
    }

    /// Runs every stage on one 8-bit BGR or grey frame of the calibrated size. Bad frames (empty,
    /// wrong size or type, no detection) give [`VisionError::NoEstimate`] with the reason.
    pub fn process(&mut self, frame: &Mat) -> Result<PoseEstimate, VisionError> {
        let t0 = Instant::now();
        if frame.empty() {
            return Err(VisionError::NoEstimate("empty frame".into()));
        }
        if (frame.cols(), frame.rows()) != self.size {
            return Err(VisionError::NoEstimate(format!(
                "frame is {}×{}, the calibration is for {}×{}",
                frame.cols(),
                frame.rows(),
                self.size.0,
                self.size.1
            )));
        }
        match frame.typ() {
            CV_8UC3 => imgproc::cvt_color_def(frame, &mut self.grey, imgproc::COLOR_BGR2GRAY)?,
            CV_8UC1 => frame.copy_to(&mut self.grey)?,
            t => {
                return Err(VisionError::NoEstimate(format!(
                    "frame type {t} is neither 8-bit BGR nor 8-bit grey"
                )));
            }
        }
        let t1 = Instant::now();
        self.undistorter.undistort_into(&self.grey, &mut self.undistorted)?;
        let t2 = Instant::now();
        let roi = match &mut self.detection {
            Some(stage) => {
                let dets = stage.detector.detect(&self.undistorted)?;
                let best = dets
                    .iter()
                    .filter(|d| d.class_id == stage.class_id)
                    .max_by(|a, b| a.score.total_cmp(&b.score));
                let Some(d) = best else {
                    return Err(VisionError::NoEstimate(format!(
                        "detector found no object of class {}",
                        stage.class_id
                    )));
                };
                // Grown by 10 % + 8 px: a detector's box is tight, and features on its edge
                // (outline, keypoints) need their surroundings.
                let [x0, y0, x1, y1] = d.bbox;
                let (mx, my) = (0.1 * (x1 - x0) + 8.0, 0.1 * (y1 - y0) + 8.0);
                let (x0, y0, x1, y1) = (x0 - mx, y0 - my, x1 + mx, y1 + my);
                let r = Rect::new(
                    x0.floor() as i32,
                    y0.floor() as i32,
                    (x1 - x0).ceil() as i32 + 1,
                    (y1 - y0).ceil() as i32 + 1,
                );
                Some(r & Rect::new(0, 0, self.size.0, self.size.1))
            }
            None => None,
        };
        let t3 = Instant::now();
        let camera = self.estimator.estimate(&self.undistorted, &self.new_k, roi)?;
        let mut pose = self.robot_from_camera * isometry_from_pose(&camera.pose);
        let mut covariance =
            rotate_covariance(&self.robot_from_camera.rotation.to_rotation_matrix(), &camera.covariance);
        if let Some(c) = &self.correction {
            (pose, covariance) = c.apply(&pose, &covariance);
        }
        let t4 = Instant::now();
        let us = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e6;
        let timings = StageTimings {
            grey_us: us(t0, t1),
            undistort_us: us(t1, t2),
            detect_us: us(t2, t3),
            estimate_us: us(t3, t4),
            total_us: us(t0, t4),
        };
        Ok(PoseEstimate { pose, covariance: symmetrize(&covariance), camera, timings })
    }
}

/// The protocol message for a pose and covariance in `frame_id`.
pub fn pose_message(
    pose: &Isometry3<f64>,
    covariance: &Matrix6<f64>,
    frame_id: &str,
    stamp_ns: u64,
    frames_used: u32,
    camera_id: &str,
    object_id: &str,
) -> PoseWithCovariance {
    let t = pose.translation.vector;
    PoseWithCovariance {
        frame_id: frame_id.to_string(),
        stamp_ns,
        position: [t.x, t.y, t.z],
        orientation: quaternion_xyzw(&pose.rotation),
        covariance: row_major(&symmetrize(covariance)),
        frames_used,
        camera_id: camera_id.to_string(),
        object_id: object_id.to_string(),
    }
}

/// Ensures the frame is 8-bit grey or BGR (for sources that may deliver other types).
pub fn is_supported_frame(frame: &Mat) -> bool {
    !frame.empty() && (frame.typ() == CV_8UC1 || frame.typ() == CV_8UC3)
}
