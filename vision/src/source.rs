//! Frame providers: the first stage of the pipeline.
//!
//! A [`FrameSource`] hands out [`Frame`]s until its stream ends (`Ok(None)`; a live camera never
//! ends). Implementations here:
//!
//! * [`ImageFiles`]: one image file or a folder of images (read in file-name order), optionally
//!   looping.
//! * [`VideoSource`]: a video file, or a V4L2 camera (`/dev/videoN` or a bare index `N`) through
//!   OpenCV's `VideoCapture`, with an optional requested size and frame rate.
//!
//! [`SourceSpec`] is the serde form of a source for configuration files (`kind = "images"`,
//! `"video"` or `"v4l2"`); [`open_source`] opens one. Frames are 8-bit BGR `Mat`s
//! (`CV_8UC3`), as `imread(IMREAD_COLOR)` and `VideoCapture` give them.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use opencv::core::Mat;
use opencv::prelude::*;
use opencv::{imgcodecs, videoio};
use serde::{Deserialize, Deserializer, Serialize};

use crate::VisionError;

/// Extensions (lower case) that [`ImageFiles`] picks up in a folder.
pub const IMAGE_EXTENSIONS: [&str; 6] = ["png", "jpg", "jpeg", "bmp", "tif", "tiff"];

/// One frame of a stream.
#[derive(Debug)]
pub struct Frame {
    /// The image, 8-bit BGR (`CV_8UC3`).
    pub image: Mat,
    /// Capture time: nanoseconds since the UNIX epoch, wall clock when the frame was read
    /// (files) or grabbed (video, cameras).
    pub stamp_ns: u64,
    /// Position in the stream: 0 for the first frame, +1 per frame (it keeps counting when a
    /// looping source restarts).
    pub index: u64,
}

/// A stream of frames.
pub trait FrameSource: Send {
    /// The next frame; `Ok(None)` at the end of the stream (and on every later call).
    fn next_frame(&mut self) -> Result<Option<Frame>, VisionError>;
    /// A one-line description for logs ("images: /data/run3 (120 files)").
    fn describe(&self) -> String;
}

/// Wall-clock time in nanoseconds since the UNIX epoch.
pub fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

fn has_image_extension(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// Frames from image files: one file, or every image (see [`IMAGE_EXTENSIONS`], any case) of a
/// folder sorted by file name; sub-folders and other files are ignored. A file that does not
/// decode is an error naming it, not a skipped frame.
#[derive(Debug)]
pub struct ImageFiles {
    root: PathBuf,
    files: Vec<PathBuf>,
    next: usize,
    index: u64,
    looping: bool,
}

impl ImageFiles {
    /// Opens one image file or a folder of images. A missing path or a folder without images is
    /// an error.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, VisionError> {
        let root = path.as_ref().to_path_buf();
        let files = if root.is_dir() {
            let entries = std::fs::read_dir(&root).map_err(|e| {
                VisionError::Invalid(format!("images: cannot list folder {}: {e}", root.display()))
            })?;
            let mut files = Vec::new();
            for entry in entries {
                let entry = entry.map_err(|e| {
                    VisionError::Invalid(format!("images: cannot list folder {}: {e}", root.display()))
                })?;
                let p = entry.path();
                if p.is_file() && has_image_extension(&p) {
                    files.push(p);
                }
            }
            if files.is_empty() {
                return Err(VisionError::Invalid(format!(
                    "images: folder {} holds no images ({})",
                    root.display(),
                    IMAGE_EXTENSIONS.join(", ")
                )));
            }
            files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
            files
        } else if root.is_file() {
            vec![root.clone()]
        } else {
            return Err(VisionError::Invalid(format!("images: {} does not exist", root.display())));
        };
        Ok(Self { root, files, next: 0, index: 0, looping: false })
    }

    /// Whether to restart at the first file after the last (default: no; the stream ends).
    pub fn looping(mut self, looping: bool) -> Self {
        self.looping = looping;
        self
    }

    /// The files in reading order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
}

impl FrameSource for ImageFiles {
    fn next_frame(&mut self) -> Result<Option<Frame>, VisionError> {
        if self.next == self.files.len() {
            if !self.looping {
                return Ok(None);
            }
            self.next = 0;
        }
        let file = &self.files[self.next];
        let stamp_ns = now_ns();
        let image = imgcodecs::imread(file, imgcodecs::IMREAD_COLOR)?;
        if image.empty() {
            return Err(VisionError::Invalid(format!("images: cannot decode {}", file.display())));
        }
        self.next += 1;
        let index = self.index;
        self.index += 1;
        Ok(Some(Frame { image, stamp_ns, index }))
    }

    fn describe(&self) -> String {
        let n = self.files.len();
        let looping = if self.looping { ", looping" } else { "" };
        format!("images: {} ({n} file{}{looping})", self.root.display(), if n == 1 { "" } else { "s" })
    }
}

