//! The Panda in MuJoCo under the impedance controller: holding, stepping, the collision reflex,
//! the load-compensated F/T, and the insertion's behaviour in the scene's port (seating with low
//! force, offsets inside the chamfer guided in, offsets beyond it jamming on the rim).
//!
//! Needs the gym-hil wheel's Panda (`KGRL_PANDA_ASSETS`, set by scripts/env.sh after
//! scripts/setup.sh) and MuJoCo's library on `LD_LIBRARY_PATH` (the same).

use kgrl_protocol::TargetPose;
use kgrl_robot_agent::insertion::pose::pose6;
use kgrl_sim_arm::arm::{PandaArm, HOME};
use kgrl_sim_arm::controller::{ArmController, SafetyLimits};
use kgrl_sim_arm::impedance::{CartesianImpedance, ImpedanceGains};
use kgrl_sim_arm::scene::{assets_dir, SceneParams, SceneXml};
use nalgebra::{Isometry3, Translation3, Vector3};

fn controller(gains: ImpedanceGains) -> ArmController {
    let scene =
        SceneXml::build(&assets_dir(None).expect("KGRL_PANDA_ASSETS"), &SceneParams::default()).unwrap();
    let arm = PandaArm::new(&scene, &HOME).unwrap();
    ArmController::new(arm, CartesianImpedance::new(gains, HOME).unwrap(), SafetyLimits::default()).unwrap()
}

struct Driver {
    ctl: ArmController,
    seq: u64,
    acked: u64,
}

impl Driver {
    fn new(gains: ImpedanceGains) -> Self {
        Self { ctl: controller(gains), seq: 0, acked: 0 }
    }

    fn send(&mut self, goal: &Isometry3<f64>) {
        self.seq += 1;
        let t = TargetPose {
            robot_id: "panda".into(),
            seq: self.seq,
            pose: pose6(goal).to_vec(),
            reflexes_seen: self.acked,
        };
        self.ctl.offer(&t);
    }

    /// Ticks for `seconds` holding the current target; returns the peak contact force (N).
    fn hold(&mut self, seconds: f64) -> f64 {
        let n = (seconds / self.ctl.arm.timestep()).round() as usize;
        let mut peak = 0.0f64;
        for _ in 0..n {
            let w = self.ctl.tick();
            peak = peak.max(Vector3::new(w[0], w[1], w[2]).norm());
        }
        peak
    }

    /// Moves the target from the tip's pose to `goal` along a line (slerp for the rotation) at
    /// `speed` m/s (and at most 0.5 rad/s), one target per tick; returns the peak contact force.
    fn move_to(&mut self, goal: &Isometry3<f64>, speed: f64) -> f64 {
        let from = *self.ctl.target();
        let dist = (goal.translation.vector - from.translation.vector).norm();
        let angle = from.rotation.angle_to(&goal.rotation);
        let dt = self.ctl.arm.timestep();
        let n = ((dist / speed).max(angle / 0.5) / dt).ceil().max(1.0) as usize;
        let mut peak = 0.0f64;
        for k in 1..=n {
            let u = k as f64 / n as f64;
            let p = from.translation.vector.lerp(&goal.translation.vector, u);
            let r = from.rotation.slerp(&goal.rotation, u);
            self.send(&Isometry3::from_parts(Translation3::from(p), r));
            let w = self.ctl.tick();
            peak = peak.max(Vector3::new(w[0], w[1], w[2]).norm());
        }
        peak
    }

    fn tip_in_port(&self) -> Isometry3<f64> {
        SceneParams::default().port.inverse() * self.ctl.state().tip
    }
}

fn port_pose(dx: f64, dy: f64, z: f64) -> Isometry3<f64> {
    SceneParams::default().port * Isometry3::translation(dx, dy, z)
}

#[test]
fn gravity_compensation_alone_holds_the_arm_within_a_millimetre_for_five_seconds() {
    // No Cartesian stiffness (and so no Cartesian damping): the bias torques alone carry the arm.
    let gains = ImpedanceGains { translational: [0.0; 3], rotational: [0.0; 3], ..Default::default() };
    let mut d = Driver::new(gains);
    let start = d.ctl.state().tip.translation.vector;
    d.hold(5.0);
    let drift = (d.ctl.state().tip.translation.vector - start).norm();
    assert!(drift < 1e-3, "drifted {:.3} mm", drift * 1e3);
    assert!(d.ctl.fault().is_none(), "{:?}", d.ctl.fault());
}

