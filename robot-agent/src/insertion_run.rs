//! `robot-agent run --adapter insertion`: the insertion simulator in this process, its estimates
//! (the R1 cycle, a logged run's, or the vision host's) and Σ_E.

use kgrl_robot_agent::external::{ExternalConfig, ExternalRobot};
use kgrl_robot_agent::insertion::pose::isometry;
use kgrl_robot_agent::insertion::task::{panda_target, EstimateSchedule, InsertionTask, R1_OFFSETS_MM};
use kgrl_robot_agent::insertion::{InsertionParams, InsertionSim};
use kgrl_robot_agent::run_settings::Adapter;
use kgrl_robot_agent::scenario::{r2_sigma_world, InsertionScenario, Scenario};
use kgrl_robot_agent::task::HardwareAdapter;

/// The per-episode estimate offsets (estimate − truth, world, m) an earlier run logged in its
/// `episodes.csv` (agent `a0`, episodes `0..` in order), for `--estimates-from`.
pub fn logged_offsets(
    csv: &std::path::Path,
    truth: &nalgebra::Isometry3<f64>,
    episodes: u64,
) -> anyhow::Result<Vec<[f64; 3]>> {
    let mut rows: Vec<_> =
        kgrl_log::records::read_episodes(csv)?.into_iter().filter(|r| r.agent_id == "a0").collect();
    rows.sort_by_key(|r| r.episode);
    anyhow::ensure!(!rows.is_empty(), "--estimates-from {}: no episodes of agent a0", csv.display());
    for (k, r) in rows.iter().enumerate() {
        anyhow::ensure!(
            r.episode == k as u64,
            "--estimates-from {}: episode {k} is missing (found episode {} in its place)",
            csv.display(),
            r.episode
        );
        anyhow::ensure!(
            r.estimate_x.is_finite() && r.estimate_y.is_finite() && r.estimate_z.is_finite(),
            "--estimates-from {}: episode {k} has no target estimate (a file without the estimate columns?)",
            csv.display()
        );
    }
    anyhow::ensure!(
        rows.len() as u64 >= episodes,
        "--estimates-from {}: {} logged episodes, fewer than --episodes {episodes}",
        csv.display(),
        rows.len()
    );
    let t = truth.translation.vector;
    let offsets: Vec<[f64; 3]> =
        rows.iter().map(|r| [r.estimate_x - t.x, r.estimate_y - t.y, r.estimate_z - t.z]).collect();
    if let Some(o) = offsets.iter().find(|o| o.iter().any(|v| v.abs() > 0.02)) {
        anyhow::bail!(
            "--estimates-from {}: an estimate ({:.1}, {:.1}, {:.1}) mm from the true target is outside the ±20 mm constraint tube",
            csv.display(),
            o[0] * 1e3,
            o[1] * 1e3,
            o[2] * 1e3
        );
    }
    Ok(offsets)
}

