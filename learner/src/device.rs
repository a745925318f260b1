//! Device choice: CUDA when present, else CPU; the same code runs on both.

use crate::config::DeviceChoice;
use tch::Device;

/// Resolve the configured device. `Cuda` without a usable GPU is an error (a silent fallback
/// would hide a misconfigured deployment); `Auto` falls back to the CPU.
pub fn select(choice: DeviceChoice) -> anyhow::Result<Device> {
    match choice {
        DeviceChoice::Cpu => Ok(Device::Cpu),
        DeviceChoice::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        DeviceChoice::Cuda => anyhow::bail!("device = \"cuda\" but tch::Cuda::is_available() is false"),
        DeviceChoice::Auto => Ok(Device::cuda_if_available()),
    }
}

/// Set libtorch's intra-op thread count (`None` = all available cores). Process-wide.
pub fn set_threads(threads: Option<usize>) -> usize {
    let n = threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    tch::set_num_threads(n as i32);
    n
}
