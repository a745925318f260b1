//! `viz`: subscribes to one prefix of the system over Zenoh and logs it to Rerun (a live viewer
//! and/or an `.rrd` file). Entity paths: `kgrl_viz::scene`.
//!
//! ```text
//! viz [--save FILE.rrd] [--spawn | --viewer URL | --serve [--grpc-port P] [--web-port W]]
//!     [--sim2d-scene FILE.json | --insertion-scene FILE.json] [--arm-view] [--exit-after-s S] [zenoh connection flags]
//! ```
//!
//! A robot controller it hears from (a `RobotStateReport` or `RobotLinkPoses`) is asked once for
//! its `RobotModel` (`<prefix>/robot/<id>/model`); its links then move under `arm/<id>/`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;
use kgrl_protocol::{decode, Body};
use kgrl_viz::scene::{blueprint, InsertionScene, SceneLogger, Sim2dScene};
use kgrl_viz::sink::{check_viewer_version, open, Live, Output};
use zenoh::Wait;

#[derive(Parser)]
#[command(name = "viz", version, about = "Log the EU-KGRL system's Zenoh traffic to Rerun")]
struct Cli {
    /// Write the recording to this `.rrd` file (possible together with a live viewer).
    #[arg(long, value_name = "FILE")]
    save: Option<PathBuf>,
    /// Start the installed Rerun viewer and stream to it.
    #[arg(long, conflicts_with_all = ["viewer", "serve"])]
    spawn: bool,
    /// Stream to a viewer elsewhere, e.g. `rerun+http://10.0.0.5:9876/proxy` (`--connect` is
    /// the Zenoh endpoint, as in every binary).
    #[arg(long, value_name = "URL", conflicts_with = "serve")]
    viewer: Option<String>,
    /// Serve the recording: gRPC for native viewers on --grpc-port, the web viewer on --web-port.
    #[arg(long)]
    serve: bool,
    #[arg(long, default_value_t = 9876, requires = "serve")]
    grpc_port: u16,
    #[arg(long, default_value_t = 9090, requires = "serve")]
    web_port: u16,
    /// The 2-D simulation's scene (`robot-agent-tools sim2d geometry > scene.json`): walls, obstacle,
    /// restricted zone, μ_g and Σ_g are drawn.
    #[arg(long, value_name = "FILE")]
    sim2d_scene: Option<PathBuf>,
    /// The insertion's port (`robot-agent-tools insertion geometry > port.json`): the pocket is drawn
    /// in the port frame the agents' poses use, each episode's true port relative to the
    /// estimate, and the measured wrench as arrows.
    #[arg(long, value_name = "FILE", conflicts_with = "sim2d_scene")]
    insertion_scene: Option<PathBuf>,
    /// Give the robot controllers' links (`arm/…`, from `sim-arm`) their own 3-D view in the
    /// layout (they are logged either way).
    #[arg(long)]
    arm_view: bool,
    /// Give the vision host's cameras (`camera/…`: each image in its frustum, its detections)
    /// their own 3-D view in the layout (they are logged either way, when the vision host sends
    /// images: its cameras' `image_every`).
    #[arg(long)]
    camera_view: bool,
    /// Stop after this many seconds (otherwise at SIGINT / SIGTERM).
    #[arg(long)]
    exit_after_s: Option<f64>,
    /// The Rerun viewer executable whose version must match the SDK's.
    #[arg(long, default_value = "rerun")]
    rerun: String,
    #[command(flatten)]
    net: kgrl_session::ConnectArgs,
}

/// Reads and parses a scene file given by a flag; the error names the file.
fn read_scene<T>(
    path: Option<&std::path::Path>,
    parse: impl Fn(&str) -> Result<T, kgrl_viz::scene::SceneError>,
) -> anyhow::Result<Option<T>> {
    path.map(|p| {
        let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        parse(&text).with_context(|| format!("in {}", p.display()))
    })
    .transpose()
}

