//! ONNX YOLO object detectors (the [`Detector`] stage), through [`crate::onnx::OnnxModel`].
//!
//! # Pipeline
//!
//! 1. **Letterbox** ([`preprocess`], [`letterbox_params`]): the 8-bit BGR or grey frame is
//!    resized (OpenCV `resize`, `INTER_LINEAR`) by one factor for both axes so that it fits the
//!    model input, centred, with grey 114 padding on the two sides that do not fit (as
//!    Ultralytics does). The input tensor is RGB, scaled to `[0, 1]`, NCHW f32 `[1, 3, H, W]`.
//! 2. **Decode** ([`decode`]): the model's single output tensor is read in one of two layouts
//!    (`A` anchors / candidate boxes, `C` classes, boxes `(cx, cy, w, h)` in letterboxed input
//!    pixels):
//!    * **YOLOv5/v7** ([`YoloLayout::V5`]): `[1, A, 5 + C]`, one row per anchor,
//!      `(cx, cy, w, h, objectness, score_0 … score_{C-1})`; score = objectness × class score.
//!    * **YOLOv8 and later** ([`YoloLayout::V8`]): `[1, 4 + C, A]`, one *column* per anchor,
//!      `(cx, cy, w, h, score_0 … score_{C-1})`; score = class score (no objectness).
//!
//!    [`YoloLayout::Auto`] picks the layout from the shape and `C` ([`resolve_layout`]). Each
//!    anchor gives at most one candidate, of its best class (no multi-label), kept when its score
//!    is strictly above the confidence threshold. Candidates with a non-finite value are skipped
//!    and counted.
//! 3. **Non-maximum suppression** ([`non_max_suppression`]): class-aware, greedy by score, in input
//!    pixels; then capped at `max_detections`.
//! 4. Boxes are mapped back to frame pixels ([`Letterbox::to_frame`]) and clipped to the frame
//!    ([`clip_box`]); boxes that are empty after clipping (wholly in the padding) are dropped.

use std::path::PathBuf;

use opencv::core::{self, Mat, Size, CV_8UC1, CV_8UC3};
use opencv::imgproc;
use opencv::prelude::*;
use serde::{Deserialize, Serialize};

use crate::detector::{Detection, Detector};
use crate::onnx::OnnxModel;
use crate::VisionError;

/// Grey level of the letterbox padding (Ultralytics' 114), on the 0‥255 scale.
pub const PAD_VALUE: u8 = 114;

/// Model input `[width, height]` in pixels when neither the config nor the model fixes it.
pub const DEFAULT_INPUT_SIZE: [u32; 2] = [640, 640];

/// Which output layout a model has (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum YoloLayout {
    /// Decided from the output shape and the number of classes ([`resolve_layout`]).
    #[default]
    Auto,
    /// YOLOv5/v7: `[1, A, 5 + C]`, score = objectness × class score.
    V5,
    /// YOLOv8 and later: `[1, 4 + C, A]`, score = class score.
    V8,
}

impl std::fmt::Display for YoloLayout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            YoloLayout::Auto => "auto",
            YoloLayout::V5 => "v5",
            YoloLayout::V8 => "v8",
        })
    }
}

fn default_conf_threshold() -> f32 {
    0.25
}

fn default_iou_threshold() -> f32 {
    0.45
}

fn default_max_detections() -> usize {
    100
}

/// Configuration of an [`OnnxYoloDetector`]. `model` and `classes` are required; the rest has
/// defaults (Ultralytics' `conf 0.25`, `iou 0.45`, 100 detections, layout `auto`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct YoloConfig {
    /// The `.onnx` file: one float input `[1, 3, H, W]`, one float output (v5 or v8 layout).
    pub model: PathBuf,
    /// Model input `[width, height]` in pixels. `None` (the default): the model's input size when
    /// its shape is static, else [`DEFAULT_INPUT_SIZE`] (640×640). When given and the model's
    /// input is static, the two must agree.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_size: Option<[u32; 2]>,
    /// Class names, in the model's class order; their number is `C`.
    pub classes: Vec<String>,
    /// Candidates with a score strictly above this are kept, in `[0, 1]`.
    #[serde(default = "default_conf_threshold")]
    pub conf_threshold: f32,
    /// Same-class boxes with an IoU above this with a better box are suppressed, in `[0, 1]`.
    #[serde(default = "default_iou_threshold")]
    pub iou_threshold: f32,
    /// Output layout of the model.
    #[serde(default)]
    pub layout: YoloLayout,
    /// At most this many detections per frame (after NMS), > 0.
    #[serde(default = "default_max_detections")]
    pub max_detections: usize,
}

impl YoloConfig {
    /// A config with the defaults for everything but the model and the class names.
    pub fn new(model: impl Into<PathBuf>, classes: Vec<String>) -> Self {
        Self {
            model: model.into(),
            input_size: None,
            classes,
            conf_threshold: default_conf_threshold(),
            iou_threshold: default_iou_threshold(),
            layout: YoloLayout::Auto,
            max_detections: default_max_detections(),
        }
    }

