//! The controller process's Zenoh side: targets in on `<prefix>/robot/<id>/target`, a
//! [`kgrl_protocol::RobotStateReport`] out on `<prefix>/robot/<id>/state` every
//! `publish_every` ticks, paced to the wall clock (`time_scale` simulated seconds per wall second;
//! 1: a real robot's time) or as fast as the machine steps. For viewers: the scene's
//! [`kgrl_protocol::RobotModel`] answered on the queryable `<prefix>/robot/<id>/model`, and the
//! links' [`kgrl_protocol::RobotLinkPoses`] on `<prefix>/robot/<id>/links` every `links_every`
//! ticks.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use kgrl_protocol::{encode, Body, Envelope, Header, KeySpace, RobotLinkPoses};
use kgrl_robot_agent::external::TargetInbox;
use kgrl_robot_agent::net::{zenoh_error, NetError};
use zenoh::Wait;

use crate::controller::ArmController;
use crate::viewer::ViewerModel;

/// How the process runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ServeOptions {
    pub robot_id: String,
    /// Pace the simulation to the wall clock at this many simulated seconds per wall second (1: a
    /// real robot's time); `None`: as fast as possible.
    pub time_scale: Option<f64>,
    /// Publish a state report every this many ticks (1 = every millisecond).
    pub publish_every: u64,
    /// Publish the links' poses every this many ticks (0: never; 33 ≈ 30 Hz of simulated time).
    pub links_every: u64,
    /// Stop after this much simulated time (s).
    pub max_sim_seconds: Option<f64>,
}

/// What a run did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServeStats {
    pub ticks: u64,
    pub sim_seconds: f64,
    pub wall_seconds: f64,
    /// Mean controller time per tick (the law, the limits and MuJoCo's step), µs.
    pub mean_tick_us: f64,
    pub reflexes: u64,
    /// Ticks that started later than their wall-clock slot by more than one period (when paced);
    /// the clock caught up on them by running the next ticks at once.
    pub late_ticks: u64,
    /// Times the clock fell more than [`MAX_BEHIND`] behind the wall and gave that time up (the
    /// simulation then runs slower than asked).
    pub clock_slips: u64,
}

/// How far (wall time) a paced simulation may fall behind its slot and still catch up.
pub const MAX_BEHIND: Duration = Duration::from_millis(50);

/// Runs `ctl` until `stop` is set (or `max_sim_seconds`).
pub fn serve(
    session: &zenoh::Session,
    keys: &KeySpace,
    ctl: &mut ArmController,
    opts: &ServeOptions,
    stop: &AtomicBool,
) -> Result<ServeStats, NetError> {
    let targets = TargetInbox::subscribe(session, keys, &opts.robot_id)?;
    let publisher = session
        .declare_publisher(keys.robot_state(&opts.robot_id)?)
        .wait()
        .map_err(zenoh_error("declaring the robot-state publisher"))?;
    // The model for viewers, encoded once (megabytes of meshes) and only ever sent on request.
    let viewer = ViewerModel::new(&ctl.arm, &opts.robot_id);
    let model_bytes = encode(&Envelope::new(
        Header::new(opts.robot_id.clone(), 0),
        Body::RobotModel(viewer.model.clone()),
    ))?;
    let model_key = keys.robot_model(&opts.robot_id)?;
    tracing::info!(
        "viewer model: {} links, {:.1} MiB (queryable {model_key})",
        viewer.links(),
        model_bytes.len() as f64 / (1024.0 * 1024.0)
    );
    let reply_key = model_key.clone();
    let _model = session
        .declare_queryable(&model_key)
        .callback(move |q| {
            if let Err(e) = q.reply(&reply_key, model_bytes.clone()).wait() {
                tracing::warn!("robot model query reply failed: {e}");
            }
        })
        .wait()
        .map_err(zenoh_error("declaring the robot-model queryable"))?;
    let links = match opts.links_every {
        0 => None,
        _ => Some(
            session
                .declare_publisher(keys.robot_links(&opts.robot_id)?)
                .wait()
                .map_err(zenoh_error("declaring the link-poses publisher"))?,
        ),
    };
    let mut link_poses =
        RobotLinkPoses { robot_id: opts.robot_id.clone(), controller_time_s: 0.0, poses: Vec::new() };
    let dt = ctl.arm.timestep();
    let period = Duration::from_secs_f64(dt / opts.time_scale.unwrap_or(1.0));
    let t0 = Instant::now();
    let mut next = t0;
    let (mut ticks, mut busy, mut late, mut slips) = (0u64, Duration::ZERO, 0u64, 0u64);
    let publish_every = opts.publish_every.max(1);
    while !stop.load(Ordering::Relaxed) {
        if opts.max_sim_seconds.is_some_and(|s| ticks as f64 * dt >= s) {
            break;
        }
        let started = Instant::now();
        if let Some(t) = targets.take() {
            ctl.offer(&t);
        }
        ctl.tick();
        busy += started.elapsed();
        ticks += 1;
        if ticks % 1000 == 0 {
            let r = ctl.report(&opts.robot_id);
            tracing::debug!(
                pose = ?r.pose,
                velocity = ?r.velocity,
                target = ?kgrl_robot_agent::insertion::pose::pose6(ctl.target()),
                wrench = ?r.wrench,
                "state"
            );
        }
        if ticks % publish_every == 0 {
            let report = ctl.report(&opts.robot_id);
            let bytes = encode(&Envelope::new(
                Header::new(opts.robot_id.clone(), ticks),
                Body::RobotStateReport(report),
            ))?;
            publisher.put(bytes).wait().map_err(zenoh_error("putting a robot state"))?;
        }
        if let Some(p) = links.as_ref().filter(|_| ticks.is_multiple_of(opts.links_every)) {
            viewer.poses_into(&ctl.arm, &mut link_poses);
            let bytes = encode(&Envelope::new(
                Header::new(opts.robot_id.clone(), ticks),
                Body::RobotLinkPoses(link_poses.clone()),
            ))?;
            p.put(bytes).wait().map_err(zenoh_error("putting link poses"))?;
        }
        if opts.time_scale.is_some() {
            // The slots are absolute: a tick that starts late is caught up by running the next
            // ones at once (a tick takes tens of µs), so the simulated clock keeps the asked pace
            // on a busy machine; only a lag beyond `MAX_BEHIND` is given up.
            next += period;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else {
                let behind = now - next;
                if behind > period {
                    late += 1;
                }
                if behind > MAX_BEHIND {
                    slips += 1;
                    next = now;
                }
            }
        }
    }
    Ok(ServeStats {
        ticks,
        sim_seconds: ticks as f64 * dt,
        wall_seconds: t0.elapsed().as_secs_f64(),
        mean_tick_us: busy.as_secs_f64() * 1e6 / ticks.max(1) as f64,
        reflexes: ctl.reflexes(),
        late_ticks: late,
        clock_slips: slips,
    })
}
