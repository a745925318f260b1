//! Live target estimates over real processes: `robot-agent run --target-object goal` takes the
//! vision host's `PoseWithCovariance` (published here by the test, as a camera host would):
//! no episode starts before a fresh estimate exists, the first estimate's x-y covariance becomes
//! the EU-KGRL Σ_E (visible in the served primitive's exploration bound after t_s), every episode
//! reports the estimate it used, and when estimates stop the agent waits (`WaitingForTarget`).

use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::{
    decode, encode, Body, CommandKind, CommandTarget, Envelope, EpisodeSummary, Header, Phase,
    PoseWithCovariance,
};
use kgrl_tests::{bin, wait_until, Proc};
use zenoh::Wait;

/// An estimate at (0.47, 0.10) with x-variance 0.004 m² (four times the simulation's Σ_g).
fn estimate() -> PoseWithCovariance {
    let mut cov = vec![0.0; 36];
    for (i, v) in [0.004, 0.0005, 1e-4, 1e-6, 1e-6, 1e-6].into_iter().enumerate() {
        cov[i * 6 + i] = v;
    }
    PoseWithCovariance {
        frame_id: "world".into(),
        stamp_ns: kgrl_protocol::now_ns(),
        position: [0.47, 0.10, 0.0],
        orientation: [0.0, 0.0, 0.0, 1.0],
        covariance: cov,
        frames_used: 10,
        camera_id: "cam0".into(),
        object_id: "goal".into(),
    }
}

#[test]
fn episodes_wait_for_fresh_estimates_and_take_sigma_e_from_them() {
    let port = kgrl_session::free_loopback_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut agent = Proc(
        Command::new(bin("robot-agent"))
            .args(["run", "--target-object", "goal", "--target-max-age-s", "0.3", "--episodes", "100000"])
            // The estimates are in `world`, not the vision host's default `robot_base`.
            .args(["--target-frame", "world"])
            .args(["--agent-id", "v1", "--free-running", "--state-every", "0", "--status-every-s", "0.1"])
            .args(["--ack-grace-s", "0", "--listen", &endpoint, "--prefix", "vis"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut cfg = kgrl_session::ConnectArgs::connecting(&endpoint);
    cfg.prefix = "vis".into();
    let keys = cfg.key_space().unwrap();
    let session = cfg.open_blocking().unwrap();
    let episodes = Arc::new(Mutex::new(Vec::<EpisodeSummary>::new()));
    let phase = Arc::new(Mutex::new(None::<Phase>));
    let e = episodes.clone();
    let _ep = session
        .declare_subscriber(keys.agent_episodes("v1").unwrap())
        .callback(move |s| {
            if let Ok(Envelope { body: Body::EpisodeSummary(x), .. }) = decode(&s.payload().to_bytes()) {
                e.lock().unwrap_or_else(|p| p.into_inner()).push(x);
            }
        })
        .wait()
        .unwrap();
    let ph = phase.clone();
    let _st = session
        .declare_subscriber(keys.agent_status("v1").unwrap())
        .callback(move |s| {
            if let Ok(Envelope { body: Body::AgentStatus(x), .. }) = decode(&s.payload().to_bytes()) {
                *ph.lock().unwrap_or_else(|p| p.into_inner()) = Some(x.phase);
            }
        })
        .wait()
        .unwrap();

    // No estimate yet: no episode.
    std::thread::sleep(Duration::from_millis(1500));
    assert!(episodes.lock().unwrap().is_empty(), "an episode ran before any target estimate");

    // A camera host publishing at 20 Hz.
    let publishing = Arc::new(AtomicBool::new(true));
    let camera = {
        let (session, key, on) =
            (session.clone(), keys.vision_target("cam0", "goal").unwrap(), publishing.clone());
        std::thread::spawn(move || {
            let mut seq = 0;
            while on.load(Ordering::Relaxed) {
                seq += 1;
                let env = Envelope::new(Header::new("cam0", seq), Body::PoseWithCovariance(estimate()));
                session.put(&key, encode(&env).unwrap()).wait().unwrap();
                std::thread::sleep(Duration::from_millis(50));
            }
        })
    };
    wait_until("episodes with estimates", Duration::from_secs(60), || episodes.lock().unwrap().len() >= 3);
    for e in episodes.lock().unwrap().iter() {
        assert_eq!(e.target_estimate, vec![0.47, 0.10], "episode {} used another estimate", e.episode_id);
    }

    // Σ_E = the estimate's x-y covariance: the served primitive's exploration bound after t_s
    // differs from the one built with the simulation's Σ_g.
    let reply =
        session.get(keys.agent_primitive("v1").unwrap()).timeout(Duration::from_secs(5)).wait().unwrap();
    let served = match decode(&reply.recv().unwrap().result().unwrap().payload().to_bytes()).unwrap().body {
        Body::PrimitiveSummary(p) => p,
        other => panic!("primitive query answered {}", other.kind()),
    };
    {
        use kgrl_robot_agent::primitives::Method;
        use kgrl_robot_agent::sim2d::setup::{build, reference, Sim2dPrimitiveParams};
        let params = Sim2dPrimitiveParams::default();
        let geometry = kgrl_robot_agent::sim2d::Sim2dGeometry::default();
        let default = build(Method::EuKgrl, &params, &geometry, reference(&params).unwrap()).unwrap();
        let n = 400; // after t_s = 284
        let sv_default = default.exploration_bound(n).singular_values[0];
        let sv_served = served.exploration_bound.data[(n - 1) * 2];
        let sv_before = served.exploration_bound.data[(100 - 1) * 2];
        let sv_default_before = default.exploration_bound(100).singular_values[0];
        assert!(
            sv_served > 1.2 * sv_default,
            "bound at step {n}: {sv_served} with the estimate's Σ_E, {sv_default} with Σ_g"
        );
        assert!((sv_before - sv_default_before).abs() < 1e-9, "before t_s the bound must not change");
    }

    // Estimates stop: the agent waits for a fresh one, episodes stop (at most the one in flight).
    publishing.store(false, Ordering::Relaxed);
    camera.join().unwrap();
    wait_until("a WaitingForTarget status", Duration::from_secs(10), || {
        *phase.lock().unwrap() == Some(Phase::WaitingForTarget)
    });
    let n = episodes.lock().unwrap().len();
    std::thread::sleep(Duration::from_millis(800));
    assert_eq!(episodes.lock().unwrap().len(), n, "episodes went on without a fresh estimate");

    // Stop while waiting: a clean exit.
    let stop = Envelope::new(
        Header::new("operator", 1),
        Body::Command(kgrl_protocol::Command { target: CommandTarget::All, kind: CommandKind::Stop }),
    );
    session.put(keys.command_all(), encode(&stop).unwrap()).wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(st) = agent.0.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < deadline, "agent did not stop");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "agent exited with {status}");
}
