//! `robot-agent`: the lean robot agent binary. Subcommands are thin wrappers over the library.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

mod insertion_run;
mod record_insertion;
mod run_path;
mod sim2d_run;

use kgrl_robot_agent::run_settings::{Adapter, RunSettings as RunArgs};

#[derive(Parser)]
#[command(name = "robot-agent", version, about = "EU-KGRL robot agent")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once at start: the size of its largest variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Run episodes: the control loop on this thread, transitions and episodes over Zenoh.
    Run(Box<RunArgs>),
    /// The reference robot controller of the `external` adapter: a point mass under an impedance
    /// law at a fixed rate, publishing `RobotStateReport`s and following `TargetPose`s.
    PointMass(Box<PointMassArgs>),
    /// Record demonstrations through an adapter: start / stop / discard each one with the operator
    /// tool's `Start` / `Stop` / `Discard` (or let a scripted operator do it), save them resampled
    /// (CSV + NPY + meta.json), then fit the primitive and report what the demonstrations allow.
    Record(Box<RecordArgs>),
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum OperatorMode {
    /// Commands from `kgrl operator` (`s` start, `x` stop and keep, `d` discard) start and end
    /// each demonstration.
    Keyboard,
    /// A scripted demonstrator starts and ends each demonstration itself: `sim2d` (a simulated
    /// hand on the point) or `external-insertion` (it guides the arm through `TargetPose`s along
    /// the insertion's demonstrated motions).
    Scripted,
}

#[derive(clap::Args)]
struct RecordArgs {
    /// Hardware adapter: `sim2d` (the demonstrator's motion is simulated: a scripted hand on the
    /// point), `external` (the robot in gravity compensation or teleoperated; poses and wrenches
    /// from its controller's `RobotStateReport`s) or `external-insertion` (the same, 6-D with the
    /// F/T wrench, saved in each demonstration's target frame as the insertion's primitive takes
    /// them; `--operator scripted` guides the arm itself, e.g. `sim-arm run`).
    #[arg(long, value_enum, default_value = "sim2d")]
    adapter: Adapter,
    /// Output folder (created; demonstrations already in it are kept and numbered after).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value = "keyboard")]
    operator: OperatorMode,
    /// Stop after this many saved demonstrations.
    #[arg(long, default_value_t = 5)]
    demos: usize,
    /// Steps each demonstration is resampled to.
    #[arg(long, default_value_t = 400)]
    steps: usize,
    /// `sim2d`: sampling rate, Hz (`external`: the controller's rate).
    #[arg(long, default_value_t = 100.0)]
    rate_hz: f64,
    /// `sim2d`: mean duration of one demonstrated motion, s (default 4);
    /// `external-insertion --operator scripted`: the duration of each motion played on the arm
    /// (default 20 s, the insertion's episode).
    #[arg(long)]
    duration_s: Option<f64>,
    /// `external-insertion --operator scripted`: the port the motions end in, in the robot's base
    /// frame, `x,y,z,a_z,a_y,a_x` (m, rad; default: the port of `sim-arm`'s scene).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, value_name = "POSE")]
    port_pose: Option<Vec<f64>>,
    /// Fastest plausible motion (m/s); a faster step between two samples is a jump and the
    /// demonstration is refused.
    #[arg(long, default_value_t = 3.0)]
    max_speed_m_s: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// `external`: the controller's robot id.
    #[arg(long, default_value = "r0")]
    robot_id: String,
    /// The id commands are addressed to (`kgrl operator --agent ID`) and the primitive and live
    /// poses are published under.
    #[arg(long, default_value = "rec")]
    agent_id: String,
    #[command(flatten)]
    net: kgrl_session::ConnectArgs,
}