/// `robot-agent run --adapter insertion`: the insertion simulator, this process, the thesis's
/// R1 estimate cycle by default (`--offsets-mm`), or the vision host's estimates
/// (`--target-object`, Σ_E from the first one: its position block plus `1e−6 I₃` for the angles,
/// as the thesis's R2; [`InsertionScenario`]). `--adapter external-insertion`: the same task over
/// a 6-D controller with a force-torque sensor in its own process (`sim-arm`), the port at
/// `--port-pose` (default: `sim-arm`'s).
pub fn run(args: &crate::RunArgs) -> anyhow::Result<()> {
    use kgrl_robot_agent::target::TargetEstimates;

    let times = crate::run_path::run_times(args)?;
    let keys = args.net.key_space()?;
    let sim_params = InsertionParams::default();
    // In this process the simulator advances one agent period per command (no wall clock); a
    // controller in its own process runs in real time, so the loop keeps the agent's rate
    // (`InsertionParams::agent_hz`, the thesis's 20 Hz) unless `--rate-hz` says otherwise.
    let default_rate = match args.adapter {
        Adapter::ExternalInsertion | Adapter::Ros2Insertion => Some(sim_params.agent_hz),
        _ => InsertionScenario::DEFAULT_RATE_HZ,
    };
    // `--time-scale`: a controller whose clock runs k× the wall's gets k× the wall rate, so the
    // agent's period in the controller's time stays 1 / rate.
    let rate = args.rate_hz.or(default_rate).map(|hz| hz * args.time_scale);
    let cfg = crate::run_path::loop_config(args, rate)?;
    let limits = args.policy_limits.limits()?;
    let mut scenario = InsertionScenario::default();
    if args.adapter.is_external_insertion() {
        scenario.truth = args.port_pose.as_deref().map(isometry).unwrap_or_else(panda_target);
        // The thesis's Σ̃_g is given in the world (its large variance along the world x, R1's
        // offsets): in the target frame it follows the port's rotation. (For `panda_target` the
        // result equals the simulator's: both ports take the world x to their y.)
        scenario.params.sigma_e = kgrl_robot_agent::insertion::task::covariance_in_target(
            &scenario.truth,
            &kgrl_robot_agent::insertion::task::thesis_sigma_world(),
        )
        .map_err(|e| anyhow::anyhow!("--port-pose: the thesis's Σ̃_g in its frame: {e}"))?;
    }
    args.primitive.apply(&mut scenario.params)?;
    let rules = args.rules.rules()?;
    anyhow::ensure!(
        !matches!(args.method, kgrl_protocol::Method::Residual | kgrl_protocol::Method::ResidualConstrained),
        "--method {:?}: the insertion runs kgrl, eu-kgrl or eu-kgrl-corrected",
        args.method
    );
    if let Some(o) = &args.offsets_mm {
        anyhow::ensure!(
            !o.is_empty() && o.iter().all(|d| d.is_finite() && d.abs() <= 20.0),
            "--offsets-mm must be finite offsets within the ±20 mm constraint tube, got {o:?}"
        );
    }
    crate::run_path::apply_settings(&mut scenario, args)?;
    let session = args.net.open_blocking()?;
    let _mcap = kgrl_log::McapRecorder::for_connect_args(&args.net, &session, &args.agent_id)?;
    let mut correction = [0.0; 3];
    let truth = scenario.truth;
    let (estimates, first) = match &args.target_object {
        Some(object) => {
            let filter = crate::run_path::estimate_filter(args, InsertionScenario::ESTIMATE_FRAME)?;
            let e =
                TargetEstimates::subscribe(&session, &keys, args.target_camera.as_deref(), object, filter)?;
            tracing::info!("waiting for a target estimate on {}", e.key());
            let first =
                crate::run_path::external_covariance_source(args, &session, &keys, &e, times.target_max_age)?;
            let c = &first.covariance;
            tracing::info!(
                "Σ_E position block from {}'s estimate of `{}` over {} frames: σ = ({:.3}, {:.3}, {:.3}) mm (world x, y, z)",
                first.camera_id,
                first.object_id,
                first.frames_used,
                c[0].sqrt() * 1e3,
                c[7].sqrt() * 1e3,
                c[14].sqrt() * 1e3
            );
            if args.align_estimates {
                let t = truth.translation.vector;
                correction = [t.x - first.position[0], t.y - first.position[1], t.z - first.position[2]];
                tracing::info!(
                    "bias correction (truth − mean of {} estimates): ({:.3}, {:.3}, {:.3}) mm",
                    first.frames_used,
                    correction[0] * 1e3,
                    correction[1] * 1e3,
                    correction[2] * 1e3
                );
            }
            (Some(e), Some(first))
        }
        None => (None, None),
    };
    let schedule = match (&args.offsets_mm, &args.target_object, &args.estimates_from) {
        (_, Some(_), _) => EstimateSchedule::Live,
        (_, None, Some(csv)) => EstimateSchedule::Cycle(logged_offsets(csv, &truth, args.episodes)?),
        (Some(o), None, None) => EstimateSchedule::Cycle(o.iter().map(|d| [d * 1e-3, 0.0, 0.0]).collect()),
        (None, None, None) => {
            EstimateSchedule::Cycle(R1_OFFSETS_MM.iter().map(|d| [d * 1e-3, 0.0, 0.0]).collect())
        }
    };
    let (primitive, summary) = crate::run_path::prepare(&mut scenario, args, first.as_ref(), rules.horizon)?;
    if let Some(e) = &first {
        // The whole matrix in the world, so that `insertion check --sigma-e` can rebuild this primitive.
        let world: Vec<String> = r2_sigma_world(e).iter().map(|v| format!("{v:e}")).collect();
        tracing::info!("Σ̃_g in the world (row-major 6×6, m² and rad², for --sigma-e): {}", world.join(","));
    }
    let rules_log = format!(
        "{:?}, t_s = {}, C_mod = {}, λ = {}, β = {}, GMM reg_covar = {:e}, success within {:.3} mm of the seat, {:?} observation, force weight {}",
        args.method,
        scenario.params.recipe.t_s,
        scenario.params.recipe.c_mod,
        scenario.params.recipe.lambda,
        scenario.params.recipe.beta,
        scenario.params.recipe.gmm_reg_covar,
        rules.success_depth * 1e3,
        rules.observation,
        rules.force_weight
    );
    let link = crate::run_path::Linked { session, keys, times, estimates };
    let parts = Parts {
        rules,
        truth,
        schedule,
        correction,
        primitive: (primitive, summary),
        loop_cfg: (cfg, limits),
    };
    if args.adapter.is_external_insertion() {
        let mut ext = arm_config(&args.robot_id, args.time_scale);
        ext.staleness = crate::run_path::seconds(args.state_timeout_ms * 1e-3, "--state-timeout-ms")?;
        ext.reset_timeout = crate::run_path::seconds(args.reset_timeout_s, "--reset-timeout-s")?;
        let robot = if args.adapter == Adapter::Ros2Insertion {
            ExternalRobot::connect_ros2(&link.session, &args.ros2.link(&args.agent_id), ext)?
        } else {
            ExternalRobot::connect(&link.session, &link.keys, ext)?
        };
        tracing::info!(
            "insertion over the external controller `{}` (6-D, F/T, its clock at {}× the wall's): {rules_log}, port at {:?}",
            args.robot_id,
            args.time_scale,
            kgrl_robot_agent::insertion::pose::pose6(&truth)
        );
        finish(args, link, robot, parts)
    } else {
        let sim = InsertionSim::new(sim_params, args.seed)?;
        tracing::info!(
            "insertion: {rules_log}, {} Hz agent / {} Hz controller",
            sim_params.agent_hz,
            sim_params.control_hz
        );
        finish(args, link, sim, parts)
    }
}