    /// Checks the values; the error names the offending field.
    pub fn validate(&self) -> Result<(), VisionError> {
        let invalid = |msg: String| Err(VisionError::Invalid(format!("yolo config: {msg}")));
        if self.model.as_os_str().is_empty() {
            return invalid("model must name an .onnx file".into());
        }
        if let Some([w, h]) = self.input_size {
            if w == 0 || h == 0 {
                return invalid(format!("input_size must be positive [width, height], got [{w}, {h}]"));
            }
        }
        if self.classes.is_empty() {
            return invalid("classes must not be empty (one name per model class)".into());
        }
        for (name, v) in [("conf_threshold", self.conf_threshold), ("iou_threshold", self.iou_threshold)] {
            if !(0.0..=1.0).contains(&v) {
                return invalid(format!("{name} must be in [0, 1], got {v}"));
            }
        }
        if self.max_detections == 0 {
            return invalid("max_detections must be positive".into());
        }
        Ok(())
    }
}

/// How a frame sits inside the letterboxed model input: `input = frame · scale + pad`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Letterbox {
    /// Input pixels per frame pixel (one factor for both axes).
    pub scale: f32,
    /// Padding left of the resized frame, input pixels.
    pub pad_x: f32,
    /// Padding above the resized frame, input pixels.
    pub pad_y: f32,
    /// `[width, height]` of the resized frame inside the input, pixels.
    pub resized: [u32; 2],
}

impl Letterbox {
    /// `[x_min, y_min, x_max, y_max]` from input pixels to frame pixels (not clipped).
    pub fn to_frame(&self, bbox: [f32; 4]) -> [f32; 4] {
        [
            (bbox[0] - self.pad_x) / self.scale,
            (bbox[1] - self.pad_y) / self.scale,
            (bbox[2] - self.pad_x) / self.scale,
            (bbox[3] - self.pad_y) / self.scale,
        ]
    }

    /// `[x_min, y_min, x_max, y_max]` from frame pixels to input pixels.
    pub fn to_input(&self, bbox: [f32; 4]) -> [f32; 4] {
        [
            bbox[0] * self.scale + self.pad_x,
            bbox[1] * self.scale + self.pad_y,
            bbox[2] * self.scale + self.pad_x,
            bbox[3] * self.scale + self.pad_y,
        ]
    }
}

/// The letterbox of a `frame_w`×`frame_h` frame in an `in_w`×`in_h` input (all in pixels): scale
/// `min(in_w / frame_w, in_h / frame_h)`, resized size rounded (at least 1 px), padding split
/// evenly with the odd pixel right/below (as Ultralytics). Zero sizes are treated as 1.
pub fn letterbox_params(frame_w: u32, frame_h: u32, in_w: u32, in_h: u32) -> Letterbox {
    let (fw, fh, iw, ih) = (frame_w.max(1), frame_h.max(1), in_w.max(1), in_h.max(1));
    let scale = (iw as f64 / fw as f64).min(ih as f64 / fh as f64);
    let rw = ((fw as f64 * scale).round() as u32).clamp(1, iw);
    let rh = ((fh as f64 * scale).round() as u32).clamp(1, ih);
    Letterbox {
        scale: scale as f32,
        pad_x: ((iw - rw) / 2) as f32,
        pad_y: ((ih - rh) / 2) as f32,
        resized: [rw, rh],
    }
}

/// Clips `[x_min, y_min, x_max, y_max]` to a `width`×`height` frame (pixel edges `0‥width`,
/// `0‥height`).
pub fn clip_box(bbox: [f32; 4], width: f32, height: f32) -> [f32; 4] {
    [
        bbox[0].clamp(0.0, width),
        bbox[1].clamp(0.0, height),
        bbox[2].clamp(0.0, width),
        bbox[3].clamp(0.0, height),
    ]
}

/// Checks that `frame` is a non-empty 8-bit BGR (`CV_8UC3`) or grey (`CV_8UC1`) image.
fn check_frame(frame: &Mat) -> Result<(), VisionError> {
    if frame.empty() || frame.cols() <= 0 || frame.rows() <= 0 {
        return Err(VisionError::Invalid("yolo: empty frame (no pixels)".into()));
    }
    let typ = frame.typ();
    if typ != CV_8UC3 && typ != CV_8UC1 {
        let name = core::type_to_string(typ).unwrap_or_else(|_| format!("type {typ}"));
        return Err(VisionError::Invalid(format!(
            "yolo: frame must be 8-bit BGR (CV_8UC3) or grey (CV_8UC1), got {name}"
        )));
    }
    Ok(())
}