fn record(args: RecordArgs) -> anyhow::Result<()> {
    use kgrl_protocol::{decode, encode, AgentState, Body, CommandKind, Envelope, Header, Phase};
    use kgrl_robot_agent::record::{
        sim2d_report, DemoFolder, DemoMeta, RawDemo, RecordLimits, ScriptedOperator,
    };
    use std::sync::mpsc;
    use std::time::{Duration, Instant};
    use zenoh::Wait;

    kgrl_protocol::keys::check_id(&args.agent_id).map_err(|e| anyhow::anyhow!("--agent-id: {e}"))?;
    anyhow::ensure!(args.demos >= 1, "--demos must be at least 1");
    anyhow::ensure!(args.steps >= 2, "--steps must be at least 2");
    anyhow::ensure!(
        args.rate_hz.is_finite() && args.rate_hz > 0.0,
        "--rate-hz must be positive, got {}",
        args.rate_hz
    );
    let six = args.adapter == Adapter::ExternalInsertion;
    let scripted_arm = six && args.operator == OperatorMode::Scripted;
    let duration_s = args.duration_s.unwrap_or(if six { 20.0 } else { 4.0 });
    anyhow::ensure!(
        duration_s.is_finite() && duration_s > 0.0,
        "--duration-s must be positive, got {duration_s}"
    );
    if args.operator == OperatorMode::Scripted && args.adapter == Adapter::External {
        anyhow::bail!("--operator scripted exists for --adapter sim2d and external-insertion; a 2-D robot is moved by a person (use keyboard)");
    }
    let port = match &args.port_pose {
        Some(p) if !scripted_arm => {
            anyhow::bail!("--port-pose is for --adapter external-insertion --operator scripted, got {p:?}")
        }
        Some(p) => {
            anyhow::ensure!(
                p.len() == 6 && p.iter().all(|v| v.is_finite()),
                "--port-pose must be 6 finite numbers x,y,z,a_z,a_y,a_x, got {p:?}"
            );
            kgrl_robot_agent::insertion::pose::isometry(p)
        }
        None => kgrl_robot_agent::insertion::task::panda_target(),
    };
    let keys = args.net.key_space()?;
    let session = args.net.open_blocking()?;
    let _mcap = kgrl_log::McapRecorder::for_connect_args(&args.net, &session, &args.agent_id)?;
    let robot = match args.adapter {
        Adapter::Sim2d => "sim2d".to_string(),
        Adapter::External => format!("external:{}", args.robot_id),
        Adapter::ExternalInsertion => format!("external-insertion:{}", args.robot_id),
        Adapter::Ros2 | Adapter::Ros2Insertion => anyhow::bail!(
            "record --adapter ros2 / ros2-insertion is not built yet: record over `external` or `external-insertion` \
             (a controller publishing RobotStateReports), or move the robot through ROS 2 and run `robot-agent run --adapter ros2`"
        ),
        Adapter::Insertion => anyhow::bail!(
            "record --adapter insertion: the in-process insertion simulator has no demonstrator; record on an arm \
             (`--adapter external-insertion` beside `sim-arm run`) or generate them (`robot-agent-tools insertion demos`)"
        ),
    };
    let limits = RecordLimits { max_speed_m_s: args.max_speed_m_s, ..RecordLimits::default() };
    let (columns, position_dims): (&[&str], usize) =
        if six { (&["x", "y", "z", "a_z", "a_y", "a_x"], 3) } else { (&["x", "y"], 2) };
    let mut meta = DemoMeta::new(&robot, columns, args.rate_hz, args.steps);
    if six {
        meta.pose_frame = "the demonstration's target frame (its last pose; each entry's `target` gives it in the robot's base frame), as the insertion's primitive takes them".into();
    }
    let mut folder = DemoFolder::open(&args.out, meta, limits, position_dims)?;
    let already = folder.meta().demos.len();

    // Operator commands (this id, and all).
    let (tx, commands) = mpsc::channel::<CommandKind>();
    let mut subs = Vec::new();
    for key in [keys.agent_command(&args.agent_id)?, keys.command_all()] {
        let tx = tx.clone();
        subs.push(
            session
                .declare_subscriber(key)
                .callback(move |s| {
                    if let Ok(Envelope { body: Body::Command(c), .. }) = decode(&s.payload().to_bytes()) {
                        let _ = tx.send(c.kind);
                    }
                })
                .wait()
                .map_err(anyhow::Error::msg)?,
        );
    }
    // `external`: the controller's reports.
    let (rtx, reports) = mpsc::sync_channel::<(f64, Vec<f64>, Option<[f64; 6]>)>(4096);
    if args.adapter.is_external() && !scripted_arm {
        let robot_id = args.robot_id.clone();
        subs.push(
            session
                .declare_subscriber(keys.robot_state(&args.robot_id)?)
                .callback(move |s| {
                    if let Ok(Envelope { body: Body::RobotStateReport(r), .. }) =
                        decode(&s.payload().to_bytes())
                    {
                        if r.robot_id == robot_id {
                            let _ = rtx.try_send((r.controller_time_s, r.pose, r.wrench));
                        }
                    }
                })
                .wait()
                .map_err(anyhow::Error::msg)?,
        );
    }
    let state_key = keys.agent_state(&args.agent_id)?;
    let mut seq = 0u64;
    let mut publish_pose = |episode: u64, step: u32, pose: &[f64], wrench: Option<[f64; 6]>| {
        seq += 1;
        let st = AgentState {
            agent_id: args.agent_id.clone(),
            episode_id: episode,
            step,
            pose: pose.to_vec(),
            commanded_pose: pose.to_vec(),
            wrench,
            zeta: vec![0.0; pose.len()],
            phase: Phase::Running,
        };
        if let Ok(b) = encode(&Envelope::new(Header::new(&args.agent_id, seq), Body::AgentState(st))) {
            let _ = session.put(&state_key, b).wait();
        }
    };

    let mut scripted = ScriptedOperator::new(args.seed, duration_s);
    let mut arm = match scripted_arm {
        true => Some(record_insertion::ScriptedArm::connect(
            &session,
            &keys,
            &args.robot_id,
            port,
            args.seed,
            duration_s,
            args.rate_hz,
        )?),
        false => None,
    };
    let mut faults_in_a_row = 0;
    let period = Duration::from_secs_f64(1.0 / args.rate_hz);
    let target = already + args.demos;
    tracing::info!(
        "recording {} demonstrations into {} ({}); {}",
        args.demos,
        args.out.display(),
        robot,
        match args.operator {
            OperatorMode::Keyboard => format!(
                "`kgrl operator --agent {}`: s = start, x = stop and keep, d = discard",
                args.agent_id
            ),
            OperatorMode::Scripted if six =>
                format!("a scripted demonstrator guiding `{}` over {duration_s} s per motion", args.robot_id),
            OperatorMode::Scripted => "scripted demonstrator".into(),
        }
    );
    while folder.meta().demos.len() < target {
        let k = folder.meta().demos.len() as u64 + 1;
        if args.operator == OperatorMode::Keyboard {
            tracing::info!("demonstration {k}: waiting for start");
            loop {
                match commands.recv().map_err(|_| anyhow::anyhow!("command subscription closed"))? {
                    CommandKind::Start => break,
                    CommandKind::EStop => anyhow::bail!("emergency stop"),
                    _ => {}
                }
            }
            while reports.try_recv().is_ok() {} // only samples after the start
        }
        tracing::info!("demonstration {k}: recording");
        let mut raw = RawDemo::default();
        let motion = scripted.draw();
        let t0 = Instant::now();
        let mut next = t0;
        let mut ended: Option<bool> = None; // Some(keep)
        let mut why_discarded = "operator discarded it".to_string();
        while ended.is_none() {
            match args.adapter {
                Adapter::ExternalInsertion if arm.is_some() => {
                    let arm = arm.as_mut().expect("checked");
                    let mut publish = |step: u32, pose: &[f64], wrench| publish_pose(k, step, pose, wrench);
                    match arm.play(&mut raw, &mut publish) {
                        Ok(()) => {
                            faults_in_a_row = 0;
                            ended = Some(true);
                        }
                        Err(fault) => {
                            faults_in_a_row += 1;
                            why_discarded = format!("the arm faulted: {fault}");
                            tracing::warn!("demonstration {k}: {why_discarded}");
                            anyhow::ensure!(
                                faults_in_a_row < 3,
                                "three demonstrations in a row ended in a fault of the arm (the last: {fault}); \
                                 the demonstrations saved so far are kept"
                            );
                            ended = Some(false);
                        }
                    }
                }
                Adapter::Sim2d => {
                    let tau = raw.len() as f64 * period.as_secs_f64();
                    let p = motion.position(tau);
                    raw.push(tau, &p, None);
                    publish_pose(k, raw.len() as u32, &p, None);
                    if args.operator == OperatorMode::Scripted && tau >= motion.duration {
                        ended = Some(true);
                    }
                    next += period;
                    if let Some(d) = next.checked_duration_since(Instant::now()) {
                        std::thread::sleep(d);
                    }
                }
                Adapter::Insertion | Adapter::Ros2 | Adapter::Ros2Insertion => unreachable!("refused above"),
                Adapter::External | Adapter::ExternalInsertion => {
                    if let Ok((t, pose, wrench)) = reports.recv_timeout(Duration::from_millis(20)) {
                        raw.push(t, &pose, wrench);
                        if raw.len() % 5 == 0 {
                            publish_pose(k, raw.len() as u32, &pose, wrench);
                        }
                    }
                }
            }
            while let Ok(c) = commands.try_recv() {
                match c {
                    CommandKind::Stop => ended = Some(true),
                    CommandKind::Discard => ended = Some(false),
                    CommandKind::EStop => {
                        anyhow::bail!("emergency stop (demonstrations saved so far are kept)")
                    }
                    _ => {}
                }
            }
        }
        if ended == Some(false) {
            folder.discard(&raw, &why_discarded)?;
            tracing::info!("demonstration {k}: discarded ({} samples): {why_discarded}", raw.len());
            continue;
        }
        let saved = if six { folder.save_in_target_frame(&raw)? } else { folder.save(&raw)? };
        match saved {
            Ok(path) => tracing::info!(
                "demonstration {k}: saved {} ({} samples, {:.2} s)",
                path.display(),
                raw.len(),
                raw.duration_s()
            ),
            Err(why) if args.operator == OperatorMode::Scripted => {
                anyhow::bail!("scripted demonstration {k} refused: {why} (the next would be too: a longer --duration-s?)")
            }
            Err(why) => tracing::warn!("demonstration {k}: refused: {why}"),
        }
    }

    let set = match folder.demo_set() {
        Ok(set) => set,
        Err(kgrl_robot_agent::primitives::PrimitiveError::TooFew(why)) => {
            println!(
                "{} demonstration(s) in {}; no report yet: {why}",
                folder.meta().demos.len(),
                args.out.display()
            );
            return Ok(());
        }
        Err(e) => return Err(e.into()),
    };
    let report = if six { kgrl_robot_agent::record::insertion_report(&set)? } else { sim2d_report(&set)? };
    println!("{report}");
    std::fs::write(args.out.join("report.json"), serde_json::to_string_pretty(&report)?)?;
    // The fitted primitive for viewers (`viz` draws the 2-D demonstrations, GMM and bound).
    if !six {
        use kgrl_robot_agent::primitives::Method;
        use kgrl_robot_agent::sim2d::setup::{build, primitive_summary, reference, Sim2dPrimitiveParams};
        let params = Sim2dPrimitiveParams { demos: Some(set), ..Default::default() };
        let prim = build(
            Method::Kgrl,
            &params,
            &kgrl_robot_agent::sim2d::Sim2dGeometry::default(),
            reference(&params)?,
        )?;
        let horizon = kgrl_robot_agent::sim2d::Sim2dRules::default().horizon;
        let summary =
            primitive_summary(&args.agent_id, kgrl_protocol::Method::Kgrl, &params, &prim, horizon)?;
        if let Ok(b) =
            encode(&Envelope::new(Header::new(&args.agent_id, seq + 1), Body::PrimitiveSummary(summary)))
        {
            let _ = session.put(keys.agent_primitive(&args.agent_id)?, b).wait();
        }
    }
    println!(
        "{} demonstrations in {} (meta.json, report.json); train on them with `{} --demos {}`",
        folder.meta().demos.len(),
        args.out.display(),
        if six { "robot-agent run --adapter external-insertion" } else { "kgrl run" },
        args.out.display()
    );
    drop(subs);
    session.close().wait().map_err(anyhow::Error::msg)?;
    Ok(())
}

