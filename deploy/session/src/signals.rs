//! What the binaries share at start-up: SIGINT / SIGTERM as a stop flag, and logging.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Sets `stop` on the first SIGINT or SIGTERM (a thread with its own single-threaded tokio
/// runtime waits for them). `on_signal` runs once, just before, e.g. to log what stopping means.
/// A second SIGINT or SIGTERM ends the process at once (exit status 130), for a stop that hangs.
pub fn stop_on_signals(
    stop: Arc<AtomicBool>,
    on_signal: impl FnOnce() + Send + 'static,
) -> std::io::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    std::thread::Builder::new().name("signals".into()).spawn(move || {
        rt.block_on(async {
            use tokio::signal::unix::{signal, SignalKind};
            let (Ok(mut term), Ok(mut int)) =
                (signal(SignalKind::terminate()), signal(SignalKind::interrupt()))
            else {
                tracing::error!("cannot install the SIGTERM / SIGINT handlers");
                return;
            };
            tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
            on_signal();
            stop.store(true, Ordering::Relaxed);
            tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
            tracing::warn!("second SIGINT / SIGTERM: exiting now, without a clean stop");
            std::process::exit(130);
        })
    })?;
    Ok(())
}

/// Logs (to standard output) with `RUST_LOG` if set, else `default_filter` (e.g. `"info,zenoh=warn"`);
/// colours only when standard error is a terminal. Shared by the binaries (`kgrl`, `robot-agent`, `viz`, `vision`).
pub fn init_logging(default_filter: &str) {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| default_filter.into()),
        )
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}
