//! `robot-agent`: the lean robot agent binary. Subcommands are thin wrappers over the library.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

mod insertion_run;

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
    /// `sim2d` only: a scripted demonstrator starts and ends each demonstration itself.
    Scripted,
}

#[derive(clap::Args)]
struct RecordArgs {
    /// Hardware adapter: `sim2d` (the demonstrator's motion is simulated: a scripted hand on the
    /// point) or `external` (the robot in gravity compensation or teleoperated; poses and wrenches
    /// from its controller's `RobotStateReport`s).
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
    /// `sim2d`: mean duration of one demonstrated motion, s.
    #[arg(long, default_value_t = 4.0)]
    duration_s: f64,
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
    anyhow::ensure!(args.duration_s.is_finite() && args.duration_s > 0.0, "--duration-s must be positive");
    if args.operator == OperatorMode::Scripted && args.adapter == Adapter::External {
        anyhow::bail!("--operator scripted exists only for --adapter sim2d; a real robot is moved by a person (use keyboard)");
    }
    let keys = args.net.key_space()?;
    let session = args.net.open_blocking()?;
    let _mcap = kgrl_log::McapRecorder::for_connect_args(&args.net, &session, &args.agent_id)?;
    let robot = match args.adapter {
        Adapter::Sim2d => "sim2d".to_string(),
        Adapter::External => format!("external:{}", args.robot_id),
        Adapter::Insertion => anyhow::bail!(
            "record --adapter insertion: not available yet; the insertion's demonstrations come from `robot-agent-tools insertion demos`"
        ),
    };
    let limits = RecordLimits { max_speed_m_s: args.max_speed_m_s, ..RecordLimits::default() };
    let meta = DemoMeta::new(&robot, &["x", "y"], args.rate_hz, args.steps);
    let mut folder = DemoFolder::open(&args.out, meta, limits, 2)?;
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
    if args.adapter == Adapter::External {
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

    let mut scripted = ScriptedOperator::new(args.seed, args.duration_s);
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
        while ended.is_none() {
            match args.adapter {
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
                Adapter::Insertion => unreachable!("refused above"),
                Adapter::External => {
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
            folder.discard(&raw, "operator discarded it")?;
            tracing::info!("demonstration {k}: discarded ({} samples)", raw.len());
            continue;
        }
        match folder.save(&raw)? {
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
    let report = sim2d_report(&set)?;
    println!("{report}");
    std::fs::write(args.out.join("report.json"), serde_json::to_string_pretty(&report)?)?;
    // The fitted primitive for viewers (`viz` draws the demonstrations, GMM and bound).
    {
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
        "{} demonstrations in {} (meta.json, report.json); train on them with `kgrl run --demos {}`",
        folder.meta().demos.len(),
        args.out.display(),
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

/// What the agent takes as its target estimates: the frame (`--target-frame`, default
/// `default_frame`) and the clock skew.
fn estimate_filter(
    args: &RunArgs,
    default_frame: &str,
) -> anyhow::Result<kgrl_robot_agent::target::EstimateFilter> {
    let frame_id = args.target_frame.clone().unwrap_or_else(|| default_frame.to_owned());
    anyhow::ensure!(!frame_id.is_empty(), "--target-frame must not be empty");
    Ok(kgrl_robot_agent::target::EstimateFilter {
        frame_id,
        max_clock_skew: seconds(args.target_clock_skew_s, "--target-clock-skew-s")?,
    })
}

fn run(args: RunArgs) -> anyhow::Result<()> {
    use kgrl_robot_agent::control::ControlLoop;
    use kgrl_robot_agent::external::{ExternalConfig, ExternalRobot};
    use kgrl_robot_agent::resim::run_config;
    use kgrl_robot_agent::scenario::{Scenario, Sim2dScenario};
    use kgrl_robot_agent::sim2d::{Sim2dRules, Sim2dSceneTask};
    use kgrl_robot_agent::target::TargetEstimates;
    use kgrl_robot_agent::task::Sim2dTask;

    args.check()?;
    if args.adapter == Adapter::Insertion {
        return insertion_run::run(&args);
    }
    let times = run_times(&args)?;
    let keys = args.net.key_space()?;
    let rate_hz = match (args.rate_hz, args.adapter) {
        (Some(hz), _) => Some(hz),
        (None, Adapter::External) => Some(100.0),
        (None, Adapter::Sim2d | Adapter::Insertion) => Sim2dScenario::DEFAULT_RATE_HZ,
    };
    let cfg = loop_config(&args, rate_hz)?;
    let limits = args.policy_limits.limits()?;
    let mut scenario = Sim2dScenario::default();
    apply_settings(&mut scenario, &args)?;
    let session = args.net.open_blocking()?;
    // `--mcap FILE`: everything under the prefix, finished when this function returns.
    let _mcap = kgrl_log::McapRecorder::for_connect_args(&args.net, &session, &args.agent_id)?;

    // The target estimate: Σ_E comes from the first fresh one (method.md §11.2).
    let estimates = match &args.target_object {
        Some(object) => {
            let filter = estimate_filter(&args, Sim2dScenario::ESTIMATE_FRAME)?;
            let e =
                TargetEstimates::subscribe(&session, &keys, args.target_camera.as_deref(), object, filter)?;
            tracing::info!("waiting for a target estimate on {}", e.key());
            Some(e)
        }
        None => None,
    };
    let first = match &estimates {
        Some(e) => Some(external_covariance_source(&args, &session, &keys, e, times.target_max_age)?),
        None => None,
    };
    let rules = Sim2dRules::default();
    let (primitive, summary) = prepare(&mut scenario, &args, first.as_ref(), rules.horizon)?;
    // What a re-simulation of this run needs (`robot-agent-tools resim`), put once by the link.
    let adapter_name = clap::ValueEnum::to_possible_value(&args.adapter)
        .map(|v| v.get_name().to_owned())
        .unwrap_or_default();
    let demos_source = match args.demos.as_slice() {
        [] => "robot-agent/data/sim2d".to_owned(),
        paths => paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(","),
    };
    let facts = kgrl_robot_agent::resim::RunFacts {
        agent_id: &args.agent_id,
        method: args.method,
        adapter: &adapter_name,
        params: &scenario.params,
        demos_source: &demos_source,
        state_every: args.state_every,
    };
    let geometry = scenario.geometry.clone();
    match args.adapter {
        Adapter::Sim2d => {
            let task = Sim2dTask::new(geometry, rules, args.seed);
            let config = |c: &ControlLoop<_>| Some(run_config(c, &facts));
            let link = Linked { session, keys, times, estimates };
            launch(&args, link, task, (primitive, summary), (cfg, limits), config)
        }
        Adapter::External => {
            let mut ext = ExternalConfig::new(args.robot_id.clone(), 2);
            ext.staleness = seconds(args.state_timeout_ms * 1e-3, "--state-timeout-ms")?;
            ext.reset_timeout = seconds(args.reset_timeout_s, "--reset-timeout-s")?;
            let robot = ExternalRobot::connect(&session, &keys, ext)?;
            let task = Sim2dSceneTask::new(robot, geometry, rules, args.seed).map_err(anyhow::Error::msg)?;
            let config = |c: &ControlLoop<_>| Some(run_config(c, &facts));
            let link = Linked { session, keys, times, estimates };
            launch(&args, link, task, (primitive, summary), (cfg, limits), config)
        }
        Adapter::Insertion => unreachable!("handled by insertion_run::run"),
    }
}

/// The flags every scenario takes (`--t-s`, `--c-mod`, `--sigma-e`, `--demos`), each checked by
/// the scenario once; called before the network so that a bad one is named at once.
fn apply_settings<S: kgrl_robot_agent::scenario::Scenario>(
    scenario: &mut S,
    args: &RunArgs,
) -> anyhow::Result<()> {
    scenario.set_eu(args.t_s, args.c_mod)?;
    if let Some(v) = &args.sigma_e {
        scenario.set_sigma_e_flag(v)?;
    }
    if !args.demos.is_empty() {
        let set = kgrl_robot_agent::record::load_demo_dir(&args.demos)?;
        let count = set.demos.len();
        scenario.set_demos(set, &args.demos)?;
        tracing::info!("primitive fitted on {count} demonstrations from {:?}", args.demos);
    }
    Ok(())
}

/// What every scenario's start shares after [`apply_settings`]: `Σ_E` from the estimate collected
/// before training when there is one (method.md §11.2), the primitive and what the agent
/// publishes about it over `horizon` steps.
fn prepare<S: kgrl_robot_agent::scenario::Scenario>(
    scenario: &mut S,
    args: &RunArgs,
    first_estimate: Option<&kgrl_protocol::PoseWithCovariance>,
    horizon: usize,
) -> anyhow::Result<(kgrl_robot_agent::primitives::RecedingHorizon, kgrl_protocol::PrimitiveSummary)> {
    if let Some(first) = first_estimate {
        scenario.set_sigma_e_estimate(first)?;
        tracing::info!(
            "Σ_E from {}'s estimate of `{}` ({} frames), row-major {o}×{o} in the {} primitive's frame (m², rad²): [{}]",
            first.camera_id,
            first.object_id,
            first.frames_used,
            S::NAME,
            scenario.sigma_e_row_major().iter().map(|v| format!("{v:.3e}")).collect::<Vec<_>>().join(", "),
            o = S::OUTPUT_DIM,
        );
    }
    let method = kgrl_robot_agent::resim::primitive_method(args.method);
    let primitive =
        scenario.build_primitive(method).with_context(|| format!("building the {} primitive", S::NAME))?;
    let summary = scenario.summary(&args.agent_id, args.method, &primitive, horizon)?;
    Ok((primitive, summary))
}

/// What every scenario's run ends with: the control loop over `task` on this thread, the link on
/// its own, and the episode loop ([`drive`]). `run_config`: what a re-simulation needs, where the
/// scenario has one.
fn launch<T: kgrl_robot_agent::task::Task>(
    args: &RunArgs,
    Linked { session, keys, times, estimates }: Linked,
    task: T,
    (primitive, summary): (kgrl_robot_agent::primitives::RecedingHorizon, kgrl_protocol::PrimitiveSummary),
    (cfg, limits): (kgrl_robot_agent::control::LoopConfig, kgrl_robot_agent::policy::PolicyLimits),
    run_config: impl FnOnce(&kgrl_robot_agent::control::ControlLoop<T>) -> Option<kgrl_protocol::AgentRunConfig>,
) -> anyhow::Result<()> {
    use kgrl_robot_agent::control::{ControlLoop, WeightMailbox};
    use kgrl_robot_agent::link::AgentLink;
    let steps = std::sync::Arc::new(crossbeam_queue::ArrayQueue::new(4096));
    let mailbox = WeightMailbox::default();
    let mut control = ControlLoop::new(task, primitive, cfg, steps.clone(), mailbox.clone());
    control.set_policy_limits(limits);
    let mut link_cfg = link_config(args, &keys, times.status_every, summary);
    link_cfg.also_rejected = estimates.as_ref().map(kgrl_robot_agent::target::TargetEstimates::rejected);
    link_cfg.run_config = run_config(&control);
    let link = AgentLink::spawn(session, link_cfg, steps, mailbox.clone(), control.counters.clone())?;
    control.set_queue_waker(link.queue_waker());
    drive(args, control, link, &mailbox, estimates.as_ref(), times.target_max_age, times.lockstep_timeout)
}

/// What a run has open on the network by the time its task is built: the session, its key space,
/// the checked durations and the live target estimates (with `--target-object`).
struct Linked {
    session: zenoh::Session,
    keys: kgrl_protocol::KeySpace,
    times: RunTimes,
    estimates: Option<kgrl_robot_agent::target::TargetEstimates>,
}

/// The durations of `robot-agent run`'s flags, checked.
struct RunTimes {
    lockstep_timeout: std::time::Duration,
    status_every: std::time::Duration,
    target_max_age: std::time::Duration,
}

/// A flag's seconds as a `Duration` (the error names the flag).
fn seconds(v: f64, flag: &str) -> anyhow::Result<std::time::Duration> {
    std::time::Duration::try_from_secs_f64(v).with_context(|| format!("{flag} {v}"))
}

/// The durations every adapter shares (checked by [`RunArgs::check`] already).
fn run_times(args: &RunArgs) -> anyhow::Result<RunTimes> {
    Ok(RunTimes {
        lockstep_timeout: seconds(args.lockstep_timeout_s, "--lockstep-timeout-s")?,
        status_every: seconds(args.status_every_s, "--status-every-s")?,
        target_max_age: seconds(args.target_max_age_s, "--target-max-age-s")?,
    })
}

/// The control loop's configuration from the flags (`rate_hz`: the fixed rate, or `None` for as
/// fast as possible).
fn loop_config(
    args: &RunArgs,
    rate_hz: Option<f64>,
) -> anyhow::Result<kgrl_robot_agent::control::LoopConfig> {
    use kgrl_robot_agent::control::{LoopConfig, Rate};
    use kgrl_robot_agent::policy::ActMode;
    Ok(LoopConfig {
        mode: if args.eval { ActMode::Deterministic } else { ActMode::Stochastic },
        rate: match rate_hz {
            Some(hz) if hz.is_finite() && hz > 0.0 => Rate::Fixed(hz),
            Some(hz) => anyhow::bail!("--rate-hz must be a positive number, got {hz}"),
            None => Rate::AsFastAsPossible,
        },
        weight_staleness: args.weight_staleness_s.map(|s| seconds(s, "--weight-staleness-s")).transpose()?,
        seed: args.seed.wrapping_add(0x5eed),
    })
}

/// The network link's configuration from the flags, serving `summary` (no run configuration:
/// the caller adds the one re-simulation needs where it has one).
fn link_config(
    args: &RunArgs,
    keys: &kgrl_protocol::KeySpace,
    status_every: std::time::Duration,
    summary: kgrl_protocol::PrimitiveSummary,
) -> kgrl_robot_agent::link::LinkConfig {
    kgrl_robot_agent::link::LinkConfig {
        agent_id: args.agent_id.clone(),
        keys: keys.clone(),
        method: args.method,
        batch_size: args.batch,
        stream: kgrl_protocol::now_ns(),
        resend_capacity: args.resend_capacity as usize,
        resend_after: std::time::Duration::from_secs(2),
        state_every: args.state_every,
        status_every,
        primitive: Some(summary),
        start_running: !args.wait_for_start,
        run_config: None,
        also_rejected: None,
        max_version_jump: args.policy_limits.max_version_jump,
    }
}

/// The estimate whose covariance becomes Σ_E (method.md §11.2, "collected once before
/// training"): the vision host's answer to "estimate now with `--estimate-frames` frames", or the
/// first fresh estimate.
fn external_covariance_source(
    args: &RunArgs,
    session: &zenoh::Session,
    keys: &kgrl_protocol::KeySpace,
    estimates: &kgrl_robot_agent::target::TargetEstimates,
    target_max_age: std::time::Duration,
) -> anyhow::Result<kgrl_protocol::PoseWithCovariance> {
    match args.estimate_frames {
        Some(frames) => {
            let timeout = seconds(args.estimate_timeout_s, "--estimate-timeout-s")?;
            let object = args.target_object.as_deref().expect("clap: requires --target-object");
            tracing::info!("asking the vision host for an estimate over {frames} frames of `{object}`");
            let est = kgrl_robot_agent::target::query_estimate(
                session,
                keys,
                args.target_camera.as_deref(),
                object,
                frames,
                timeout,
            )?;
            anyhow::ensure!(
                est.frames_used == frames,
                "the vision host answered with {} frames, asked for {frames}",
                est.frames_used
            );
            Ok(est)
        }
        None => Ok(estimates.wait_fresh(target_max_age, || false).expect("waits until one arrives")),
    }
}

/// The episode loop: operator holds, target estimate, lockstep with the learner, weight swap,
/// one episode, its summary. An adapter fault stops commanding, is reported in the status
/// (`Fault`) and holds the agent until the operator's `Start`.
fn drive<T: kgrl_robot_agent::task::Task>(
    args: &RunArgs,
    mut control: kgrl_robot_agent::control::ControlLoop<T>,
    link: kgrl_robot_agent::link::AgentLink,
    mailbox: &kgrl_robot_agent::control::WeightMailbox,
    estimates: Option<&kgrl_robot_agent::target::TargetEstimates>,
    target_max_age: std::time::Duration,
    lockstep_timeout: std::time::Duration,
) -> anyhow::Result<()> {
    use kgrl_robot_agent::link::LearnerSync;
    use std::sync::atomic::Ordering;
    use std::time::Duration;

    let operator = link.counters.operator.clone();
    control.estop = operator.estop.clone();
    control.interrupt = operator.interrupt.clone();
    control.link_lost = link.lost_flag();
    operator.wake_on_estop();
    let rejected_estimates = estimates.map(|e| e.rejected());
    // SIGINT / SIGTERM: cut the episode short, then stop as on the operator's `Stop`: what is
    // queued is sent, acknowledged (up to `--ack-grace-s`) and the MCAP log finished.
    let on_signal = operator.clone();
    kgrl_session::signals::stop_on_signals(operator.interrupt.clone(), move || {
        tracing::info!("SIGINT / SIGTERM: ending the episode, sending what is queued, then stopping");
        on_signal.stop.store(true, Ordering::Relaxed);
    })?;
    let (mut successes, mut sent, mut sync_timeouts, mut done) = (0u64, 0u64, 0u64, 0u64);
    let mut e = 0u64;
    let mut last_estimate_stamp = None;
    while done < args.episodes {
        // Operator: hold while not running (before Start, after an e-stop or a fault); leave on Stop.
        if !operator.running.load(Ordering::Relaxed) && !operator.stop.load(Ordering::Relaxed) {
            tracing::info!("episode {e}: waiting for the operator's Start");
            while !operator.running.load(Ordering::Relaxed) && !operator.stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        if operator.stop.load(Ordering::Relaxed) {
            let why = if operator.interrupt.load(Ordering::Relaxed) {
                "a signal"
            } else {
                "the operator's request"
            };
            tracing::info!("stopping on {why} after {done} episodes");
            break;
        }
        if !args.free_running {
            let in_use = control.policy.version();
            match link.wait_for_learner(sent, mailbox, in_use, lockstep_timeout) {
                LearnerSync::InStep { .. } | LearnerSync::NoLearner | LearnerSync::Paused => {}
                LearnerSync::Stopping => continue,
                LearnerSync::TimedOut => {
                    sync_timeouts += 1;
                    tracing::warn!(
                        "episode {e}: learner not caught up after {:.0} s; starting anyway ({sync_timeouts} so far)",
                        lockstep_timeout.as_secs_f64()
                    );
                }
            }
        }
        // The episode's target estimate: fresh, and from a newer frame than the last episode's.
        if let Some(est) = estimates {
            link.counters.waiting_for_target.store(true, Ordering::Relaxed);
            let give_up = || operator.stop.load(Ordering::Relaxed);
            let fresh = est.wait_fresh_after(target_max_age, last_estimate_stamp, give_up);
            link.counters.waiting_for_target.store(false, Ordering::Relaxed);
            match fresh {
                Some(p) => {
                    last_estimate_stamp = Some(p.stamp_ns);
                    if let Err(why) = control.task.check_target_estimate(p.position) {
                        if let Some(r) = &rejected_estimates {
                            r.fetch_add(1, Ordering::Relaxed);
                        }
                        tracing::warn!("episode {e}: rejected target estimate: {why}; waiting for another");
                        continue;
                    }
                    control.task.set_target_estimate(p.position)
                }
                None => continue,
            }
        }
        match control.swap_weights() {
            Some(Ok(v)) => tracing::debug!("episode {e}: policy version {v}"),
            Some(Err(err)) => tracing::warn!("episode {e}: rejected weights: {err}"),
            None => {}
        }
        let before = control.counters.steps.load(Ordering::Relaxed);
        link.wake();
        let rec = match control.run_episode(e) {
            Ok(rec) => rec,
            Err(fault) => {
                sent += control.counters.steps.load(Ordering::Relaxed) - before;
                operator.set_fault(format!("episode {e}: {fault}"));
                if fault == kgrl_robot_agent::task::AdapterFault::LinkLost {
                    tracing::error!("episode {e}: {fault}; the agent stops");
                    // The link thread is gone: its error (if it returned one) is the exit status.
                    link.shutdown(Duration::ZERO)?;
                    anyhow::bail!("episode {e}: {fault}");
                }
                tracing::error!("episode {e}: {fault}; stopped commanding, waiting for the operator's Start");
                e += 1;
                continue;
            }
        };
        if rec.estopped {
            // Same-host senders share the clock; across hosts this includes their clock offset.
            let sent = operator.estop_sent_ns.load(Ordering::Relaxed);
            let latency_ms = rec.estop_seen_ns.saturating_sub(sent) as f64 * 1e-6;
            tracing::warn!(
                "episode {e} ended by the emergency stop after {} steps, {latency_ms:.3} ms after it was sent",
                rec.length
            );
        }
        successes += rec.success as u64;
        sent += rec.length as u64;
        done += 1;
        while link.episodes.push(rec).is_err() {
            std::thread::sleep(Duration::from_millis(1));
        }
        link.wake();
        if done % 10 == 0 || done == args.episodes {
            tracing::info!(
                "{}: episode {}/{} return {:.1} success rate so far {:.2} policy v{}",
                args.agent_id,
                done,
                args.episodes,
                rec.episode_return,
                successes as f64 / done as f64,
                rec.policy_version
            );
        }
        e += 1;
    }
    Ok(link.shutdown(Duration::from_secs_f64(args.ack_grace_s))?)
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
        Command::Run(args) => run(*args)?,
        Command::PointMass(a) => point_mass(*a)?,
        Command::Record(a) => record(*a)?,
    }
    Ok(())
}
