//! `vision.toml`: the cameras, what each looks for, and the network.
//!
//! ```toml
//! [network]                       # optional; the command-line flags override it
//! prefix = "kgrl"
//! connect = ["tcp/127.0.0.1:7447"]
//!
//! [[camera]]
//! id = "cam0"
//! calibration = "cam0.yaml"       # OpenCV YAML/XML or ROS camera_info (relative to this file)
//! extrinsics = "cam0_robot.yaml"  # robot_T_camera; or inside the calibration file
//! rate_hz = 30.0                  # pacing of file and synthetic sources
//! image_every = 10                # every 10th frame to viewers as a CameraImage (0: none)
//! image_scale = 0.5               # …downscaled by half
//! source = { kind = "v4l2", device = 0, width = 1280, height = 720 }
//!
//! [[camera.object]]
//! id = "board"
//! model = "pi_board"
//! covariance = "reprojection"     # per frame; or "window": mean and numpy.cov of the last `window`
//! window = 50
//! bias_correction = "bias.toml"   # from `vision analyze` or your own fit
//! detector = { model = "det.onnx", classes = ["plate"], class = "plate" }   # optional
//! # keypoints = { model = "kp.onnx", output = "heatmaps", model_points = [[…], …] }  # pose stage: ONNX keypoints + PnP
//! # board = "charuco:5x7:0.04:0.03:DICT_5X5_100"   # pose stage: a printed board (chessboard, charuco, aruco-grid)
//! ```

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use crate::board::{BoardEstimatorParams, BoardSpec};
use crate::calibration::{load_calibration, load_extrinsics, CameraCalibration};
use crate::estimator::EstimatorParams;
use crate::keypoints::KeypointConfig;
use crate::render::SyntheticSpec;
use crate::source::SourceSpec;
use crate::yolo::YoloConfig;
use crate::VisionError;

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    #[serde(default)]
    pub network: NetworkConfig,
    #[serde(rename = "camera", default)]
    pub cameras: Vec<CameraConfig>,
}

/// A `vision.toml` that [`VisionConfig::validate`] refuses, naming the camera or object.
#[derive(Debug, thiserror::Error)]
pub enum VisionConfigError {
    #[error("no [[camera]]")]
    NoCamera,
    #[error("{at}: {source}")]
    BadId {
        at: String,
        #[source]
        source: kgrl_protocol::KeyError,
    },
    #[error("{at} appears twice")]
    Duplicate { at: String },
    #[error("{at}: {problem}")]
    Invalid { at: String, problem: String },
}

/// Zenoh connection settings (the same meaning as every binary's connection flags).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkConfig {
    pub prefix: Option<String>,
    #[serde(default)]
    pub connect: Vec<String>,
    #[serde(default)]
    pub listen: Vec<String>,
    pub mode: Option<kgrl_session::Mode>,
    /// A Zenoh JSON5 config file (relative to the vision.toml).
    pub zenoh_config: Option<PathBuf>,
}

/// Where a camera's frames come from. Read by its `kind`, so that an error names the key that
/// is wrong (an untagged enum would only say that no variant matched).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum CameraSource {
    /// `kind = "synthetic"`: the synthetic camera (renders with this camera's calibration).
    Synthetic(SyntheticSource),
    /// `kind = "images" | "video" | "v4l2"`.
    Capture(SourceSpec),
}

impl<'de> Deserialize<'de> for CameraSource {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let table = toml::Table::deserialize(d)?;
        let value = toml::Value::Table(table);
        if value.get("kind").and_then(toml::Value::as_str) == Some("synthetic") {
            SyntheticSource::deserialize(value).map(CameraSource::Synthetic).map_err(D::Error::custom)
        } else {
            SourceSpec::deserialize(value).map(CameraSource::Capture).map_err(D::Error::custom)
        }
    }
}

/// `{ kind = "synthetic", … }` (see [`SyntheticSpec`]). Every key but `kind` is the spec's; an
/// unknown one is refused by name (serde's `flatten` would pass it over silently).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SyntheticSource {
    pub kind: SyntheticKind,
    #[serde(flatten)]
    pub spec: SyntheticSpec,
}

