//! Intrinsic calibration from images of a chessboard: what OpenCV's own calibration sample does
//! (`findChessboardCorners` → `cornerSubPix` → `calibrateCameraExtended`), with a report of what
//! it refused and why.
//!
//! Per image (read as grayscale): the board's inner corners are found (adaptive threshold,
//! normalised image) and refined to sub-pixel (OpenCV's sample's 11 px half-window, 30 iterations
//! or 0.0001 px); a view
//! whose board is not found is refused with that reason, the run goes on. All images must have
//! one size. The calibration then runs on the views found (at least [`CalibrationOptions::min_views`]);
//! a view whose RMS reprojection error is above `outlier_factor ×` the median of all views is
//! refused as an outlier and the calibration runs once more without those views.
//!
//! Units: pixels for the intrinsics and the errors, metres for the board (its squares are
//! [`BoardPattern::square_m`]) and so for the per-view board poses (`rvec` in rad, Rodrigues).
//! The model is OpenCV's 5-coefficient one `(k1, k2, p1, p2, k3)`; with
//! [`CalibrationOptions::fix_aspect_ratio`] `fx = fy` (OpenCV's `CALIB_FIX_ASPECT_RATIO`, as
//! OpenCV's sample calibration of its `left*.jpg` images used).

use std::path::{Path, PathBuf};
use std::str::FromStr;

use opencv::core::{self, Mat, Point2f, Point3f, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{calib3d, imgcodecs, imgproc};
use serde::Serialize;

use crate::calibration::{save_opencv_with, save_ros_camera_info, CameraCalibration};
use crate::camera::PinholeCamera;
use crate::VisionError;

/// A calibration board: `cols × rows` inner corners (as OpenCV counts them) of squares
/// `square_m` wide.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BoardPattern {
    pub cols: i32,
    pub rows: i32,
    pub square_m: f64,
}

impl FromStr for BoardPattern {
    type Err = VisionError;

    /// `chessboard:COLSxROWS:SQUARE_M`, e.g. `chessboard:9x6:0.025` (OpenCV's sample board).
    fn from_str(s: &str) -> Result<Self, VisionError> {
        let bad = |why: &str| {
            VisionError::Invalid(format!(
                "--pattern `{s}`: {why} (expected chessboard:COLSxROWS:SQUARE_M, inner corners and metres, e.g. chessboard:9x6:0.025)"
            ))
        };
        let parts: Vec<&str> = s.split(':').collect();
        match parts.as_slice() {
            ["chessboard", grid, square] => {
                let (c, r) = grid.split_once(['x', 'X']).ok_or_else(|| bad("the grid is not COLSxROWS"))?;
                let n = |v: &str| v.trim().parse::<i32>().ok().filter(|n| *n >= 2);
                let (cols, rows) = n(c)
                    .zip(n(r))
                    .ok_or_else(|| bad("COLS and ROWS must be whole numbers of inner corners, at least 2"))?;
                let square_m = square
                    .trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite() && *v > 0.0 && *v < 10.0)
                    .ok_or_else(|| bad("SQUARE_M must be a positive length in metres"))?;
                Ok(Self { cols, rows, square_m })
            }
            ["charuco", ..] => Err(bad(
                "ChArUco boards need OpenCV's contrib aruco module, which this build does not enable; use a chessboard",
            )),
            _ => Err(bad("unknown pattern")),
        }
    }
}

impl BoardPattern {
    /// The inner corners in the board's frame (m), row by row as OpenCV orders them, `z = 0`.
    pub fn object_points(&self) -> Vector<Point3f> {
        let mut v = Vector::with_capacity((self.cols * self.rows) as usize);
        for r in 0..self.rows {
            for c in 0..self.cols {
                v.push(Point3f::new(
                    (c as f64 * self.square_m) as f32,
                    (r as f64 * self.square_m) as f32,
                    0.0,
                ));
            }
        }
        v
    }
}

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
    pub pattern: BoardPattern,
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
            fs.write_i32("board_width", self.pattern.cols)?;
            fs.write_i32("board_height", self.pattern.rows)?;
            fs.write_f64("square_size", self.pattern.square_m)?;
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

/// The corners found in one image (sub-pixel), or why not.
fn find_corners(gray: &Mat, pattern: &BoardPattern) -> Result<Option<Vector<Point2f>>, VisionError> {
    let mut corners = Vector::<Point2f>::new();
    let flags = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_NORMALIZE_IMAGE;
    if !calib3d::find_chessboard_corners(gray, Size::new(pattern.cols, pattern.rows), &mut corners, flags)? {
        return Ok(None);
    }
    let criteria = TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 30, 1e-4)?;
    imgproc::corner_sub_pix(gray, &mut corners, Size::new(11, 11), Size::new(-1, -1), criteria)?;
    Ok(Some(corners))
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
    pattern: &BoardPattern,
    opts: &CalibrationOptions,
    mut progress: impl FnMut(usize),
) -> Result<IntrinsicCalibration, VisionError> {
    let mut size: Option<(Size, &Path)> = None;
    let mut views: Vec<ViewReport> = Vec::with_capacity(images.len());
    let mut found: Vec<(usize, Vector<Point2f>)> = Vec::new();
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
        let corners = find_corners(&gray, pattern)?;
        let refused =
            corners.is_none().then(|| format!("no {}×{} chessboard found", pattern.cols, pattern.rows));
        if let Some(c) = corners {
            found.push((i, c));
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
    let object_one = pattern.object_points();
    let run = |set: &[&(usize, Vector<Point2f>)]| -> Result<Solve, VisionError> {
        let object: Vector<Vector<Point3f>> = set.iter().map(|_| object_one.clone()).collect();
        let image: Vector<Vector<Point2f>> = set.iter().map(|(_, c)| c.clone()).collect();
        solve(&object, &image, size, opts)
    };
    let all: Vec<&(usize, Vector<Point2f>)> = found.iter().collect();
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
    let kept: Vec<&(usize, Vector<Point2f>)> =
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

#[cfg(test)]
mod tests {
    use super::BoardPattern;

    #[test]
    fn pattern_specs_parse_or_are_named() {
        let p: BoardPattern = "chessboard:9x6:0.025".parse().unwrap();
        assert_eq!((p.cols, p.rows, p.square_m), (9, 6, 0.025));
        assert_eq!(p.object_points().len(), 54);
        let err = |s: &str| s.parse::<BoardPattern>().unwrap_err().to_string();
        assert!(err("chessboard:9-6:0.025").contains("COLSxROWS"));
        assert!(err("chessboard:1x6:0.025").contains("at least 2"));
        assert!(err("chessboard:9x6:-1").contains("SQUARE_M"));
        assert!(err("chessboard:9x6:abc").contains("SQUARE_M"));
        assert!(err("charuco:5x7:0.04:0.03:DICT_4X4_50").contains("aruco"));
        assert!(err("circles:4x11:0.02").contains("unknown pattern"));
    }
}