#[derive(clap::Args)]
struct PointMassArgs {
    /// The robot id the agent's `--robot-id` names.
    #[arg(long, default_value = "r0")]
    robot_id: String,
    /// Pose dimension.
    #[arg(long, default_value_t = 2)]
    dims: usize,
    /// Control and publish rate, Hz.
    #[arg(long, default_value_t = 1000.0)]
    rate_hz: f64,
    #[arg(long, default_value_t = 1.0)]
    mass_kg: f64,
    #[arg(long, default_value_t = 2500.0)]
    stiffness_n_m: f64,
    #[arg(long, default_value_t = 100.0)]
    damping_n_s_m: f64,
    /// Start position, comma-separated (default: the origin).
    #[arg(long, value_delimiter = ',')]
    start: Vec<f64>,
    /// A target farther than this from the mass is a protective stop (m).
    #[arg(long, default_value_t = 1.0)]
    max_target_jump_m: f64,
    #[command(flatten)]
    net: kgrl_session::ConnectArgs,
}

fn point_mass(a: PointMassArgs) -> anyhow::Result<()> {
    use kgrl_robot_agent::external::{run_point_mass, PointMassConfig};
    use std::sync::atomic::AtomicBool;
    use zenoh::Wait;

    kgrl_protocol::keys::check_id(&a.robot_id).map_err(|e| anyhow::anyhow!("--robot-id: {e}"))?;
    let mut cfg = PointMassConfig::new(a.robot_id, a.dims);
    cfg.rate_hz = a.rate_hz;
    cfg.mass_kg = a.mass_kg;
    cfg.stiffness_n_m = a.stiffness_n_m;
    cfg.damping_n_s_m = a.damping_n_s_m;
    cfg.max_target_jump_m = a.max_target_jump_m;
    if !a.start.is_empty() {
        cfg.start = a.start;
    }
    cfg.validate().context("point-mass parameters")?;
    let keys = a.net.key_space()?;
    let session = a.net.open_blocking()?;
    let _mcap = kgrl_log::McapRecorder::for_connect_args(&a.net, &session, &cfg.robot_id)?;
    // Runs until SIGINT / SIGTERM, then closes the session and finishes `--mcap`'s log.
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    kgrl_session::signals::stop_on_signals(stop.clone(), || tracing::info!("point mass: stopping"))?;
    tracing::info!(
        "point mass `{}` ({} D) at {} Hz: m = {} kg, K = {} N/m, D = {} N·s/m",
        cfg.robot_id,
        cfg.dims,
        cfg.rate_hz,
        cfg.mass_kg,
        cfg.stiffness_n_m,
        cfg.damping_n_s_m
    );
    let ticks = run_point_mass(&session, &keys, &cfg, &stop)?;
    tracing::info!("point mass stopped after {ticks} ticks");
    session.close().wait().map_err(anyhow::Error::msg)?;
    Ok(())
}

