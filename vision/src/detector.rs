//! The pluggable detection stage: where in a frame the target object is.
//!
//! A [`Detector`] looks at an (undistorted) frame and returns boxes; the pose stage then only
//! looks inside the best box of the wanted class. [`crate::yolo::OnnxYoloDetector`] runs ONNX
//! object detectors; with no detector configured the pose stage searches the whole frame.

use opencv::core::Mat;

use crate::VisionError;

/// One detected object: an axis-aligned box in frame pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Class index into the detector's class list.
    pub class_id: usize,
    /// Confidence in `[0, 1]` (YOLOv5/v7: objectness × class score; YOLOv8+: class score).
    pub score: f32,
    /// `[x_min, y_min, x_max, y_max]` in pixels of the frame given to [`Detector::detect`].
    pub bbox: [f32; 4],
}

impl Detection {
    /// Box area in pixels².
    pub fn area(&self) -> f32 {
        (self.bbox[2] - self.bbox[0]).max(0.0) * (self.bbox[3] - self.bbox[1]).max(0.0)
    }

    /// Intersection over union with `other` (0 when either box is empty).
    pub fn iou(&self, other: &Detection) -> f32 {
        let x0 = self.bbox[0].max(other.bbox[0]);
        let y0 = self.bbox[1].max(other.bbox[1]);
        let x1 = self.bbox[2].min(other.bbox[2]);
        let y1 = self.bbox[3].min(other.bbox[3]);
        let inter = (x1 - x0).max(0.0) * (y1 - y0).max(0.0);
        let union = self.area() + other.area() - inter;
        if union <= 0.0 {
            0.0
        } else {
            inter / union
        }
    }
}

/// Finds objects in a frame (8-bit BGR or grey `Mat`).
pub trait Detector: Send {
    /// Detections after confidence filtering and non-maximum suppression, best first.
    fn detect(&mut self, frame: &Mat) -> Result<Vec<Detection>, VisionError>;
}
