//! The machine a figure was measured on, as benches and studies record it.

/// `"<cores> cores, <CPU model>"` from `/proc/cpuinfo` and the available parallelism
/// (`"unknown CPU"` where `/proc/cpuinfo` has no model name).
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    format!("{cores} cores, {cpu}")
}
