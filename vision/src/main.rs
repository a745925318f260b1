//! `vision`: the vision host.
//!
//! ```text
//! vision --settings vision.toml [connection flags: --config zenoh.json5 --connect E --listen E --mode M --prefix P …]
//! vision analyze [--out results/vision-analysis] [--frames 50] [--positions 10] [--offset-mm X,Y,Z] [--offset-deg R,P,Y]
//! vision bench [--frames 300] [--out results/bench/vision.json]
//! vision fit-bias --pairs pairs.csv --out bias.toml
//! vision [connection flags] ros2-camera-info --topic /camera/camera_info --out cam0.yaml [--domain-id 0]
//! vision hand-eye --pairs pairs.json --setup eye-in-hand|eye-to-hand [--method park] [--bootstrap 200] --out FILE.yaml
//! vision calibrate --images DIR|FILE… --pattern chessboard:9x6:0.025|charuco:…|aruco-grid:… --out camera.yaml [--fix-aspect-ratio]
//! ```

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Context;
use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use kgrl_vision::analysis::{run_analysis, table_csv, table_text, AnalysisConfig};
use kgrl_vision::bias::BiasCorrection;
use kgrl_vision::config::VisionConfig;
use zenoh::Wait;

#[derive(Parser)]
#[command(name = "vision", version, about = "Target pose with covariance from camera frames")]
struct Cli {
    /// The vision service's settings (`vision.toml`): cameras, objects, network.
    #[arg(long, value_name = "FILE")]
    settings: Option<PathBuf>,
    /// The connection flags of every binary; each one given overrides the settings' `[network]`
    /// key of the same name (`--config` overrides `zenoh_config`).
    #[command(flatten)]
    net: kgrl_session::ConnectArgs,
    /// Seed of every synthetic camera's noise, lighting and pose jitter (camera `i` gets
    /// `seed + i`), overriding the config's: one config, a different scene draw per run.
    #[arg(long)]
    synthetic_seed: Option<u64>,
    #[command(subcommand)]
    command: Option<Cmd>,
}

