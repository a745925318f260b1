//! The insertion simulator: an end effector holding the plug, driven by a Cartesian impedance
//! controller integrated at 1 kHz toward the commanded pose, in contact with the port
//! ([`super::contact`]), with a noisy force–torque sensor at the centre of compliance (the plug
//! tip).
//!
//! Per controller tick of `dt = 1/control_hz` (port frame; `K`, `D` diagonal per axis):
//!
//! ```text
//! F = K_t (x_d − x) − D_t v + F_c          τ = K_r log(R_d Rᵀ) − D_r ω + τ_c
//! v ← v + dt F / m,   x ← x + dt v          ω ← ω + dt τ / I,   R ← exp(dt ω) R
//! ```
//!
//! with `D = 2 ζ √(K m)` (`ζ` = damping ratio) and `(F_c, τ_c)` the contact wrench about the tip.
//! The agent commands at its own, lower rate: [`InsertionSim::advance`] runs as many ticks as one
//! agent period holds. A contact force above `collision_force_n` during a period is a collision
//! (reported by [`HardwareAdapter::fault`]); the plug is seated when its tip is within
//! `seated_tolerance` of the pocket's bottom.
//!
//! As a [`HardwareAdapter`] the simulator speaks world poses `[x y z a_z a_y a_x]` (m, rad) like a
//! real robot's controller would: the port sits at `port_pose` in the world. The sensor's wrench
//! `[f_x f_y f_z τ_x τ_y τ_z]` (N, N·m) is expressed in the plug (tool) frame.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::contact::{ContactParams, ContactWrench, PlugContact, PortGeometry};
use super::pose::{isometry, pose6, rotation_error};
use crate::task::{AdapterFault, Capabilities, HardwareAdapter, RobotState};

/// The Cartesian impedance controller and the apparent inertia it drives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImpedanceParams {
    /// Translational stiffness per port axis (N/m).
    pub translational: [f64; 3],
    /// Rotational stiffness per port axis (N·m/rad).
    pub rotational: [f64; 3],
    /// Damping ratio ζ of every axis.
    pub damping_ratio: f64,
    /// Apparent mass (kg).
    pub mass: f64,
    /// Apparent rotational inertia (kg·m², isotropic).
    pub inertia: f64,
}

impl Default for ImpedanceParams {
    fn default() -> Self {
        // Lateral 1500 N/m, softer along the insertion axis (1000 N/m), 50 N·m/rad: values of a
        // torque-controlled arm's insertion skill.
        Self {
            translational: [1500.0, 1500.0, 1000.0],
            rotational: [50.0, 50.0, 50.0],
            damping_ratio: 1.0,
            mass: 2.0,
            inertia: 0.002,
        }
    }
}

/// Everything about the simulated insertion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InsertionParams {
    pub geometry: PortGeometry,
    pub contact: ContactParams,
    pub impedance: ImpedanceParams,
    /// Controller (integration) rate, Hz.
    pub control_hz: f64,
    /// Agent rate, Hz: one [`HardwareAdapter::command`] advances `control_hz / agent_hz` ticks.
    pub agent_hz: f64,
    /// A contact force above this (N) is a collision.
    pub collision_force_n: f64,
    /// Seated: the tip within this of the pocket's bottom (m).
    pub seated_tolerance: f64,
    /// Standard deviation of the sensor's force noise (N) and torque noise (N·m).
    pub force_noise_n: f64,
    pub torque_noise_nm: f64,
    /// The port's pose in the world (the true target frame).
    pub port: Isometry3<f64>,
}

impl Default for InsertionParams {
    fn default() -> Self {
        Self {
            geometry: PortGeometry::default(),
            contact: ContactParams::default(),
            impedance: ImpedanceParams::default(),
            control_hz: 1000.0,
            agent_hz: 20.0,
            collision_force_n: 40.0,
            seated_tolerance: 0.5e-3,
            force_noise_n: 0.05,
            torque_noise_nm: 0.002,
            port: super::task::thesis_target(),
        }
    }
}

