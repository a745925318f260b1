//! TQC gradient steps per second with the thesis networks (2×256, 2 critics × 25 quantiles,
//! batch 256), next to sb3-contrib's TQC timed in the same run (learner/benches/sb3_updates.py),
//! plus achieved GFLOP/s against this machine's measured sgemm rate. Writes
//! results/bench/learner.json.
//!
//! cargo run --release -p kgrl-learner --example bench_updates
//!
//! FLOPs per update count the matmuls only: `2·in·out` per layer per sample for a forward pass,
//! and 3× that for a pass that is back-propagated (forward + backward ≈ 3× forward). Per update:
//! actor(s) with backward, actor(s') forward, target critics(s', a') forward, critics(s, a) with
//! backward, critics(s, a_π) with backward — the same nominal count for both implementations.

use clap::Parser;
use kgrl_learner::{device, DeviceChoice, EnvSpec, Learner, TqcConfig, Transition};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

#[derive(Parser)]
struct Args {
    /// Timed updates per repetition.
    #[arg(long, default_value_t = 200)]
    updates: usize,
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Thread counts to measure (default: 1 and the core count).
    #[arg(long, value_delimiter = ',')]
    threads: Vec<usize>,
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Skip the sb3-contrib side.
    #[arg(long)]
    no_sb3: bool,
    #[arg(long, default_value = "results/bench/learner.json")]
    out: PathBuf,
}

fn repo_root() -> PathBuf {
    std::env::var_os("KGRL_ROOT")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".."))
}

fn mlp_macs(sizes: &[usize]) -> f64 {
    sizes.windows(2).map(|w| (w[0] * w[1]) as f64).sum()
}

/// Nominal matmul FLOPs of one TQC update (see the module doc).
fn flops_per_update(cfg: &TqcConfig, obs: usize, act: usize) -> f64 {
    let b = cfg.batch_size as f64;
    let h = &cfg.net_arch;
    let mut actor = vec![obs];
    actor.extend(h);
    let actor_fwd = 2.0 * (mlp_macs(&actor) + 2.0 * (h[h.len() - 1] * act) as f64);
    let mut critic = vec![obs + act];
    critic.extend(h);
    critic.push(cfg.n_quantiles);
    let critics_fwd = 2.0 * cfg.n_critics as f64 * mlp_macs(&critic);
    b * (3.0 * actor_fwd + actor_fwd + critics_fwd + 3.0 * critics_fwd + 3.0 * critics_fwd)
}

fn sgemm_gflops(device: Device) -> f64 {
    let n = 2048i64;
    let a = Tensor::randn([n, n], (Kind::Float, device));
    let b = Tensor::randn([n, n], (Kind::Float, device));
    let mut best = f64::INFINITY;
    for i in 0..6 {
        let t0 = Instant::now();
        let c = a.matmul(&b);
        let _ = c.double_value(&[0, 0]); // sync
        if i > 0 {
            best = best.min(t0.elapsed().as_secs_f64());
        }
    }
    2.0 * (n as f64).powi(3) / best / 1e9
}

fn rust_updates_per_s(
    cfg: &TqcConfig,
    obs: usize,
    act: usize,
    updates: usize,
    reps: usize,
) -> anyhow::Result<f64> {
    let mut l = Learner::new(cfg.clone(), EnvSpec::unit_box(obs, act))?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for _ in 0..10_000 {
        let mut v = |n: usize| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
        let (o, a, o2, r) = (v(obs), v(act), v(obs), v(1)[0]);
        let t = Transition {
            obs: o,
            action: a,
            reward: r,
            next_obs: o2,
            terminated: rng.random::<f32>() < 0.05,
            truncated: false,
        };
        l.ingest(&t);
    }
    for _ in 0..20 {
        l.train_step();
    }
    let _ = l.tqc.actor.mu.weight.double_value(&[0, 0]);
    let mut rates = Vec::new();
    for _ in 0..reps {
        let t0 = Instant::now();
        let mut last = None;
        for _ in 0..updates {
            last = Some(l.train_step());
        }
        let _ = last.unwrap().critic_loss.double_value(&[]); // sync (no-op on CPU)
        rates.push(updates as f64 / t0.elapsed().as_secs_f64());
    }
    rates.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Ok(rates[rates.len() / 2])
}

