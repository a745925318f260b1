//! The ONNX keypoint pose stage: a keypoint network, then PnP (a second
//! [`PoseEstimator`], beside the model-based [`crate::estimator::QuadFeatureEstimator`]).
//!
//! # Pipeline
//!
//! 1. **Crop and resize** ([`preprocess`], [`InputMapping`]): the ROI (a detector's box, clipped
//!    to the frame; the whole frame without one) is cut out of the undistorted 8-bit grey frame
//!    and resized to the model input with OpenCV `resize` (`INTER_LINEAR`). This is a **plain
//!    resize, no letterbox**: the two axes are scaled independently, so a crop whose aspect ratio
//!    differs from the input's is stretched (the mapping back is exact either way, the network
//!    just sees a stretched object). The tensor is NCHW f32 `[1, C, H, W]` in `[0, 1]`
//!    (grey / 255); a `C = 3` model gets the grey plane in all three channels. With pixel centres
//!    at integers (OpenCV's convention, also that of the camera matrix), input pixel `u` sits at
//!    frame `x = x0 + (u + 0.5) · sx − 0.5`, `sx = crop width / input width` (the same for `y`);
//!    that is how `resize` samples, so the mapping is exact.
//! 2. **Decode** the model's single output, [`KeypointOutput`]:
//!    * `heatmaps` ([`decode_heatmaps`]): `[1, K, Hh, Wh]`, one heatmap per keypoint. Per channel
//!      the argmax (first on ties, non-finite values ignored), then a sub-pixel refinement by a
//!      separable 2-D quadratic: a parabola through the peak and its two neighbours along `x`,
//!      another along `y`, each offset clamped to ±0.5 px (none on the heatmap border or where
//!      the three values are not a strict maximum). The confidence is the peak value.
//!      Heatmap pixel `i` covers input pixels `[i · s, (i + 1) · s)` with `s = input size /
//!      heatmap size` (per axis), so its centre is input `(i + 0.5) · s − 0.5`
//!      ([`heatmap_to_input`]).
//!    * `coordinates` ([`decode_coordinates`]): `[1, K, 2]` or `[1, K, 3]`, rows `(x, y)` or
//!      `(x, y, confidence)` in input pixels (pixel centres at integers); without a confidence
//!      column every finite keypoint has confidence 1.
//!
//!    A keypoint whose confidence is below [`KeypointConfig::min_confidence`] (or whose position
//!    or confidence is not finite) is **missing** ([`Keypoint::is_found`]).
//! 3. **Pose** ([`OnnxKeypointEstimator`]'s [`PoseEstimator::estimate`]): with fewer than
//!    [`KeypointConfig::min_keypoints`] found keypoints the frame gives
//!    [`VisionError::NoEstimate`] naming the missing ones. Otherwise SQPnP then
//!    Levenberg–Marquardt ([`crate::pnp::solve_pose`]; zero distortion: the frame is
//!    undistorted) on the found keypoints and their [`KeypointConfig::model_points`].
//! 4. **Covariance**: `σ² (JᵀJ)⁻¹` of `(rvec, tvec)` with `J` the reprojection Jacobian and `σ`
//!    the residual noise `sqrt(Σ r² / (2n − 6))` of
//!    [`crate::estimator::reprojection_statistics`], floored at [`MIN_SIGMA_PX`] (so a perfect
//!    fit of 4 points does not claim certainty); needs `2n − 6 ≥ 1`. Converted to the ROS
//!    convention by [`ros_covariance_from_rvec_tvec`]. Unlike the model-based estimator this
//!    assumes i.i.d. keypoint noise; the keypoints' own confidences are not used as weights.
//!
//! [`CameraEstimate::corners`] holds the **used** keypoints only (frame pixels, in model-point
//! order with the missing ones left out), so with missing keypoints it is shorter than
//! `model_points`; [`OnnxKeypointEstimator::keypoints`] gives all `K` with their confidences.

use std::path::PathBuf;

use nalgebra::{DMatrix, Matrix3, Matrix6};
use opencv::core::{self, Mat, Rect, Size, CV_8UC1};
use opencv::imgproc;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::covariance::ros_covariance_from_rvec_tvec;
use crate::estimator::{reprojection_statistics, CameraEstimate, PoseEstimator};
use crate::onnx::OnnxModel;
use crate::pnp::{solve_pose, PnpSolver};
use crate::VisionError;

/// Floor of the residual noise behind the covariance, px.
pub const MIN_SIGMA_PX: f64 = 0.05;

/// What the keypoint model's output is (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KeypointOutput {
    /// `[1, K, Hh, Wh]`: one heatmap per keypoint; the peak value is the confidence.
    Heatmaps,
    /// `[1, K, 2]` or `[1, K, 3]`: `(x, y[, confidence])` per keypoint, in input pixels.
    Coordinates,
}

impl std::fmt::Display for KeypointOutput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            KeypointOutput::Heatmaps => "heatmaps",
            KeypointOutput::Coordinates => "coordinates",
        })
    }
}

fn default_min_confidence() -> f64 {
    0.3
}

fn default_min_keypoints() -> usize {
    4
}

