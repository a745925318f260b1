//! Per-step latency of `RecedingHorizon::step` (median, p99) against a NumPy/SciPy peer.
//!
//! `cargo run --release -p kgrl-robot-agent --example bench_primitives [-- --python PATH --out PATH]`
//! Cases: O = 2 (box + half-plane, KGRL) and O = 6 (±2 cm XY box, EU-KGRL), N = 400,
//! h ∈ {0, 10, 50}, each precomputed by faer (default) and by the reference nalgebra path.
//! Writes `results/bench/primitives.json`.

#[path = "../benches/bench_cases.rs"]
mod bench_cases;

use bench_cases::*;
use kgrl_robot_agent::primitives::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use std::time::Instant;

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let k = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[k]
}

/// `episodes` rollouts of `N` steps with the bench's ζ stream (seed 1): the sorted step times
/// (µs) and every output, step-major.
fn rollouts(rh: &mut RecedingHorizon, o: usize, episodes: usize) -> anyhow::Result<(Vec<f64>, Vec<f64>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (mut out, mut zeta) = (vec![0.0; o], vec![0.0; o]);
    let mut samples = Vec::with_capacity(episodes * N);
    let mut outputs = Vec::with_capacity(episodes * N * o);
    for _ in 0..episodes {
        rh.reset();
        for n in 1..=N {
            zeta.iter_mut().for_each(|z| *z = rng.random_range(-1.0..=1.0));
            let t = Instant::now();
            rh.step(n, &zeta, &mut out)?;
            samples.push(t.elapsed().as_secs_f64() * 1e6);
            outputs.extend_from_slice(&out);
        }
    }
    samples.sort_by(f64::total_cmp);
    Ok((samples, outputs))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| args.iter().position(|a| a == name).map(|i| args[i + 1].clone());
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf();
    let python = arg("--python").unwrap_or_else(|| root.join(".venv/bin/python").display().to_string());
    let out_path = arg("--out")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root.join("results/bench/primitives.json"));
    let episodes: usize = arg("--episodes").map(|s| s.parse().unwrap()).unwrap_or(25);
    let py_steps: usize = arg("--py-steps").map(|s| s.parse().unwrap()).unwrap_or(120);
    let mut cases = Vec::new();
    for (o, mk) in [(2usize, case_o2 as fn(usize) -> RecedingConfig), (6, case_o6)] {
        for h in [0usize, 10, 50] {
            let cfg = mk(h);
            // The reference nalgebra precompute (the path before faer), same case, same run.
            let mut reference_cfg = cfg.clone();
            reference_cfg.precompute = Precompute::Nalgebra;
            let t0 = Instant::now();
            let mut reference_rh = RecedingHorizon::new(reference_cfg)?;
            let reference_precompute_ms = t0.elapsed().as_secs_f64() * 1e3;
            let t0 = Instant::now();
            let mut rh = RecedingHorizon::new(cfg.clone())?;
            let precompute_ms = t0.elapsed().as_secs_f64() * 1e3;
            let (reference_samples, reference_traj) = rollouts(&mut reference_rh, o, episodes)?;
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            let mut out = vec![0.0; o];
            let mut zeta = vec![0.0; o];
            let mut samples = Vec::with_capacity(episodes * N);
            let mut active_steps = 0usize;
            let mut worst = f64::NEG_INFINITY;
            let (mut traj_diff, mut traj_scale) = (0.0f64, 0.0f64);
            for _ in 0..episodes {
                rh.reset();
                for n in 1..=N {
                    zeta.iter_mut().for_each(|z| *z = rng.random_range(-1.0..=1.0));
                    let t = Instant::now();
                    let info = rh.step(n, &zeta, &mut out)?;
                    samples.push(t.elapsed().as_secs_f64() * 1e6);
                    if info.active > 0 {
                        active_steps += 1;
                    }
                    if let Some(v) = info.max_violation {
                        worst = worst.max(v);
                    }
                    let k = samples.len() - 1;
                    for d in 0..o {
                        traj_diff = traj_diff.max((out[d] - reference_traj[k * o + d]).abs());
                        traj_scale = traj_scale.max(reference_traj[k * o + d].abs());
                    }
                }
            }
            let steps = samples.len();
            samples.sort_by(f64::total_cmp);
            let median = percentile(&samples, 0.5);
            let p99 = percentile(&samples, 0.99);
            // Python peer: the same steps (evenly spread over the reference) and ζ.
            let mut rng = ChaCha8Rng::seed_from_u64(2);
            let ns: Vec<usize> = (0..py_steps).map(|k| 1 + k * N / py_steps).collect();
            let mut zs = Vec::new();
            let mut rust_out = Vec::new();
            for &n in &ns {
                let z: Vec<f64> = (0..o).map(|_| rng.random_range(-1.0..=1.0)).collect();
                rh.reset();
                rh.step(n, &z, &mut out)?;
                zs.push(z);
                rust_out.push(out.clone());
            }
            let r = &cfg.reference;
            let sig_lc: Vec<Vec<Vec<f64>>> = rh
                .sigma_lc()
                .iter()
                .map(|m| (0..o).map(|i| (0..o).map(|j| m[(i, j)]).collect()).collect())
                .collect();
            let cons: Vec<Vec<(Vec<f64>, f64)>> =
                (1..=N).map(|i| cfg.constraints.rows(i).map(|(g, c)| (g.to_vec(), c)).collect()).collect();
            let case = json!({
                "s": r.s, "mu": (0..N).map(|i| r.mu.row(i).iter().copied().collect::<Vec<f64>>()).collect::<Vec<_>>(),
                "sigma_lc": sig_lc, "lambda": cfg.lambda, "beta": cfg.beta, "h": h,
                "length_scale": 0.1, "amplitude": 1.0, "constraints": cons,
                "n": ns, "zeta": zs, "rust_out": rust_out,
            });
            let tmp = std::env::temp_dir().join(format!("kgrl_bench_case_o{o}_h{h}.json"));
            std::fs::write(&tmp, case.to_string())?;
            let py = std::process::Command::new(&python)
                .arg(root.join("robot-agent/benches/numpy_step.py"))
                .arg(&tmp)
                .output()?;
            anyhow::ensure!(
                py.status.success(),
                "python peer failed: {}",
                String::from_utf8_lossy(&py.stderr)
            );
            let pv: serde_json::Value = serde_json::from_slice(&py.stdout)?;
            let np_median = pv["median_us"].as_f64().unwrap();
            let row = json!({
                "o": o, "h": h, "n_ref": N, "method": format!("{:?}", cfg.method),
                "constraints_per_index": cfg.constraints.count(1),
                "steps": steps, "median_us": median, "p99_us": p99, "max_us": samples[steps - 1],
                "precompute_ms": precompute_ms, "table_mib": rh.table_bytes() as f64 / (1024.0 * 1024.0),
                "nalgebra": {
                    "precompute_ms": reference_precompute_ms,
                    "table_mib": reference_rh.table_bytes() as f64 / (1024.0 * 1024.0),
                    "median_us": percentile(&reference_samples, 0.5),
                    "p99_us": percentile(&reference_samples, 0.99),
                },
                "precompute_speedup": reference_precompute_ms / precompute_ms,
                "max_trajectory_diff_vs_nalgebra": traj_diff,
                "trajectory_scale": traj_scale,
                "active_step_fraction": active_steps as f64 / steps as f64,
                "max_window_violation": worst,
                "numpy_median_us": np_median, "numpy_p99_us": pv["p99_us"], "numpy_steps": pv["steps"],
                "numpy_max_abs_diff": pv["max_abs_diff"],
                "ratio": np_median / median,
            });
            println!("{row}");
            cases.push(row);
        }
    }
    let cpu = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|s| {
        s.lines()
            .find(|l| l.starts_with("model name"))
            .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
    });
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .current_dir(&root)
            .output()
            .ok()
            .filter(|o| o.status.success())
    };
    let commit = git(&["rev-parse", "HEAD"]).map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).map(|o| !o.stdout.is_empty());
    let doc = json!({
        "command": "cargo run --release -p kgrl-robot-agent --example bench_primitives",
        "commit": commit, "dirty": dirty,
        "cpu": cpu, "threads": 1, "lambda": LAMBDA, "beta": BETA, "length_scale": 0.1,
        "note": "median/p99 over every step of `episodes` rollouts of N steps with random zeta in [-1,1]^O; precompute = Precompute::Faer (default), `nalgebra` = Precompute::Nalgebra (the reference path before faer) on the same case in the same run, precompute_speedup = its precompute_ms / ours, max_trajectory_diff_vs_nalgebra over every output of the same rollouts; numpy = benches/numpy_step.py (per-step rebuild + scipy L-BFGS-B) on `numpy_steps` steps; ratio = numpy_median_us / median_us",
        "episodes": episodes, "cases": cases,
    });
    if let Some(p) = out_path.parent() {
        std::fs::create_dir_all(p)?;
    }
    std::fs::write(&out_path, serde_json::to_string_pretty(&doc)? + "\n")?;
    println!("wrote {}", out_path.display());
    Ok(())
}
