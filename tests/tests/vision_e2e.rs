//! The vision host over real processes: `vision --settings vision.toml` with a synthetic camera
//! (ground truth known) and a camera whose frames are bad, a test session subscribing and
//! querying, and a `robot-agent run --target-object board` consuming the published estimates.
//!
//! Also: a printed board served from OpenCV's real sample images, with the camera's images to a
//! real `viz` recording.
//!
//! Checked: per-frame poses within 1 mm of the truth with PSD covariances elongated along the
//! viewing ray and fresh stamps; the "estimate now with N frames" query answers the mean and
//! `numpy.cov` of N new frames; a bad request and a camera that never sees the object give named
//! errors and a `NoEstimate` status per frame, never a pose; the agent's episodes use the vision
//! estimate; SIGTERM stops the service cleanly.

use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use kgrl_protocol::{
    decode, Body, Envelope, EpisodeSummary, EstimateRequest, Header, PoseWithCovariance, VisionOutcome,
    VisionStatus,
};
use kgrl_tests::{bin, wait_until, Proc};
use kgrl_vision::analysis::analysis_robot_from_camera;
use nalgebra::{Matrix3, Vector3};
use opencv::core::{Mat, Scalar, CV_8UC3};
use zenoh::Wait;

#[path = "common/synthetic_camera.rs"]
mod synthetic_camera;

/// A uniform frame of the calibrated size (no object: "no plate") and one of the wrong size.
fn write_bad_frames(dir: &std::path::Path) {
    for (name, w, h) in [("a_blank.png", 1280, 720), ("b_small.png", 640, 480)] {
        let img = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(90.0)).unwrap();
        assert!(opencv::imgcodecs::imwrite_def(dir.join(name).to_str().unwrap(), &img).unwrap());
    }
}

const TRUTH: [f64; 3] = [0.47, 0.10, 0.0];
const YAW_DEG: f64 = 20.0;

fn request(frames: u32, timeout_ms: u32) -> Vec<u8> {
    kgrl_protocol::encode_unvalidated(&Envelope::new(
        Header::new("test", 1),
        Body::EstimateRequest(EstimateRequest { frames, timeout_ms }),
    ))
    .unwrap()
}

fn position_block(p: &PoseWithCovariance) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| p.covariance[r * 6 + c])
}

