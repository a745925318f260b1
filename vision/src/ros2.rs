//! A camera's calibration from ROS 2: one `sensor_msgs/msg/CameraInfo` read from a topic over
//! rmw_zenoh (`vision ros2-camera-info`), as the camera's driver publishes it beside its images.
//!
//! Mapping: `fx = k[0]`, `fy = k[4]`, `cx = k[2]`, `cy = k[5]` (px), the image size from
//! `width`/`height`, the distortion coefficients `d` as they are for `plumb_bob` (k1 k2 p1 p2 k3)
//! and `rational_polynomial` (k1 k2 p1 p2 k3 k4 k5 k6), OpenCV's own order. The fisheye
//! `equidistant` model and any other are refused by name (the pipeline undistorts with OpenCV's
//! pinhole model), as is a camera matrix with skew, a binned or cropped image (`binning_x/y`,
//! `roi`: the calibration would not describe the full frames) and anything
//! [`PinholeCamera::validate`] refuses.

use std::time::Duration;

use kgrl_ros2::cdr::CameraInfo;
use kgrl_ros2::rmw_zenoh;
use zenoh::Wait;

use crate::calibration::CameraCalibration;
use crate::camera::PinholeCamera;
use crate::VisionError;

/// The calibration a `CameraInfo` gives (see the module docs); `name` is its `frame_id`.
pub fn calibration_from_camera_info(info: &CameraInfo) -> Result<CameraCalibration, VisionError> {
    let bad =
        |why: String| VisionError::Invalid(format!("CameraInfo from `{}`: {why}", info.header.frame_id));
    let expected = match info.distortion_model.as_str() {
        "plumb_bob" => Some(5),
        "rational_polynomial" => Some(8),
        "" if info.d.iter().all(|v| *v == 0.0) => None,
        other => {
            return Err(bad(format!(
                "distortion model `{other}` is not one the pinhole pipeline undistorts (plumb_bob, rational_polynomial)"
            )))
        }
    };
    if let Some(n) = expected {
        if info.d.len() != n {
            return Err(bad(format!("{} has {n} coefficients, got {}", info.distortion_model, info.d.len())));
        }
    }
    let k = info.k;
    if k[1] != 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
        return Err(bad(format!("camera matrix {k:?} is not [fx 0 cx; 0 fy cy; 0 0 1]")));
    }
    if info.binning_x > 1 || info.binning_y > 1 || info.roi[2] != 0 || info.roi[3] != 0 {
        return Err(bad(format!(
            "binning {}×{} or region of interest {:?}: the calibration would not describe the full frames",
            info.binning_x, info.binning_y, info.roi
        )));
    }
    let (width, height) = (
        i32::try_from(info.width).map_err(|_| bad(format!("width {}", info.width)))?,
        i32::try_from(info.height).map_err(|_| bad(format!("height {}", info.height)))?,
    );
    let camera = PinholeCamera {
        fx: k[0],
        fy: k[4],
        cx: k[2],
        cy: k[5],
        distortion: if expected.is_some() { info.d.clone() } else { vec![0.0; 5] },
        size: (width, height),
    };
    camera.validate().map_err(|e| bad(e.to_string()))?;
    Ok(CameraCalibration {
        camera,
        robot_from_camera: None,
        name: Some(info.header.frame_id.clone()).filter(|f| !f.is_empty()),
    })
}

/// Waits at most `timeout` for one `CameraInfo` on `topic` (fully qualified) in ROS domain
/// `domain_id` on `session`; a message that does not decode is an error naming it.
pub fn fetch_camera_info(
    session: &zenoh::Session,
    domain_id: u32,
    topic: &str,
    timeout: Duration,
) -> Result<CameraInfo, VisionError> {
    rmw_zenoh::check_name("topic", topic).map_err(|e| VisionError::Invalid(format!("--topic: {e}")))?;
    let key = rmw_zenoh::topic_key(domain_id, topic, &rmw_zenoh::CAMERA_INFO);
    let sub = session
        .declare_subscriber(&key)
        .wait()
        .map_err(|e| VisionError::Network(format!("subscribing {key}: {e}")))?;
    let sample = sub
        .recv_timeout(timeout)
        .map_err(|e| VisionError::Network(format!("waiting for {topic}: {e}")))?
        .ok_or_else(|| {
            VisionError::NoEstimate(format!(
                "no sensor_msgs/msg/CameraInfo on {topic} (domain {domain_id}) within {:.1} s",
                timeout.as_secs_f64()
            ))
        })?;
    CameraInfo::from_cdr(&sample.payload().to_bytes())
        .map_err(|e| VisionError::Invalid(format!("{topic}: a CameraInfo that does not decode: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use kgrl_ros2::cdr::{RosHeader, Time};

    fn info() -> CameraInfo {
        CameraInfo {
            header: RosHeader { stamp: Time { sec: 1, nanosec: 0 }, frame_id: "cam0_optical".into() },
            height: 480,
            width: 640,
            distortion_model: "plumb_bob".into(),
            d: vec![-0.28, 0.07, 0.001, -0.0005, 0.0],
            k: [535.9, 0.0, 342.3, 0.0, 535.9, 235.6, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [535.9, 0.0, 342.3, 0.0, 0.0, 535.9, 235.6, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: [0; 4],
            do_rectify: false,
        }
    }

    #[test]
    fn a_camera_info_becomes_the_pinhole_calibration_and_bad_ones_are_named() {
        let c = calibration_from_camera_info(&info()).unwrap();
        assert_eq!((c.camera.fx, c.camera.fy, c.camera.cx, c.camera.cy), (535.9, 535.9, 342.3, 235.6));
        assert_eq!(c.camera.distortion, info().d);
        assert_eq!(c.camera.size, (640, 480));
        assert_eq!(c.name.as_deref(), Some("cam0_optical"));
        let err = |f: &dyn Fn(&mut CameraInfo)| {
            let mut i = info();
            f(&mut i);
            calibration_from_camera_info(&i).unwrap_err().to_string()
        };
        assert!(
            err(&|i| i.distortion_model = "equidistant".into()).contains("distortion model `equidistant`")
        );
        assert!(err(&|i| i.d.pop().map(|_| ()).unwrap_or(())).contains("plumb_bob has 5 coefficients, got 4"));
        assert!(err(&|i| i.k[1] = 0.5).contains("is not [fx 0 cx"));
        assert!(err(&|i| i.binning_x = 2).contains("binning 2×0"));
        assert!(err(&|i| i.k[0] = 0.0).contains("cam0_optical"));
        assert!(err(&|i| i.width = 0).contains("cam0_optical"));
    }
}
