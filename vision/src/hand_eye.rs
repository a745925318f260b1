//! Hand-eye calibration: where the camera is relative to the robot, from pairs of a robot flange
//! pose and the board's pose seen by the camera (`vision hand-eye`).
//!
//! * **eye-in-hand** (camera on the flange, board fixed in the robot's world): the unknown is
//!   `flange_T_camera = X`, with `base_T_flange_i · X · camera_T_board_i` the same board pose for
//!   every pair (`AX = XB`).
//! * **eye-to-hand** (camera fixed, board on the flange): the unknown is `base_T_camera = X`, with
//!   `flange_T_base_i · X · camera_T_board_i` the same board-on-flange pose for every pair.
//!
//! OpenCV solves it (`calibrateHandEye`, method selectable; eye-to-hand by passing the inverted
//! robot poses, as OpenCV documents). Reported with it: per pair the residual of that "same pose"
//! (mm, degrees) against their mean, and a bootstrap covariance of `X` (pairs resampled with
//! replacement; ROS convention: `X_b = Exp(δθ)·R, t + δt`, m and rad about `X`'s parent axes).
//!
//! A pair set is refused by name when it cannot determine `X`: fewer than 3 pairs, non-finite or
//! non-unit poses, no two motions turning about different axes, or pairs that are not from one
//! rigid setup (the rotation angle of a flange motion and of the camera's view of it must agree:
//! conjugation `A = X B X⁻¹` keeps it).

use std::path::Path;
use std::str::FromStr;

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};
use opencv::calib3d;
use opencv::core::{FileStorage, FileStorage_WRITE, Mat, Vector};
use opencv::prelude::*;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::calibration::ROBOT_T_CAMERA_KEY;
use crate::VisionError;

/// Where the camera sits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HandEyeSetup {
    /// On the flange; gives `flange_T_camera`.
    EyeInHand,
    /// Fixed; gives `base_T_camera` (`robot_T_camera`).
    EyeToHand,
}

impl FromStr for HandEyeSetup {
    type Err = VisionError;
    fn from_str(s: &str) -> Result<Self, VisionError> {
        match s {
            "eye-in-hand" => Ok(Self::EyeInHand),
            "eye-to-hand" => Ok(Self::EyeToHand),
            _ => Err(VisionError::Invalid(format!("--setup `{s}`: expected eye-in-hand or eye-to-hand"))),
        }
    }
}

/// OpenCV's hand-eye methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HandEyeMethod {
    Tsai,
    Park,
    Horaud,
    Andreff,
    Daniilidis,
}

impl FromStr for HandEyeMethod {
    type Err = VisionError;
    fn from_str(s: &str) -> Result<Self, VisionError> {
        Ok(match s {
            "tsai" => Self::Tsai,
            "park" => Self::Park,
            "horaud" => Self::Horaud,
            "andreff" => Self::Andreff,
            "daniilidis" => Self::Daniilidis,
            _ => {
                return Err(VisionError::Invalid(format!(
                    "--method `{s}`: expected tsai, park, horaud, andreff or daniilidis"
                )))
            }
        })
    }
}

impl HandEyeMethod {
    fn opencv(self) -> calib3d::HandEyeCalibrationMethod {
        use calib3d::HandEyeCalibrationMethod as M;
        match self {
            Self::Tsai => M::CALIB_HAND_EYE_TSAI,
            Self::Park => M::CALIB_HAND_EYE_PARK,
            Self::Horaud => M::CALIB_HAND_EYE_HORAUD,
            Self::Andreff => M::CALIB_HAND_EYE_ANDREFF,
            Self::Daniilidis => M::CALIB_HAND_EYE_DANIILIDIS,
        }
    }
}

/// A pose as the pairs file writes it: position (m) and orientation `[x, y, z, w]` (ROS order).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseRecord {
    pub position: [f64; 3],
    pub orientation: [f64; 4],
}

impl PoseRecord {
    pub fn from_isometry(iso: &Isometry3<f64>) -> Self {
        let q = iso.rotation;
        let t = iso.translation.vector;
        Self { position: [t.x, t.y, t.z], orientation: [q.i, q.j, q.k, q.w] }
    }

    /// The isometry; a non-finite entry or a quaternion whose norm is off 1 by more than 1e-3 is
    /// refused (`what` names it).
    pub fn to_isometry(&self, what: &str) -> Result<Isometry3<f64>, VisionError> {
        if self.position.iter().chain(&self.orientation).any(|v| !v.is_finite()) {
            return Err(VisionError::Invalid(format!("{what}: non-finite value")));
        }
        let [x, y, z, w] = self.orientation;
        let n = (x * x + y * y + z * z + w * w).sqrt();
        if (n - 1.0).abs() > 1e-3 {
            return Err(VisionError::Invalid(format!(
                "{what}: orientation is not a unit quaternion (norm {n:.6})"
            )));
        }
        Ok(Isometry3::from_parts(
            Translation3::from(Vector3::from(self.position)),
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
        ))
    }
}