#[test]
fn vision_service_publishes_answers_and_feeds_an_agent() {
    let dir = tempfile::tempdir().unwrap();
    let cam0 = synthetic_camera::cam0_seeing_the_board(dir.path(), 25.0, TRUTH, YAW_DEG);
    let bad = dir.path().join("bad");
    std::fs::create_dir(&bad).unwrap();
    write_bad_frames(&bad);
    let config = format!(
        r#"{cam0}
[[camera]]
id = "cam1"
calibration = "cam.yaml"
rate_hz = 20.0
source = {{ kind = "images", path = "bad", looping = true }}
[[camera.object]]
id = "board"
"#
    );
    std::fs::write(dir.path().join("vision.toml"), config).unwrap();

    let vision_port = kgrl_session::free_loopback_port().unwrap();
    let test_port = kgrl_session::free_loopback_port().unwrap();
    let vision_ep = format!("tcp/127.0.0.1:{vision_port}");
    let test_ep = format!("tcp/127.0.0.1:{test_port}");
    let mut vision = Proc(
        Command::new(bin("vision"))
            .arg("--settings")
            .arg(dir.path().join("vision.toml"))
            .args(["--listen", &vision_ep, "--prefix", "vt"])
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    );
    let mut cfg = kgrl_session::ConnectArgs::connecting(&vision_ep);
    cfg.listen.push(test_ep.clone());
    cfg.prefix = "vt".into();
    let keys = cfg.key_space().unwrap();
    let session = cfg.open_blocking().unwrap();

    let poses = Arc::new(Mutex::new(Vec::<(PoseWithCovariance, u64)>::new()));
    let p = poses.clone();
    let _poses = session
        .declare_subscriber("vt/vision/*/target/board")
        .callback(move |s| {
            if let Ok(Envelope { body: Body::PoseWithCovariance(x), .. }) = decode(&s.payload().to_bytes()) {
                p.lock().unwrap().push((x, kgrl_protocol::now_ns()));
            }
        })
        .wait()
        .unwrap();
    let statuses = Arc::new(Mutex::new(Vec::<VisionStatus>::new()));
    let st = statuses.clone();
    let _statuses = session
        .declare_subscriber("vt/vision/*/status/board")
        .callback(move |s| {
            if let Ok(Envelope { body: Body::VisionStatus(x), .. }) = decode(&s.payload().to_bytes()) {
                st.lock().unwrap().push(x);
            }
        })
        .wait()
        .unwrap();

    wait_until("20 poses from cam0", Duration::from_secs(60), || poses.lock().unwrap().len() >= 20);
    let camera_position = analysis_robot_from_camera().translation.vector;
    {
        let poses = poses.lock().unwrap();
        let mut last_stamp = 0;
        for (p, received_ns) in poses.iter() {
            assert_eq!(p.camera_id, "cam0", "a pose came from the camera that never sees the object");
            assert_eq!((p.frame_id.as_str(), p.frames_used), ("robot_base", 1));
            let err = (Vector3::from(p.position) - Vector3::from(TRUTH)).norm();
            assert!(err < 1e-3, "pose {:.2} mm from the truth", err * 1e3);
            assert!(
                p.stamp_ns > last_stamp && p.stamp_ns <= *received_ns,
                "stamps must be capture times, increasing"
            );
            assert!(
                received_ns - p.stamp_ns < 2_000_000_000,
                "a pose arrived {} ms after capture",
                (received_ns - p.stamp_ns) / 1_000_000
            );
            last_stamp = p.stamp_ns;
            // Depth uncertainty dominates: the position covariance's principal axis is the ray.
            let eig = position_block(p).symmetric_eigen();
            let axis = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
            let ray = (Vector3::from(TRUTH) - camera_position).normalize();
            let angle = axis.dot(&ray).abs().min(1.0).acos().to_degrees();
            assert!(angle < 10.0, "principal axis {angle:.1}° off the viewing ray");
            assert!(eig.eigenvalues.min() > 0.0, "covariance must be positive definite here");
        }
        let q = &poses.last().unwrap().0.orientation;
        let [x, y, z, w] = *q;
        let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
        assert!((yaw.to_degrees() - YAW_DEG).abs() < 0.5, "yaw {}°", yaw.to_degrees());
    }

    // "Estimate now with 20 frames": mean and numpy.cov of 20 new frames.
    let asked_at = kgrl_protocol::now_ns();
    let replies = session
        .get("vt/vision/cam0/estimate/board")
        .payload(request(20, 10_000))
        .timeout(Duration::from_secs(15))
        .wait()
        .unwrap();
    let reply = replies.recv().unwrap();
    let est = match decode(&reply.result().expect("an estimate").payload().to_bytes()).unwrap().body {
        Body::PoseWithCovariance(p) => p,
        other => panic!("estimate query answered {}", other.kind()),
    };
    assert_eq!(est.frames_used, 20);
    assert!(est.stamp_ns > asked_at, "the estimate must come from frames after the request");
    assert!((Vector3::from(est.position) - Vector3::from(TRUTH)).norm() < 1e-3);
    let empirical = position_block(&est).trace().sqrt();
    let per_frame = position_block(&poses.lock().unwrap().last().unwrap().0).trace().sqrt();
    assert!(
        empirical > 0.0 && (0.2..5.0).contains(&(empirical / per_frame)),
        "σ̃ {empirical} vs per-frame {per_frame}"
    );

    // A bad request and a camera that never sees the object: named errors, never a pose.
    let replies = session.get("vt/vision/cam0/estimate/board").payload(request(1, 100)).wait().unwrap();
    let err =
        replies.recv().unwrap().result().err().map(|e| e.payload().try_to_string().unwrap().into_owned());
    assert!(err.as_deref().is_some_and(|e| e.contains("bad request") && e.contains("frames")), "{err:?}");
    let replies = session.get("vt/vision/cam1/estimate/board").payload(request(5, 400)).wait().unwrap();
    let err =
        replies.recv().unwrap().result().err().map(|e| e.payload().try_to_string().unwrap().into_owned());
    assert!(err.as_deref().is_some_and(|e| e.contains("timeout: 0 of 5")), "{err:?}");
    wait_until("cam1 statuses", Duration::from_secs(10), || {
        statuses.lock().unwrap().iter().filter(|s| s.camera_id == "cam1").count() >= 6
    });
    {
        let statuses = statuses.lock().unwrap();
        let cam1: Vec<&VisionStatus> = statuses.iter().filter(|s| s.camera_id == "cam1").collect();
        let reasons: Vec<String> = cam1
            .iter()
            .map(|s| match &s.outcome {
                VisionOutcome::NoEstimate { reason } => reason.clone(),
                VisionOutcome::Estimated => panic!("cam1 reported an estimate"),
            })
            .collect();
        assert!(reasons.iter().any(|r| r.contains("plate")), "{reasons:?}");
        assert!(reasons.iter().any(|r| r.contains("640×480")), "{reasons:?}");
        let last = cam1.last().unwrap();
        assert_eq!((last.frames_rejected, last.last_estimate_stamp_ns), (last.frames_total, 0));
        let cam0_ok = statuses
            .iter()
            .filter(|s| s.camera_id == "cam0" && s.outcome == VisionOutcome::Estimated)
            .count();
        assert!(cam0_ok >= 20);
    }
    assert!(poses.lock().unwrap().iter().all(|(p, _)| p.camera_id == "cam0"));

    // An agent takes its target from the vision host.
    let episodes = Arc::new(Mutex::new(Vec::<EpisodeSummary>::new()));
    let e = episodes.clone();
    let _ep = session
        .declare_subscriber(keys.agent_episodes("a1").unwrap())
        .callback(move |s| {
            if let Ok(Envelope { body: Body::EpisodeSummary(x), .. }) = decode(&s.payload().to_bytes()) {
                e.lock().unwrap().push(x);
            }
        })
        .wait()
        .unwrap();
    let mut agent = Proc(
        Command::new(bin("robot-agent"))
            .args(["run", "--target-object", "board", "--target-camera", "cam0", "--target-max-age-s", "1.0"])
            .args(["--episodes", "100000", "--agent-id", "a1", "--free-running", "--state-every", "0"])
            .args(["--ack-grace-s", "0", "--connect", &vision_ep, "--connect", &test_ep, "--prefix", "vt"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_until("an episode on the vision estimate", Duration::from_secs(60), || {
        !episodes.lock().unwrap().is_empty()
    });
    let first = episodes.lock().unwrap()[0].clone();
    assert_eq!(first.target_estimate.len(), 2);
    assert!(
        (first.target_estimate[0] - TRUTH[0]).abs() < 1e-3
            && (first.target_estimate[1] - TRUTH[1]).abs() < 1e-3,
        "the episode used {:?}",
        first.target_estimate
    );
    agent.terminate();
    let _ = agent.wait_exit(Duration::from_secs(20));

    vision.terminate();
    let status = vision.wait_exit(Duration::from_secs(20));
    assert!(status.success(), "vision exited with {status}");
}

/// The connection flags are every binary's: `--config` is the Zenoh JSON5 file, the vision
/// settings are `--settings`; the old spelling gets an error that says so.
#[test]
fn vision_settings_passed_as_config_are_named() {
    let out = Command::new(bin("vision")).args(["--config", "deploy/configs/vision.toml"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("pass it with --settings"), "{err}");
    let out = Command::new(bin("vision")).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("give --settings vision.toml"));
}

/// OpenCV's sample views (`left01.jpg` … `left14.jpg` from Debian's `opencv-doc`, a 9×6 board of
/// 25 mm squares) through the real `vision` process with `board = "chessboard:9x6:0.025"`: every
/// published pose is one of OpenCV's own per-view poses (`left_intrinsics.yml`) within 2 mm and
/// 0.2°, with a positive-definite covariance (the camera is the robot frame here).
#[test]
fn vision_serves_a_printed_boards_pose_from_real_camera_images() {
    let samples = std::path::PathBuf::from(
        std::env::var_os("KGRL_OPENCV_SAMPLES")
            .unwrap_or_else(|| "/usr/share/doc/opencv-doc/examples/data".into()),
    );
    assert!(
        samples.join("left01.jpg").is_file(),
        "{}: no left01.jpg (scripts/setup.sh installs opencv-doc)",
        samples.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    let views = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14];
    for i in views {
        std::fs::copy(samples.join(format!("left{i:02}.jpg")), frames.join(format!("left{i:02}.jpg")))
            .unwrap();
    }
    std::fs::write(
        dir.path().join("robot_T_camera.yaml"),
        "%YAML:1.0\n---\nrobot_T_camera: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n   data: [ 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1. ]\n",
    )
    .unwrap();
    let config = format!(
        r#"[[camera]]
id = "left"
calibration = "{}"
extrinsics = "robot_T_camera.yaml"
rate_hz = 20.0
image_every = 3
source = {{ kind = "images", path = "frames", looping = true }}
[[camera.object]]
id = "board"
board = "chessboard:9x6:0.025"
board_estimator = {{ subpix_half_window_px = 11 }}
"#,
        samples.join("left_intrinsics.yml").display()
    );
    std::fs::write(dir.path().join("vision.toml"), config).unwrap();
    let fs = opencv::core::FileStorage::new_def(
        samples.join("left_intrinsics.yml").to_str().unwrap(),
        opencv::core::FileStorage_READ,
    )
    .unwrap();
    use opencv::prelude::*;
    let m = fs.get("extrinsic_parameters").unwrap().mat().unwrap();
    let theirs: Vec<[f64; 6]> =
        (0..m.rows()).map(|r| std::array::from_fn(|c| *m.at_2d::<f64>(r, c as i32).unwrap())).collect();
    assert_eq!(theirs.len(), views.len());

    let port = kgrl_session::free_loopback_port().unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");
    let _vision = Proc(
        Command::new(bin("vision"))
            .arg("--settings")
            .arg(dir.path().join("vision.toml"))
            .args(["--listen", &ep, "--prefix", "vr"])
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    );
    let mut cfg = kgrl_session::ConnectArgs::connecting(&ep);
    cfg.prefix = "vr".into();
    let session = cfg.open_blocking().unwrap();
    // viz records what it hears (the camera's images among it) from the vision host.
    let rrd = dir.path().join("camera.rrd");
    let mut viz = Proc(
        Command::new(bin("viz"))
            .arg("--save")
            .arg(&rrd)
            .args(["--camera-view", "--connect", &ep, "--prefix", "vr"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let images = Arc::new(Mutex::new(Vec::<kgrl_protocol::CameraImage>::new()));
    let im = images.clone();
    let _images = session
        .declare_subscriber("vr/vision/left/image")
        .callback(move |s| {
            if let Ok(Envelope { body: Body::CameraImage(x), .. }) = decode(&s.payload().to_bytes()) {
                im.lock().unwrap().push(x);
            }
        })
        .wait()
        .unwrap();
    let poses = Arc::new(Mutex::new(Vec::<PoseWithCovariance>::new()));
    let p = poses.clone();
    let _sub = session
        .declare_subscriber("vr/vision/left/target/board")
        .callback(move |s| {
            if let Ok(Envelope { body: Body::PoseWithCovariance(x), .. }) = decode(&s.payload().to_bytes()) {
                p.lock().unwrap().push(x);
            }
        })
        .wait()
        .unwrap();
    wait_until("two rounds of board poses", Duration::from_secs(60), || {
        poses.lock().unwrap().len() >= 2 * views.len()
    });
    let got = poses.lock().unwrap().clone();
    let mut seen = std::collections::BTreeSet::new();
    for pose in &got {
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            pose.orientation[3],
            pose.orientation[0],
            pose.orientation[1],
            pose.orientation[2],
        ));
        let t = Vector3::from(pose.position);
        // The nearest of OpenCV's views.
        let (view, dt, dr) = theirs
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let r = nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(e[0], e[1], e[2]));
                (i, (t - Vector3::new(e[3], e[4], e[5])).norm(), q.angle_to(&r).to_degrees())
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        assert!(
            dt < 2e-3 && dr < 0.2,
            "a pose {:.3} mm and {dr:.3}° from its nearest OpenCV view {view}",
            dt * 1e3
        );
        assert_eq!(pose.frame_id, "robot_base");
        let c = nalgebra::Matrix6::from_row_slice(&pose.covariance);
        assert!(c.symmetric_eigenvalues().min() > 0.0, "covariance not positive definite");
        seen.insert(view);
    }
    assert_eq!(seen.len(), views.len(), "every view served: {seen:?}");

    // Every third frame to viewers: the undistorted image at half size, the camera matrix scaled
    // with it, the board's 54 corners inside the image, its pose and covariance.
    wait_until("camera images", Duration::from_secs(30), || images.lock().unwrap().len() >= 4);
    let imgs = images.lock().unwrap().clone();
    let img = &imgs[0];
    assert_eq!((img.width, img.height, img.scale), (320, 240, 0.5));
    assert_eq!(img.mono8.len(), 320 * 240);
    assert!(img.mono8.iter().any(|&v| v > 200) && img.mono8.iter().any(|&v| v < 50), "an image, not a blank");
    assert_eq!(img.frame_id, "robot_base");
    let with_board: Vec<_> = imgs.iter().filter(|i| !i.detections.is_empty()).collect();
    assert!(!with_board.is_empty());
    let d = &with_board[0].detections[0];
    assert_eq!((d.object_id.as_str(), d.points.len()), ("board", 54));
    assert!(d.points.iter().all(|p| (0.0..320.0).contains(&p[0]) && (0.0..240.0).contains(&p[1])));
    assert!(d.camera_t_object[2] > 0.1, "the board in front of the camera: {:?}", d.camera_t_object);
    // The viewer's recording holds the camera: image, pinhole, corners, projected axes, pose
    // (viz takes in what still arrives while it stops).
    viz.terminate();
    let status = viz.wait_exit(Duration::from_secs(20));
    assert!(status.success(), "viz exited with {status}");
    let rows = kgrl_tests::rrd_rows_per_entity(&kgrl_tests::rrd_print(&rrd));
    for e in [
        "/camera/left",
        "/camera/left/image",
        "/camera/left/image/points/board",
        "/camera/left/image/axes/board",
        "/camera/left/objects/board",
        "/camera/left/covariance/board",
    ] {
        assert!(rows.get(e).copied().unwrap_or(0) > 0, "{e} missing from the recording: {rows:?}");
    }
}
