//! `robot-agent-tools insertion …`: the insertion simulation's tools (the scene's geometry,
//! demonstrations, the exploration bound, the check that plays the primitive through the
//! simulator with null, exploring, fixed or recorded actions).

use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;
use rand::SeedableRng;

use kgrl_robot_agent::insertion::overrides::{PrimitiveOverrides, RuleOverrides};
use kgrl_robot_agent::insertion::setup::build;
use kgrl_robot_agent::insertion::task::{
    thesis_target, EstimateSchedule, InsertionRules, InsertionTask, R1_OFFSETS_MM,
};
use kgrl_robot_agent::insertion::{InsertionParams, InsertionSim};
use kgrl_robot_agent::primitives::Method;
use kgrl_robot_agent::scenario::{InsertionScenario, Scenario};
use kgrl_robot_agent::task::Task;

/// What `insertion check` plays as ζ ∈ [−1, 1]⁶ at step `n` (1-based).
enum ActionSource {
    /// ζ ≡ 0: the null trajectory.
    Zero,
    /// `zeta` from step `from` on, 0 before.
    Fixed { zeta: [f64; 6], from: usize },
    /// Uniform on [−1, 1] per step on the masked components from step `from` on (TQC before
    /// `learning_starts`), 0 elsewhere.
    Uniform { mask: [bool; 6], from: usize, rng: Box<rand_chacha::ChaCha8Rng> },
    /// A recorded episode's ζ per step (`states.csv`); 0 at steps it lacks.
    Replay(std::collections::BTreeMap<u32, [f64; 6]>),
}

impl ActionSource {
    /// Episode `episode` of a `states.csv` a run wrote.
    fn replay(path: &std::path::Path, episode: u64) -> anyhow::Result<Self> {
        let states = kgrl_log::records::StateTrajectories::read(path)?;
        let steps = states.steps.get(&episode).with_context(|| {
            format!("{}: no episode {episode} (it has {:?})", path.display(), states.keep)
        })?;
        Ok(Self::Replay(steps.iter().map(|(n, row)| (*n, row.zeta)).collect()))
    }

    fn at(&mut self, n: usize) -> [f64; 6] {
        use rand::Rng;
        match self {
            Self::Zero => [0.0; 6],
            Self::Fixed { zeta, from } => {
                if n >= *from {
                    *zeta
                } else {
                    [0.0; 6]
                }
            }
            Self::Uniform { mask, from, rng } => {
                std::array::from_fn(
                    |i| if n >= *from && mask[i] { rng.random_range(-1.0..=1.0) } else { 0.0 },
                )
            }
            Self::Replay(steps) => steps.get(&(n as u32)).copied().unwrap_or([0.0; 6]),
        }
    }
}

