//! Criterion benchmark of the receding-horizon primitive: per-step latency for O = 2 and O = 6
//! at h = 0, 10, 50 (N = 400), and the precompute time. Per-step p99 and the NumPy ratio come
//! from `examples/bench_primitives.rs`.

#[path = "bench_cases.rs"]
mod bench_cases;

use bench_cases::*;
use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use kgrl_robot_agent::primitives::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("primitives_step");
    for (o, mk) in [(2usize, case_o2 as fn(usize) -> RecedingConfig), (6, case_o6)] {
        for h in [0usize, 10, 50] {
            let mut rh = RecedingHorizon::new(mk(h)).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let zetas: Vec<Vec<f64>> =
                (0..N).map(|_| (0..o).map(|_| rng.random_range(-1.0..=1.0)).collect()).collect();
            let mut out = vec![0.0; o];
            let mut n = 0usize;
            g.bench_function(format!("step_o{o}_h{h}"), |b| {
                b.iter(|| {
                    n = n % N + 1;
                    if n == 1 {
                        rh.reset();
                    }
                    rh.step(n, &zetas[n - 1], &mut out).unwrap();
                    std::hint::black_box(&out);
                })
            });
        }
    }
    g.finish();
    let mut g = c.benchmark_group("primitives_precompute");
    g.sample_size(10);
    for (o, mk) in [(2usize, case_o2 as fn(usize) -> RecedingConfig), (6, case_o6)] {
        for h in [10usize, 50] {
            g.bench_function(format!("new_o{o}_h{h}"), |b| {
                b.iter_batched(|| mk(h), |cfg| RecedingHorizon::new(cfg).unwrap(), BatchSize::LargeInput)
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