fn main() -> anyhow::Result<()> {
    kgrl_session::signals::init_logging("info,zenoh=warn");
    let cli = Cli::parse();
    let live = match (&cli.viewer, cli.spawn, cli.serve) {
        (Some(url), _, _) => Live::Connect(url.clone()),
        (None, true, _) => Live::Spawn,
        (None, false, true) => Live::Serve { grpc_port: cli.grpc_port, web_port: cli.web_port },
        (None, false, false) => Live::None,
    };
    if live != Live::None {
        let v = check_viewer_version(&cli.rerun)?;
        tracing::info!("Rerun viewer {v} matches the SDK");
    }
    let scene = read_scene(cli.sim2d_scene.as_deref(), Sim2dScene::from_json)?;
    let insertion = read_scene(cli.insertion_scene.as_deref(), InsertionScene::from_json)?;
    let exit_after =
        cli.exit_after_s.map(Duration::try_from_secs_f64).transpose().context("--exit-after-s")?;
    let out = Output { live, save: cli.save.clone(), rerun_exe: cli.rerun.clone() };
    let (rec, mut server) = open(
        "kgrl",
        &out,
        Some(blueprint(insertion.is_some(), cli.arm_view, cli.camera_view.then_some(&[][..]))),
    )?;
    if let Some(p) = &cli.save {
        tracing::info!("recording to {}; open it with `rerun {}`", p.display(), p.display());
    }
    if let Live::Serve { grpc_port, web_port } = out.live {
        tracing::info!(
            "serving: browsers at http://127.0.0.1:{web_port}/?url=rerun%2Bhttp://127.0.0.1:{grpc_port}/proxy, \
             viewers with `rerun --connect rerun+http://127.0.0.1:{grpc_port}/proxy`"
        );
    }
    let mut logger = SceneLogger::new(rec);
    if let Some(s) = &scene {
        logger.log_sim2d_scene(s)?;
    }
    if let Some(s) = &insertion {
        logger.log_insertion_scene(s)?;
    }

    let keys = cli.net.key_space()?;
    let session = cli.net.open_blocking()?;
    let mcap = kgrl_log::McapRecorder::for_connect_args(&cli.net, &session, "viz")?;
    let (tx, rx) = std::sync::mpsc::channel::<Vec<u8>>();
    let t = tx.clone();
    let _all = session
        .declare_subscriber(format!("{}/**", keys.prefix()))
        .callback(move |s| {
            let _ = t.send(s.payload().to_bytes().into_owned());
        })
        .wait()
        .map_err(anyhow::Error::msg)?;
    // Primitives are a few MiB at most; a robot model with meshes can be tens.
    let query = |key: String, timeout: Duration| {
        let tx = tx.clone();
        if let Ok(replies) = session.get(key).timeout(timeout).wait() {
            std::thread::spawn(move || {
                while let Ok(r) = replies.recv() {
                    if let Ok(s) = r.result() {
                        let _ = tx.send(s.payload().to_bytes().into_owned());
                    }
                }
            });
        }
    };
    let query_primitive = |key: String| query(key, Duration::from_secs(2));
    let query_model = |key: String| query(key, Duration::from_secs(20));
    query_primitive(keys.all_agents("primitive"));

    let stop = Arc::new(AtomicBool::new(false));
    kgrl_session::signals::stop_on_signals(stop.clone(), || {})?;
    let started = Instant::now();
    let mut asked: std::collections::BTreeSet<String> = Default::default();
    let mut asked_robots: std::collections::BTreeSet<String> = Default::default();
    let mut cameras: Vec<String> = Vec::new();
    let mut bad = 0u64;
    while !stop.load(Ordering::Relaxed) && exit_after.is_none_or(|d| started.elapsed() < d) {
        let Ok(bytes) = rx.recv_timeout(Duration::from_millis(100)) else { continue };
        let body = match decode(&bytes) {
            Ok(env) => env.body,
            Err(e) => {
                bad += 1;
                if bad.is_power_of_two() {
                    tracing::warn!("{bad} undecodable message(s) so far; latest: {e}");
                }
                continue;
            }
        };
        // A late-joining viewer asks each agent it hears from for its primitive once.
        let agent = match &body {
            Body::AgentState(s) => Some(&s.agent_id),
            Body::AgentStatus(s) => Some(&s.agent_id),
            Body::EpisodeSummary(s) => Some(&s.agent_id),
            _ => None,
        };
        if let Some(a) = agent {
            if !logger.knows_primitive(a) && asked.insert(a.clone()) {
                query_primitive(keys.agent_primitive(a)?);
            }
        }
        // … and each robot controller for its model.
        let robot = match &body {
            Body::RobotStateReport(s) => Some(&s.robot_id),
            Body::RobotLinkPoses(p) => Some(&p.robot_id),
            _ => None,
        };
        if let Some(r) = robot {
            if !logger.arms.knows_model(r) && asked_robots.insert(r.clone()) {
                query_model(keys.robot_model(r)?);
            }
        }
        // … and a camera it has not seen gets its own image view in the layout.
        if let Body::CameraImage(m) = &body {
            if cli.camera_view && !cameras.contains(&m.camera_id) {
                cameras.push(m.camera_id.clone());
                let activation =
                    rerun::blueprint::BlueprintActivation { make_active: true, make_default: true };
                if let Err(e) = blueprint(insertion.is_some(), cli.arm_view, Some(&cameras))
                    .send(logger.recording(), activation)
                {
                    tracing::warn!("sending the layout with camera `{}` failed: {e}", m.camera_id);
                }
            }
        }
        if let Err(e) = logger.on_message(&body) {
            tracing::warn!("logging a {} failed: {e:#}", body.kind());
        }
    }
    // Stopping: take in what has already arrived (until the input is quiet for 300 ms, at most
    // 2 s while others keep publishing), so that a recorder stopped right after the run still has
    // the run's last messages.
    let drain_until = Instant::now() + Duration::from_secs(2);
    while Instant::now() < drain_until {
        let Ok(bytes) = rx.recv_timeout(Duration::from_millis(300)) else { break };
        match decode(&bytes) {
            Ok(env) => {
                if let Err(e) = logger.on_message(&env.body) {
                    tracing::warn!("logging a {} failed: {e:#}", env.body.kind());
                }
            }
            Err(_) => bad += 1,
        }
    }
    let (l, a, c) = (logger.logged.clone(), logger.arms.logged.clone(), logger.cameras.logged.clone());
    tracing::info!(
        "logged {} primitive(s), {} episode(s), {} state(s), {} status(es), {} learner metric(s), {} estimate(s), {} robot model(s), {} link pose(s), {} tool pose(s), {} camera image(s) with {} detection(s); refused {bad} message(s)",
        l.primitives,
        l.episodes,
        l.states,
        l.statuses,
        l.metrics,
        l.estimates,
        a.models,
        a.link_poses,
        a.tool_poses,
        c.images,
        c.detections
    );
    logger.recording().flush_blocking().context("flushing the recording")?;
    drop(logger);
    if let Some(child) = server.as_mut() {
        kgrl_viz::sink::stop_server(child);
    }
    if let Some(m) = mcap {
        m.finish()?;
    }
    session.close().wait().map_err(anyhow::Error::msg)?;
    Ok(())
}
