//! [`ExternalRobot`]: the hardware adapter for a robot controller in its own process.
//!
//! The controller (an impedance controller at 1 kHz, say) publishes [`RobotStateReport`]s on
//! `<prefix>/robot/<id>/state` and follows the [`TargetPose`]s on `<prefix>/robot/<id>/target`.
//! Nothing here touches Zenoh on the control thread:
//!
//! * a Zenoh subscriber (network thread) validates each report and stores it in a lock-free
//!   [`LatestSlot`] together with its receipt time;
//! * [`HardwareAdapter::read_state`] copies the slot; a report older than the staleness limit is a
//!   [`AdapterFault::Stale`] and the control loop stops commanding;
//! * [`HardwareAdapter::command`] writes the target into a second slot and unparks the publisher
//!   thread, which sends the newest target (latest-only: a target superseded before it was sent
//!   is not sent).
//!
//! [`HardwareAdapter::reset`] (between episodes) moves the target from the measured pose to the
//! start pose along a straight line at `approach_speed_m_s` (a 6-D pose's angles at
//! `approach_speed_rad_s`, on their nearer branch) and waits until the robot stands
//! there: within `reset_tolerance_m` and slower than `reset_speed_m_s`. The approach line knows
//! no obstacles: on a real robot, keep it clear (or home the robot by other means first).
//!
//! A time scale `K > 1` (a simulated controller paced at K simulated seconds per wall second, the
//! agent's wall rate and reset speeds multiplied by K) is checked against the controller's own
//! clock before the first reset moves anything: over [`CLOCK_CHECK_WINDOW`] the reports'
//! `controller_time_s` must advance at least `K / CLOCK_TOLERANCE` per wall second, else the reset
//! is refused by name ([`AdapterFault::Other`]). So an agent started with `--time-scale 3`
//! against a real arm (whose clock is the wall's) never drives its resets at three times the
//! configured speeds: at most `CLOCK_TOLERANCE` times.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use kgrl_protocol::{decode_body, encode, Body, Envelope, Header, KeySpace, RobotStateReport, TargetPose};
use zenoh::Wait;

use super::slot::LatestSlot;
use crate::net::{zenoh_error, NetError};
use crate::task::{AdapterFault, Capabilities, HardwareAdapter, RobotState};

/// Settings of the adapter.
#[derive(Debug, Clone, PartialEq)]
pub struct ExternalConfig {
    /// The controller's id (a key chunk).
    pub robot_id: String,
    /// Dimension `O` of the commanded pose.
    pub output_dim: usize,
    /// The controller measures a wrench (a 6-axis force-torque sensor): its reports must carry
    /// one, and the adapter says so in its [`Capabilities`] (the insertion task needs it).
    pub wrench: bool,
    /// A state report older than this is stale: the agent stops commanding and reports a fault.
    pub staleness: Duration,
    /// `reset` gives up after this long.
    pub reset_timeout: Duration,
    /// `reset` is done within this distance of the start pose (m, Euclidean over the pose)…
    pub reset_tolerance_m: f64,
    /// …and below this speed (m/s).
    pub reset_speed_m_s: f64,
    /// `reset` moves the target from the measured pose to the start pose along a straight line
    /// at this speed (m/s), so the controller never sees a jump…
    pub approach_speed_m_s: f64,
    /// …and, for a 6-D pose, its angles at this rate (rad/s): whichever of the two takes longer
    /// sets the approach's duration.
    pub approach_speed_rad_s: f64,
    /// The controller's simulated seconds per wall second this agent assumes (the speeds above
    /// already include it); above 1 it is checked against the controller's clock (module docs).
    pub time_scale: f64,
}

impl ExternalConfig {
    pub fn new(robot_id: impl Into<String>, output_dim: usize) -> Self {
        Self {
            robot_id: robot_id.into(),
            output_dim,
            wrench: false,
            staleness: Duration::from_millis(100),
            reset_timeout: Duration::from_secs(10),
            reset_tolerance_m: 0.002,
            reset_speed_m_s: 0.01,
            approach_speed_m_s: 0.5,
            approach_speed_rad_s: 0.5,
            time_scale: 1.0,
        }
    }
}

/// How long the adapter watches the controller's clock before its first reset (wall time).
pub const CLOCK_CHECK_WINDOW: Duration = Duration::from_millis(300);
/// The controller's clock may run this many times slower than the time scale assumes.
pub const CLOCK_TOLERANCE: f64 = 1.5;

