//! The one run path of `robot-agent run`, whatever the scenario: the settings every scenario
//! takes ([`apply_settings`]), the primitive and its summary ([`prepare`]), the control loop on
//! this thread with the link on its own ([`launch`]) and the episode loop ([`drive`]), with the
//! durations, the loop's and the link's configuration and the target estimates they need.
//! A scenario's own module (`sim2d_run`, `insertion_run`) builds its task over its adapter and
//! hands it here.

use anyhow::Context;
use kgrl_robot_agent::run_settings::RunSettings as RunArgs;

/// What the agent takes as its target estimates: the frame (`--target-frame`, default
/// `default_frame`) and the clock skew.
pub(crate) fn estimate_filter(
    args: &RunArgs,
    default_frame: &str,
) -> anyhow::Result<kgrl_robot_agent::target::EstimateFilter> {
    let frame_id = args.target_frame.clone().unwrap_or_else(|| default_frame.to_owned());
    anyhow::ensure!(!frame_id.is_empty(), "--target-frame must not be empty");
    Ok(kgrl_robot_agent::target::EstimateFilter {
        frame_id,
        max_clock_skew: seconds(args.target_clock_skew_s, "--target-clock-skew-s")?,
    })
}

/// The flags every scenario takes (`--t-s`, `--c-mod`, `--sigma-e`, `--demos`), each checked by
/// the scenario once; called before the network so that a bad one is named at once.
pub(crate) fn apply_settings<S: kgrl_robot_agent::scenario::Scenario>(
    scenario: &mut S,
    args: &RunArgs,
) -> anyhow::Result<()> {
    scenario.set_eu(args.t_s, args.c_mod)?;
    if let Some(v) = &args.sigma_e {
        scenario.set_sigma_e_flag(v)?;
    }
    if !args.demos.is_empty() {
        let set = kgrl_robot_agent::record::load_demo_dir(&args.demos)?;
        let count = set.demos.len();
        scenario.set_demos(set, &args.demos)?;
        tracing::info!("primitive fitted on {count} demonstrations from {:?}", args.demos);
    }
    Ok(())
}

/// What every scenario's start shares after [`apply_settings`]: `Σ_E` from the estimate collected
/// before training when there is one (method.md §11.2), the primitive and what the agent
/// publishes about it over `horizon` steps.
pub(crate) fn prepare<S: kgrl_robot_agent::scenario::Scenario>(
    scenario: &mut S,
    args: &RunArgs,
    first_estimate: Option<&kgrl_protocol::PoseWithCovariance>,
    horizon: usize,
) -> anyhow::Result<(kgrl_robot_agent::primitives::RecedingHorizon, kgrl_protocol::PrimitiveSummary)> {
    if let Some(first) = first_estimate {
        scenario.set_sigma_e_estimate(first)?;
        tracing::info!(
            "Σ_E from {}'s estimate of `{}` ({} frames), row-major {o}×{o} in the {} primitive's frame (m², rad²): [{}]",
            first.camera_id,
            first.object_id,
            first.frames_used,
            S::NAME,
            scenario.sigma_e_row_major().iter().map(|v| format!("{v:.3e}")).collect::<Vec<_>>().join(", "),
            o = S::OUTPUT_DIM,
        );
    }
    let method = kgrl_robot_agent::resim::primitive_method(args.method);
    let primitive =
        scenario.build_primitive(method).with_context(|| format!("building the {} primitive", S::NAME))?;
    let summary = scenario.summary(&args.agent_id, args.method, &primitive, horizon)?;
    Ok((primitive, summary))
}

