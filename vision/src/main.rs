//! `vision`: the vision host.
//!
//! ```text
//! vision --settings vision.toml [connection flags: --config zenoh.json5 --connect E --listen E --mode M --prefix P …]
//! vision analyze [--out results/vision-analysis] [--frames 50] [--positions 10] [--offset-mm X,Y,Z] [--offset-deg R,P,Y]
//! vision bench [--frames 300] [--out results/bench/vision.json]
//! vision fit-bias --pairs pairs.csv --out bias.toml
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
        None => serve(&cli, prefix_given),
    }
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
