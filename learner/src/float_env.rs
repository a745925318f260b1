//! The training thread's floating-point environment: denormal (subnormal) floats flushed to zero.
//!
//! Adam's moments of a parameter whose gradient stays zero (the weights into a dead ReLU unit, for
//! one) decay geometrically, the first moment by β₁ = 0.9 per step, and within a few hundred
//! steps fall below `f32::MIN_POSITIVE` (1.2 × 10⁻³⁸) into the denormal range. There x86 cores take
//! a microcode assist on every operation: on this project's 2-core Xeon guest, `lerp_` (Adam's
//! first-moment update) over 213 k floats took 1.01 ms with denormal values against 57 µs with
//! normal ones (PyTorch 2.13, one thread). A fleet run's training thread spent 13 % of its time in
//! that one kernel (BENCHMARKS.md, "Learner: denormal floats").
//!
//! PyTorch's answer is `torch.set_flush_denormal(True)`; its C++ side
//! (`at::globalContext().setFlushDenormal`) is not in tch's bindings, so [`flush_denormals`] sets
//! the same two bits of the SSE control register itself: FTZ (results that would be denormal are
//! zero) and DAZ (denormal inputs are read as zero). Values of 10⁻³⁸ and below then count as zero:
//! no effect a training run can see, and none at all on the GPU (CUDA has its own settings).
//!
//! Rust code on that thread computes under the same setting. Rust's documentation of
//! `_mm_setcsr` warns that the compiler assumes the default floating-point environment, for
//! instance when it folds constants. The only effect here is on values the learner never relies
//! on: its own float code (the host quantile-Huber loop, the schedules) works far above 10⁻³⁸.
//!
//! The register is per thread. A thread created afterwards starts with its creator's setting (the
//! kernel copies the SSE state on `clone`), which is how libtorch's intra-op worker threads, created
//! by the training thread's first parallel operation, get it too (tested below). Only x86-64 is
//! handled; elsewhere [`flush_denormals`] changes nothing and says so.

/// MXCSR bit 15: flush denormal results to zero.
#[cfg(target_arch = "x86_64")]
const MXCSR_FTZ: u32 = 1 << 15;
/// MXCSR bit 6: treat denormal inputs as zero.
#[cfg(target_arch = "x86_64")]
const MXCSR_DAZ: u32 = 1 << 6;

#[cfg(target_arch = "x86_64")]
fn read_mxcsr() -> u32 {
    let mut csr = 0u32;
    // SAFETY: `stmxcsr` stores this thread's SSE control/status register into the 4 bytes `csr`
    // owns; nothing else is read or written.
    unsafe {
        std::arch::asm!("stmxcsr [{p}]", p = in(reg) &mut csr as *mut u32, options(nostack, preserves_flags));
    }
    csr
}

#[cfg(target_arch = "x86_64")]
fn write_mxcsr(csr: u32) {
    // SAFETY: `ldmxcsr` loads this thread's SSE control/status register from `csr`. Callers pass
    // the current value with only FTZ and DAZ changed (both supported by every x86-64 core); the
    // only effect is on denormal operands and results of later SSE/AVX float operations.
    unsafe {
        std::arch::asm!("ldmxcsr [{p}]", p = in(reg) &csr as *const u32, options(nostack, preserves_flags, readonly));
    }
}

/// Flushes denormal floats to zero on the calling thread and on every thread it creates from now
/// on. Returns whether the setting is in force (`false` on targets other than x86-64).
pub fn flush_denormals() -> bool {
    #[cfg(target_arch = "x86_64")]
    write_mxcsr(read_mxcsr() | MXCSR_FTZ | MXCSR_DAZ);
    denormals_flushed()
}

/// Whether denormal floats are flushed to zero on the calling thread.
pub fn denormals_flushed() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        let csr = read_mxcsr();
        csr & MXCSR_FTZ != 0 && csr & MXCSR_DAZ != 0
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use std::hint::black_box;
    use tch::Tensor;

    /// A denormal `f32` (below `f32::MIN_POSITIVE`).
    const DENORMAL: f32 = 1e-39;

    /// Clears FTZ and DAZ on this thread. A test thread starts with its creator's setting, which
    /// is flushed where the harness runs tests on its own thread (`--test-threads 1`) after a test
    /// there built a `Learner`.
    fn keep_denormals() {
        write_mxcsr(read_mxcsr() & !(MXCSR_FTZ | MXCSR_DAZ));
        assert!(!denormals_flushed());
    }

    #[test]
    fn denormals_survive_by_default_and_are_zero_once_flushed() {
        // On a thread of its own, so that no other test runs under this test's setting.
        std::thread::spawn(|| {
            keep_denormals();
            const { assert!(DENORMAL > 0.0 && DENORMAL < f32::MIN_POSITIVE) };
            assert_eq!(black_box(DENORMAL) * black_box(1.0f32), DENORMAL);
            assert!(flush_denormals() && denormals_flushed());
            // DAZ: a denormal input reads as zero; FTZ: a denormal result is zero.
            assert_eq!(black_box(DENORMAL) * black_box(1.0f32), 0.0);
            assert_eq!(black_box(f32::MIN_POSITIVE) * black_box(0.5f32), 0.0);
            // Normal values are untouched.
            assert_eq!(black_box(3.0f32) * black_box(0.5f32), 1.5);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn threads_created_after_the_flush_inherit_it_and_libtorch_kernels_obey_it() {
        std::thread::spawn(|| {
            flush_denormals();
            let child = std::thread::spawn(|| (denormals_flushed(), black_box(DENORMAL) * black_box(1.0f32)));
            assert_eq!(child.join().unwrap(), (true, 0.0));
            // A libtorch CPU kernel on this thread: Adam's first-moment update on denormal values.
            let m = Tensor::from_slice(&[DENORMAL; 64]);
            let _ = m.shallow_clone().lerp_(&Tensor::zeros([64], (tch::Kind::Float, tch::Device::Cpu)), 0.1);
            assert_eq!(m.abs().max().double_value(&[]), 0.0);
            // Large enough for libtorch to split across its intra-op workers (grain 32 768)
            // when it has more than one thread (this machine's default: one per core).
            let big = Tensor::from_slice(&vec![DENORMAL; 1 << 20]);
            // Stored as denormals (compared as bits: reading them as floats would flush them).
            let stored = Vec::<f32>::try_from(&big).unwrap();
            assert!(stored.iter().all(|x| x.to_bits() == DENORMAL.to_bits()));
            let _ = big.shallow_clone().lerp_(&big.zeros_like(), 0.1);
            assert_eq!(big.abs().max().double_value(&[]), 0.0, "threads: {}", tch::get_num_threads());
        })
        .join()
        .unwrap();
        // And without the flush the same update keeps a denormal.
        std::thread::spawn(|| {
            keep_denormals();
            let m = Tensor::from_slice(&[DENORMAL; 64]);
            let _ = m.shallow_clone().lerp_(&Tensor::zeros([64], (tch::Kind::Float, tch::Device::Cpu)), 0.1);
            assert!(m.abs().max().double_value(&[]) > 0.0);
        })
        .join()
        .unwrap();
    }
}
