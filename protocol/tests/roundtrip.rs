//! Round-trip property tests for every message, and rejection tests for each kind of bad input.

use kgrl_protocol::*;
use proptest::collection::vec;
use proptest::prelude::*;

fn id() -> impl Strategy<Value = String> {
    "[a-z][a-z0-9_-]{0,11}"
}

fn f32s(n: usize) -> impl Strategy<Value = Vec<f32>> {
    vec(-1e4f32..1e4, n)
}

fn header() -> impl Strategy<Value = Header> {
    (id(), any::<u64>(), any::<u64>()).prop_map(|(sender, seq, stamp_ns)| Header {
        version: PROTOCOL_VERSION,
        sender,
        seq,
        stamp_ns,
    })
}

fn reward_terms() -> impl Strategy<Value = RewardTerms> {
    (-10f32..0.0, -10f32..0.0, -10f32..0.0, -50f32..200.0)
        .prop_map(|(action, obstacle, force, terminal)| RewardTerms { action, obstacle, force, terminal })
}

fn transition_batch() -> impl Strategy<Value = TransitionBatch> {
    (id(), 1usize..20, 1usize..7, 1usize..5, any::<u32>()).prop_flat_map(|(agent_id, od, ad, n, seq0)| {
        vec((f32s(od), f32s(ad), reward_terms(), f32s(od), any::<bool>(), any::<bool>(), 1u32..500), n)
            .prop_map(move |rows| TransitionBatch {
                agent_id: agent_id.clone(),
                stream: 1_765_000_000_000_000_000 + seq0 as u64,
                oldest_kept: seq0 as u64 / 2,
                obs_dim: od as u32,
                act_dim: ad as u32,
                transitions: rows
                    .into_iter()
                    .enumerate()
                    .map(|(i, (obs, action, terms, next_obs, terminated, truncated, step))| Transition {
                        seq: seq0 as u64 + i as u64,
                        episode_id: 3,
                        step,
                        obs,
                        action,
                        reward: terms.total(),
                        terms,
                        next_obs,
                        terminated,
                        truncated,
                    })
                    .collect(),
            })
    })
}

fn method() -> impl Strategy<Value = Method> {
    prop::sample::select(Method::ALL.to_vec())
}

fn episode_summary() -> impl Strategy<Value = EpisodeSummary> {
    (
        id(),
        any::<u64>(),
        method(),
        vec(-1e3f64..1e3, 5),
        any::<bool>(),
        1u32..451,
        vec(-1f64..1.0, 2),
        any::<bool>(),
    )
        .prop_map(|(agent_id, episode_id, method, c, success, length, target, sim)| EpisodeSummary {
            agent_id,
            episode_id,
            method,
            episode_return: c[0],
            success,
            success_source: if sim { SuccessSource::Automatic } else { SuccessSource::Operator },
            action_cost: c[1],
            obstacle_cost: c[2],
            force_cost: c[3],
            terminal_reward: c[4],
            length,
            truncated: !success,
            target_estimate: target.clone(),
            true_target: sim.then(|| target.iter().map(|x| x + 0.01).collect()),
            policy_version: episode_id / 2,
            restricted_zone_entries: 0,
            null_space_fallback: sim && success,
            rng_word_pos: (episode_id as u128) << 40 | length as u128,
        })
}

fn policy_weights() -> impl Strategy<Value = PolicyWeights> {
    (1u32..5, 1u32..4, vec(1u32..6, 0..3), any::<u64>(), any::<bool>()).prop_flat_map(
        |(od, ad, hidden, version, relu)| {
            let arch = PolicyArchitecture {
                obs_dim: od,
                act_dim: ad,
                hidden,
                activation: if relu { Activation::Relu } else { Activation::Tanh },
                action_low: vec![-1.0; ad as usize],
                action_high: vec![1.0; ad as usize],
            };
            let shapes = arch.expected_tensors();
            let data: Vec<_> =
                shapes.iter().map(|(_, s)| f32s(s.iter().map(|&d| d as usize).product())).collect();
            data.prop_map(move |data| {
                let tensors = shapes
                    .iter()
                    .zip(data)
                    .map(|((name, shape), data)| NamedTensor {
                        name: name.clone(),
                        shape: shape.clone(),
                        data,
                    })
                    .collect();
                PolicyWeights::new(version, version * 8, arch.clone(), tensors)
            })
        },
    )
}

/// Random symmetric PSD 6×6: `L Lᵀ` with random `L`.
fn covariance6() -> impl Strategy<Value = Vec<f64>> {
    vec(-0.1f64..0.1, 36).prop_map(|l| {
        let mut c = vec![0.0; 36];
        for i in 0..6 {
            for j in 0..6 {
                c[i * 6 + j] = (0..6).map(|k| l[i * 6 + k] * l[j * 6 + k]).sum();
            }
        }
        // Make the product exactly symmetric, as a sender must.
        for i in 0..6 {
            for j in 0..i {
                c[j * 6 + i] = c[i * 6 + j];
            }
        }
        c
    })
}

