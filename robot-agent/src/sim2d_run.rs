//! `robot-agent run --adapter sim2d | external | ros2`: the thesis's 2-D scene, simulated in this
//! process or judged on the poses of a robot controller in its own process (the `external`
//! adapter), through the one run path ([`crate::run_path`]).

use crate::run_path::{
    apply_settings, estimate_filter, external_covariance_source, launch, loop_config, prepare, run_times,
    seconds, Linked,
};
use kgrl_robot_agent::run_settings::{Adapter, RunSettings as RunArgs};

/// Runs the 2-D scene's episodes (`args` checked by [`RunArgs::check`] already).
pub fn run(args: RunArgs) -> anyhow::Result<()> {
    use kgrl_robot_agent::control::ControlLoop;
    use kgrl_robot_agent::external::{ExternalConfig, ExternalRobot};
    use kgrl_robot_agent::resim::run_config;
    use kgrl_robot_agent::scenario::{Scenario, Sim2dScenario};
    use kgrl_robot_agent::sim2d::{Sim2dRules, Sim2dSceneTask};
    use kgrl_robot_agent::target::TargetEstimates;
    use kgrl_robot_agent::task::Sim2dTask;

    let times = run_times(&args)?;
    let keys = args.net.key_space()?;
    let rate_hz = match (args.rate_hz, args.adapter) {
        (Some(hz), _) => Some(hz),
        (None, Adapter::External | Adapter::Ros2) => Some(100.0),
        (None, Adapter::Sim2d | Adapter::Insertion | Adapter::ExternalInsertion | Adapter::Ros2Insertion) => {
            Sim2dScenario::DEFAULT_RATE_HZ
        }
    };
    let cfg = loop_config(&args, rate_hz)?;
    let limits = args.policy_limits.limits()?;
    let mut scenario = Sim2dScenario::default();
    apply_settings(&mut scenario, &args)?;
    let session = args.net.open_blocking()?;
    // `--mcap FILE`: everything under the prefix, finished when this function returns.
    let _mcap = kgrl_log::McapRecorder::for_connect_args(&args.net, &session, &args.agent_id)?;

    // The target estimate: Σ_E comes from the first fresh one (method.md §11.2).
    let estimates = match &args.target_object {
        Some(object) => {
            let filter = estimate_filter(&args, Sim2dScenario::ESTIMATE_FRAME)?;
            let e =
                TargetEstimates::subscribe(&session, &keys, args.target_camera.as_deref(), object, filter)?;
            tracing::info!("waiting for a target estimate on {}", e.key());
            Some(e)
        }
        None => None,
    };
    let first = match &estimates {
        Some(e) => Some(external_covariance_source(&args, &session, &keys, e, times.target_max_age)?),
        None => None,
    };
    let rules = Sim2dRules::default();
    let (primitive, summary) = prepare(&mut scenario, &args, first.as_ref(), rules.horizon)?;
    // What a re-simulation of this run needs (`robot-agent-tools resim`), put once by the link.
    let adapter_name = clap::ValueEnum::to_possible_value(&args.adapter)
        .map(|v| v.get_name().to_owned())
        .unwrap_or_default();
    let demos_source = match args.demos.as_slice() {
        [] => "robot-agent/data/sim2d".to_owned(),
        paths => paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(","),
    };
    let facts = kgrl_robot_agent::resim::RunFacts {
        agent_id: &args.agent_id,
        method: args.method,
        adapter: &adapter_name,
        params: &scenario.params,
        demos_source: &demos_source,
        state_every: args.state_every,
    };
    let geometry = scenario.geometry.clone();
    match args.adapter {
        Adapter::Sim2d => {
            let task = Sim2dTask::new(geometry, rules, args.seed);
            let config = |c: &ControlLoop<_>| Some(run_config(c, &facts));
            let link = Linked { session, keys, times, estimates };
            launch(&args, link, task, (primitive, summary), (cfg, limits), config)
        }
        Adapter::External | Adapter::Ros2 => {
            let mut ext = ExternalConfig::new(args.robot_id.clone(), 2);
            ext.staleness = seconds(args.state_timeout_ms * 1e-3, "--state-timeout-ms")?;
            ext.reset_timeout = seconds(args.reset_timeout_s, "--reset-timeout-s")?;
            let robot = if args.adapter == Adapter::Ros2 {
                ExternalRobot::connect_ros2(&session, &args.ros2.link(&args.agent_id), ext)?
            } else {
                ExternalRobot::connect(&session, &keys, ext)?
            };
            let task = Sim2dSceneTask::new(robot, geometry, rules, args.seed).map_err(anyhow::Error::msg)?;
            let config = |c: &ControlLoop<_>| Some(run_config(c, &facts));
            let link = Linked { session, keys, times, estimates };
            launch(&args, link, task, (primitive, summary), (cfg, limits), config)
        }
        Adapter::Insertion | Adapter::ExternalInsertion | Adapter::Ros2Insertion => {
            unreachable!("handled by insertion_run::run")
        }
    }
}