/// Configuration of an [`OnnxKeypointEstimator`]. `model`, `model_points` and `output` are
/// required; the input size comes from the model (its input must be static).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeypointConfig {
    /// The `.onnx` file: one float input `[1, C, H, W]` (static, `C` = 1 or 3), one float
    /// output in the `output` layout.
    pub model: PathBuf,
    /// The 3-D model point of each keypoint (m, model frame), in the model's keypoint order;
    /// their number must be the model's `K`.
    pub model_points: Vec<[f64; 3]>,
    /// The layout of the model's output.
    pub output: KeypointOutput,
    /// Keypoints whose heatmap peak (or confidence) is below this are missing.
    #[serde(default = "default_min_confidence")]
    pub min_confidence: f64,
    /// Fewest found keypoints for a pose, at least 4 and at most the number of model points.
    #[serde(default = "default_min_keypoints")]
    pub min_keypoints: usize,
}

impl KeypointConfig {
    /// A config with the defaults (`min_confidence` 0.3, `min_keypoints` 4).
    pub fn new(model: impl Into<PathBuf>, model_points: Vec<[f64; 3]>, output: KeypointOutput) -> Self {
        Self {
            model: model.into(),
            model_points,
            output,
            min_confidence: default_min_confidence(),
            min_keypoints: default_min_keypoints(),
        }
    }

    /// Checks the values; the error names the offending field.
    pub fn validate(&self) -> Result<(), VisionError> {
        let invalid = |msg: String| Err(VisionError::Invalid(format!("keypoint config: {msg}")));
        if self.model.as_os_str().is_empty() {
            return invalid("model must name an .onnx file".into());
        }
        let n = self.model_points.len();
        if n < 4 {
            return invalid(format!("model_points needs at least 4 points (one per keypoint), got {n}"));
        }
        if let Some(i) = self.model_points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return invalid(format!("model_points[{i}] = {:?} is not finite", self.model_points[i]));
        }
        if !self.min_confidence.is_finite() {
            return invalid(format!("min_confidence must be finite, got {}", self.min_confidence));
        }
        if self.min_keypoints < 4 {
            return invalid(format!("min_keypoints must be at least 4 (PnP), got {}", self.min_keypoints));
        }
        if self.min_keypoints > n {
            return invalid(format!(
                "min_keypoints ({}) exceeds the number of model_points ({n})",
                self.min_keypoints
            ));
        }
        Ok(())
    }
}

/// One decoded keypoint: a position (in whichever pixel frame the function that returned it
/// names) and its confidence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    pub x: f64,
    pub y: f64,
    /// Heatmap peak value or the model's confidence; `NaN` when the model gave nothing usable.
    pub confidence: f64,
}

impl Keypoint {
    /// Found: position and confidence finite and `confidence >= min_confidence`.
    pub fn is_found(&self, min_confidence: f64) -> bool {
        self.x.is_finite()
            && self.y.is_finite()
            && self.confidence.is_finite()
            && self.confidence >= min_confidence
    }
}

/// How the model input sits on the frame after the plain resize of a crop (see the module
/// documentation): input pixel `(u, v)` is frame pixel `(x0 + (u + 0.5) · sx − 0.5,
/// y0 + (v + 0.5) · sy − 0.5)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputMapping {
    /// `[x0, y0]`: the crop's top-left pixel in the frame.
    pub origin: [f64; 2],
    /// `[sx, sy]`: frame pixels per input pixel (crop size / input size).
    pub scale: [f64; 2],
}

impl InputMapping {
    /// The mapping of `crop` (frame pixels) resized to `input_size = [width, height]`.
    pub fn new(crop: Rect, input_size: [usize; 2]) -> Self {
        Self {
            origin: [crop.x as f64, crop.y as f64],
            scale: [crop.width as f64 / input_size[0] as f64, crop.height as f64 / input_size[1] as f64],
        }
    }

    /// Input pixel → frame pixel.
    pub fn to_frame(&self, u: f64, v: f64) -> [f64; 2] {
        [self.origin[0] + (u + 0.5) * self.scale[0] - 0.5, self.origin[1] + (v + 0.5) * self.scale[1] - 0.5]
    }

    /// Frame pixel → input pixel.
    pub fn to_input(&self, x: f64, y: f64) -> [f64; 2] {
        [(x - self.origin[0] + 0.5) / self.scale[0] - 0.5, (y - self.origin[1] + 0.5) / self.scale[1] - 0.5]
    }
}

/// Heatmap pixel coordinate `i` (fractional) → input pixel coordinate, for `stride = input size
/// / heatmap size` along that axis: `(i + 0.5) · stride − 0.5` (heatmap pixel `i` covers input
/// pixels `[i · stride, (i + 1) · stride)`).
pub fn heatmap_to_input(i: f64, stride: f64) -> f64 {
    (i + 0.5) * stride - 0.5
}

/// The vertex offset of the parabola through `(−1, minus)`, `(0, peak)`, `(1, plus)`, clamped to
/// ±0.5; 0 when the three values are not finite or `peak` is not a strict maximum of them (the
/// parabola does not open downwards).
pub fn parabola_offset(minus: f64, peak: f64, plus: f64) -> f64 {
    let curvature = minus - 2.0 * peak + plus;
    if !(minus.is_finite() && peak.is_finite() && plus.is_finite()) || curvature >= 0.0 {
        return 0.0;
    }
    (0.5 * (minus - plus) / curvature).clamp(-0.5, 0.5)
}