// Word layout of the state slot.
const POSE: usize = 0;
const VEL: usize = 6;
const WRENCH: usize = 12;
const HAS_WRENCH: usize = 18;
const TIME: usize = 19;
const RECEIVED_NS: usize = 20;
const FAULT: usize = 21;
const REFLEXES: usize = 22;
const REFLEX_FORCE: usize = 23;
const STATE_WORDS: usize = 24;
// The target slot: the pose, then the reflexes acknowledged.
const REFLEXES_SEEN: usize = 6;
const TARGET_WORDS: usize = 7;

/// Counters of the adapter's network side.
#[derive(Debug, Default)]
pub struct ExternalCounters {
    pub reports: AtomicU64,
    pub rejected_reports: AtomicU64,
    pub targets_sent: AtomicU64,
}

pub(super) struct Shared {
    epoch: Instant,
    state: LatestSlot<STATE_WORDS>,
    /// Serialises the subscriber's writes.
    state_writer: Mutex<()>,
    /// The controller's fault text while its report carries one.
    fault_text: Mutex<Option<String>>,
    target: LatestSlot<TARGET_WORDS>,
    stop: AtomicBool,
    counters: ExternalCounters,
}

impl Shared {
    pub(super) fn new() -> Self {
        Self {
            epoch: Instant::now(),
            state: LatestSlot::default(),
            state_writer: Mutex::new(()),
            fault_text: Mutex::new(None),
            target: LatestSlot::default(),
            stop: AtomicBool::new(false),
            counters: ExternalCounters::default(),
        }
    }

    /// Counts a report the adapter could not use.
    pub(super) fn reject(&self) {
        self.counters.rejected_reports.fetch_add(1, Ordering::Relaxed);
    }
}

/// Where the adapter's targets go: one newest target, encoded and sent by the publisher thread.
pub(super) type TargetSink = Box<dyn FnMut(&TargetPose) -> Result<(), String> + Send>;

/// The `external` hardware adapter (see the module docs).
pub struct ExternalRobot {
    cfg: ExternalConfig,
    shared: Arc<Shared>,
    publisher: Option<JoinHandle<()>>,
    publisher_thread: std::thread::Thread,
    /// The state subscribers and, over ROS 2, the liveliness tokens: held for the adapter's life.
    _network: Vec<Box<dyn std::any::Any + Send>>,
    target_words: [u64; TARGET_WORDS],
    /// The controller's reflex count this agent has ended an episode on (or found when it first
    /// saw the controller); `None` before the first report.
    reflexes_seen: Option<u64>,
    /// The controller's clock was found to keep the time scale (checked once, before the first
    /// reset moves).
    clock_checked: bool,
}

/// The newest report as the control thread reads it.
struct Latest {
    state: RobotState,
    velocity: [f64; 6],
    age: Duration,
    faulted: bool,
    reflexes: u64,
    reflex_force_n: f64,
}

impl ExternalRobot {
    /// Subscribes to the controller's state and starts the target publisher on `session`.
    pub fn connect(session: &zenoh::Session, keys: &KeySpace, cfg: ExternalConfig) -> Result<Self, NetError> {
        if !(1..=6).contains(&cfg.output_dim) {
            return Err(NetError::Setting(format!(
                "external adapter: output dimension {} is not in 1..=6",
                cfg.output_dim
            )));
        }
        let shared = Arc::new(Shared::new());
        let (sh, robot, dims, wrench) = (shared.clone(), cfg.robot_id.clone(), cfg.output_dim, cfg.wrench);
        let subscriber = session
            .declare_subscriber(keys.robot_state(&cfg.robot_id)?)
            .callback(move |s| match decode_body(&s.payload().to_bytes(), "RobotStateReport") {
                Ok(Envelope { body: Body::RobotStateReport(r), .. }) => {
                    store_report(&sh, &robot, dims, wrench, r)
                }
                Ok(_) => {}
                Err(e) => {
                    sh.reject();
                    tracing::warn!("rejected robot state report: {e}");
                }
            })
            .wait()
            .map_err(zenoh_error("declaring the robot-state subscriber"))?;
        let publisher = session
            .declare_publisher(keys.robot_target(&cfg.robot_id)?)
            .wait()
            .map_err(zenoh_error("declaring the target publisher"))?;
        let robot = cfg.robot_id.clone();
        let sink: TargetSink = Box::new(move |target: &TargetPose| {
            let bytes =
                encode(&Envelope::new(Header::new(&robot, target.seq), Body::TargetPose(target.clone())))
                    .map_err(|e| format!("target pose refused: {e}"))?;
            publisher.put(bytes).wait().map_err(|e| format!("target pose not sent: {e}"))
        });
        Self::start(cfg, shared, vec![Box::new(subscriber)], sink)
    }

