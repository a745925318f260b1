//! The seeded generator of the five 400-step kinesthetic-style insertion demonstrations
//! (method.md §14.2, like the thesis's Fig 6.14).
//!
//! `robot-agent-tools insertion demos --out robot-agent/data/insertion` writes `demo_1.csv …
//! demo_5.csv` (columns `t, x, y, z, a_z, a_y, a_x`; `t = linspace(0, 1, 400)`; m and rad; the
//! plug tip's pose in the target frame). They are committed; the test
//! `generated_demos_match_the_committed_files` keeps them in sync.
//!
//! Each demonstration is recorded the way a person guiding the arm would produce it, in the
//! **world** frame around the port's true pose: an approach from a start 9–12 cm above the port
//! and up to 1.2 cm off to the side, tilted by a few degrees; an alignment above the entry; the
//! insertion straight down to the seat; then holding still. Phase boundaries jitter from demo to
//! demo, and a smooth hand tremor whose size shrinks with the distance to the port rides on top,
//! so the spread between demonstrations is centimetres at the start and hundredths of a
//! millimetre in the pocket. The world poses are then expressed in the target frame — the last
//! pose of each demonstration — with the Euler angles unwrapped ([`super::pose::in_target_frame`]).

use nalgebra::Isometry3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::contact::PortGeometry;
use super::pose::{in_target_frame, isometry, pose6};

/// Samples per demonstration.
pub const DEMO_STEPS: usize = 400;
/// Number of demonstrations.
pub const DEMO_COUNT: usize = 5;
/// Seed of the committed files.
pub const DEMO_SEED: u64 = 614;

/// Minimum-jerk blend `0 → 1` over `[a, b]`.
fn min_jerk(s: f64, a: f64, b: f64) -> f64 {
    let u = ((s - a) / (b - a)).clamp(0.0, 1.0);
    u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
}

/// A smooth random signal on `[0, 1]`: a sum of a few sinusoids with random phases (zero mean,
/// unit-ish variance).
struct Tremor {
    parts: [(f64, f64, f64); 4], // (frequency, phase, weight)
}

impl Tremor {
    fn new(rng: &mut ChaCha8Rng) -> Self {
        let mut parts = [(0.0, 0.0, 0.0); 4];
        for (k, p) in parts.iter_mut().enumerate() {
            *p = (
                1.5 + 2.0 * k as f64 + rng.random::<f64>(),
                std::f64::consts::TAU * rng.random::<f64>(),
                0.5 + rng.random::<f64>() * 0.5,
            );
        }
        Self { parts }
    }

    fn at(&self, s: f64) -> f64 {
        let norm: f64 = self.parts.iter().map(|p| p.2 * p.2).sum::<f64>().sqrt();
        self.parts.iter().map(|(f, ph, w)| w * (std::f64::consts::TAU * f * s + ph).sin()).sum::<f64>()
            * std::f64::consts::SQRT_2
            / norm
    }
}

/// One demonstration in the port frame: `DEMO_STEPS` poses of the plug tip.
fn demo_in_port(rng: &mut ChaCha8Rng, geometry: &PortGeometry) -> Vec<[f64; 6]> {
    let g = |rng: &mut ChaCha8Rng| -> f64 { StandardNormal.sample(rng) };
    let seat = geometry.seat_depth;
    let start = [
        0.012 * (2.0 * rng.random::<f64>() - 1.0),
        0.012 * (2.0 * rng.random::<f64>() - 1.0),
        0.09 + 0.03 * rng.random::<f64>(),
        4f64.to_radians() * g(rng),
        3f64.to_radians() * g(rng),
        3f64.to_radians() * g(rng),
    ];
    // Hover above the entry, still a little off.
    let hover = [0.002 * g(rng), 0.002 * g(rng), seat + 0.014 + 0.002 * g(rng)];
    // Phase boundaries (fractions of the demonstration), jittered.
    let j = |rng: &mut ChaCha8Rng, s: f64| s + 0.02 * (2.0 * rng.random::<f64>() - 1.0);
    let (s_hover, s_entry, s_seat) = (j(rng, 0.46), j(rng, 0.68), j(rng, 0.90));
    let entry_z = seat + 0.002;
    let tremor: Vec<Tremor> = (0..6).map(|_| Tremor::new(rng)).collect();
    (0..DEMO_STEPS)
        .map(|i| {
            let s = i as f64 / (DEMO_STEPS - 1) as f64;
            let a = min_jerk(s, 0.0, s_hover);
            let b = min_jerk(s, s_hover, s_entry);
            let c = min_jerk(s, s_entry, s_seat);
            // Lateral: start → hover → on the axis (entry) → stays on it.
            let lat = |k: usize| start[k] + (hover[k] - start[k]) * a - hover[k] * b;
            let z = start[2] + (hover[2] - start[2]) * a + (entry_z - hover[2]) * b - entry_z * c;
            // Tilt: gone by the entry.
            let tilt = |k: usize| start[k] * (1.0 - min_jerk(s, 0.0, s_entry));
            // Tremor: ~0.4 mm / 0.3° far away, shrinking with the height above the seat and to
            // nothing in the pocket (the plug is held by its walls there).
            let height = (z / start[2]).clamp(0.0, 1.0);
            let free = min_jerk(z, seat, seat + 0.004);
            let amp_p = 4e-4 * height * free;
            let amp_a = 0.3f64.to_radians() * height * free;
            [
                lat(0) + amp_p * tremor[0].at(s),
                lat(1) + amp_p * tremor[1].at(s),
                z + 0.5 * amp_p * tremor[2].at(s),
                tilt(3) + amp_a * tremor[3].at(s),
                tilt(4) + amp_a * tremor[4].at(s),
                tilt(5) + amp_a * tremor[5].at(s),
            ]
        })
        .collect()
}

