//! [`CameraView`]: what each camera of the vision host saw, under `camera/<camera>/`, placed in
//! the robot's base frame so that the 3-D view and the image line up.
//!
//! | entity | archetype | from `CameraImage` |
//! |---|---|---|
//! | `camera/<camera>` | `Transform3D` (`robot_T_camera`; OpenCV's optical frame, x right, y down, z forward) | per message |
//! | `camera/<camera>/image` | `Pinhole` (its `k` and size) and `Image` (8-bit grey, undistorted, downscaled as the vision host's `image_scale` says) | per message |
//! | `camera/<camera>/image/points/<object>` | `Points2D`: the measured image points (corners) | per detection |
//! | `camera/<camera>/image/axes/<object>` | `LineStrips2D`: the object's x, y, z axes (red, green, blue) projected through `k` | per detection |
//! | `camera/<camera>/objects/<object>` | `Transform3D` (`camera_T_object`), `TransformAxes3D`, and an `Ellipsoids3D` of its position's 2σ covariance | per detection |

use kgrl_protocol::CameraImage;
use rerun::RecordingStream;

/// Length of a detected object's axes, in the image and in 3-D (m).
pub const OBJECT_AXIS_LENGTH_M: f64 = 0.05;

/// Counts of what was logged.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct CameraLogged {
    pub images: u64,
    pub detections: u64,
}

/// The cameras' images in Rerun (see the module docs).
#[derive(Debug, Default)]
pub struct CameraView {
    pub logged: CameraLogged,
}

fn transform(p: &[f64; 7]) -> rerun::Transform3D {
    rerun::Transform3D::from_translation([p[0] as f32, p[1] as f32, p[2] as f32])
        .with_quaternion(rerun::Quaternion::from_xyzw([p[3] as f32, p[4] as f32, p[5] as f32, p[6] as f32]))
}

/// `k · (R p + t)` of an object point `p` (m) with `camera_T_object = (t, q)`, px; `None` behind
/// the camera.
fn project(k: &[f64; 9], pose: &[f64; 7], p: [f64; 3]) -> Option<[f32; 2]> {
    // v' = v + 2w (q × v) + 2 q × (q × v) for the unit quaternion (q, w).
    let (q, w) = ([pose[3], pose[4], pose[5]], pose[6]);
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    };
    let t = cross(q, p).map(|x| 2.0 * x);
    let u = cross(q, t);
    let c: [f64; 3] = std::array::from_fn(|i| p[i] + w * t[i] + u[i] + pose[i]);
    if c[2] <= 1e-6 {
        return None;
    }
    let (u, v) = (k[0] * c[0] / c[2] + k[1] * c[1] / c[2] + k[2], k[4] * c[1] / c[2] + k[5]);
    Some([u as f32, v as f32])
}

impl CameraView {
    pub fn on_image(
        &mut self,
        rec: &RecordingStream,
        m: &CameraImage,
    ) -> Result<(), rerun::RecordingStreamError> {
        let base = format!("camera/{}", m.camera_id);
        let k = m.k;
        // Rerun's projection matrix is column-major.
        let projection = rerun::datatypes::Mat3x3::from([
            [k[0] as f32, k[3] as f32, k[6] as f32],
            [k[1] as f32, k[4] as f32, k[7] as f32],
            [k[2] as f32, k[5] as f32, k[8] as f32],
        ]);
        rec.log(base.as_str(), &transform(&m.robot_t_camera))?;
        // The pinhole on the image entity: what is under it is 2-D (image pixels); the objects'
        // frames and covariances stay 3-D beside it, in the camera frame.
        rec.log(
            format!("{base}/image"),
            &rerun::Pinhole::new(projection)
                .with_resolution([m.width as f32, m.height as f32])
                .with_camera_xyz(rerun::components::ViewCoordinates::RDF)
                .with_image_plane_distance(0.2),
        )?;
        rec.log(format!("{base}/image"), &rerun::Image::from_l8(m.mono8.clone(), [m.width, m.height]))?;
        for d in &m.detections {
            let id = &d.object_id;
            rec.log(
                format!("{base}/image/points/{id}"),
                &rerun::Points2D::new(d.points.iter().copied())
                    .with_radii([1.5f32])
                    .with_colors([rerun::Color::from_rgb(255, 200, 0)]),
            )?;
            let origin = project(&k, &d.camera_t_object, [0.0; 3]);
            let axes: Vec<Vec<[f32; 2]>> = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
                .iter()
                .filter_map(|a| {
                    let tip = project(&k, &d.camera_t_object, a.map(|x| x * OBJECT_AXIS_LENGTH_M))?;
                    Some(vec![origin?, tip])
                })
                .collect();
            if axes.len() == 3 {
                rec.log(
                    format!("{base}/image/axes/{id}"),
                    &rerun::LineStrips2D::new(axes).with_colors([
                        rerun::Color::from_rgb(230, 40, 40),
                        rerun::Color::from_rgb(40, 200, 40),
                        rerun::Color::from_rgb(40, 90, 230),
                    ]),
                )?;
            }
            let object = format!("{base}/objects/{id}");
            rec.log(object.as_str(), &transform(&d.camera_t_object))?;
            rec.log(object.as_str(), &rerun::TransformAxes3D::new(OBJECT_AXIS_LENGTH_M as f32))?;
            // The position's covariance, in the camera frame (the object's parent).
            let c = &d.covariance;
            let block: [f64; 9] = std::array::from_fn(|i| c[(i / 3) * 6 + i % 3]);
            let (half, q) = crate::ellipsoid::covariance_ellipsoid(&block, 2.0);
            rec.log(
                format!("{base}/covariance/{id}"),
                &rerun::Ellipsoids3D::from_centers_and_half_sizes(
                    [[d.camera_t_object[0] as f32, d.camera_t_object[1] as f32, d.camera_t_object[2] as f32]],
                    [half],
                )
                .with_quaternions([rerun::Quaternion::from_xyzw(q)])
                .with_colors([rerun::Color::from_unmultiplied_rgba(255, 200, 0, 160)])
                .with_fill_mode(rerun::FillMode::MajorWireframe),
            )?;
            self.logged.detections += 1;
        }
        self.logged.images += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::project;

    #[test]
    fn a_point_projects_through_the_camera_matrix() {
        let k = [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0];
        let pose = [0.1, -0.05, 1.0, 0.0, 0.0, 0.0, 1.0];
        assert_eq!(project(&k, &pose, [0.0; 3]), Some([370.0, 215.0]));
        assert_eq!(project(&k, &pose, [0.0, 0.0, -2.0]), None, "behind the camera");
        // A quarter turn about the camera's z: the object's x axis points along the camera's y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let turned = [0.0, 0.0, 1.0, 0.0, 0.0, h, h];
        let tip = project(&k, &turned, [0.1, 0.0, 0.0]).unwrap();
        assert!((tip[0] - 320.0).abs() < 1e-3 && (tip[1] - 290.0).abs() < 1e-3, "{tip:?}");
    }
}