#[test]
fn the_impedance_hold_keeps_the_tip_and_the_free_wrench_reads_zero() {
    let mut d = Driver::new(ImpedanceGains::default());
    let start = d.ctl.state().tip;
    d.hold(5.0);
    let drift = (d.ctl.state().tip.translation.vector - start.translation.vector).norm();
    assert!(drift < 1e-4, "drifted {:.4} mm", drift * 1e3);
    assert!(d.ctl.state().tip.rotation.angle_to(&start.rotation) < 1e-3);
    // Load compensation: no contact, so the F/T reads (about) nothing though it carries the plug.
    let w = d.ctl.report("panda").wrench.unwrap();
    assert!(w[..3].iter().all(|f| f.abs() < 0.05), "free force {w:?}");
    assert!(w[3..].iter().all(|t| t.abs() < 0.005), "free torque {w:?}");
}

#[test]
fn a_two_centimetre_step_converges_without_overshooting_a_millimetre() {
    let mut d = Driver::new(ImpedanceGains::default());
    let start = d.ctl.state().tip;
    let mut goal = start;
    goal.translation.vector.x += 0.02;
    d.send(&goal);
    let mut overshoot = 0.0f64;
    for _ in 0..1500 {
        d.ctl.tick();
        overshoot = overshoot.max(d.ctl.state().tip.translation.vector.x - goal.translation.vector.x);
    }
    let err = (d.ctl.state().tip.translation.vector - goal.translation.vector).norm();
    assert!(err < 5e-4, "{:.3} mm from the goal after 1.5 s", err * 1e3);
    assert!(overshoot < 1e-3, "overshoot {:.3} mm", overshoot * 1e3);
    assert!(d.ctl.fault().is_none(), "{:?}", d.ctl.fault());
}

#[test]
fn the_plug_seats_in_the_port_with_low_force() {
    let mut d = Driver::new(ImpedanceGains::default());
    let g = SceneParams::default();
    d.move_to(&port_pose(0.0, 0.0, g.seat_depth + 0.02), 0.05);
    d.hold(0.5);
    let peak = d.move_to(&port_pose(0.0, 0.0, -0.001), 0.01).max(d.hold(1.0));
    let tip = d.tip_in_port().translation.vector;
    assert!(tip.z.abs() < 5e-4, "tip {:.2} mm above the bottom", tip.z * 1e3);
    assert!(tip.x.abs() < 5e-4 && tip.y.abs() < 5e-4, "tip {tip:?}");
    assert!(peak < 15.0, "peak contact force {peak:.1} N");
    assert_eq!(d.ctl.reflexes(), 0);
}

#[test]
fn offsets_inside_the_chamfer_are_guided_in() {
    let g = SceneParams::default();
    for (dx, dy) in [(0.0008, 0.0), (0.0, -0.0009)] {
        let mut d = Driver::new(ImpedanceGains::default());
        d.move_to(&port_pose(dx, dy, g.seat_depth + 0.01), 0.05);
        d.hold(0.3);
        d.move_to(&port_pose(dx, dy, -0.001), 0.01);
        d.hold(1.0);
        let tip = d.tip_in_port().translation.vector;
        assert!(tip.z < 2e-3, "({dx}, {dy}): the tip stopped {:.2} mm above the bottom", tip.z * 1e3);
        // The chamfer and the pocket's walls pushed the plug toward the axis.
        assert!(tip.x.hypot(tip.y) < 0.5 * dx.hypot(dy), "({dx}, {dy}): tip {tip:?}");
        assert_eq!(d.ctl.reflexes(), 0, "({dx}, {dy})");
    }
}

#[test]
fn offsets_beyond_the_chamfer_jam_on_the_rim_with_an_axial_force() {
    let g = SceneParams::default();
    let mut d = Driver::new(ImpedanceGains::default());
    let dy = 0.0025;
    d.move_to(&port_pose(0.0, dy, g.seat_depth + 0.01), 0.05);
    d.hold(0.3);
    d.move_to(&port_pose(0.0, dy, g.seat_depth - 0.01), 0.01);
    d.hold(0.5);
    let tip = d.tip_in_port().translation.vector;
    assert!((tip.z - g.seat_depth).abs() < 1.5e-3, "stands on the rim: z = {:.2} mm", tip.z * 1e3);
    let w = d.ctl.report("panda").wrench.unwrap();
    // The tip frame is the port's orientation here: the rim pushes back along +z.
    assert!(w[2] > 5.0, "axial load {w:?}");
    assert!(w[0].hypot(w[1]) < 0.5 * w[2], "mainly axial: {w:?}");
    assert_eq!(d.ctl.reflexes(), 0, "a 1 cm press at 1000 N/m stays under the reflex");
}

