//! The vision service: every configured camera runs its pipeline on each frame and publishes, per
//! object,
//!
//! * `<prefix>/vision/<camera>/target/<object>`: [`PoseWithCovariance`] — per frame with the
//!   reprojection covariance (`covariance = "reprojection"`), or the mean and `numpy.cov` of the
//!   last `window` estimates once the window is full (`covariance = "window"`);
//! * `<prefix>/vision/<camera>/status/<object>`: [`VisionStatus`] for every frame, so that a frame
//!   without an estimate is reported as such and never as a stale pose;
//!
//! and answers queries on `<prefix>/vision/<camera>/estimate/<object>`: an [`EstimateRequest`]
//! ("estimate now with N frames", the thesis's service) is answered with the mean pose and the
//! empirical covariance of the next N estimates, or with an error naming why not (timeout, with
//! the last reason a frame gave no estimate). Every message carries the capture time of its
//! (last) frame in `stamp_ns`.
//!
//! Each camera has its own thread; nothing blocks on the network.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::{
    decode, encode, Body, Envelope, EstimateRequest, Header, KeySpace, PoseWithCovariance, VisionOutcome,
    VisionStatus,
};
use zenoh::query::Query;
use zenoh::Wait;

use crate::bias::BiasCorrection;
use crate::board::BoardEstimator;
use crate::config::{CameraConfig, CameraSource, CovarianceMode, ObjectConfig, VisionConfig};
use crate::covariance::EstimateWindow;
use crate::estimator::QuadFeatureEstimator;
use crate::keypoints::OnnxKeypointEstimator;
use crate::model::TargetModel;
use crate::pipeline::{pose_message, DetectionStage, PosePipeline};
use crate::render::SyntheticSource;
use crate::source::{open_source, FrameSource};
use crate::yolo::OnnxYoloDetector;
use crate::VisionError;

/// Largest `frames` an [`EstimateRequest`] may ask for.
pub const MAX_REQUEST_FRAMES: u32 = 10_000;

fn net(e: impl std::fmt::Display) -> VisionError {
    VisionError::Network(e.to_string())
}

struct PendingQuery {
    query: Query,
    frames: usize,
    window: EstimateWindow,
    deadline: Instant,
    timeout_ms: u32,
}

struct ObjectRuntime {
    id: String,
    pipeline: PosePipeline,
    mode: CovarianceMode,
    window: EstimateWindow,
    frame_id: String,
    pose_key: String,
    status_key: String,
    pending: Arc<Mutex<Vec<PendingQuery>>>,
    _queryable: zenoh::query::Queryable<()>,
    frames_total: u64,
    frames_rejected: u64,
    last_estimate_stamp_ns: u64,
    last_reason: String,
    seq: u64,
}

/// Builds one object's pipeline from its config.
pub fn build_pipeline(
    camera: &crate::camera::PinholeCamera,
    alpha: f64,
    robot_from_camera: nalgebra::Isometry3<f64>,
    object: &ObjectConfig,
) -> Result<PosePipeline, VisionError> {
    let mut pipeline = match (&object.keypoints, &object.board) {
        (Some(k), _) => {
            PosePipeline::new(camera, alpha, OnnxKeypointEstimator::new(k.clone())?, robot_from_camera)?
        }
        (None, Some(b)) => PosePipeline::new(
            camera,
            alpha,
            BoardEstimator::new(*b, object.board_estimator.clone())?,
            robot_from_camera,
        )?,
        (None, None) => {
            let model = TargetModel::builtin(&object.model)?;
            let features = model.features.ok_or_else(|| {
                VisionError::Invalid(format!(
                    "object `{}`: model `{}` has no estimator features",
                    object.id, object.model
                ))
            })?;
            PosePipeline::new(
                camera,
                alpha,
                QuadFeatureEstimator::new(features, object.estimator.clone()),
                robot_from_camera,
            )?
        }
    };
    if let Some(d) = &object.detector {
        let class_id = d.yolo.classes.iter().position(|c| c == &d.class).ok_or_else(|| {
            VisionError::Invalid(format!(
                "object `{}`: detector class `{}` not in its classes",
                object.id, d.class
            ))
        })?;
        pipeline = pipeline.with_detector(DetectionStage {
            detector: Box::new(OnnxYoloDetector::new(d.yolo.clone())?),
            class_id,
        });
    }
    if let Some(path) = &object.bias_correction {
        pipeline = pipeline.with_correction(Some(BiasCorrection::load(path)?));
    }
    Ok(pipeline)
}

