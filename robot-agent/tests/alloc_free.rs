//! The per-step path of `RecedingHorizon::step` performs no heap allocation (method.md §10).
//! A counting global allocator counts every allocation of this test binary; the test runs many
//! steps with random ζ after construction and asserts that the counter does not move.

mod common;

use common::*;
use kgrl_robot_agent::primitives::*;
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::SeqCst);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn run(method: Method, o: usize, h: usize) -> (usize, usize) {
    let n = 60;
    let mut cfg = config(reference(n, o, 11), 20.0, 5.0, h);
    cfg.method = method;
    cfg.constraints = box_halfplane(n, o, 0.25, o == 2);
    cfg.eu = Some(EuConfig {
        t_s: 30,
        c_mod: 20.0,
        sigma_e: SigmaE::Constant(DMatrix::identity(o, o) * 2e-3),
        mode: EuMode::Replace,
    });
    let mut rh = RecedingHorizon::new(cfg).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut out = vec![0.0; o];
    let mut zeta = vec![0.0; o];
    let mut active_steps = 0usize;
    // Warm-up step outside the counted region is not needed: construction preallocates all.
    let before = ALLOCS.load(Ordering::SeqCst);
    for episode in 0..40 {
        rh.reset();
        for step in 1..=n + 5 {
            for z in zeta.iter_mut() {
                *z = rng.random_range(-1.0..=1.0);
            }
            let info = rh.step(step, &zeta, &mut out).unwrap();
            if info.active > 0 {
                active_steps += 1;
            }
            std::hint::black_box(&out);
            let _ = episode;
        }
    }
    let after = ALLOCS.load(Ordering::SeqCst);
    (after - before, active_steps)
}

#[test]
fn step_does_not_allocate() {
    // Sanity: the counter does count.
    let before = ALLOCS.load(Ordering::SeqCst);
    let v = std::hint::black_box(vec![1u8; 16]);
    drop(v);
    assert!(ALLOCS.load(Ordering::SeqCst) > before, "the counting allocator does not count");
    let mut total_active = 0;
    for method in
        [Method::Kgrl, Method::EuKgrl, Method::EuKgrlCorrected, Method::Residual, Method::ResidualConstrained]
    {
        for (o, h) in [(2usize, 0usize), (2, 10), (6, 8)] {
            let (allocs, active) = run(method, o, h);
            assert_eq!(allocs, 0, "{method:?} O={o} h={h}: {allocs} allocations in the step loop");
            total_active += active;
        }
    }
    // The run exercised the QP (constraints became active), not only the trivial path.
    assert!(total_active > 100, "only {total_active} steps with active constraints");
}