/// What every scenario's run ends with: the control loop over `task` on this thread, the link on
/// its own, and the episode loop ([`drive`]). `run_config`: what a re-simulation needs, where the
/// scenario has one.
pub(crate) fn launch<T: kgrl_robot_agent::task::Task>(
    args: &RunArgs,
    Linked { session, keys, times, estimates }: Linked,
    task: T,
    (primitive, summary): (kgrl_robot_agent::primitives::RecedingHorizon, kgrl_protocol::PrimitiveSummary),
    (cfg, limits): (kgrl_robot_agent::control::LoopConfig, kgrl_robot_agent::policy::PolicyLimits),
    run_config: impl FnOnce(&kgrl_robot_agent::control::ControlLoop<T>) -> Option<kgrl_protocol::AgentRunConfig>,
) -> anyhow::Result<()> {
    use kgrl_robot_agent::control::{ControlLoop, WeightMailbox};
    use kgrl_robot_agent::link::AgentLink;
    let steps = std::sync::Arc::new(crossbeam_queue::ArrayQueue::new(4096));
    let mailbox = WeightMailbox::default();
    let mut control = ControlLoop::new(task, primitive, cfg, steps.clone(), mailbox.clone());
    // One set of bounds: the link refuses progress announcements past the same version jump the
    // control loop refuses weights past.
    let mut link_cfg = link_config(args, &keys, times.status_every, summary, &limits);
    control.set_policy_limits(limits);
    link_cfg.also_rejected = estimates.as_ref().map(kgrl_robot_agent::target::TargetEstimates::rejected);
    link_cfg.run_config = run_config(&control);
    let link = AgentLink::spawn(session, link_cfg, steps, mailbox.clone(), control.counters.clone())?;
    control.set_queue_waker(link.queue_waker());
    drive(args, control, link, &mailbox, estimates.as_ref(), times.target_max_age, times.lockstep_timeout)
}

/// What a run has open on the network by the time its task is built: the session, its key space,
/// the checked durations and the live target estimates (with `--target-object`).
pub(crate) struct Linked {
    pub(crate) session: zenoh::Session,
    pub(crate) keys: kgrl_protocol::KeySpace,
    pub(crate) times: RunTimes,
    pub(crate) estimates: Option<kgrl_robot_agent::target::TargetEstimates>,
}

/// The durations of `robot-agent run`'s flags, checked.
pub(crate) struct RunTimes {
    pub(crate) lockstep_timeout: std::time::Duration,
    pub(crate) status_every: std::time::Duration,
    pub(crate) target_max_age: std::time::Duration,
}

/// A flag's seconds as a `Duration` (the error names the flag).
pub(crate) fn seconds(v: f64, flag: &str) -> anyhow::Result<std::time::Duration> {
    std::time::Duration::try_from_secs_f64(v).with_context(|| format!("{flag} {v}"))
}

/// The durations every adapter shares (checked by [`RunArgs::check`] already).
pub(crate) fn run_times(args: &RunArgs) -> anyhow::Result<RunTimes> {
    Ok(RunTimes {
        lockstep_timeout: seconds(args.lockstep_timeout_s, "--lockstep-timeout-s")?,
        status_every: seconds(args.status_every_s, "--status-every-s")?,
        target_max_age: seconds(args.target_max_age_s, "--target-max-age-s")?,
    })
}

/// The control loop's configuration from the flags (`rate_hz`: the fixed rate, or `None` for as
/// fast as possible).
pub(crate) fn loop_config(
    args: &RunArgs,
    rate_hz: Option<f64>,
) -> anyhow::Result<kgrl_robot_agent::control::LoopConfig> {
    use kgrl_robot_agent::control::{LoopConfig, Rate};
    use kgrl_robot_agent::policy::ActMode;
    Ok(LoopConfig {
        mode: if args.eval { ActMode::Deterministic } else { ActMode::Stochastic },
        rate: match rate_hz {
            Some(hz) if hz.is_finite() && hz > 0.0 => Rate::Fixed(hz),
            Some(hz) => anyhow::bail!("--rate-hz must be a positive number, got {hz}"),
            None => Rate::AsFastAsPossible,
        },
        weight_staleness: args.weight_staleness_s.map(|s| seconds(s, "--weight-staleness-s")).transpose()?,
        seed: args.seed.wrapping_add(0x5eed),
    })
}

