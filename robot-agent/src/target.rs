//! Live target estimates: the vision host's `PoseWithCovariance` for one object, kept latest-only
//! on the network side, read by the agent between episodes.
//!
//! The agent subscribes to `<prefix>/vision/<camera>/target/<object>` (`<camera>` may be `*`),
//! and before each episode waits until an estimate younger than its freshness limit exists, from
//! a newer frame than the previous episode's (status phase `WaitingForTarget` meanwhile).
//! Freshness is measured from the estimate's *arrival* on the agent's own monotonic clock, so
//! hosts need no finely synchronised clocks. What the subscriber refuses (counted in
//! [`TargetEstimates::rejected`], each logged with its reason): an undecodable or invalid message,
//! an estimate in another frame than the agent's ([`EstimateFilter::frame_id`]), one stamped
//! further in the future than [`EstimateFilter::max_clock_skew`] (it would freeze the agent's
//! "newer frame" wait), and one whose capture time is not newer than the newest one accepted (a
//! replayed estimate does not count as fresh). The first estimate's positional covariance (or, with
//! `--estimate-frames`, the empirical one of [`query_estimate`]) is the EU-KGRL external
//! covariance `Σ_E` (method.md §11.2: "collected once before training"); every episode's estimate
//! sets the target frame `g̃`.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::{decode_body, Body, Envelope, KeySpace, PoseWithCovariance};
use zenoh::Wait;

use crate::net::{zenoh_error, NetError};
use crate::primitives::{ExternalCovariance, SigmaEError};

/// Latest estimate and when it arrived.
type Latest = Arc<Mutex<Option<(PoseWithCovariance, Instant)>>>;

/// What the agent takes as an estimate of its target, beyond a valid message.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimateFilter {
    /// The frame the agent's target is expressed in (the vision host's `frame_id`).
    pub frame_id: String,
    /// How far ahead of this host's clock a capture time may be (the hosts' clock offset).
    pub max_clock_skew: Duration,
}

/// Why an estimate that decoded and validated was still refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EstimateRefusal {
    #[error("estimate in frame `{found}`; this agent's target is in `{expected}`")]
    Frame { expected: String, found: String },
    #[error("estimate stamped {ahead_s:.3} s in the future (more than the allowed clock skew {max_s:.3} s)")]
    Future { ahead_s: f64, max_s: f64 },
    #[error(
        "estimate stamped {stamp_ns} ns is not newer than the newest accepted ({newest_ns} ns): a replay"
    )]
    Replayed { stamp_ns: u64, newest_ns: u64 },
}

impl EstimateFilter {
    /// Checks `p` against the frame, the clock skew (`now_ns`: this host's clock) and the newest
    /// capture time accepted so far.
    pub fn check(
        &self,
        p: &PoseWithCovariance,
        now_ns: u64,
        newest_ns: Option<u64>,
    ) -> Result<(), EstimateRefusal> {
        if p.frame_id != self.frame_id {
            return Err(EstimateRefusal::Frame {
                expected: self.frame_id.clone(),
                found: p.frame_id.clone(),
            });
        }
        let skew = self.max_clock_skew.as_nanos().min(u64::MAX as u128) as u64;
        if p.stamp_ns > now_ns.saturating_add(skew) {
            return Err(EstimateRefusal::Future {
                ahead_s: (p.stamp_ns - now_ns) as f64 * 1e-9,
                max_s: self.max_clock_skew.as_secs_f64(),
            });
        }
        if let Some(newest_ns) = newest_ns.filter(|&n| p.stamp_ns <= n) {
            return Err(EstimateRefusal::Replayed { stamp_ns: p.stamp_ns, newest_ns });
        }
        Ok(())
    }
}