impl<'de> Deserialize<'de> for SyntheticSource {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let mut table = toml::Table::deserialize(d)?;
        let kind = table.remove("kind").ok_or_else(|| D::Error::missing_field("kind"))?;
        let kind = SyntheticKind::deserialize(kind).map_err(D::Error::custom)?;
        let spec = SyntheticSpec::deserialize(toml::Value::Table(table)).map_err(D::Error::custom)?;
        Ok(SyntheticSource { kind, spec })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SyntheticKind {
    Synthetic,
}

/// One camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub id: String,
    /// Frame the poses are published in (the extrinsics' parent).
    #[serde(default = "default_frame")]
    pub frame_id: String,
    pub calibration: PathBuf,
    pub extrinsics: Option<PathBuf>,
    /// `getOptimalNewCameraMatrix`'s alpha (0: only valid pixels).
    #[serde(default)]
    pub alpha: f64,
    /// Frames per second for file and synthetic sources (live cameras run at their own rate).
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    /// Publish every N-th frame as a `CameraImage` for viewers on `<prefix>/vision/<id>/image`
    /// (0: none).
    #[serde(default)]
    pub image_every: u32,
    /// Those images' size over the undistorted frame's, in (0, 1].
    #[serde(default = "default_image_scale")]
    pub image_scale: f64,
    pub source: CameraSource,
    #[serde(rename = "object", default)]
    pub objects: Vec<ObjectConfig>,
}

/// How a published pose's covariance is made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CovarianceMode {
    /// Per frame, from the reprojection Jacobian (`frames_used = 1`).
    #[default]
    Reprojection,
    /// Mean pose and `numpy.cov` of the last `window` estimates (published once the window is full).
    Window,
}

/// A detector in front of the pose stage: `class` and the [`YoloConfig`] keys in one table; an
/// unknown key is refused by name (serde's `flatten` would pass it over silently).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DetectorConfig {
    /// The class whose best box the pose stage searches.
    pub class: String,
    #[serde(flatten)]
    pub yolo: YoloConfig,
}

impl<'de> Deserialize<'de> for DetectorConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let mut table = toml::Table::deserialize(d)?;
        let class = table.remove("class").ok_or_else(|| D::Error::missing_field("class"))?;
        let class = String::deserialize(class).map_err(D::Error::custom)?;
        let yolo = YoloConfig::deserialize(toml::Value::Table(table)).map_err(D::Error::custom)?;
        Ok(DetectorConfig { class, yolo })
    }
}

/// One object a camera looks for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectConfig {
    pub id: String,
    #[serde(default = "default_model")]
    pub model: String,
    #[serde(default)]
    pub covariance: CovarianceMode,
    #[serde(default = "default_window")]
    pub window: usize,
    pub bias_correction: Option<PathBuf>,
    pub detector: Option<DetectorConfig>,
    /// Tuning of the markerless estimator (the default pose stage).
    #[serde(default)]
    pub estimator: EstimatorParams,
    /// Use an ONNX keypoint model + PnP as the pose stage instead of the markerless estimator.
    pub keypoints: Option<KeypointConfig>,
    /// Use a printed board as the target instead (`"chessboard:9x6:0.025"`,
    /// `"charuco:5x7:0.04:0.03:DICT_5X5_100"`, `"aruco-grid:4x5:0.04:0.01:DICT_6X6_250"`; see
    /// [`crate::board`]): the pose stage is then the [`crate::board::BoardEstimator`].
    pub board: Option<BoardSpec>,
    /// Tuning of the board estimator.
    #[serde(default)]
    pub board_estimator: BoardEstimatorParams,
}

fn default_frame() -> String {
    "robot_base".into()
}
fn default_rate() -> f64 {
    30.0
}
fn default_image_scale() -> f64 {
    0.5
}
fn default_model() -> String {
    "pi_board".into()
}
fn default_window() -> usize {
    50
}