    /// Starts the publisher thread over `sink`; `network` (subscribers feeding `shared`, tokens)
    /// lives as long as the adapter.
    pub(super) fn start(
        cfg: ExternalConfig,
        shared: Arc<Shared>,
        network: Vec<Box<dyn std::any::Any + Send>>,
        sink: TargetSink,
    ) -> Result<Self, NetError> {
        let (sh, robot, dims) = (shared.clone(), cfg.robot_id.clone(), cfg.output_dim);
        let handle = std::thread::Builder::new()
            .name("robot-target".into())
            .spawn(move || publish_targets(&sh, &robot, dims, sink))?;
        let publisher_thread = handle.thread().clone();
        Ok(Self {
            cfg,
            shared,
            publisher: Some(handle),
            publisher_thread,
            _network: network,
            target_words: [0; TARGET_WORDS],
            reflexes_seen: None,
            clock_checked: false,
        })
    }

    pub fn counters(&self) -> &ExternalCounters {
        &self.shared.counters
    }

    fn now_ns(&self) -> u64 {
        self.shared.epoch.elapsed().as_nanos() as u64
    }

    /// The latest report and its age; `None` before the first report.
    fn latest(&self) -> Option<Latest> {
        let (w, writes) = self.shared.state.read();
        if writes == 0 {
            return None;
        }
        let f = |i: usize| f64::from_bits(w[i]);
        let state = RobotState {
            pose: std::array::from_fn(|i| f(POSE + i)),
            wrench: if w[HAS_WRENCH] != 0 { std::array::from_fn(|i| f(WRENCH + i)) } else { [0.0; 6] },
            time_s: f(TIME),
        };
        Some(Latest {
            state,
            velocity: std::array::from_fn(|i| f(VEL + i)),
            age: Duration::from_nanos(self.now_ns().saturating_sub(w[RECEIVED_NS])),
            faulted: w[FAULT] != 0,
            reflexes: w[REFLEXES],
            reflex_force_n: f(REFLEX_FORCE),
        })
    }

    /// The newest report's pose once one is fresh (within the staleness limit), waiting at most
    /// until `reset_timeout` after `t0`; the first one seen sets the reflex baseline.
    fn fresh_pose(&mut self, t0: Instant) -> Result<[f64; 6], AdapterFault> {
        loop {
            match self.latest() {
                Some(l) if l.age <= self.cfg.staleness => {
                    if self.reflexes_seen.is_none() {
                        self.reflexes_seen = Some(l.reflexes);
                    }
                    return Ok(l.state.pose);
                }
                _ if t0.elapsed() >= self.cfg.reset_timeout => return Err(self.stale()),
                _ => std::thread::sleep(Duration::from_millis(2)),
            }
        }
    }

    /// The stale-state fault for the newest report (or for none).
    fn stale(&self) -> AdapterFault {
        AdapterFault::Stale {
            age_s: self.latest().map_or(f64::INFINITY, |l| l.age.as_secs_f64()),
            limit_s: self.cfg.staleness.as_secs_f64(),
        }
    }

    /// Checks once that the controller's clock keeps up with a time scale above 1 (module docs):
    /// the rate of `controller_time_s` against the reports' arrival times over
    /// [`CLOCK_CHECK_WINDOW`]. At a time scale of 1 or below there is nothing to check.
    fn check_clock(&mut self) -> Result<(), AdapterFault> {
        let k = self.cfg.time_scale;
        if k <= 1.0 {
            self.clock_checked = true;
            return Ok(());
        }
        let first = self.latest().ok_or_else(|| self.stale())?;
        let first_received = self.now_ns().saturating_sub(first.age.as_nanos() as u64);
        std::thread::sleep(CLOCK_CHECK_WINDOW);
        let Some(last) = self.latest().filter(|l| l.age <= self.cfg.staleness) else {
            return Err(self.stale());
        };
        let last_received = self.now_ns().saturating_sub(last.age.as_nanos() as u64);
        let wall_s = last_received.saturating_sub(first_received) as f64 * 1e-9;
        let rate = (last.state.time_s - first.state.time_s) / wall_s.max(1e-9);
        if rate.is_nan() || rate < k / CLOCK_TOLERANCE {
            return Err(AdapterFault::Other(format!(
                "robot `{}`: its clock ran {rate:.2} s per wall second over {:.1} s, but this agent's time scale is {k}: \
                 its resets and its control rate would be {:.1}× too fast for the robot (a real robot runs at time scale 1)",
                self.cfg.robot_id,
                wall_s,
                k / rate.max(1e-9)
            )));
        }
        tracing::info!(
            "robot `{}`: its clock runs {rate:.2} s per wall second (time scale {k})",
            self.cfg.robot_id
        );
        self.clock_checked = true;
        Ok(())
    }