/// The 6-D adapter of an arm with a force-torque sensor, as the insertion and its recorder use
/// it. The arm trails a moving target by about 2ζ/ω·v (≈ 2 cm at 0.1 m/s for 1000 N/m and 10 kg):
/// well inside a controller's jump limit (sim-arm: 5 cm); the angles at 0.5 rad/s (a quarter turn
/// of the hand in about 3 s). Speeds in the controller's time: on the wall clock `time_scale`×
/// as fast (`--time-scale`).
pub(crate) fn arm_config(robot_id: &str, time_scale: f64) -> ExternalConfig {
    let mut ext = ExternalConfig::new(robot_id, 6);
    ext.wrench = true;
    ext.approach_speed_m_s = 0.1 * time_scale;
    ext.approach_speed_rad_s = 0.5 * time_scale;
    // Checked against the arm's own clock before the first reset moves it.
    ext.time_scale = time_scale;
    ext
}

/// What [`finish`] assembles the task and the loop from.
struct Parts {
    rules: kgrl_robot_agent::insertion::InsertionRules,
    truth: nalgebra::Isometry3<f64>,
    schedule: EstimateSchedule,
    correction: [f64; 3],
    primitive: (kgrl_robot_agent::primitives::RecedingHorizon, kgrl_protocol::PrimitiveSummary),
    loop_cfg: (kgrl_robot_agent::control::LoopConfig, kgrl_robot_agent::policy::PolicyLimits),
}

/// The insertion task over `adapter`, and the run.
fn finish<A: HardwareAdapter>(
    args: &crate::RunArgs,
    link: crate::run_path::Linked,
    adapter: A,
    p: Parts,
) -> anyhow::Result<()> {
    let mut task = InsertionTask::new(adapter, p.rules, p.truth, p.schedule)?;
    task.set_estimate_correction(p.correction);
    // Re-simulation (`robot-agent-tools resim`) rebuilds the 2-D simulation's primitive only: no
    // run configuration for this one.
    let no_run_config = |_: &_| None;
    crate::run_path::launch(args, link, task, p.primitive, p.loop_cfg, no_run_config)
}
