//! The pose-estimator analysis of the thesis (method.md §14.3, eqs. 6.5–6.7) on synthetic scenes
//! with ground truth.
//!
//! Ten target positions between 0.29 m and 0.75 m from the camera, `N` frames each (thesis: 50);
//! per position `MPE`, `σ̃`, `d_max`, `d_cam`, the empirical covariance `Σ_g` (`numpy.cov`), the
//! angle between its principal axis and the viewing ray, and the noise-propagated prediction of
//! `σ̃` from the per-frame reprojection covariances. A calibration error (an extrinsic offset) is
//! injected into what the pipeline believes about the camera; a Kabsch–Umeyama correction fitted
//! on the ten (mean estimate, truth) pairs must recover it.

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::bias::BiasCorrection;
use crate::camera::PinholeCamera;
use crate::covariance::numpy_cov;
use crate::estimator::{EstimatorParams, QuadFeatureEstimator};
use crate::geometry::look_at;
use crate::model::TargetModel;
use crate::pipeline::PosePipeline;
use crate::render::{RenderSettings, SyntheticCamera};
use crate::VisionError;

/// What the study renders and injects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnalysisConfig {
    /// Frames per position (thesis: 50).
    pub frames: usize,
    /// Number of positions, spread evenly over `[d_min, d_max]` from the camera (thesis: 10).
    pub positions: usize,
    pub d_min_m: f64,
    pub d_max_m: f64,
    /// Injected extrinsic error: translation (mm) and rotation (deg, about robot x, y, z).
    pub offset_mm: [f64; 3],
    pub offset_deg: [f64; 3],
    pub seed: u64,
    pub render: RenderSettings,
}

impl Default for AnalysisConfig {
    fn default() -> Self {
        Self {
            frames: 50,
            positions: 10,
            d_min_m: 0.29,
            d_max_m: 0.75,
            offset_mm: [4.0, -3.0, 5.0],
            offset_deg: [0.3, -0.2, 0.4],
            seed: 1,
            render: RenderSettings::default(),
        }
    }
}

/// One row of the table (lengths in mm, angles in degrees).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PositionResult {
    pub position: usize,
    pub d_cam_mm: f64,
    pub mpe_mm: f64,
    pub corrected_mpe_mm: f64,
    /// Corrected MPE with the correction fitted on the other positions only.
    pub loo_corrected_mpe_mm: f64,
    pub sigma_mm: f64,
    /// `σ̃` predicted from the per-frame reprojection covariances: `sqrt(tr(mean Σ_pos))`.
    pub predicted_sigma_mm: f64,
    pub dmax_mm: f64,
    pub ray_alignment_deg: f64,
    /// Frames that gave no estimate.
    pub frames_rejected: usize,
}

/// The whole study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnalysisReport {
    pub config: AnalysisConfig,
    pub rows: Vec<PositionResult>,
    pub correction: BiasCorrection,
    /// Distance between the fitted correction and the inverse of the injected offset.
    pub recovery_translation_error_mm: f64,
    pub recovery_rotation_error_deg: f64,
    pub mean_mpe_mm: f64,
    pub mean_corrected_mpe_mm: f64,
    pub max_corrected_mpe_mm: f64,
    pub mean_frame_latency_us: f64,
}

/// The analysis camera: a RealSense-D435-like colour camera at 1280×720.
pub fn analysis_camera() -> PinholeCamera {
    PinholeCamera {
        fx: 910.0,
        fy: 908.0,
        cx: 641.3,
        cy: 362.7,
        distortion: vec![0.11, -0.24, 0.0006, -0.0004, 0.09],
        size: (1280, 720),
    }
}

/// Where the camera is in the robot frame (looking down at the workbench at about 45°).
pub fn analysis_robot_from_camera() -> Isometry3<f64> {
    look_at(Vector3::new(0.55, -0.40, 0.42), Vector3::new(0.55, 0.10, 0.0), Vector3::z())
}

/// The injected calibration error as an isometry applied on the robot side.
pub fn injected_offset(config: &AnalysisConfig) -> Isometry3<f64> {
    let [rx, ry, rz] = config.offset_deg.map(f64::to_radians);
    Isometry3::from_parts(
        Translation3::from(Vector3::from(config.offset_mm) * 1e-3),
        UnitQuaternion::from_scaled_axis(Vector3::new(rx, ry, rz)),
    )
}

