//! The synthetic camera: renders a [`TargetModel`] at a known pose through a pinhole camera with
//! lens distortion, lighting changes and sensor noise, so that every stage of the pipeline can be
//! tested against ground truth.
//!
//! Rendering is flat-shaded polygons with back faces culled, painted in mesh order for layered
//! models (convex parts stacked bottom-up, like the built-in board on its plate: exact) and far to
//! near by centroid depth otherwise (painter's algorithm). Every polygon edge
//! is subdivided before projection so that lens distortion bends straight edges as a real lens
//! does. Pixels get their exact area coverage (4× supersampling, box-filtered down), then a
//! Gaussian blur (optics), illumination changes and additive Gaussian sensor noise.

use nalgebra::{Isometry3, Point3, Vector3};
use opencv::core::{Mat, Point, Point3d, Scalar, Size, Vector, CV_32FC3, CV_8UC3};
use opencv::prelude::*;
use opencv::{calib3d, core, imgproc};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::camera::PinholeCamera;
use crate::geometry::pose_from_isometry;
use crate::model::TargetModel;
use crate::VisionError;

/// How the synthetic images vary from frame to frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RenderSettings {
    /// Std of the additive Gaussian sensor noise, 8-bit grey levels.
    pub noise_std: f64,
    /// Std of the optical blur, px (0 = none).
    pub blur_sigma_px: f64,
    /// Per-frame global illumination gain drawn uniformly from `[1 − g, 1 + g]`.
    pub gain_jitter: f64,
    /// Linear illumination fall-off across the image: gain `1 ± gradient` from left to right.
    pub gradient: f64,
    /// Background (table) colour, BGR in `[0, 1]`.
    pub background: [f64; 3],
    /// Light direction in the camera frame (towards the light; normalised internally).
    pub light_dir: [f64; 3],
    /// Ambient share of the shading (`ambient + (1 − ambient)·max(0, n·l)`).
    pub ambient: f64,
    /// Edge subdivisions per polygon side (distortion bends edges).
    pub subdivisions: usize,
    /// Per-frame scatter of the rendered pose: Gaussian translation noise, std per axis of the
    /// camera frame (`x` right, `y` down, `z` along the optical axis), mm. Zero by default. A
    /// renderer of a still scene has none of a real camera's frame-to-frame error sources (depth
    /// noise, specular highlights, changing segmentation); this stands in for them when a study
    /// needs a camera with a given error level (the insertion's R2 sets the thesis's). The
    /// ground truth stays the nominal pose.
    pub pose_jitter_mm: [f64; 3],
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self {
            noise_std: 2.0,
            blur_sigma_px: 0.7,
            gain_jitter: 0.08,
            gradient: 0.12,
            background: [0.22, 0.21, 0.20],
            light_dir: [-0.3, -0.6, -1.0],
            ambient: 0.45,
            subdivisions: 16,
            pose_jitter_mm: [0.0; 3],
        }
    }
}

/// Renders a target model (see the module docs). Frames are 8-bit BGR of the camera's size.
pub struct SyntheticCamera {
    camera: PinholeCamera,
    k: Mat,
    dist: Mat,
    model: TargetModel,
    settings: RenderSettings,
    rng: ChaCha8Rng,
    cv_rng: core::RNG,
    gradient: Mat,
}

impl SyntheticCamera {
    /// A camera with `camera`'s intrinsics and distortion; `seed` fixes the noise and lighting.
    pub fn new(
        camera: PinholeCamera,
        model: TargetModel,
        settings: RenderSettings,
        seed: u64,
    ) -> Result<Self, VisionError> {
        camera.validate()?;
        model.mesh.validate()?;
        if !(settings.noise_std >= 0.0 && settings.blur_sigma_px >= 0.0 && settings.gain_jitter >= 0.0) {
            return Err(VisionError::Invalid("render: noise, blur and gain jitter must be ≥ 0".into()));
        }
        if settings.subdivisions == 0 {
            return Err(VisionError::Invalid("render: subdivisions must be ≥ 1".into()));
        }
        if !settings.pose_jitter_mm.iter().all(|j| j.is_finite() && *j >= 0.0) {
            return Err(VisionError::Invalid(format!(
                "render: pose_jitter_mm must be finite and ≥ 0, got {:?}",
                settings.pose_jitter_mm
            )));
        }
        let (w, h) = camera.size;
        // Illumination gradient, left to right.
        let mut gradient = Mat::new_rows_cols_with_default(h, w, CV_32FC3, Scalar::all(1.0))?;
        for x in 0..w {
            let g = 1.0 + settings.gradient * (2.0 * x as f64 / (w - 1).max(1) as f64 - 1.0);
            let mut col = gradient.col_mut(x)?;
            col.set_to(&Scalar::all(g), &core::no_array())?;
        }
        Ok(Self {
            k: camera.k_matrix()?,
            dist: camera.dist_coeffs()?,
            camera,
            model,
            settings,
            rng: ChaCha8Rng::seed_from_u64(seed),
            cv_rng: core::RNG::new(seed ^ 0x5eed)?,
            gradient,
        })
    }

    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    pub fn model(&self) -> &TargetModel {
        &self.model
    }

