//! `vision bench`: per-frame latency of the whole pipeline (grey conversion, undistortion,
//! markerless estimate, covariance, robot frame) at 1280×720 on this CPU, on synthetic frames
//! rendered beforehand (rendering is not timed). Writes `results/bench/vision.json`.

use std::path::Path;

use serde::Serialize;

use crate::analysis::{analysis_camera, analysis_pose, analysis_robot_from_camera, AnalysisConfig};
use crate::estimator::{EstimatorParams, QuadFeatureEstimator};
use crate::model::TargetModel;
use crate::pipeline::PosePipeline;
use crate::render::{RenderSettings, SyntheticCamera};
use crate::VisionError;

/// Percentiles of one stage, µs.
#[derive(Debug, Clone, Serialize)]
pub struct StageStats {
    pub mean_us: f64,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl StageStats {
    fn of(mut v: Vec<f64>) -> Self {
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        Self {
            mean_us: v.iter().sum::<f64>() / v.len() as f64,
            p50_us: q(0.5),
            p90_us: q(0.9),
            p99_us: q(0.99),
            max_us: *v.last().unwrap_or(&0.0),
        }
    }
}

/// The benchmark's result file.
#[derive(Debug, Clone, Serialize)]
pub struct VisionBench {
    pub command: String,
    pub machine: String,
    pub width: i32,
    pub height: i32,
    pub frames: usize,
    pub distances_m: Vec<f64>,
    pub grey: StageStats,
    pub undistort: StageStats,
    pub estimate: StageStats,
    pub total: StageStats,
    pub target_total_ms: f64,
    pub meets_target_p50: bool,
}

/// Runs `frames` frames (cycling through the analysis's ten positions) and returns the timings.
pub fn run(frames: usize) -> Result<VisionBench, VisionError> {
    if frames == 0 {
        return Err(VisionError::Invalid("bench: --frames must be ≥ 1".into()));
    }
    let cam = analysis_camera();
    let model = TargetModel::pi_board_on_plate();
    let features = model.features.clone().expect("built-in features");
    let cfg = AnalysisConfig::default();
    let mut render = SyntheticCamera::new(cam.clone(), model, RenderSettings::default(), 3)?;
    let poses: Vec<_> = (0..cfg.positions).map(|i| analysis_pose(&cfg, &cam, i)).collect();
    let images = poses.iter().map(|p| render.render(p)).collect::<Result<Vec<_>, _>>()?;
    let mut pipe = PosePipeline::new(
        &cam,
        0.0,
        QuadFeatureEstimator::new(features, EstimatorParams::default()),
        analysis_robot_from_camera(),
    )?;
    // Warm-up (allocations of the first frame).
    for img in &images {
        pipe.process(img)?;
    }
    let (mut g, mut u, mut e, mut t) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for k in 0..frames {
        let est = pipe.process(&images[k % images.len()])?;
        g.push(est.timings.grey_us);
        u.push(est.timings.undistort_us);
        e.push(est.timings.estimate_us);
        t.push(est.timings.total_us);
    }
    let total = StageStats::of(t);
    Ok(VisionBench {
        command: format!("vision bench --frames {frames}"),
        machine: kgrl_session::machine(),
        width: cam.size.0,
        height: cam.size.1,
        frames,
        distances_m: poses.iter().map(|p| p.translation.vector.norm()).collect(),
        grey: StageStats::of(g),
        undistort: StageStats::of(u),
        estimate: StageStats::of(e),
        meets_target_p50: total.p50_us <= 10_000.0,
        total,
        target_total_ms: 10.0,
    })
}

/// Runs the benchmark, prints a summary and writes the JSON file.
pub fn run_and_write(frames: usize, out: &Path) -> anyhow::Result<()> {
    let b = run(frames)?;
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(out, serde_json::to_string_pretty(&b)? + "\n")?;
    println!(
        "{}×{}, {} frames on {}: total p50 {:.2} ms, p99 {:.2} ms (grey {:.2}, undistort {:.2}, estimate {:.2} ms at p50); wrote {}",
        b.width,
        b.height,
        b.frames,
        b.machine,
        b.total.p50_us / 1e3,
        b.total.p99_us / 1e3,
        b.grey.p50_us / 1e3,
        b.undistort.p50_us / 1e3,
        b.estimate.p50_us / 1e3,
        out.display()
    );
    Ok(())
}