/// A subscription to one object's estimates.
pub struct TargetEstimates {
    latest: Latest,
    key: String,
    /// Messages on the key refused before use (undecodable, another version or kind, non-finite,
    /// not a unit quaternion, a covariance that is not symmetric PSD).
    rejected: Arc<AtomicU64>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl TargetEstimates {
    /// Subscribes to `object`'s estimates from `camera` (`None`: any camera), keeping those that
    /// pass `filter`.
    pub fn subscribe(
        session: &zenoh::Session,
        keys: &KeySpace,
        camera: Option<&str>,
        object: &str,
        filter: EstimateFilter,
    ) -> Result<Self, NetError> {
        let key = match camera {
            Some(c) => keys.vision_target(c, object)?,
            None => keys.vision_target_any_camera(object)?,
        };
        let latest: Latest = Arc::default();
        let rejected = Arc::new(AtomicU64::new(0));
        let (l, r) = (latest.clone(), rejected.clone());
        let subscriber = session
            .declare_subscriber(&key)
            .callback(move |s| match decode_body(&s.payload().to_bytes(), "PoseWithCovariance") {
                Ok(Envelope { body: Body::PoseWithCovariance(p), .. }) => {
                    let Ok(mut slot) = l.lock() else { return };
                    let newest = slot.as_ref().map(|(q, _)| q.stamp_ns);
                    match filter.check(&p, kgrl_protocol::now_ns(), newest) {
                        Ok(()) => *slot = Some((p, Instant::now())),
                        Err(e) => {
                            let n = r.fetch_add(1, Ordering::Relaxed) + 1;
                            tracing::warn!(rejected = n, "rejected target estimate: {e}");
                        }
                    }
                }
                Ok(_) => unreachable!("decode_body checked the kind"),
                Err(e) => {
                    let n = r.fetch_add(1, Ordering::Relaxed) + 1;
                    tracing::warn!(rejected = n, "rejected target estimate: {e}");
                }
            })
            .wait()
            .map_err(zenoh_error("declaring the target-estimate subscriber"))?;
        Ok(Self { latest, key, rejected, _subscriber: subscriber })
    }

    pub fn key(&self) -> &str {
        &self.key
    }

    /// The count of refused messages (shared: the agent's status adds it to
    /// `rejected_messages`).
    pub fn rejected(&self) -> Arc<AtomicU64> {
        self.rejected.clone()
    }

    /// The latest estimate if it arrived less than `max_age` ago.
    pub fn fresh(&self, max_age: Duration) -> Option<PoseWithCovariance> {
        let slot = self.latest.lock().ok()?;
        slot.as_ref().filter(|(_, at)| at.elapsed() <= max_age).map(|(p, _)| p.clone())
    }

    /// Waits until a fresh estimate exists or `give_up()` says to stop waiting (checked every
    /// 10 ms).
    pub fn wait_fresh(&self, max_age: Duration, give_up: impl Fn() -> bool) -> Option<PoseWithCovariance> {
        self.wait_fresh_after(max_age, None, give_up)
    }

    /// As [`Self::wait_fresh`], and from a newer frame than `after` (a capture time,
    /// `stamp_ns`): every episode gets an estimate from a new image.
    pub fn wait_fresh_after(
        &self,
        max_age: Duration,
        after: Option<u64>,
        give_up: impl Fn() -> bool,
    ) -> Option<PoseWithCovariance> {
        loop {
            if let Some(p) = self.fresh(max_age).filter(|p| after.is_none_or(|t| p.stamp_ns > t)) {
                return Some(p);
            }
            if give_up() {
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// "Estimate now with `frames` frames": asks the vision host's queryable
/// `<prefix>/vision/<camera>/estimate/<object>` (`camera` `None`: any camera) for the mean pose and
/// the empirical covariance of its next `frames` estimates (the thesis's `Σ_g` from 50
/// estimates). Asks again every 200 ms while nobody answers (the vision host may start after
/// the agent). Errors name what the vision host answered (timeout, bad request) or that nobody
/// answered within `timeout`.
pub fn query_estimate(
    session: &zenoh::Session,
    keys: &KeySpace,
    camera: Option<&str>,
    object: &str,
    frames: u32,
    timeout: Duration,
) -> Result<PoseWithCovariance, NetError> {
    use kgrl_protocol::{encode, EstimateRequest, Header};
    let key = match camera {
        Some(c) => keys.vision_estimate(c, object)?,
        None => keys.vision_estimate_any_camera(object)?,
    };
    let timeout_ms = u32::try_from(timeout.as_millis()).unwrap_or(u32::MAX);
    let request = encode(&Envelope::new(
        Header::new("robot-agent", 0),
        Body::EstimateRequest(EstimateRequest { frames, timeout_ms }),
    ))?;
    // Nobody answers until the vision host is up: ask again until the deadline.
    let deadline = std::time::Instant::now() + timeout;
    let reply = loop {
        let replies = session
            .get(&key)
            .payload(request.clone())
            .timeout(timeout + Duration::from_secs(2))
            .wait()
            .map_err(zenoh_error("querying the vision host's estimate"))?;
        if let Ok(reply) = replies.recv() {
            break reply;
        }
        if std::time::Instant::now() >= deadline {
            return Err(NetError::Answer(format!(
                "no vision host answered `{key}` within {:.1} s",
                timeout.as_secs_f64()
            )));
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    match reply.result() {
        Ok(sample) => match decode_body(&sample.payload().to_bytes(), "PoseWithCovariance")? {
            Envelope { body: Body::PoseWithCovariance(p), .. } => Ok(p),
            other => {
                Err(NetError::Answer(format!("`{key}` answered a {} instead of a pose", other.body.kind())))
            }
        },
        Err(e) => Err(NetError::Answer(format!(
            "the vision host refused the estimate on `{key}`: {}",
            e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_else(|_| "(binary)".into())
        ))),
    }
}

/// The `x, y` block of a pose covariance (m²): `Σ_E` of the 2-D scene, checked (its symmetric
/// part: the protocol has checked the message's symmetry to its own tolerance).
pub fn planar_covariance(p: &PoseWithCovariance) -> Result<ExternalCovariance<2>, SigmaEError> {
    let c = &p.covariance;
    ExternalCovariance::symmetric_part(&[c[0], c[1], c[6], c[7]])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_planar_block_is_the_top_left_of_the_ros_order() {
        let mut cov = vec![0.0; 36];
        for i in 0..6 {
            cov[i * 6 + i] = (i + 1) as f64;
        }
        cov[1] = 0.5;
        cov[6] = 0.5;
        let p = PoseWithCovariance {
            frame_id: "world".into(),
            stamp_ns: 0,
            position: [0.0; 3],
            orientation: [0.0, 0.0, 0.0, 1.0],
            covariance: cov,
            frames_used: 1,
            camera_id: "cam".into(),
            object_id: "goal".into(),
        };
        assert_eq!(planar_covariance(&p).unwrap().row_major(), [1.0, 0.5, 0.5, 2.0]);
    }
}
