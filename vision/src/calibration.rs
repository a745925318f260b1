//! Camera calibration files: intrinsics, distortion and the camera-to-robot extrinsics.
//!
//! Two formats are read and written:
//!
//! * **OpenCV `FileStorage`** (YAML with `%YAML:1.0` and `!!opencv-matrix`, or XML), as the
//!   OpenCV calibration samples write it. Keys: `camera_matrix` (3×3), `distortion_coefficients`
//!   (also `dist_coeffs`; 1×n or n×1 with n ∈ {4, 5, 8, 12, 14}), `image_width`, `image_height`,
//!   optionally `robot_T_camera` (4×4 homogeneous, metres) and `camera_name`. Other keys
//!   (`avg_reprojection_error`, `nframes`, …) are ignored.
//! * **ROS `camera_info` YAML**, as `camera_calibration` and `camera_info_manager` write it:
//!   `image_width`, `image_height`, `camera_name`, `camera_matrix`, `distortion_model`
//!   (`plumb_bob` with 5 or `rational_polynomial` with 8 coefficients), `distortion_coefficients`,
//!   `rectification_matrix` and `projection_matrix`, each matrix as `{rows, cols, data}`. ROS has no
//!   extrinsics; use a separate OpenCV file with `robot_T_camera` and [`load_extrinsics`].
//!
//! [`load_calibration`] picks the format from the extension (`.xml` → OpenCV; `.yaml`/`.yml` →
//! OpenCV when the text starts with `%YAML` or contains `!!opencv-matrix`, ROS otherwise).
//! Every loaded file is checked (matrix shapes against their data, the structure of `K`,
//! finiteness, positive size, rigidity of `robot_T_camera`) and refused with an error that
//! names the file, the key and the problem.
//!
//! Frames: the camera's optical frame is OpenCV's (x right, y down, z forward, metres);
//! `robot_T_camera` maps points from it into the robot base frame: `p_robot = T · p_camera`.

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use opencv::core::{FileNode, FileStorage, Mat};
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::camera::PinholeCamera;
use crate::VisionError;

/// Key of the camera-to-robot transform in OpenCV calibration files.
pub const ROBOT_T_CAMERA_KEY: &str = "robot_T_camera";

/// Tolerance of the rigidity check on `R` (max |RᵀR − I|) in [`isometry_from_matrix`].
pub const ROTATION_TOLERANCE: f64 = 1e-6;

/// Tolerance on the fixed entries of `K` (zeros, `K[2][2] = 1`) and of a homogeneous
/// transform's last row `0 0 0 1`.
const STRUCTURE_TOLERANCE: f64 = 1e-9;

/// One calibrated camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalibration {
    /// Intrinsics (pixels), distortion coefficients and image size of the raw frames.
    pub camera: PinholeCamera,
    /// Maps points in the camera's optical frame (x right, y down, z forward; metres) into the
    /// robot base frame (metres). `None` when the file holds intrinsics only.
    pub robot_from_camera: Option<Isometry3<f64>>,
    /// `camera_name` of the file, if any.
    pub name: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    OpenCv,
    Ros,
}

fn invalid(path: &Path, msg: impl std::fmt::Display) -> VisionError {
    VisionError::Invalid(format!("{}: {msg}", path.display()))
}

fn extension(path: &Path) -> String {
    path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase()
}

fn read_text(path: &Path) -> Result<String, VisionError> {
    std::fs::read_to_string(path).map_err(|e| invalid(path, format!("cannot read calibration file: {e}")))
}

fn detect_format(path: &Path) -> Result<Format, VisionError> {
    match extension(path).as_str() {
        "xml" => Ok(Format::OpenCv),
        "yaml" | "yml" => {
            let text = read_text(path)?;
            let text = text.trim_start_matches('\u{feff}').trim_start();
            if text.starts_with("%YAML") || text.contains("!!opencv-matrix") {
                Ok(Format::OpenCv)
            } else {
                Ok(Format::Ros)
            }
        }
        other => Err(invalid(
            path,
            format!("unknown calibration file extension `{other}`; expected .yaml, .yml or .xml"),
        )),
    }
}

