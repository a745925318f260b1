//! `sim-arm`: the Franka Emika Panda in MuJoCo as an `external` robot controller.
//!
//! ```text
//! sim-arm run   [--robot-id panda] [--fast | --time-scale K] [--links-every N] [--assets DIR] [gains, limits] [connection flags]
//! sim-arm geometry                              # the port and plug as `viz --insertion-scene` reads them
//! sim-arm bench [--seconds 20] [--out FILE]     # real-time factor and controller time per tick
//! sim-arm scene --out FILE                      # the assembled MJCF (for MuJoCo's own viewer)
//! ```

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use kgrl_sim_arm::arm::{PandaArm, HOME};
use kgrl_sim_arm::controller::{ArmController, SafetyLimits};
use kgrl_sim_arm::impedance::{CartesianImpedance, ImpedanceGains};
use kgrl_sim_arm::scene::{assets_dir, SceneParams, SceneXml};
use kgrl_sim_arm::server::{serve, ServeOptions};
use zenoh::Wait;

#[derive(Parser)]
#[command(
    name = "sim-arm",
    version,
    about = "Franka Emika Panda in MuJoCo behind the external robot interface"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the controller: follow `TargetPose`s, publish `RobotStateReport`s (6-D pose of the
    /// plug tip and the F/T wrench) until SIGINT / SIGTERM.
    Run(Box<RunArgs>),
    /// Step the arm without Zenoh (holding, then a square of 2 cm steps): the real-time factor and
    /// the controller's time per tick.
    Bench(BenchArgs),
    /// Print the port and the plug as JSON, the file `viz --insertion-scene` draws the port from.
    Geometry {
        #[command(flatten)]
        arm: ArmArgs,
    },
    /// Write the assembled scene (MJCF) to a file.
    Scene {
        #[command(flatten)]
        arm: ArmArgs,
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
}

/// The arm, its controller and its limits.
#[derive(Args, Clone)]
struct ArmArgs {
    /// The gym-hil wheel's `gym_hil/assets` folder (default: $KGRL_PANDA_ASSETS, set by
    /// scripts/env.sh).
    #[arg(long, value_name = "DIR")]
    assets: Option<PathBuf>,
    /// Translational stiffness along the target frame's x, y, z (N/m).
    #[arg(long, value_delimiter = ',', default_values_t = [1500.0, 1500.0, 1000.0])]
    stiffness_translational: Vec<f64>,
    /// Rotational stiffness about the target frame's x, y, z (N·m/rad).
    #[arg(long, value_delimiter = ',', default_values_t = [50.0, 50.0, 50.0])]
    stiffness_rotational: Vec<f64>,
    /// Damping ratio of every axis.
    #[arg(long, default_value_t = 1.0)]
    damping_ratio: f64,
    /// A contact force above this (N) trips the collision reflex.
    #[arg(long, default_value_t = 40.0)]
    collision_force_n: f64,
    /// A target farther than this from the tip is a protective stop (m).
    #[arg(long, default_value_t = 0.05)]
    max_target_jump_m: f64,
}

#[derive(Args)]
struct RunArgs {
    /// The robot's id (its key chunk: `<prefix>/robot/<id>/…`).
    #[arg(long, default_value = "panda")]
    robot_id: String,
    /// Step as fast as possible instead of in real time (a robot's own clock).
    #[arg(long, conflicts_with = "time_scale")]
    fast: bool,
    /// Pace the simulation at this many simulated seconds per wall second (1: real time; the
    /// agent then runs with `--time-scale` of the same value).
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Publish a state report every N ticks (1 ms each).
    #[arg(long, default_value_t = 1)]
    publish_every: u64,
    /// Publish the links' poses for viewers (`<prefix>/robot/<id>/links`, drawn by `viz`) every N
    /// ticks; 0: never. The default is about 30 Hz of simulated time.
    #[arg(long, default_value_t = 33)]
    links_every: u64,
    /// Stop after this much simulated time (s).
    #[arg(long, value_name = "S")]
    exit_after_seconds: Option<f64>,
    /// At exit, write what the clock did as JSON here: ticks, simulated and wall seconds, the
    /// real-time factor reached against the one asked for, late ticks, reflexes.
    #[arg(long, value_name = "FILE")]
    stats_out: Option<PathBuf>,
    #[command(flatten)]
    arm: ArmArgs,
    #[command(flatten)]
    net: kgrl_session::ConnectArgs,
}

#[derive(Args)]
struct BenchArgs {
    /// Simulated seconds to step.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Write the figures as JSON here.
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    #[command(flatten)]
    arm: ArmArgs,
}

fn controller(a: &ArmArgs) -> anyhow::Result<ArmController> {
    let three = |flag: &str, v: &[f64]| -> anyhow::Result<[f64; 3]> {
        <[f64; 3]>::try_from(v).map_err(|_| anyhow::anyhow!("{flag} takes 3 values x,y,z, got {v:?}"))
    };
    let translational = three("--stiffness-translational", &a.stiffness_translational)?;
    let rotational = three("--stiffness-rotational", &a.stiffness_rotational)?;
    let assets = assets_dir(a.assets.as_deref())?;
    let scene = SceneXml::build(&assets, &SceneParams::default())?;
    let arm = PandaArm::new(&scene, &HOME)?;
    let gains =
        ImpedanceGains { translational, rotational, damping_ratio: a.damping_ratio, ..Default::default() };
    let law = CartesianImpedance::new(gains, HOME).context("--stiffness-* / --damping-ratio")?;
    let limits = SafetyLimits {
        collision_force_n: a.collision_force_n,
        max_target_jump_m: a.max_target_jump_m,
        ..Default::default()
    };
    Ok(ArmController::new(arm, law, limits)?)
}

fn run(a: RunArgs) -> anyhow::Result<()> {
    kgrl_protocol::keys::check_id(&a.robot_id).map_err(|e| anyhow::anyhow!("--robot-id: {e}"))?;
    if let Some(s) = a.exit_after_seconds {
        anyhow::ensure!(s.is_finite() && s > 0.0, "--exit-after-seconds must be a positive number, got {s}");
    }
    anyhow::ensure!(
        a.time_scale.is_finite() && a.time_scale > 0.0 && a.time_scale <= 100.0,
        "--time-scale must be a number in (0, 100], got {}",
        a.time_scale
    );
    let mut ctl = controller(&a.arm)?;
    let keys = a.net.key_space()?;
    let session = a.net.open_blocking()?;
    // `--mcap FILE`: every message under the prefix this process sees (finished when dropped).
    let _mcap = kgrl_log::McapRecorder::for_connect_args(&a.net, &session, &a.robot_id)?;
    let stop = Arc::new(AtomicBool::new(false));
    kgrl_session::signals::stop_on_signals(stop.clone(), || tracing::info!("sim-arm: stopping"))?;
    let tip = ctl.state().tip;
    tracing::info!(
        "sim-arm `{}`: Panda in MuJoCo at {} Hz ({}), tip at {:?}, port at {:?}",
        a.robot_id,
        1.0 / ctl.arm.timestep(),
        if a.fast {
            "as fast as possible".to_string()
        } else if a.time_scale == 1.0 {
            "real time".to_string()
        } else {
            format!("{}× real time", a.time_scale)
        },
        kgrl_robot_agent::insertion::pose::pose6(&tip),
        kgrl_robot_agent::insertion::pose::pose6(&SceneParams::default().port),
    );
    let opts = ServeOptions {
        robot_id: a.robot_id,
        time_scale: (!a.fast).then_some(a.time_scale),
        publish_every: a.publish_every,
        links_every: a.links_every,
        max_sim_seconds: a.exit_after_seconds,
    };
    let stats = serve(&session, &keys, &mut ctl, &opts, &stop)?;
    if let Some(path) = &a.stats_out {
        let json = serde_json::json!({
            "ticks": stats.ticks,
            "simulated_s": stats.sim_seconds,
            "wall_s": stats.wall_seconds,
            "real_time_factor": stats.sim_seconds / stats.wall_seconds,
            "time_scale_asked": opts.time_scale,
            "late_ticks": stats.late_ticks,
            "late_tick_fraction": stats.late_ticks as f64 / stats.ticks.max(1) as f64,
            "clock_slips": stats.clock_slips,
            "mean_tick_us": stats.mean_tick_us,
            "reflexes": stats.reflexes,
        });
        std::fs::write(path, serde_json::to_string_pretty(&json)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    tracing::info!(
        "sim-arm stopped: {} ticks, {:.1} s simulated in {:.1} s ({:.2}× real time), {:.1} µs per tick, {} reflexes, {} late ticks, {} clock slips",
        stats.ticks,
        stats.sim_seconds,
        stats.wall_seconds,
        stats.sim_seconds / stats.wall_seconds,
        stats.mean_tick_us,
        stats.reflexes,
        stats.late_ticks,
        stats.clock_slips
    );
    session.close().wait().map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    Ok(())
}

fn bench(a: BenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.seconds.is_finite() && a.seconds > 0.0,
        "--seconds must be a positive number, got {}",
        a.seconds
    );
    let mut ctl = controller(&a.arm)?;
    let dt = ctl.arm.timestep();
    let ticks = (a.seconds / dt).round() as u64;
    let home = ctl.state().tip;
    let corners = [[0.0, 0.0], [0.02, 0.0], [0.02, 0.02], [0.0, 0.02]];
    let mut per_tick = Vec::with_capacity(ticks as usize);
    let t0 = Instant::now();
    for k in 0..ticks {
        // A new corner of the square every second (the first second holds).
        let c = corners[((k as f64 * dt) as usize) % corners.len()];
        let mut goal = home;
        goal.translation.vector.x += c[0];
        goal.translation.vector.y += c[1];
        let pose = kgrl_robot_agent::insertion::pose::pose6(&goal).to_vec();
        ctl.offer(&kgrl_protocol::TargetPose {
            robot_id: "bench".into(),
            seq: k + 1,
            pose,
            reflexes_seen: 0,
        });
        let s = Instant::now();
        ctl.tick();
        per_tick.push(s.elapsed().as_secs_f64() * 1e6);
    }
    let wall = t0.elapsed().as_secs_f64();
    anyhow::ensure!(ctl.fault().is_none(), "the bench motion raised a fault: {:?}", ctl.fault());
    per_tick.sort_by(f64::total_cmp);
    let q = |p: f64| per_tick[((per_tick.len() - 1) as f64 * p).round() as usize];
    let sim = ticks as f64 * dt;
    let mean = per_tick.iter().sum::<f64>() / per_tick.len() as f64;
    let report = serde_json::json!({
        "simulated_s": sim,
        "wall_s": wall,
        "real_time_factor": sim / wall,
        "steps_per_s": ticks as f64 / wall,
        "tick_us": { "mean": mean, "p50": q(0.5), "p99": q(0.99), "max": q(1.0) },
        "timestep_s": dt,
        "saturated_ticks": ctl.law.saturated_ticks,
    });
    println!(
        "sim-arm bench: {sim:.1} s simulated in {wall:.2} s: {:.1}× real time ({:.0} steps/s); controller tick mean {mean:.1} µs, p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs",
        sim / wall,
        ticks as f64 / wall,
        q(0.5),
        q(0.99),
        q(1.0)
    );
    if let Some(out) = a.out {
        std::fs::write(&out, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    kgrl_session::signals::init_logging("info,zenoh=error");
    match Cli::parse().command {
        Cmd::Run(a) => run(*a),
        Cmd::Bench(a) => bench(a),
        Cmd::Geometry { arm } => {
            let json = SceneParams::default().viewer_json(arm.collision_force_n);
            println!("{}", serde_json::to_string_pretty(&json)?);
            Ok(())
        }
        Cmd::Scene { arm, out } => {
            let scene = SceneXml::build(&assets_dir(arm.assets.as_deref())?, &SceneParams::default())?;
            std::fs::write(&out, scene.xml).with_context(|| format!("writing {}", out.display()))?;
            println!("scene written to {} (meshes from {})", out.display(), scene.assets.display());
            Ok(())
        }
    }
}
