//! Pinhole camera model and undistortion.

use opencv::core::{Mat, Rect, Size, CV_16SC2, CV_64F};
use opencv::prelude::*;
use opencv::{calib3d, core, imgproc};

use crate::VisionError;

/// Intrinsics `K` (pixels) and OpenCV distortion coefficients `(k1, k2, p1, p2[, k3…])`.
#[derive(Debug, Clone, PartialEq)]
pub struct PinholeCamera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: Vec<f64>,
    /// Image size `(width, height)` in pixels.
    pub size: (i32, i32),
}

impl PinholeCamera {
    /// `K` as a 3×3 `CV_64F` matrix.
    pub fn k_matrix(&self) -> Result<Mat, VisionError> {
        Ok(Mat::from_slice_2d(&[[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])?)
    }

    /// The distortion coefficients as a 1×n `CV_64F` row (empty → no distortion).
    pub fn dist_coeffs(&self) -> Result<Mat, VisionError> {
        if self.distortion.is_empty() {
            return Ok(Mat::zeros(1, 5, CV_64F)?.to_mat()?);
        }
        Ok(Mat::from_slice(&self.distortion)?.try_clone()?)
    }

    /// Checks finiteness and positivity of the parameters.
    pub fn validate(&self) -> Result<(), VisionError> {
        let all = [self.fx, self.fy, self.cx, self.cy];
        if all.iter().chain(&self.distortion).any(|x| !x.is_finite()) {
            return Err(VisionError::Invalid("camera: non-finite intrinsics or distortion".into()));
        }
        if self.fx <= 0.0 || self.fy <= 0.0 || self.size.0 <= 0 || self.size.1 <= 0 {
            return Err(VisionError::Invalid("camera: focal lengths and image size must be positive".into()));
        }
        if ![0, 4, 5, 8, 12, 14].contains(&self.distortion.len()) {
            return Err(VisionError::Invalid(format!(
                "camera: {} distortion coefficients; OpenCV takes 4, 5, 8, 12 or 14",
                self.distortion.len()
            )));
        }
        Ok(())
    }
}

/// Undistorts frames of one camera. The remap tables and the new camera matrix are computed once
/// at construction; [`Undistorter::undistort`] is one `remap` per frame.
#[derive(Debug)]
pub struct Undistorter {
    map1: Mat,
    map2: Mat,
    new_k: Mat,
    roi: Rect,
}

impl Undistorter {
    /// `alpha` as in `getOptimalNewCameraMatrix`: 0 keeps only valid pixels, 1 keeps all source
    /// pixels.
    pub fn new(camera: &PinholeCamera, alpha: f64) -> Result<Self, VisionError> {
        camera.validate()?;
        let k = camera.k_matrix()?;
        let d = camera.dist_coeffs()?;
        let size = Size::new(camera.size.0, camera.size.1);
        let mut roi = Rect::default();
        let new_k = calib3d::get_optimal_new_camera_matrix(&k, &d, size, alpha, size, Some(&mut roi), false)?;
        let (mut map1, mut map2) = (Mat::default(), Mat::default());
        // Fixed-point maps (CV_16SC2 + interpolation table indices): remap is about twice as fast
        // as with float maps, at 1/32 px resolution of the map.
        calib3d::init_undistort_rectify_map(
            &k,
            &d,
            &core::no_array(),
            &new_k,
            size,
            CV_16SC2,
            &mut map1,
            &mut map2,
        )?;
        Ok(Self { map1, map2, new_k, roi })
    }

    /// The camera matrix of undistorted frames (what every later stage uses).
    pub fn new_camera_matrix(&self) -> &Mat {
        &self.new_k
    }

    /// The camera matrix of undistorted frames as a 3×3 (px).
    pub fn new_k(&self) -> Result<nalgebra::Matrix3<f64>, VisionError> {
        let mut k = nalgebra::Matrix3::zeros();
        for r in 0..3 {
            for c in 0..3 {
                k[(r, c)] = *self.new_k.at_2d::<f64>(r as i32, c as i32)?;
            }
        }
        Ok(k)
    }

    /// Region of valid pixels in undistorted frames.
    pub fn valid_roi(&self) -> Rect {
        self.roi
    }

    /// Undistorts one frame (bilinear).
    pub fn undistort(&self, frame: &Mat) -> Result<Mat, VisionError> {
        let mut out = Mat::default();
        self.undistort_into(frame, &mut out)?;
        Ok(out)
    }

    /// Undistorts one frame into `out` (reusing its buffer when the size and type match).
    pub fn undistort_into(&self, frame: &Mat, out: &mut Mat) -> Result<(), VisionError> {
        imgproc::remap(
            frame,
            out,
            &self.map1,
            &self.map2,
            imgproc::INTER_LINEAR,
            core::BORDER_CONSTANT,
            core::Scalar::all(0.0),
        )?;
        Ok(())
    }
}
