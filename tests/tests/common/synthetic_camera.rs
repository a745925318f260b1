//! A vision host on a synthetic camera, for the end-to-end tests that run `vision`: the analysis
//! camera's calibration file and the `[[camera]]` block of its `vision.toml`.

use std::path::Path;

use kgrl_vision::analysis::{analysis_camera, analysis_robot_from_camera};
use kgrl_vision::calibration::{save_opencv, CameraCalibration};

/// Writes `dir/cam.yaml` (the analysis camera, with its robot-from-camera transform) and returns
/// the `vision.toml` block of camera `cam0` at `rate_hz` seeing the pi board `board` at
/// `position` (robot frame, m), turned `yaw_deg` about z.
pub fn cam0_seeing_the_board(dir: &Path, rate_hz: f64, position: [f64; 3], yaw_deg: f64) -> String {
    let calib = CameraCalibration {
        camera: analysis_camera(),
        robot_from_camera: Some(analysis_robot_from_camera()),
        name: Some("cam0".into()),
    };
    save_opencv(&dir.join("cam.yaml"), &calib).unwrap();
    format!(
        "[[camera]]\nid = \"cam0\"\ncalibration = \"cam.yaml\"\nrate_hz = {rate_hz:?}\n\
         source = {{ kind = \"synthetic\", model = \"pi_board\", position = [{:?}, {:?}, {:?}], rpy_deg = [0, 0, {yaw_deg:?}], seed = 3 }}\n\
         [[camera.object]]\nid = \"board\"\n",
        position[0], position[1], position[2]
    )
}
