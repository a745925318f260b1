//! Intrinsic calibration from images of a printed board: what OpenCV's own calibration sample
//! does (`findChessboardCorners` → `cornerSubPix` → `calibrateCameraExtended`), with a report of
//! what it refused and why. ChArUco and ArUco-grid boards ([`BoardSpec`]) work the same way with
//! the points their markers give (a partly hidden board still counts).
//!
//! Per image (read as grayscale): the board's points are found ([`BoardDetector`]; chessboards:
//! adaptive threshold, normalised image, refined to sub-pixel with OpenCV's sample's 11 px
//! half-window, 30 iterations or 0.0001 px); a view
//! whose board is not found (or, for marker boards, with fewer than 6 points) is refused with
//! that reason, the run goes on. All images must have
//! one size. The calibration then runs on the views found (at least [`CalibrationOptions::min_views`]);
//! a view whose RMS reprojection error is above `outlier_factor ×` the median of all views is
//! refused as an outlier and the calibration runs once more without those views.
//!
//! Units: pixels for the intrinsics and the errors, metres for the board and so for the per-view board poses (`rvec` in rad, Rodrigues).
//! The model is OpenCV's 5-coefficient one `(k1, k2, p1, p2, k3)`; with
//! [`CalibrationOptions::fix_aspect_ratio`] `fx = fy` (OpenCV's `CALIB_FIX_ASPECT_RATIO`, as
//! OpenCV's sample calibration of its `left*.jpg` images used).

use std::path::{Path, PathBuf};

use opencv::core::{self, Mat, Point2f, Point3f, Size, TermCriteria, Vector};

use opencv::prelude::*;
use opencv::{calib3d, imgcodecs};
use serde::Serialize;

use crate::board::{BoardDetector, BoardSpec, BoardView};
use crate::calibration::{save_opencv_with, save_ros_camera_info, CameraCalibration};
use crate::camera::PinholeCamera;
use crate::VisionError;

/// Fewest board points of a view in the calibration (marker boards may be partly hidden).
pub const MIN_POINTS_PER_VIEW: usize = 6;

/// How the calibration runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CalibrationOptions {
    /// Fewer views with a board found than this is an error.
    pub min_views: usize,
    /// A view whose error is above this many times the median is refused as an outlier.
    pub outlier_factor: f64,
    /// `fx = fy` (`CALIB_FIX_ASPECT_RATIO`).
    pub fix_aspect_ratio: bool,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        Self { min_views: 5, outlier_factor: 3.0, fix_aspect_ratio: false }
    }
}

/// One image and what became of it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ViewReport {
    pub image: PathBuf,
    /// Why the view is not in the calibration (`None`: it is).
    pub refused: Option<String>,
    /// RMS reprojection error of the view's corners (px), where the board was found.
    pub reprojection_error_px: Option<f64>,
    /// The board's pose in the camera frame `[rx ry rz tx ty tz]` (Rodrigues rad, m), for the
    /// views in the calibration.
    pub board_pose: Option<[f64; 6]>,
}

/// The result of [`calibrate_images`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IntrinsicCalibration {
    pub pattern: BoardSpec,
    pub options: CalibrationOptions,
    /// `(width, height)` of every image (px).
    pub image_size: (i32, i32),
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// `k1 k2 p1 p2 k3`.
    pub distortion: Vec<f64>,
    /// RMS reprojection error over every corner of the views used (px): OpenCV's return value.
    pub rms_px: f64,
    /// Standard deviations of `fx fy cx cy k1 k2 p1 p2 k3` (px, and unitless for the
    /// distortion), from `calibrateCameraExtended` (0 for a parameter it held fixed).
    pub std_intrinsics: [f64; 9],
    pub views: Vec<ViewReport>,
}

impl IntrinsicCalibration {
    /// The views used.
    pub fn used(&self) -> usize {
        self.views.iter().filter(|v| v.refused.is_none()).count()
    }

    pub fn camera(&self) -> PinholeCamera {
        PinholeCamera {
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
            distortion: self.distortion.clone(),
            size: self.image_size,
        }
    }