/// `camera_from_model` of position `i` of `n`: the distance grows linearly from `d_min` to
/// `d_max`, the viewing ray sweeps the image, and the model faces the camera with a 20–35° tilt
/// and a varying yaw.
pub fn analysis_pose(config: &AnalysisConfig, cam: &PinholeCamera, i: usize) -> Isometry3<f64> {
    let n = config.positions.max(2);
    let f = i as f64 / (n - 1) as f64;
    let d = config.d_min_m + f * (config.d_max_m - config.d_min_m);
    let (w, h) = (cam.size.0 as f64, cam.size.1 as f64);
    // Near positions stay central (the plate fills much of the frame there).
    let sweep = 0.04 + 0.2 * f;
    let u = w * (0.5 + sweep * (2.3 * i as f64).sin());
    let v = h * (0.5 + 0.8 * sweep * (1.7 * i as f64 + 0.5).cos());
    let ray = Vector3::new((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0).normalize();
    let facing = look_at(Vector3::zeros(), -ray, Vector3::y()).rotation;
    let tilt = (20.0 + 15.0 * (0.5 + 0.5 * (1.1 * i as f64).sin())).to_radians();
    let yaw = 0.6 * i as f64 - 1.2;
    Isometry3::from_parts((ray * d).into(), facing * UnitQuaternion::from_euler_angles(tilt, 0.0, yaw))
}

fn mm(v: f64) -> f64 {
    v * 1e3
}

/// Runs the study; `progress` is called after every frame with `(done, total)`.
pub fn run_analysis(
    config: &AnalysisConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<AnalysisReport, VisionError> {
    if config.frames < 2 || config.positions < 3 {
        return Err(VisionError::Invalid("analysis: needs ≥ 2 frames and ≥ 3 positions".into()));
    }
    if !(config.d_min_m > 0.0 && config.d_max_m > config.d_min_m) {
        return Err(VisionError::Invalid("analysis: needs 0 < d_min < d_max".into()));
    }
    let cam = analysis_camera();
    let model = TargetModel::pi_board_on_plate();
    let features = model.features.clone().expect("built-in model has features");
    let mut render = SyntheticCamera::new(cam.clone(), model, config.render.clone(), config.seed)?;
    let true_robot_from_camera = analysis_robot_from_camera();
    let offset = injected_offset(config);
    let believed = offset * true_robot_from_camera;
    let mut pipe = PosePipeline::new(
        &cam,
        0.0,
        QuadFeatureEstimator::new(features, EstimatorParams::default()),
        believed,
    )?;
    let camera_position = true_robot_from_camera.translation.vector;

    struct Cloud {
        truth: Vector3<f64>,
        estimates: Vec<Vector3<f64>>,
        predicted_var: f64,
        rejected: usize,
        first_reason: Option<String>,
    }
    let total = config.frames * config.positions;
    let mut clouds = Vec::new();
    let mut latency = 0.0;
    let mut ok_frames = 0usize;
    for i in 0..config.positions {
        let camera_from_model = analysis_pose(config, &cam, i);
        let truth = (true_robot_from_camera * camera_from_model).translation.vector;
        let mut cloud =
            Cloud { truth, estimates: Vec::new(), predicted_var: 0.0, rejected: 0, first_reason: None };
        for k in 0..config.frames {
            let frame = render.render(&camera_from_model)?;
            match pipe.process(&frame) {
                Ok(e) => {
                    cloud.estimates.push(e.pose.translation.vector);
                    cloud.predicted_var += e.covariance.fixed_view::<3, 3>(0, 0).trace();
                    latency += e.timings.total_us;
                    ok_frames += 1;
                }
                Err(VisionError::NoEstimate(why)) => {
                    cloud.rejected += 1;
                    cloud.first_reason.get_or_insert(why);
                }
                Err(e) => return Err(e),
            }
            progress(i * config.frames + k + 1, total);
        }
        if cloud.estimates.len() < 2 {
            return Err(VisionError::Invalid(format!(
                "analysis: position {} gave {} estimates of {} (first reason: {})",
                i + 1,
                cloud.estimates.len(),
                config.frames,
                cloud.first_reason.as_deref().unwrap_or("-")
            )));
        }
        cloud.predicted_var /= cloud.estimates.len() as f64;
        clouds.push(cloud);
    }

    let means: Vec<Vector3<f64>> =
        clouds.iter().map(|c| c.estimates.iter().sum::<Vector3<f64>>() / c.estimates.len() as f64).collect();
    let truths: Vec<Vector3<f64>> = clouds.iter().map(|c| c.truth).collect();
    let correction = BiasCorrection::fit(&means, &truths)?;
    let mut rows = Vec::new();
    for (i, c) in clouds.iter().enumerate() {
        let n = c.estimates.len() as f64;
        let mean = means[i];
        let mpe = c.estimates.iter().map(|e| (e - c.truth).norm()).sum::<f64>() / n;
        let corrected =
            c.estimates.iter().map(|e| (correction.apply_point(e) - c.truth).norm()).sum::<f64>() / n;
        let others: Vec<usize> = (0..clouds.len()).filter(|&j| j != i).collect();
        let loo = BiasCorrection::fit(
            &others.iter().map(|&j| means[j]).collect::<Vec<_>>(),
            &others.iter().map(|&j| truths[j]).collect::<Vec<_>>(),
        )?;
        let loo_mpe = c.estimates.iter().map(|e| (loo.apply_point(e) - c.truth).norm()).sum::<f64>() / n;
        let sigma = (c.estimates.iter().map(|e| (e - mean).norm_squared()).sum::<f64>() / n).sqrt();
        let dmax = c.estimates.iter().map(|e| (e - mean).norm()).fold(0.0, f64::max);
        let cov: Matrix3<f64> = numpy_cov(&c.estimates).unwrap_or_else(Matrix3::zeros);
        let eig = cov.symmetric_eigen();
        let k = eig.eigenvalues.imax();
        let axis = eig.eigenvectors.column(k).into_owned();
        let ray = (c.truth - camera_position).normalize();
        let align = axis.dot(&ray).abs().clamp(0.0, 1.0).acos().to_degrees();
        rows.push(PositionResult {
            position: i + 1,
            d_cam_mm: mm((c.truth - camera_position).norm()),
            mpe_mm: mm(mpe),
            corrected_mpe_mm: mm(corrected),
            loo_corrected_mpe_mm: mm(loo_mpe),
            sigma_mm: mm(sigma),
            predicted_sigma_mm: mm(c.predicted_var.sqrt()),
            dmax_mm: mm(dmax),
            ray_alignment_deg: align,
            frames_rejected: c.rejected,
        });
    }
    // The correction should be the inverse of the injected offset.
    let expected = offset.inverse();
    let got = correction.isometry();
    let recovery_translation_error_mm = mm((got.translation.vector - expected.translation.vector).norm());
    let recovery_rotation_error_deg = got.rotation.angle_to(&expected.rotation).to_degrees();
    let mean = |f: fn(&PositionResult) -> f64| rows.iter().map(f).sum::<f64>() / rows.len() as f64;
    Ok(AnalysisReport {
        config: config.clone(),
        mean_mpe_mm: mean(|r| r.mpe_mm),
        mean_corrected_mpe_mm: mean(|r| r.corrected_mpe_mm),
        max_corrected_mpe_mm: rows.iter().map(|r| r.corrected_mpe_mm).fold(0.0, f64::max),
        mean_frame_latency_us: latency / ok_frames.max(1) as f64,
        rows,
        correction,
        recovery_translation_error_mm,
        recovery_rotation_error_deg,
    })
}

/// The table as CSV with the columns `position, d_cam_mm, mpe_mm, corrected_mpe_mm, sigma_mm,
/// dmax_mm, ray_alignment_deg`.
pub fn table_csv(report: &AnalysisReport) -> String {
    let mut s =
        String::from("position,d_cam_mm,mpe_mm,corrected_mpe_mm,sigma_mm,dmax_mm,ray_alignment_deg\n");
    for r in &report.rows {
        s.push_str(&format!(
            "{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.3}\n",
            r.position, r.d_cam_mm, r.mpe_mm, r.corrected_mpe_mm, r.sigma_mm, r.dmax_mm, r.ray_alignment_deg
        ));
    }
    s
}

/// The table for a terminal, like the thesis's Tables 6.7–6.11 plus the prediction and alignment.
pub fn table_text(report: &AnalysisReport) -> String {
    let mut s = format!(
        "{:>3} {:>9} {:>8} {:>10} {:>8} {:>9} {:>8} {:>7} {:>4}\n",
        "pos", "d_cam", "MPE", "corr. MPE", "σ̃", "σ̃ pred.", "d_max", "ray°", "rej"
    );
    for r in &report.rows {
        s.push_str(&format!(
            "{:>3} {:>9.2} {:>8.4} {:>10.4} {:>8.4} {:>9.4} {:>8.4} {:>7.2} {:>4}\n",
            r.position,
            r.d_cam_mm,
            r.mpe_mm,
            r.corrected_mpe_mm,
            r.sigma_mm,
            r.predicted_sigma_mm,
            r.dmax_mm,
            r.ray_alignment_deg,
            r.frames_rejected
        ));
    }
    s
}
