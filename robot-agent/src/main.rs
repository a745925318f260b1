//! `robot-agent`: the lean robot agent binary. Subcommands are thin wrappers over the library.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "robot-agent", version, about = "EU-KGRL robot agent")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Movement primitives (LC-NS-KMP, KGRL, EU-KGRL).
    Primitive {
        #[command(subcommand)]
        command: PrimitiveCommand,
    },
    /// Run episodes: the control loop on this thread, transitions and episodes over Zenoh.
    Run(Box<RunArgs>),
    /// The thesis's 2-D simulation.
    Sim2d {
        #[command(subcommand)]
        command: Sim2dCommand,
    },
}

#[derive(Subcommand)]
enum Sim2dCommand {
    /// Write the nine seeded demonstrations (`demo_1.csv … demo_9.csv`, columns t,x,y).
    Demos {
        /// Output folder (the committed copy lives in robot-agent/data/sim2d).
        #[arg(long, default_value = "robot-agent/data/sim2d")]
        out: PathBuf,
    },
    /// Print the scene as JSON (walls, obstacle, restricted zone, μ_g, Σ_g, success radius) plus
    /// the primitive's EU-KGRL switch index `t_s`, for plots.
    Geometry,
}

#[derive(Subcommand)]
enum PrimitiveCommand {
    /// Evaluate a primitive case file (keys: see `kgrl_robot_agent::primitives` docs).
    Eval {
        /// The case JSON file.
        case: PathBuf,
        /// Output JSON file (stdout when omitted).
        #[arg(short, long)]
        out: Option<PathBuf>,
    },
}

#[derive(clap::Args)]
struct RunArgs {
    /// Hardware adapter (`sim2d`: the thesis's 2-D simulation).
    #[arg(long, default_value = "sim2d")]
    adapter: String,
    /// kgrl | eu-kgrl | eu-kgrl-corrected | residual | residual-constrained
    #[arg(long, default_value = "eu-kgrl")]
    method: kgrl_protocol::Method,
    /// Episodes to run.
    #[arg(long, default_value_t = 250)]
    episodes: u64,
    /// Seed of the goals (simulation) and of the exploration noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// This agent's id (a key chunk).
    #[arg(long, default_value = "a0")]
    agent_id: String,
    /// Act deterministically (`tanh(mean)`) instead of sampling.
    #[arg(long)]
    eval: bool,
    /// Run the control loop at this fixed rate (Hz, deadline misses counted) instead of as fast
    /// as possible.
    #[arg(long)]
    rate_hz: Option<f64>,
    /// Transitions per published batch.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Fall back to ζ = 0 after this many seconds without fresh weights (once weights came).
    #[arg(long)]
    weight_staleness_s: Option<f64>,
    /// Wait this long at the end for the learner to acknowledge every transition.
    #[arg(long, default_value_t = 10.0)]
    ack_grace_s: f64,
    /// Do not wait for the learner between episodes. By default an agent whose learner is alive
    /// (liveliness) starts an episode only once training has caught up with every transition it
    /// sent and it holds the weights published then (SB3's collect-then-train schedule, with the
    /// policy changing only at episode boundaries).
    #[arg(long)]
    free_running: bool,
    /// Longest wait for the learner between two episodes; then the episode starts anyway
    /// (logged and counted).
    #[arg(long, default_value_t = 300.0)]
    lockstep_timeout_s: f64,
    /// Publish every N-th control step as an `AgentState` for viewers (0 = none).
    #[arg(long, default_value_t = 1)]
    state_every: u32,
    /// Period of the `AgentStatus` messages, seconds.
    #[arg(long, default_value_t = 1.0)]
    status_every_s: f64,
    /// Do not run episodes until an operator's `Start` command arrives (`kgrl operator`).
    #[arg(long)]
    wait_for_start: bool,
    #[command(flatten)]
    net: kgrl_deploy::ConnectArgs,
}