    /// A collision reflex of the controller this agent has not yet ended an episode on. The
    /// first report seen sets the baseline (reflexes from before this agent are not its own).
    fn new_reflex(&mut self, latest: &Latest) -> Option<f64> {
        match self.reflexes_seen {
            None => {
                self.reflexes_seen = Some(latest.reflexes);
                None
            }
            Some(seen) if latest.reflexes > seen => {
                self.reflexes_seen = Some(latest.reflexes);
                Some(latest.reflex_force_n)
            }
            Some(_) => None,
        }
    }
}

pub(super) fn store_report(shared: &Shared, robot: &str, dims: usize, wrench: bool, r: RobotStateReport) {
    if wrench && r.wrench.is_none() {
        shared.counters.rejected_reports.fetch_add(1, Ordering::Relaxed);
        tracing::warn!(
            "robot state report from `{}` without a wrench refused: this adapter needs one",
            r.robot_id
        );
        return;
    }
    if r.robot_id != robot || r.pose.len() != dims {
        shared.counters.rejected_reports.fetch_add(1, Ordering::Relaxed);
        tracing::warn!(
            "robot state report from `{}` with {} pose entries refused: this adapter drives `{robot}` with {dims}",
            r.robot_id,
            r.pose.len()
        );
        return;
    }
    let mut w = [0u64; STATE_WORDS];
    for i in 0..dims {
        w[POSE + i] = r.pose[i].to_bits();
        w[VEL + i] = r.velocity[i].to_bits();
    }
    if let Some(wrench) = r.wrench {
        for (i, x) in wrench.iter().enumerate() {
            w[WRENCH + i] = x.to_bits();
        }
        w[HAS_WRENCH] = 1;
    }
    w[TIME] = r.controller_time_s.to_bits();
    w[FAULT] = r.fault.is_some() as u64;
    w[REFLEXES] = r.reflexes;
    w[REFLEX_FORCE] = r.reflex_force_n.to_bits();
    let _guard = shared.state_writer.lock().unwrap_or_else(|p| p.into_inner());
    if let Ok(mut text) = shared.fault_text.lock() {
        *text = r.fault;
    }
    w[RECEIVED_NS] = shared.epoch.elapsed().as_nanos() as u64;
    shared.state.write(&w);
    shared.counters.reports.fetch_add(1, Ordering::Relaxed);
}

fn publish_targets(shared: &Shared, robot: &str, dims: usize, mut sink: TargetSink) {
    let mut sent = 0u64;
    while !shared.stop.load(Ordering::Relaxed) {
        let (w, writes) = shared.target.read();
        if writes > sent {
            sent = writes;
            let target = TargetPose {
                robot_id: robot.to_owned(),
                seq: writes,
                pose: (0..dims).map(|i| f64::from_bits(w[i])).collect(),
                reflexes_seen: w[REFLEXES_SEEN],
            };
            match sink(&target) {
                Ok(()) => {
                    shared.counters.targets_sent.fetch_add(1, Ordering::Relaxed);
                }
                Err(e) => tracing::warn!("{e}"),
            }
            continue;
        }
        std::thread::park_timeout(Duration::from_millis(20));
    }
}

impl Drop for ExternalRobot {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.publisher_thread.unpark();
        if let Some(h) = self.publisher.take() {
            let _ = h.join();
        }
    }
}

impl HardwareAdapter for ExternalRobot {
    fn capabilities(&self) -> Capabilities {
        Capabilities { output_dim: self.cfg.output_dim, has_wrench: self.cfg.wrench }
    }

