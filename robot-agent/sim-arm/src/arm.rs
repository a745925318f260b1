//! [`PandaArm`]: the MuJoCo model and data of the scene, and what a torque controller reads from
//! them and writes to them.
//!
//! One control tick is `begin_tick` (MuJoCo's `mj_step1`: kinematics, Jacobians and bias forces of
//! the current state) → read [`ArmState`] → `finish_tick(τ)` (`mj_step2`: constraint forces,
//! acceleration-stage sensors, integration). The force-torque reading is from the previous tick's
//! second half (1 ms old), as a real sensor's would be.
//!
//! Units: joint positions rad, velocities rad/s, torques N·m; poses in the world (the robot base)
//! in m; wrenches `[f_x f_y f_z τ_x τ_y τ_z]` in N and N·m.

use mujoco_rs::prelude::*;
use nalgebra::{Isometry3, Matrix3, Rotation3, SMatrix, Translation3, UnitQuaternion, Vector3, Vector6};

use crate::scene::{names, SceneXml};

/// The Panda's usual ready pose (rad, joint 1 to 7): the flange points down in front of the base.
pub const HOME: [f64; 7] = [
    0.0,
    -std::f64::consts::FRAC_PI_4,
    0.0,
    -3.0 * std::f64::consts::FRAC_PI_4,
    0.0,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_4,
];

/// Standard gravity (m/s²), along the world's `−z`.
const G: f64 = 9.81;

/// Why the scene's model could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    #[error("MuJoCo could not load the scene: {0}")]
    Load(String),
    #[error("the scene has no {kind} `{name}`")]
    Missing { kind: &'static str, name: String },
    #[error("joint position {index} = {value} rad is outside the joint's range [{low}, {high}]")]
    JointRange { index: usize, value: f64, low: f64, high: f64 },
}

/// What the controller reads at the start of a tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    /// Simulated time (s).
    pub time_s: f64,
    pub q: [f64; 7],
    pub qd: [f64; 7],
    /// The plug tip's frame in the world.
    pub tip: Isometry3<f64>,
    /// `[v; ω]` of the tip (world, m/s and rad/s) = `J q̇`.
    pub tip_twist: Vector6<f64>,
    /// The tip's Jacobian, rows `[linear; angular]` (world), columns joint 1 to 7.
    pub jacobian: SMatrix<f64, 6, 7>,
    /// Gravity, Coriolis and centrifugal torques `c(q, q̇)` (MuJoCo's `qfrc_bias`).
    pub bias: [f64; 7],
}

/// The scene in MuJoCo (see the module docs).
pub struct PandaArm {
    data: MjData<Box<MjModel>>,
    tip: usize,
    plug: usize,
    force_adr: usize,
    torque_adr: usize,
    qadr: [usize; 7],
    dadr: [usize; 7],
    act: [usize; 7],
    /// `|τ_i|` the actuators take (their `ctrlrange`).
    pub torque_limit: [f64; 7],
    /// `[low, high]` of each joint (rad).
    pub joint_range: [[f64; 2]; 7],
    nv: usize,
    jacp: Vec<f64>,
    jacr: Vec<f64>,
}

fn id(model: &MjModel, kind: MjtObjBase, label: &'static str, name: &str) -> Result<usize, ArmError> {
    model.name_to_id(kind, name).ok_or_else(|| ArmError::Missing { kind: label, name: name.to_string() })
}

fn rotation_of(m: &[f64; 9]) -> UnitQuaternion<f64> {
    // MuJoCo's 3×3 matrices are row-major.
    let r = Matrix3::new(m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r))
}

impl PandaArm {
    /// Compiles the scene and puts the arm in `q0` at rest.
    pub fn new(scene: &SceneXml, q0: &[f64; 7]) -> Result<Self, ArmError> {
        let model = MjModel::from_xml_string(&scene.xml).map_err(|e| ArmError::Load(e.to_string()))?;
        let tip = id(&model, MjtObjBase::mjOBJ_SITE, "site", names::TIP_SITE)?;
        let plug = id(&model, MjtObjBase::mjOBJ_BODY, "body", names::PLUG_BODY)?;
        let force = id(&model, MjtObjBase::mjOBJ_SENSOR, "sensor", names::FORCE_SENSOR)?;
        let torque = id(&model, MjtObjBase::mjOBJ_SENSOR, "sensor", names::TORQUE_SENSOR)?;
        let (force_adr, torque_adr) =
            (model.sensor_adr()[force] as usize, model.sensor_adr()[torque] as usize);
        let mut qadr = [0; 7];
        let mut dadr = [0; 7];
        let mut act = [0; 7];
        let mut torque_limit = [0.0; 7];
        let mut joint_range = [[0.0; 2]; 7];
        for i in 0..7 {
            let j = id(&model, MjtObjBase::mjOBJ_JOINT, "joint", names::JOINTS[i])?;
            qadr[i] = model.jnt_qposadr()[j] as usize;
            dadr[i] = model.jnt_dofadr()[j] as usize;
            joint_range[i] = model.jnt_range()[j];
            act[i] = id(&model, MjtObjBase::mjOBJ_ACTUATOR, "actuator", names::ACTUATORS[i])?;
            let [lo, hi] = model.actuator_ctrlrange()[act[i]];
            torque_limit[i] = lo.abs().min(hi.abs());
        }
        let nv = model.ffi().nv as usize;
        let data = MjData::new(Box::new(model));
        let mut arm = Self {
            data,
            tip,
            plug,
            force_adr,
            torque_adr,
            qadr,
            dadr,
            act,
            torque_limit,
            joint_range,
            nv,
            jacp: vec![0.0; 3 * nv],
            jacr: vec![0.0; 3 * nv],
        };
        arm.reset(q0)?;
        Ok(arm)
    }