fn sb3_updates_per_s(
    obs: usize,
    act: usize,
    updates: usize,
    reps: usize,
    threads: usize,
) -> anyhow::Result<f64> {
    let root = repo_root();
    let python = root.join(".venv/bin/python");
    let out = Command::new(&python)
        .arg(root.join("learner/benches/sb3_updates.py"))
        .args(["--obs", &obs.to_string(), "--act", &act.to_string()])
        .args(["--updates", &updates.to_string(), "--reps", &reps.to_string()])
        .args(["--threads", &threads.to_string()])
        .output()?;
    anyhow::ensure!(out.status.success(), "sb3_updates.py failed: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8(out.stdout)?;
    let v: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap_or(""))?;
    eprintln!("  sb3: {}", v);
    v["updates_per_s"].as_f64().ok_or_else(|| anyhow::anyhow!("no updates_per_s"))
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let choice: DeviceChoice = serde_json::from_value(json!(args.device))?;
    let dev = device::select(choice)?;
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mut threads = args.threads.clone();
    if threads.is_empty() {
        threads = vec![1, cores];
        threads.dedup();
    }
    let mut cases = Vec::new();
    for &th in &threads {
        device::set_threads(Some(th));
        let sgemm = sgemm_gflops(dev);
        eprintln!("threads {th}: sgemm {sgemm:.1} GFLOP/s");
        for &(obs, act) in &[(2usize, 2usize), (19, 6)] {
            let cfg = TqcConfig {
                target_entropy: kgrl_learner::TargetEntropy::Value(-(act as f64)),
                device: choice,
                buffer_size: 10_000,
                ..TqcConfig::thesis_sim()
            };
            let ups = rust_updates_per_s(&cfg, obs, act, args.updates, args.reps)?;
            let sb3 = if args.no_sb3 {
                None
            } else {
                Some(sb3_updates_per_s(obs, act, args.updates, args.reps, th)?)
            };
            let flops = flops_per_update(&cfg, obs, act);
            let gflops = ups * flops / 1e9;
            eprintln!(
                "  obs {obs:2} act {act}: rust {ups:7.1} upd/s, sb3 {}, {gflops:.1} GFLOP/s ({:.0} MFLOP/update)",
                sb3.map_or("-".into(), |s| format!("{s:7.1} upd/s (ratio {:.2})", ups / s)),
                flops / 1e6
            );
            cases.push(json!({
                "obs": obs,
                "act": act,
                "device": format!("{dev:?}").to_lowercase(),
                "threads": th,
                "updates_per_s": ups,
                "sb3_updates_per_s": sb3,
                "ratio": sb3.map(|s| ups / s),
                "gflops": gflops,
                "sgemm_gflops": sgemm,
                "mflop_per_update": flops / 1e6,
            }));
        }
    }
    let report = json!({
        "benchmark": "TQC gradient steps/s, thesis networks (2x256, 2 critics x 25 quantiles, batch 256)",
        "command": std::iter::once("cargo run --release -p kgrl-learner --example bench_updates --".to_string())
            .chain(std::env::args().skip(1))
            .collect::<Vec<_>>()
            .join(" "),
        "load_average_at_end": std::fs::read_to_string("/proc/loadavg").ok().map(|s| s.trim().to_string()),
        "cores": cores,
        "updates_per_rep": args.updates,
        "reps": args.reps,
        "cases": cases,
    });
    let out = if args.out.is_absolute() { args.out.clone() } else { repo_root().join(&args.out) };
    if let Some(p) = out.parent() {
        std::fs::create_dir_all(p)?;
    }
    std::fs::write(&out, serde_json::to_string_pretty(&report)? + "\n")?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    eprintln!("wrote {}", out.display());
    Ok(())
}