fn check_len(what: &str, shape: &[usize], data: &[f32]) -> Result<(), VisionError> {
    let n: usize = shape.iter().product();
    if n != data.len() {
        return Err(VisionError::Invalid(format!(
            "keypoint {what}: shape {shape:?} needs {n} values, got {}",
            data.len()
        )));
    }
    Ok(())
}

/// Decodes heatmaps `[1, K, Hh, Wh]` (row-major `data`) into `K` keypoints in **heatmap pixel**
/// coordinates (pixel centres at integers): argmax, then the separable parabola refinement (see
/// the module documentation). A channel without a finite value gives a keypoint of `NaN`s.
pub fn decode_heatmaps(shape: &[usize], data: &[f32]) -> Result<Vec<Keypoint>, VisionError> {
    if shape.len() != 4 || shape[0] != 1 || shape[2] == 0 || shape[3] == 0 {
        return Err(VisionError::Invalid(format!(
            "keypoint heatmaps: expected [1, K, Hh, Wh] with Hh, Wh > 0, got {shape:?}"
        )));
    }
    check_len("heatmaps", shape, data)?;
    let (h, w) = (shape[2], shape[3]);
    Ok(data
        .chunks_exact(h * w)
        .map(|map| {
            let mut best: Option<(usize, f32)> = None;
            for (i, &v) in map.iter().enumerate() {
                if v.is_finite() && best.is_none_or(|(_, b)| v > b) {
                    best = Some((i, v));
                }
            }
            let Some((i, peak)) = best else {
                return Keypoint { x: f64::NAN, y: f64::NAN, confidence: f64::NAN };
            };
            let (row, col) = (i / w, i % w);
            let at = |r: usize, c: usize| map[r * w + c] as f64;
            let p = peak as f64;
            let dx = if col > 0 && col + 1 < w {
                parabola_offset(at(row, col - 1), p, at(row, col + 1))
            } else {
                0.0
            };
            let dy = if row > 0 && row + 1 < h {
                parabola_offset(at(row - 1, col), p, at(row + 1, col))
            } else {
                0.0
            };
            Keypoint { x: col as f64 + dx, y: row as f64 + dy, confidence: p }
        })
        .collect())
}

/// Maps keypoints from heatmap pixels of a `heatmap_size = [Wh, Hh]` heatmap to input pixels of
/// an `input_size = [W, H]` input ([`heatmap_to_input`] per axis).
pub fn heatmap_keypoints_to_input(
    keypoints: &[Keypoint],
    heatmap_size: [usize; 2],
    input_size: [usize; 2],
) -> Vec<Keypoint> {
    let sx = input_size[0] as f64 / heatmap_size[0] as f64;
    let sy = input_size[1] as f64 / heatmap_size[1] as f64;
    keypoints
        .iter()
        .map(|k| Keypoint { x: heatmap_to_input(k.x, sx), y: heatmap_to_input(k.y, sy), ..*k })
        .collect()
}

/// Decodes a coordinates output `[1, K, 2]` (`x, y`; confidence 1) or `[1, K, 3]`
/// (`x, y, confidence`), row-major `data`, into `K` keypoints in input pixels. A row with a
/// non-finite position gets confidence `NaN` (missing).
pub fn decode_coordinates(shape: &[usize], data: &[f32]) -> Result<Vec<Keypoint>, VisionError> {
    if shape.len() != 3 || shape[0] != 1 || !(shape[2] == 2 || shape[2] == 3) {
        return Err(VisionError::Invalid(format!(
            "keypoint coordinates: expected [1, K, 2] or [1, K, 3], got {shape:?}"
        )));
    }
    check_len("coordinates", shape, data)?;
    Ok(data
        .chunks_exact(shape[2])
        .map(|row| {
            let (x, y) = (row[0] as f64, row[1] as f64);
            let c = row.get(2).map_or(1.0, |&c| c as f64);
            let confidence = if x.is_finite() && y.is_finite() { c } else { f64::NAN };
            Keypoint { x, y, confidence }
        })
        .collect())
}

/// Cuts `crop` (frame pixels, inside the frame) out of the 8-bit grey `grey`, resizes it to
/// `input_size = [width, height]` (plain resize, `INTER_LINEAR`) and returns the row-major NCHW
/// f32 tensor `[1, channels, height, width]` in `[0, 1]` (the grey plane repeated in each of the
/// `channels`) with the [`InputMapping`] back to the frame.
pub fn preprocess(
    grey: &Mat,
    crop: Rect,
    input_size: [usize; 2],
    channels: usize,
) -> Result<(Vec<f32>, InputMapping), VisionError> {
    if grey.empty() || grey.typ() != CV_8UC1 {
        let name = core::type_to_string(grey.typ()).unwrap_or_else(|_| format!("type {}", grey.typ()));
        return Err(VisionError::Invalid(format!(
            "keypoints: expects a non-empty 8-bit grey (CV_8UC1) frame, got {}{name}",
            if grey.empty() { "an empty " } else { "" }
        )));
    }
    let full = Rect::new(0, 0, grey.cols(), grey.rows());
    if crop.width <= 0 || crop.height <= 0 || (crop & full) != crop {
        return Err(VisionError::Invalid(format!(
            "keypoints: crop {crop:?} is not a non-empty part of the {}×{} frame",
            grey.cols(),
            grey.rows()
        )));
    }
    let [w, h] = input_size;
    if w == 0 || h == 0 || channels == 0 {
        return Err(VisionError::Invalid(format!(
            "keypoints: input size {input_size:?} and channels {channels} must be positive"
        )));
    }
    let sub = Mat::roi(grey, crop)?;
    let mut resized = Mat::default();
    imgproc::resize(&sub, &mut resized, Size::new(w as i32, h as i32), 0.0, 0.0, imgproc::INTER_LINEAR)?;
    let bytes = resized.data_bytes()?;
    let lut: [f32; 256] = std::array::from_fn(|v| v as f32 / 255.0);
    let plane: Vec<f32> = bytes.iter().map(|&v| lut[v as usize]).collect();
    let mut data = Vec::with_capacity(channels * plane.len());
    for _ in 0..channels {
        data.extend_from_slice(&plane);
    }
    Ok((data, InputMapping::new(crop, input_size)))
}