    /// Puts the arm at rest in `q` (the gripper open, the simulated clock at 0).
    pub fn reset(&mut self, q: &[f64; 7]) -> Result<(), ArmError> {
        for (index, (&value, [low, high])) in q.iter().zip(self.joint_range).enumerate() {
            if !(value >= low && value <= high) {
                return Err(ArmError::JointRange { index, value, low, high });
            }
        }
        self.data.reset();
        for (&adr, &qi) in self.qadr.iter().zip(q) {
            self.data.qpos_mut()[adr] = qi;
        }
        self.data.forward();
        Ok(())
    }

    /// The compiled model (read-only: what a viewer draws, tests).
    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// The simulation's state (read-only).
    pub fn data(&self) -> &MjData<Box<MjModel>> {
        &self.data
    }

    /// The model's timestep (s).
    pub fn timestep(&self) -> f64 {
        self.data.model().ffi().opt.timestep
    }

    /// The first half of a step (`mj_step1`) and the state the controller acts on.
    pub fn begin_tick(&mut self) -> ArmState {
        self.data.step1();
        self.state()
    }

    /// Applies `tau` (N·m, clamped to the actuators' range by MuJoCo) and integrates one step
    /// (`mj_step2`).
    pub fn finish_tick(&mut self, tau: &[f64; 7]) {
        for (&act, &t) in self.act.iter().zip(tau) {
            self.data.ctrl_mut()[act] = t;
        }
        self.data.step2();
    }

    /// The state of the current kinematics (valid after `begin_tick`, `reset` or `forward`).
    pub fn state(&mut self) -> ArmState {
        // The Jacobian of the tip site (MuJoCo writes 3 × nv row-major blocks).
        // SAFETY: the buffers hold 3·nv numbers each, the model and data are ours and valid.
        unsafe {
            mujoco_rs::mujoco_c::mj_jacSite(
                self.data.model().ffi(),
                self.data.ffi(),
                self.jacp.as_mut_ptr(),
                self.jacr.as_mut_ptr(),
                self.tip as i32,
            );
        }
        let jacobian = SMatrix::<f64, 6, 7>::from_fn(|r, c| {
            let d = self.dadr[c];
            if r < 3 {
                self.jacp[r * self.nv + d]
            } else {
                self.jacr[(r - 3) * self.nv + d]
            }
        });
        let q = std::array::from_fn(|i| self.data.qpos()[self.qadr[i]]);
        let qd: [f64; 7] = std::array::from_fn(|i| self.data.qvel()[self.dadr[i]]);
        let bias = std::array::from_fn(|i| self.data.qfrc_bias()[self.dadr[i]]);
        let p = self.data.site_xpos()[self.tip];
        let tip = Isometry3::from_parts(
            Translation3::new(p[0], p[1], p[2]),
            rotation_of(&self.data.site_xmat()[self.tip]),
        );
        let tip_twist = jacobian * nalgebra::SVector::<f64, 7>::from_column_slice(&qd);
        ArmState { time_s: self.data.ffi().time, q, qd, tip, tip_twist, jacobian, bias }
    }

    /// The contact wrench on the plug about its tip, in the tip frame (N, N·m), from the F/T
    /// sensor between gripper and plug with the plug's own weight taken out (load compensation,
    /// as a real sensor's driver does with the tool's mass and centre of mass).
    ///
    /// MuJoCo's sensors give the force the gripper exerts on the plug, in the tip frame. At rest
    /// it carries the plug's weight; a contact changes it by minus the contact's wrench. So
    /// `contact = −(sensor − support)`, `support` being the wrench that holds the plug's weight
    /// alone: `m g` up at the plug's centre of mass, taken about the tip.
    pub fn contact_wrench(&self) -> [f64; 6] {
        let s = self.data.sensordata();
        let f = Vector3::new(s[self.force_adr], s[self.force_adr + 1], s[self.force_adr + 2]);
        let t = Vector3::new(s[self.torque_adr], s[self.torque_adr + 1], s[self.torque_adr + 2]);
        let m = self.data.model().body_mass()[self.plug];
        let com = Vector3::from(self.data.xipos()[self.plug]);
        let tip = Vector3::from(self.data.site_xpos()[self.tip]);
        let r_inv = rotation_of(&self.data.site_xmat()[self.tip]).inverse();
        let support_f = Vector3::new(0.0, 0.0, m * G);
        let support_t = (com - tip).cross(&support_f);
        let cf = -(f - r_inv * support_f);
        let ct = -(t - r_inv * support_t);
        [cf.x, cf.y, cf.z, ct.x, ct.y, ct.z]
    }
}