    /// Renders the model at `camera_from_model` (metres). Draws fresh lighting and noise (and
    /// the pose jitter, when set).
    pub fn render(&mut self, camera_from_model: &Isometry3<f64>) -> Result<Mat, VisionError> {
        let jittered;
        let camera_from_model = if self.settings.pose_jitter_mm.iter().any(|&j| j > 0.0) {
            let j = self.settings.pose_jitter_mm;
            let mut d = Vector3::zeros();
            for i in 0..3 {
                d[i] = j[i] * 1e-3 * self.rng.sample::<f64, _>(rand_distr::StandardNormal);
            }
            jittered = nalgebra::Translation3::from(d) * camera_from_model;
            &jittered
        } else {
            camera_from_model
        };
        let (w, h) = self.camera.size;
        let s = &self.settings;
        let bg = Scalar::new(s.background[0] * 255.0, s.background[1] * 255.0, s.background[2] * 255.0, 0.0);
        let mut canvas = Mat::new_rows_cols_with_default(h, w, CV_8UC3, bg)?;
        let light = Vector3::from(s.light_dir).normalize();

        // Visible faces with their depth and shade.
        let mesh = &self.model.mesh;
        let cam_pts: Vec<Point3<f64>> =
            mesh.vertices.iter().map(|v| camera_from_model * Point3::from(*v)).collect();
        let mut visible: Vec<(f64, usize, [f64; 3])> = Vec::new();
        for (i, f) in mesh.faces.iter().enumerate() {
            let p: Vec<&Point3<f64>> = f.vertices.iter().map(|&k| &cam_pts[k]).collect();
            if p.iter().any(|q| q.z < 0.01) {
                continue; // behind or too close to the camera: not drawn
            }
            // Newell normal (robust for any planar polygon).
            let mut n = Vector3::zeros();
            for j in 0..p.len() {
                let (a, b) = (p[j], p[(j + 1) % p.len()]);
                n += Vector3::new(
                    (a.y - b.y) * (a.z + b.z),
                    (a.z - b.z) * (a.x + b.x),
                    (a.x - b.x) * (a.y + b.y),
                );
            }
            let centroid = p.iter().map(|q| q.coords).sum::<Vector3<f64>>() / p.len() as f64;
            if n.norm() < 1e-15 || n.dot(&centroid) >= 0.0 {
                continue; // degenerate or facing away
            }
            let n = n.normalize();
            let lambert = s.ambient + (1.0 - s.ambient) * n.dot(&light).max(0.0);
            let shade = [f.albedo[0] * lambert, f.albedo[1] * lambert, f.albedo[2] * lambert];
            visible.push((centroid.norm(), i, shade));
        }
        if !self.model.layered {
            visible.sort_by(|a, b| b.0.total_cmp(&a.0));
        }

        // Subdivided outlines of all visible faces, projected in one call.
        let sub = s.subdivisions;
        let mut obj: Vector<Point3d> = Vector::new();
        for &(_, i, _) in &visible {
            let f = &mesh.faces[i];
            for j in 0..f.vertices.len() {
                let a = mesh.vertices[f.vertices[j]];
                let b = mesh.vertices[f.vertices[(j + 1) % f.vertices.len()]];
                for t in 0..sub {
                    let q = a + (b - a) * (t as f64 / sub as f64);
                    obj.push(Point3d::new(q.x, q.y, q.z));
                }
            }
        }
        if !visible.is_empty() {
            let pose = pose_from_isometry(camera_from_model);
            let rvec = Mat::from_slice(&pose.rvec)?.try_clone()?;
            let tvec = Mat::from_slice(&pose.tvec)?.try_clone()?;
            let mut img: Vector<core::Point2d> = Vector::new();
            calib3d::project_points_def(&obj, &rvec, &tvec, &self.k, &self.dist, &mut img)?;
            // Supersampled rasterisation inside the object's bounding box: polygons are filled
            // without anti-aliasing at SS× resolution, then box-filtered down (INTER_AREA), which
            // gives every pixel its true area coverage. Low-res pixel centre x maps to SS·x + (SS−1)/2.
            const SS: i32 = 4;
            const SHIFT: i32 = 4;
            let (mut x0, mut y0, mut x1, mut y1) =
                (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
            for p in img.iter() {
                x0 = x0.min(p.x);
                y0 = y0.min(p.y);
                x1 = x1.max(p.x);
                y1 = y1.max(p.y);
            }
            let bx0 = (x0.floor() as i32 - 2).clamp(0, w);
            let by0 = (y0.floor() as i32 - 2).clamp(0, h);
            let bx1 = (x1.ceil() as i32 + 3).clamp(0, w);
            let by1 = (y1.ceil() as i32 + 3).clamp(0, h);
            if bx1 > bx0 && by1 > by0 {
                let (bw, bh) = (bx1 - bx0, by1 - by0);
                let mut hi = Mat::new_rows_cols_with_default(bh * SS, bw * SS, CV_8UC3, bg)?;
                let scale = (SS * (1 << SHIFT)) as f64;
                let half = (SS - 1) as f64 / 2.0 / SS as f64;
                let mut offset = 0;
                for &(_, i, shade) in &visible {
                    let n = mesh.faces[i].vertices.len() * sub;
                    let poly: Vector<Point> = (offset..offset + n)
                        .map(|k| {
                            let p = img.get(k).unwrap_or_default();
                            let c = |x: f64, o: i32| {
                                ((x - o as f64 + half) * scale).round().clamp(-1e8, 1e8) as i32
                            };
                            Point::new(c(p.x, bx0), c(p.y, by0))
                        })
                        .collect();
                    offset += n;
                    let polys: Vector<Vector<Point>> = Vector::from_iter([poly]);
                    let color = Scalar::new(shade[0] * 255.0, shade[1] * 255.0, shade[2] * 255.0, 0.0);
                    imgproc::fill_poly(&mut hi, &polys, color, imgproc::LINE_8, SHIFT, Point::new(0, 0))?;
                }
                let mut lo = Mat::default();
                imgproc::resize(&hi, &mut lo, Size::new(bw, bh), 0.0, 0.0, imgproc::INTER_AREA)?;
                let mut dst = Mat::roi_mut(&mut canvas, core::Rect::new(bx0, by0, bw, bh))?;
                lo.copy_to(&mut dst)?;
            }
        }

        // Illumination, optics, sensor.
        let gain = 1.0 + self.rng.random_range(-1.0..=1.0) * s.gain_jitter;
        let mut f = Mat::default();
        canvas.convert_to(&mut f, CV_32FC3, gain, 0.0)?;
        let mut lit = Mat::default();
        core::multiply(&f, &self.gradient, &mut lit, 1.0, -1)?;
        let mut blurred = Mat::default();
        if s.blur_sigma_px > 0.0 {
            imgproc::gaussian_blur(
                &lit,
                &mut blurred,
                Size::new(0, 0),
                s.blur_sigma_px,
                0.0,
                core::BORDER_REPLICATE,
            )?;
        } else {
            blurred = lit;
        }
        if s.noise_std > 0.0 {
            let mut noise = Mat::new_rows_cols_with_default(h, w, CV_32FC3, Scalar::all(0.0))?;
            self.cv_rng.fill(
                &mut noise,
                core::RNG_NORMAL,
                &Scalar::all(0.0),
                &Scalar::all(s.noise_std),
                false,
            )?;
            let mut noisy = Mat::default();
            core::add(&blurred, &noise, &mut noisy, &core::no_array(), -1)?;
            blurred = noisy;
        }
        let mut out = Mat::default();
        blurred.convert_to(&mut out, CV_8UC3, 1.0, 0.0)?;
        Ok(out)
    }
}

/// A synthetic camera as a frame source: the model at a fixed pose in the robot frame, seen
/// through the camera's calibration and (true) extrinsics.
///
/// ```toml
/// source = { kind = "synthetic", model = "pi_board", position = [0.55, 0.12, 0.0], rpy_deg = [0, 0, 30] }
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SyntheticSpec {
    /// A built-in model (`pi_board`) or an OBJ/PLY file (rendered only: the estimator needs the
    /// built-in model's features).
    #[serde(default = "default_model")]
    pub model: String,
    /// Scale of a mesh file's units to metres (0.001 for millimetres).
    #[serde(default = "default_scale")]
    pub mesh_scale: f64,
    /// Model origin in the robot frame, m.
    pub position: [f64; 3],
    /// Model orientation in the robot frame: roll, pitch, yaw (deg; `R = Rz·Ry·Rx`).
    #[serde(default)]
    pub rpy_deg: [f64; 3],
    #[serde(default)]
    pub seed: u64,
    /// Stop after this many frames (default: never).
    #[serde(default)]
    pub frames: Option<u64>,
    #[serde(default)]
    pub render: RenderSettings,
}

fn default_model() -> String {
    "pi_board".into()
}

fn default_scale() -> f64 {
    1.0
}

impl SyntheticSpec {
    /// `robot_from_model` (m).
    pub fn robot_from_model(&self) -> Isometry3<f64> {
        let [r, p, y] = self.rpy_deg.map(f64::to_radians);
        Isometry3::from_parts(
            nalgebra::Translation3::from(Vector3::from(self.position)),
            nalgebra::UnitQuaternion::from_euler_angles(r, p, y),
        )
    }

