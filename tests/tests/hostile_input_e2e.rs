//! Hostile input on every topic the learner and a robot agent listen to, while they train: the
//! real `learner` and a real `robot-agent run` over loopback Zenoh, and this test with a session
//! to each, putting garbage, truncated messages, another protocol version,
//! the wrong message kind, non-finite values, inconsistent shapes and out-of-range actions on
//! transitions, weights, acks and commands. Every one is refused with a named reason (their logs)
//! and counted (`LearnerMetrics.rejected`, `AgentStatus.rejected_messages`), exactly once each;
//! both processes keep running: the learner trains on, the agent finishes its episodes, both exit
//! 0. A second test attacks an agent's own bounds and its e-stop (no learner).

use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use kgrl_protocol::{
    decode, encode, encode_unvalidated, Activation, AgentStatus, Body, Envelope, Header, LearnerMetrics,
    PolicyArchitecture, PolicyWeights, RewardTerms, Transition, TransitionAck, TransitionBatch,
    PROTOCOL_VERSION,
};
use kgrl_tests::{bin, small_learner_settings, wait_until, Proc};
use zenoh::Wait;

fn batch(agent: &str, obs_dim: usize) -> TransitionBatch {
    TransitionBatch {
        agent_id: agent.into(),
        stream: 1,
        oldest_kept: 0,
        obs_dim: obs_dim as u32,
        act_dim: 2,
        transitions: (0..4)
            .map(|s| Transition {
                seq: s,
                episode_id: 0,
                step: 1 + s as u32,
                obs: vec![0.1; obs_dim],
                action: vec![0.2, -0.2],
                reward: -0.1,
                terms: RewardTerms { action: -0.1, ..Default::default() },
                next_obs: vec![0.1; obs_dim],
                terminated: false,
                truncated: false,
            })
            .collect(),
    }
}

fn wire(body: Body) -> Vec<u8> {
    encode(&Envelope::new(Header::new("mallory", 1), body)).unwrap()
}

fn raw(body: Body) -> Vec<u8> {
    encode_unvalidated(&Envelope::new(Header::new("mallory", 1), body)).unwrap()
}