/// Letterboxes `frame` (8-bit BGR `CV_8UC3` or grey `CV_8UC1`, replicated to 3 channels) into
/// the model input of `input_size = [width, height]` pixels. Returns the row-major NCHW f32
/// tensor `[1, 3, height, width]` (RGB, `[0, 1]`, padding 114/255) and the [`Letterbox`].
pub fn preprocess(frame: &Mat, input_size: [u32; 2]) -> Result<(Vec<f32>, Letterbox), VisionError> {
    check_frame(frame)?;
    let [in_w, in_h] = input_size;
    if in_w == 0 || in_h == 0 {
        return Err(VisionError::Invalid(format!("yolo: input size must be positive, got [{in_w}, {in_h}]")));
    }
    let lb = letterbox_params(frame.cols() as u32, frame.rows() as u32, in_w, in_h);
    let [rw, rh] = lb.resized;
    let resized;
    let src = if frame.cols() as u32 == rw && frame.rows() as u32 == rh && frame.is_continuous() {
        frame
    } else {
        let mut dst = Mat::default();
        imgproc::resize(frame, &mut dst, Size::new(rw as i32, rh as i32), 0.0, 0.0, imgproc::INTER_LINEAR)?;
        resized = dst;
        &resized
    };
    let lut: [f32; 256] = std::array::from_fn(|v| v as f32 / 255.0);
    let (in_w, in_h, rw, rh) = (in_w as usize, in_h as usize, rw as usize, rh as usize);
    let plane = in_w * in_h;
    let mut data = vec![lut[PAD_VALUE as usize]; 3 * plane];
    let (r_plane, rest) = data.split_at_mut(plane);
    let (g_plane, b_plane) = rest.split_at_mut(plane);
    let channels = src.channels() as usize;
    let bytes = src.data_bytes()?;
    let (pad_x, pad_y) = (lb.pad_x as usize, lb.pad_y as usize);
    for (y, row) in bytes.chunks_exact(rw * channels).take(rh).enumerate() {
        let base = (y + pad_y) * in_w + pad_x;
        let (r, g, b) =
            (&mut r_plane[base..base + rw], &mut g_plane[base..base + rw], &mut b_plane[base..base + rw]);
        if channels == 3 {
            for (x, px) in row.chunks_exact(3).enumerate() {
                b[x] = lut[px[0] as usize];
                g[x] = lut[px[1] as usize];
                r[x] = lut[px[2] as usize];
            }
        } else {
            for (x, &v) in row.iter().enumerate() {
                let v = lut[v as usize];
                (r[x], g[x], b[x]) = (v, v, v);
            }
        }
    }
    Ok((data, lb))
}

/// The concrete layout ([`YoloLayout::V5`] or [`YoloLayout::V8`]) of an output of `shape` with
/// `num_classes` classes. `Auto`: v5 when `shape[2] == 5 + C`, v8 when `shape[1] == 4 + C`; an
/// error when both or neither fit. An explicit layout is checked against the shape. The shape
/// must be 3-D with batch 1.
pub fn resolve_layout(
    shape: &[usize],
    layout: YoloLayout,
    num_classes: usize,
) -> Result<YoloLayout, VisionError> {
    let c = num_classes;
    if c == 0 {
        return Err(VisionError::Invalid("yolo output: the number of classes must be positive".into()));
    }
    if shape.len() != 3 {
        return Err(VisionError::Invalid(format!(
            "yolo output: expected a 3-D tensor ([1, A, 5 + C] for v5, [1, 4 + C, A] for v8), got shape {shape:?}"
        )));
    }
    if shape[0] != 1 {
        return Err(VisionError::Invalid(format!("yolo output: batch must be 1, got shape {shape:?}")));
    }
    let (fits_v5, fits_v8) = (shape[2] == 5 + c, shape[1] == 4 + c);
    match layout {
        YoloLayout::Auto => match (fits_v5, fits_v8) {
            (true, false) => Ok(YoloLayout::V5),
            (false, true) => Ok(YoloLayout::V8),
            (true, true) => Err(VisionError::Invalid(format!(
                "yolo output: shape {shape:?} with C = {c} classes fits both layouts, v5 [1, A, {}] and v8 \
                 [1, {}, A]; set layout to v5 or v8",
                5 + c,
                4 + c
            ))),
            (false, false) => Err(VisionError::Invalid(format!(
                "yolo output: shape {shape:?} fits neither layout with C = {c} classes (v5 [1, A, {}], v8 \
                 [1, {}, A]); check classes",
                5 + c,
                4 + c
            ))),
        },
        YoloLayout::V5 if !fits_v5 => Err(VisionError::Invalid(format!(
            "yolo output: layout v5 needs shape [1, A, 5 + C] = [1, A, {}] with C = {c} classes, got {shape:?}",
            5 + c
        ))),
        YoloLayout::V8 if !fits_v8 => Err(VisionError::Invalid(format!(
            "yolo output: layout v8 needs shape [1, 4 + C, A] = [1, {}, A] with C = {c} classes, got {shape:?}",
            4 + c
        ))),
        concrete => Ok(concrete),
    }
}

/// What [`decode_counted`] found.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Decoded {
    /// Candidates above the threshold, boxes `[x_min, y_min, x_max, y_max]` in input pixels, in
    /// anchor order (not suppressed).
    pub detections: Vec<Detection>,
    /// Anchors skipped because one of their values was NaN or infinite.
    pub non_finite: usize,
}

/// Decodes a raw YOLO output: `shape` and row-major `data` as the model returned them
/// (`[1, A, 5 + C]` for v5, `[1, 4 + C, A]` for v8, see the module documentation), `layout`
/// (`Auto` is resolved with [`resolve_layout`]), `num_classes = C`, and the confidence threshold
/// `conf` (candidates with a score strictly above it are kept). Each anchor gives at most one
/// candidate, of its best class (the lowest index on ties). Boxes are `[x_min, y_min, x_max,
/// y_max]` in letterboxed input pixels.
pub fn decode(
    shape: &[usize],
    data: &[f32],
    layout: YoloLayout,
    num_classes: usize,
    conf: f32,
) -> Result<Vec<Detection>, VisionError> {
    decode_counted(shape, data, layout, num_classes, conf).map(|d| d.detections)
}