// Parsed once at start: the size of its largest variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
pub enum InsertionCommand {
    /// Print the port, the plug and the task's limits as JSON (what `viz --insertion-scene`
    /// draws), in the port (target) frame, m: the pocket runs along +z from its bottom (the
    /// seated tip, the origin) to the face at `seat_depth`.
    Geometry,
    /// Write the five seeded demonstrations (`demo_1.csv … demo_5.csv`, columns
    /// t,x,y,z,a_z,a_y,a_x in the target frame).
    Demos {
        /// Output folder (the committed copy lives in robot-agent/data/insertion).
        #[arg(long, default_value = "robot-agent/data/insertion")]
        out: PathBuf,
    },
    /// Print the exploration bound (largest output offset per unit ζ, per axis) along the null
    /// trajectory for KGRL and EU-KGRL, every 25 steps.
    Bound {
        /// Σ_E as for `run --sigma-e` (6 numbers: a world diagonal, m² and rad²; or 36);
        /// default: the thesis's R1 Σ̃_g.
        #[arg(long, value_delimiter = ',')]
        sigma_e: Option<Vec<f64>>,
        #[command(flatten)]
        primitive: PrimitiveOverrides,
    },
    /// Play the null trajectory (ζ ≡ 0) through the simulator for each R1 estimate offset and
    /// print success, steps and force cost: what KGRL without learning does. With
    /// `--random-zeta`, play uniform actions instead: what exploration before learning does.
    Check {
        /// Estimate offsets along `--axis`, mm.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_values_t = R1_OFFSETS_MM.to_vec())]
        offsets_mm: Vec<f64>,
        /// The world axis of the offsets: x (the port's y, R1's), y (the insertion axis, outward)
        /// or z (the port's x).
        #[arg(long, default_value = "x", value_parser = ["x", "y", "z"])]
        axis: String,
        /// The primitive to play: `kgrl`, or `eu-kgrl` (with the R1 Σ̃_g, or `--sigma-e`).
        #[arg(long, default_value = "kgrl", value_parser = ["kgrl", "eu-kgrl"])]
        method: String,
        /// Σ_E for `--method eu-kgrl`, as for `run --sigma-e`.
        #[arg(long, value_delimiter = ',')]
        sigma_e: Option<Vec<f64>>,
        /// Play actions instead of ζ ≡ 0: uniform on [−1, 1] per step (what TQC does before
        /// `learning_starts`), seeded by `--seed`, on the ζ components `--zeta-mask` selects.
        #[arg(long, conflicts_with = "zeta")]
        random_zeta: bool,
        /// Play this fixed action (6 numbers in [−1, 1]) from `--zeta-from` on, instead of ζ ≡ 0.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        zeta: Option<Vec<f64>>,
        /// With `--random-zeta`: 6 flags (0/1), one per ζ component [x y z a_z a_y a_x] in the
        /// target frame; a 0 keeps that component at 0.
        #[arg(long, value_delimiter = ',', default_values_t = [1u8; 6].to_vec())]
        zeta_mask: Vec<u8>,
        /// With `--random-zeta` or `--zeta`: the first step whose action is not 0.
        #[arg(long, default_value_t = 1)]
        zeta_from: usize,
        /// With `--random-zeta`: the seed of the actions; each offset is played `--repeats`
        /// times with fresh actions.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// With `--random-zeta`: episodes per offset.
        #[arg(long, default_value_t = 1)]
        repeats: usize,
        /// One estimate error in the true port's frame, mm (x, y across the port, z along its
        /// axis, outward positive), instead of `--offsets-mm` along `--axis`.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true, conflicts_with_all = ["offsets_mm", "axis"])]
        estimate_error_mm: Option<Vec<f64>>,
        /// Play the ζ a run recorded in this `states.csv` (the episode `--replay-episode`) step by
        /// step instead of ζ ≡ 0: a recorded episode through the simulator again.
        #[arg(long, conflicts_with_all = ["random_zeta", "zeta"])]
        replay: Option<PathBuf>,
        /// With `--replay`: the episode whose actions are played.
        #[arg(long, requires = "replay")]
        replay_episode: Option<u64>,
        /// Print every step (tip pose in the true port frame, mm and mrad; the commanded position
        /// and the wrench, N and N·m, in the estimated target frame; ζ) before each episode's line.
        #[arg(long)]
        trace: bool,
        #[command(flatten)]
        primitive: PrimitiveOverrides,
        #[command(flatten)]
        rules: RuleOverrides,
    },
}

