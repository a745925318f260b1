//! `robot-agent record --adapter external-insertion --operator scripted`: a scripted person
//! guiding a 6-D arm (the MuJoCo Panda of `sim-arm run`, or a real arm's controller) through
//! `TargetPose`s along the insertion's demonstrated motions, while the recorder samples what the
//! arm measures: its pose and its F/T wrench.
//!
//! The motions are [`kgrl_robot_agent::insertion::demos::world_motions`] around the port (the
//! generator of the committed demonstrations: an approach from 9–12 cm above the port and up to
//! 1.2 cm aside, tilted a few degrees, an alignment above the entry, the insertion to the seat),
//! five per seed. Each is played over `duration` after the arm was brought to its first pose (the
//! agent's reset: a straight line at 0.1 m/s and 0.5 rad/s, then settled; a plug still in the
//! port is first pulled 3 cm out along the port's axis), and its last pose is held for a second. A fault of the arm (a collision reflex, a protective stop, a stale state)
//! ends the demonstration; the caller discards it with the reason.

use std::time::{Duration, Instant};

use kgrl_robot_agent::external::ExternalRobot;
use kgrl_robot_agent::insertion::contact::PortGeometry;
use kgrl_robot_agent::insertion::demos::world_motions;
use kgrl_robot_agent::record::RawDemo;
use kgrl_robot_agent::task::{AdapterFault, HardwareAdapter};

/// How long the last pose of a motion is held (and recorded), s.
const HOLD_S: f64 = 1.0;
/// A tip this close to the port (m) is first pulled out this far along the port's axis.
const LIFT_M: f64 = 0.03;

/// What [`ScriptedArm::play`] hands each fifth sample to: its index, the arm's pose, its wrench.
pub type SamplePublisher<'a> = dyn FnMut(u32, &[f64], Option<[f64; 6]>) + 'a;

/// The scripted demonstrator on an arm.
pub struct ScriptedArm {
    robot: ExternalRobot,
    port: nalgebra::Isometry3<f64>,
    seed: u64,
    motions: Vec<Vec<[f64; 6]>>,
    played: usize,
    duration: Duration,
    period: Duration,
}

impl ScriptedArm {
    /// The demonstrator of arm `robot_id` for the port at `port` (robot base frame): the motions
    /// of `seed`, `seed + 1`, … each played over `duration_s` (s), commanded and sampled at
    /// `rate_hz`.
    pub fn connect(
        session: &zenoh::Session,
        keys: &kgrl_protocol::KeySpace,
        robot_id: &str,
        port: nalgebra::Isometry3<f64>,
        seed: u64,
        duration_s: f64,
        rate_hz: f64,
    ) -> anyhow::Result<Self> {
        let mut cfg = crate::insertion_run::arm_config(robot_id, 1.0);
        cfg.reset_timeout = Duration::from_secs(30);
        let robot = ExternalRobot::connect(session, keys, cfg)?;
        Ok(Self {
            robot,
            port,
            seed,
            motions: Vec::new(),
            played: 0,
            duration: Duration::from_secs_f64(duration_s),
            period: Duration::from_secs_f64(1.0 / rate_hz),
        })
    }

    /// The next motion (world poses), drawing five more from the next seed when needed.
    fn next_motion(&mut self) -> Vec<[f64; 6]> {
        let per_seed = kgrl_robot_agent::insertion::demos::DEMO_COUNT;
        if self.played.is_multiple_of(per_seed) {
            let batch = (self.played / per_seed) as u64;
            self.motions = world_motions(self.seed + batch, &self.port, &PortGeometry::default());
        }
        let m = self.motions[self.played % per_seed].clone();
        self.played += 1;
        m
    }

    /// The arm's state, waiting up to the reset's timeout for its first report (a controller
    /// started a moment ago has not published yet).
    fn first_state(&mut self) -> Result<kgrl_robot_agent::task::RobotState, AdapterFault> {
        let t0 = Instant::now();
        loop {
            match self.robot.read_state() {
                Ok(s) => return Ok(s),
                Err(e) if t0.elapsed() >= Duration::from_secs(30) => return Err(e),
                Err(_) => std::thread::sleep(Duration::from_millis(5)),
            }
        }
    }

    /// Plays the next motion on the arm, appending each sample of the arm's measured pose and
    /// wrench to `raw` (and handing every fifth to `publish` for viewers: sample index, pose,
    /// wrench). `Err`: the arm faulted.
    pub fn play(&mut self, raw: &mut RawDemo, publish: &mut SamplePublisher<'_>) -> Result<(), AdapterFault> {
        let motion = self.next_motion();
        // Out of the pocket first, straight along the port's axis, as a person would pull the
        // plug out: a line from the seat to a tilted start aside would lever it against the walls.
        let here = self.first_state()?.pose;
        let port = self.port.translation.vector;
        let tip = nalgebra::Vector3::new(here[0], here[1], here[2]);
        if (tip - port).norm() < LIFT_M {
            let up = tip + self.port.rotation * nalgebra::Vector3::new(0.0, 0.0, LIFT_M);
            self.robot.reset(&[up.x, up.y, up.z, here[3], here[4], here[5]])?;
        }
        self.robot.reset(&motion[0])?;
        let n = motion.len();
        let total = self.duration.as_secs_f64();
        let t0 = Instant::now();
        let mut next = t0;
        let mut last_t = f64::NEG_INFINITY;
        loop {
            let elapsed = t0.elapsed().as_secs_f64();
            if elapsed > total + HOLD_S {
                return Ok(());
            }
            // Linear between the motion's samples (its angles are unwrapped and small-step).
            let f = (elapsed / total).clamp(0.0, 1.0) * (n - 1) as f64;
            let (i, u) = (f.floor() as usize, f.fract());
            let j = (i + 1).min(n - 1);
            let target: [f64; 6] = std::array::from_fn(|d| motion[i][d] + u * (motion[j][d] - motion[i][d]));
            self.robot.command(&target)?;
            let state = self.robot.read_state()?;
            if let Some(f) = self.robot.fault() {
                return Err(f);
            }
            // Only new reports: the controller publishes faster than this samples, but a
            // repeated sample would be a time that does not increase.
            if state.time_s > last_t {
                last_t = state.time_s;
                raw.push(state.time_s, &state.pose, Some(state.wrench));
                if raw.len().is_multiple_of(5) {
                    publish(raw.len() as u32, &state.pose, Some(state.wrench));
                }
            }
            next += self.period;
            if let Some(d) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
    }
}
