//! SIGINT / SIGTERM as a stop flag, for the long-running binaries (`kgrl`, `viz`, `vision`).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Sets `stop` on the first SIGINT or SIGTERM (a thread with its own single-threaded tokio
/// runtime waits for them). `on_signal` runs once, just before, e.g. to log what stopping means.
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
        })
    })?;
    Ok(())
}