    fn reset(&mut self, start: &[f64]) -> Result<(), AdapterFault> {
        let o = self.cfg.output_dim;
        let t0 = Instant::now();
        // Wait for a fresh state, then approach the start pose along a line.
        let mut from = self.fresh_pose(t0)?;
        if !self.clock_checked {
            self.check_clock()?;
            // The arm may have moved while its clock was watched: start from where it is now.
            from = self.fresh_pose(t0)?;
        }
        // A 6-D pose's angles (entries 3..6) approach their start on the nearer branch: a yaw
        // of 3.1 rad goes to −3.1 rad by 0.08 rad, not by a turn the other way.
        let mut goal = [0.0; 6];
        goal[..o].copy_from_slice(&start[..o]);
        if o == 6 {
            for i in 3..6 {
                goal[i] = crate::insertion::pose::nearest_branch(start[i], from[i]);
            }
        }
        let start = &goal[..o];
        let norm = |r: std::ops::Range<usize>| r.map(|i| (from[i] - start[i]).powi(2)).sum::<f64>().sqrt();
        let seconds = if o == 6 {
            (norm(0..3) / self.cfg.approach_speed_m_s).max(norm(3..6) / self.cfg.approach_speed_rad_s)
        } else {
            norm(0..o) / self.cfg.approach_speed_m_s
        };
        let approach = Duration::from_secs_f64(seconds);
        let t1 = Instant::now();
        let mut target = [0.0; 6];
        while t1.elapsed() < approach {
            let u = t1.elapsed().as_secs_f64() / approach.as_secs_f64();
            for i in 0..o {
                target[i] = from[i] + u * (start[i] - from[i]);
            }
            self.command(&target[..o])?;
            // Once the robot was seen, a stale state or a fault ends the reset at once.
            self.read_state()?;
            if let Some(f) = self.fault() {
                return Err(f);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        self.command(start)?;
        loop {
            let Latest { state, velocity, .. } = self.latest().expect("a state was seen above");
            self.read_state()?;
            if let Some(f) = self.fault() {
                return Err(f);
            }
            let dist = (0..o)
                .map(|i| {
                    let d = state.pose[i] - start[i];
                    let d = if o == 6 && i >= 3 { crate::insertion::pose::nearest_branch(d, 0.0) } else { d };
                    d * d
                })
                .sum::<f64>()
                .sqrt();
            let speed = velocity[..o].iter().map(|v| v * v).sum::<f64>().sqrt();
            if dist <= self.cfg.reset_tolerance_m && speed <= self.cfg.reset_speed_m_s {
                return Ok(());
            }
            if t0.elapsed() >= self.cfg.reset_timeout {
                return Err(AdapterFault::Other(format!(
                    "robot `{}` did not settle at the start pose within {:.1} s ({dist:.4} m away, {speed:.4} m/s)",
                    self.cfg.robot_id,
                    self.cfg.reset_timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn read_state(&mut self) -> Result<RobotState, AdapterFault> {
        let limit_s = self.cfg.staleness.as_secs_f64();
        match self.latest() {
            None => Err(AdapterFault::Stale { age_s: f64::INFINITY, limit_s }),
            Some(l) if l.age > self.cfg.staleness => {
                Err(AdapterFault::Stale { age_s: l.age.as_secs_f64(), limit_s })
            }
            Some(l) => Ok(l.state),
        }
    }

    fn command(&mut self, target: &[f64]) -> Result<(), AdapterFault> {
        let o = self.cfg.output_dim;
        if let Some(i) = target[..o].iter().position(|x| !x.is_finite()) {
            return Err(AdapterFault::Other(format!("non-finite target pose entry {i}")));
        }
        for (w, x) in self.target_words.iter_mut().zip(&target[..o]) {
            *w = x.to_bits();
        }
        self.target_words[REFLEXES_SEEN] = self.reflexes_seen.unwrap_or(0);
        self.shared.target.write(&self.target_words);
        self.publisher_thread.unpark();
        Ok(())
    }

    fn fault(&mut self) -> Option<AdapterFault> {
        let latest = self.latest()?;
        if let Some(force_n) = self.new_reflex(&latest) {
            return Some(AdapterFault::Collision { force_n });
        }
        latest.faulted.then(|| {
            let text = self.shared.fault_text.lock().ok().and_then(|t| t.clone());
            AdapterFault::Other(format!(
                "controller of `{}`: {}",
                self.cfg.robot_id,
                text.unwrap_or_else(|| "fault".into())
            ))
        })
    }
}