/// Requested capture settings of a camera; `None` leaves the device's default. The device may
/// give something else: what it gave is logged (and in [`VideoSource::describe`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CaptureSettings {
    /// Frame width, pixels.
    pub width: Option<u32>,
    /// Frame height, pixels.
    pub height: Option<u32>,
    /// Frames per second.
    pub fps: Option<f64>,
}

impl CaptureSettings {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// Where a [`VideoSource`] reads from.
#[derive(Debug, Clone, PartialEq)]
enum Origin {
    File(PathBuf),
    Camera(String),
}

/// Frames from a video file or a V4L2 camera through OpenCV's `VideoCapture`.
pub struct VideoSource {
    capture: videoio::VideoCapture,
    origin: Origin,
    index: u64,
    ended: bool,
    /// What the device reports after opening: (width, height, fps).
    actual: (f64, f64, f64),
}

impl std::fmt::Debug for VideoSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoSource").field("origin", &self.origin).field("index", &self.index).finish()
    }
}

/// `/dev/videoN (index N)` for an index, the path otherwise.
fn camera_name(dev: &str) -> String {
    match dev.parse::<i32>() {
        Ok(i) => format!("/dev/video{i} (index {i})"),
        Err(_) => dev.to_string(),
    }
}

/// Whether `spec` names a camera: a bare integer or a path under `/dev/`.
fn is_camera_spec(spec: &str) -> bool {
    let spec = spec.trim();
    spec.parse::<i64>().is_ok() || spec.starts_with("/dev/")
}

impl VideoSource {
    /// Opens a video file or a camera with the device's default settings
    /// (see [`VideoSource::open_with`]).
    pub fn open(spec: &str) -> Result<Self, VisionError> {
        Self::open_with(spec, CaptureSettings::default())
    }

    /// Opens `spec`: a bare integer `N` is V4L2 camera `/dev/videoN`; a path under `/dev/` (e.g.
    /// `/dev/video0`, `/dev/v4l/by-id/…`) is a V4L2 camera; anything else is a video file
    /// (any backend OpenCV has: FFmpeg, GStreamer, its own MJPEG AVI reader). `settings` apply to
    /// cameras only; giving them for a file is an error.
    pub fn open_with(spec: &str, settings: CaptureSettings) -> Result<Self, VisionError> {
        let trimmed = spec.trim();
        let origin = if is_camera_spec(trimmed) {
            if trimmed.parse::<i64>().is_ok_and(|i| i < 0 || i > i64::from(i32::MAX)) {
                return Err(VisionError::Invalid(format!(
                    "video: `{spec}` is not a camera index (expected N ≥ 0 or /dev/videoN)"
                )));
            }
            Origin::Camera(trimmed.to_string())
        } else {
            Origin::File(PathBuf::from(spec))
        };
        Self::open_origin(origin, settings)
    }

    /// Opens a video file (never taken for a camera, whatever its name).
    pub fn open_file(path: impl AsRef<Path>) -> Result<Self, VisionError> {
        Self::open_origin(Origin::File(path.as_ref().to_path_buf()), CaptureSettings::default())
    }

    fn open_origin(origin: Origin, settings: CaptureSettings) -> Result<Self, VisionError> {
        let mut capture = match &origin {
            Origin::Camera(dev) => match dev.parse::<i32>() {
                Ok(index) => videoio::VideoCapture::new(index, videoio::CAP_V4L2)?,
                Err(_) => videoio::VideoCapture::from_file(dev, videoio::CAP_V4L2)?,
            },
            Origin::File(path) => {
                if !path.is_file() {
                    return Err(VisionError::Invalid(format!(
                        "video: file {} does not exist",
                        path.display()
                    )));
                }
                if !settings.is_default() {
                    return Err(VisionError::Invalid(format!(
                        "video: {} is a file; width, height and fps apply to cameras only",
                        path.display()
                    )));
                }
                videoio::VideoCapture::from_file(path, videoio::CAP_ANY)?
            }
        };
        if !capture.is_opened()? {
            return Err(VisionError::Invalid(match &origin {
                Origin::Camera(dev) => format!("video: cannot open V4L2 camera {}", camera_name(dev)),
                Origin::File(path) => format!("video: cannot open video file {}", path.display()),
            }));
        }
        if let Origin::Camera(dev) = &origin {
            let requests = [
                (videoio::CAP_PROP_FRAME_WIDTH, settings.width.map(f64::from), "width"),
                (videoio::CAP_PROP_FRAME_HEIGHT, settings.height.map(f64::from), "height"),
                (videoio::CAP_PROP_FPS, settings.fps, "fps"),
            ];
            for (prop, value, name) in requests {
                if let Some(v) = value {
                    if !capture.set(prop, v)? {
                        tracing::warn!("{dev}: the device refused {name} = {v}");
                    }
                }
            }
        }
        let actual = (
            capture.get(videoio::CAP_PROP_FRAME_WIDTH)?,
            capture.get(videoio::CAP_PROP_FRAME_HEIGHT)?,
            capture.get(videoio::CAP_PROP_FPS)?,
        );
        let backend = capture.get_backend_name().unwrap_or_else(|_| "?".into());
        match &origin {
            Origin::Camera(dev) => {
                tracing::info!(
                    "{dev}: V4L2 camera opened ({backend}), {}×{} @ {} fps (requested {:?}×{:?} @ {:?})",
                    actual.0,
                    actual.1,
                    actual.2,
                    settings.width,
                    settings.height,
                    settings.fps
                );
                let mismatch = |req: Option<f64>, got: f64| req.is_some_and(|r| (r - got).abs() > 1e-3);
                if mismatch(settings.width.map(f64::from), actual.0)
                    || mismatch(settings.height.map(f64::from), actual.1)
                    || mismatch(settings.fps, actual.2)
                {
                    tracing::warn!("{dev}: the camera does not deliver the requested mode");
                }
            }
            Origin::File(path) => {
                tracing::info!(
                    "{}: video opened ({backend}), {}×{} @ {} fps",
                    path.display(),
                    actual.0,
                    actual.1,
                    actual.2
                );
            }
        }
        Ok(Self { capture, origin, index: 0, ended: false, actual })
    }

