//! Control-step latency of the agent with policy inference (median, p99, allocations per step).
//!
//! `cargo run --release -p kgrl-robot-agent --example bench_agent [-- --episodes N --out PATH]`
//!
//! Each timed step does what `ControlLoop::run_episode` does per step: the pure-Rust 2×256 actor
//! (stochastic: sample, tanh, rescale) → `RecedingHorizon::step` → command the adapter → read the
//! observation → push the fixed-size `StepRecord` into the bounded lock-free queue (drained by a
//! consumer thread, as the network side does). Cases:
//!
//! * obs 2 / act 2: the real `sim2d` adapter and its primitive (EU-KGRL, thesis parameters,
//!   restricted-zone constraints), h ∈ {0, 10, 50};
//! * obs 19 / act 6: the O = 6 insertion-like EU-KGRL primitive of the primitives benchmark
//!   (±2 cm XY box at every index) with a point-mass adapter (pose follows the command) and a
//!   19-entry observation (pose, commanded pose, a wrench of zeros, phase), h ∈ {0, 10, 50}.
//!
//! Single thread (the control thread), the queue's consumer on another. Writes
//! `results/bench/agent.json` (per case: obs, act, h, median_us, p99_us, allocations_per_step).

#[path = "../benches/bench_cases.rs"]
mod bench_cases;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use crossbeam_queue::ArrayQueue;
use kgrl_protocol::{Activation, PolicyArchitecture, PolicyWeights, RewardTerms};
use kgrl_robot_agent::control::StepRecord;
use kgrl_robot_agent::policy::{ActMode, PolicyMlp};
use kgrl_robot_agent::primitives::{Method, RecedingHorizon};
use kgrl_robot_agent::sim2d::setup::{build, reference, Sim2dPrimitiveParams};
use kgrl_robot_agent::sim2d::{Sim2dGeometry, Sim2dRules};
use kgrl_robot_agent::task::{Sim2dTask, Task, MAX_ACT, MAX_OBS};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

#[path = "../tests/common/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::{ALLOCS, COUNTING};

fn policy(obs: usize, act: usize) -> PolicyMlp {
    let arch = PolicyArchitecture {
        obs_dim: obs as u32,
        act_dim: act as u32,
        hidden: vec![256, 256],
        activation: Activation::Relu,
        action_low: vec![-1.0; act],
        action_high: vec![1.0; act],
    };
    let w = PolicyWeights::from_fn(1, 0, arch, |_, i| ((i * 7919) % 101) as f32 / 1000.0 - 0.05);
    let mut p = PolicyMlp::untrained(obs, act);
    p.load(&w).expect("valid weights");
    p
}

/// A point mass whose pose follows the command; 19 observations.
struct PointMass6 {
    pose: [f64; 6],
    cmd: [f64; 6],
    n: usize,
}

