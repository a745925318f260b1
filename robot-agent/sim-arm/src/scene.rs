//! The insertion scene as MJCF: the Franka Emika Panda of the `gym-hil` wheel (MuJoCo Menagerie's
//! model, Apache-2.0) holding an RJ45-like plug, and a port on a fixture in front of it.
//!
//! The Panda's file is used as shipped (`gym_hil/assets/panda.xml`, 7 torque `motor` actuators
//! with ±87 / ±12 N·m, a Robotiq 2F-85 on the flange); [`SceneXml::build`] adds to its text,
//! in memory:
//!
//! * `meshdir` on its `<compiler>` (the meshes stay where the wheel put them) and an `<option>`:
//!   timestep 1 ms, `implicitfast`, elliptic friction cones;
//! * the **plug**, a rigid child body of the gripper's `base` at its `pinch` site (between the
//!   pads): a box of `2 plug_half_x × 2 plug_half_y × plug_length`, its tip `plug_length − grasp`
//!   beyond the pinch, with the site `tip` at the centre of its front face, the `z` axis pointing
//!   back out of the port when seated (the agent's tool frame), and a force and a torque sensor at
//!   that site (the 6-axis F/T: the wrench between gripper and plug, about the tip);
//! * the **port** at [`SceneParams::port`] in the world: a pocket of `2(plug_half + clearance/2)`
//!   per axis and `seat_depth` deep (bottom at the port frame's `z = 0`, face at `z = seat_depth`)
//!   with a 45° entry chamfer `chamfer` wide on all four edges, built of boxes; a floor and lights.
//!
//! Contacts: the plug's and the port's geoms are in collision group 2 (`contype = conaffinity =
//! 2`), so the plug touches only the port (not the gripper's pads around it); the port also has
//! bit 1 of `conaffinity`, so the arm itself colliding with the fixture is a contact too.
//! `solref = 0.005 1` (5 ms time constant, critically damped: the plug sinks a few hundredths of a
//! millimetre under a 10 N load, and an impact is stopped over a few steps rather than in one,
//! whose constraint impulse would read as hundreds of newtons), `friction = 0.3` (plastic on
//! plastic), `condim = 4` (torsional friction too).
//!
//! The file's own names are checked: [`SceneError::Marker`] names the text this depends on when
//! another `gym-hil` release moved it.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, UnitQuaternion, Vector3};

/// The geometry of the plug and the port (m) and the port's pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneParams {
    /// Half-width of the plug along the port's `x` (RJ45: 8 mm → 4 mm).
    pub plug_half_x: f64,
    /// Half-width of the plug along the port's `y` (RJ45: 11.7 mm → 5.85 mm).
    pub plug_half_y: f64,
    /// Length of the plug body.
    pub plug_length: f64,
    /// How far the plug's back end sits behind the gripper's pinch point.
    pub grasp: f64,
    /// The plug's mass (kg).
    pub plug_mass: f64,
    /// Total clearance between plug and pocket per axis (both sides together).
    pub clearance: f64,
    /// Width (= depth, 45°) of the entry chamfer.
    pub chamfer: f64,
    /// Depth of the pocket.
    pub seat_depth: f64,
    /// Half-extent of the fixture block around the pocket.
    pub block_half: f64,
    /// The port frame in the world: its origin at the bottom of the pocket, `z` out of the port.
    pub port: Isometry3<f64>,
}

impl Default for SceneParams {
    fn default() -> Self {
        Self {
            plug_half_x: 0.004,
            plug_half_y: 0.00585,
            // Long enough that the tip stands 4 cm beyond the pinch point, so the gripper's pads
            // stay clear of the fixture with the plug seated 12 mm deep.
            plug_length: 0.045,
            grasp: 0.005,
            plug_mass: 0.02,
            clearance: 0.0004,
            chamfer: 0.0012,
            seat_depth: 0.012,
            block_half: 0.03,
            port: kgrl_robot_agent::insertion::task::panda_target(),
        }
    }
}

