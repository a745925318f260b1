//! The reference robot controller that speaks the `external` interface: a simulated point mass
//! under a Cartesian impedance law, stepped at a fixed rate (1 kHz by default) in its own process
//! (`robot-agent point-mass`).
//!
//! Per tick of length `dt` (s), with target `x_d` (the newest [`TargetPose`]):
//!
//! ```text
//! F = K (x_d − x) − D v          (N; K in N/m, D in N·s/m, per axis)
//! v ← v + dt F / m;   x ← x + dt v     (semi-implicit Euler)
//! ```
//!
//! The defaults `m = 1 kg, K = 2500 N/m, D = 100 N·s/m` are critically damped (`D = 2√(Km)`,
//! natural frequency 50 rad/s, so the mass trails a target moving at `u` by about `u·D/K`). Each
//! tick publishes a [`RobotStateReport`]. A target whose dimension differs from the controller's is
//! refused and raises a fault; so does a target farther than `max_target_jump_m` from the current
//! position (a protective stop: the mass holds where it is and ignores targets until restarted).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::{decode_body, encode, Body, Envelope, Header, KeySpace, RobotStateReport, TargetPose};
use zenoh::Wait;

use crate::net::{zenoh_error, NetError};

/// Parameters of the point mass and its impedance law.
#[derive(Debug, Clone, PartialEq)]
pub struct PointMassConfig {
    pub robot_id: String,
    /// Pose dimension (1..=6).
    pub dims: usize,
    /// Control and publish rate, Hz.
    pub rate_hz: f64,
    pub mass_kg: f64,
    pub stiffness_n_m: f64,
    pub damping_n_s_m: f64,
    /// Initial position (m); also the target until the first `TargetPose`.
    pub start: Vec<f64>,
    /// A target farther than this from the current position is a protective stop (m).
    pub max_target_jump_m: f64,
}

impl PointMassConfig {
    pub fn new(robot_id: impl Into<String>, dims: usize) -> Self {
        Self {
            robot_id: robot_id.into(),
            dims,
            rate_hz: 1000.0,
            mass_kg: 1.0,
            stiffness_n_m: 2500.0,
            damping_n_s_m: 100.0,
            start: vec![0.0; dims],
            max_target_jump_m: 1.0,
        }
    }

    /// Checks the parameters; the error names the bad one.
    pub fn validate(&self) -> Result<(), NetError> {
        let bad = |m: String| Err(NetError::Setting(m));
        if !(1..=6).contains(&self.dims) {
            return bad(format!("dims {} is not in 1..=6", self.dims));
        }
        for (name, v) in [
            ("rate_hz", self.rate_hz),
            ("mass_kg", self.mass_kg),
            ("stiffness_n_m", self.stiffness_n_m),
            ("max_target_jump_m", self.max_target_jump_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} must be a positive number, got {v}"));
            }
        }
        if !(self.damping_n_s_m.is_finite() && self.damping_n_s_m >= 0.0) {
            return bad(format!("damping_n_s_m must be a non-negative number, got {}", self.damping_n_s_m));
        }
        if !(self.start.len() == self.dims && self.start.iter().all(|x| x.is_finite())) {
            return bad(format!("start must have {} finite entries, got {:?}", self.dims, self.start));
        }
        Ok(())
    }
}

/// The simulated point mass (state and one integration step).
#[derive(Debug, Clone, PartialEq)]
pub struct PointMass {
    pub x: Vec<f64>,
    pub v: Vec<f64>,
    pub target: Vec<f64>,
    pub fault: Option<String>,
    pub time_s: f64,
    pub last_target_seq: u64,
}

impl PointMass {
    pub fn new(cfg: &PointMassConfig) -> Self {
        Self {
            x: cfg.start.clone(),
            v: vec![0.0; cfg.dims],
            target: cfg.start.clone(),
            fault: None,
            time_s: 0.0,
            last_target_seq: 0,
        }
    }