    /// The model this spec names (`base` resolves relative mesh paths).
    pub fn load_model(&self, base: &std::path::Path) -> Result<TargetModel, VisionError> {
        if self.model.ends_with(".obj") || self.model.ends_with(".ply") {
            let path = base.join(&self.model);
            let mesh = crate::model::Mesh::load(&path, self.mesh_scale, [0.8, 0.8, 0.8])?;
            Ok(TargetModel { name: self.model.clone(), mesh, features: None, layered: false })
        } else {
            TargetModel::builtin(&self.model)
        }
    }
}

/// [`SyntheticSpec`] as a [`crate::source::FrameSource`].
pub struct SyntheticSource {
    camera: SyntheticCamera,
    camera_from_model: Isometry3<f64>,
    index: u64,
    limit: Option<u64>,
}

impl SyntheticSource {
    /// Renders `spec` through `camera` placed at `robot_from_camera` (m).
    pub fn new(
        spec: &SyntheticSpec,
        camera: PinholeCamera,
        robot_from_camera: &Isometry3<f64>,
        base: &std::path::Path,
    ) -> Result<Self, VisionError> {
        let model = spec.load_model(base)?;
        let camera_from_model = robot_from_camera.inverse() * spec.robot_from_model();
        if camera_from_model.translation.z <= 0.0 {
            return Err(VisionError::Invalid("synthetic source: the model is behind the camera".into()));
        }
        Ok(Self {
            camera: SyntheticCamera::new(camera, model, spec.render.clone(), spec.seed)?,
            camera_from_model,
            index: 0,
            limit: spec.frames,
        })
    }

    /// The ground truth `camera_from_model`.
    pub fn camera_from_model(&self) -> &Isometry3<f64> {
        &self.camera_from_model
    }
}

impl crate::source::FrameSource for SyntheticSource {
    fn next_frame(&mut self) -> Result<Option<crate::source::Frame>, VisionError> {
        if self.limit.is_some_and(|l| self.index >= l) {
            return Ok(None);
        }
        let image = self.camera.render(&self.camera_from_model)?;
        let frame = crate::source::Frame { image, stamp_ns: crate::source::now_ns(), index: self.index };
        self.index += 1;
        Ok(Some(frame))
    }

    fn describe(&self) -> String {
        let t = self.camera_from_model.translation.vector;
        format!("synthetic: {} at {:.3} m from the camera", self.camera.model().name, t.norm())
    }
}