/// Why the scene could not be assembled.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error(
        "the Panda model {}: {error} (run `make setup`, or point --assets / KGRL_PANDA_ASSETS at gym_hil/assets of gym-hil 0.1.14)",
        path.display()
    )]
    Read { path: PathBuf, error: std::io::Error },
    #[error("the Panda model {} has no `{marker}` (not gym-hil 0.1.14's panda.xml?)", path.display())]
    Marker { path: PathBuf, marker: &'static str },
    #[error("scene parameter {name} must be a positive number, got {value}")]
    NotPositive { name: &'static str, value: f64 },
    #[error("scene parameter grasp {grasp} must lie in [0, plug_length {length})")]
    Grasp { grasp: f64, length: f64 },
    #[error("the port pose has a non-finite entry: {0}")]
    NonFinitePort(String),
}

/// The MJCF text of the scene and where its meshes are.
#[derive(Debug, Clone)]
pub struct SceneXml {
    pub xml: String,
    pub assets: PathBuf,
}

/// Names in the scene the controller looks up.
pub mod names {
    /// The plug's tip site: the tool frame the controller and the agent speak.
    pub const TIP_SITE: &str = "tip";
    /// The plug body.
    pub const PLUG_BODY: &str = "plug";
    /// The F/T sensors at the tip.
    pub const FORCE_SENSOR: &str = "ft_force";
    pub const TORQUE_SENSOR: &str = "ft_torque";
    /// The port's body (static).
    pub const PORT_BODY: &str = "port";
    /// The arm's joints and actuators, base to flange.
    pub const JOINTS: [&str; 7] = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "joint7"];
    pub const ACTUATORS: [&str; 7] =
        ["actuator1", "actuator2", "actuator3", "actuator4", "actuator5", "actuator6", "actuator7"];
}

const COMPILER: &str = r#"<compiler angle="radian" autolimits="true"/>"#;
const PINCH: &str = r#"<site name="pinch" pos="0 0 0.145"/>"#;
const WORLD_END: &str = "</worldbody>";
const SENSOR_END: &str = "</sensor>";

fn mj_vec(v: &Vector3<f64>) -> String {
    format!("{:.9} {:.9} {:.9}", v.x, v.y, v.z)
}

fn mj_quat(q: &UnitQuaternion<f64>) -> String {
    format!("{:.12} {:.12} {:.12} {:.12}", q.w, q.i, q.j, q.k)
}