fn unit_quaternion() -> impl Strategy<Value = [f64; 4]> {
    vec(-1f64..1.0, 4)
        .prop_filter("non-degenerate", |q| q.iter().map(|x| x * x).sum::<f64>() > 1e-3)
        .prop_map(|q| {
            let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
            [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
        })
}

fn pose() -> impl Strategy<Value = PoseWithCovariance> {
    (id(), any::<u64>(), vec(-2f64..2.0, 3), unit_quaternion(), covariance6(), 1u32..100, id(), id())
        .prop_map(|(frame_id, stamp_ns, p, orientation, covariance, frames_used, camera_id, object_id)| {
            PoseWithCovariance {
                frame_id,
                stamp_ns,
                position: [p[0], p[1], p[2]],
                orientation,
                covariance,
                frames_used,
                camera_id,
                object_id,
            }
        })
}

fn phase() -> impl Strategy<Value = Phase> {
    prop::sample::select(vec![
        Phase::Idle,
        Phase::WaitingForTarget,
        Phase::Running,
        Phase::Paused,
        Phase::EStopped,
        Phase::Fault,
    ])
}

fn agent_state() -> impl Strategy<Value = AgentState> {
    (id(), any::<u64>(), any::<u32>(), prop_oneof![Just(2usize), Just(6usize)], phase(), any::<bool>())
        .prop_flat_map(|(agent_id, episode_id, step, o, phase, has_wrench)| {
            (vec(-1f64..1.0, o), vec(-1f64..1.0, o), vec(-1f64..1.0, o), vec(-50f64..50.0, 6)).prop_map(
                move |(pose, commanded_pose, zeta, w)| AgentState {
                    agent_id: agent_id.clone(),
                    episode_id,
                    step,
                    pose,
                    commanded_pose,
                    wrench: has_wrench.then(|| [w[0], w[1], w[2], w[3], w[4], w[5]]),
                    zeta,
                    phase,
                },
            )
        })
}

fn agent_status() -> impl Strategy<Value = AgentStatus> {
    (
        id(),
        phase(),
        method(),
        0f64..2000.0,
        any::<u64>(),
        proptest::option::of(0f64..1e4),
        any::<bool>(),
        any::<bool>(),
    )
        .prop_map(|(agent_id, phase, method, rate, n, age, fallback, link)| AgentStatus {
            agent_id,
            phase,
            method,
            loop_rate_hz: rate,
            deadline_misses: n % 7,
            weight_version: n,
            weight_age_s: age,
            null_space_fallback: fallback,
            learner_link: if link { LinkState::Connected } else { LinkState::Disconnected },
            episodes_done: n / 3,
            unacked_transitions: n % 11,
            dropped_transitions: 0,
            rejected_weights: 1,
            corrected_actions: n % 13,
            rejected_messages: n % 5,
            fault: (phase == Phase::Fault).then(|| "robot state is stale".to_string()),
            link_errors: n % 3,
            last_link_error: (n % 3 > 0).then(|| "refusing to send an invalid message".to_string()),
        })
}

fn robot_state_report() -> impl Strategy<Value = RobotStateReport> {
    (
        id(),
        1usize..=6,
        vec(-10f64..10.0, 12),
        any::<bool>(),
        0f64..1e6,
        any::<u64>(),
        any::<bool>(),
        (any::<u64>(), 0f64..1e3),
    )
        .prop_map(|(robot_id, o, v, has_wrench, t, seq, fault, (reflexes, reflex_force_n))| {
            RobotStateReport {
                robot_id,
                pose: v[..o].to_vec(),
                velocity: v[6..6 + o].to_vec(),
                wrench: has_wrench.then(|| [v[0], v[1], v[2], v[3], v[4], v[5]]),
                controller_time_s: t,
                last_target_seq: seq,
                fault: fault.then(|| "protective stop".to_string()),
                reflexes,
                reflex_force_n,
            }
        })
}

fn target_pose() -> impl Strategy<Value = TargetPose> {
    (id(), any::<u64>(), vec(-10f64..10.0, 1..=6), any::<u64>())
        .prop_map(|(robot_id, seq, pose, reflexes_seen)| TargetPose { robot_id, seq, pose, reflexes_seen })
}

fn pose7() -> impl Strategy<Value = [f64; 7]> {
    (vec(-2f64..2.0, 3), unit_quaternion()).prop_map(|(p, q)| [p[0], p[1], p[2], q[0], q[1], q[2], q[3]])
}

fn camera_image() -> impl Strategy<Value = CameraImage> {
    (
        id(),
        1u32..40,
        1u32..30,
        1e-3f64..=1.0,
        pose7(),
        vec((id(), vec((0f32..100.0, 0f32..100.0), 0..20), pose7(), covariance6()), 0..3),
    )
        .prop_map(|(camera_id, width, height, scale, robot_t_camera, dets)| CameraImage {
            camera_id,
            stamp_ns: 1,
            width,
            height,
            mono8: (0..width * height).map(|i| (i % 251) as u8).collect(),
            scale,
            k: [300.0, 0.0, 20.0, 0.0, 300.0, 15.0, 0.0, 0.0, 1.0],
            frame_id: "robot_base".into(),
            robot_t_camera,
            detections: dets
                .into_iter()
                .map(|(object_id, pts, camera_t_object, covariance)| ImageDetection {
                    object_id,
                    points: pts.into_iter().map(|(u, v)| [u, v]).collect(),
                    camera_t_object,
                    covariance,
                })
                .collect(),
        })
}

fn visual_shape() -> impl Strategy<Value = VisualShape> {
    prop_oneof![
        vec(1e-4f64..1.0, 3).prop_map(|h| VisualShape::Box { half_extents: [h[0], h[1], h[2]] }),
        vec(1e-4f64..1.0, 3).prop_map(|a| VisualShape::Ellipsoid { semi_axes: [a[0], a[1], a[2]] }),
        (1e-4f64..1.0, 1e-4f64..1.0)
            .prop_map(|(radius, half_length)| VisualShape::Cylinder { radius, half_length }),
        (1e-4f64..1.0, 0f64..1.0)
            .prop_map(|(radius, half_length)| VisualShape::Capsule { radius, half_length }),
        (3usize..30).prop_flat_map(|n| {
            (vec(f32s(3), n), vec(vec(0u32..n as u32, 3), 1..20)).prop_map(|(v, t)| VisualShape::Mesh {
                vertices: v.iter().map(|p| [p[0], p[1], p[2]]).collect(),
                triangles: t.iter().map(|t| [t[0], t[1], t[2]]).collect(),
            })
        }),
    ]
}

fn robot_model() -> impl Strategy<Value = RobotModel> {
    let visual = (pose7(), vec(0f32..=1.0, 4), visual_shape()).prop_map(|(pose_in_link, c, shape)| {
        LinkVisual { pose_in_link, rgba: [c[0], c[1], c[2], c[3]], shape }
    });
    (id(), vec(vec(visual, 0..3), 1..5)).prop_map(|(robot_id, links)| RobotModel {
        robot_id,
        links: links
            .into_iter()
            .enumerate()
            .map(|(i, visuals)| RobotLink { name: format!("link{i}"), visuals })
            .collect(),
    })
}

fn robot_link_poses() -> impl Strategy<Value = RobotLinkPoses> {
    (id(), 0f64..1e6, vec(pose7(), 0..30)).prop_map(|(robot_id, controller_time_s, poses)| RobotLinkPoses {
        robot_id,
        controller_time_s,
        poses,
    })
}

fn vision_status() -> impl Strategy<Value = VisionStatus> {
    let outcome = prop_oneof![
        Just(VisionOutcome::Estimated),
        "[a-z ]{1,30}".prop_map(|reason| VisionOutcome::NoEstimate { reason }),
    ];
    (id(), id(), any::<u64>(), any::<u64>(), outcome, 0u64..1000, 0u64..1000, any::<u64>(), any::<u32>())
        .prop_map(|(camera_id, object_id, frame_stamp_ns, frame_index, outcome, a, b, last, latency_us)| {
            VisionStatus {
                camera_id,
                object_id,
                frame_stamp_ns,
                frame_index,
                outcome,
                frames_total: a.max(b),
                frames_rejected: a.min(b),
                last_estimate_stamp_ns: last,
                latency_us,
            }
        })
}

fn command() -> impl Strategy<Value = Command> {
    let target = prop_oneof![Just(CommandTarget::All), id().prop_map(CommandTarget::Agent)];
    let kind = prop_oneof![
        Just(CommandKind::Start),
        Just(CommandKind::Stop),
        any::<bool>().prop_map(CommandKind::PauseTraining),
        (any::<u64>(), any::<bool>())
            .prop_map(|(episode_id, success)| CommandKind::Label { episode_id, success }),
        (any::<u64>(), -100f64..100.0)
            .prop_map(|(episode_id, reward)| CommandKind::ManualReward { episode_id, reward }),
        Just(CommandKind::EStop),
        Just(CommandKind::Discard),
    ];
    (target, kind).prop_map(|(target, kind)| Command { target, kind })
}

fn learner_metrics() -> impl Strategy<Value = LearnerMetrics> {
    (any::<u64>(), vec(-1e3f64..1e3, 6)).prop_map(|(n, v)| LearnerMetrics {
        updates: n,
        transitions: n / 2,
        rejected: 0,
        critic_loss: v[0],
        actor_loss: v[1],
        ent_coef: v[2].abs(),
        ent_coef_loss: v[3],
        buffer_len: n % 1000,
        buffer_capacity: 1_000_000,
        update_to_data: v[4].abs(),
        policy_version: n / 8,
        updates_per_s: v[5].abs(),
        fault: (n % 4 == 0).then(|| "critic loss is NaN at update 7".to_string()),
    })
}

fn matrix(rows: usize, cols: usize) -> impl Strategy<Value = Matrix> {
    vec(-1f64..1.0, rows * cols).prop_map(move |d| Matrix::new(rows as u32, cols as u32, d))
}

fn primitive_summary() -> impl Strategy<Value = PrimitiveSummary> {
    (id(), method(), 1usize..4, 2usize..6).prop_flat_map(|(agent_id, method, o, n)| {
        let d = 1 + o;
        (
            vec(matrix(n, d), 2..4),
            vec((0f64..1.0, vec(-1f64..1.0, d)), 1..3),
            matrix(n, o),
            matrix(n * o, o),
            matrix(n + 1, o),
            matrix(n + 1, o),
            matrix((n + 1) * o, o),
        )
            .prop_map(move |(demos, comps, mean, cov, null, bound, map)| PrimitiveSummary {
                agent_id: agent_id.clone(),
                method,
                output_dim: o as u32,
                demos,
                gmm: comps
                    .into_iter()
                    .map(|(w, m)| {
                        let mut c = vec![0.0; d * d];
                        for i in 0..d {
                            c[i * d + i] = 0.5 + w;
                        }
                        GmmComponent { weight: w, mean: m, covariance: Matrix::new(d as u32, d as u32, c) }
                    })
                    .collect(),
                reference_mean: mean,
                reference_cov: cov,
                null_trajectory: null,
                exploration_bound: bound,
                exploration_map: map,
                t_s: n as u32,
            })
    })
}

fn agent_run_config() -> impl Strategy<Value = AgentRunConfig> {
    (id(), method(), 1u32..33, 1u32..9, any::<u64>(), 1u32..500, any::<bool>(), 1e-6f64..1e-2, any::<u64>())
        .prop_map(|(agent_id, method, obs_dim, act_dim, seed, t_s, eval, var, digest)| AgentRunConfig {
            agent_id,
            method,
            adapter: "sim2d".into(),
            act_mode: if eval { ActionMode::Deterministic } else { ActionMode::Stochastic },
            loop_seed: seed,
            obs_dim,
            act_dim,
            horizon: 450,
            primitive: PrimitiveParams {
                lambda: 50.0,
                beta: 200.0,
                length_scale: 0.1,
                h: 0,
                gmm_components: 5,
                gmm_seed: seed,
                t_s,
                c_mod: 40.0,
                sigma_e: eval.then_some([var, 0.1 * var, 0.1 * var, 2.0 * var]),
            },
            demos_source: "robot-agent/data/sim2d".into(),
            demos_count: 9,
            demos_digest: digest,
            null_trajectory_digest: !digest,
            state_every: 1,
            rate_hz: (!eval).then_some(100.0),
            weight_staleness_s: eval.then_some(2.5),
        })
}

fn body() -> impl Strategy<Value = Body> {
    prop_oneof![
        transition_batch().prop_map(Body::TransitionBatch),
        (id(), any::<u64>(), any::<u64>(), any::<u64>()).prop_map(|(agent_id, stream, a, b)| {
            Body::TransitionAck(TransitionAck {
                agent_id,
                stream,
                next_expected: a.max(b),
                durable_through: a.min(b),
            })
        }),
        (id(), any::<u64>(), any::<u64>(), any::<u64>()).prop_map(
            |(agent_id, stream, trained_through, policy_version)| {
                Body::TrainingProgress(TrainingProgress { agent_id, stream, trained_through, policy_version })
            }
        ),
        episode_summary().prop_map(Body::EpisodeSummary),
        policy_weights().prop_map(Body::PolicyWeights),
        pose().prop_map(Body::PoseWithCovariance),
        agent_state().prop_map(Body::AgentState),
        agent_status().prop_map(Body::AgentStatus),
        command().prop_map(Body::Command),
        learner_metrics().prop_map(Body::LearnerMetrics),
        primitive_summary().prop_map(Body::PrimitiveSummary),
        robot_state_report().prop_map(Body::RobotStateReport),
        target_pose().prop_map(Body::TargetPose),
        vision_status().prop_map(Body::VisionStatus),
        (2u32..1000, 1u32..100_000)
            .prop_map(|(frames, timeout_ms)| Body::EstimateRequest(EstimateRequest { frames, timeout_ms })),
        agent_run_config().prop_map(Body::AgentRunConfig),
        robot_model().prop_map(Body::RobotModel),
        robot_link_poses().prop_map(Body::RobotLinkPoses),
        camera_image().prop_map(Body::CameraImage),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn every_message_round_trips(h in header(), b in body()) {
        let msg = Envelope::new(h, b);
        let bytes = encode(&msg).expect("valid message encodes");
        let back = decode(&bytes).expect("decodes");
        prop_assert_eq!(&back, &msg);
        prop_assert_eq!(decode_body(&bytes, msg.body.kind()).unwrap(), msg);
    }

    #[test]
    fn truncated_or_extended_bytes_are_rejected(h in header(), b in body(), cut in 1usize..64, extra in 1usize..8) {
        let bytes = encode(&Envelope::new(h, b)).unwrap();
        let cut = cut.min(bytes.len());
        prop_assert!(decode(&bytes[..bytes.len() - cut]).is_err());
        let mut longer = bytes.clone();
        longer.extend(std::iter::repeat_n(0u8, extra));
        prop_assert_eq!(decode(&longer), Err(DecodeError::TrailingBytes(extra)));
    }
}

// ---------------------------------------------------------------------------------------------
// Rejections, one per kind of bad input
// ---------------------------------------------------------------------------------------------

fn sample<T: std::fmt::Debug>(s: impl Strategy<Value = T>) -> T {
    use proptest::strategy::ValueTree;
    let mut runner = proptest::test_runner::TestRunner::deterministic();
    s.new_tree(&mut runner).unwrap().current()
}

fn envelope(body: Body) -> Envelope {
    Envelope::new(Header::new("tester", 1), body)
}

/// Encodes without validation (as a faulty or malicious sender would) and decodes.
fn decode_bad(body: Body) -> DecodeError {
    let bytes = encode_unvalidated(&envelope(body)).unwrap();
    decode(&bytes).expect_err("a bad message must be refused")
}

#[test]
fn version_mismatch_names_both_versions() {
    let mut msg = envelope(Body::Command(Command { target: CommandTarget::All, kind: CommandKind::Stop }));
    msg.header.version = PROTOCOL_VERSION + 1;
    let bytes = encode_unvalidated(&msg).unwrap();
    let err = decode(&bytes).unwrap_err();
    assert_eq!(err, DecodeError::VersionMismatch { expected: PROTOCOL_VERSION, found: PROTOCOL_VERSION + 1 });
    let text = err.to_string();
    assert!(
        text.contains(&PROTOCOL_VERSION.to_string()) && text.contains(&(PROTOCOL_VERSION + 1).to_string()),
        "{text}"
    );
    assert!(matches!(encode(&msg), Err(EncodeError::WrongVersion { .. })));
}

/// A `TransitionAck` of stream 0 with nothing durable yet.
fn ack(agent_id: &str, next_expected: u64) -> Body {
    Body::TransitionAck(TransitionAck {
        agent_id: agent_id.into(),
        stream: 0,
        next_expected,
        durable_through: 0,
    })
}

#[test]
fn an_ack_cannot_call_durable_what_it_has_not_received() {
    let body = Body::TransitionAck(TransitionAck {
        agent_id: "a0".into(),
        stream: 7,
        next_expected: 10,
        durable_through: 11,
    });
    let bytes = encode_unvalidated(&envelope(body)).unwrap();
    let e = decode(&bytes).unwrap_err().to_string();
    assert!(e.contains("transition_ack.durable_through") && e.contains("next_expected 10"), "{e}");
}

#[test]
fn garbage_and_empty_input_are_malformed() {
    assert!(matches!(decode(&[]), Err(DecodeError::Malformed(_))));
    let bytes = encode(&envelope(ack("a", 3))).unwrap();
    let mut bad = bytes.clone();
    // The agent id's length prefix (before `a`, stream 0, next 3, durable 0) now points far past
    // the end of the input.
    let pos = bad.len() - 5;
    bad[pos] = 0x7f;
    assert!(decode(&bad).is_err());
}

#[test]
fn wrong_kind_is_named() {
    let bytes = encode(&envelope(ack("a", 3))).unwrap();
    assert_eq!(
        decode_body(&bytes, "PolicyWeights"),
        Err(DecodeError::UnexpectedKind { expected: "PolicyWeights", found: "TransitionAck" })
    );
}

#[test]
fn non_finite_transition_values_are_rejected() {
    let mut b = sample(transition_batch());
    b.transitions[0].obs[0] = f32::NAN;
    match decode_bad(Body::TransitionBatch(b.clone())) {
        DecodeError::Invalid(ValidationError::NonFinite { field, index: 0 }) => {
            assert_eq!(field, "transition.obs")
        }
        e => panic!("{e:?}"),
    }
    b.transitions[0].obs[0] = 0.0;
    b.transitions[0].reward = f32::INFINITY;
    assert!(matches!(
        decode_bad(Body::TransitionBatch(b)),
        DecodeError::Invalid(ValidationError::NonFinite { .. })
    ));
}

#[test]
fn mismatched_transition_shapes_are_rejected() {
    let mut b = sample(transition_batch());
    b.transitions[0].action.push(0.5);
    match decode_bad(Body::TransitionBatch(b)) {
        DecodeError::Invalid(ValidationError::ShapeMismatch { field, expected, found }) => {
            assert!(field.ends_with(".action"), "{field}");
            assert_eq!(found, expected + 1);
        }
        e => panic!("{e:?}"),
    }
    let mut b = sample(transition_batch());
    b.transitions.clear();
    assert!(matches!(
        decode_bad(Body::TransitionBatch(b)),
        DecodeError::Invalid(ValidationError::Empty { .. })
    ));
}

#[test]
fn non_monotone_transition_sequence_is_rejected() {
    let mut b = sample(transition_batch());
    let t = b.transitions[0].clone();
    b.transitions.push(t);
    assert!(matches!(
        decode_bad(Body::TransitionBatch(b)),
        DecodeError::Invalid(ValidationError::Invalid { .. })
    ));
}

#[test]
fn non_symmetric_covariance_is_rejected() {
    let mut p = sample(pose());
    p.covariance[1] += 1e-3;
    assert!(matches!(
        decode_bad(Body::PoseWithCovariance(p)),
        DecodeError::Invalid(ValidationError::NotSymmetric { .. })
    ));
}

#[test]
fn non_psd_covariance_is_rejected() {
    let mut p = sample(pose());
    p.covariance = vec![0.0; 36];
    for i in 0..6 {
        p.covariance[i * 6 + i] = 1e-4;
    }
    p.covariance[2 * 6 + 2] = -1e-4;
    match decode_bad(Body::PoseWithCovariance(p)) {
        DecodeError::Invalid(ValidationError::NotPsd { min_eigenvalue, .. }) => {
            assert!((min_eigenvalue + 1e-4).abs() < 1e-12, "{min_eigenvalue}")
        }
        e => panic!("{e:?}"),
    }
    // Symmetric, positive diagonal, but indefinite (off-diagonal too large).
    let mut p = sample(pose());
    p.covariance = vec![0.0; 36];
    for i in 0..6 {
        p.covariance[i * 6 + i] = 1.0;
    }
    p.covariance[1] = 2.0;
    p.covariance[6] = 2.0;
    assert!(matches!(
        decode_bad(Body::PoseWithCovariance(p)),
        DecodeError::Invalid(ValidationError::NotPsd { .. })
    ));
}

#[test]
fn wrong_covariance_size_is_rejected() {
    let mut p = sample(pose());
    p.covariance.truncate(9);
    assert!(matches!(
        decode_bad(Body::PoseWithCovariance(p)),
        DecodeError::Invalid(ValidationError::ShapeMismatch { expected: 36, found: 9, .. })
    ));
}

#[test]
fn non_unit_quaternion_is_rejected() {
    let mut p = sample(pose());
    p.orientation = [0.0, 0.0, 0.0, 1.1];
    assert!(matches!(
        decode_bad(Body::PoseWithCovariance(p)),
        DecodeError::Invalid(ValidationError::NotUnitQuaternion { .. })
    ));
}

#[test]
fn corrupted_policy_weights_are_rejected() {
    let w = sample(policy_weights());
    let mut bad = w.clone();
    bad.tensors[0].data[0] += 1.0;
    assert!(matches!(
        decode_bad(Body::PolicyWeights(bad)),
        DecodeError::Invalid(ValidationError::ChecksumMismatch { .. })
    ));
    let mut bad = w.clone();
    bad.tensors[0].shape[0] += 1;
    bad.checksum = bad.compute_checksum();
    assert!(matches!(
        decode_bad(Body::PolicyWeights(bad)),
        DecodeError::Invalid(ValidationError::BadTensor { .. })
    ));
    let mut bad = w.clone();
    bad.tensors.pop();
    bad.checksum = bad.compute_checksum();
    assert!(matches!(
        decode_bad(Body::PolicyWeights(bad)),
        DecodeError::Invalid(ValidationError::ShapeMismatch { .. })
    ));
    let mut bad = w;
    bad.tensors[0].data[0] = f32::NAN;
    bad.checksum = bad.compute_checksum();
    assert!(matches!(
        decode_bad(Body::PolicyWeights(bad)),
        DecodeError::Invalid(ValidationError::NonFinite { .. })
    ));
}

#[test]
fn bad_ids_are_rejected() {
    let mut msg = envelope(ack("a/b", 0));
    assert!(matches!(encode(&msg), Err(EncodeError::Invalid(ValidationError::Invalid { .. }))));
    msg.body = ack("a", 0);
    msg.header.sender = String::new();
    let bytes = encode_unvalidated(&msg).unwrap();
    assert!(matches!(decode(&bytes), Err(DecodeError::Invalid(ValidationError::Invalid { .. }))));
}

#[test]
fn non_finite_command_and_episode_values_are_rejected() {
    let c = Command {
        target: CommandTarget::All,
        kind: CommandKind::ManualReward { episode_id: 1, reward: f64::NAN },
    };
    assert!(matches!(decode_bad(Body::Command(c)), DecodeError::Invalid(ValidationError::NonFinite { .. })));
    let mut e = sample(episode_summary());
    e.episode_return = f64::NEG_INFINITY;
    assert!(matches!(
        decode_bad(Body::EpisodeSummary(e)),
        DecodeError::Invalid(ValidationError::NonFinite { .. })
    ));
}

#[test]
fn jacobi_eigenvalues_match_an_analytic_case() {
    // [[2,1],[1,2]] has eigenvalues 1 and 3.
    let mut e = validate::symmetric_eigenvalues(&[2.0, 1.0, 1.0, 2.0], 2);
    e.sort_by(f64::total_cmp);
    assert!((e[0] - 1.0).abs() < 1e-12 && (e[1] - 3.0).abs() < 1e-12, "{e:?}");
}

#[test]
fn bad_robot_messages_are_rejected() {
    let good = RobotStateReport {
        robot_id: "r0".into(),
        pose: vec![0.1, 0.2],
        velocity: vec![0.0, 0.0],
        wrench: None,
        controller_time_s: 1.0,
        last_target_seq: 3,
        fault: None,
        reflexes: 0,
        reflex_force_n: 0.0,
    };
    let mut r = good.clone();
    r.pose[1] = f64::NAN;
    assert!(matches!(
        decode_bad(Body::RobotStateReport(r)),
        DecodeError::Invalid(ValidationError::NonFinite { ref field, index: 1 }) if field == "robot_state.pose"
    ));
    let mut r = good.clone();
    r.velocity.pop();
    assert!(matches!(
        decode_bad(Body::RobotStateReport(r)),
        DecodeError::Invalid(ValidationError::ShapeMismatch { expected: 2, found: 1, .. })
    ));
    let mut r = good.clone();
    r.pose = vec![0.0; 7];
    r.velocity = vec![0.0; 7];
    assert!(matches!(
        decode_bad(Body::RobotStateReport(r)),
        DecodeError::Invalid(ValidationError::Invalid { ref field, .. }) if field == "robot_state.pose"
    ));
    let mut r = good.clone();
    r.reflex_force_n = -1.0;
    assert!(matches!(
        decode_bad(Body::RobotStateReport(r)),
        DecodeError::Invalid(ValidationError::Invalid { ref field, .. }) if field == "robot_state.reflex_force_n"
    ));
    let mut r = good.clone();
    r.reflex_force_n = f64::NAN;
    assert!(matches!(
        decode_bad(Body::RobotStateReport(r)),
        DecodeError::Invalid(ValidationError::NonFinite { ref field, .. }) if field == "robot_state.reflex_force_n"
    ));
    let t = TargetPose { robot_id: "r0".into(), seq: 1, pose: vec![], reflexes_seen: 0 };
    assert!(matches!(decode_bad(Body::TargetPose(t)), DecodeError::Invalid(ValidationError::Empty { .. })));
    let t = TargetPose { robot_id: "r0".into(), seq: 1, pose: vec![f64::INFINITY], reflexes_seen: 0 };
    assert!(matches!(
        decode_bad(Body::TargetPose(t)),
        DecodeError::Invalid(ValidationError::NonFinite { .. })
    ));
}

#[test]
fn a_fault_outside_the_fault_phase_is_rejected() {
    let mut s = sample(agent_status());
    s.phase = Phase::Running;
    s.fault = Some("stale".into());
    assert!(matches!(
        decode_bad(Body::AgentStatus(s)),
        DecodeError::Invalid(ValidationError::Invalid { ref field, .. }) if field == "agent_status.fault"
    ));
}

#[test]
fn vision_status_and_estimate_requests_are_validated() {
    let status = VisionStatus {
        camera_id: "cam0".into(),
        object_id: "board".into(),
        frame_stamp_ns: 1,
        frame_index: 0,
        outcome: VisionOutcome::NoEstimate { reason: String::new() },
        frames_total: 1,
        frames_rejected: 1,
        last_estimate_stamp_ns: 0,
        latency_us: 10,
    };
    assert!(matches!(
        decode_bad(Body::VisionStatus(status.clone())),
        DecodeError::Invalid(ValidationError::Empty { .. })
    ));
    let more_rejected =
        VisionStatus { outcome: VisionOutcome::Estimated, frames_total: 1, frames_rejected: 2, ..status };
    assert!(decode_bad(Body::VisionStatus(more_rejected)).to_string().contains("frames_rejected"));
    let one_frame = EstimateRequest { frames: 1, timeout_ms: 100 };
    assert!(decode_bad(Body::EstimateRequest(one_frame)).to_string().contains("≥ 2 frames"));
}

#[test]
fn bad_agent_run_configs_are_rejected() {
    let good = sample(agent_run_config());
    let mut c = good.clone();
    c.primitive.sigma_e = Some([1e-4, 2e-4, -2e-4, 1e-4]);
    assert!(matches!(
        decode_bad(Body::AgentRunConfig(c)),
        DecodeError::Invalid(ValidationError::NotSymmetric { ref field, .. })
            if field == "agent_run_config.primitive.sigma_e"
    ));
    let mut c = good.clone();
    c.primitive.c_mod = f64::NAN;
    assert!(matches!(
        decode_bad(Body::AgentRunConfig(c)),
        DecodeError::Invalid(ValidationError::NonFinite { index: 3, .. })
    ));
    let mut c = good.clone();
    c.horizon = 0;
    assert!(decode_bad(Body::AgentRunConfig(c)).to_string().contains("agent_run_config.horizon"));
    let mut c = good.clone();
    c.adapter = "sim/2d".into();
    assert!(decode_bad(Body::AgentRunConfig(c)).to_string().contains("agent_run_config.adapter"));
    let mut c = good;
    c.weight_staleness_s = Some(-1.0);
    assert!(decode_bad(Body::AgentRunConfig(c)).to_string().contains("weight_staleness_s"));
}

#[test]
fn bad_robot_models_and_link_poses_are_rejected() {
    let mesh = |vertices: Vec<[f32; 3]>, triangles: Vec<[u32; 3]>| RobotModel {
        robot_id: "panda".into(),
        links: vec![RobotLink {
            name: "hand".into(),
            visuals: vec![LinkVisual {
                pose_in_link: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                rgba: [0.5, 0.5, 0.5, 1.0],
                shape: VisualShape::Mesh { vertices, triangles },
            }],
        }],
    };
    let tri = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
    let good = mesh(tri.clone(), vec![[0, 1, 2]]);
    let bytes = encode(&envelope(Body::RobotModel(good.clone()))).expect("a triangle is a mesh");
    assert_eq!(decode(&bytes).unwrap().body, Body::RobotModel(good.clone()));
    // A triangle past the vertices, a NaN vertex, an empty mesh: each named with its link.
    let past = decode_bad(Body::RobotModel(mesh(tri.clone(), vec![[0, 1, 3]]))).to_string();
    assert!(
        past.contains("robot_model.links.hand.visuals[0].mesh.triangles") && past.contains("past the 3"),
        "{past}"
    );
    let mut nan = tri.clone();
    nan[1][2] = f32::NAN;
    assert!(matches!(
        decode_bad(Body::RobotModel(mesh(nan, vec![[0, 1, 2]]))),
        DecodeError::Invalid(ValidationError::NonFinite { index: 5, ref field }) if field.ends_with("mesh.vertices")
    ));
    assert!(decode_bad(Body::RobotModel(mesh(tri, vec![]))).to_string().contains("must not be empty"));
    // Two links of one name, no links, a colour out of range, a box of negative size, a
    // quaternion that is not a rotation.
    let mut twice = good.clone();
    twice.links.push(twice.links[0].clone());
    assert!(decode_bad(Body::RobotModel(twice)).to_string().contains("`hand` names two links"));
    let mut none = good.clone();
    none.links.clear();
    assert!(decode_bad(Body::RobotModel(none)).to_string().contains("robot_model.links"));
    let mut bright = good.clone();
    bright.links[0].visuals[0].rgba[0] = 2.0;
    assert!(decode_bad(Body::RobotModel(bright)).to_string().contains("rgba: 2 is outside [0, 1]"));
    let mut flat = good.clone();
    flat.links[0].visuals[0].shape = VisualShape::Box { half_extents: [0.1, -0.1, 0.1] };
    assert!(decode_bad(Body::RobotModel(flat)).to_string().contains("box.half_extents: -0.1 m"));
    let mut skew = good;
    skew.links[0].visuals[0].pose_in_link[6] = 2.0;
    assert!(matches!(
        decode_bad(Body::RobotModel(skew)),
        DecodeError::Invalid(ValidationError::NotUnitQuaternion { ref field, .. }) if field.ends_with("pose_in_link")
    ));
    // Link poses: a non-unit quaternion and a non-finite clock are refused by name.
    let poses = RobotLinkPoses {
        robot_id: "panda".into(),
        controller_time_s: 1.0,
        poses: vec![[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], [0.1, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5]],
    };
    assert!(decode_bad(Body::RobotLinkPoses(poses.clone()))
        .to_string()
        .contains("robot_link_poses.poses[1]"));
    let mut late = poses;
    late.poses.pop();
    late.controller_time_s = f64::INFINITY;
    assert!(decode_bad(Body::RobotLinkPoses(late)).to_string().contains("controller_time_s"));
}

#[test]
fn bad_camera_images_are_rejected_by_name() {
    let good = CameraImage {
        camera_id: "cam0".into(),
        stamp_ns: 1,
        width: 4,
        height: 3,
        mono8: vec![7; 12],
        scale: 0.5,
        k: [300.0, 0.0, 2.0, 0.0, 300.0, 1.5, 0.0, 0.0, 1.0],
        frame_id: "robot_base".into(),
        robot_t_camera: [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        detections: vec![ImageDetection {
            object_id: "board".into(),
            points: vec![[1.0, 1.0]],
            camera_t_object: [0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0],
            covariance: (0..36).map(|i| if i % 7 == 0 { 1e-6 } else { 0.0 }).collect(),
        }],
    };
    let bytes = encode(&envelope(Body::CameraImage(good.clone()))).unwrap();
    assert_eq!(decode(&bytes).unwrap().body, Body::CameraImage(good.clone()));
    let bad = |f: &dyn Fn(&mut CameraImage)| {
        let mut m = good.clone();
        f(&mut m);
        decode_bad(Body::CameraImage(m)).to_string()
    };
    assert!(bad(&|m| m.mono8.pop().map(|_| ()).unwrap()).contains("11 bytes for a 4×3 image"));
    assert!(bad(&|m| m.width = 5000).contains("camera_image.width"));
    assert!(bad(&|m| m.scale = 2.0).contains("camera_image.scale"));
    assert!(bad(&|m| m.k[0] = f64::NAN).contains("camera_image.k"));
    assert!(bad(&|m| m.k[8] = 0.0).contains("not a camera matrix"));
    assert!(bad(&|m| m.robot_t_camera[6] = 3.0).contains("robot_t_camera"));
    assert!(bad(&|m| m.detections[0].points[0][0] = f32::INFINITY).contains("detections[0].points"));
    assert!(bad(&|m| m.detections[0].covariance[0] = -1.0).contains("detections[0].covariance"));
    assert!(bad(&|m| m.frame_id.clear()).contains("camera_image.frame_id"));
}

fn tensor(name: &str, shape: &[u32], data: Vec<f32>) -> NamedTensor {
    NamedTensor { name: name.into(), shape: shape.to_vec(), data }
}

fn weights_of(tensors: Vec<NamedTensor>) -> PolicyWeights {
    let arch = PolicyArchitecture::unit_range(1, 1, &[1], Activation::Relu);
    PolicyWeights { version: 1, updates: 0, architecture: arch, tensors, checksum: 0 }
}

#[test]
fn the_policy_checksum_is_the_crc32_of_names_shapes_and_little_endian_data() {
    // Reference from Python: zlib.crc32(b"a" + pack("<I", 3) + pack("<3f", 1, -2.5, 0.125)
    //                                   + b"bb" + pack("<2I", 1, 2) + pack("<2f", 3, 4))
    let w =
        weights_of(vec![tensor("a", &[3], vec![1.0, -2.5, 0.125]), tensor("bb", &[1, 2], vec![3.0, 4.0])]);
    assert_eq!(w.compute_checksum(), 0xb4ea_a165);
}

#[test]
fn the_policy_checksum_does_not_depend_on_where_the_data_is_cut() {
    // Tensors longer than, equal to and shorter than the hasher's 1024-float chunks.
    let mut stream = Vec::new();
    let mut tensors = Vec::new();
    for (k, n) in [2500usize, 1024, 1, 0, 3073].into_iter().enumerate() {
        let name = format!("t{k}");
        let data: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37 + k as f32).sin()).collect();
        stream.extend_from_slice(name.as_bytes());
        stream.extend_from_slice(&(n as u32).to_le_bytes());
        for x in &data {
            stream.extend_from_slice(&x.to_le_bytes());
        }
        tensors.push(tensor(&name, &[n as u32], data));
    }
    assert_eq!(weights_of(tensors).compute_checksum(), crc32fast::hash(&stream));
}

#[test]
fn tensor_data_goes_on_the_wire_as_one_byte_string_of_little_endian_f32s() {
    let t = NamedTensor { name: "w".into(), shape: vec![3], data: vec![1.0, -2.5, 0.125] };
    let bytes = postcard::to_allocvec(&t).unwrap();
    let mut want = vec![1, b'w', 1, 3, 12];
    for x in [1.0f32, -2.5, 0.125] {
        want.extend_from_slice(&x.to_le_bytes());
    }
    assert_eq!(bytes, want, "name, shape, then a 12-byte string of the three floats");
    assert_eq!(postcard::from_bytes::<NamedTensor>(&bytes).unwrap(), t);
    // Human-readable formats keep a list of numbers.
    let json = serde_json::to_value(&t).unwrap();
    assert_eq!(json["data"], serde_json::json!([1.0, -2.5, 0.125]));
    assert_eq!(serde_json::from_value::<NamedTensor>(json).unwrap(), t);
}

#[test]
fn tensor_data_that_is_not_a_whole_number_of_floats_is_malformed() {
    // A 5-byte data string: one float and a stray byte.
    let bytes = [1, b'w', 1, 1, 5, 0, 0, 128, 63, 7];
    assert!(postcard::from_bytes::<NamedTensor>(&bytes).is_err());
    // The same tensor with the byte dropped decodes.
    let whole = [1, b'w', 1, 1, 4, 0, 0, 128, 63];
    assert_eq!(postcard::from_bytes::<NamedTensor>(&whole).unwrap().data, vec![1.0]);
}

/// The body kind's variant index on the wire is the position of its name in `Body::KINDS`, for
/// every kind (what `peek` relies on to refuse a message before decoding its body).
#[test]
fn every_kind_is_read_from_the_first_bytes() {
    use proptest::strategy::ValueTree;
    let mut runner = proptest::test_runner::TestRunner::deterministic();
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..2000 {
        let (h, b) = (header(), body()).new_tree(&mut runner).unwrap().current();
        let msg = Envelope::new(h, b);
        let bytes = encode(&msg).unwrap();
        let p = peek(&bytes).unwrap();
        let prefix = &bytes[..PREAMBLE_BYTES.min(bytes.len())];
        assert_eq!(peek_prefix(prefix, bytes.len()).unwrap(), p, "the first bytes say as much");
        assert_eq!(p.kind, msg.body.kind());
        assert_eq!(p.header, msg.header);
        seen.insert(p.kind);
    }
    assert_eq!(seen.len(), Body::KINDS.len(), "every kind generated: {seen:?}");
}

#[test]
fn the_kind_and_the_size_are_checked_before_the_body_is_decoded() {
    let cmd = Envelope::new(
        Header::new("operator", 1),
        Body::Command(Command { target: CommandTarget::All, kind: CommandKind::EStop }),
    );
    let mut bytes = encode(&cmd).unwrap();
    // The wrong kind: refused from the first bytes, whatever follows (here, garbage).
    let head = bytes.clone();
    bytes.extend_from_slice(&[0xff; 64]);
    assert_eq!(
        decode_body(&bytes, "PolicyWeights").unwrap_err(),
        DecodeError::UnexpectedKind { expected: "PolicyWeights", found: "Command" }
    );
    // Over the kind's limit: a "command" of 1 MiB is refused by its size alone.
    let mut big = head.clone();
    big.resize(1 << 20, 0);
    let e = decode(&big).unwrap_err();
    assert!(matches!(e, DecodeError::TooLarge { kind: "Command", limit: 4096, .. }), "{e}");
    assert!(e.to_string().contains("over its limit"), "{e}");
    // An unknown kind index.
    let h = postcard::to_allocvec(&Header::new("x", 1)).unwrap();
    let mut unknown = h.clone();
    unknown.push(99);
    assert!(decode(&unknown).unwrap_err().to_string().contains("unknown message kind 99"));
    assert_eq!(decode_body(&head, "Command").unwrap(), cmd);
    // A header claiming a sender of 8 MiB: refused from the first bytes, nothing copied.
    let mut long_sender = postcard::to_allocvec(&PROTOCOL_VERSION).unwrap();
    long_sender.extend(postcard::to_allocvec(&(8u32 << 20)).unwrap());
    long_sender.resize(8 << 20, b'a');
    let e = decode(&long_sender).unwrap_err();
    assert!(matches!(e, DecodeError::Malformed(ref m) if m.starts_with("header")), "{e}");
}

#[test]
fn the_psd_check_survives_huge_and_tiny_entries() {
    // Symmetric, eigenvalues ±1e200: the sums of an unscaled check overflow to inf.
    let huge = [0.0, 1e200, 1e200, 0.0];
    let e = check_covariance("c", &huge, 2).unwrap_err();
    assert!(matches!(e, ValidationError::NotPsd { .. }), "{e}");
    // PSD with entries near f64::MAX: accepted, no overflow.
    let big = [1e308, 0.0, 0.0, 1e308];
    check_covariance("c", &big, 2).unwrap();
    let big_off = [1e308, 1e308, 1e308, 1e308];
    check_covariance("c", &big_off, 2).unwrap();
    let e = check_covariance("c", &[1e308, -1.7e308, -1.7e308, 1e308], 2).unwrap_err();
    assert!(matches!(e, ValidationError::NotPsd { .. }), "{e}");
    // Tiny and zero covariances are PSD.
    check_covariance("c", &[1e-300, 0.0, 0.0, 1e-300], 2).unwrap();
    check_covariance("c", &[0.0; 4], 2).unwrap();
    // The size is bounded before any O(n³) work.
    let n = limits::MAX_COVARIANCE_DIM + 1;
    let e = check_covariance("c", &vec![0.0; n * n], n).unwrap_err();
    assert!(e.to_string().contains("over the limit"), "{e}");
}

#[test]
fn dimensions_over_their_limits_are_refused_by_name() {
    let arch = PolicyArchitecture::unit_range(2, 2, &[limits::MAX_HIDDEN_WIDTH as u32 + 1], Activation::Relu);
    let w = PolicyWeights { version: 1, updates: 0, architecture: arch, tensors: vec![], checksum: 0 };
    let e = w.validate().unwrap_err();
    assert!(e.to_string().contains("hidden (width)"), "{e}");
    let arch = PolicyArchitecture::unit_range(2, 2, &[4; limits::MAX_HIDDEN_LAYERS + 1], Activation::Relu);
    let w = PolicyWeights { version: 1, updates: 0, architecture: arch, tensors: vec![], checksum: 0 };
    assert!(w.validate().unwrap_err().to_string().contains("hidden (layers)"));
    let mut b = TransitionBatch {
        agent_id: "a0".into(),
        stream: 1,
        oldest_kept: 0,
        obs_dim: limits::MAX_OBS_DIM as u32 + 1,
        act_dim: 2,
        transitions: vec![],
    };
    assert!(b.validate().unwrap_err().to_string().contains("obs_dim"));
    b.obs_dim = 2;
    b.act_dim = limits::MAX_ACT_DIM as u32 + 1;
    assert!(b.validate().unwrap_err().to_string().contains("act_dim"));
    // A manual reward that would be infinite as the f32 it is stored as.
    let c = Command {
        target: CommandTarget::All,
        kind: CommandKind::ManualReward { episode_id: 0, reward: 1e300 },
    };
    assert!(c.validate().unwrap_err().to_string().contains("finite f32"));
    // Ids and texts have a length limit.
    let long = "a".repeat(limits::MAX_ID_BYTES + 1);
    let c = Command { target: CommandTarget::Agent(long), kind: CommandKind::Stop };
    assert!(c.validate().unwrap_err().to_string().contains("at most 128"));
}