    /// Writes the OpenCV calibration file `path` (`camera_matrix`, `distortion_coefficients`,
    /// `avg_reprojection_error`, `image_width`, `image_height`, the standard deviations and the
    /// per-view errors, as OpenCV's sample does) and beside it the ROS `camera_info` YAML
    /// (`<stem>.camera_info.yaml`); returns the latter's path. Both are read by
    /// [`crate::calibration::load_calibration`].
    pub fn save(&self, path: &Path, camera_name: Option<&str>) -> Result<PathBuf, VisionError> {
        let calib = CameraCalibration {
            camera: self.camera(),
            robot_from_camera: None,
            name: camera_name.map(str::to_string),
        };
        let per_view: Vec<f64> = self
            .views
            .iter()
            .filter(|v| v.refused.is_none())
            .filter_map(|v| v.reprojection_error_px)
            .collect();
        save_opencv_with(path, &calib, |fs| {
            fs.write_f64("avg_reprojection_error", self.rms_px)?;
            fs.write_i32("nframes", self.used() as i32)?;
            fs.write_str("board", &self.pattern.to_string())?;
            if let BoardSpec::Chessboard { cols, rows, square_m } = self.pattern {
                // The keys OpenCV's calibration sample writes.
                fs.write_i32("board_width", cols)?;
                fs.write_i32("board_height", rows)?;
                fs.write_f64("square_size", square_m)?;
            }
            fs.write_mat("per_view_reprojection_errors", &Mat::from_slice(&per_view)?.try_clone()?)?;
            fs.write_mat("std_deviations_intrinsics", &Mat::from_slice(&self.std_intrinsics)?.try_clone()?)?;
            Ok(())
        })?;
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("calibration");
        let ros = path.with_file_name(format!("{stem}.camera_info.yaml"));
        save_ros_camera_info(&ros, &calib)?;
        Ok(ros)
    }
}

/// The image files of `dir` (`.jpg`, `.jpeg`, `.png`, `.bmp`, `.tif`, `.tiff`), sorted by name;
/// an error names a folder that cannot be read or holds none.
pub fn images_in(dir: &Path) -> Result<Vec<PathBuf>, VisionError> {
    let entries = std::fs::read_dir(dir).map_err(|e| {
        VisionError::Invalid(format!("--images {}: cannot read the folder: {e}", dir.display()))
    })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                ["jpg", "jpeg", "png", "bmp", "tif", "tiff"].contains(&e.to_ascii_lowercase().as_str())
            })
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(VisionError::Invalid(format!(
            "--images {}: no image files (.jpg, .jpeg, .png, .bmp, .tif, .tiff) in the folder",
            dir.display()
        )));
    }
    Ok(files)
}

/// What one `calibrateCameraExtended` run gives.
struct Solve {
    k: Mat,
    dist: Mat,
    rms: f64,
    std: [f64; 9],
    per_view: Vec<f64>,
    poses: Vec<[f64; 6]>,
}

fn solve(
    object: &Vector<Vector<Point3f>>,
    image: &Vector<Vector<Point2f>>,
    size: Size,
    opts: &CalibrationOptions,
) -> Result<Solve, VisionError> {
    let mut k = Mat::eye(3, 3, core::CV_64F)?.to_mat()?;
    let mut dist = Mat::zeros(1, 5, core::CV_64F)?.to_mat()?;
    let (mut rvecs, mut tvecs) = (Vector::<Mat>::new(), Vector::<Mat>::new());
    let (mut std_in, mut std_ex, mut per_view) = (Mat::default(), Mat::default(), Mat::default());
    let flags = if opts.fix_aspect_ratio { calib3d::CALIB_FIX_ASPECT_RATIO } else { 0 };
    let criteria = TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 100, f64::EPSILON)?;
    let rms = calib3d::calibrate_camera_extended(
        object,
        image,
        size,
        &mut k,
        &mut dist,
        &mut rvecs,
        &mut tvecs,
        &mut std_in,
        &mut std_ex,
        &mut per_view,
        flags,
        criteria,
    )?;
    let values = |m: &Mat| -> Result<Vec<f64>, VisionError> {
        if m.empty() {
            return Ok(Vec::new());
        }
        let mut m64 = Mat::default();
        m.convert_to(&mut m64, core::CV_64F, 1.0, 0.0)?;
        let m64 = if m64.is_continuous() { m64 } else { m64.try_clone()? };
        Ok(m64.data_typed::<f64>()?.to_vec())
    };
    let s = values(&std_in)?;
    let std = std::array::from_fn(|i| s.get(i).copied().unwrap_or(0.0));
    let mut poses = Vec::with_capacity(rvecs.len());
    for (r, t) in rvecs.iter().zip(tvecs.iter()) {
        let (r, t) = (values(&r)?, values(&t)?);
        poses.push([r[0], r[1], r[2], t[0], t[1], t[2]]);
    }
    Ok(Solve { k, dist, rms, std, per_view: values(&per_view)?, poses })
}