#[test]
fn every_bad_message_is_refused_and_counted_and_both_processes_train_on() {
    let tmp = tempfile::tempdir().unwrap();
    let port = || kgrl_session::free_loopback_port().unwrap();
    let (learner_ep, agent_ep) = (format!("tcp/127.0.0.1:{}", port()), format!("tcp/127.0.0.1:{}", port()));

    // The learner and the agent listen (the agent also connects to the learner); this test opens
    // one session to each, so that each hears exactly what is put at it.
    let open = |endpoint: &str| {
        let mut c = kgrl_session::ConnectArgs::connecting(endpoint);
        c.prefix = "hostile".into();
        (c.key_space().unwrap(), c.open_blocking().unwrap())
    };
    let (keys, session) = open(&learner_ep);
    let (_, at_agent) = open(&agent_ep);
    let metrics: Arc<Mutex<Option<LearnerMetrics>>> = Arc::default();
    let status: Arc<Mutex<Option<AgentStatus>>> = Arc::default();
    let (m, s) = (metrics.clone(), status.clone());
    let _subs = (
        session
            .declare_subscriber(keys.learner_metrics())
            .callback(move |x| {
                if let Ok(Envelope { body: Body::LearnerMetrics(v), .. }) = decode(&x.payload().to_bytes()) {
                    *m.lock().unwrap() = Some(v);
                }
            })
            .wait()
            .unwrap(),
        at_agent
            .declare_subscriber(keys.agent_status("a0").unwrap())
            .callback(move |x| {
                if let Ok(Envelope { body: Body::AgentStatus(v), .. }) = decode(&x.payload().to_bytes()) {
                    *s.lock().unwrap() = Some(v);
                }
            })
            .wait()
            .unwrap(),
    );

    let learner_log = tmp.path().join("learner.log");
    let log = std::fs::File::create(&learner_log).unwrap();
    let mut learner = Proc::spawn(
        Command::new(bin("learner"))
            .args(["--no-progress", "--threads", "1", "--seed", "0", "--prefix", "hostile"])
            .args(["--listen", &learner_ep])
            .arg("--settings")
            .arg(small_learner_settings(tmp.path()))
            .arg("--checkpoint-dir")
            .arg(tmp.path().join("ckpt"))
            .stdout(log.try_clone().unwrap())
            .stderr(log),
    );
    let agent_log = tmp.path().join("agent.log");
    let log = std::fs::File::create(&agent_log).unwrap();
    let mut agent = Proc::spawn(
        Command::new(bin("robot-agent"))
            // Paced (about 0.7 s an episode), so that it is still running when the attack comes.
            .args([
                "run",
                "--adapter",
                "sim2d",
                "--method",
                "eu-kgrl",
                "--agent-id",
                "a0",
                "--episodes",
                "24",
            ])
            .args(["--rate-hz", "500"])
            .args(["--state-every", "0", "--status-every-s", "0.1", "--prefix", "hostile"])
            .args(["--listen", &agent_ep, "--connect", &learner_ep])
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log),
    );
    let read = |p: &std::path::Path| std::fs::read_to_string(p).unwrap_or_default();
    wait_until("training under way and the agent's status", Duration::from_secs(300), || {
        metrics.lock().unwrap().as_ref().is_some_and(|m| m.updates > 0) && status.lock().unwrap().is_some()
    });
    let updates_before = metrics.lock().unwrap().as_ref().unwrap().updates;

    // ---- at the learner: its transitions key, then commands -----------------------------------
    let tkey = keys.agent_transitions("a0").unwrap();
    let valid = wire(Body::TransitionBatch(batch("a0", 2)));
    let mut version = Envelope::new(Header::new("mallory", 1), Body::TransitionBatch(batch("a0", 2)));
    version.header.version = PROTOCOL_VERSION + 1;
    let mut nan = batch("a0", 2);
    nan.transitions[2].obs[1] = f32::NAN;
    let mut far = batch("a0", 2);
    far.transitions[1].action[0] = 1.5;
    let mut shapes = batch("a0", 2);
    shapes.transitions[3].next_obs.pop();
    let to_learner: Vec<(&str, Vec<u8>)> = vec![
        ("garbage", b"\x01\x02not a message".to_vec()),
        ("truncated", valid[..valid.len() / 2].to_vec()),
        ("another protocol version", encode_unvalidated(&version).unwrap()),
        ("non-finite observation", raw(Body::TransitionBatch(nan))),
        ("inconsistent shapes", raw(Body::TransitionBatch(shapes))),
        ("wrong dimensions", wire(Body::TransitionBatch(batch("a0", 3)))),
        ("another agent's batch on a0's key", wire(Body::TransitionBatch(batch("a1", 2)))),
        ("action outside [-1, 1]", wire(Body::TransitionBatch(far))),
        (
            "the wrong kind",
            wire(Body::TransitionAck(TransitionAck {
                agent_id: "a0".into(),
                stream: 1,
                next_expected: 0,
                durable_through: 0,
            })),
        ),
    ];
    for (_, bytes) in &to_learner {
        session.put(&tkey, bytes.clone()).wait().unwrap();
    }
    // Both processes listen to commands.
    for key in [keys.command_all(), keys.agent_command("a0").unwrap()] {
        session.put(&key, b"\x00\xffnot a command".to_vec()).wait().unwrap();
        at_agent.put(&key, b"\x00\xffnot a command".to_vec()).wait().unwrap();
    }

    // ---- at the agent: weights and its ack key -------------------------------------------------
    let arch = PolicyArchitecture::unit_range(2, 2, &[32, 32], Activation::Relu);
    let mut nan_weights = PolicyWeights::from_fn(999, 1, arch.clone(), |_, i| i as f32 * 1e-3);
    nan_weights.tensors[0].data[3] = f32::NAN;
    let mut short = PolicyWeights::from_fn(998, 1, arch, |_, _| 0.01);
    short.tensors[1].data.pop();
    let to_agent: Vec<(&str, Vec<u8>)> = vec![
        ("garbage weights", b"\xff\xff\xff\x07".to_vec()),
        // Leads with the next version's varint (one byte below 128), whatever this build speaks.
        ("weights of another protocol version", vec![u8::try_from(PROTOCOL_VERSION + 1).unwrap(), 7, 7]),
        ("non-finite weights", raw(Body::PolicyWeights(nan_weights))),
        ("a tensor of the wrong size", raw(Body::PolicyWeights(short))),
        ("the wrong kind on the weights key", wire(Body::TransitionBatch(batch("a0", 2)))),
    ];
    for (_, bytes) in &to_agent {
        at_agent.put(keys.learner_policy(), bytes.clone()).wait().unwrap();
    }
    at_agent.put(keys.agent_ack("a0").unwrap(), b"\x03garbage ack".to_vec()).wait().unwrap();

    // Counted, once each: 9 batches + 2 commands at the learner; 5 weights + 1 ack + 2 commands at
    // the agent.
    let want_learner = to_learner.len() as u64 + 2;
    let want_agent = to_agent.len() as u64 + 1 + 2;
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        let l = metrics.lock().unwrap().as_ref().map_or(0, |m| m.rejected);
        let a = status.lock().unwrap().as_ref().map_or(0, |s| s.rejected_messages);
        if l >= want_learner && a >= want_agent {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "counted {l} of {want_learner} at the learner, {a} of {want_agent} at the agent\n\
             ---- learner\n{}\n---- agent\n{}",
            read(&learner_log),
            read(&agent_log)
        );
        std::thread::sleep(Duration::from_millis(50));
    }

    // Both go on: the agent finishes its episodes, the learner trains on and stops cleanly.
    let st = agent.wait_exit(Duration::from_secs(600));
    assert!(st.success(), "agent exited with {st}\n{}", read(&agent_log));
    let m = metrics.lock().unwrap().clone().unwrap();
    assert!(m.updates > updates_before, "no training after the attack: {m:?}");
    assert!(learner.is_running(), "the learner stopped\n{}", read(&learner_log));
    learner.terminate();
    let st = learner.wait_exit(Duration::from_secs(60));
    assert!(st.success(), "learner exited with {st}\n{}", read(&learner_log));
    let s = status.lock().unwrap().clone().unwrap();
    assert_eq!(m.rejected, want_learner, "learner's count");
    assert_eq!(s.rejected_messages, want_agent, "agent's count");
    assert_eq!(s.rejected_weights, 0, "nothing bad reached the control loop");
    assert_eq!(s.dropped_transitions, 0);

    // Named: each reason in the logs.
    let (ll, al) = (read(&learner_log), read(&agent_log));
    for reason in [
        "malformed message",
        "protocol version mismatch",
        "non-finite value",
        "dimensions obs 3",
        "arrived on the key of agent `a0`",
        "outside the policy range",
        "expected a TransitionBatch message, got TransitionAck",
        "command rejected",
    ] {
        assert!(ll.contains(reason), "learner log lacks {reason:?}\n{ll}");
    }
    assert_eq!(ll.matches("transition batch rejected").count(), to_learner.len(), "{ll}");
    for reason in [
        "rejected policy weights: protocol version mismatch",
        "rejected policy weights: invalid message",
        "expected a PolicyWeights message, got TransitionBatch",
        "rejected ack",
        "rejected command",
    ] {
        assert!(al.contains(reason), "agent log lacks {reason:?}\n{al}");
    }
    assert_eq!(al.matches("rejected policy weights").count(), to_agent.len(), "{al}");
}

