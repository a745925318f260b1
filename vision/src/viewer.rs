//! What a camera saw, for viewers: every `image_every`-th frame of a camera the vision host
//! publishes a [`CameraImage`] on `<prefix>/vision/<camera>/image` (`viz` draws it: the image in
//! the camera's frustum, the measured points, the objects' axes and covariances).
//!
//! The image is the pipeline's undistorted grey frame downscaled by `image_scale` (`INTER_AREA`);
//! its camera matrix and the image points are scaled with it (pixel centres: `u' = (u + ½)·s − ½`).

use nalgebra::{Isometry3, Matrix3};
use opencv::core::{Mat, Size};
use opencv::imgproc;
use opencv::prelude::*;

use kgrl_protocol::{CameraImage, ImageDetection};

use crate::covariance::row_major;
use crate::estimator::CameraEstimate;
use crate::geometry::{isometry_from_pose, quaternion_xyzw};
use crate::VisionError;

fn pose7(iso: &Isometry3<f64>) -> [f64; 7] {
    let t = iso.translation.vector;
    let q = quaternion_xyzw(&iso.rotation);
    [t.x, t.y, t.z, q[0], q[1], q[2], q[3]]
}

/// The message for one frame: `undistorted` (8-bit grey, camera matrix `k`, px) scaled by
/// `scale` ∈ (0, 1], the camera at `robot_from_camera` in `frame_id`, and the objects' estimates.
#[allow(clippy::too_many_arguments)]
pub fn camera_image(
    camera_id: &str,
    stamp_ns: u64,
    undistorted: &Mat,
    k: &Matrix3<f64>,
    scale: f64,
    frame_id: &str,
    robot_from_camera: &Isometry3<f64>,
    detections: &[(String, CameraEstimate)],
) -> Result<CameraImage, VisionError> {
    if !(scale > 0.0 && scale <= 1.0) {
        return Err(VisionError::Invalid(format!("image_scale {scale} is not in (0, 1]")));
    }
    if undistorted.typ() != opencv::core::CV_8UC1 {
        return Err(VisionError::Invalid(format!(
            "viewer image: expects 8-bit grey, got type {}",
            undistorted.typ()
        )));
    }
    let (w, h) = (undistorted.cols(), undistorted.rows());
    let size =
        Size::new(((w as f64 * scale).round() as i32).max(1), ((h as f64 * scale).round() as i32).max(1));
    let mut small = Mat::default();
    if size.width == w && size.height == h {
        small = undistorted.try_clone()?;
    } else {
        imgproc::resize(undistorted, &mut small, size, 0.0, 0.0, imgproc::INTER_AREA)?;
    }
    let small = if small.is_continuous() { small } else { small.try_clone()? };
    let (sx, sy) = (size.width as f64 / w as f64, size.height as f64 / h as f64);
    let px = |u: f64, s: f64| (u + 0.5) * s - 0.5;
    let ks = [
        k[(0, 0)] * sx,
        k[(0, 1)] * sx,
        px(k[(0, 2)], sx),
        0.0,
        k[(1, 1)] * sy,
        px(k[(1, 2)], sy),
        0.0,
        0.0,
        1.0,
    ];
    Ok(CameraImage {
        camera_id: camera_id.to_string(),
        stamp_ns,
        width: size.width as u32,
        height: size.height as u32,
        mono8: small.data_bytes()?.to_vec(),
        scale,
        k: ks,
        frame_id: frame_id.to_string(),
        robot_t_camera: pose7(robot_from_camera),
        detections: detections
            .iter()
            .map(|(id, e)| ImageDetection {
                object_id: id.clone(),
                points: e.corners.iter().map(|c| [px(c[0], sx) as f32, px(c[1], sy) as f32]).collect(),
                camera_t_object: pose7(&isometry_from_pose(&e.pose)),
                covariance: row_major(&e.covariance),
            })
            .collect(),
    })
}