/// Opens a camera's frame source.
pub fn open_camera_source(
    cam: &CameraConfig,
    calibration: &crate::calibration::CameraCalibration,
    robot_from_camera: &nalgebra::Isometry3<f64>,
) -> Result<(Box<dyn FrameSource>, bool), VisionError> {
    Ok(match &cam.source {
        CameraSource::Synthetic(s) => (
            Box::new(SyntheticSource::new(
                &s.spec,
                calibration.camera.clone(),
                robot_from_camera,
                Path::new("."),
            )?),
            true,
        ),
        CameraSource::Capture(spec) => {
            let paced = !matches!(spec, crate::source::SourceSpec::V4l2 { .. });
            (open_source(spec)?, paced)
        }
    })
}

fn envelope_bytes(sender: &str, seq: u64, body: Body) -> Option<Vec<u8>> {
    match encode(&Envelope::new(Header::new(sender, seq), body)) {
        Ok(b) => Some(b),
        Err(e) => {
            tracing::error!(error = %e, "refusing to publish an invalid message");
            None
        }
    }
}

fn parse_request(query: &Query, default_frames: usize) -> Result<EstimateRequest, String> {
    match query.payload() {
        None => Ok(EstimateRequest { frames: default_frames as u32, timeout_ms: 10_000 }),
        Some(p) if p.is_empty() => Ok(EstimateRequest { frames: default_frames as u32, timeout_ms: 10_000 }),
        Some(p) => match decode(&p.to_bytes()) {
            Ok(Envelope { body: Body::EstimateRequest(r), .. }) if r.frames <= MAX_REQUEST_FRAMES => Ok(r),
            Ok(Envelope { body: Body::EstimateRequest(r), .. }) => {
                Err(format!("bad request: frames = {} exceeds {MAX_REQUEST_FRAMES}", r.frames))
            }
            Ok(other) => Err(format!("bad request: expected EstimateRequest, got {}", other.body.kind())),
            Err(e) => Err(format!("bad request: {e}")),
        },
    }
}

impl ObjectRuntime {
    fn reply_pose(&self, q: &PendingQuery, camera_id: &str, stamp_ns: u64) {
        let Some((mean, cov)) = q.window.mean_and_covariance() else { return };
        let msg =
            pose_message(&mean, &cov, &self.frame_id, stamp_ns, q.window.len() as u32, camera_id, &self.id);
        if let Some(bytes) = envelope_bytes(camera_id, self.seq, Body::PoseWithCovariance(msg)) {
            if let Err(e) = q.query.reply(q.query.key_expr().clone(), bytes).wait() {
                tracing::warn!(error = %e, "answering an estimate query failed");
            }
        }
    }