/// The network link's configuration from the flags, serving `summary` (no run configuration:
/// the caller adds the one re-simulation needs where it has one); its version-jump bound is the
/// control loop's `limits`.
pub(crate) fn link_config(
    args: &RunArgs,
    keys: &kgrl_protocol::KeySpace,
    status_every: std::time::Duration,
    summary: kgrl_protocol::PrimitiveSummary,
    limits: &kgrl_robot_agent::policy::PolicyLimits,
) -> kgrl_robot_agent::link::LinkConfig {
    kgrl_robot_agent::link::LinkConfig {
        agent_id: args.agent_id.clone(),
        keys: keys.clone(),
        method: args.method,
        batch_size: args.batch,
        stream: kgrl_protocol::now_ns(),
        resend_capacity: args.resend_capacity as usize,
        resend_after: std::time::Duration::from_secs(2),
        state_every: args.state_every,
        status_every,
        primitive: Some(summary),
        start_running: !args.wait_for_start,
        run_config: None,
        also_rejected: None,
        max_version_jump: limits.max_version_jump,
    }
}

/// The estimate whose covariance becomes Σ_E (method.md §11.2, "collected once before
/// training"): the vision host's answer to "estimate now with `--estimate-frames` frames", or the
/// first fresh estimate.
pub(crate) fn external_covariance_source(
    args: &RunArgs,
    session: &zenoh::Session,
    keys: &kgrl_protocol::KeySpace,
    estimates: &kgrl_robot_agent::target::TargetEstimates,
    target_max_age: std::time::Duration,
) -> anyhow::Result<kgrl_protocol::PoseWithCovariance> {
    match args.estimate_frames {
        Some(frames) => {
            let timeout = seconds(args.estimate_timeout_s, "--estimate-timeout-s")?;
            let object = args.target_object.as_deref().expect("clap: requires --target-object");
            tracing::info!("asking the vision host for an estimate over {frames} frames of `{object}`");
            let est = kgrl_robot_agent::target::query_estimate(
                session,
                keys,
                args.target_camera.as_deref(),
                object,
                frames,
                timeout,
            )?;
            anyhow::ensure!(
                est.frames_used == frames,
                "the vision host answered with {} frames, asked for {frames}",
                est.frames_used
            );
            Ok(est)
        }
        None => Ok(estimates.wait_fresh(target_max_age, || false).expect("waits until one arrives")),
    }
}

