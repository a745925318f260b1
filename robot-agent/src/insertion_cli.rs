//! `robot-agent insertion …`: the insertion simulation's tools (demonstrations, the exploration
//! bound, the null-trajectory check).

use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;

use kgrl_robot_agent::insertion::setup::{build, InsertionPrimitiveParams};
use kgrl_robot_agent::insertion::task::{
    thesis_target, EstimateSchedule, InsertionRules, InsertionTask, R1_OFFSETS_MM,
};
use kgrl_robot_agent::insertion::{InsertionParams, InsertionSim};
use kgrl_robot_agent::primitives::Method;
use kgrl_robot_agent::task::Task;

#[derive(Subcommand)]
pub enum InsertionCommand {
    /// Write the five seeded demonstrations (`demo_1.csv … demo_5.csv`, columns
    /// t,x,y,z,a_z,a_y,a_x in the target frame).
    Demos {
        /// Output folder (the committed copy lives in robot-agent/data/insertion).
        #[arg(long, default_value = "robot-agent/data/insertion")]
        out: PathBuf,
    },
    /// Print the exploration bound (largest output offset per unit ζ, per axis) along the null
    /// trajectory for KGRL and EU-KGRL, every 25 steps.
    Bound,
    /// Play the null trajectory (ζ ≡ 0) through the simulator for each R1 estimate offset and
    /// print success, steps and force cost: what KGRL without learning does.
    Check {
        /// Estimate offsets along the world x, mm.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true, default_values_t = R1_OFFSETS_MM.to_vec())]
        offsets_mm: Vec<f64>,
    },
}

pub fn insertion(command: InsertionCommand) -> anyhow::Result<()> {
    match command {
        InsertionCommand::Demos { out } => {
            let paths = kgrl_robot_agent::insertion::demos::write_demos(&out)
                .with_context(|| format!("writing demonstrations to {}", out.display()))?;
            for p in paths {
                println!("{}", p.display());
            }
        }
        InsertionCommand::Bound => {
            let params = InsertionPrimitiveParams::default();
            let kgrl = build(Method::Kgrl, &params, params.reference()?)?;
            let eu = build(Method::EuKgrl, &params, params.reference()?)?;
            let null = eu.null_trajectory();
            println!("step  null x,y,z (mm)            KGRL diag S (µm, x y z)   EU-KGRL diag S (mm, x y z)");
            for n in (25..=400).step_by(25) {
                let (k, e) = (kgrl.exploration_bound(n).s, eu.exploration_bound(n).s);
                println!(
                    "{n:4}  {:7.2} {:7.2} {:7.2}   {:7.2} {:7.2} {:7.2}   {:7.3} {:7.3} {:7.3}",
                    null[(n - 1, 0)] * 1e3,
                    null[(n - 1, 1)] * 1e3,
                    null[(n - 1, 2)] * 1e3,
                    k[(0, 0)] * 1e6,
                    k[(1, 1)] * 1e6,
                    k[(2, 2)] * 1e6,
                    e[(0, 0)] * 1e3,
                    e[(1, 1)] * 1e3,
                    e[(2, 2)] * 1e3,
                );
            }
        }
        InsertionCommand::Check { offsets_mm } => {
            let params = InsertionPrimitiveParams::default();
            let mut prim = build(Method::Kgrl, &params, params.reference()?)?;
            let null = prim.null_trajectory();
            let start: Vec<f64> = null.row(0).iter().copied().collect();
            let offsets: Vec<[f64; 3]> = offsets_mm.iter().map(|d| [d * 1e-3, 0.0, 0.0]).collect();
            let sim = InsertionSim::new(InsertionParams::default(), 0).map_err(anyhow::Error::msg)?;
            let mut task = InsertionTask::new(
                sim,
                InsertionRules::default(),
                thesis_target(),
                EstimateSchedule::Cycle(offsets),
            )
            .map_err(anyhow::Error::msg)?;
            println!("offset_mm  success  steps  force_cost  peak_force_n  final_depth_mm");
            for (k, d) in offsets_mm.iter().enumerate() {
                prim.reset();
                task.begin_episode(k as u64, &start)?;
                let (mut force, mut peak, mut steps, mut success) = (0.0, 0.0f64, 0, false);
                let mut out = [0.0; 6];
                for n in 1..=task.horizon() {
                    prim.step(n, &[0.0; 6], &mut out)?;
                    task.note_action(&[0.0; 6]);
                    task.command(&out)?;
                    let s = task.outcome()?;
                    force += s.terms.force as f64;
                    peak = peak.max(task.adapter().peak_force());
                    steps = n;
                    if s.terminated || s.truncated {
                        success = s.success;
                        break;
                    }
                }
                let depth = task.pose_in_truth()[2] * 1e3;
                println!("{d:9.2}  {success:7}  {steps:5}  {force:10.2}  {peak:12.2}  {depth:14.3}");
            }
        }
    }
    Ok(())
}