/// `(channels, [width, height])` of a model input shape, which must be static `[1, C, H, W]`
/// with `C` = 1 or 3.
pub fn input_layout(shape: &[i64]) -> Result<(usize, [usize; 2]), VisionError> {
    match shape {
        [1, c @ (1 | 3), h, w] if *h > 0 && *w > 0 => Ok((*c as usize, [*w as usize, *h as usize])),
        _ => Err(VisionError::Invalid(format!(
            "keypoints: the model input must be static [1, C, H, W] with C = 1 (grey) or 3, got {shape:?}"
        ))),
    }
}

/// Checks an output shape (as the model returned it) against the configured layout and the
/// number of model points `k`.
pub fn check_output_shape(shape: &[usize], output: KeypointOutput, k: usize) -> Result<(), VisionError> {
    let fits = match output {
        KeypointOutput::Heatmaps => shape.len() == 4 && shape[0] == 1 && shape[2] > 0 && shape[3] > 0,
        KeypointOutput::Coordinates => shape.len() == 3 && shape[0] == 1 && (shape[2] == 2 || shape[2] == 3),
    };
    if !fits {
        let want = match output {
            KeypointOutput::Heatmaps => "[1, K, Hh, Wh]",
            KeypointOutput::Coordinates => "[1, K, 2] or [1, K, 3]",
        };
        return Err(VisionError::Invalid(format!(
            "keypoint config: output `{output}` needs a model output {want}, the model gives {shape:?}"
        )));
    }
    if shape[1] != k {
        return Err(VisionError::Invalid(format!(
            "keypoint config: model_points has {k} points but the model gives K = {} keypoints (output {shape:?})",
            shape[1]
        )));
    }
    Ok(())
}

/// The keypoint pose stage: an ONNX keypoint model, then PnP (see the module documentation).
///
/// [`OnnxKeypointEstimator::new`] checks the config, the model's input (static `[1, C, H, W]`,
/// `C` = 1 or 3) and, with one inference on a black input, its output shape against the layout
/// and `K = model_points.len()`, so a mismatch fails at start-up, not on the first frame.
pub struct OnnxKeypointEstimator {
    config: KeypointConfig,
    model: OnnxModel,
    channels: usize,
    input_size: [usize; 2],
    output_shape: Vec<usize>,
}