/// One box geom of the port, `center` and `half` in the port frame, rotated by `quat` about its
/// centre.
fn port_box(
    out: &mut String,
    name: &str,
    center: [f64; 3],
    half: [f64; 3],
    quat: Option<UnitQuaternion<f64>>,
) {
    let q = quat.map(|q| format!(r#" quat="{}""#, mj_quat(&q))).unwrap_or_default();
    out.push_str(&format!(
        r#"        <geom name="{name}" class="port" type="box" pos="{:.9} {:.9} {:.9}" size="{:.9} {:.9} {:.9}"{q}/>
"#,
        center[0], center[1], center[2], half[0], half[1], half[2]
    ));
}

impl SceneParams {
    /// Checks every parameter; the error names the bad one.
    pub fn validate(&self) -> Result<(), SceneError> {
        for (name, value) in [
            ("plug_half_x", self.plug_half_x),
            ("plug_half_y", self.plug_half_y),
            ("plug_length", self.plug_length),
            ("plug_mass", self.plug_mass),
            ("clearance", self.clearance),
            ("chamfer", self.chamfer),
            ("seat_depth", self.seat_depth),
            ("block_half", self.block_half),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(SceneError::NotPositive { name, value });
            }
        }
        if !(self.grasp >= 0.0 && self.grasp < self.plug_length) {
            return Err(SceneError::Grasp { grasp: self.grasp, length: self.plug_length });
        }
        if !(self.port.translation.vector.iter().chain(self.port.rotation.coords.iter()))
            .all(|v| v.is_finite())
        {
            return Err(SceneError::NonFinitePort(self.port.to_string()));
        }
        Ok(())
    }

    /// Half-widths of the pocket (port `x`, `y`).
    pub fn pocket_half(&self) -> [f64; 2] {
        [self.plug_half_x + 0.5 * self.clearance, self.plug_half_y + 0.5 * self.clearance]
    }

    /// The port and plug as `viz --insertion-scene` reads them (the schema of `robot-agent-tools
    /// insertion geometry`): sizes in m, the pocket's half-widths at its bottom and at its face
    /// (45° chamfer), the reflex's force, the task's success rules and the port's orientation in
    /// the world `[x y z w]`.
    pub fn viewer_json(&self, collision_force_n: f64) -> serde_json::Value {
        let rules = kgrl_robot_agent::insertion::InsertionRules::default();
        let [bx, by] = self.pocket_half();
        let q = self.port.rotation.coords;
        serde_json::json!({
            "plug_half_x": self.plug_half_x,
            "plug_half_y": self.plug_half_y,
            "plug_length": self.plug_length,
            "clearance": self.clearance,
            "chamfer": self.chamfer,
            "seat_depth": self.seat_depth,
            "block_half": self.block_half,
            "pocket_half_bottom": [bx, by],
            "pocket_half_face": [bx + self.chamfer, by + self.chamfer],
            "collision_force_n": collision_force_n,
            "success_depth": rules.success_depth,
            "success_lateral": rules.success_lateral,
            "port_rotation_xyzw": [q.x, q.y, q.z, q.w],
        })
    }

    /// The tip's offset from the pinch site along the gripper's approach axis.
    pub fn tip_beyond_pinch(&self) -> f64 {
        self.plug_length - self.grasp
    }

    /// The port body: the pocket's walls (each in a lower part with its face at the pocket and an
    /// upper part `chamfer` back from it), the chamfer plates and the floor of the pocket.
    fn port_xml(&self) -> String {
        let [ax, ay] = self.pocket_half();
        let (b, d, c) = (self.block_half, self.seat_depth, self.chamfer);
        let low = d - c; // the chamfer's lower edge
        let mut g = String::new();
        // Floor of the pocket and the fixture below it (top face at z = 0).
        port_box(&mut g, "port_floor", [0.0, 0.0, -0.005], [b, b, 0.005], None);
        // A stand from the fixture down to the floor, where the port faces up.
        let up = self.port.rotation * Vector3::z();
        let stand = self.port.translation.vector.z - 0.01;
        if up.z > 0.999 && stand > 1e-3 {
            port_box(&mut g, "port_stand", [0.0, 0.0, -0.01 - stand / 2.0], [0.02, 0.02, stand / 2.0], None);
        }
        // ±x walls span the whole y extent; ±y walls sit between them.
        for s in [1.0, -1.0] {
            let sx = if s > 0.0 { "px" } else { "nx" };
            port_box(
                &mut g,
                &format!("port_wall_{sx}"),
                [s * (ax + b) / 2.0, 0.0, low / 2.0],
                [(b - ax) / 2.0, b, low / 2.0],
                None,
            );
            port_box(
                &mut g,
                &format!("port_lip_{sx}"),
                [s * (ax + c + b) / 2.0, 0.0, low + c / 2.0],
                [(b - ax - c) / 2.0, b, c / 2.0],
                None,
            );
            let sy = if s > 0.0 { "py" } else { "ny" };
            port_box(
                &mut g,
                &format!("port_wall_{sy}"),
                [0.0, s * (ay + b) / 2.0, low / 2.0],
                [ax, (b - ay) / 2.0, low / 2.0],
                None,
            );
            port_box(
                &mut g,
                &format!("port_lip_{sy}"),
                [0.0, s * (ay + c + b) / 2.0, low + c / 2.0],
                [ax + c, (b - ay - c) / 2.0, c / 2.0],
                None,
            );
        }
        // Chamfer plates: a box whose face lies on the 45° plane from (a, d − c) to (a + c, d),
        // its thickness into the wall. Half-length along the plane c/√2 (plus a little, so the
        // plates meet the vertical faces without a gap); rotated ±45° about the edge's axis.
        let h = 0.5 * c; // half-thickness
        let half_len = c * std::f64::consts::FRAC_1_SQRT_2 * 1.02;
        let into = h * std::f64::consts::FRAC_1_SQRT_2; // centre offset into the material, per axis
        for s in [1.0, -1.0] {
            // ±x edges: the plane's normal into the material is (s, 0, −1)/√2; the edge runs along y.
            let center = [s * (ax + c / 2.0 + into), 0.0, low + c / 2.0 - into];
            let rot = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -s * std::f64::consts::FRAC_PI_4);
            let sx = if s > 0.0 { "px" } else { "nx" };
            port_box(&mut g, &format!("port_chamfer_{sx}"), center, [half_len, ay + c, h], Some(rot));
            // ±y edges: normal (0, s, −1)/√2; the edge runs along x.
            let center = [0.0, s * (ay + c / 2.0 + into), low + c / 2.0 - into];
            let rot = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), s * std::f64::consts::FRAC_PI_4);
            let sy = if s > 0.0 { "py" } else { "ny" };
            port_box(&mut g, &format!("port_chamfer_{sy}"), center, [ax + c, half_len, h], Some(rot));
        }
        format!(
            r#"      <body name="{}" pos="{}" quat="{}">
        <site name="port_frame" size="0.002" rgba="0 0.8 0 1" group="4"/>
{g}      </body>
"#,
            names::PORT_BODY,
            mj_vec(&self.port.translation.vector),
            mj_quat(&self.port.rotation)
        )
    }

    /// The plug body, a child of the gripper's `base` at the pinch site.
    fn plug_xml(&self) -> String {
        let (hx, hy, len) = (self.plug_half_x, self.plug_half_y, self.plug_length);
        let tip = self.tip_beyond_pinch();
        let center = tip - len / 2.0;
        // The plug's x/y along the gripper's x/y; the tip site's z points back toward the hand
        // (a half turn about x), so that the seated tip frame is the port frame.
        format!(
            r#"
                            <body name="{plug}" pos="0 0 0.145">
                              <inertial mass="{mass}" pos="0 0 {center:.9}" diaginertia="{ixx:.3e} {iyy:.3e} {izz:.3e}"/>
                              <geom name="plug" class="plug" type="box" pos="0 0 {center:.9}" size="{hx:.9} {hy:.9} {hz:.9}"/>
                              <site name="{tip_site}" pos="0 0 {tip:.9}" quat="0 1 0 0" size="0.002" rgba="1 0 0 1" group="4"/>
                            </body>"#,
            plug = names::PLUG_BODY,
            tip_site = names::TIP_SITE,
            mass = self.plug_mass,
            hz = len / 2.0,
            ixx = self.plug_mass * (hy * hy + len * len / 4.0) / 3.0,
            iyy = self.plug_mass * (hx * hx + len * len / 4.0) / 3.0,
            izz = self.plug_mass * (hx * hx + hy * hy) / 3.0,
        )
    }
}

