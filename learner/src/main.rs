//! `learner`: the TQC learner service (see `kgrl_learner::service` for flags, settings, keys and
//! the acknowledgement rule).

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use kgrl_learner::service::{self, progress::LogWriter, RunOptions, ServiceConfig};

/// TQC learner service: trains on the agents' transitions, publishes policy weights over Zenoh.
#[derive(Debug, Parser)]
#[command(name = "learner", version, about)]
struct Cli {
    /// The learner's TOML settings file (`[env]`, `[tqc]`, `[publish]`, `[checkpoint]`; see
    /// deploy/configs/learner.toml). Without it: the thesis 2-D simulation defaults.
    /// (`--config` is the Zenoh config file, as for every binary.)
    #[arg(long, visible_alias = "learner-config", value_name = "FILE")]
    settings: Option<PathBuf>,
    /// Restore the newest usable checkpoint of DIR (default: the settings' `[checkpoint] dir`)
    /// and keep checkpointing there. A folder without any checkpoint yet starts fresh (logged),
    /// so a service unit can always pass `--resume`; one whose checkpoints are all unusable is an
    /// error (nothing is thrown away silently).
    #[arg(long, value_name = "DIR", num_args = 0..=1)]
    resume: Option<Option<PathBuf>>,
    /// Stop after this many gradient steps in total (final checkpoint, exit 0).
    #[arg(long, value_name = "N")]
    max_updates: Option<u64>,
    /// Stop after this many seconds (final checkpoint, exit 0).
    #[arg(long, value_name = "S")]
    exit_after_seconds: Option<f64>,
    /// Plain log lines even when stderr is a terminal (no progress bar).
    #[arg(long)]
    no_progress: bool,
    /// Overrides `[tqc] seed` (network initialisation, minibatch sampling, exploration noise).
    #[arg(long, value_name = "N")]
    seed: Option<u64>,
    /// Overrides `[tqc] threads` (libtorch intra-op threads on CPU).
    #[arg(long, value_name = "N")]
    threads: Option<usize>,
    /// Overrides `[checkpoint] dir`.
    #[arg(long, value_name = "DIR")]
    checkpoint_dir: Option<PathBuf>,
    #[command(flatten)]
    net: kgrl_session::ConnectArgs,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(|| LogWriter)
        .init();

    let mut settings = match &cli.settings {
        Some(path) => ServiceConfig::from_file(path)?,
        None => ServiceConfig::default(),
    };
    if let Some(seed) = cli.seed {
        settings.tqc.seed = seed;
    }
    if let Some(threads) = cli.threads {
        anyhow::ensure!(threads >= 1, "--threads must be at least 1");
        settings.tqc.threads = Some(threads);
    }
    if let Some(dir) = cli.checkpoint_dir {
        settings.checkpoint.dir = dir;
    }
    let resume = cli.resume.map(|dir| dir.unwrap_or_else(|| settings.checkpoint.dir.clone()));
    let exit_after = match cli.exit_after_seconds {
        Some(s) => Some(Duration::try_from_secs_f64(s).context("--exit-after-seconds")?),
        None => None,
    };
    let opts = RunOptions {
        net: cli.net,
        settings,
        resume,
        max_updates: cli.max_updates,
        exit_after,
        progress_bar: !cli.no_progress,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("learner-io")
        .build()
        .context("starting the tokio runtime")?;
    let outcome = runtime.block_on(service::run(opts))?;
    tracing::info!(
        reason = %outcome.reason,
        updates = outcome.updates,
        policy_version = outcome.policy_version,
        checkpoint = %outcome.final_checkpoint.display(),
        "learner stopped"
    );
    Ok(())
}