    /// Handles one frame's result: publishes pose and status, feeds and answers queries.
    fn handle(
        &mut self,
        session: &zenoh::Session,
        camera_id: &str,
        frame: &crate::source::Frame,
        result: Result<crate::pipeline::PoseEstimate, VisionError>,
        latency: Duration,
    ) {
        self.frames_total += 1;
        self.seq += 1;
        let outcome = match result {
            Ok(est) => {
                self.last_estimate_stamp_ns = frame.stamp_ns;
                self.window.push(est.pose);
                let msg: Option<PoseWithCovariance> = match self.mode {
                    CovarianceMode::Reprojection => Some(pose_message(
                        &est.pose,
                        &est.covariance,
                        &self.frame_id,
                        frame.stamp_ns,
                        1,
                        camera_id,
                        &self.id,
                    )),
                    CovarianceMode::Window if self.window.is_full() => {
                        self.window.mean_and_covariance().map(|(mean, cov)| {
                            pose_message(
                                &mean,
                                &cov,
                                &self.frame_id,
                                frame.stamp_ns,
                                self.window.len() as u32,
                                camera_id,
                                &self.id,
                            )
                        })
                    }
                    CovarianceMode::Window => None,
                };
                if let Some(bytes) =
                    msg.and_then(|m| envelope_bytes(camera_id, self.seq, Body::PoseWithCovariance(m)))
                {
                    if let Err(e) = session.put(&self.pose_key, bytes).wait() {
                        tracing::warn!(error = %e, key = %self.pose_key, "publishing a pose failed");
                    }
                }
                let mut pending = self.pending.lock().unwrap_or_else(|p| p.into_inner());
                for q in pending.iter_mut() {
                    q.window.push(est.pose);
                }
                let (done, keep): (Vec<_>, Vec<_>) =
                    pending.drain(..).partition(|q| q.window.len() >= q.frames);
                *pending = keep;
                drop(pending);
                for q in &done {
                    self.reply_pose(q, camera_id, frame.stamp_ns);
                }
                VisionOutcome::Estimated
            }
            Err(e) => {
                self.frames_rejected += 1;
                let reason = match e {
                    VisionError::NoEstimate(r) => r,
                    other => {
                        tracing::warn!(camera = camera_id, object = %self.id, error = %other, "pipeline error");
                        format!("pipeline error: {other}")
                    }
                };
                self.last_reason = reason.clone();
                VisionOutcome::NoEstimate { reason }
            }
        };
        // Queries past their deadline.
        let now = Instant::now();
        let mut pending = self.pending.lock().unwrap_or_else(|p| p.into_inner());
        let (expired, keep): (Vec<_>, Vec<_>) = pending.drain(..).partition(|q| now >= q.deadline);
        *pending = keep;
        drop(pending);
        for q in expired {
            let why = format!(
                "timeout: {} of {} frames gave an estimate within {} ms (last reason: {})",
                q.window.len(),
                q.frames,
                q.timeout_ms,
                if self.last_reason.is_empty() { "-" } else { &self.last_reason }
            );
            let _ = q.query.reply_err(why).wait();
        }
        let status = VisionStatus {
            camera_id: camera_id.to_string(),
            object_id: self.id.clone(),
            frame_stamp_ns: frame.stamp_ns,
            frame_index: frame.index,
            outcome,
            frames_total: self.frames_total,
            frames_rejected: self.frames_rejected,
            last_estimate_stamp_ns: self.last_estimate_stamp_ns,
            latency_us: latency.as_micros().min(u32::MAX as u128) as u32,
        };
        if let Some(bytes) = envelope_bytes(camera_id, self.seq, Body::VisionStatus(status)) {
            if let Err(e) = session.put(&self.status_key, bytes).wait() {
                tracing::warn!(error = %e, "publishing a status failed");
            }
        }
    }
}