/// The five demonstrated motions of `seed` as what the arm's kinematics would log: `DEMO_STEPS`
/// poses `[x, y, z, a_z, a_y, a_x]` of the plug tip in the world (m, rad) around `port` (a port
/// frame in the world), ending at the seat. `robot-agent record --adapter external-insertion
/// --operator scripted` plays them on an arm as a person guiding it would.
pub fn world_motions(seed: u64, port: &Isometry3<f64>, geometry: &PortGeometry) -> Vec<Vec<[f64; 6]>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..DEMO_COUNT)
        .map(|_| {
            let local = demo_in_port(&mut rng, geometry);
            local.iter().map(|p| pose6(&(port * isometry(p)))).collect()
        })
        .collect()
}

/// The five demonstrations as `DEMO_STEPS × 7` rows `[t, x, y, z, a_z, a_y, a_x]` in the target
/// frame (the last pose of each), recorded in the world around `port` (a port frame in the world).
pub fn generate(seed: u64, port: &Isometry3<f64>, geometry: &PortGeometry) -> Vec<Vec<[f64; 7]>> {
    world_motions(seed, port, geometry)
        .into_iter()
        .map(|world| {
            let target = isometry(world.last().expect("400 samples"));
            in_target_frame(&target, &world)
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let t = i as f64 / (DEMO_STEPS - 1) as f64;
                    [t, p[0], p[1], p[2], p[3], p[4], p[5]]
                })
                .collect()
        })
        .collect()
}

/// The committed demonstrations' CSV text (header `t,x,y,z,a_z,a_y,a_x`).
pub fn to_csv(rows: &[[f64; 7]]) -> String {
    let mut s = String::from("t,x,y,z,a_z,a_y,a_x\n");
    for r in rows {
        let line: Vec<String> = r.iter().map(|v| format!("{v:.9e}")).collect();
        s.push_str(&line.join(","));
        s.push('\n');
    }
    s
}

/// Writes `demo_1.csv … demo_5.csv` into `out` (created), from the committed seed.
pub fn write_demos(out: &std::path::Path) -> std::io::Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(out)?;
    let port = super::task::thesis_target();
    generate(DEMO_SEED, &port, &PortGeometry::default())
        .iter()
        .enumerate()
        .map(|(k, rows)| {
            let p = out.join(format!("demo_{}.csv", k + 1));
            std::fs::write(&p, to_csv(rows))?;
            Ok(p)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demos() -> Vec<Vec<[f64; 7]>> {
        generate(DEMO_SEED, &super::super::task::thesis_target(), &PortGeometry::default())
    }

    #[test]
    fn five_demos_of_400_steps_end_at_the_target_frame_origin() {
        let d = demos();
        assert_eq!(d.len(), 5);
        for demo in &d {
            assert_eq!(demo.len(), 400);
            let last = demo.last().unwrap();
            assert!((last[0] - 1.0).abs() < 1e-12);
            assert!(last[1..].iter().all(|v| v.abs() < 1e-9), "last pose {last:?}");
            // Inside the ±2 cm constraint tube everywhere, angles a few degrees at most.
            for r in demo {
                assert!(r[1].abs() < 0.02 && r[2].abs() < 0.02, "{r:?}");
                assert!(r[4..].iter().all(|a| a.abs() < 0.3), "{r:?}");
            }
        }
    }

    #[test]
    fn spread_between_demos_shrinks_towards_the_target() {
        let d = demos();
        let spread = |i: usize| {
            let xs: Vec<f64> = d.iter().map(|demo| demo[i][2]).collect(); // y
            let m = xs.iter().sum::<f64>() / xs.len() as f64;
            (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / xs.len() as f64).sqrt()
        };
        let (start, middle, pocket) = (spread(0), spread(200), spread(385));
        assert!(start > 0.003, "start spread {start}");
        assert!(middle < start && middle > 1e-4, "middle spread {middle}");
        assert!(pocket < 5e-5, "in the pocket {pocket}");
    }

    #[test]
    fn the_plug_enters_the_pocket_inside_the_clearance() {
        // Below the face every demonstration is within the clearance of the axis: a person could
        // not have pushed it in otherwise.
        let g = PortGeometry::default();
        for demo in demos() {
            for r in demo.iter().filter(|r| r[3] < g.seat_depth) {
                assert!(r[1].abs() < 0.5 * g.clearance && r[2].abs() < 0.5 * g.clearance, "{r:?}");
            }
        }
    }

    #[test]
    fn generated_demos_match_the_committed_files() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("data/insertion");
        for (k, rows) in demos().iter().enumerate() {
            let p = dir.join(format!("demo_{}.csv", k + 1));
            let committed = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_eq!(
                committed,
                to_csv(rows),
                "{} differs: rerun `robot-agent-tools insertion demos`",
                p.display()
            );
        }
    }
}