/// [`decode`], also counting the anchors skipped for non-finite values.
pub fn decode_counted(
    shape: &[usize],
    data: &[f32],
    layout: YoloLayout,
    num_classes: usize,
    conf: f32,
) -> Result<Decoded, VisionError> {
    let layout = resolve_layout(shape, layout, num_classes)?;
    let n: usize = shape.iter().product();
    if data.len() != n {
        return Err(VisionError::Invalid(format!(
            "yolo output: shape {shape:?} needs {n} values, got {}",
            data.len()
        )));
    }
    // (anchors, values per anchor, index of value `k` of anchor `a`)
    let (anchors, per_anchor) = match layout {
        YoloLayout::V5 => (shape[1], shape[2]),
        _ => (shape[2], shape[1]),
    };
    let at = |a: usize, k: usize| match layout {
        YoloLayout::V5 => data[a * per_anchor + k],
        _ => data[k * anchors + a],
    };
    let first_class = if layout == YoloLayout::V5 { 5 } else { 4 };
    let mut out = Decoded::default();
    for a in 0..anchors {
        if (0..per_anchor).any(|k| !at(a, k).is_finite()) {
            out.non_finite += 1;
            continue;
        }
        let (mut class_id, mut best) = (0, f32::NEG_INFINITY);
        for c in 0..num_classes {
            let s = at(a, first_class + c);
            if s > best {
                (class_id, best) = (c, s);
            }
        }
        let score = if layout == YoloLayout::V5 { at(a, 4) * best } else { best };
        if score > conf {
            let (cx, cy, w, h) = (at(a, 0), at(a, 1), at(a, 2), at(a, 3));
            let bbox = [cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h];
            out.detections.push(Detection { class_id, score, bbox });
        }
    }
    Ok(out)
}

/// Class-aware greedy non-maximum suppression: best score first, a detection is dropped when its
/// IoU ([`Detection::iou`]) with an already kept detection of the same class is above
/// `iou_threshold`; at most `max_detections` are kept. Detections with a non-finite score or box
/// are dropped. Boxes may be in any one pixel frame. Returns the kept ones, best first.
pub fn non_max_suppression(
    mut dets: Vec<Detection>,
    iou_threshold: f32,
    max_detections: usize,
) -> Vec<Detection> {
    dets.retain(|d| d.score.is_finite() && d.bbox.iter().all(|v| v.is_finite()));
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Detection> = Vec::with_capacity(max_detections.min(dets.len()));
    for d in dets {
        if kept.len() >= max_detections {
            break;
        }
        if kept.iter().all(|k| k.class_id != d.class_id || k.iou(&d) <= iou_threshold) {
            kept.push(d);
        }
    }
    kept
}

/// The input `[width, height]` from the model's declared input shape (`-1` = dynamic) and the
/// configured size: static dimensions win and must match a configured size; dynamic ones take the
/// configured size or [`DEFAULT_INPUT_SIZE`].
fn resolve_input_size(model_shape: &[i64], configured: Option<[u32; 2]>) -> Result<[u32; 2], VisionError> {
    if model_shape.is_empty() {
        return Ok(configured.unwrap_or(DEFAULT_INPUT_SIZE));
    }
    let bad_dim = |i: usize, want: i64| model_shape[i] != -1 && model_shape[i] != want;
    if model_shape.len() != 4 || bad_dim(0, 1) || bad_dim(1, 3) {
        return Err(VisionError::Invalid(format!(
            "yolo: the model input must be [1, 3, H, W] (NCHW, RGB), got {model_shape:?}"
        )));
    }
    let wanted = configured.unwrap_or(DEFAULT_INPUT_SIZE);
    let pick = |dim: i64, want: u32| if dim > 0 { dim as u32 } else { want };
    let size = [pick(model_shape[3], wanted[0]), pick(model_shape[2], wanted[1])];
    if let Some(c) = configured {
        if c != size {
            return Err(VisionError::Invalid(format!(
                "yolo config: input_size {c:?} ([width, height]) does not match the model's static input \
                 {model_shape:?} (NCHW), i.e. [{}, {}]",
                size[0], size[1]
            )));
        }
    }
    Ok(size)
}

/// A YOLO detector running an ONNX model (v5/v7 or v8+ output layout).
///
/// [`OnnxYoloDetector::new`] checks everything it can at construction: the config, the model's
/// input shape, and, with one inference on an all-padding input, the output shape against the
/// layout and the number of classes (so `auto` is resolved once, and a wrong class list fails at
/// start-up, not on the first frame). Each frame's output is still checked while decoding.
pub struct OnnxYoloDetector {
    config: YoloConfig,
    model: OnnxModel,
    input_size: [u32; 2],
    layout: YoloLayout,
    non_finite: u64,
}