impl SceneXml {
    /// The scene for `params` around the Panda model in `assets` (the `gym_hil/assets` folder).
    pub fn build(assets: &Path, params: &SceneParams) -> Result<Self, SceneError> {
        params.validate()?;
        let path = assets.join("panda.xml");
        let panda =
            std::fs::read_to_string(&path).map_err(|error| SceneError::Read { path: path.clone(), error })?;
        for marker in [COMPILER, PINCH, WORLD_END, SENSOR_END] {
            if panda.matches(marker).count() != 1 {
                return Err(SceneError::Marker { path, marker });
            }
        }
        let assets_abs = std::fs::canonicalize(assets)
            .map_err(|error| SceneError::Read { path: assets.to_path_buf(), error })?;
        let header = format!(
            r#"<compiler angle="radian" autolimits="true" meshdir="{dir}"/>
    <option timestep="0.001" integrator="implicitfast" cone="elliptic"/>
    <default>
      <default class="plug">
        <geom contype="2" conaffinity="2" condim="4" friction="0.3 0.005 0.0001" solref="0.005 1" rgba="0.9 0.9 0.2 1"/>
      </default>
      <default class="port">
        <geom contype="2" conaffinity="3" condim="4" friction="0.3 0.005 0.0001" solref="0.005 1" rgba="0.3 0.3 0.35 1"/>
      </default>
    </default>"#,
            dir = assets_abs.display()
        );
        let world = format!(
            r#"      <light pos="0 0 3" dir="0 0 -1" diffuse="1 1 1"/>
      <geom name="floor" type="plane" size="2 2 0.01" rgba="0.6 0.6 0.6 1"/>
{}    </worldbody>"#,
            params.port_xml()
        );
        let sensors = format!(
            r#"  <force name="{}" site="{tip}"/>
      <torque name="{}" site="{tip}"/>
    </sensor>"#,
            names::FORCE_SENSOR,
            names::TORQUE_SENSOR,
            tip = names::TIP_SITE
        );
        let xml = panda
            .replacen(COMPILER, &header, 1)
            .replacen(PINCH, &format!("{PINCH}{}", params.plug_xml()), 1)
            .replacen(WORLD_END, &world, 1)
            .replacen(SENSOR_END, &sensors, 1)
            .replacen(r#"<mujoco model="panda">"#, r#"<mujoco model="kgrl-panda-insertion">"#, 1);
        Ok(Self { xml, assets: assets_abs })
    }
}

/// The Panda assets folder: `--assets`, else `KGRL_PANDA_ASSETS` (set by `scripts/env.sh` to the
/// gym-hil wheel's `gym_hil/assets`).
pub fn assets_dir(flag: Option<&Path>) -> Result<PathBuf, SceneError> {
    match flag {
        Some(p) => Ok(p.to_path_buf()),
        None => std::env::var_os("KGRL_PANDA_ASSETS").map(PathBuf::from).ok_or_else(|| SceneError::Read {
            path: PathBuf::from("$KGRL_PANDA_ASSETS"),
            error: std::io::Error::new(std::io::ErrorKind::NotFound, "not set"),
        }),
    }
}
