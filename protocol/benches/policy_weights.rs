//! Criterion benchmark of a policy push's message work: the checksum, `encode` (validates, so it
//! checksums again) and `decode` (validates and checksums) of the thesis's 2-D actor
//! (4 → 256 → 256 → 2 + 2, ReLU: 67 332 floats, 270 kB on the wire).
//!
//!     cargo bench -p kgrl-protocol --bench policy_weights

use criterion::{criterion_group, criterion_main, Criterion};
use kgrl_protocol::{
    decode_body, encode, Activation, Body, Envelope, Header, PolicyArchitecture, PolicyWeights,
};

fn thesis_actor() -> PolicyWeights {
    let arch = PolicyArchitecture::unit_range(4, 2, &[256, 256], Activation::Relu);
    PolicyWeights::from_fn(7, 700, arch, |t, i| ((t * 7919 + i) % 1000) as f32 * 1e-3 - 0.5)
}

fn bench(c: &mut Criterion) {
    let w = thesis_actor();
    let mut g = c.benchmark_group("policy_weights");
    g.bench_function("checksum", |b| b.iter(|| std::hint::black_box(&w).compute_checksum()));
    let msg = Envelope::new(Header::new("learner", 1), Body::PolicyWeights(w));
    g.bench_function("encode", |b| b.iter(|| encode(std::hint::black_box(&msg)).unwrap()));
    let bytes = encode(&msg).unwrap();
    println!("encoded policy push: {} bytes", bytes.len());
    g.bench_function("decode", |b| {
        b.iter(|| decode_body(std::hint::black_box(&bytes), "PolicyWeights").unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