/// Loads a calibration, detecting the format (see the module documentation).
pub fn load_calibration(path: &Path) -> Result<CameraCalibration, VisionError> {
    if !path.is_file() {
        return Err(invalid(path, "calibration file does not exist"));
    }
    let calib = match detect_format(path)? {
        Format::OpenCv => load_opencv(path)?,
        Format::Ros => load_ros(path)?,
    };
    calib.camera.validate().map_err(|e| invalid(path, e))?;
    Ok(calib)
}

/// Loads only `robot_T_camera` (4×4 homogeneous, metres; camera optical frame → robot base
/// frame) from an OpenCV YAML/XML file, checking that it is rigid.
pub fn load_extrinsics(path: &Path) -> Result<Isometry3<f64>, VisionError> {
    if !path.is_file() {
        return Err(invalid(path, "extrinsics file does not exist"));
    }
    match extension(path).as_str() {
        "xml" | "yaml" | "yml" => {}
        other => {
            return Err(invalid(
                path,
                format!("unknown extrinsics file extension `{other}`; expected .yaml, .yml or .xml"),
            ))
        }
    }
    let fs = open_storage(path)?;
    read_extrinsics(&fs, path)?.ok_or_else(|| invalid(path, format!("missing key `{ROBOT_T_CAMERA_KEY}`")))
}