impl PointMass6 {
    fn observe(&self, obs: &mut [f32]) {
        for i in 0..6 {
            obs[i] = self.pose[i] as f32;
            obs[6 + i] = self.cmd[i] as f32;
            obs[12 + i] = 0.0;
        }
        obs[18] = self.n as f32 / 400.0;
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

struct Measured {
    samples: Vec<f64>,
    allocations: usize,
}

/// Runs `episodes × horizon` control steps; `step(n)` does step `n ≥ 1` and returns whether the
/// episode ended; `step(0)` starts an episode (not timed).
fn measure(episodes: usize, horizon: usize, mut step: impl FnMut(usize) -> bool) -> Measured {
    let mut samples = Vec::with_capacity(episodes * horizon);
    ALLOCS.store(0, Ordering::Relaxed);
    for _ in 0..episodes {
        step(0);
        COUNTING.store(true, Ordering::Relaxed);
        for n in 1..=horizon {
            let t = Instant::now();
            let done = step(n);
            let dt = t.elapsed().as_secs_f64() * 1e6;
            COUNTING.store(false, Ordering::Relaxed);
            samples.push(dt); // capacity reserved up front: no allocation
            COUNTING.store(true, Ordering::Relaxed);
            if done {
                break;
            }
        }
        COUNTING.store(false, Ordering::Relaxed);
    }
    Measured { samples, allocations: ALLOCS.load(Ordering::Relaxed) }
}

fn record(obs: &[f32], next: &[f32], action: &[f32]) -> StepRecord {
    let mut r = StepRecord {
        episode_id: 0,
        step: 1,
        obs_dim: obs.len() as u8,
        act_dim: action.len() as u8,
        obs: [0.0; MAX_OBS],
        action: [0.0; MAX_ACT],
        next_obs: [0.0; MAX_OBS],
        reward: 0.0,
        terms: RewardTerms::default(),
        terminated: false,
        truncated: false,
        pose: [0.0; 6],
        commanded: [0.0; 6],
        wrench: None,
    };
    r.obs[..obs.len()].copy_from_slice(obs);
    r.next_obs[..next.len()].copy_from_slice(next);
    r.action[..action.len()].copy_from_slice(action);
    r
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| args.iter().position(|a| a == name).map(|i| args[i + 1].clone());
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf();
    let out_path =
        arg("--out").map(std::path::PathBuf::from).unwrap_or_else(|| root.join("results/bench/agent.json"));
    let episodes: usize = arg("--episodes").map(|s| s.parse()).transpose()?.unwrap_or(20);

    // The network side: a consumer draining the queue.
    let queue = Arc::new(ArrayQueue::<StepRecord>::new(4096));
    let stop = Arc::new(AtomicBool::new(false));
    let (q, s) = (queue.clone(), stop.clone());
    let consumer = std::thread::spawn(move || {
        let mut n = 0u64;
        while !s.load(Ordering::Relaxed) {
            while q.pop().is_some() {
                n += 1;
            }
            std::thread::yield_now();
        }
        n
    });
    let push = |r: StepRecord| {
        let mut r = r;
        while let Err(back) = queue.push(r) {
            r = back;
            std::thread::yield_now();
        }
    };

    let mut cases = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for h in [0usize, 10, 50] {
        // obs 2 / act 2: sim2d.
        let mut params = Sim2dPrimitiveParams::default();
        params.recipe.h = h;
        let geometry = Sim2dGeometry::default();
        let mut prim = build(Method::EuKgrl, &params, &geometry, reference(&params)?)?;
        let rules = Sim2dRules::default();
        let horizon = rules.horizon;
        let mut task = Sim2dTask::new(geometry, rules, 3);
        let mut pol = policy(2, 2);
        let start = [prim.null_trajectory()[(0, 0)], prim.null_trajectory()[(0, 1)]];
        let (mut obs, mut next, mut a, mut zeta, mut cmd) =
            ([0f32; 2], [0f32; 2], [0f32; 2], [0f64; 2], [0f64; 2]);
        let m = measure(episodes, horizon, |n| {
            if n == 0 {
                prim.reset();
                task.begin_episode(0, &start).unwrap();
                task.observe(&mut obs).unwrap();
                return false;
            }
            pol.act(&obs, ActMode::Stochastic, &mut rng, &mut a);
            pol.rescale(&mut a, &mut zeta);
            prim.step(n, &zeta, &mut cmd).unwrap();
            let st = task.apply(&cmd).unwrap();
            task.observe(&mut next).unwrap();
            push(record(&obs, &next, &a));
            obs = next;
            st.terminated || st.truncated
        });
        cases.push(summarise("sim2d EU-KGRL", 2, 2, h, m));

        // obs 19 / act 6: O = 6 primitive, point mass.
        let mut prim6 = RecedingHorizon::new(bench_cases::case_o6(h))?;
        let mut pol6 = policy(19, 6);
        let mut pm = PointMass6 { pose: [0.0; 6], cmd: [0.0; 6], n: 0 };
        let (mut obs, mut next, mut a, mut zeta) = ([0f32; 19], [0f32; 19], [0f32; 6], [0f64; 6]);
        let m = measure(episodes, bench_cases::N, |n| {
            if n == 0 {
                prim6.reset();
                pm.n = 0;
                pm.observe(&mut obs);
                return false;
            }
            pol6.act(&obs, ActMode::Stochastic, &mut rng, &mut a);
            pol6.rescale(&mut a, &mut zeta);
            let mut c = [0f64; 6];
            prim6.step(n, &zeta, &mut c).unwrap();
            pm.cmd = c;
            pm.pose = c; // the point mass follows the command
            pm.n = n;
            pm.observe(&mut next);
            push(record(&obs, &next, &a));
            obs = next;
            false
        });
        cases.push(summarise("O = 6 EU-KGRL, point mass", 19, 6, h, m));
    }
    stop.store(true, Ordering::Relaxed);
    let consumed = consumer.join().unwrap();

    let doc = json!({
        "command": "cargo run --release -p kgrl-robot-agent --example bench_agent",
        "machine": kgrl_session::machine(),
        "episodes_per_case": episodes,
        "transitions_consumed": consumed,
        "target": "p99 <= 1000 us per control step on one core",
        "cases": cases,
    });
    if let Some(dir) = out_path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(&out_path, serde_json::to_string_pretty(&doc)? + "\n")?;
    println!("| case | obs | act | h | median µs | p99 µs | max µs | allocations/step |");
    println!("|---|---|---|---|---|---|---|---|");
    for c in doc["cases"].as_array().unwrap() {
        println!(
            "| {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {} |",
            c["case"].as_str().unwrap(),
            c["obs"],
            c["act"],
            c["h"],
            c["median_us"].as_f64().unwrap(),
            c["p99_us"].as_f64().unwrap(),
            c["max_us"].as_f64().unwrap(),
            c["allocations_per_step"]
        );
    }
    println!("wrote {}", out_path.display());
    Ok(())
}

fn summarise(case: &str, obs: usize, act: usize, h: usize, m: Measured) -> serde_json::Value {
    let mut s = m.samples;
    s.sort_by(f64::total_cmp);
    json!({
        "case": case,
        "obs": obs,
        "act": act,
        "h": h,
        "steps": s.len(),
        "median_us": percentile(&s, 0.5),
        "p99_us": percentile(&s, 0.99),
        "max_us": s[s.len() - 1],
        "allocations_per_step": m.allocations as f64 / s.len() as f64,
    })
}