/// One pair: the robot's `base_T_flange` and the camera's `camera_T_board`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandEyePair {
    pub flange: PoseRecord,
    pub board: PoseRecord,
}

/// The pairs file (JSON): `{"pairs": [{"flange": {…}, "board": {…}}, …]}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandEyePairs {
    pub pairs: Vec<HandEyePair>,
}

impl HandEyePairs {
    pub fn load(path: &Path) -> Result<Self, VisionError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| VisionError::Invalid(format!("--pairs {}: {e}", path.display())))?;
        serde_json::from_str(&text)
            .map_err(|e| VisionError::Invalid(format!("--pairs {}: {e}", path.display())))
    }
}

/// What [`calibrate_hand_eye`] gives.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HandEyeCalibration {
    pub setup: HandEyeSetup,
    pub method: HandEyeMethod,
    /// `flange_T_camera` (eye-in-hand) or `base_T_camera` (eye-to-hand).
    pub transform: PoseRecord,
    /// Per pair: distance (mm) and angle (deg) of its board pose (in the base for eye-in-hand, in
    /// the flange for eye-to-hand) from the pairs' mean.
    pub residual_mm: Vec<f64>,
    pub residual_deg: Vec<f64>,
    /// 6×6 bootstrap covariance of `transform`, row-major, ROS order (m², m·rad, rad²).
    pub covariance: Vec<f64>,
    pub bootstrap_samples: usize,
}

impl HandEyeCalibration {
    pub fn isometry(&self) -> Isometry3<f64> {
        self.transform.to_isometry("transform").expect("a solved transform is valid")
    }

    /// Writes the transform as an OpenCV file the vision host reads: `robot_T_camera` for
    /// eye-to-hand (a camera's `extrinsics = "…"`), `flange_T_camera` for eye-in-hand (a 4×4
    /// `!!opencv-matrix`, metres).
    pub fn save(&self, path: &Path) -> Result<(), VisionError> {
        let m: Matrix4<f64> = self.isometry().to_homogeneous();
        let rows: Vec<[f64; 4]> = (0..4).map(|r| [m[(r, 0)], m[(r, 1)], m[(r, 2)], m[(r, 3)]]).collect();
        let mat = Mat::from_slice_2d(&rows)?;
        let mut fs = FileStorage::new(path, FileStorage_WRITE, "")?;
        let key = match self.setup {
            HandEyeSetup::EyeToHand => ROBOT_T_CAMERA_KEY,
            HandEyeSetup::EyeInHand => "flange_T_camera",
        };
        fs.write_mat(key, &mat)?;
        fs.release()?;
        Ok(())
    }
}

