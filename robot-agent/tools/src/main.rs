//! `robot-agent-tools`: the robot agent's offline tools, apart from the robot binary (which
//! keeps the runtime: `run`, `record`, `point-mass`). Subcommands are thin wrappers over
//! `kgrl_robot_agent`:
//!
//! ```text
//! robot-agent-tools primitive eval CASE [-o OUT]        # a primitive case file → JSON outputs
//! robot-agent-tools sim2d demos | geometry | case …     # the 2-D scene's demonstrations, geometry, peer cases
//! robot-agent-tools insertion geometry | demos | bound | check …
//! robot-agent-tools resim --log run.mcap [--agent a0]   # re-run the control code on a logged run
//! ```
//!
//! `robot-agent primitive | sim2d | insertion | resim …` still work: the robot binary hands them
//! to this one.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

mod insertion;

#[derive(Parser)]
#[command(name = "robot-agent-tools", version, about = "EU-KGRL robot agent: offline tools")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once at start: the size of its largest variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Movement primitives (LC-NS-KMP, KGRL, EU-KGRL).
    Primitive {
        #[command(subcommand)]
        command: PrimitiveCommand,
    },
    /// The insertion simulation: geometry, demonstrations, exploration bound, null-trajectory check.
    Insertion {
        #[command(subcommand)]
        command: insertion::InsertionCommand,
    },
    /// The thesis's 2-D simulation.
    Sim2d {
        #[command(subcommand)]
        command: Sim2dCommand,
    },
    /// Re-simulate a logged run: re-run the agent's control code (policy, primitive) on the
    /// observations, weights and per-episode facts of an MCAP log and check that it produces the
    /// logged actions and commanded poses bit for bit (exit status 1 on the first difference).
    Resim(Box<ResimArgs>),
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
    /// Write one (method, seed) run as a case file for the Python peer of `kgrl bench stack`
    /// (`deploy/benches/sb3_sim2d.py`): the primitive's reference, covariances and constraints,
    /// the start, the seeded goals, the scene and rules, and Rust outputs to check against.
    Case {
        /// kgrl | eu-kgrl
        #[arg(long, default_value = "eu-kgrl")]
        method: kgrl_protocol::Method,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Goals to write (one per episode).
        #[arg(long, default_value_t = 250)]
        episodes: usize,
        /// Fidelity samples (primitive outputs for random ζ the peer must reproduce).
        #[arg(long, default_value_t = 200)]
        check_steps: usize,
        /// Output JSON file.
        #[arg(long)]
        out: PathBuf,
    },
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
struct ResimArgs {
    /// The MCAP log: a run's `<run>/run.mcap` (`kgrl run`) or an agent's own `--mcap FILE`.
    #[arg(long)]
    log: PathBuf,
    /// The agent to re-simulate.
    #[arg(long, default_value = "a0")]
    agent: String,
    /// Re-simulate this episode only (default: every episode of the agent in the log).
    #[arg(long)]
    episode: Option<u64>,
    /// The run's key prefix, where the log holds several runs with this agent id.
    #[arg(long)]
    prefix: Option<String>,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

/// `robot-agent-tools resim`: reads the log (`kgrl_log_tools`), gathers the agent's messages
/// under its run's prefix and re-simulates them (`kgrl_robot_agent::resim`).
fn resim(a: ResimArgs) -> anyhow::Result<()> {
    use kgrl_log_tools::LogFile;
    use kgrl_protocol::Body;
    use kgrl_robot_agent::resim::{resimulate, AgentLog};
    use std::collections::{BTreeMap, BTreeSet};

    kgrl_protocol::keys::check_id(&a.agent).map_err(|e| anyhow::anyhow!("--agent `{}`: {e}", a.agent))?;
    let file = LogFile::open(&a.log)?;
    const NEEDED: [&str; 6] = [
        "AgentRunConfig",
        "PrimitiveSummary",
        "EpisodeSummary",
        "AgentState",
        "TransitionBatch",
        "PolicyWeights",
    ];
    let (mut messages, mut undecodable, mut total) = (Vec::new(), BTreeMap::<String, u64>::new(), 0u64);
    let end = file.scan(|m| {
        total += 1;
        if m.channel.kind == "Rejected" {
            let why = m.channel.metadata.get("error").cloned().unwrap_or_default();
            *undecodable.entry(why).or_default() += 1;
        } else if NEEDED.contains(&m.channel.kind.as_str()) {
            match kgrl_protocol::decode(m.data) {
                Ok(env) => messages.push((m.channel.key.clone(), env.body)),
                Err(e) => *undecodable.entry(e.to_string()).or_default() += 1,
            }
        }
    });
    if let Some(problem) = &end.problem {
        tracing::warn!("{}: {problem}", a.log.display());
    }
    if messages.is_empty() {
        let why = match undecodable.iter().next() {
            Some((e, n)) => format!("; {n} message(s) fail to decode: {e}"),
            None => String::new(),
        };
        anyhow::bail!(
            "{} holds {total} message(s), none an agent message this build (protocol version {}) can re-simulate from{why}",
            a.log.display(),
            kgrl_protocol::PROTOCOL_VERSION
        );
    }
    // The run's prefix: where this agent put its config.
    let leaf = format!("/agent/{}/config", a.agent);
    let prefixes: BTreeSet<String> = messages
        .iter()
        .filter(|(_, b)| matches!(b, Body::AgentRunConfig(c) if c.agent_id == a.agent))
        .filter_map(|(k, _)| k.strip_suffix(&leaf).map(str::to_owned))
        .collect();
    let prefix = match (&a.prefix, prefixes.len()) {
        (Some(p), _) => Some(p.clone()),
        (None, 0) => None,
        (None, 1) => prefixes.into_iter().next(),
        (None, _) => anyhow::bail!(
            "{} holds runs of agent `{}` under several prefixes ({}); choose one with --prefix",
            a.log.display(),
            a.agent,
            prefixes.into_iter().collect::<Vec<_>>().join(", ")
        ),
    };
    let mut log = AgentLog::new(&a.agent);
    for (key, body) in messages {
        if prefix.as_ref().is_none_or(|p| key.starts_with(&format!("{p}/"))) {
            log.add(body);
        }
    }
    let report = resimulate(&log, a.episode).with_context(|| format!("re-simulating {}", a.log.display()))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!("{report}");
    }
    if let Some(m) = report.first_mismatch() {
        anyhow::bail!("the re-simulation of `{}` differs from {}: {m}", a.agent, a.log.display());
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    kgrl_session::signals::init_logging("info");
    let cli = Cli::parse();
    match cli.command {
        Command::Resim(a) => resim(*a)?,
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
            v["t_s"] = params.recipe.t_s.into();
            v["horizon"] = rules.horizon.into();
            println!("{}", serde_json::to_string_pretty(&v)?);
        }
        Command::Insertion { command } => insertion::insertion(command)?,
        Command::Sim2d { command: Sim2dCommand::Case { method, seed, episodes, check_steps, out } } => {
            anyhow::ensure!(episodes > 0, "--episodes must be at least 1");
            let case = kgrl_robot_agent::sim2d::peer_case::peer_case(
                kgrl_robot_agent::resim::primitive_method(method),
                seed,
                episodes,
                check_steps,
            )?;
            std::fs::write(&out, serde_json::to_vec(&case)?)
                .with_context(|| format!("writing {}", out.display()))?;
            println!("{}", out.display());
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