impl OnnxYoloDetector {
    /// Loads `config.model` and checks it (see the type's documentation).
    pub fn new(config: YoloConfig) -> Result<Self, VisionError> {
        config.validate()?;
        let mut model = OnnxModel::load(&config.model)?;
        let input_size = resolve_input_size(&model.input_shape(), config.input_size)?;
        let [w, h] = input_size;
        let (w, h) = (w as usize, h as usize);
        let (shape, _) = model.run(&[1, 3, h, w], vec![PAD_VALUE as f32 / 255.0; 3 * w * h])?;
        let layout = resolve_layout(&shape, config.layout, config.classes.len()).map_err(|e| {
            VisionError::Invalid(format!(
                "{e} (model {}, classes {:?})",
                config.model.display(),
                config.classes
            ))
        })?;
        tracing::debug!(model = %config.model.display(), ?input_size, %layout, ?shape, "yolo detector loaded");
        Ok(Self { config, model, input_size, layout, non_finite: 0 })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &YoloConfig {
        &self.config
    }

    /// The model input `[width, height]` in pixels actually used.
    pub fn input_size(&self) -> [u32; 2] {
        self.input_size
    }

    /// The resolved output layout (`V5` or `V8`, never `Auto`).
    pub fn layout(&self) -> YoloLayout {
        self.layout
    }

    /// The name of class `class_id`, if there is one.
    pub fn class_name(&self, class_id: usize) -> Option<&str> {
        self.config.classes.get(class_id).map(String::as_str)
    }

    /// Anchors skipped for non-finite values over all frames so far.
    pub fn non_finite_skipped(&self) -> u64 {
        self.non_finite
    }
}

impl Detector for OnnxYoloDetector {
    /// Detections in pixels of `frame` (8-bit BGR or grey), clipped to it, best first.
    fn detect(&mut self, frame: &Mat) -> Result<Vec<Detection>, VisionError> {
        let (input, lb) = preprocess(frame, self.input_size)?;
        let [w, h] = self.input_size;
        let (shape, data) = self.model.run(&[1, 3, h as usize, w as usize], input)?;
        let cfg = &self.config;
        let decoded = decode_counted(&shape, &data, self.layout, cfg.classes.len(), cfg.conf_threshold)?;
        if decoded.non_finite > 0 {
            self.non_finite += decoded.non_finite as u64;
            tracing::debug!(skipped = decoded.non_finite, "yolo: anchors with non-finite values skipped");
        }
        let (fw, fh) = (frame.cols() as f32, frame.rows() as f32);
        Ok(non_max_suppression(decoded.detections, cfg.iou_threshold, cfg.max_detections)
            .into_iter()
            .filter_map(|mut d| {
                d.bbox = clip_box(lb.to_frame(d.bbox), fw, fh);
                (d.area() > 0.0).then_some(d)
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(class_id: usize, score: f32, bbox: [f32; 4]) -> Detection {
        Detection { class_id, score, bbox }
    }

    fn close(a: [f32; 4], b: [f32; 4], tol: f32) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= tol)
    }

    /// A v5 tensor `[1, A, 5 + C]` from rows `(cx, cy, w, h, obj, scores…)`.
    fn v5(rows: &[Vec<f32>]) -> (Vec<usize>, Vec<f32>) {
        (vec![1, rows.len(), rows[0].len()], rows.concat())
    }

    /// A v8 tensor `[1, 4 + C, A]` from per-anchor columns `(cx, cy, w, h, scores…)`.
    fn v8(cols: &[Vec<f32>]) -> (Vec<usize>, Vec<f32>) {
        let (a, k) = (cols.len(), cols[0].len());
        let data = (0..k).flat_map(|r| cols.iter().map(move |c| c[r])).collect();
        (vec![1, k, a], data)
    }

    #[test]
    fn letterbox_params_centre_the_frame_and_round_trip_boxes() {
        // 1280×720 into 640×384: scale 0.5 (height would allow 0.533), 640×360, 12 px above/below.
        let lb = letterbox_params(1280, 720, 640, 384);
        assert_eq!(lb, Letterbox { scale: 0.5, pad_x: 0.0, pad_y: 12.0, resized: [640, 360] });
        // Portrait 480×640 into 640×640: scale 1, 80 px left/right.
        let lb = letterbox_params(480, 640, 640, 640);
        assert_eq!((lb.scale, lb.pad_x, lb.pad_y, lb.resized), (1.0, 80.0, 0.0, [480, 640]));
        // Odd padding: 100×51 into 64×64 → scale 0.64, 64×33 (32.64 rounded), 31 rows split 15 / 16.
        let lb = letterbox_params(100, 51, 64, 64);
        assert_eq!((lb.resized, lb.pad_x, lb.pad_y), ([64, 33], 0.0, 15.0));
        for (fw, fh, iw, ih) in
            [(1280, 720, 640, 384), (480, 640, 640, 640), (100, 51, 64, 64), (33, 97, 320, 256)]
        {
            let lb = letterbox_params(fw, fh, iw, ih);
            let bbox = [0.1 * fw as f32, 0.2 * fh as f32, 0.7 * fw as f32, 0.9 * fh as f32];
            let back = lb.to_frame(lb.to_input(bbox));
            assert!(close(back, bbox, 1e-3), "{fw}x{fh} in {iw}x{ih}: {bbox:?} -> {back:?}");
            // The whole frame lands inside the input.
            let full = lb.to_input([0.0, 0.0, fw as f32, fh as f32]);
            assert!(full[0] >= 0.0 && full[1] >= 0.0, "{full:?}");
            assert!(full[2] <= iw as f32 + 0.5 && full[3] <= ih as f32 + 0.5, "{full:?}");
        }
        assert_eq!(clip_box([-5.0, 3.0, 700.0, 900.0], 640.0, 480.0), [0.0, 3.0, 640.0, 480.0]);
    }

    #[test]
    fn preprocess_pads_grey_swaps_to_rgb_and_replicates_grey() {
        use opencv::core::{Scalar, Vec3b};
        // 4×2 BGR frame, pixel (0, 0) = B 10, G 20, R 30, into 4×4: scale 1, 1 row of padding above.
        let mut frame =
            Mat::new_rows_cols_with_default(2, 4, CV_8UC3, Scalar::new(0.0, 0.0, 255.0, 0.0)).unwrap();
        *frame.at_2d_mut::<Vec3b>(0, 0).unwrap() = Vec3b::from([10, 20, 30]);
        let (t, lb) = preprocess(&frame, [4, 4]).unwrap();
        assert_eq!((lb.scale, lb.pad_x, lb.pad_y), (1.0, 0.0, 1.0));
        assert_eq!(t.len(), 3 * 16);
        let px = |c: usize, y: usize, x: usize| t[c * 16 + y * 4 + x];
        assert_eq!(px(0, 0, 0), 114.0 / 255.0, "padding row");
        assert_eq!(px(2, 3, 3), 114.0 / 255.0, "padding row");
        assert_eq!([px(0, 1, 0), px(1, 1, 0), px(2, 1, 0)], [30.0 / 255.0, 20.0 / 255.0, 10.0 / 255.0]);
        assert_eq!([px(0, 2, 3), px(1, 2, 3), px(2, 2, 3)], [1.0, 0.0, 0.0], "pure red stays red");
        let grey = Mat::new_rows_cols_with_default(2, 4, CV_8UC1, Scalar::all(51.0)).unwrap();
        let (t, _) = preprocess(&grey, [4, 4]).unwrap();
        assert!((0..3).all(|c| t[c * 16 + 4 + 2] == 0.2), "grey replicated to R, G, B");
        // Downscaled: 8×4 → 4×2 with INTER_LINEAR averages 2×2 blocks of a constant image exactly.
        let big = Mat::new_rows_cols_with_default(4, 8, CV_8UC1, Scalar::all(200.0)).unwrap();
        let (t, lb) = preprocess(&big, [4, 4]).unwrap();
        assert_eq!((lb.scale, lb.resized), (0.5, [4, 2]));
        assert_eq!(t[4], 200.0 / 255.0);
    }

    #[test]
    fn preprocess_names_bad_frames() {
        let err = preprocess(&Mat::default(), [64, 64]).unwrap_err().to_string();
        assert!(err.contains("empty frame"), "{err}");
        let f32_frame =
            Mat::new_rows_cols_with_default(4, 4, core::CV_32FC3, opencv::core::Scalar::all(0.5)).unwrap();
        let err = preprocess(&f32_frame, [64, 64]).unwrap_err().to_string();
        assert!(err.contains("CV_8UC3") && err.contains("CV_32FC3"), "{err}");
        let four =
            Mat::new_rows_cols_with_default(4, 4, core::CV_8UC4, opencv::core::Scalar::all(1.0)).unwrap();
        assert!(preprocess(&four, [64, 64]).unwrap_err().to_string().contains("CV_8UC4"));
    }

    #[test]
    fn decode_v5_rows_scores_objectness_times_class() {
        let (shape, data) = v5(&[
            vec![50.0, 40.0, 20.0, 10.0, 0.9, 0.2, 0.8],  // class 1, 0.72
            vec![10.0, 10.0, 4.0, 4.0, 0.5, 0.4, 0.1],    // class 0, 0.2: below 0.25
            vec![100.0, 80.0, 10.0, 30.0, 1.0, 0.3, 0.3], // tie: class 0, 0.3
        ]);
        assert_eq!(shape, vec![1, 3, 7]);
        let d = decode(&shape, &data, YoloLayout::V5, 2, 0.25).unwrap();
        assert_eq!(d.len(), 2);
        assert_eq!((d[0].class_id, d[0].bbox), (1, [40.0, 35.0, 60.0, 45.0]));
        assert!((d[0].score - 0.72).abs() < 1e-6);
        assert_eq!((d[1].class_id, d[1].score, d[1].bbox), (0, 0.3, [95.0, 65.0, 105.0, 95.0]));
        // Auto picks v5 for this shape (shape[1] = 3 != 4 + 2).
        assert_eq!(decode(&shape, &data, YoloLayout::Auto, 2, 0.25).unwrap(), d);
    }

    #[test]
    fn decode_v8_columns_scores_class_only() {
        let (shape, data) = v8(&[
            vec![50.0, 40.0, 20.0, 10.0, 0.1, 0.7, 0.2], // class 1, 0.7
            vec![10.0, 10.0, 4.0, 4.0, 0.2, 0.1, 0.0],   // 0.2: below
            vec![30.0, 30.0, 2.0, 6.0, 0.0, 0.0, 0.95],  // class 2, 0.95
            vec![0.0, 0.0, 1.0, 1.0, 0.3, 0.0, 0.0],     // class 0, 0.3
        ]);
        assert_eq!(shape, vec![1, 7, 4]);
        let d = decode(&shape, &data, YoloLayout::V8, 3, 0.25).unwrap();
        let got: Vec<(usize, f32, [f32; 4])> = d.iter().map(|d| (d.class_id, d.score, d.bbox)).collect();
        assert_eq!(
            got,
            vec![
                (1, 0.7, [40.0, 35.0, 60.0, 45.0]),
                (2, 0.95, [29.0, 27.0, 31.0, 33.0]),
                (0, 0.3, [-0.5, -0.5, 0.5, 0.5])
            ]
        );
        assert_eq!(decode(&shape, &data, YoloLayout::Auto, 3, 0.25).unwrap(), d);
    }

    #[test]
    fn threshold_is_strict_and_filters_per_layout() {
        let (shape, data) = v8(&[
            vec![5.0, 5.0, 2.0, 2.0, 0.5],
            vec![5.0, 5.0, 2.0, 2.0, 0.25],
            vec![5.0, 5.0, 2.0, 2.0, 0.1],
        ]);
        let scores = |conf| -> Vec<f32> {
            decode(&shape, &data, YoloLayout::V8, 1, conf).unwrap().iter().map(|d| d.score).collect()
        };
        assert_eq!(scores(0.0), vec![0.5, 0.25, 0.1]);
        assert_eq!(scores(0.25), vec![0.5], "score == conf is not kept");
        assert_eq!(scores(0.5), Vec::<f32>::new());
        // v5: the product counts: 0.5 × 0.6 = 0.3 passes 0.25, 0.9 × 0.25 = 0.225 does not.
        let (shape, data) = v5(&[vec![5.0, 5.0, 2.0, 2.0, 0.5, 0.6], vec![5.0, 5.0, 2.0, 2.0, 0.9, 0.25]]);
        let d = decode(&shape, &data, YoloLayout::V5, 1, 0.25).unwrap();
        assert_eq!(d.len(), 1);
        assert!((d[0].score - 0.3).abs() < 1e-6, "{d:?}");
    }

    #[test]
    fn decode_skips_and_counts_non_finite_anchors() {
        let (shape, data) = v8(&[
            vec![f32::NAN, 5.0, 2.0, 2.0, 0.9],
            vec![5.0, 5.0, 2.0, 2.0, f32::NAN],
            vec![5.0, 5.0, f32::INFINITY, 2.0, 0.9],
            vec![5.0, 5.0, 2.0, 2.0, 0.8],
        ]);
        let d = decode_counted(&shape, &data, YoloLayout::V8, 1, 0.25).unwrap();
        assert_eq!(d.non_finite, 3);
        assert_eq!(d.detections, vec![det(0, 0.8, [4.0, 4.0, 6.0, 6.0])]);
        let (shape, data) =
            v5(&[vec![5.0, 5.0, 2.0, 2.0, f32::NAN, 0.9], vec![5.0, 5.0, 2.0, 2.0, 0.9, 0.9]]);
        let d = decode_counted(&shape, &data, YoloLayout::Auto, 1, 0.25).unwrap();
        assert_eq!((d.non_finite, d.detections.len()), (1, 1));
    }

    #[test]
    fn layout_resolution_names_ambiguous_and_unfit_shapes() {
        assert_eq!(resolve_layout(&[1, 25200, 85], YoloLayout::Auto, 80).unwrap(), YoloLayout::V5);
        assert_eq!(resolve_layout(&[1, 84, 8400], YoloLayout::Auto, 80).unwrap(), YoloLayout::V8);
        // [1, 6, 7] with C = 2: 7 = 5 + 2 and 6 = 4 + 2.
        let err = resolve_layout(&[1, 6, 7], YoloLayout::Auto, 2).unwrap_err().to_string();
        assert!(err.contains("both") && err.contains("[1, 6, 7]") && err.contains("C = 2"), "{err}");
        assert_eq!(resolve_layout(&[1, 6, 7], YoloLayout::V8, 2).unwrap(), YoloLayout::V8);
        let err = decode(&[1, 84, 8400], &vec![0.0; 84 * 8400], YoloLayout::Auto, 3, 0.25).unwrap_err();
        let err = err.to_string();
        assert!(err.contains("neither") && err.contains("[1, 84, 8400]") && err.contains("C = 3"), "{err}");
        let err = resolve_layout(&[1, 84, 8400], YoloLayout::V5, 80).unwrap_err().to_string();
        assert!(err.contains("layout v5") && err.contains("[1, A, 85]"), "{err}");
        let err = resolve_layout(&[1, 25200, 85], YoloLayout::V8, 80).unwrap_err().to_string();
        assert!(err.contains("layout v8") && err.contains("[1, 84, A]"), "{err}");
        let err = resolve_layout(&[2, 84, 8400], YoloLayout::Auto, 80).unwrap_err().to_string();
        assert!(err.contains("batch must be 1"), "{err}");
        let err = resolve_layout(&[84, 8400], YoloLayout::Auto, 80).unwrap_err().to_string();
        assert!(err.contains("3-D"), "{err}");
        let err = decode(&[1, 6, 3], &[0.0; 17], YoloLayout::V8, 2, 0.25).unwrap_err().to_string();
        assert!(err.contains("needs 18 values, got 17"), "{err}");
    }

    #[test]
    fn nms_suppresses_same_class_overlaps_keeps_other_classes_and_caps() {
        let a = det(0, 0.9, [0.0, 0.0, 10.0, 10.0]);
        let a_shift = det(0, 0.8, [1.0, 1.0, 11.0, 11.0]); // IoU 81/119 = 0.68 with a
        let a_other_class = det(1, 0.6, [0.0, 0.0, 10.0, 10.0]);
        let b_far = det(0, 0.5, [50.0, 50.0, 60.0, 60.0]);
        let a_edge = det(0, 0.4, [5.0, 0.0, 15.0, 10.0]); // IoU 1/3 with a: below 0.45, kept
        let input = vec![b_far, a_shift, a_edge, a_other_class, a];
        let kept = non_max_suppression(input.clone(), 0.45, 100);
        assert_eq!(kept, vec![a, a_other_class, b_far, a_edge]);
        // A lower IoU threshold also removes a_edge (IoU 1/3 > 0.3).
        assert_eq!(non_max_suppression(input.clone(), 0.3, 100), vec![a, a_other_class, b_far]);
        // The cap keeps the best ones.
        assert_eq!(non_max_suppression(input.clone(), 0.45, 2), vec![a, a_other_class]);
        // Non-finite detections are dropped rather than sorted first.
        let nan = det(0, f32::NAN, [0.0, 0.0, 1.0, 1.0]);
        assert_eq!(non_max_suppression(vec![nan, b_far], 0.45, 100), vec![b_far]);
        assert!(non_max_suppression(Vec::new(), 0.45, 100).is_empty());
    }

    #[test]
    fn config_defaults_validation_and_serde() {
        let cfg: YoloConfig = toml::from_str("model = \"m.onnx\"\nclasses = [\"plate\"]\n").unwrap();
        assert_eq!(cfg, YoloConfig::new("m.onnx", vec!["plate".into()]));
        assert_eq!((cfg.conf_threshold, cfg.iou_threshold, cfg.max_detections), (0.25, 0.45, 100));
        assert_eq!((cfg.layout, cfg.input_size), (YoloLayout::Auto, None));
        cfg.validate().unwrap();
        let cfg: YoloConfig = serde_json::from_str(
            r#"{"model": "m.onnx", "classes": ["a", "b"], "layout": "v8", "input_size": [640, 384]}"#,
        )
        .unwrap();
        assert_eq!((cfg.layout, cfg.input_size), (YoloLayout::V8, Some([640, 384])));
        let back: YoloConfig = serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
        let err = serde_json::from_str::<YoloConfig>(r#"{"model": "m", "classes": ["a"], "conf": 0.3}"#);
        assert!(err.unwrap_err().to_string().contains("unknown field `conf`"));
        assert!(serde_json::from_str::<YoloConfig>(r#"{"model": "m", "classes": ["a"], "layout": "v6"}"#)
            .is_err());

        let base = YoloConfig::new("m.onnx", vec!["a".into()]);
        let cases: Vec<(YoloConfig, &str)> = vec![
            (YoloConfig { conf_threshold: 1.5, ..base.clone() }, "conf_threshold"),
            (YoloConfig { conf_threshold: f32::NAN, ..base.clone() }, "conf_threshold"),
            (YoloConfig { iou_threshold: -0.1, ..base.clone() }, "iou_threshold"),
            (YoloConfig { input_size: Some([0, 384]), ..base.clone() }, "input_size"),
            (YoloConfig { classes: vec![], ..base.clone() }, "classes"),
            (YoloConfig { max_detections: 0, ..base.clone() }, "max_detections"),
            (YoloConfig { model: PathBuf::new(), ..base.clone() }, "model"),
        ];
        for (cfg, field) in cases {
            let err = cfg.validate().unwrap_err().to_string();
            assert!(err.contains(field), "{field}: {err}");
        }
    }

    #[test]
    fn input_size_comes_from_static_models_and_must_agree() {
        assert_eq!(resolve_input_size(&[1, 3, 384, 640], None).unwrap(), [640, 384]);
        assert_eq!(resolve_input_size(&[1, 3, 384, 640], Some([640, 384])).unwrap(), [640, 384]);
        let err = resolve_input_size(&[1, 3, 384, 640], Some([640, 640])).unwrap_err().to_string();
        assert!(err.contains("input_size") && err.contains("[640, 384]"), "{err}");
        assert_eq!(resolve_input_size(&[-1, 3, -1, -1], None).unwrap(), DEFAULT_INPUT_SIZE);
        assert_eq!(resolve_input_size(&[1, 3, -1, -1], Some([320, 256])).unwrap(), [320, 256]);
        assert_eq!(resolve_input_size(&[], Some([320, 256])).unwrap(), [320, 256]);
        assert!(resolve_input_size(&[1, 1, 384, 640], None)
            .unwrap_err()
            .to_string()
            .contains("[1, 3, H, W]"));
        assert!(resolve_input_size(&[1, 3, 384], None).is_err());
    }
}