/// The command line, with `run --settings FILE`'s keys as the defaults of `run`'s flags.
fn parse(argv: &[std::ffi::OsString]) -> anyhow::Result<Cli> {
    use clap::{CommandFactory, FromArgMatches};
    use kgrl_robot_agent::run_settings::{read_table, settings_path, with_defaults};
    let Some(path) = settings_path(argv) else { return Ok(Cli::parse_from(argv)) };
    let command = Cli::command();
    let run = command.find_subcommand("run").expect("`run` is a subcommand").clone();
    let run = with_defaults(run, &read_table(&path)?, &path.display().to_string())?;
    let command = command.mut_subcommand("run", |_| run);
    let matches = match command.try_get_matches_from(argv) {
        Ok(m) => m,
        Err(e) if !e.use_stderr() => e.exit(), // --help, --version
        Err(e) => anyhow::bail!("with the settings of {}: {e}", path.display()),
    };
    Ok(Cli::from_arg_matches(&matches)?)
}

/// The subcommands that moved to `robot-agent-tools` (the offline tools): `robot-agent X …` runs
/// `robot-agent-tools X …` from this binary's folder, so that scripts written for the one binary
/// keep working while the robot binary carries the runtime only.
const MOVED_TO_TOOLS: [&str; 4] = ["primitive", "insertion", "sim2d", "resim"];