/// Everything this test heard from agent `a0`.
#[derive(Default)]
struct Heard {
    status: Option<AgentStatus>,
    /// Every `AgentState` (ζ and the commanded pose of each step), in arrival order.
    states: Vec<kgrl_protocol::AgentState>,
    /// The agent's stream, from its transition batches (what a forger sniffs).
    stream: Option<u64>,
}

/// The agent owns its bounds and its e-stop, with no learner around: weights with another
/// action box, a far-future version, forged training progress and acks are refused by name and
/// counted; weights that are valid but extreme act with ‖ζ‖∞ ≤ 1 and a commanded pose inside the
/// workspace; an e-stop sent in the middle of a flood of large and malformed messages stops the
/// control loop; the link reports no error; the agent exits 0 on `Stop`.
#[test]
fn the_agent_owns_its_bounds_and_its_e_stop_under_attack() {
    use kgrl_protocol::{Command as Cmd, CommandKind, CommandTarget, Phase, TrainingProgress};
    let tmp = tempfile::tempdir().unwrap();
    let agent_ep = format!("tcp/127.0.0.1:{}", kgrl_session::free_loopback_port().unwrap());
    let mut c = kgrl_session::ConnectArgs::connecting(&agent_ep);
    c.prefix = "bounds".into();
    let keys = c.key_space().unwrap();
    let session = c.open_blocking().unwrap();
    let heard: Arc<Mutex<Heard>> = Arc::default();
    let h = heard.clone();
    let _sub = session
        .declare_subscriber("bounds/agent/a0/**")
        .callback(move |x| {
            let Ok(Envelope { body, .. }) = decode(&x.payload().to_bytes()) else { return };
            let mut h = h.lock().unwrap();
            match body {
                Body::AgentStatus(s) => h.status = Some(s),
                Body::AgentState(s) => h.states.push(s),
                Body::TransitionBatch(b) => h.stream = Some(b.stream),
                _ => {}
            }
        })
        .wait()
        .unwrap();

    let agent_log = tmp.path().join("agent.log");
    let log = std::fs::File::create(&agent_log).unwrap();
    let mut agent = Proc::spawn(
        Command::new(bin("robot-agent"))
            .args(["run", "--adapter", "sim2d", "--method", "eu-kgrl", "--agent-id", "a0"])
            .args(["--episodes", "100000", "--rate-hz", "1000", "--state-every", "1"])
            .args(["--status-every-s", "0.1", "--prefix", "bounds", "--listen", &agent_ep])
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log),
    );
    let read = || std::fs::read_to_string(&agent_log).unwrap_or_default();
    let status = || heard.lock().unwrap().status.clone();
    wait_until("the agent's status and stream", Duration::from_secs(120), || {
        status().is_some() && heard.lock().unwrap().stream.is_some()
    });
    let logged = |what: &str| {
        wait_until(&format!("the agent to log {what:?}\n{}", read()), Duration::from_secs(60), || {
            read().contains(what)
        })
    };

    // ---- weights: another action box, a far-future version, then valid but extreme weights --
    let unit = PolicyArchitecture::unit_range(2, 2, &[16, 16], Activation::Relu);
    let mut boxed = unit.clone();
    boxed.action_low = vec![-20.0; 2];
    boxed.action_high = vec![20.0; 2];
    let put_weights =
        |w: PolicyWeights| session.put(keys.learner_policy(), wire(Body::PolicyWeights(w))).wait().unwrap();
    put_weights(PolicyWeights::from_fn(1, 1, boxed, |_, i| (i % 7) as f32 * 0.1));
    logged("carry the action box [-20, 20]");
    put_weights(PolicyWeights::from_fn(1 << 40, 1, unit.clone(), |_, _| 0.1));
    logged("jumps more than");
    // Finite weights whose products overflow: the actor's output is ±1 or NaN, never more.
    put_weights(PolicyWeights::from_fn(1, 1, unit, |_, i| if i % 2 == 0 { 3e38 } else { -3e38 }));
    wait_until("the extreme weights in use", Duration::from_secs(60), || {
        status().is_some_and(|s| s.weight_version == 1)
    });
    let acting_from = heard.lock().unwrap().states.len();

    // ---- forged training progress and ack for the agent's own stream --------------------------
    let stream = heard.lock().unwrap().stream.unwrap();
    let rejected_before = status().unwrap().rejected_messages;
    let ack_key = keys.agent_ack("a0").unwrap();
    let progress =
        TrainingProgress { agent_id: "a0".into(), stream, trained_through: 0, policy_version: 1 << 40 };
    session.put(&ack_key, wire(Body::TrainingProgress(progress))).wait().unwrap();
    let ack =
        TransitionAck { agent_id: "a0".into(), stream, next_expected: 1 << 40, durable_through: 1 << 40 };
    session.put(&ack_key, wire(Body::TransitionAck(ack))).wait().unwrap();
    wait_until("the forged progress and ack counted", Duration::from_secs(30), || {
        status().is_some_and(|s| s.rejected_messages >= rejected_before + 2)
    });
    assert!(read().contains("rejected training progress"), "{}", read());
    assert!(read().contains("rejected ack: next_expected 1099511627776 is past"), "{}", read());

    // Two episodes with the extreme weights.
    wait_until("states under the extreme weights", Duration::from_secs(60), || {
        heard.lock().unwrap().states.len() > acting_from + 600
    });

    // ---- an e-stop in the middle of a flood of large and malformed messages --------------------
    let flood = {
        let session = session.clone();
        let (wkey, ckey) = (keys.learner_policy(), keys.agent_command("a0").unwrap());
        std::thread::spawn(move || {
            let big = vec![0xa5u8; 4 << 20];
            // Blocking puts: every malformed message reaches the agent (Zenoh's default for a
            // put drops it at the sender when the queue is full), so each one must be counted.
            let block = zenoh::qos::CongestionControl::Block;
            for i in 0..40 {
                session.put(&wkey, big.clone()).congestion_control(block).wait().unwrap();
                session.put(&ckey, vec![i as u8; 3000]).congestion_control(block).wait().unwrap();
            }
        })
    };
    std::thread::sleep(Duration::from_millis(100));
    let estop = Cmd { target: CommandTarget::Agent("a0".into()), kind: CommandKind::EStop };
    // Sent as `kgrl operator` sends it: real-time priority, unbatched (at the default priority it
    // queues behind the flood's 4 MiB puts and can be dropped at this sender).
    session
        .put(keys.agent_command("a0").unwrap(), wire(Body::Command(estop)))
        .priority(zenoh::qos::Priority::RealTime)
        .express(true)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .unwrap();
    wait_until("the e-stop through the flood", Duration::from_secs(30), || {
        status().is_some_and(|s| s.phase == Phase::EStopped)
    });
    flood.join().unwrap();
    // Nothing is commanded after the e-stop: no new step states once the last queued ones are out.
    std::thread::sleep(Duration::from_millis(500));
    let after_estop = heard.lock().unwrap().states.len();
    std::thread::sleep(Duration::from_secs(1));
    assert_eq!(heard.lock().unwrap().states.len(), after_estop, "steps were commanded after the e-stop");

    // ---- what acted: ‖ζ‖∞ ≤ 1 and the commanded pose within the workspace --------------------
    {
        let h = heard.lock().unwrap();
        let acted = &h.states[acting_from..];
        assert!(acted.len() > 600);
        let worst = acted.iter().flat_map(|s| s.zeta.iter()).fold(0.0f64, |m, z| m.max(z.abs()));
        assert!(worst <= 1.0, "‖ζ‖∞ = {worst}");
        // The 2-D scene's null trajectory spans x ∈ [0, 0.47], y ∈ [0.09, 0.70]; the workspace
        // adds 1 m on each side.
        for s in acted {
            let (x, y) = (s.commanded_pose[0], s.commanded_pose[1]);
            assert!((-1.01..=1.48).contains(&x) && (-0.92..=1.71).contains(&y), "commanded ({x}, {y})");
        }
    }

    // ---- Stop: the agent exits 0; its link never erred ----------------------------------------
    let stop = Cmd { target: CommandTarget::All, kind: CommandKind::Stop };
    session.put(keys.command_all(), wire(Body::Command(stop))).wait().unwrap();
    let st = agent.wait_exit(Duration::from_secs(60));
    assert!(st.success(), "agent exited with {st}\n{}", read());
    let s = status().unwrap();
    assert_eq!(s.rejected_weights, 2, "the box and the version jump: {s:?}");
    // The extreme weights' outputs that came out NaN were zeroed on the control thread, and
    // counted in the status.
    assert!(s.corrected_actions > 0, "{s:?}");
    assert_eq!((s.link_errors, s.last_link_error.as_deref()), (0, None), "{s:?}");
    assert!(s.rejected_messages >= rejected_before + 2 + 40, "the malformed commands counted: {s:?}");
}