#[derive(Subcommand)]
enum Cmd {
    /// The pose-estimator analysis of the thesis (eqs. 6.5–6.7) on synthetic scenes.
    Analyze {
        #[arg(long, default_value = "results/vision-analysis")]
        out: PathBuf,
        #[arg(long, default_value_t = 50)]
        frames: usize,
        #[arg(long, default_value_t = 10)]
        positions: usize,
        /// Injected extrinsic translation error, mm.
        #[arg(long, value_delimiter = ',', num_args = 3, default_values_t = [4.0, -3.0, 5.0], allow_hyphen_values = true)]
        offset_mm: Vec<f64>,
        /// Injected extrinsic rotation error about robot x, y, z, deg.
        #[arg(long, value_delimiter = ',', num_args = 3, default_values_t = [0.3, -0.2, 0.4], allow_hyphen_values = true)]
        offset_deg: Vec<f64>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Per-frame latency of the pipeline at 1280×720 on this CPU.
    Bench {
        #[arg(long, default_value_t = 300)]
        frames: usize,
        #[arg(long, default_value = "results/bench/vision.json")]
        out: PathBuf,
    },
    /// Intrinsic calibration from images of a chessboard: writes an OpenCV calibration file, a ROS
    /// `camera_info` YAML beside it (`<stem>.camera_info.yaml`) and a report of every view
    /// (`<stem>.report.json`: used or refused and why, its reprojection error, the board's pose).
    Calibrate {
        /// Folders of images (.jpg, .jpeg, .png, .bmp, .tif, .tiff) of the board, or image files.
        #[arg(long, value_name = "DIR|FILE", num_args = 1.., required = true)]
        images: Vec<PathBuf>,
        /// The board: `chessboard:COLSxROWS:SQUARE_M` (inner corners as OpenCV counts them, the
        /// square's side in metres; OpenCV's sample board: chessboard:9x6:0.025),
        /// `charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT` (squares; e.g. DICT_5X5_100) or
        /// `aruco-grid:COLSxROWS:MARKER_M:SEPARATION_M:DICT[:FIRST_ID]` (markers).
        #[arg(long)]
        pattern: String,
        /// The OpenCV calibration file to write (.yaml, .yml or .xml).
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// Hold fx = fy (OpenCV's CALIB_FIX_ASPECT_RATIO).
        #[arg(long)]
        fix_aspect_ratio: bool,
        /// Refuse a view whose reprojection error is over this many times the median.
        #[arg(long, default_value_t = 3.0)]
        outlier_factor: f64,
        /// Fewest views with the board found.
        #[arg(long, default_value_t = 5)]
        min_views: usize,
        /// `camera_name` in the files.
        #[arg(long)]
        camera_name: Option<String>,
    },
    /// Hand-eye calibration from robot flange poses and board poses (`kgrl_vision::hand_eye`):
    /// writes `robot_T_camera` (eye-to-hand; a camera's `extrinsics = "FILE"`) or
    /// `flange_T_camera` (eye-in-hand) as an OpenCV file, and `<stem>.report.json` (per-pair
    /// residuals, bootstrap covariance).
    HandEye {
        /// JSON: {"pairs": [{"flange": {"position": [x,y,z], "orientation": [x,y,z,w]}, "board": {…}}, …]},
        /// flange = base_T_flange (m), board = camera_T_board (m).
        #[arg(long, value_name = "FILE")]
        pairs: PathBuf,
        /// eye-in-hand (camera on the flange) or eye-to-hand (camera fixed, board on the flange).
        #[arg(long)]
        setup: String,
        /// OpenCV's method: tsai, park, horaud, andreff or daniilidis.
        #[arg(long, default_value = "park")]
        method: String,
        /// Bootstrap resamplings for the covariance (0: none).
        #[arg(long, default_value_t = 200)]
        bootstrap: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The OpenCV file to write (.yaml, .yml or .xml).
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
    /// Reads one `sensor_msgs/msg/CameraInfo` from a ROS 2 topic over rmw_zenoh (the connection
    /// flags, given before the subcommand, reach the ROS side's router, e.g.
    /// `vision --mode client --connect tcp/ros-host:7447 ros2-camera-info …`) and
    /// writes it as an OpenCV calibration file a camera's `calibration = "FILE"` reads.
    Ros2CameraInfo {
        /// The fully qualified topic (`/camera/camera_info`).
        #[arg(long)]
        topic: String,
        /// ROS domain id (`ROS_DOMAIN_ID`).
        #[arg(long, default_value_t = 0)]
        domain_id: u32,
        /// Longest wait for a message, seconds.
        #[arg(long, default_value_t = 10.0)]
        timeout_s: f64,
        /// The calibration file to write (.yaml, .yml or .xml).
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
    /// Fits a Kabsch–Umeyama correction (scale 1) on `est_x,est_y,est_z,true_x,true_y,true_z` rows (m).
    FitBias {
        #[arg(long)]
        pairs: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> anyhow::Result<()> {
    kgrl_session::signals::init_logging("info,zenoh=warn");
    let matches = Cli::command().get_matches();
    let cli = Cli::from_arg_matches(&matches)?;
    // `--prefix` has a default: only one given on the command line overrides the settings'.
    let prefix_given = matches.value_source("prefix") == Some(clap::parser::ValueSource::CommandLine);
    match &cli.command {
        Some(Cmd::Analyze { out, frames, positions, offset_mm, offset_deg, seed }) => {
            let config = AnalysisConfig {
                frames: *frames,
                positions: *positions,
                offset_mm: [offset_mm[0], offset_mm[1], offset_mm[2]],
                offset_deg: [offset_deg[0], offset_deg[1], offset_deg[2]],
                seed: *seed,
                ..AnalysisConfig::default()
            };
            analyze(&config, out)
        }
        Some(Cmd::Bench { frames, out }) => kgrl_vision::bench::run_and_write(*frames, out),
        Some(Cmd::FitBias { pairs, out }) => fit_bias(pairs, out),
        Some(Cmd::Calibrate {
            images,
            pattern,
            out,
            fix_aspect_ratio,
            outlier_factor,
            min_views,
            camera_name,
        }) => {
            anyhow::ensure!(
                outlier_factor.is_finite() && *outlier_factor > 1.0,
                "--outlier-factor must be a number above 1, got {outlier_factor}"
            );
            anyhow::ensure!(*min_views >= 3, "--min-views must be at least 3, got {min_views}");
            let opts = kgrl_vision::intrinsics::CalibrationOptions {
                min_views: *min_views,
                outlier_factor: *outlier_factor,
                fix_aspect_ratio: *fix_aspect_ratio,
            };
            calibrate(images, pattern, out, &opts, camera_name.as_deref())
        }
        Some(Cmd::Ros2CameraInfo { topic, domain_id, timeout_s, out }) => {
            let timeout = std::time::Duration::try_from_secs_f64(*timeout_s).map_err(|_| {
                anyhow::anyhow!("--timeout-s must be a non-negative number of seconds, got {timeout_s}")
            })?;
            let session = cli.net.open_blocking()?;
            let info = kgrl_vision::ros2::fetch_camera_info(&session, *domain_id, topic, timeout)?;
            let calib = kgrl_vision::ros2::calibration_from_camera_info(&info)?;
            if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            }
            kgrl_vision::calibration::save_opencv(out, &calib)?;
            let c = &calib.camera;
            println!(
                "{topic}: {}×{} px, fx {} fy {} cx {} cy {} px, {} {:?}; wrote {}",
                c.size.0,
                c.size.1,
                c.fx,
                c.fy,
                c.cx,
                c.cy,
                info.distortion_model,
                c.distortion,
                out.display()
            );
            Ok(())
        }
        Some(Cmd::HandEye { pairs, setup, method, bootstrap, seed, out }) => {
            hand_eye(pairs, setup, method, *bootstrap, *seed, out)
        }
        None => serve(&cli, prefix_given),
    }
}

fn hand_eye(
    pairs: &std::path::Path,
    setup: &str,
    method: &str,
    bootstrap: usize,
    seed: u64,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    use kgrl_vision::hand_eye::{calibrate_hand_eye, HandEyePairs, HandEyeSetup};
    let setup: HandEyeSetup = setup.parse()?;
    let method = method.parse()?;
    let pairs = HandEyePairs::load(pairs)?;
    let calib = calibrate_hand_eye(&pairs, setup, method, bootstrap, seed)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    calib.save(out)?;
    let stem = out.file_stem().and_then(|s| s.to_str()).unwrap_or("hand_eye");
    let report = out.with_file_name(format!("{stem}.report.json"));
    std::fs::write(&report, serde_json::to_string_pretty(&calib)? + "\n")
        .with_context(|| format!("writing {}", report.display()))?;
    let c = &calib.covariance;
    let sd = |i: usize| c[i * 6 + i].max(0.0).sqrt();
    let worst = |v: &[f64]| v.iter().copied().fold(0.0f64, f64::max);
    println!(
        "{} pairs ({:?}, {:?}): position {:?} m, orientation (x y z w) {:?}; residuals at most {:.3} mm and {:.3}°; \
         bootstrap σ ({} samples) {:.3} {:.3} {:.3} mm, {:.3} {:.3} {:.3}°",
        pairs.pairs.len(),
        calib.setup,
        calib.method,
        calib.transform.position,
        calib.transform.orientation,
        worst(&calib.residual_mm),
        worst(&calib.residual_deg),
        calib.bootstrap_samples,
        sd(0) * 1e3,
        sd(1) * 1e3,
        sd(2) * 1e3,
        sd(3).to_degrees(),
        sd(4).to_degrees(),
        sd(5).to_degrees()
    );
    println!("wrote {} and {}", out.display(), report.display());
    Ok(())
}

fn calibrate(
    inputs: &[PathBuf],
    pattern: &str,
    out: &std::path::Path,
    opts: &kgrl_vision::intrinsics::CalibrationOptions,
    camera_name: Option<&str>,
) -> anyhow::Result<()> {
    use kgrl_vision::board::BoardSpec;
    use kgrl_vision::intrinsics::{calibrate_images, images_in};
    let pattern: BoardSpec = pattern.parse().map_err(|e| anyhow::anyhow!("--pattern: {e}"))?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut images = Vec::new();
    for p in inputs {
        if p.is_dir() {
            images.extend(images_in(p)?);
        } else if p.is_file() {
            images.push(p.clone());
        } else {
            anyhow::bail!("--images {}: no such file or folder", p.display());
        }
    }
    let bar = indicatif::ProgressBar::new(images.len() as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} images {elapsed}")?);
    let calib = calibrate_images(&images, &pattern, opts, |done| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    let ros = calib.save(out, camera_name)?;
    let stem = out.file_stem().and_then(|s| s.to_str()).unwrap_or("calibration");
    let report = out.with_file_name(format!("{stem}.report.json"));
    std::fs::write(&report, serde_json::to_string_pretty(&calib)? + "\n")
        .with_context(|| format!("writing {}", report.display()))?;
    for v in &calib.views {
        let err = v.reprojection_error_px.map_or("-".to_string(), |e| format!("{e:.3} px"));
        match &v.refused {
            None => println!("  used     {err:>10}  {}", v.image.display()),
            Some(why) => println!("  refused  {err:>10}  {}: {why}", v.image.display()),
        }
    }
    let s = &calib.std_intrinsics;
    println!(
        "{} of {} views: RMS {:.4} px; fx {:.3} ± {:.3}, fy {:.3} ± {:.3}, cx {:.3} ± {:.3}, cy {:.3} ± {:.3} px; k1 k2 p1 p2 k3 {:?}",
        calib.used(),
        calib.views.len(),
        calib.rms_px,
        calib.fx,
        s[0],
        calib.fy,
        s[1],
        calib.cx,
        s[2],
        calib.cy,
        s[3],
        calib.distortion
    );
    println!("wrote {}, {} and {}", out.display(), ros.display(), report.display());
    Ok(())
}

fn analyze(config: &AnalysisConfig, out: &std::path::Path) -> anyhow::Result<()> {
    let bar = indicatif::ProgressBar::new((config.frames * config.positions) as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames {elapsed}")?);
    let report = run_analysis(config, |done, _| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("table.csv"), table_csv(&report))?;
    std::fs::write(out.join("summary.json"), serde_json::to_string_pretty(&report)?)?;
    report.correction.save(&out.join("bias_correction.toml"))?;
    println!("{}", table_text(&report));
    println!(
        "injected extrinsic error: {:?} mm, {:?} deg; the fitted correction recovers it to {:.3} mm / {:.4} deg",
        config.offset_mm, config.offset_deg, report.recovery_translation_error_mm, report.recovery_rotation_error_deg
    );
    println!(
        "mean MPE {:.3} mm → {:.3} mm after correction (max {:.3} mm); mean pipeline latency {:.0} µs/frame",
        report.mean_mpe_mm,
        report.mean_corrected_mpe_mm,
        report.max_corrected_mpe_mm,
        report.mean_frame_latency_us
    );
    println!("wrote {}/table.csv, summary.json, bias_correction.toml", out.display());
    Ok(())
}

fn fit_bias(pairs: &std::path::Path, out: &std::path::Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(pairs).with_context(|| format!("reading {}", pairs.display()))?;
    let (mut est, mut truth) = (Vec::new(), Vec::new());
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with("est_x") {
            continue;
        }
        let v: Vec<f64> = line
            .split(',')
            .map(|s| s.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("{} line {}: not six numbers", pairs.display(), n + 1))?;
        anyhow::ensure!(v.len() == 6, "{} line {}: {} values, need 6", pairs.display(), n + 1, v.len());
        est.push(nalgebra::Vector3::new(v[0], v[1], v[2]));
        truth.push(nalgebra::Vector3::new(v[3], v[4], v[5]));
    }
    let c = BiasCorrection::fit(&est, &truth)?;
    c.save(out)?;
    println!(
        "fitted on {} pairs, RMS residual {:.3} mm; wrote {}",
        c.pairs,
        c.rms_residual_m * 1e3,
        out.display()
    );
    Ok(())
}

/// `prefix_given`: `--prefix` was on the command line (else the settings' prefix wins).
fn serve(cli: &Cli, prefix_given: bool) -> anyhow::Result<()> {
    if let Some(c) = cli.net.config.as_ref().filter(|c| c.extension().is_some_and(|e| e == "toml")) {
        anyhow::bail!(
            "--config takes the Zenoh JSON5 config (as in every binary); {} looks like the vision settings: pass it with --settings",
            c.display()
        );
    }
    let path = cli
        .settings
        .as_ref()
        .context("give --settings vision.toml (or a subcommand: analyze, bench, fit-bias)")?;
    let mut config = VisionConfig::load(path)?;
    if let Some(seed) = cli.synthetic_seed {
        for (i, cam) in config.cameras.iter_mut().enumerate() {
            if let kgrl_vision::config::CameraSource::Synthetic(s) = &mut cam.source {
                s.spec.seed = seed.wrapping_add(i as u64);
            }
        }
    }
    let net = &config.network;
    let args = kgrl_session::ConnectArgs {
        config: cli.net.config.clone().or(net.zenoh_config.clone()),
        connect: if cli.net.connect.is_empty() { net.connect.clone() } else { cli.net.connect.clone() },
        listen: if cli.net.listen.is_empty() { net.listen.clone() } else { cli.net.listen.clone() },
        mode: cli.net.mode.or(net.mode),
        prefix: match (&net.prefix, prefix_given) {
            (Some(p), false) => p.clone(),
            _ => cli.net.prefix.clone(),
        },
        ..cli.net.clone()
    };
    let keys = args.key_space()?;
    let session = args.open_blocking()?;
    let mcap = kgrl_log::McapRecorder::for_connect_args(&args, &session, "vision")?;
    let stop = Arc::new(AtomicBool::new(false));
    kgrl_session::signals::stop_on_signals(stop.clone(), || {})?;
    kgrl_vision::service::run_service(&config, &session, &keys, stop)?;
    if let Some(m) = mcap {
        let stats = m.finish()?;
        tracing::info!(?stats, "MCAP log finished");
    }
    session.close().wait().map_err(anyhow::Error::msg)?;
    Ok(())
}
