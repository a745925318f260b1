//! Device choice: CUDA when present, else CPU; the same code runs on both.

use crate::config::DeviceChoice;
use tch::Device;

/// `device = "cuda"` on a machine where libtorch sees no GPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("device = \"cuda\" but tch::Cuda::is_available() is false")]
pub struct CudaUnavailable;

/// Resolve the configured device. `Cuda` without a usable GPU is an error (a silent fallback
/// would hide a misconfigured deployment); `Auto` falls back to the CPU.
pub fn select(choice: DeviceChoice) -> Result<Device, CudaUnavailable> {
    match choice {
        DeviceChoice::Cpu => Ok(Device::Cpu),
        DeviceChoice::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        DeviceChoice::Cuda => Err(CudaUnavailable),
        DeviceChoice::Auto => Ok(Device::cuda_if_available()),
    }
}

/// Set libtorch's intra-op thread count (`None` = all available cores). Process-wide.
pub fn set_threads(threads: Option<usize>) -> usize {
    let n = threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    tch::set_num_threads(n as i32);
    n
}