fn run(args: RunArgs) -> anyhow::Result<()> {
    use kgrl_protocol::Method;
    use kgrl_robot_agent::control::{ControlLoop, LoopConfig, Rate, WeightMailbox};
    use kgrl_robot_agent::link::{AgentLink, LearnerSync, LinkConfig};
    use kgrl_robot_agent::policy::ActMode;
    use kgrl_robot_agent::primitives::Method as PMethod;
    use kgrl_robot_agent::sim2d::setup::{build, primitive_summary, reference, Sim2dPrimitiveParams};
    use kgrl_robot_agent::sim2d::{Sim2dGeometry, Sim2dRules};
    use kgrl_robot_agent::task::Sim2dTask;
    use std::sync::atomic::Ordering;
    use std::sync::Arc;
    use std::time::Duration;
    use zenoh::Wait;

    anyhow::ensure!(args.adapter == "sim2d", "--adapter `{}`: only `sim2d` exists so far", args.adapter);
    anyhow::ensure!(args.batch > 0, "--batch must be at least 1");
    kgrl_protocol::keys::check_id(&args.agent_id).map_err(|e| anyhow::anyhow!("--agent-id: {e}"))?;
    let method = match args.method {
        Method::Kgrl => PMethod::Kgrl,
        Method::EuKgrl => PMethod::EuKgrl,
        Method::EuKgrlCorrected => PMethod::EuKgrlCorrected,
        Method::Residual => PMethod::Residual,
        Method::ResidualConstrained => PMethod::ResidualConstrained,
    };
    let geometry = Sim2dGeometry::default();
    let params = Sim2dPrimitiveParams::default();
    let primitive = build(method, &params, &geometry, reference(&params)?)?;
    let rules = Sim2dRules::default();
    let summary = primitive_summary(&args.agent_id, args.method, &params, &primitive, rules.horizon)?;
    let task = Sim2dTask::new(geometry, rules, args.seed);
    let keys = args.net.key_space()?;
    let lockstep_timeout =
        Duration::try_from_secs_f64(args.lockstep_timeout_s).context("--lockstep-timeout-s")?;
    let status_every = Duration::try_from_secs_f64(args.status_every_s).context("--status-every-s")?;
    let cfg = LoopConfig {
        mode: if args.eval { ActMode::Deterministic } else { ActMode::Stochastic },
        rate: match args.rate_hz {
            Some(hz) if hz.is_finite() && hz > 0.0 => Rate::Fixed(hz),
            Some(hz) => anyhow::bail!("--rate-hz must be a positive number, got {hz}"),
            None => Rate::AsFastAsPossible,
        },
        weight_staleness: args
            .weight_staleness_s
            .map(Duration::try_from_secs_f64)
            .transpose()
            .context("--weight-staleness-s")?,
        seed: args.seed.wrapping_add(0x5eed),
    };
    let steps = Arc::new(crossbeam_queue::ArrayQueue::new(4096));
    let mailbox = WeightMailbox::default();
    let mut control = ControlLoop::new(task, primitive, cfg, steps.clone(), mailbox.clone());
    let session = zenoh::open(args.net.zenoh_config()?).wait().map_err(anyhow::Error::msg)?;
    let link_cfg = LinkConfig {
        agent_id: args.agent_id.clone(),
        keys,
        method: args.method,
        batch_size: args.batch,
        resend_capacity: 1 << 20,
        resend_after: Duration::from_secs(2),
        state_every: args.state_every,
        status_every,
        primitive: Some(summary),
        start_running: !args.wait_for_start,
    };
    let link = AgentLink::spawn(session, link_cfg, steps, mailbox.clone(), control.counters.clone())?;
    let operator = link.counters.operator.clone();
    control.estop = operator.estop.clone();
    let (mut successes, mut sent, mut sync_timeouts) = (0u64, 0u64, 0u64);
    for e in 0..args.episodes {
        // Operator: hold while not running (before Start, after an e-stop); leave on Stop.
        if !operator.running.load(Ordering::Relaxed) && !operator.stop.load(Ordering::Relaxed) {
            tracing::info!("episode {e}: waiting for the operator's Start");
            while !operator.running.load(Ordering::Relaxed) && !operator.stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        if operator.stop.load(Ordering::Relaxed) {
            tracing::info!("stopping on the operator's request after {e} episodes");
            break;
        }
        if !args.free_running {
            let in_use = control.policy.version();
            match link.wait_for_learner(sent, &mailbox, in_use, lockstep_timeout) {
                LearnerSync::InStep { .. } | LearnerSync::NoLearner | LearnerSync::Paused => {}
                LearnerSync::TimedOut => {
                    sync_timeouts += 1;
                    tracing::warn!(
                        "episode {e}: learner not caught up after {:.0} s; starting anyway ({sync_timeouts} so far)",
                        lockstep_timeout.as_secs_f64()
                    );
                }
            }
        }
        match control.swap_weights() {
            Some(Ok(v)) => tracing::debug!("episode {e}: policy version {v}"),
            Some(Err(err)) => tracing::warn!("episode {e}: rejected weights: {err}"),
            None => {}
        }
        let rec = control.run_episode(e)?;
        if rec.estopped {
            tracing::warn!("episode {e} ended by the emergency stop after {} steps", rec.length);
        }
        successes += rec.success as u64;
        sent += rec.length as u64;
        while link.episodes.push(rec).is_err() {
            std::thread::sleep(Duration::from_millis(1));
        }
        if (e + 1) % 10 == 0 || e + 1 == args.episodes {
            tracing::info!(
                "{}: episode {}/{} return {:.1} success rate so far {:.2} policy v{}",
                args.agent_id,
                e + 1,
                args.episodes,
                rec.episode_return,
                successes as f64 / (e + 1) as f64,
                rec.policy_version
            );
        }
    }
    link.shutdown(Duration::from_secs_f64(args.ack_grace_s))
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => run(*args)?,
        Command::Primitive { command: PrimitiveCommand::Eval { case, out } } => {
            let result = kgrl_robot_agent::primitives::case::evaluate_case_file(&case)
                .with_context(|| format!("evaluating case {}", case.display()))?;
            let text = serde_json::to_string_pretty(&result)?;
            match out {
                Some(p) => {
                    std::fs::write(&p, text + "\n").with_context(|| format!("writing {}", p.display()))?
                }
                None => println!("{text}"),
            }
        }
        Command::Sim2d { command: Sim2dCommand::Geometry } => {
            let geometry = kgrl_robot_agent::sim2d::Sim2dGeometry::default();
            let params = kgrl_robot_agent::sim2d::setup::Sim2dPrimitiveParams::default();
            let rules = kgrl_robot_agent::sim2d::Sim2dRules::default();
            let mut v = serde_json::to_value(&geometry)?;
            v["t_s"] = params.t_s.into();
            v["horizon"] = rules.horizon.into();
            println!("{}", serde_json::to_string_pretty(&v)?);
        }
        Command::Sim2d { command: Sim2dCommand::Demos { out } } => {
            let paths = kgrl_robot_agent::sim2d::demos::write_demos(&out)
                .with_context(|| format!("writing demonstrations to {}", out.display()))?;
            for p in paths {
                println!("{}", p.display());
            }
        }
    }
    Ok(())
}