/// Replaces this process with `robot-agent-tools` and the same arguments; returns only on error.
fn forward_to_tools(args: &[std::ffi::OsString]) -> anyhow::Error {
    use std::os::unix::process::CommandExt;
    let tools = match std::env::current_exe() {
        Ok(exe) => exe.with_file_name("robot-agent-tools"),
        Err(e) => return anyhow::anyhow!("locating robot-agent-tools next to this binary: {e}"),
    };
    if !tools.is_file() {
        return anyhow::anyhow!(
            "`robot-agent {}` is `robot-agent-tools {0}` now, and {} is not built (`cargo build --release -p kgrl-agent-tools`)",
            args[0].to_string_lossy(),
            tools.display()
        );
    }
    let e = std::process::Command::new(&tools).args(args).exec();
    anyhow::anyhow!("running {}: {e}", tools.display())
}

fn main() -> anyhow::Result<()> {
    let argv: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if argv.get(1).and_then(|a| a.to_str()).is_some_and(|a| MOVED_TO_TOOLS.contains(&a)) {
        return Err(forward_to_tools(&argv[1..]));
    }
    kgrl_session::signals::init_logging("info");
    let cli = parse(&argv)?;
    match cli.command {
        Command::Run(args) => {
            args.check()?;
            match args.adapter {
                Adapter::Insertion | Adapter::ExternalInsertion | Adapter::Ros2Insertion => {
                    insertion_run::run(&args)?
                }
                Adapter::Sim2d | Adapter::External | Adapter::Ros2 => sim2d_run::run(*args)?,
            }
        }
        Command::PointMass(a) => point_mass(*a)?,
        Command::Record(a) => record(*a)?,
    }
    Ok(())
}