/// An insertion simulator parameter [`InsertionParams::validate`] refuses, by name.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InsertionParamError {
    #[error("{name} must be a positive number, got {value}")]
    NotPositive { name: &'static str, value: f64 },
    #[error("{name} must be a non-negative number, got {value}")]
    Negative { name: &'static str, value: f64 },
    #[error("{name} must be positive per axis, got {values:?}")]
    NotPositivePerAxis { name: &'static str, values: [f64; 3] },
    #[error("control_hz {control_hz} is below agent_hz {agent_hz}")]
    ControlSlowerThanAgent { control_hz: f64, agent_hz: f64 },
    #[error("the port pose has a non-finite entry: {0}")]
    NonFinitePort(String),
}

impl InsertionParams {
    /// Checks every parameter; the error names the bad one.
    pub fn validate(&self) -> Result<(), InsertionParamError> {
        let positive = [
            ("control_hz", self.control_hz),
            ("agent_hz", self.agent_hz),
            ("collision_force_n", self.collision_force_n),
            ("seated_tolerance", self.seated_tolerance),
            ("mass", self.impedance.mass),
            ("inertia", self.impedance.inertia),
            ("plug_half_x", self.geometry.plug_half_x),
            ("plug_half_y", self.geometry.plug_half_y),
            ("clearance", self.geometry.clearance),
            ("chamfer", self.geometry.chamfer),
            ("seat_depth", self.geometry.seat_depth),
            ("face_stiffness", self.contact.face_stiffness),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(InsertionParamError::NotPositive { name, value: v });
            }
        }
        let non_negative = [
            ("damping_ratio", self.impedance.damping_ratio),
            ("friction", self.contact.friction),
            ("contact damping", self.contact.damping),
            ("force_noise_n", self.force_noise_n),
            ("torque_noise_nm", self.torque_noise_nm),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(InsertionParamError::Negative { name, value: v });
            }
        }
        for (name, k) in [
            ("translational stiffness", self.impedance.translational),
            ("rotational stiffness", self.impedance.rotational),
        ] {
            if !k.iter().all(|v| v.is_finite() && *v > 0.0) {
                return Err(InsertionParamError::NotPositivePerAxis { name, values: k });
            }
        }
        if self.control_hz < self.agent_hz {
            return Err(InsertionParamError::ControlSlowerThanAgent {
                control_hz: self.control_hz,
                agent_hz: self.agent_hz,
            });
        }
        if !(self.port.translation.vector.iter().chain(self.port.rotation.coords.iter()))
            .all(|v| v.is_finite())
        {
            return Err(InsertionParamError::NonFinitePort(self.port.to_string()));
        }
        Ok(())
    }
}

/// The simulated arm with its plug, and the port.
#[derive(Debug, Clone)]
pub struct InsertionSim {
    pub params: InsertionParams,
    contact: PlugContact,
    port: Isometry3<f64>,
    // State of the plug tip in the port frame.
    x: Vector3<f64>,
    v: Vector3<f64>,
    q: UnitQuaternion<f64>,
    w: Vector3<f64>,
    target: Isometry3<f64>,
    last: ContactWrench,
    peak_force: f64,
    collided: Option<f64>,
    ticks: u64,
    noise: ChaCha8Rng,
}

impl InsertionSim {
    /// A simulator at rest with the plug 5 cm above the port; `seed` fixes the sensor noise.
    pub fn new(params: InsertionParams, seed: u64) -> Result<Self, InsertionParamError> {
        params.validate()?;
        let start = Isometry3::translation(0.0, 0.0, params.geometry.seat_depth + 0.05);
        let mut sim = Self {
            params,
            contact: PlugContact::new(params.geometry, params.contact),
            port: params.port,
            x: Vector3::zeros(),
            v: Vector3::zeros(),
            q: UnitQuaternion::identity(),
            w: Vector3::zeros(),
            target: start,
            last: ContactWrench::default(),
            peak_force: 0.0,
            collided: None,
            ticks: 0,
            noise: ChaCha8Rng::seed_from_u64(seed),
        };
        sim.reset_in_port(&start);
        Ok(sim)
    }

    /// The port's pose in the world.
    pub fn port(&self) -> &Isometry3<f64> {
        &self.port
    }

    /// Puts the plug at rest at `pose` (port frame) and commands it to stay there.
    pub fn reset_in_port(&mut self, pose: &Isometry3<f64>) {
        self.x = pose.translation.vector;
        self.q = pose.rotation;
        self.v = Vector3::zeros();
        self.w = Vector3::zeros();
        self.target = *pose;
        self.contact.reset();
        self.last = ContactWrench::default();
        self.peak_force = 0.0;
        self.collided = None;
    }

    /// Commands the target pose (port frame) the impedance law pulls toward.
    pub fn set_target_in_port(&mut self, target: &Isometry3<f64>) {
        self.target = *target;
    }