impl OnnxKeypointEstimator {
    /// Loads `config.model` and checks it (see the type's documentation).
    pub fn new(config: KeypointConfig) -> Result<Self, VisionError> {
        config.validate()?;
        let mut model = OnnxModel::load(&config.model)?;
        let with_model =
            |e: VisionError| VisionError::Invalid(format!("{e} (model {})", config.model.display()));
        let (channels, input_size) = input_layout(&model.input_shape()).map_err(with_model)?;
        let [w, h] = input_size;
        let (output_shape, _) = model.run(&[1, channels, h, w], vec![0.0; channels * w * h])?;
        check_output_shape(&output_shape, config.output, config.model_points.len()).map_err(with_model)?;
        tracing::debug!(
            model = %config.model.display(), channels, ?input_size, ?output_shape, output = %config.output,
            "keypoint estimator loaded"
        );
        Ok(Self { config, model, channels, input_size, output_shape })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &KeypointConfig {
        &self.config
    }

    /// The model input `[width, height]`, pixels.
    pub fn input_size(&self) -> [usize; 2] {
        self.input_size
    }

    /// The model input's channels (1 or 3).
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// The model's output shape.
    pub fn output_shape(&self) -> &[usize] {
        &self.output_shape
    }

    /// All `K` keypoints of an 8-bit grey frame in frame pixels with their confidences, found or
    /// not (see [`Keypoint::is_found`]). `roi` is clipped to the frame; `None` is the whole frame.
    pub fn keypoints(&mut self, grey: &Mat, roi: Option<Rect>) -> Result<Vec<Keypoint>, VisionError> {
        if grey.empty() {
            return Err(VisionError::NoEstimate("empty frame".into()));
        }
        let full = Rect::new(0, 0, grey.cols(), grey.rows());
        let crop = match roi {
            Some(r) => {
                let clipped = r & full;
                if clipped.width <= 0 || clipped.height <= 0 {
                    return Err(VisionError::NoEstimate(format!("region {r:?} is outside the frame")));
                }
                clipped
            }
            None => full,
        };
        let [w, h] = self.input_size;
        let (input, mapping) = preprocess(grey, crop, self.input_size, self.channels)?;
        let (shape, data) = self.model.run(&[1, self.channels, h, w], input)?;
        if shape != self.output_shape {
            return Err(VisionError::Invalid(format!(
                "keypoints: model output {shape:?} differs from {:?} at construction",
                self.output_shape
            )));
        }
        let in_input = match self.config.output {
            KeypointOutput::Heatmaps => heatmap_keypoints_to_input(
                &decode_heatmaps(&shape, &data)?,
                [shape[3], shape[2]],
                self.input_size,
            ),
            KeypointOutput::Coordinates => decode_coordinates(&shape, &data)?,
        };
        Ok(in_input
            .into_iter()
            .map(|k| {
                let [x, y] = mapping.to_frame(k.x, k.y);
                Keypoint { x, y, confidence: k.confidence }
            })
            .collect())
    }
}

fn no_estimate(why: impl Into<String>) -> VisionError {
    VisionError::NoEstimate(why.into())
}

impl PoseEstimator for OnnxKeypointEstimator {
    /// See the module documentation; [`CameraEstimate::corners`] holds the used keypoints only.
    fn estimate(
        &mut self,
        grey: &Mat,
        k: &Matrix3<f64>,
        roi: Option<Rect>,
    ) -> Result<CameraEstimate, VisionError> {
        let keypoints = self.keypoints(grey, roi)?;
        let cfg = &self.config;
        let (mut model, mut corners, mut missing) = (Vec::new(), Vec::new(), Vec::new());
        for (i, (kp, p)) in keypoints.iter().zip(&cfg.model_points).enumerate() {
            if kp.is_found(cfg.min_confidence) {
                model.push(*p);
                corners.push([kp.x, kp.y]);
            } else {
                missing.push(format!("{i} ({:.3})", kp.confidence));
            }
        }
        let n = corners.len();
        if n < cfg.min_keypoints {
            return Err(no_estimate(format!(
                "{n} of {} keypoints found, min_keypoints is {}; missing (confidence below {}): {}",
                keypoints.len(),
                cfg.min_keypoints,
                cfg.min_confidence,
                missing.join(", ")
            )));
        }
        if 2 * n < 7 {
            return Err(no_estimate(format!(
                "{n} keypoints leave no degree of freedom for the noise (2n − 6 < 1)"
            )));
        }
        let kmat = Mat::from_slice_2d(&[
            [k[(0, 0)], k[(0, 1)], k[(0, 2)]],
            [k[(1, 0)], k[(1, 1)], k[(1, 2)]],
            [k[(2, 0)], k[(2, 1)], k[(2, 2)]],
        ])?;
        let no_dist = Mat::zeros(1, 5, core::CV_64F)?.to_mat()?;
        let pose = match solve_pose(&model, &corners, &kmat, &no_dist, PnpSolver::SqPnp) {
            Ok(pose) => pose,
            Err(VisionError::Invalid(why)) => return Err(no_estimate(why)),
            Err(e) => return Err(e),
        };
        let (rms_px, residual_sigma_px, j) =
            reprojection_statistics(&model, &corners, &pose, &kmat, &no_dist)?;
        let sigma_px = residual_sigma_px.max(MIN_SIGMA_PX);
        let jtj: DMatrix<f64> = j.transpose() * &j;
        let inv = jtj.try_inverse().ok_or_else(|| no_estimate("degenerate pose: JᵀJ is singular"))?;
        let cov_rt = Matrix6::from_fn(|r, c| sigma_px * sigma_px * inv[(r, c)]);
        let covariance = ros_covariance_from_rvec_tvec(&pose, &cov_rt);
        Ok(CameraEstimate { pose, covariance, rms_px, sigma_px, corners })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::Scalar;

    /// `[1, K, h, w]` heatmaps with a Gaussian blob of `sigma` (heatmap px) and height `peak` at
    /// each `(x, y)`.
    fn gaussian_heatmaps(
        w: usize,
        h: usize,
        blobs: &[(f64, f64, f64)],
        sigma: f64,
    ) -> (Vec<usize>, Vec<f32>) {
        let mut data = Vec::with_capacity(blobs.len() * w * h);
        for &(bx, by, peak) in blobs {
            for r in 0..h {
                for c in 0..w {
                    let d2 = (c as f64 - bx).powi(2) + (r as f64 - by).powi(2);
                    data.push((peak * (-d2 / (2.0 * sigma * sigma)).exp()) as f32);
                }
            }
        }
        (vec![1, blobs.len(), h, w], data)
    }

    #[test]
    fn gaussian_blobs_are_recovered_to_sub_pixel() {
        let mut worst: f64 = 0.0;
        for sigma in [1.0, 1.5, 2.5] {
            let blobs: Vec<(f64, f64, f64)> =
                [(20.3, 33.7), (5.0, 5.0), (40.49, 12.51), (31.25, 47.8), (2.6, 60.15), (58.9, 1.45)]
                    .iter()
                    .map(|&(x, y)| (x, y, 0.9))
                    .collect();
            let (shape, data) = gaussian_heatmaps(64, 64, &blobs, sigma);
            let kps = decode_heatmaps(&shape, &data).unwrap();
            assert_eq!(kps.len(), blobs.len());
            for (k, b) in kps.iter().zip(&blobs) {
                let err = (k.x - b.0).abs().max((k.y - b.1).abs());
                worst = worst.max(err);
                assert!(
                    err < 0.15,
                    "sigma {sigma}: blob at ({}, {}) decoded at ({}, {})",
                    b.0,
                    b.1,
                    k.x,
                    k.y
                );
                // The peak sample is within half a pixel per axis of the blob's 0.9 top.
                assert!(k.confidence > 0.6 && k.confidence <= 0.9 + 1e-6, "{k:?}");
            }
        }
        // Sub-pixel refinement is doing the work: rounding alone errs by up to 0.5 px.
        assert!(worst < 0.1, "worst {worst}");
    }

    #[test]
    fn parabola_is_exact_for_quadratics_clamped_and_flat_safe() {
        // f(x) = 1 − (x − 0.3)²: vertex at 0.3.
        let f = |x: f64| 1.0 - (x - 0.3) * (x - 0.3);
        assert!((parabola_offset(f(-1.0), f(0.0), f(1.0)) - 0.3).abs() < 1e-12);
        assert!((parabola_offset(f(-1.0 + 0.5), f(0.5), f(1.5)) + 0.2).abs() < 1e-12);
        // Equal-ish neighbours: the vertex approaches the midpoint; a vertex beyond a neighbour
        // (the peak sample is not the largest, possible only off an argmax) is clamped to ±0.5.
        assert!((parabola_offset(0.0, 1.0, 0.99) - 0.49).abs() < 1e-3);
        assert_eq!(parabola_offset(0.0, 1.0, 1.2), 0.5);
        assert_eq!(parabola_offset(1.2, 1.0, 0.0), -0.5);
        // Flat, valley and non-finite: no offset.
        assert_eq!(parabola_offset(1.0, 1.0, 1.0), 0.0);
        assert_eq!(parabola_offset(2.0, 1.0, 2.0), 0.0);
        assert_eq!(parabola_offset(f64::NAN, 1.0, 0.5), 0.0);
        // On the heatmap border there is no refinement along that axis, and the first maximum
        // wins ties.
        let mut data = vec![0.0f32; 4 * 3];
        data[4] = 0.8; // (row 1, col 0)
        data[5] = 0.4;
        data[7] = 0.8; // same value at (row 1, col 3): later, loses
        data[0] = 0.2;
        data[8] = 0.6;
        let k = decode_heatmaps(&[1, 1, 3, 4], &data).unwrap()[0];
        let dy = parabola_offset(0.2f32 as f64, 0.8f32 as f64, 0.6f32 as f64); // ≈ 0.25
        assert_eq!((k.x, k.y, k.confidence), (0.0, 1.0 + dy, 0.8f32 as f64));
        assert!((dy - 0.25).abs() < 1e-6, "{dy}");
        // A channel of NaNs is a missing keypoint; NaNs elsewhere are ignored.
        let mut data = vec![f32::NAN; 2 * 9];
        data[9 + 4] = 0.7;
        let kps = decode_heatmaps(&[1, 2, 3, 3], &data).unwrap();
        assert!(kps[0].confidence.is_nan() && !kps[0].is_found(0.0));
        assert_eq!((kps[1].x, kps[1].y), (1.0, 1.0), "NaN neighbours: no refinement");
        let err = decode_heatmaps(&[1, 2, 3, 4], &data).unwrap_err().to_string();
        assert!(err.contains("needs 24 values, got 18"), "{err}");
        let err = decode_heatmaps(&[1, 2, 9], &data).unwrap_err().to_string();
        assert!(err.contains("[1, K, Hh, Wh]"), "{err}");
    }

    #[test]
    fn heatmap_to_frame_mapping_is_exact_for_a_hand_made_case() {
        // Crop 128×64 at (100, 50) resized to a 256×128 input (sx = sy = 0.5 frame px per input
        // px); heatmaps 64×32 (stride 4).
        let mapping = InputMapping::new(Rect::new(100, 50, 128, 64), [256, 128]);
        assert_eq!(mapping, InputMapping { origin: [100.0, 50.0], scale: [0.5, 0.5] });
        assert_eq!(heatmap_to_input(0.0, 4.0), 1.5, "heatmap pixel 0 covers input 0..4, centre 1.5");
        assert_eq!(heatmap_to_input(-0.5, 4.0), -0.5, "its left edge is the input's left edge");
        let hm =
            [Keypoint { x: 10.0, y: 5.0, confidence: 1.0 }, Keypoint { x: 63.25, y: 0.5, confidence: 0.5 }];
        let input = heatmap_keypoints_to_input(&hm, [64, 32], [256, 128]);
        // 10 → 41.5, 5 → 21.5; 63.25 → 254.5, 0.5 → 3.5 (input px).
        assert_eq!((input[0].x, input[0].y, input[1].x, input[1].y), (41.5, 21.5, 254.5, 3.5));
        assert_eq!(input[1].confidence, 0.5);
        // Input → frame: x = 100 + (u + 0.5) · 0.5 − 0.5.
        assert_eq!(mapping.to_frame(41.5, 21.5), [120.5, 60.5]);
        assert_eq!(mapping.to_frame(254.5, 3.5), [227.0, 51.5]);
        assert_eq!(mapping.to_frame(-0.5, -0.5), [99.5, 49.5], "input edge = crop edge");
        assert_eq!(mapping.to_frame(255.5, 127.5), [227.5, 113.5], "far edge = crop's far edge");
        assert_eq!(mapping.to_input(120.5, 60.5), [41.5, 21.5]);
        // Anisotropic: 90×30 into 60×60 (sx = 1.5, sy = 0.5).
        let m = InputMapping::new(Rect::new(7, 3, 90, 30), [60, 60]);
        assert_eq!(m.to_frame(0.0, 0.0), [7.25, 2.75]);
        assert_eq!(m.to_frame(59.0, 59.0), [95.75, 32.25]);
    }

    #[test]
    fn preprocess_matches_the_mapping_on_a_ramp_and_replicates_grey() {
        // I(x, y) = 4x + 4y: bilinear resampling of a linear ramp is exact, so each input pixel's
        // value tells where in the frame OpenCV sampled it. Crop 32×16 at (8, 4) into 64×32.
        let mut grey = Mat::new_rows_cols_with_default(24, 48, CV_8UC1, Scalar::all(0.0)).unwrap();
        for y in 0..24 {
            for x in 0..48 {
                *grey.at_2d_mut::<u8>(y, x).unwrap() = (4 * x + 4 * y).min(255) as u8;
            }
        }
        let (t, m) = preprocess(&grey, Rect::new(8, 4, 32, 16), [64, 32], 1).unwrap();
        assert_eq!(t.len(), 64 * 32);
        assert_eq!(m.scale, [0.5, 0.5]);
        // Interior only: at the crop's border OpenCV replicates the crop's edge pixels.
        for v in 1..31 {
            for u in 1..63 {
                let [x, y] = m.to_frame(u as f64, v as f64);
                let want = 4.0 * x + 4.0 * y; // = 46 + 2u + 2v, an integer
                let got = t[v * 64 + u] as f64 * 255.0;
                assert!((got - want).abs() < 0.01, "({u}, {v}): {got} vs {want}");
            }
        }
        // 3 channels: the grey plane three times.
        let (t3, _) = preprocess(&grey, Rect::new(8, 4, 32, 16), [64, 32], 3).unwrap();
        assert_eq!(t3.len(), 3 * 64 * 32);
        assert!(t3[..2048] == t[..] && t3[2048..4096] == t[..] && t3[4096..] == t[..]);
        // Bad crops and frames are named.
        let err = preprocess(&grey, Rect::new(40, 4, 32, 16), [64, 32], 1).unwrap_err().to_string();
        assert!(err.contains("crop") && err.contains("48×24"), "{err}");
        let bgr = Mat::new_rows_cols_with_default(4, 4, core::CV_8UC3, Scalar::all(1.0)).unwrap();
        let err = preprocess(&bgr, Rect::new(0, 0, 4, 4), [8, 8], 1).unwrap_err().to_string();
        assert!(err.contains("CV_8UC1") && err.contains("CV_8UC3"), "{err}");
    }

    #[test]
    fn confidence_threshold_decides_found_and_missing() {
        let k = |confidence| Keypoint { x: 1.0, y: 2.0, confidence };
        assert!(k(0.3).is_found(0.3), "at the threshold: found");
        assert!(k(0.9).is_found(0.3));
        assert!(!k(0.2999).is_found(0.3));
        assert!(!k(f64::NAN).is_found(0.3) && !k(f64::INFINITY).is_found(0.3));
        assert!(!Keypoint { x: f64::NAN, y: 2.0, confidence: 1.0 }.is_found(0.3));
        // Through heatmap decoding: peaks 0.25 and 0.35 against the default 0.3.
        let (shape, data) = gaussian_heatmaps(16, 16, &[(4.0, 4.0, 0.25), (9.0, 9.0, 0.35)], 1.0);
        let found: Vec<bool> = decode_heatmaps(&shape, &data)
            .unwrap()
            .iter()
            .map(|k| k.is_found(default_min_confidence()))
            .collect();
        assert_eq!(found, vec![false, true]);
    }

    #[test]
    fn coordinates_layouts_decode_hand_made_tensors() {
        // [1, 3, 2]: no confidence column, confidence 1.
        let kps = decode_coordinates(&[1, 3, 2], &[10.0, 20.0, 30.5, 40.25, f32::NAN, 1.0]).unwrap();
        assert_eq!((kps[0].x, kps[0].y, kps[0].confidence), (10.0, 20.0, 1.0));
        assert_eq!((kps[1].x, kps[1].y, kps[1].confidence), (30.5, 40.25, 1.0));
        assert!(kps[2].confidence.is_nan() && !kps[2].is_found(0.0), "non-finite position: missing");
        // [1, 2, 3]: (x, y, confidence).
        let kps = decode_coordinates(&[1, 2, 3], &[1.0, 2.0, 0.75, 3.0, 4.0, 0.125]).unwrap();
        assert_eq!(
            kps,
            vec![
                Keypoint { x: 1.0, y: 2.0, confidence: 0.75 },
                Keypoint { x: 3.0, y: 4.0, confidence: 0.125 }
            ]
        );
        assert_eq!(kps.iter().map(|k| k.is_found(0.3)).collect::<Vec<_>>(), vec![true, false]);
        // Through the input mapping: crop 64×64 at (10, 20) in a 128×128 input.
        let m = InputMapping::new(Rect::new(10, 20, 64, 64), [128, 128]);
        assert_eq!(m.to_frame(kps[0].x, kps[0].y), [10.25, 20.75]);
        // Wrong shapes are named.
        for shape in [vec![1, 2, 4], vec![2, 2, 3], vec![1, 2, 3, 1]] {
            let err = decode_coordinates(&shape, &[0.0; 8]).unwrap_err().to_string();
            assert!(err.contains("[1, K, 2] or [1, K, 3]"), "{shape:?}: {err}");
        }
        let err = decode_coordinates(&[1, 2, 3], &[0.0; 5]).unwrap_err().to_string();
        assert!(err.contains("needs 6 values, got 5"), "{err}");
    }

    #[test]
    fn model_shapes_are_checked_against_the_config() {
        assert_eq!(input_layout(&[1, 1, 256, 256]).unwrap(), (1, [256, 256]));
        assert_eq!(input_layout(&[1, 3, 192, 256]).unwrap(), (3, [256, 192]));
        for bad in [vec![1, 2, 256, 256], vec![1, 1, -1, -1], vec![-1, 1, 64, 64], vec![1, 4], vec![]] {
            let err = input_layout(&bad).unwrap_err().to_string();
            assert!(err.contains("static [1, C, H, W]"), "{bad:?}: {err}");
        }
        check_output_shape(&[1, 4, 64, 64], KeypointOutput::Heatmaps, 4).unwrap();
        check_output_shape(&[1, 17, 3], KeypointOutput::Coordinates, 17).unwrap();
        check_output_shape(&[1, 17, 2], KeypointOutput::Coordinates, 17).unwrap();
        let err =
            check_output_shape(&[1, 4, 64, 64], KeypointOutput::Coordinates, 4).unwrap_err().to_string();
        assert!(err.contains("`coordinates`") && err.contains("[1, 4, 64, 64]"), "{err}");
        let err = check_output_shape(&[1, 4, 3], KeypointOutput::Heatmaps, 4).unwrap_err().to_string();
        assert!(err.contains("`heatmaps`") && err.contains("[1, K, Hh, Wh]"), "{err}");
        let err = check_output_shape(&[1, 4, 64, 64], KeypointOutput::Heatmaps, 5).unwrap_err().to_string();
        assert!(err.contains("model_points has 5") && err.contains("K = 4"), "{err}");
    }

    #[test]
    fn config_defaults_validation_and_serde() {
        let cfg: KeypointConfig = toml::from_str(
            "model = \"k.onnx\"\noutput = \"heatmaps\"\nmodel_points = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]\n",
        )
        .unwrap();
        let square = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]];
        assert_eq!(cfg, KeypointConfig::new("k.onnx", square.clone(), KeypointOutput::Heatmaps));
        assert_eq!((cfg.min_confidence, cfg.min_keypoints), (0.3, 4));
        cfg.validate().unwrap();
        let json = serde_json::to_string(&cfg).unwrap();
        assert!(json.contains("\"output\":\"heatmaps\""), "{json}");
        assert_eq!(serde_json::from_str::<KeypointConfig>(&json).unwrap(), cfg);
        let c: KeypointConfig = serde_json::from_str(
            r#"{"model": "k.onnx", "output": "coordinates", "model_points": [[0,0,0],[1,0,0],[1,1,0],[0,1,0],[0,0,1]],
                "min_confidence": 0.5, "min_keypoints": 5}"#,
        )
        .unwrap();
        assert_eq!((c.output, c.min_confidence, c.min_keypoints), (KeypointOutput::Coordinates, 0.5, 5));
        c.validate().unwrap();
        let err = serde_json::from_str::<KeypointConfig>(
            r#"{"model": "k", "output": "heatmaps", "model_points": [], "threshold": 0.3}"#,
        );
        assert!(err.unwrap_err().to_string().contains("unknown field `threshold`"));
        assert!(serde_json::from_str::<KeypointConfig>(
            r#"{"model": "k", "output": "peaks", "model_points": []}"#
        )
        .is_err());
        assert!(serde_json::from_str::<KeypointConfig>(r#"{"model": "k", "model_points": []}"#)
            .unwrap_err()
            .to_string()
            .contains("output"));

        let base = KeypointConfig::new("k.onnx", square.clone(), KeypointOutput::Heatmaps);
        let cases: Vec<(KeypointConfig, &str)> = vec![
            (KeypointConfig { model: PathBuf::new(), ..base.clone() }, "model must"),
            (
                KeypointConfig { model_points: square[..3].to_vec(), ..base.clone() },
                "model_points needs at least 4",
            ),
            (
                KeypointConfig {
                    model_points: vec![square[0], square[1], [0.0, f64::NAN, 0.0], square[3]],
                    ..base.clone()
                },
                "model_points[2]",
            ),
            (KeypointConfig { min_confidence: f64::NAN, ..base.clone() }, "min_confidence"),
            (KeypointConfig { min_keypoints: 3, ..base.clone() }, "min_keypoints must be at least 4"),
            (KeypointConfig { min_keypoints: 5, ..base.clone() }, "min_keypoints (5) exceeds"),
        ];
        for (cfg, what) in cases {
            let err = cfg.validate().unwrap_err().to_string();
            assert!(err.contains(what), "{what}: {err}");
        }
    }
}
