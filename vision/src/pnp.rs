//! Pose from 2-D/3-D correspondences.

use opencv::core::{Mat, Point2d, Point3d, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{calib3d, core};

use crate::VisionError;

/// A camera-frame pose: axis-angle rotation `rvec` (rad) and translation `tvec` (m), mapping
/// model points into the camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    pub rvec: [f64; 3],
    pub tvec: [f64; 3],
}

/// Initial solver of [`solve_pose`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PnpSolver {
    SqPnp,
    EPnp,
}

fn to_mat3(v: [f64; 3]) -> Result<Mat, VisionError> {
    Ok(Mat::from_slice(&v)?.try_clone()?.reshape(1, 3)?.try_clone()?)
}

fn from_mat3(m: &Mat) -> Result<[f64; 3], VisionError> {
    Ok([*m.at::<f64>(0)?, *m.at::<f64>(1)?, *m.at::<f64>(2)?])
}

/// Projects model points (m) with `pose` through `K` and `dist` into pixels.
pub fn project(
    points: &[[f64; 3]],
    pose: &CameraPose,
    k: &Mat,
    dist: &Mat,
) -> Result<Vec<[f64; 2]>, VisionError> {
    let obj: Vector<Point3d> = points.iter().map(|p| Point3d::new(p[0], p[1], p[2])).collect();
    let mut img: Vector<Point2d> = Vector::new();
    let mut jac = Mat::default();
    calib3d::project_points(
        &obj,
        &to_mat3(pose.rvec)?,
        &to_mat3(pose.tvec)?,
        k,
        dist,
        &mut img,
        &mut jac,
        0.0,
    )?;
    Ok(img.iter().map(|p| [p.x, p.y]).collect())
}

/// Solves for the pose (SQPnP or EPnP), then refines it with Levenberg–Marquardt on the
/// reprojection error. Needs at least 4 (SQPnP: 3) correspondences.
pub fn solve_pose(
    model: &[[f64; 3]],
    pixels: &[[f64; 2]],
    k: &Mat,
    dist: &Mat,
    solver: PnpSolver,
) -> Result<CameraPose, VisionError> {
    if model.len() != pixels.len() {
        return Err(VisionError::Invalid(format!(
            "pnp: {} model points but {} pixels",
            model.len(),
            pixels.len()
        )));
    }
    if model.len() < 4 {
        return Err(VisionError::Invalid(format!(
            "pnp: need at least 4 correspondences, got {}",
            model.len()
        )));
    }
    if model.iter().flatten().chain(pixels.iter().flatten()).any(|x| !x.is_finite()) {
        return Err(VisionError::Invalid("pnp: non-finite correspondence".into()));
    }
    let obj: Vector<Point3d> = model.iter().map(|p| Point3d::new(p[0], p[1], p[2])).collect();
    let img: Vector<Point2d> = pixels.iter().map(|p| Point2d::new(p[0], p[1])).collect();
    let (mut rvec, mut tvec) = (Mat::default(), Mat::default());
    let flag = match solver {
        PnpSolver::SqPnp => calib3d::SOLVEPNP_SQPNP,
        PnpSolver::EPnp => calib3d::SOLVEPNP_EPNP,
    };
    if !calib3d::solve_pnp(&obj, &img, k, dist, &mut rvec, &mut tvec, false, flag)? {
        return Err(VisionError::Invalid("pnp: solver found no pose".into()));
    }
    let criteria = TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 50, 1e-12)?;
    calib3d::solve_pnp_refine_lm(&obj, &img, k, dist, &mut rvec, &mut tvec, criteria)?;
    Ok(CameraPose { rvec: from_mat3(&rvec)?, tvec: from_mat3(&tvec)? })
}