fn mat3(r: &Matrix3<f64>) -> Result<Mat, VisionError> {
    Ok(Mat::from_slice_2d(&[
        [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
        [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
        [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
    ])?)
}

/// `AX = XB` through OpenCV for `(robot, camera)` pose lists already arranged for `setup`.
fn solve(
    robot: &[Isometry3<f64>],
    camera: &[Isometry3<f64>],
    method: HandEyeMethod,
) -> Result<Isometry3<f64>, VisionError> {
    let (mut rg, mut tg, mut rc, mut tc) =
        (Vector::<Mat>::new(), Vector::<Mat>::new(), Vector::<Mat>::new(), Vector::<Mat>::new());
    for (a, b) in robot.iter().zip(camera) {
        rg.push(mat3(a.rotation.to_rotation_matrix().matrix())?);
        tg.push(Mat::from_slice(a.translation.vector.as_slice())?.try_clone()?.reshape(1, 3)?.try_clone()?);
        rc.push(mat3(b.rotation.to_rotation_matrix().matrix())?);
        tc.push(Mat::from_slice(b.translation.vector.as_slice())?.try_clone()?.reshape(1, 3)?.try_clone()?);
    }
    let (mut r, mut t) = (Mat::default(), Mat::default());
    calib3d::calibrate_hand_eye(&rg, &tg, &rc, &tc, &mut r, &mut t, method.opencv())?;
    let rot = Matrix3::from_fn(|i, j| *r.at_2d::<f64>(i as i32, j as i32).unwrap_or(&f64::NAN));
    let tr = Vector3::new(*t.at::<f64>(0)?, *t.at::<f64>(1)?, *t.at::<f64>(2)?);
    if rot.iter().chain(tr.iter()).any(|v| !v.is_finite()) {
        return Err(VisionError::Invalid("hand-eye: OpenCV gave a non-finite transform".into()));
    }
    Ok(Isometry3::from_parts(
        Translation3::from(tr),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&rot)),
    ))
}

/// Fewest pairs accepted.
pub const MIN_PAIRS: usize = 3;
/// Largest disagreement (deg) between a flange motion's rotation angle and the camera's.
pub const RIGIDITY_TOLERANCE_DEG: f64 = 2.0;
/// Smallest angle (deg) between two motions' rotation axes for them to count as different.
pub const MIN_AXIS_SPREAD_DEG: f64 = 10.0;

/// Solves the hand-eye problem for `pairs` (see the module docs); `bootstrap` resamplings (0:
/// none) seeded with `seed` give the covariance.
pub fn calibrate_hand_eye(
    pairs: &HandEyePairs,
    setup: HandEyeSetup,
    method: HandEyeMethod,
    bootstrap: usize,
    seed: u64,
) -> Result<HandEyeCalibration, VisionError> {
    let n = pairs.pairs.len();
    if n < MIN_PAIRS {
        return Err(VisionError::Invalid(format!(
            "{n} pairs: hand-eye calibration needs at least {MIN_PAIRS}"
        )));
    }
    let mut flange = Vec::with_capacity(n);
    let mut board = Vec::with_capacity(n);
    for (i, p) in pairs.pairs.iter().enumerate() {
        flange.push(p.flange.to_isometry(&format!("pair {i}: flange"))?);
        board.push(p.board.to_isometry(&format!("pair {i}: board"))?);
    }
    // The robot side as OpenCV wants it: gripper→base for eye-in-hand, base→gripper for
    // eye-to-hand.
    let robot: Vec<Isometry3<f64>> = match setup {
        HandEyeSetup::EyeInHand => flange.clone(),
        HandEyeSetup::EyeToHand => flange.iter().map(|f| f.inverse()).collect(),
    };
    check_rigid_and_rich(&robot, &board)?;
    let x = solve(&robot, &board, method)?;
    // The pose that should be the same for every pair.
    let fixed: Vec<Isometry3<f64>> = robot.iter().zip(&board).map(|(a, b)| a * x * b).collect();
    let mean_t = fixed.iter().map(|f| f.translation.vector).sum::<Vector3<f64>>() / n as f64;
    let mean_r = crate::covariance::mean_rotation(&fixed.iter().map(|f| f.rotation).collect::<Vec<_>>());
    let residual_mm = fixed.iter().map(|f| (f.translation.vector - mean_t).norm() * 1e3).collect();
    let residual_deg = fixed.iter().map(|f| f.rotation.angle_to(&mean_r).to_degrees()).collect();

    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut samples: Vec<Vector6<f64>> = Vec::with_capacity(bootstrap);
    for _ in 0..bootstrap {
        let idx: Vec<usize> = (0..n).map(|_| rng.random_range(0..n)).collect();
        let (a, b): (Vec<_>, Vec<_>) = idx.iter().map(|&i| (robot[i], board[i])).unzip();
        // A resample without two distinct motions cannot determine X: skip it.
        if check_rigid_and_rich(&a, &b).is_err() {
            continue;
        }
        if let Ok(xb) = solve(&a, &b, method) {
            let dt = xb.translation.vector - x.translation.vector;
            let dr = (xb.rotation * x.rotation.inverse()).scaled_axis();
            samples.push(Vector6::new(dt.x, dt.y, dt.z, dr.x, dr.y, dr.z));
        }
    }
    let mut cov = Matrix6::zeros();
    if samples.len() >= 2 {
        let mean = samples.iter().sum::<Vector6<f64>>() / samples.len() as f64;
        for s in &samples {
            cov += (s - mean) * (s - mean).transpose();
        }
        cov /= (samples.len() - 1) as f64;
    }
    Ok(HandEyeCalibration {
        setup,
        method,
        transform: PoseRecord::from_isometry(&x),
        residual_mm,
        residual_deg,
        covariance: crate::covariance::row_major(&crate::covariance::symmetrize(&cov)),
        bootstrap_samples: samples.len(),
    })
}

/// Refuses pairs that are not from one rigid setup or whose motions all turn about one axis.
fn check_rigid_and_rich(robot: &[Isometry3<f64>], camera: &[Isometry3<f64>]) -> Result<(), VisionError> {
    let mut axes: Vec<Vector3<f64>> = Vec::new();
    for i in 0..robot.len() {
        for j in i + 1..robot.len() {
            let a = robot[i].inverse() * robot[j];
            let b = camera[i] * camera[j].inverse();
            let (ta, tb) = (a.rotation.angle().to_degrees(), b.rotation.angle().to_degrees());
            if (ta - tb).abs() > RIGIDITY_TOLERANCE_DEG {
                return Err(VisionError::Invalid(format!(
                    "pairs {i} and {j}: the flange turned {ta:.2}° but the camera saw the board turn {tb:.2}°; \
                     the pairs are not from one rigid setup (a moved board or camera, a wrong --setup, or mixed-up pairs)"
                )));
            }
            if ta > 5.0 {
                if let Some(axis) = a.rotation.axis() {
                    axes.push(axis.into_inner());
                }
            }
        }
    }
    let spread = axes.iter().enumerate().any(|(k, u)| {
        axes[k + 1..].iter().any(|v| u.dot(v).abs().min(1.0).acos().to_degrees() > MIN_AXIS_SPREAD_DEG)
    });
    if !spread {
        return Err(VisionError::Invalid(format!(
            "the {} pairs' motions do not turn about two axes at least {MIN_AXIS_SPREAD_DEG}° apart (each by more than 5°): \
             hand-eye calibration cannot determine the transform; tilt the flange about different axes between poses",
            robot.len()
        )));
    }
    Ok(())
}