/// Calibrates from `images` of `pattern` (see the module docs). Errors: an image that cannot be
/// read or differs in size from the first, fewer than `min_views` boards found (or left after
/// the outliers), each named.
pub fn calibrate_images(
    images: &[PathBuf],
    pattern: &BoardSpec,
    opts: &CalibrationOptions,
    mut progress: impl FnMut(usize),
) -> Result<IntrinsicCalibration, VisionError> {
    let mut size: Option<(Size, &Path)> = None;
    let mut views: Vec<ViewReport> = Vec::with_capacity(images.len());
    let mut found: Vec<(usize, BoardView)> = Vec::new();
    let detector = match pattern {
        BoardSpec::Chessboard { .. } => BoardDetector::new(*pattern)?.with_subpix_half_window(11),
        _ => BoardDetector::new(*pattern)?,
    };
    for (i, path) in images.iter().enumerate() {
        let gray = imgcodecs::imread(path, imgcodecs::IMREAD_GRAYSCALE)?;
        if gray.empty() {
            return Err(VisionError::Invalid(format!("{}: not an image OpenCV can read", path.display())));
        }
        let s = gray.size()?;
        match size {
            None => size = Some((s, path)),
            Some((first, first_path)) if first != s => {
                return Err(VisionError::Invalid(format!(
                    "{} is {}×{} px but {} is {}×{}: one calibration needs images of one size",
                    path.display(),
                    s.width,
                    s.height,
                    first_path.display(),
                    first.width,
                    first.height
                )))
            }
            Some(_) => {}
        }
        let (refused, view) = match detector.detect(&gray)? {
            None => (Some(format!("no {} found", pattern.describe())), None),
            Some(v) if v.object.len() < MIN_POINTS_PER_VIEW => (
                Some(format!(
                    "only {} points of the board found, fewer than {MIN_POINTS_PER_VIEW}",
                    v.object.len()
                )),
                None,
            ),
            Some(v) => (None, Some(v)),
        };
        if let Some(v) = view {
            found.push((i, v));
        }
        views.push(ViewReport {
            image: path.clone(),
            refused,
            reprojection_error_px: None,
            board_pose: None,
        });
        progress(i + 1);
    }
    let Some((size, _)) = size else {
        return Err(VisionError::Invalid("no images to calibrate from".into()));
    };
    let too_few = |n: usize, what: &str, views: &[ViewReport]| {
        VisionError::Invalid(format!(
            "only {n} of {} images {what}; a calibration needs at least {} (refused: {})",
            images.len(),
            opts.min_views,
            views
                .iter()
                .filter_map(|v| v.refused.as_ref().map(|r| format!("{}: {r}", v.image.display())))
                .collect::<Vec<_>>()
                .join("; ")
        ))
    };
    if found.len() < opts.min_views {
        return Err(too_few(found.len(), "show the board", &views));
    }
    let run = |set: &[&(usize, BoardView)]| -> Result<Solve, VisionError> {
        let object: Vector<Vector<Point3f>> = set.iter().map(|(_, v)| v.object_f32()).collect();
        let image: Vector<Vector<Point2f>> = set.iter().map(|(_, v)| v.image_f32()).collect();
        solve(&object, &image, size, opts)
    };
    let all: Vec<&(usize, BoardView)> = found.iter().collect();
    let first = run(&all)?;
    let mut sorted = first.per_view.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let limit = opts.outlier_factor * median;
    for (v, &e) in all.iter().zip(&first.per_view) {
        let i = v.0;
        views[i].reprojection_error_px = Some(e);
        if e > limit {
            views[i].refused = Some(format!(
                "outlier: reprojection error {e:.3} px is over {} × the median {median:.3} px",
                opts.outlier_factor
            ));
        }
    }
    let kept: Vec<&(usize, BoardView)> =
        all.iter().copied().filter(|(i, _)| views[*i].refused.is_none()).collect();
    if kept.len() < opts.min_views {
        return Err(too_few(kept.len(), "left after the outliers", &views));
    }
    let fit = if kept.len() == all.len() { first } else { run(&kept)? };
    for (v, (&e, pose)) in kept.iter().zip(fit.per_view.iter().zip(&fit.poses)) {
        views[v.0].reprojection_error_px = Some(e);
        views[v.0].board_pose = Some(*pose);
    }
    let k = |r: i32, c: i32| -> Result<f64, VisionError> { Ok(*fit.k.at_2d::<f64>(r, c)?) };
    let mut distortion = Vec::with_capacity(5);
    for j in 0..5 {
        distortion.push(*fit.dist.at_2d::<f64>(0, j)?);
    }
    Ok(IntrinsicCalibration {
        pattern: *pattern,
        options: *opts,
        image_size: (size.width, size.height),
        fx: k(0, 0)?,
        fy: k(1, 1)?,
        cx: k(0, 2)?,
        cy: k(1, 2)?,
        distortion,
        rms_px: fit.rms,
        std_intrinsics: fit.std,
        views,
    })
}