    /// The plug tip's pose in the port frame.
    pub fn pose_in_port(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.x), self.q)
    }

    /// The contact wrench of the last tick (port frame, about the tip), noise-free.
    pub fn contact_wrench(&self) -> ContactWrench {
        self.last
    }

    /// The largest contact force (N) since the last [`InsertionSim::advance`] began.
    pub fn peak_force(&self) -> f64 {
        self.peak_force
    }

    /// The plug tip is within the seated tolerance of the pocket's bottom, inside the pocket.
    pub fn seated(&self) -> bool {
        let g = &self.params.geometry;
        let (wx, wy) = g.pocket_half_widths(0.0);
        self.x.z <= self.params.seated_tolerance
            && self.x.x.abs() + g.plug_half_x <= wx + 1e-4
            && self.x.y.abs() + g.plug_half_y <= wy + 1e-4
    }

    /// Controller ticks run so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// One controller tick.
    fn tick(&mut self) {
        let p = &self.params.impedance;
        let dt = 1.0 / self.params.control_hz;
        let pose = self.pose_in_port();
        let c = self.contact.wrench(&pose, &self.v, &self.w);
        let e = self.target.translation.vector - self.x;
        let er = rotation_error(&self.target.rotation, &self.q);
        let mut f = c.force;
        let mut tau = c.torque;
        for i in 0..3 {
            let (kt, kr) = (p.translational[i], p.rotational[i]);
            f[i] += kt * e[i] - 2.0 * p.damping_ratio * (kt * p.mass).sqrt() * self.v[i];
            tau[i] += kr * er[i] - 2.0 * p.damping_ratio * (kr * p.inertia).sqrt() * self.w[i];
        }
        self.v += f * (dt / p.mass);
        self.x += self.v * dt;
        self.w += tau * (dt / p.inertia);
        self.q = UnitQuaternion::from_scaled_axis(self.w * dt) * self.q;
        let fc = c.force.norm();
        self.peak_force = self.peak_force.max(fc);
        if fc > self.params.collision_force_n && self.collided.is_none() {
            self.collided = Some(fc);
        }
        self.last = c;
        self.ticks += 1;
    }

    /// Runs the controller for `seconds` of simulated time (whole ticks, at least one).
    pub fn advance(&mut self, seconds: f64) {
        self.peak_force = 0.0;
        let n = (seconds * self.params.control_hz).round().max(1.0) as usize;
        for _ in 0..n {
            self.tick();
        }
    }

    /// The sensor's reading: the contact wrench at the tip in the plug frame, plus noise.
    pub fn measured_wrench(&mut self) -> [f64; 6] {
        let inv = self.q.inverse();
        let f = inv * self.last.force;
        let t = inv * self.last.torque;
        let nf = Normal::new(0.0, self.params.force_noise_n.max(1e-300)).expect("finite σ");
        let nt = Normal::new(0.0, self.params.torque_noise_nm.max(1e-300)).expect("finite σ");
        let mut out = [0.0; 6];
        for i in 0..3 {
            out[i] = f[i] + if self.params.force_noise_n > 0.0 { nf.sample(&mut self.noise) } else { 0.0 };
            out[i + 3] =
                t[i] + if self.params.torque_noise_nm > 0.0 { nt.sample(&mut self.noise) } else { 0.0 };
        }
        out
    }
}

impl HardwareAdapter for InsertionSim {
    fn capabilities(&self) -> Capabilities {
        Capabilities { output_dim: 6, has_wrench: true }
    }

    fn reset(&mut self, start: &[f64]) -> Result<(), AdapterFault> {
        if start.len() < 6 || !start[..6].iter().all(|v| v.is_finite()) {
            return Err(AdapterFault::Other(format!(
                "insertion reset: start pose must be 6 finite numbers, got {start:?}"
            )));
        }
        let local = self.port.inverse() * isometry(start);
        self.reset_in_port(&local);
        Ok(())
    }

    fn read_state(&mut self) -> Result<RobotState, AdapterFault> {
        let world = self.port * self.pose_in_port();
        Ok(RobotState {
            pose: pose6(&world),
            wrench: self.measured_wrench(),
            time_s: self.ticks as f64 / self.params.control_hz,
        })
    }

    fn command(&mut self, target: &[f64]) -> Result<(), AdapterFault> {
        if target.len() < 6 || !target[..6].iter().all(|v| v.is_finite()) {
            return Err(AdapterFault::Other(format!(
                "insertion command: target must be 6 finite numbers, got {target:?}"
            )));
        }
        let local = self.port.inverse() * isometry(target);
        self.set_target_in_port(&local);
        self.advance(1.0 / self.params.agent_hz);
        Ok(())
    }

