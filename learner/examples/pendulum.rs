//! Learning check: TQC (sb3 defaults, rl-zoo's Pendulum-v1 setting `learning_rate = 1e-3`) on the
//! Rust Pendulum-v1. Passes when the mean return of the last 10 episodes is ≥ −200 within the step
//! budget for at least 2 of the seeds.
//!
//! cargo run --release -p kgrl-learner --example pendulum -- --seeds 0,1,2 --steps 20000

use clap::Parser;
use kgrl_learner::pendulum::Pendulum;
use kgrl_learner::{device, EnvSpec, Learner, TqcConfig, Transition};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

#[derive(Parser)]
struct Args {
    #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
    seeds: Vec<u64>,
    #[arg(long, default_value_t = 20_000)]
    steps: u64,
    /// Pass threshold on the mean return of the last 10 episodes.
    #[arg(long, default_value_t = -200.0)]
    threshold: f64,
}

struct RunResult {
    seed: u64,
    final_last10: f64,
    best_last10: f64,
    first_pass_step: Option<u64>,
    episodes: usize,
    secs: f64,
}

fn run(seed: u64, steps: u64, threshold: f64) -> anyhow::Result<RunResult> {
    let cfg = TqcConfig { learning_rate: 1e-3, seed, ..TqcConfig::default() };
    let spec = EnvSpec { action_low: vec![-2.0], action_high: vec![2.0], ..EnvSpec::unit_box(3, 1) };
    let mut learner = Learner::new(cfg, spec)?;
    let mut env = Pendulum::new(seed.wrapping_add(10_000));
    let mut act_rng = ChaCha8Rng::seed_from_u64(seed);
    act_rng.set_stream(2);

    let t0 = Instant::now();
    let mut obs = env.reset();
    let (mut ep_return, mut returns) = (0.0f64, Vec::<f64>::new());
    let (mut best, mut first_pass) = (f64::NEG_INFINITY, None);
    for step in 1..=steps {
        // sb3: uniform actions while num_timesteps < learning_starts, then the stochastic policy.
        let action = if learner.scheduler.in_warmup() {
            vec![act_rng.random_range(-1.0f32..1.0)]
        } else {
            learner.act(&obs, Some(&mut act_rng))
        };
        let torque = learner.spec.scale_action(&action)[0];
        let s = env.step(f64::from(torque));
        learner.ingest(&Transition {
            obs: obs.to_vec(),
            action,
            reward: s.reward,
            next_obs: s.obs.to_vec(),
            terminated: s.terminated,
            truncated: s.truncated,
        });
        ep_return += f64::from(s.reward);
        if s.terminated || s.truncated {
            returns.push(ep_return);
            ep_return = 0.0;
            obs = env.reset();
            if returns.len() >= 10 {
                let m = returns[returns.len() - 10..].iter().sum::<f64>() / 10.0;
                best = best.max(m);
                if m >= threshold && first_pass.is_none() {
                    first_pass = Some(step);
                }
                if returns.len() % 10 == 0 {
                    println!(
                        "seed {seed} step {step:6} episodes {:3} last-10 mean {m:8.1} ({:.0} s)",
                        returns.len(),
                        t0.elapsed().as_secs_f64()
                    );
                }
            }
        } else {
            obs = s.obs;
        }
        learner.train_owed(None);
    }
    let n = returns.len().min(10);
    let final_last10 = returns[returns.len() - n..].iter().sum::<f64>() / n as f64;
    Ok(RunResult {
        seed,
        final_last10,
        best_last10: best,
        first_pass_step: first_pass,
        episodes: returns.len(),
        secs: t0.elapsed().as_secs_f64(),
    })
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let threads = device::set_threads(None);
    println!("Pendulum-v1 TQC, {} steps, seeds {:?}, {threads} threads", args.steps, args.seeds);
    let mut results = Vec::new();
    for &seed in &args.seeds {
        results.push(run(seed, args.steps, args.threshold)?);
    }
    println!("\nseed | final last-10 mean | best last-10 mean | first step with last-10 >= {} | episodes | seconds", args.threshold);
    for r in &results {
        println!(
            "{:4} | {:18.1} | {:17.1} | {:>10} | {:8} | {:7.1}",
            r.seed,
            r.final_last10,
            r.best_last10,
            r.first_pass_step.map_or("never".to_string(), |s| s.to_string()),
            r.episodes,
            r.secs
        );
    }
    let passed = results.iter().filter(|r| r.first_pass_step.is_some()).count();
    let need = 2.min(results.len());
    println!(
        "{passed}/{} seeds reached a last-10 mean >= {} within {} steps (need {need}): {}",
        results.len(),
        args.threshold,
        args.steps,
        if passed >= need { "PASS" } else { "FAIL" }
    );
    if passed < need {
        std::process::exit(1);
    }
    Ok(())
}