/// The episode loop: operator holds, target estimate, lockstep with the learner, weight swap,
/// one episode, its summary. An adapter fault stops commanding, is reported in the status
/// (`Fault`) and holds the agent until the operator's `Start`.
pub(crate) fn drive<T: kgrl_robot_agent::task::Task>(
    args: &RunArgs,
    mut control: kgrl_robot_agent::control::ControlLoop<T>,
    link: kgrl_robot_agent::link::AgentLink,
    mailbox: &kgrl_robot_agent::control::WeightMailbox,
    estimates: Option<&kgrl_robot_agent::target::TargetEstimates>,
    target_max_age: std::time::Duration,
    lockstep_timeout: std::time::Duration,
) -> anyhow::Result<()> {
    use kgrl_robot_agent::link::LearnerSync;
    use std::sync::atomic::Ordering;
    use std::time::Duration;

    let operator = link.counters.operator.clone();
    control.estop = operator.estop.clone();
    control.interrupt = operator.interrupt.clone();
    control.link_lost = link.lost_flag();
    operator.wake_on_estop();
    let rejected_estimates = estimates.map(|e| e.rejected());
    // SIGINT / SIGTERM: cut the episode short, then stop as on the operator's `Stop`: what is
    // queued is sent, acknowledged (up to `--ack-grace-s`) and the MCAP log finished.
    let on_signal = operator.clone();
    kgrl_session::signals::stop_on_signals(operator.interrupt.clone(), move || {
        tracing::info!("SIGINT / SIGTERM: ending the episode, sending what is queued, then stopping");
        on_signal.stop.store(true, Ordering::Relaxed);
    })?;
    let (mut successes, mut sent, mut sync_timeouts, mut done) = (0u64, 0u64, 0u64, 0u64);
    let mut e = 0u64;
    let mut last_estimate_stamp = None;
    while done < args.episodes {
        // Operator: hold while not running (before Start, after an e-stop or a fault); leave on Stop.
        if !operator.running.load(Ordering::Relaxed) && !operator.stop.load(Ordering::Relaxed) {
            tracing::info!("episode {e}: waiting for the operator's Start");
            while !operator.running.load(Ordering::Relaxed) && !operator.stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        if operator.stop.load(Ordering::Relaxed) {
            let why = if operator.interrupt.load(Ordering::Relaxed) {
                "a signal"
            } else {
                "the operator's request"
            };
            tracing::info!("stopping on {why} after {done} episodes");
            break;
        }
        if !args.free_running {
            let in_use = control.policy.version();
            match link.wait_for_learner(sent, mailbox, in_use, lockstep_timeout) {
                LearnerSync::InStep { .. } | LearnerSync::NoLearner | LearnerSync::Paused => {}
                LearnerSync::Stopping => continue,
                LearnerSync::TimedOut => {
                    sync_timeouts += 1;
                    tracing::warn!(
                        "episode {e}: learner not caught up after {:.0} s; starting anyway ({sync_timeouts} so far)",
                        lockstep_timeout.as_secs_f64()
                    );
                }
            }
        }
        // The episode's target estimate: fresh, and from a newer frame than the last episode's.
        if let Some(est) = estimates {
            link.counters.waiting_for_target.store(true, Ordering::Relaxed);
            let give_up = || operator.stop.load(Ordering::Relaxed);
            let fresh = est.wait_fresh_after(target_max_age, last_estimate_stamp, give_up);
            link.counters.waiting_for_target.store(false, Ordering::Relaxed);
            match fresh {
                Some(p) => {
                    last_estimate_stamp = Some(p.stamp_ns);
                    if let Err(why) = control.task.check_target_estimate(p.position) {
                        if let Some(r) = &rejected_estimates {
                            r.fetch_add(1, Ordering::Relaxed);
                        }
                        tracing::warn!("episode {e}: rejected target estimate: {why}; waiting for another");
                        continue;
                    }
                    control.task.set_target_estimate(p.position)
                }
                None => continue,
            }
        }
        match control.swap_weights() {
            Some(Ok(v)) => tracing::debug!("episode {e}: policy version {v}"),
            Some(Err(err)) => tracing::warn!("episode {e}: rejected weights: {err}"),
            None => {}
        }
        let before = control.counters.steps.load(Ordering::Relaxed);
        link.wake();
        let rec = match control.run_episode(e) {
            Ok(rec) => rec,
            Err(fault) => {
                sent += control.counters.steps.load(Ordering::Relaxed) - before;
                operator.set_fault(format!("episode {e}: {fault}"));
                if fault == kgrl_robot_agent::task::AdapterFault::LinkLost {
                    tracing::error!("episode {e}: {fault}; the agent stops");
                    // The link thread is gone: its error (if it returned one) is the exit status.
                    link.shutdown(Duration::ZERO)?;
                    anyhow::bail!("episode {e}: {fault}");
                }
                tracing::error!("episode {e}: {fault}; stopped commanding, waiting for the operator's Start");
                e += 1;
                continue;
            }
        };
        if rec.estopped {
            // Same-host senders share the clock; across hosts this includes their clock offset.
            let sent = operator.estop_sent_ns.load(Ordering::Relaxed);
            let latency_ms = rec.estop_seen_ns.saturating_sub(sent) as f64 * 1e-6;
            tracing::warn!(
                "episode {e} ended by the emergency stop after {} steps, {latency_ms:.3} ms after it was sent",
                rec.length
            );
        }
        successes += rec.success as u64;
        sent += rec.length as u64;
        done += 1;
        while link.episodes.push(rec).is_err() {
            std::thread::sleep(Duration::from_millis(1));
        }
        link.wake();
        if done % 10 == 0 || done == args.episodes {
            tracing::info!(
                "{}: episode {}/{} return {:.1} success rate so far {:.2} policy v{}",
                args.agent_id,
                done,
                args.episodes,
                rec.episode_return,
                successes as f64 / done as f64,
                rec.policy_version
            );
        }
        e += 1;
    }
    Ok(link.shutdown(Duration::from_secs_f64(args.ack_grace_s))?)
}