/// Runs every camera of `config` until `stop` is set or every source has ended.
pub fn run_service(
    config: &VisionConfig,
    session: &zenoh::Session,
    keys: &KeySpace,
    stop: Arc<AtomicBool>,
) -> Result<(), VisionError> {
    let mut handles = Vec::new();
    for cam in &config.cameras {
        let (calibration, robot_from_camera) = cam.load_calibration()?;
        let (mut source, paced) = open_camera_source(cam, &calibration, &robot_from_camera)?;
        tracing::info!(camera = %cam.id, "{}", source.describe());
        let mut objects = Vec::new();
        for o in &cam.objects {
            let pipeline = build_pipeline(&calibration.camera, cam.alpha, robot_from_camera, o)?;
            let pending: Arc<Mutex<Vec<PendingQuery>>> = Arc::default();
            let estimate_key =
                keys.vision_estimate(&cam.id, &o.id).map_err(|e| VisionError::Invalid(e.to_string()))?;
            let p = pending.clone();
            let default_frames = o.window;
            let queryable = session
                .declare_queryable(&estimate_key)
                .callback(move |query| match parse_request(&query, default_frames) {
                    Ok(r) => {
                        let mut list = p.lock().unwrap_or_else(|e| e.into_inner());
                        list.push(PendingQuery {
                            frames: r.frames as usize,
                            window: EstimateWindow::new(r.frames as usize),
                            deadline: Instant::now() + Duration::from_millis(r.timeout_ms as u64),
                            timeout_ms: r.timeout_ms,
                            query,
                        });
                    }
                    Err(why) => {
                        let _ = query.reply_err(why).wait();
                    }
                })
                .wait()
                .map_err(net)?;
            objects.push(ObjectRuntime {
                id: o.id.clone(),
                pipeline,
                mode: o.covariance,
                window: EstimateWindow::new(o.window),
                frame_id: cam.frame_id.clone(),
                pose_key: keys
                    .vision_target(&cam.id, &o.id)
                    .map_err(|e| VisionError::Invalid(e.to_string()))?,
                status_key: keys
                    .vision_status(&cam.id, &o.id)
                    .map_err(|e| VisionError::Invalid(e.to_string()))?,
                pending,
                _queryable: queryable,
                frames_total: 0,
                frames_rejected: 0,
                last_estimate_stamp_ns: 0,
                last_reason: String::new(),
                seq: 0,
            });
            tracing::info!(camera = %cam.id, object = %o.id, key = %estimate_key, "serving estimates");
        }
        let period = Duration::from_secs_f64(1.0 / cam.rate_hz);
        let (image_every, image_scale, frame_id) =
            (cam.image_every as u64, cam.image_scale, cam.frame_id.clone());
        let image_key = keys.vision_image(&cam.id).map_err(|e| VisionError::Invalid(e.to_string()))?;
        let camera_id = cam.id.clone();
        let session = session.clone();
        let stop = stop.clone();
        handles.push(
            std::thread::Builder::new()
                .name(format!("camera-{camera_id}"))
                .spawn(move || -> Result<(), VisionError> {
                    let mut next = Instant::now();
                    let mut frames = 0u64;
                    while !stop.load(Ordering::Relaxed) {
                        if paced {
                            let now = Instant::now();
                            if next > now {
                                std::thread::sleep(next - now);
                            }
                            next = next.max(now) + period;
                        }
                        let Some(frame) = source.next_frame()? else {
                            tracing::info!(camera = %camera_id, "end of stream");
                            break;
                        };
                        let to_viewers = image_every > 0 && frames.is_multiple_of(image_every);
                        frames += 1;
                        let mut seen = Vec::new();
                        for o in &mut objects {
                            let t0 = Instant::now();
                            let result = o.pipeline.process(&frame.image);
                            if let (true, Ok(est)) = (to_viewers, &result) {
                                seen.push((o.id.clone(), est.camera.clone()));
                            }
                            o.handle(&session, &camera_id, &frame, result, t0.elapsed());
                        }
                        if let (true, Some(o)) = (to_viewers, objects.first()) {
                            let p = &o.pipeline;
                            match crate::viewer::camera_image(
                                &camera_id,
                                frame.stamp_ns,
                                p.undistorted(),
                                p.new_camera_matrix(),
                                image_scale,
                                &frame_id,
                                p.robot_from_camera(),
                                &seen,
                            ) {
                                Ok(img) => {
                                    if let Some(bytes) = envelope_bytes(&camera_id, frames, Body::CameraImage(img)) {
                                        if let Err(e) = session.put(&image_key, bytes).wait() {
                                            tracing::warn!(error = %e, "publishing a camera image failed");
                                        }
                                    }
                                }
                                Err(e) => tracing::warn!(camera = %camera_id, error = %e, "no camera image for viewers"),
                            }
                        }
                    }
                    Ok(())
                })
                .map_err(|e| VisionError::Invalid(format!("spawning the camera thread: {e}")))?,
        );
    }
    let mut first_error = None;
    for h in handles {
        match h.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                tracing::error!(error = %e, "camera stopped");
                first_error.get_or_insert(e);
            }
            Err(_) => {
                first_error.get_or_insert(VisionError::Invalid("a camera thread panicked".into()));
            }
        }
    }
    first_error.map_or(Ok(()), Err)
}