    /// Takes a target, or raises a fault (and holds) when it is unsafe.
    pub fn set_target(&mut self, cfg: &PointMassConfig, t: &TargetPose) {
        if self.fault.is_some() || t.seq <= self.last_target_seq {
            return;
        }
        if t.pose.len() != cfg.dims {
            self.hold(format!("target with {} entries; this controller has {}", t.pose.len(), cfg.dims));
            return;
        }
        let jump = t.pose.iter().zip(&self.x).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
        if jump > cfg.max_target_jump_m {
            self.hold(format!(
                "protective stop: target {jump:.3} m away (limit {:.3} m)",
                cfg.max_target_jump_m
            ));
            return;
        }
        self.target.clone_from(&t.pose);
        self.last_target_seq = t.seq;
    }

    fn hold(&mut self, why: String) {
        tracing::error!("{why}; holding position");
        self.target.clone_from(&self.x);
        self.v.fill(0.0);
        self.fault = Some(why);
    }

    /// One semi-implicit Euler step of `dt` seconds under the impedance law.
    pub fn step(&mut self, cfg: &PointMassConfig, dt: f64) {
        for i in 0..cfg.dims {
            let f = cfg.stiffness_n_m * (self.target[i] - self.x[i]) - cfg.damping_n_s_m * self.v[i];
            self.v[i] += dt * f / cfg.mass_kg;
            self.x[i] += dt * self.v[i];
        }
        self.time_s += dt;
    }

    pub fn report(&self, robot_id: &str) -> RobotStateReport {
        RobotStateReport {
            robot_id: robot_id.to_owned(),
            pose: self.x.clone(),
            velocity: self.v.clone(),
            wrench: None,
            controller_time_s: self.time_s,
            last_target_seq: self.last_target_seq,
            fault: self.fault.clone(),
            // A point mass in free space never collides.
            reflexes: 0,
            reflex_force_n: 0.0,
        }
    }
}