impl VisionConfig {
    /// Reads and checks `path`; relative paths inside are resolved against its folder.
    pub fn load(path: &Path) -> Result<Self, VisionError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| VisionError::Invalid(format!("vision config {}: {e}", path.display())))?;
        let mut cfg: Self = toml::from_str(&text)
            .map_err(|e| VisionError::Invalid(format!("vision config {}: {e}", path.display())))?;
        let base = path.parent().unwrap_or(Path::new("."));
        cfg.resolve(base);
        cfg.validate().map_err(|e| VisionError::Invalid(format!("vision config {}: {e}", path.display())))?;
        Ok(cfg)
    }

    fn resolve(&mut self, base: &Path) {
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        if let Some(z) = &mut self.network.zenoh_config {
            fix(z);
        }
        for c in &mut self.cameras {
            fix(&mut c.calibration);
            if let Some(e) = &mut c.extrinsics {
                fix(e);
            }
            match &mut c.source {
                CameraSource::Synthetic(s) => {
                    if s.spec.model.ends_with(".obj") || s.spec.model.ends_with(".ply") {
                        s.spec.model = base.join(&s.spec.model).display().to_string();
                    }
                }
                CameraSource::Capture(SourceSpec::Images { path, .. } | SourceSpec::Video { path }) => {
                    fix(path)
                }
                CameraSource::Capture(_) => {}
            }
            for o in &mut c.objects {
                if let Some(b) = &mut o.bias_correction {
                    fix(b);
                }
                if let Some(d) = &mut o.detector {
                    fix(&mut d.yolo.model);
                }
                if let Some(k) = &mut o.keypoints {
                    fix(&mut k.model);
                }
            }
        }
    }

    /// Checks ids, rates and windows (files are checked when opened).
    pub fn validate(&self) -> Result<(), VisionConfigError> {
        use VisionConfigError as E;
        if self.cameras.is_empty() {
            return Err(E::NoCamera);
        }
        let mut ids = std::collections::HashSet::new();
        for c in &self.cameras {
            kgrl_protocol::KeySpace::default()
                .vision_target(&c.id, "x")
                .map_err(|source| E::BadId { at: format!("camera id `{}`", c.id), source })?;
            if !ids.insert(&c.id) {
                return Err(E::Duplicate { at: format!("camera id `{}`", c.id) });
            }
            let at = || format!("camera `{}`", c.id);
            if !(c.rate_hz.is_finite() && c.rate_hz > 0.0) {
                return Err(E::Invalid {
                    at: at(),
                    problem: format!("rate_hz must be > 0, got {}", c.rate_hz),
                });
            }
            if !(0.0..=1.0).contains(&c.alpha) {
                return Err(E::Invalid {
                    at: at(),
                    problem: format!("alpha must be in [0, 1], got {}", c.alpha),
                });
            }
            if !(c.image_scale > 0.0 && c.image_scale <= 1.0) {
                return Err(E::Invalid {
                    at: at(),
                    problem: format!("image_scale must be in (0, 1], got {}", c.image_scale),
                });
            }
            if c.objects.is_empty() {
                return Err(E::Invalid { at: at(), problem: "no [[camera.object]]".into() });
            }
            let mut oids = std::collections::HashSet::new();
            for o in &c.objects {
                kgrl_protocol::KeySpace::default().vision_target("x", &o.id).map_err(|source| E::BadId {
                    at: format!("camera `{}`, object id `{}`", c.id, o.id),
                    source,
                })?;
                if !oids.insert(&o.id) {
                    return Err(E::Duplicate { at: format!("camera `{}`: object id `{}`", c.id, o.id) });
                }
                let at = || format!("camera `{}`, object `{}`", c.id, o.id);
                if o.window < 2 {
                    return Err(E::Invalid { at: at(), problem: "window must be ≥ 2".into() });
                }
                if o.board.is_some() && o.keypoints.is_some() {
                    return Err(E::Invalid {
                        at: at(),
                        problem: "`board` and `keypoints` are two pose stages; give one".into(),
                    });
                }
                if o.board.is_some() && matches!(c.source, CameraSource::Synthetic(_)) {
                    return Err(E::Invalid {
                        at: at(),
                        problem: "the synthetic camera renders a model, not a printed board; \
                                  a `board` needs frames of a real board (images, video or v4l2)"
                            .into(),
                    });
                }
                if let Some(d) = &o.detector {
                    if !d.yolo.classes.contains(&d.class) {
                        return Err(E::Invalid {
                            at: at(),
                            problem: format!(
                                "detector class `{}` is not in its classes {:?}",
                                d.class, d.yolo.classes
                            ),
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

impl CameraConfig {
    /// The calibration with the extrinsics resolved: `extrinsics` file, else `robot_T_camera` in
    /// the calibration file; a camera without either is refused (poses would be in an unknown
    /// frame).
    pub fn load_calibration(&self) -> Result<(CameraCalibration, Isometry3<f64>), VisionError> {
        let calib = load_calibration(&self.calibration)?;
        let robot_from_camera = match (&self.extrinsics, calib.robot_from_camera) {
            (Some(p), _) => load_extrinsics(p)?,
            (None, Some(e)) => e,
            (None, None) => {
                return Err(VisionError::Invalid(format!(
                    "camera `{}`: no extrinsics (set `extrinsics = \"…\"` or put robot_T_camera in {})",
                    self.id,
                    self.calibration.display()
                )))
            }
        };
        Ok((calib, robot_from_camera))
    }
}