    /// Whether this reads a live camera (never ends) rather than a file.
    pub fn is_camera(&self) -> bool {
        matches!(self.origin, Origin::Camera(_))
    }

    /// Frame size `(width, height)` in pixels and rate (fps) that the backend reported on opening
    /// (0 where it does not know).
    pub fn reported_mode(&self) -> (f64, f64, f64) {
        self.actual
    }
}

impl FrameSource for VideoSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, VisionError> {
        if self.ended {
            return Ok(None);
        }
        let grabbed = self.capture.grab()?;
        let stamp_ns = now_ns();
        if !grabbed {
            return match &self.origin {
                Origin::File(_) => {
                    self.ended = true;
                    Ok(None)
                }
                Origin::Camera(dev) => {
                    Err(VisionError::Invalid(format!("video: V4L2 camera {dev} delivered no frame")))
                }
            };
        }
        let mut image = Mat::default();
        if !self.capture.retrieve(&mut image, 0)? || image.empty() {
            return Err(VisionError::Invalid(format!(
                "video: {}: frame {} could not be decoded",
                self.describe(),
                self.index
            )));
        }
        let index = self.index;
        self.index += 1;
        Ok(Some(Frame { image, stamp_ns, index }))
    }

    fn describe(&self) -> String {
        let (w, h, fps) = self.actual;
        match &self.origin {
            Origin::File(p) => format!("video file: {} ({w}×{h} @ {fps} fps)", p.display()),
            Origin::Camera(dev) => format!("v4l2 camera: {dev} ({w}×{h} @ {fps} fps)"),
        }
    }
}

/// A frame source in configuration files, tagged by `kind`:
///
/// ```toml
/// [source]
/// kind = "images"        # or "video", "v4l2"
/// path = "data/run3"     # images: a file or a folder; video: a file
/// looping = true         # images only; default false
/// # v4l2: device = 0 or "/dev/video0"; width, height (pixels), fps: optional requests
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SourceSpec {
    /// [`ImageFiles`]: one image file or a folder of images.
    Images {
        path: PathBuf,
        #[serde(default)]
        looping: bool,
    },
    /// [`VideoSource`] on a video file.
    Video { path: PathBuf },
    /// [`VideoSource`] on a V4L2 camera: `device` is an index (`0`) or a path (`/dev/video0`).
    V4l2 {
        #[serde(deserialize_with = "string_or_index")]
        device: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        width: Option<u32>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        height: Option<u32>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        fps: Option<f64>,
    },
}

fn string_or_index<'de, D: Deserializer<'de>>(d: D) -> Result<String, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Device {
        Index(u32),
        Path(String),
    }
    Ok(match Device::deserialize(d)? {
        Device::Index(i) => i.to_string(),
        Device::Path(p) => p,
    })
}

/// Opens the source that `spec` describes.
pub fn open_source(spec: &SourceSpec) -> Result<Box<dyn FrameSource>, VisionError> {
    Ok(match spec {
        SourceSpec::Images { path, looping } => Box::new(ImageFiles::open(path)?.looping(*looping)),
        SourceSpec::Video { path } => Box::new(VideoSource::open_file(path)?),
        SourceSpec::V4l2 { device, width, height, fps } => {
            if !is_camera_spec(device) {
                return Err(VisionError::Invalid(format!(
                    "v4l2: device `{device}` is neither an index nor a /dev/ path"
                )));
            }
            Box::new(VideoSource::open_with(
                device,
                CaptureSettings { width: *width, height: *height, fps: *fps },
            )?)
        }
    })
}