/// A controller's side of `<prefix>/robot/<id>/target`: the newest valid [`TargetPose`] for this
/// robot (a lower `seq` than one already held is dropped), taken once per control tick.
pub struct TargetInbox {
    newest: Arc<Mutex<Option<TargetPose>>>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl TargetInbox {
    /// Subscribes on `session`; targets for another robot id are ignored, undecodable or invalid
    /// ones logged and dropped.
    pub fn subscribe(session: &zenoh::Session, keys: &KeySpace, robot_id: &str) -> Result<Self, NetError> {
        let newest: Arc<Mutex<Option<TargetPose>>> = Arc::default();
        let (slot, robot) = (newest.clone(), robot_id.to_owned());
        let subscriber = session
            .declare_subscriber(keys.robot_target(robot_id)?)
            .callback(move |s| match decode_body(&s.payload().to_bytes(), "TargetPose") {
                Ok(Envelope { body: Body::TargetPose(t), .. }) if t.robot_id == robot => {
                    if let Ok(mut l) = slot.lock() {
                        if l.as_ref().is_none_or(|old| t.seq > old.seq) {
                            *l = Some(t);
                        }
                    }
                }
                Ok(_) => {}
                Err(e) => tracing::warn!("rejected target pose: {e}"),
            })
            .wait()
            .map_err(zenoh_error("declaring the target subscriber"))?;
        Ok(Self { newest, _subscriber: subscriber })
    }

    /// The newest target since the last call, if one came.
    pub fn take(&self) -> Option<TargetPose> {
        self.newest.lock().ok().and_then(|mut l| l.take())
    }
}

/// Runs the controller on `session` until `stop` is set: subscribe to targets, step and publish
/// at `cfg.rate_hz`. Returns the number of ticks run.
pub fn run_point_mass(
    session: &zenoh::Session,
    keys: &KeySpace,
    cfg: &PointMassConfig,
    stop: &AtomicBool,
) -> Result<u64, NetError> {
    cfg.validate()?;
    let targets = TargetInbox::subscribe(session, keys, &cfg.robot_id)?;
    let publisher = session
        .declare_publisher(keys.robot_state(&cfg.robot_id)?)
        .wait()
        .map_err(zenoh_error("declaring the robot-state publisher"))?;
    let mut mass = PointMass::new(cfg);
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz);
    let dt = period.as_secs_f64();
    let mut next = Instant::now();
    let mut ticks = 0u64;
    while !stop.load(Ordering::Relaxed) {
        if let Some(t) = targets.take() {
            mass.set_target(cfg, &t);
        }
        mass.step(cfg, dt);
        ticks += 1;
        let bytes = encode(&Envelope::new(
            Header::new(cfg.robot_id.clone(), ticks),
            Body::RobotStateReport(mass.report(&cfg.robot_id)),
        ))?;
        publisher.put(bytes).wait().map_err(zenoh_error("putting a robot state"))?;
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    Ok(ticks)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn target(seq: u64, pose: Vec<f64>) -> TargetPose {
        TargetPose { robot_id: "r".into(), seq, pose, reflexes_seen: 0 }
    }

    #[test]
    fn the_mass_settles_on_a_step_target_critically_damped() {
        let cfg = PointMassConfig::new("r", 2);
        let mut m = PointMass::new(&cfg);
        m.set_target(&cfg, &target(1, vec![0.1, -0.05]));
        let mut max_x = 0.0f64;
        for _ in 0..1000 {
            m.step(&cfg, 1e-3);
            max_x = max_x.max(m.x[0]);
        }
        // Critical damping: x(t) = x_d (1 − (1 + ωt) e^{−ωt}), ω = 50 rad/s; at t = 1 s ≈ x_d.
        assert!((m.x[0] - 0.1).abs() < 1e-6 && (m.x[1] + 0.05).abs() < 1e-6, "{:?}", m.x);
        // No overshoot beyond the discretisation's.
        assert!(max_x <= 0.1 * (1.0 + 1e-3), "overshoot to {max_x}");
        // The analytic response at t = 0.04 s (ωt = 2): 1 − 3e^{−2} ≈ 0.594.
        let mut m = PointMass::new(&cfg);
        m.set_target(&cfg, &target(1, vec![1.0, 0.0]));
        for _ in 0..40 {
            m.step(&cfg, 1e-3);
        }
        let analytic = 1.0 - 3.0 * (-2.0f64).exp();
        assert!((m.x[0] - analytic).abs() < 0.02, "x(0.04) = {} vs {analytic}", m.x[0]);
    }

    #[test]
    fn old_or_unsafe_targets_are_refused() {
        let mut cfg = PointMassConfig::new("r", 2);
        cfg.max_target_jump_m = 0.5;
        let mut m = PointMass::new(&cfg);
        m.set_target(&cfg, &target(2, vec![0.1, 0.0]));
        m.set_target(&cfg, &target(1, vec![0.2, 0.0]));
        assert_eq!(m.target, vec![0.1, 0.0], "an older target replaced a newer one");
        m.set_target(&cfg, &target(3, vec![0.1, 0.0, 0.0]));
        assert!(m.fault.as_deref().is_some_and(|f| f.contains("3 entries")), "{:?}", m.fault);
        let mut m = PointMass::new(&cfg);
        m.set_target(&cfg, &target(1, vec![0.6, 0.0]));
        assert!(m.fault.as_deref().is_some_and(|f| f.contains("protective stop")), "{:?}", m.fault);
        assert_eq!(m.target, m.x, "a protective stop holds the current position");
        m.set_target(&cfg, &target(2, vec![0.1, 0.0]));
        assert_eq!(m.target, m.x, "targets after a fault must be ignored");
    }

    #[test]
    fn bad_parameters_are_named() {
        let mut cfg = PointMassConfig::new("r", 2);
        cfg.stiffness_n_m = f64::NAN;
        assert!(cfg.validate().unwrap_err().to_string().contains("stiffness_n_m"));
        let mut cfg = PointMassConfig::new("r", 2);
        cfg.start = vec![0.0];
        assert!(cfg.validate().unwrap_err().to_string().contains("start"));
        assert!(PointMassConfig::new("r", 7).validate().unwrap_err().to_string().contains("dims"));
    }
}