/// Runs one `insertion` subcommand.
pub fn insertion(command: InsertionCommand) -> anyhow::Result<()> {
    match command {
        InsertionCommand::Geometry => println!("{}", serde_json::to_string_pretty(&scene_json())?),
        InsertionCommand::Demos { out } => {
            let paths = kgrl_robot_agent::insertion::demos::write_demos(&out)
                .with_context(|| format!("writing demonstrations to {}", out.display()))?;
            for p in paths {
                println!("{}", p.display());
            }
        }
        InsertionCommand::Bound { sigma_e, primitive } => {
            let mut scenario = InsertionScenario::default();
            primitive.apply(&mut scenario.params)?;
            if let Some(v) = &sigma_e {
                scenario.set_sigma_e_flag(v)?;
            }
            let params = scenario.params;
            let kgrl = build(Method::Kgrl, &params, params.reference()?)?;
            let eu = build(Method::EuKgrl, &params, params.reference()?)?;
            let null = eu.null_trajectory();
            println!(
                "step  null x,y,z (mm)            KGRL diag S (µm, x y z)   EU-KGRL diag S (mm, x y z)   \
                 KGRL diag S (mrad, a_z a_y a_x)   EU-KGRL diag S (mrad, a_z a_y a_x)"
            );
            for n in (25..=400).step_by(25) {
                let (k, e) = (kgrl.exploration_bound(n).s, eu.exploration_bound(n).s);
                // Diagonal entries `axes` of a bound, scaled, in `width.3` columns.
                let cols =
                    |s: &nalgebra::DMatrix<f64>, axes: std::ops::Range<usize>, scale: f64, w: usize| {
                        axes.map(|i| format!("{:w$.3}", s[(i, i)] * scale)).collect::<Vec<_>>().join(" ")
                    };
                println!(
                    "{n:4}  {:7.2} {:7.2} {:7.2}   {}   {}   {}   {}",
                    null[(n - 1, 0)] * 1e3,
                    null[(n - 1, 1)] * 1e3,
                    null[(n - 1, 2)] * 1e3,
                    cols(&k, 0..3, 1e6, 7),
                    cols(&e, 0..3, 1e3, 7),
                    cols(&k, 3..6, 1e3, 7),
                    cols(&e, 3..6, 1e3, 7),
                );
            }
        }
        InsertionCommand::Check {
            offsets_mm,
            axis,
            method,
            sigma_e,
            random_zeta,
            zeta: fixed_zeta,
            zeta_mask,
            zeta_from,
            seed,
            repeats,
            estimate_error_mm,
            replay,
            replay_episode,
            trace,
            primitive,
            rules,
        } => {
            let i = match axis.as_str() {
                "x" => 0,
                "y" => 1,
                _ => 2,
            };
            anyhow::ensure!(
                zeta_mask.len() == 6 && zeta_mask.iter().all(|&m| m <= 1),
                "--zeta-mask needs 6 flags of 0 or 1, got {zeta_mask:?}"
            );
            anyhow::ensure!(repeats >= 1, "--repeats must be at least 1");
            if let Some(z) = &fixed_zeta {
                anyhow::ensure!(
                    z.len() == 6 && z.iter().all(|v| v.is_finite() && v.abs() <= 1.0),
                    "--zeta needs 6 numbers in [-1, 1], got {z:?}"
                );
            }
            anyhow::ensure!(
                random_zeta || (repeats == 1 && zeta_mask == [1u8; 6]),
                "--zeta-mask and --repeats need --random-zeta"
            );
            anyhow::ensure!(
                random_zeta || fixed_zeta.is_some() || zeta_from == 1,
                "--zeta-from needs --random-zeta or --zeta"
            );
            let mut scenario = InsertionScenario::default();
            primitive.apply(&mut scenario.params)?;
            if let Some(v) = &sigma_e {
                anyhow::ensure!(method == "eu-kgrl", "--sigma-e needs --method eu-kgrl");
                scenario.set_sigma_e_flag(v)?;
            }
            let params = scenario.params;
            let method = if method == "kgrl" { Method::Kgrl } else { Method::EuKgrl };
            let mut prim = build(method, &params, params.reference()?)?;
            let null = prim.null_trajectory();
            let start: Vec<f64> = null.row(0).iter().copied().collect();
            let mut actions = match (&replay, &fixed_zeta) {
                (Some(path), _) => {
                    let e = replay_episode.context("--replay needs --replay-episode")?;
                    ActionSource::replay(path, e)?
                }
                (None, Some(z)) => {
                    ActionSource::Fixed { zeta: std::array::from_fn(|i| z[i]), from: zeta_from }
                }
                (None, None) if random_zeta => ActionSource::Uniform {
                    mask: std::array::from_fn(|i| zeta_mask[i] == 1),
                    from: zeta_from,
                    rng: Box::new(rand_chacha::ChaCha8Rng::seed_from_u64(seed)),
                },
                (None, None) => ActionSource::Zero,
            };
            let offsets_mm: Vec<f64> =
                offsets_mm.iter().flat_map(|&d| std::iter::repeat_n(d, repeats)).collect();
            let mut offsets: Vec<[f64; 3]> = offsets_mm
                .iter()
                .map(|d| {
                    let mut o = [0.0; 3];
                    o[i] = d * 1e-3;
                    o
                })
                .collect();
            let mut labels: Vec<String> = offsets_mm.iter().map(|d| format!("{d:9.2}")).collect();
            if let Some(e) = &estimate_error_mm {
                anyhow::ensure!(
                    e.len() == 3 && e.iter().all(|v| v.is_finite() && v.abs() <= 20.0),
                    "--estimate-error-mm needs 3 finite numbers within ±20 mm, got {e:?}"
                );
                // The port frame's x, y, z are the world's z, x, y (`thesis_target`).
                offsets = vec![[e[1] * 1e-3, e[2] * 1e-3, e[0] * 1e-3]; repeats];
                labels = vec![format!("{:.2}/{:.2}/{:.2}", e[0], e[1], e[2]); repeats];
            }
            let sim = InsertionSim::new(InsertionParams::default(), 0)?;
            let mut task =
                InsertionTask::new(sim, rules.rules()?, thesis_target(), EstimateSchedule::Cycle(offsets))?;
            println!("offset_mm  success  steps  force_cost  peak_force_n  final_depth_mm  final_x_mm  final_y_mm  collision");
            for (k, d) in labels.iter().enumerate() {
                prim.reset();
                task.begin_episode(k as u64, &start)?;
                let (mut force, mut peak, mut steps, mut success, mut collision) =
                    (0.0, 0.0f64, 0, false, false);
                let mut out = [0.0; 6];
                for n in 1..=task.horizon() {
                    let zeta = actions.at(n);
                    prim.step(n, &zeta, &mut out)?;
                    task.note_action(&zeta.map(|z| z as f32));
                    task.command(&out)?;
                    let s = task.outcome()?;
                    if trace {
                        let (t, w) = (task.pose_in_truth(), s.wrench.unwrap_or([0.0; 6]));
                        println!(
                            "  step {n:3}  tip {:7.3} {:7.3} {:7.3} mm {:6.2} {:6.2} {:6.2} mrad  cmd {:7.3} {:7.3} {:7.3} mm  \
                             f {:6.2} {:6.2} {:6.2} N  τ {:6.3} {:6.3} {:6.3} N·m  ζ {:5.2} {:5.2} {:5.2} {:5.2} {:5.2} {:5.2}",
                            t[0] * 1e3, t[1] * 1e3, t[2] * 1e3, t[3] * 1e3, t[4] * 1e3, t[5] * 1e3,
                            out[0] * 1e3, out[1] * 1e3, out[2] * 1e3,
                            w[0], w[1], w[2], w[3], w[4], w[5],
                            zeta[0], zeta[1], zeta[2], zeta[3], zeta[4], zeta[5],
                        );
                    }
                    force += s.terms.force as f64;
                    peak = peak.max(task.adapter().peak_force());
                    steps = n;
                    if s.terminated || s.truncated {
                        success = s.success;
                        collision = s.terminated && !s.success;
                        break;
                    }
                }
                let tip = task.pose_in_truth();
                let (depth, x, y) = (tip[2] * 1e3, tip[0] * 1e3, tip[1] * 1e3);
                println!(
                    "{d:>9}  {success:7}  {steps:5}  {force:10.2}  {peak:12.2}  {depth:14.3}  {x:10.3}  {y:10.3}  {collision:9}"
                );
            }
        }
    }
    Ok(())
}

/// The JSON of `robot-agent-tools insertion geometry`: the default simulator's geometry and limits.
fn scene_json() -> serde_json::Value {
    let p = InsertionParams::default();
    let rules = InsertionRules::default();
    let g = p.geometry;
    let q = p.port.rotation.coords;
    let (bottom, face) = (g.pocket_half_widths(0.0), g.pocket_half_widths(g.seat_depth));
    serde_json::json!({
        "plug_half_x": g.plug_half_x,
        "plug_half_y": g.plug_half_y,
        "plug_length": g.plug_length,
        "clearance": g.clearance,
        "chamfer": g.chamfer,
        "seat_depth": g.seat_depth,
        "block_half": g.block_half,
        // The pocket's half-widths (x, y) at its bottom (also up to the chamfer) and at the face.
        "pocket_half_bottom": [bottom.0, bottom.1],
        "pocket_half_face": [face.0, face.1],
        "collision_force_n": p.collision_force_n,
        "success_depth": rules.success_depth,
        "success_lateral": rules.success_lateral,
        // The port frame's orientation in the world (x, y, z, w): episode summaries report the
        // estimate and the truth as world positions.
        "port_rotation_xyzw": [q.x, q.y, q.z, q.w],
    })
}