/// A rigid transform from a 4×4 homogeneous matrix: the last row must be `0 0 0 1`, the
/// rotation block orthonormal within [`ROTATION_TOLERANCE`] with determinant +1, and every entry
/// finite. Translation units are kept as they are (metres in calibration files).
pub fn isometry_from_matrix(m: &Matrix4<f64>) -> Result<Isometry3<f64>, VisionError> {
    if m.iter().any(|x| !x.is_finite()) {
        return Err(VisionError::Invalid("transform has non-finite entries".into()));
    }
    let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if last.iter().zip([0.0, 0.0, 0.0, 1.0]).any(|(a, b)| (a - b).abs() > STRUCTURE_TOLERANCE) {
        return Err(VisionError::Invalid(format!(
            "transform is not rigid: last row is {last:?}, expected [0, 0, 0, 1]"
        )));
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let off = (r.transpose() * r - Matrix3::identity()).abs().max();
    if off > ROTATION_TOLERANCE {
        return Err(VisionError::Invalid(format!(
            "transform is not rigid: rotation block is not orthonormal (max |RᵀR − I| = {off:.3e}, \
             tolerance {ROTATION_TOLERANCE:e})"
        )));
    }
    let det = r.determinant();
    if det <= 0.0 {
        return Err(VisionError::Invalid(format!(
            "transform is not rigid: rotation block has det {det:.6} (a reflection), expected +1"
        )));
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let translation = Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    Ok(Isometry3::from_parts(translation, rotation))
}

/// Writes an OpenCV `FileStorage` calibration: YAML for `.yaml`/`.yml`, XML for `.xml`. Writes
/// `camera_name` (if any), `image_width`, `image_height`, `camera_matrix` (3×3),
/// `distortion_coefficients` (1×n; 1×5 zeros for a camera without distortion) and
/// `robot_T_camera` (4×4, if any). Doubles are written with 17 significant digits, so a reload
/// gives the same values.
pub fn save_opencv(path: &Path, calib: &CameraCalibration) -> Result<(), VisionError> {
    save_opencv_with(path, calib, |_| Ok(()))
}

/// [`save_opencv`], then `extra` writes more keys into the same file before it is closed (what a
/// calibration run reports: `avg_reprojection_error`, per-view errors, …).
pub fn save_opencv_with(
    path: &Path,
    calib: &CameraCalibration,
    extra: impl FnOnce(&mut FileStorage) -> Result<(), VisionError>,
) -> Result<(), VisionError> {
    calib.camera.validate()?;
    let format = match extension(path).as_str() {
        "yaml" | "yml" => opencv::core::FileStorage_FORMAT_YAML,
        "xml" => opencv::core::FileStorage_FORMAT_XML,
        other => {
            return Err(invalid(
                path,
                format!("unknown calibration file extension `{other}`; expected .yaml, .yml or .xml"),
            ))
        }
    };
    let mut fs = FileStorage::new(path, opencv::core::FileStorage_WRITE | format, "")?;
    if !fs.is_opened()? {
        return Err(invalid(path, "cannot open for writing"));
    }
    if let Some(name) = &calib.name {
        fs.write_str("camera_name", name)?;
    }
    let cam = &calib.camera;
    fs.write_i32("image_width", cam.size.0)?;
    fs.write_i32("image_height", cam.size.1)?;
    fs.write_mat("camera_matrix", &cam.k_matrix()?)?;
    fs.write_mat("distortion_coefficients", &cam.dist_coeffs()?)?;
    if let Some(t) = &calib.robot_from_camera {
        let h = t.to_homogeneous();
        let rows: Vec<[f64; 4]> = (0..4).map(|i| [h[(i, 0)], h[(i, 1)], h[(i, 2)], h[(i, 3)]]).collect();
        fs.write_mat(ROBOT_T_CAMERA_KEY, &Mat::from_slice_2d(&rows)?)?;
    }
    extra(&mut fs)?;
    fs.release()?;
    Ok(())
}

/// Writes a ROS `camera_info` YAML: `distortion_model` is `plumb_bob` (0, 4 or 5 coefficients,
/// padded to 5 with zeros) or `rational_polynomial` (8); 12 or 14 coefficients have no ROS model
/// and are refused. `rectification_matrix` is the identity and `projection_matrix` is `[K | 0]`
/// (monocular). `robot_from_camera` has no place in the format and is not written.
pub fn save_ros_camera_info(path: &Path, calib: &CameraCalibration) -> Result<(), VisionError> {
    let cam = &calib.camera;
    cam.validate()?;
    let (model, d) = match cam.distortion.len() {
        0 | 4 | 5 => {
            let mut d = cam.distortion.clone();
            d.resize(5, 0.0);
            ("plumb_bob", d)
        }
        8 => ("rational_polynomial", cam.distortion.clone()),
        n => {
            return Err(invalid(
                path,
                format!(
                    "{n} distortion coefficients have no ROS distortion_model \
                     (plumb_bob takes 5, rational_polynomial 8)"
                ),
            ))
        }
    };
    if calib.robot_from_camera.is_some() {
        tracing::warn!(
            "{}: ROS camera_info has no extrinsics; robot_T_camera is not written",
            path.display()
        );
    }
    let k = [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0];
    let p = [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0];
    let info = RosCameraInfo {
        image_width: i64::from(cam.size.0),
        image_height: i64::from(cam.size.1),
        camera_name: calib.name.clone(),
        camera_matrix: RosMatrix { rows: 3, cols: 3, data: k.to_vec() },
        distortion_model: model.to_string(),
        distortion_coefficients: RosMatrix { rows: 1, cols: d.len(), data: d },
        rectification_matrix: Some(RosMatrix {
            rows: 3,
            cols: 3,
            data: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        }),
        projection_matrix: Some(RosMatrix { rows: 3, cols: 4, data: p.to_vec() }),
    };
    let text = serde_yaml::to_string(&info).map_err(|e| invalid(path, format!("cannot serialise: {e}")))?;
    std::fs::write(path, text).map_err(|e| invalid(path, format!("cannot write: {e}")))
}

// ---------------------------------------------------------------------------------------------
// Shared checks.

/// Checks `K` (row-major 3×3) and turns it into `(fx, fy, cx, cy)`.
fn intrinsics_from_k(k: &[f64], path: &Path, key: &str) -> Result<(f64, f64, f64, f64), VisionError> {
    check_finite(k, path, key)?;
    for (i, name) in [(1, "K[0][1] (skew)"), (3, "K[1][0]"), (6, "K[2][0]"), (7, "K[2][1]")] {
        if k[i].abs() > STRUCTURE_TOLERANCE {
            return Err(invalid(path, format!("key `{key}`: {name} is {}, must be 0", k[i])));
        }
    }
    if (k[8] - 1.0).abs() > STRUCTURE_TOLERANCE {
        return Err(invalid(path, format!("key `{key}`: K[2][2] is {}, must be 1", k[8])));
    }
    if k[0] <= 0.0 || k[4] <= 0.0 {
        return Err(invalid(
            path,
            format!("key `{key}`: focal lengths fx = {}, fy = {} must be positive", k[0], k[4]),
        ));
    }
    Ok((k[0], k[4], k[2], k[5]))
}

fn check_finite(v: &[f64], path: &Path, key: &str) -> Result<(), VisionError> {
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(invalid(path, format!("key `{key}`: non-finite value {} at element {i}", v[i])));
    }
    Ok(())
}

fn check_distortion(rows: usize, cols: usize, d: &[f64], path: &Path, key: &str) -> Result<(), VisionError> {
    if rows != 1 && cols != 1 {
        return Err(invalid(path, format!("key `{key}`: {rows}×{cols} matrix, expected 1×n or n×1")));
    }
    if ![4, 5, 8, 12, 14].contains(&d.len()) {
        return Err(invalid(
            path,
            format!("key `{key}`: {} distortion coefficients; OpenCV takes 4, 5, 8, 12 or 14", d.len()),
        ));
    }
    check_finite(d, path, key)
}

fn image_size(w: i64, h: i64, path: &Path) -> Result<(i32, i32), VisionError> {
    let w = i32::try_from(w).ok().filter(|w| *w > 0);
    let h = i32::try_from(h).ok().filter(|h| *h > 0);
    match (w, h) {
        (Some(w), Some(h)) => Ok((w, h)),
        (None, _) => Err(invalid(path, "key `image_width`: must be a positive pixel count")),
        (_, None) => Err(invalid(path, "key `image_height`: must be a positive pixel count")),
    }
}

// ---------------------------------------------------------------------------------------------
// OpenCV FileStorage.

fn open_storage(path: &Path) -> Result<FileStorage, VisionError> {
    let fs = FileStorage::new(path, opencv::core::FileStorage_READ, "")
        .map_err(|e| invalid(path, format!("OpenCV FileStorage cannot parse the file: {e}")))?;
    if !fs.is_opened()? {
        return Err(invalid(path, "OpenCV FileStorage cannot open the file"));
    }
    Ok(fs)
}

fn node_missing(node: &FileNode) -> Result<bool, VisionError> {
    Ok(node.empty()? || node.is_none()?)
}

/// The first of `keys` present in the file, with the key's name.
fn find_node(
    fs: &FileStorage,
    keys: &[&'static str],
) -> Result<Option<(FileNode, &'static str)>, VisionError> {
    for key in keys {
        let node = fs.get(key)?;
        if !node_missing(&node)? {
            return Ok(Some((node, key)));
        }
    }
    Ok(None)
}

fn require_node(
    fs: &FileStorage,
    keys: &[&'static str],
    path: &Path,
) -> Result<(FileNode, &'static str), VisionError> {
    find_node(fs, keys)?.ok_or_else(|| {
        let names: Vec<String> = keys.iter().map(|k| format!("`{k}`")).collect();
        invalid(path, format!("missing key {}", names.join(" or ")))
    })
}

fn read_int(fs: &FileStorage, key: &'static str, path: &Path) -> Result<i64, VisionError> {
    let (node, _) = require_node(fs, &[key], path)?;
    if !node.is_int()? {
        return Err(invalid(path, format!("key `{key}`: expected an integer")));
    }
    Ok(i64::from(node.to_i32()?))
}

/// An `!!opencv-matrix` node as `(rows, cols, row-major data)`. The structure is read by hand,
/// so that a data length that does not match rows × cols is named instead of failing inside
/// OpenCV.
fn read_matrix(node: &FileNode, path: &Path, key: &str) -> Result<(usize, usize, Vec<f64>), VisionError> {
    if !node.is_map()? {
        return Err(invalid(path, format!("key `{key}`: expected an opencv-matrix (rows, cols, dt, data)")));
    }
    let dim = |name: &str| -> Result<usize, VisionError> {
        let n = node.get(name)?;
        if node_missing(&n)? || !n.is_int()? {
            return Err(invalid(path, format!("key `{key}`: missing or non-integer `{name}`")));
        }
        usize::try_from(n.to_i32()?).map_err(|_| invalid(path, format!("key `{key}`: negative `{name}`")))
    };
    let (rows, cols) = (dim("rows")?, dim("cols")?);
    let data = node.get("data")?;
    if node_missing(&data)? {
        return Err(invalid(path, format!("key `{key}`: missing `data`")));
    }
    let values = if data.is_seq()? {
        let n =
            i32::try_from(data.size()?).map_err(|_| invalid(path, format!("key `{key}`: data too long")))?;
        let mut v = Vec::with_capacity(n as usize);
        for i in 0..n {
            let e = data.at(i)?;
            if !(e.is_real()? || e.is_int()?) {
                return Err(invalid(path, format!("key `{key}`: data element {i} is not a number")));
            }
            v.push(e.real()?);
        }
        v
    } else if data.is_real()? || data.is_int()? {
        vec![data.real()?]
    } else {
        return Err(invalid(path, format!("key `{key}`: `data` is not a list of numbers")));
    };
    if values.len() != rows * cols {
        return Err(invalid(
            path,
            format!(
                "key `{key}`: rows × cols = {rows} × {cols} = {} but data has {} values",
                rows * cols,
                values.len()
            ),
        ));
    }
    Ok((rows, cols, values))
}

fn read_extrinsics(fs: &FileStorage, path: &Path) -> Result<Option<Isometry3<f64>>, VisionError> {
    let Some((node, key)) = find_node(fs, &[ROBOT_T_CAMERA_KEY])? else {
        return Ok(None);
    };
    let (rows, cols, data) = read_matrix(&node, path, key)?;
    if (rows, cols) != (4, 4) {
        return Err(invalid(path, format!("key `{key}`: {rows}×{cols} matrix, expected 4×4 homogeneous")));
    }
    let m = Matrix4::from_row_slice(&data);
    isometry_from_matrix(&m).map(Some).map_err(|e| invalid(path, format!("key `{key}`: {e}")))
}

fn load_opencv(path: &Path) -> Result<CameraCalibration, VisionError> {
    let fs = open_storage(path)?;
    let (k_node, k_key) = require_node(&fs, &["camera_matrix", "Camera_Matrix"], path)?;
    let (rows, cols, k) = read_matrix(&k_node, path, k_key)?;
    if (rows, cols) != (3, 3) {
        return Err(invalid(path, format!("key `{k_key}`: {rows}×{cols} matrix, expected 3×3")));
    }
    let (fx, fy, cx, cy) = intrinsics_from_k(&k, path, k_key)?;
    let (d_node, d_key) =
        require_node(&fs, &["distortion_coefficients", "dist_coeffs", "Distortion_Coefficients"], path)?;
    let (rows, cols, distortion) = read_matrix(&d_node, path, d_key)?;
    check_distortion(rows, cols, &distortion, path, d_key)?;
    // A ROS-style `distortion_model` in an OpenCV file (e.g. a camera_info with a `%YAML`
    // header) must not let a fisheye model pass as pinhole distortion.
    if let Some((m, _)) = find_node(&fs, &["distortion_model"])? {
        let expected = distortion_model_len(&m.to_string()?, path)?;
        if distortion.len() != expected {
            return Err(invalid(
                path,
                format!(
                    "key `{d_key}`: {} coefficients, but `distortion_model` takes {expected}",
                    distortion.len()
                ),
            ));
        }
    }
    let size = image_size(read_int(&fs, "image_width", path)?, read_int(&fs, "image_height", path)?, path)?;
    let name = match find_node(&fs, &["camera_name"])? {
        Some((n, _)) if n.is_string()? => Some(n.to_string()?),
        Some(_) => return Err(invalid(path, "key `camera_name`: expected a string")),
        None => None,
    };
    let robot_from_camera = read_extrinsics(&fs, path)?;
    Ok(CameraCalibration {
        camera: PinholeCamera { fx, fy, cx, cy, distortion, size },
        robot_from_camera,
        name,
    })
}

// ---------------------------------------------------------------------------------------------
// ROS camera_info.

#[derive(Debug, Serialize, Deserialize)]
struct RosMatrix {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

#[derive(Debug, Serialize, Deserialize)]
struct RosCameraInfo {
    image_width: i64,
    image_height: i64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    camera_name: Option<String>,
    camera_matrix: RosMatrix,
    distortion_model: String,
    distortion_coefficients: RosMatrix,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rectification_matrix: Option<RosMatrix>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    projection_matrix: Option<RosMatrix>,
}

fn check_ros_matrix(
    m: &RosMatrix,
    shape: Option<(usize, usize)>,
    path: &Path,
    key: &str,
) -> Result<(), VisionError> {
    if m.rows * m.cols != m.data.len() {
        return Err(invalid(
            path,
            format!(
                "key `{key}`: rows × cols = {} × {} = {} but data has {} values",
                m.rows,
                m.cols,
                m.rows * m.cols,
                m.data.len()
            ),
        ));
    }
    if let Some((r, c)) = shape {
        if (m.rows, m.cols) != (r, c) {
            return Err(invalid(
                path,
                format!("key `{key}`: {}×{} matrix, expected {r}×{c}", m.rows, m.cols),
            ));
        }
    }
    check_finite(&m.data, path, key)
}

/// The number of coefficients of a ROS `distortion_model`; fisheye and other models are refused.
fn distortion_model_len(model: &str, path: &Path) -> Result<usize, VisionError> {
    match model {
        "plumb_bob" => Ok(5),
        "rational_polynomial" => Ok(8),
        "equidistant" | "fisheye" => Err(invalid(
            path,
            format!(
                "key `distortion_model`: `{model}` (fisheye) is not supported; \
                 use plumb_bob or rational_polynomial"
            ),
        )),
        other => Err(invalid(
            path,
            format!(
                "key `distortion_model`: unsupported model `{other}`; \
                 supported are plumb_bob and rational_polynomial"
            ),
        )),
    }
}

fn load_ros(path: &Path) -> Result<CameraCalibration, VisionError> {
    let text = read_text(path)?;
    let info: RosCameraInfo =
        serde_yaml::from_str(&text).map_err(|e| invalid(path, format!("ROS camera_info: {e}")))?;
    check_ros_matrix(&info.camera_matrix, Some((3, 3)), path, "camera_matrix")?;
    let (fx, fy, cx, cy) = intrinsics_from_k(&info.camera_matrix.data, path, "camera_matrix")?;
    let d = &info.distortion_coefficients;
    check_ros_matrix(d, None, path, "distortion_coefficients")?;
    let expected = distortion_model_len(&info.distortion_model, path)?;
    if d.data.len() != expected || (d.rows != 1 && d.cols != 1) {
        return Err(invalid(
            path,
            format!(
                "key `distortion_coefficients`: {}×{} matrix, but {} takes 1×{expected}",
                d.rows, d.cols, info.distortion_model
            ),
        ));
    }
    if let Some(r) = &info.rectification_matrix {
        check_ros_matrix(r, Some((3, 3)), path, "rectification_matrix")?;
    }
    if let Some(p) = &info.projection_matrix {
        check_ros_matrix(p, Some((3, 4)), path, "projection_matrix")?;
    }
    let size = image_size(info.image_width, info.image_height, path)?;
    Ok(CameraCalibration {
        camera: PinholeCamera { fx, fy, cx, cy, distortion: d.data.clone(), size },
        robot_from_camera: None,
        name: info.camera_name.filter(|n| !n.is_empty()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_matrices_become_isometries() {
        let t =
            Isometry3::new(nalgebra::Vector3::new(0.1, -0.2, 0.3), nalgebra::Vector3::new(0.3, -1.2, 2.0));
        let back = isometry_from_matrix(&t.to_homogeneous()).unwrap();
        assert!((back.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-12);
    }

    #[test]
    fn non_rigid_matrices_are_named() {
        let mut m = Matrix4::identity();
        m[(0, 0)] = 1.01;
        assert!(isometry_from_matrix(&m).unwrap_err().to_string().contains("orthonormal"));
        let m = Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, 1.0, -1.0, 1.0));
        assert!(isometry_from_matrix(&m).unwrap_err().to_string().contains("det"));
        let mut m = Matrix4::identity();
        m[(3, 0)] = 0.5;
        assert!(isometry_from_matrix(&m).unwrap_err().to_string().contains("last row"));
        let mut m = Matrix4::identity();
        m[(1, 3)] = f64::NAN;
        assert!(isometry_from_matrix(&m).unwrap_err().to_string().contains("non-finite"));
    }

    #[test]
    fn k_structure_is_checked() {
        let p = Path::new("k.yaml");
        let good = [500.0, 0.0, 320.0, 0.0, 510.0, 240.0, 0.0, 0.0, 1.0];
        assert_eq!(intrinsics_from_k(&good, p, "camera_matrix").unwrap(), (500.0, 510.0, 320.0, 240.0));
        let mut skew = good;
        skew[1] = 0.5;
        assert!(intrinsics_from_k(&skew, p, "camera_matrix").unwrap_err().to_string().contains("skew"));
        let mut scaled = good;
        scaled[8] = 2.0;
        let e = intrinsics_from_k(&scaled, p, "camera_matrix").unwrap_err().to_string();
        assert!(e.contains("k.yaml") && e.contains("K[2][2]"), "{e}");
    }
}
