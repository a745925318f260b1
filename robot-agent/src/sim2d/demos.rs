//! The seeded generator of the nine 400-step demonstrations of the 2-D simulation.
//!
//! `robot-agent-tools sim2d demos --out robot-agent/data/sim2d` writes `demo_1.csv … demo_9.csv`
//! (columns `t, x, y`; `t = linspace(0, 1, 400)`), the files the simulation loads. They are
//! committed; the test `generated_demos_match_the_committed_files` keeps them in sync.
//!
//! Each demonstration is a smooth nominal path (monotone cubic through the waypoints below) plus
//! a smooth per-demo offset whose size follows an envelope: wide in the middle of the motion
//! (a few centimetres: room to steer around the obstacle), tight through the passage, and a
//! fraction of a millimetre at the goal (so KGRL's reachable set near the goal is small compared
//! with σ_x of the goal distribution: requirement 5 of method.md §14.1), plus a small timing
//! jitter that vanishes at both ends.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Samples per demonstration.
pub const DEMO_STEPS: usize = 400;
/// Number of demonstrations.
pub const DEMO_COUNT: usize = 9;
/// Seed of the committed files.
pub const DEMO_SEED: u64 = 2024;

/// Waypoints `(s, x, y)` of the nominal path.
const WAYPOINTS: [(f64, f64, f64); 9] = [
    (0.00, 0.000, 0.700),
    (0.15, 0.070, 0.620),
    (0.35, 0.180, 0.480),
    (0.55, 0.350, 0.360),
    (0.66, 0.455, 0.300),
    (0.705, 0.470, 0.250),
    (0.80, 0.470, 0.170),
    (0.92, 0.469, 0.088),
    (1.00, 0.469, 0.088),
];

/// Envelope knots `(s, σ)` of the per-demo offset (m).
const SPREAD: [(f64, f64); 8] = [
    (0.00, 0.010),
    (0.20, 0.035),
    (0.45, 0.035),
    (0.60, 0.012),
    (0.68, 0.003),
    (0.75, 0.002),
    (0.88, 0.0005),
    (1.00, 0.0003),
];

/// Monotone piecewise-cubic (Fritsch–Carlson PCHIP) interpolation of `(xs, ys)` at `x`.
fn pchip(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let n = xs.len();
    let x = x.clamp(xs[0], xs[n - 1]);
    let h: Vec<f64> = (0..n - 1).map(|i| xs[i + 1] - xs[i]).collect();
    let d: Vec<f64> = (0..n - 1).map(|i| (ys[i + 1] - ys[i]) / h[i]).collect();
    let mut m = vec![0.0; n];
    m[0] = d[0];
    m[n - 1] = d[n - 2];
    for i in 1..n - 1 {
        if d[i - 1] * d[i] > 0.0 {
            let (w1, w2) = (2.0 * h[i] + h[i - 1], h[i] + 2.0 * h[i - 1]);
            m[i] = (w1 + w2) / (w1 / d[i - 1] + w2 / d[i]);
        }
    }
    let i = (0..n - 1).find(|&i| x <= xs[i + 1]).unwrap_or(n - 2);
    let t = (x - xs[i]) / h[i];
    let (t2, t3) = (t * t, t * t * t);
    (2.0 * t3 - 3.0 * t2 + 1.0) * ys[i]
        + (t3 - 2.0 * t2 + t) * h[i] * m[i]
        + (-2.0 * t3 + 3.0 * t2) * ys[i + 1]
        + (t3 - t2) * h[i] * m[i + 1]
}

/// The nominal path at time `s ∈ [0, 1]`.
pub fn nominal(s: f64) -> [f64; 2] {
    let ss: Vec<f64> = WAYPOINTS.iter().map(|w| w.0).collect();
    let xs: Vec<f64> = WAYPOINTS.iter().map(|w| w.1).collect();
    let ys: Vec<f64> = WAYPOINTS.iter().map(|w| w.2).collect();
    [pchip(&ss, &xs, s), pchip(&ss, &ys, s)]
}

/// The offset envelope at time `s` (m).
pub fn spread(s: f64) -> f64 {
    let ss: Vec<f64> = SPREAD.iter().map(|w| w.0).collect();
    let vs: Vec<f64> = SPREAD.iter().map(|w| w.1).collect();
    pchip(&ss, &vs, s)
}

/// `count` demonstrations of `steps` samples, each row `[t, x, y]`, from `seed`.
pub fn generate(count: usize, steps: usize, seed: u64) -> Vec<Vec<[f64; 3]>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut normal = move || -> f64 { StandardNormal.sample(&mut rng) };
    (0..count)
        .map(|_| {
            // Two smooth offset modes per axis and a timing jitter.
            let (ax, ay, bx, by, tau) = (normal(), normal(), normal(), normal(), normal());
            (0..steps)
                .map(|i| {
                    let t = i as f64 / (steps - 1) as f64;
                    let warped = (t + 0.004 * tau * (std::f64::consts::PI * t).sin()).clamp(0.0, 1.0);
                    let p = nominal(warped);
                    let e = spread(t);
                    let wave = (2.0 * std::f64::consts::PI * t).sin();
                    [t, p[0] + e * (0.8 * ax + 0.4 * bx * wave), p[1] + e * (0.8 * ay + 0.4 * by * wave)]
                })
                .collect()
        })
        .collect()
}

/// CSV text of one demonstration (`t,x,y` header, full precision).
pub fn to_csv(demo: &[[f64; 3]]) -> String {
    let mut s = String::from("t,x,y\n");
    for r in demo {
        s.push_str(&format!("{:?},{:?},{:?}\n", r[0], r[1], r[2]));
    }
    s
}

/// Writes `demo_1.csv … demo_9.csv` into `dir` (created if missing); returns the paths.
pub fn write_demos(dir: &std::path::Path) -> std::io::Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(dir)?;
    generate(DEMO_COUNT, DEMO_STEPS, DEMO_SEED)
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let path = dir.join(format!("demo_{}.csv", i + 1));
            std::fs::write(&path, to_csv(d))?;
            Ok(path)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_path_hits_its_waypoints_and_is_seeded() {
        for w in WAYPOINTS {
            let p = nominal(w.0);
            assert!((p[0] - w.1).abs() < 1e-12 && (p[1] - w.2).abs() < 1e-12);
        }
        assert_eq!(generate(2, 50, 1), generate(2, 50, 1));
        assert_ne!(generate(2, 50, 1), generate(2, 50, 2));
    }
}