/// The same refusals for an attacker that is not this project's code: the `eclipse-zenoh` Python
/// client with a postcard encoder of its own (`tests/attack/forge.py`, written from the message
/// definitions). Its weights with a ±20 box and of version 2⁴⁰ are refused by name, its e-stop and
/// stop are obeyed (the default mode trusts every process on the host: README, "Security and
/// fault tests").
#[test]
fn an_independent_client_is_refused_and_obeyed_the_same_way() {
    let tmp = tempfile::tempdir().unwrap();
    let agent_ep = format!("tcp/127.0.0.1:{}", kgrl_session::free_loopback_port().unwrap());
    let agent_log = tmp.path().join("agent.log");
    let log = std::fs::File::create(&agent_log).unwrap();
    let mut agent = Proc::spawn(
        Command::new(bin("robot-agent"))
            .args(["run", "--adapter", "sim2d", "--agent-id", "a0", "--episodes", "100000"])
            .args(["--rate-hz", "1000", "--state-every", "0", "--free-running", "--prefix", "indep"])
            .args(["--listen", &agent_ep])
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log),
    );
    let read = || std::fs::read_to_string(&agent_log).unwrap_or_default();
    wait_until("the agent's first episodes", Duration::from_secs(120), || read().contains("episode 10/"));
    let root = kgrl_tests::repo_root();
    // One step a run, each awaited in the agent's log: the agent takes weights at episode
    // boundaries from a latest-only slot, so a second push must not overtake the first.
    let forge = |step: &str| {
        let out = Command::new(root.join(".venv/bin/python"))
            .arg(root.join("tests/attack/forge.py"))
            .args(["--connect", &agent_ep, "--prefix", "indep", "--agent", "a0", step])
            .output()
            .expect("running tests/attack/forge.py with the venv's python (scripts/setup.sh installs eclipse-zenoh)");
        assert!(out.status.success(), "forge.py {step}: {}", String::from_utf8_lossy(&out.stderr));
    };
    let logged = |what: &str| {
        wait_until(&format!("the agent to log {what:?}\n{}", read()), Duration::from_secs(60), || {
            read().contains(what)
        })
    };
    forge("box-weights");
    logged("rejected weights: policy weights carry the action box [-20, 20] in dimension 0");
    forge("jump-weights");
    logged("rejected weights: policy weights version 1099511627776 jumps more than 1048576");
    forge("estop");
    logged("operator: EMERGENCY STOP");
    forge("stop");
    let st = agent.wait_exit(Duration::from_secs(60));
    assert!(st.success(), "agent exited with {st}\n{}", read());
    let log = read();
    for expected in [
        "rejected weights: policy weights carry the action box [-20, 20] in dimension 0",
        "rejected weights: policy weights version 1099511627776 jumps more than 1048576",
        "operator: EMERGENCY STOP",
        "stopping on the operator's request",
    ] {
        assert!(log.contains(expected), "agent log lacks {expected:?}\n{log}");
    }
    assert!(
        !log.contains("trailing bytes") && !log.contains("malformed"),
        "the two encoders disagree\n{log}"
    );
}