#[test]
fn pushing_hard_into_the_fixture_trips_the_reflex_which_holds_until_acknowledged() {
    let g = SceneParams::default();
    // Stiffer along the insertion axis: 4.5 cm into the block's face (within the 5 cm jump
    // limit) asks for about 90 N, far over the 40 N threshold.
    let gains = ImpedanceGains { translational: [1500.0, 1500.0, 2000.0], ..Default::default() };
    let mut d = Driver::new(gains);
    d.move_to(&port_pose(0.0, 0.012, g.seat_depth + 0.005), 0.05);
    d.hold(0.3);
    let peak = d.move_to(&port_pose(0.0, 0.012, g.seat_depth - 0.04), 0.02);
    assert_eq!(d.ctl.reflexes(), 1, "one reflex (peak F/T force {peak:.1} N)");
    let r = d.ctl.report("panda");
    assert!(r.reflex_force_n > 40.0, "{}", r.reflex_force_n);
    assert!(d.ctl.holding());
    // Unacknowledged targets are ignored: the arm stays where it stopped.
    let stopped = d.ctl.state().tip.translation.vector;
    d.send(&port_pose(0.0, 0.012, g.seat_depth + 0.03));
    d.hold(0.5);
    assert!((d.ctl.state().tip.translation.vector - stopped).norm() < 2e-3, "moved while holding");
    // Stopped where it tripped, the spring relaxes: no more force than at the trip.
    assert!(d.hold(0.2) < r.reflex_force_n);
    // Acknowledged: targets are followed again (from where it stands, as the agent's reset does).
    d.acked = 1;
    let here = d.ctl.state().tip;
    d.send(&here);
    assert!(!d.ctl.holding());
    d.move_to(&port_pose(0.0, 0.012, g.seat_depth + 0.03), 0.05);
    d.hold(0.5);
    let z = d.tip_in_port().translation.vector.z;
    assert!((z - (g.seat_depth + 0.03)).abs() < 1e-3, "back up: z = {:.2} mm", z * 1e3);
    assert!(d.ctl.fault().is_none(), "{:?}", d.ctl.fault());
}

#[test]
fn targets_that_jump_or_leave_the_workspace_are_protective_stops() {
    let mut d = Driver::new(ImpedanceGains::default());
    let mut far = d.ctl.state().tip;
    far.translation.vector.z -= 0.2;
    d.send(&far);
    let why = d.ctl.fault().expect("a 20 cm jump is refused").to_string();
    assert!(why.contains("from the tip"), "{why}");
    let mut d = Driver::new(ImpedanceGains::default());
    let t = TargetPose { robot_id: "panda".into(), seq: 1, pose: vec![0.5, 0.0, 0.3], reflexes_seen: 0 };
    d.ctl.offer(&t);
    assert!(d.ctl.fault().unwrap().contains("6-D"), "{:?}", d.ctl.fault());
    // Outside the box (the first check): y = 1 m.
    let mut d = Driver::new(ImpedanceGains::default());
    let mut out = d.ctl.state().tip;
    out.translation.vector.y = 1.0;
    d.send(&out);
    assert!(d.ctl.fault().unwrap().contains("workspace"), "{:?}", d.ctl.fault());
    // A faulted arm holds and ignores every later target.
    let held = d.ctl.state().tip.translation.vector;
    let mut near = d.ctl.state().tip;
    near.translation.vector.x += 0.01;
    d.send(&near);
    d.hold(0.5);
    assert!((d.ctl.state().tip.translation.vector - held).norm() < 1e-3);
}

#[test]
fn scene_parameters_and_assets_are_checked_by_name() {
    let bad = SceneParams { clearance: -1.0, ..Default::default() };
    let e = SceneXml::build(&assets_dir(None).unwrap(), &bad).unwrap_err();
    assert!(e.to_string().contains("clearance"), "{e}");
    let e = SceneXml::build(std::path::Path::new("/nonexistent"), &SceneParams::default()).unwrap_err();
    assert!(e.to_string().contains("/nonexistent/panda.xml") && e.to_string().contains("make setup"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("panda.xml"), "<mujoco/>").unwrap();
    let e = SceneXml::build(dir.path(), &SceneParams::default()).unwrap_err();
    assert!(e.to_string().contains("has no"), "{e}");
}