    fn fault(&mut self) -> Option<AdapterFault> {
        self.collided.take().map(|force_n| AdapterFault::Collision { force_n })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quiet() -> InsertionParams {
        InsertionParams { force_noise_n: 0.0, torque_noise_nm: 0.0, ..Default::default() }
    }

    /// Moves the target from 3 cm above the port straight down to `z_end` at 1 cm/s (port frame,
    /// lateral offset `(dx, dy)`), then holds for a second; returns the sim.
    fn press(dx: f64, dy: f64, z_end: f64) -> (InsertionSim, f64) {
        let mut sim = InsertionSim::new(quiet(), 0).unwrap();
        let z0 = sim.params.geometry.seat_depth + 0.03;
        sim.reset_in_port(&Isometry3::translation(dx, dy, z0));
        let mut peak = 0.0f64;
        let steps = ((z0 - z_end) / 0.0005).ceil() as usize;
        for k in 1..=steps + 20 {
            let z = (z0 - 0.0005 * k as f64).max(z_end);
            sim.set_target_in_port(&Isometry3::translation(dx, dy, z));
            sim.advance(0.05);
            peak = peak.max(sim.peak_force());
        }
        (sim, peak)
    }

    #[test]
    fn perfect_alignment_seats_the_plug_with_low_force() {
        let (sim, peak) = press(0.0, 0.0, 0.0);
        assert!(sim.seated(), "tip at {:?}", sim.pose_in_port().translation);
        assert!(peak < 2.0, "peak contact force {peak} N");
    }

    #[test]
    fn offsets_inside_the_chamfer_are_guided_in_with_a_restoring_force() {
        for (dx, dy) in [(0.0, 0.001), (0.0, -0.001), (0.0008, 0.0), (-0.0006, 0.0006)] {
            let mut sim = InsertionSim::new(quiet(), 0).unwrap();
            let z0 = sim.params.geometry.seat_depth + 0.01;
            sim.reset_in_port(&Isometry3::translation(dx, dy, z0));
            let mut restoring = false;
            for k in 1..=80 {
                let z = (z0 - 0.0005 * k as f64).max(0.0);
                sim.set_target_in_port(&Isometry3::translation(dx, dy, z));
                sim.advance(0.05);
                let f = sim.contact_wrench().force;
                // On the chamfer the lateral force points back to the axis.
                if f.x * dx + f.y * dy < -0.1 * f.z.abs().max(1e-3) * (dx * dx + dy * dy).sqrt() {
                    restoring = true;
                }
            }
            assert!(restoring, "({dx}, {dy}): no restoring lateral force seen");
            assert!(sim.seated(), "({dx}, {dy}): tip at {:?}", sim.pose_in_port().translation);
            assert!(sim.peak_force() < 10.0, "({dx}, {dy}): {} N at the end", sim.peak_force());
        }
    }

    #[test]
    fn offsets_beyond_the_chamfer_jam_on_the_rim_with_a_mainly_axial_force() {
        for dy in [0.002, -0.002, 0.0025] {
            let (sim, _) = press(0.0, dy, 0.0);
            assert!(!sim.seated());
            let tip = sim.pose_in_port().translation.vector;
            let g = sim.params.geometry;
            assert!((tip.z - g.seat_depth).abs() < 1e-3, "stands on the rim: z = {}", tip.z);
            let f = sim.contact_wrench().force;
            assert!(f.z > 5.0, "axial load {f:?}");
            let lateral = f.x.hypot(f.y);
            assert!(lateral < 0.3 * f.z, "mainly axial: {f:?}");
            // The rim carries the plug on the offset's side: the torque's sign says which.
            assert!(sim.contact_wrench().torque.x * dy > 0.0, "{:?}", sim.contact_wrench().torque);
        }
    }

    #[test]
    fn a_hard_push_on_the_rim_is_a_collision() {
        let mut sim = InsertionSim::new(quiet(), 0).unwrap();
        let g = sim.params.geometry;
        sim.reset(&pose6(&(sim.port * Isometry3::translation(0.0, 0.003, g.seat_depth + 0.001)))).unwrap();
        let deep = pose6(&(sim.port * Isometry3::translation(0.0, 0.003, g.seat_depth - 0.06)));
        for _ in 0..20 {
            sim.command(&deep).unwrap();
        }
        match sim.fault() {
            Some(AdapterFault::Collision { force_n }) => assert!(force_n > 40.0),
            other => panic!("expected a collision, got {other:?}"),
        }
        assert!(sim.fault().is_none(), "reported once");
    }

    #[test]
    fn world_poses_round_trip_through_the_port_frame() {
        let mut sim = InsertionSim::new(InsertionParams::default(), 3).unwrap();
        let start = pose6(&(sim.port * Isometry3::translation(0.001, -0.002, 0.05)));
        sim.reset(&start).unwrap();
        let s = sim.read_state().unwrap();
        for (i, (got, want)) in s.pose.iter().zip(&start).enumerate() {
            assert!((got - want).abs() < 1e-12, "{i}");
        }
        assert!(s.wrench.iter().all(|v| v.abs() < 0.05), "free: noise only {:?}", s.wrench);
        assert!(sim.command(&[f64::NAN; 6]).is_err());
        let bad = InsertionParams { agent_hz: -1.0, ..Default::default() };
        assert!(InsertionSim::new(bad, 0).unwrap_err().to_string().contains("agent_hz"));
    }
}
