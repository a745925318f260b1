//! Live target estimates: the vision host's `PoseWithCovariance` for one object, kept latest-only
//! on the network side, read by the agent between episodes.
//!
//! The agent subscribes to `<prefix>/vision/<camera>/target/<object>` (`<camera>` may be `*`),
//! and before each episode waits until an estimate younger than its freshness limit exists
//! (status phase `WaitingForTarget` meanwhile). Freshness is measured from the estimate's
//! *arrival* on the agent's own monotonic clock, so hosts need no synchronised clocks. The first
//! estimate's positional covariance is the EU-KGRL external covariance `Σ_E` (method.md §11.2:
//! "collected once before training"); every episode's estimate sets the target frame `g̃`.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::{decode_body, Body, Envelope, KeySpace, PoseWithCovariance};
use zenoh::Wait;

/// Latest estimate and when it arrived.
type Latest = Arc<Mutex<Option<(PoseWithCovariance, Instant)>>>;

/// A subscription to one object's estimates.
pub struct TargetEstimates {
    latest: Latest,
    key: String,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl TargetEstimates {
    /// Subscribes to `object`'s estimates from `camera` (`None`: any camera).
    pub fn subscribe(
        session: &zenoh::Session,
        keys: &KeySpace,
        camera: Option<&str>,
        object: &str,
    ) -> anyhow::Result<Self> {
        let key = match camera {
            Some(c) => keys.vision_target(c, object)?,
            None => keys.vision_target_any_camera(object)?,
        };
        let latest: Latest = Arc::default();
        let l = latest.clone();
        let subscriber = session
            .declare_subscriber(&key)
            .callback(move |s| match decode_body(&s.payload().to_bytes(), "PoseWithCovariance") {
                Ok(Envelope { body: Body::PoseWithCovariance(p), .. }) => {
                    if let Ok(mut slot) = l.lock() {
                        *slot = Some((p, Instant::now()));
                    }
                }
                Ok(_) => {}
                Err(e) => tracing::warn!("rejected target estimate: {e}"),
            })
            .wait()
            .map_err(anyhow::Error::msg)?;
        Ok(Self { latest, key, _subscriber: subscriber })
    }

    pub fn key(&self) -> &str {
        &self.key
    }

    /// The latest estimate if it arrived less than `max_age` ago.
    pub fn fresh(&self, max_age: Duration) -> Option<PoseWithCovariance> {
        let slot = self.latest.lock().ok()?;
        slot.as_ref().filter(|(_, at)| at.elapsed() <= max_age).map(|(p, _)| p.clone())
    }

    /// Waits until a fresh estimate exists or `give_up()` says to stop waiting (checked every
    /// 10 ms).
    pub fn wait_fresh(&self, max_age: Duration, give_up: impl Fn() -> bool) -> Option<PoseWithCovariance> {
        loop {
            if let Some(p) = self.fresh(max_age) {
                return Some(p);
            }
            if give_up() {
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// The `x, y` block of a pose covariance (row-major 2×2, m²): `Σ_E` of the 2-D scene.
pub fn planar_covariance(p: &PoseWithCovariance) -> [f64; 4] {
    let c = &p.covariance;
    [c[0], c[1], c[6], c[7]]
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
        assert_eq!(planar_covariance(&p), [1.0, 0.5, 0.5, 2.0]);
    }
}
