//! The real `robot-agent run` process against a real Zenoh session standing in for the learner:
//! every transition arrives (sequence numbers 0..n without gaps), unacknowledged transitions are
//! resent while acks are withheld, episodes are summarised, and policy weights published
//! mid-run are applied from a later episode on.

use std::collections::BTreeSet;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::*;
use kgrl_session::{free_loopback_port, ConnectArgs};
use zenoh::Wait;

fn weights(version: u64) -> PolicyWeights {
    let arch = PolicyArchitecture::unit_range(2, 2, &[8], Activation::Relu);
    PolicyWeights::from_fn(version, 8 * version, arch, |_, i| (i % 5) as f32 * 0.01)
}

/// A real Zenoh session standing in for the learner: it listens on a fresh loopback port and
/// collects every transition sequence number (resends included), the agent's stream and its
/// episode summaries.
struct StandInLearner {
    endpoint: String,
    keys: KeySpace,
    session: zenoh::Session,
    received: Arc<Mutex<Vec<u64>>>,
    stream: Arc<Mutex<Option<u64>>>,
    episodes: Arc<Mutex<Vec<EpisodeSummary>>>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl StandInLearner {
    fn listen(prefix: &str) -> Self {
        let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap());
        let keys = KeySpace::new(prefix).unwrap();
        let session = ConnectArgs::listening(&endpoint).open_blocking().unwrap();
        let received: Arc<Mutex<Vec<u64>>> = Arc::default();
        let stream: Arc<Mutex<Option<u64>>> = Arc::default();
        let (r, st) = (received.clone(), stream.clone());
        let transitions = session
            .declare_subscriber(keys.all_agents("transitions"))
            .callback(move |s| {
                if let Ok(Envelope { body: Body::TransitionBatch(b), .. }) = decode(&s.payload().to_bytes()) {
                    r.lock().unwrap().extend(b.transitions.iter().map(|t| t.seq));
                    let mut st = st.lock().unwrap();
                    assert!(st.is_none_or(|s| s == b.stream), "one agent process, one stream");
                    *st = Some(b.stream);
                }
            })
            .wait()
            .unwrap();
        let episodes: Arc<Mutex<Vec<EpisodeSummary>>> = Arc::default();
        let e = episodes.clone();
        let summaries = session
            .declare_subscriber(keys.all_agents("episodes"))
            .callback(move |s| {
                if let Ok(Envelope { body: Body::EpisodeSummary(x), .. }) = decode(&s.payload().to_bytes()) {
                    e.lock().unwrap().push(x);
                }
            })
            .wait()
            .unwrap();
        Self {
            endpoint,
            keys,
            session,
            received,
            stream,
            episodes,
            _subscribers: vec![transitions, summaries],
        }
    }

    /// The first sequence number not received yet.
    fn next_expected(&self) -> u64 {
        let seen: BTreeSet<u64> = self.received.lock().unwrap().iter().copied().collect();
        (0..).find(|s| !seen.contains(s)).unwrap()
    }
}

#[test]
fn agent_streams_every_transition_resends_unacked_ones_and_applies_weights() {
    // The stand-in learner listens; the agent connects.
    let stand_in = StandInLearner::listen("linktest");
    let (endpoint, keys, learner) = (&stand_in.endpoint, &stand_in.keys, &stand_in.session);
    let (received, stream, episodes) = (&stand_in.received, &stand_in.stream, &stand_in.episodes);

    let mut child = Command::new(env!("CARGO_BIN_EXE_robot-agent"))
        .args([
            "run",
            "--method",
            "kgrl",
            "--episodes",
            "30",
            "--seed",
            "4",
            "--agent-id",
            "a7",
            "--rate-hz",
            "2000",
        ])
        .args(["--ack-grace-s", "30", "--prefix", "linktest", "--connect", endpoint])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();

    // Withhold acks for a while: the agent must resend (duplicates arrive).
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(6) {
        std::thread::sleep(Duration::from_millis(100));
        if episodes.lock().unwrap().len() >= 5 {
            // Publish weights once; later episodes must use them.
            let msg = Envelope::new(Header::new("learner", 1), Body::PolicyWeights(weights(1)));
            learner.put(keys.learner_policy(), encode(&msg).unwrap()).wait().unwrap();
            break;
        }
    }
    // Keep withholding acks until the agent has resent something (it does after 2 s without ack
    // progress).
    let resend_deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let seqs = received.lock().unwrap().clone();
        let unique: BTreeSet<u64> = seqs.iter().copied().collect();
        if seqs.len() > unique.len() {
            break;
        }
        assert!(Instant::now() < resend_deadline, "no resend while acks were withheld");
        std::thread::sleep(Duration::from_millis(50));
    }
    // Now acknowledge everything received so far, repeatedly, until the agent exits.
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        let next = stand_in.next_expected();
        let ack = Envelope::new(
            Header::new("learner", 2),
            Body::TransitionAck(TransitionAck {
                agent_id: "a7".into(),
                stream: stream.lock().unwrap().expect("batches came"),
                next_expected: next,
                durable_through: next,
            }),
        );
        learner.put(keys.agent_ack("a7").unwrap(), encode(&ack).unwrap()).wait().unwrap();
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < deadline, "agent did not finish");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "agent exited with {status}");

    let eps = episodes.lock().unwrap().clone();
    assert_eq!(eps.len(), 30, "episode summaries");
    let total: u64 = eps.iter().map(|e| e.length as u64).sum();
    let seqs = received.lock().unwrap().clone();
    let unique: BTreeSet<u64> = seqs.iter().copied().collect();
    assert_eq!(unique.len() as u64, total, "every transition arrived");
    assert_eq!(unique.iter().next_back().copied(), Some(total - 1), "no gaps: 0..{total}");
    assert!(
        seqs.len() > unique.len(),
        "withheld acks caused resends ({} sent, {} unique)",
        seqs.len(),
        unique.len()
    );
    // Weights swapped only at an episode boundary, and used from then on.
    let first_v1 = eps.iter().position(|e| e.policy_version == 1).expect("weights applied");
    assert!(eps[..first_v1].iter().all(|e| e.policy_version == 0));
    assert!(eps[first_v1..].iter().all(|e| e.policy_version == 1));
    assert!(eps.iter().all(|e| e.method == Method::Kgrl && e.true_target.is_some()));
}

/// A subscriber that missed episode summaries gets them back from the agent: a query on
/// `<prefix>/agent/<id>/episodes?from=N` answers every kept summary from episode N on, in order,
/// byte for byte what was put.
#[test]
fn the_agent_answers_queries_for_the_summaries_it_put() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap());
    let keys = KeySpace::new("histtest").unwrap();
    let watcher = ConnectArgs::listening(&endpoint).open_blocking().unwrap();
    let put: Arc<Mutex<Vec<Vec<u8>>>> = Arc::default();
    let p = put.clone();
    let _esub = watcher
        .declare_subscriber(keys.agent_episodes("a3").unwrap())
        .callback(move |s| p.lock().unwrap().push(s.payload().to_bytes().into_owned()))
        .wait()
        .unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_robot-agent"))
        .args(["run", "--episodes", "100000", "--agent-id", "a3", "--rate-hz", "4000"])
        .args(["--state-every", "0", "--ack-grace-s", "0", "--prefix", "histtest", "--connect", &endpoint])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while put.lock().unwrap().len() < 6 {
        assert!(Instant::now() < deadline, "no episode summaries");
        std::thread::sleep(Duration::from_millis(20));
    }
    let key = keys.agent_episodes("a3").unwrap();
    // Every reply comes on the same key: no consolidation, or only the newest would be kept.
    let replies = watcher
        .get(format!("{key}?from=2"))
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(Duration::from_secs(5))
        .wait()
        .unwrap();
    let mut answered = Vec::new();
    while let Ok(r) = replies.recv() {
        answered.push(r.result().expect("a reply, not an error").payload().to_bytes().into_owned());
    }
    let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
    assert!(child.wait().unwrap().success());
    let id = |b: &[u8]| match decode(b).unwrap().body {
        Body::EpisodeSummary(e) => e.episode_id,
        other => panic!("not a summary: {}", other.kind()),
    };
    let ids: Vec<u64> = answered.iter().map(|b| id(b)).collect();
    assert!(ids.len() >= 4, "answered {ids:?}");
    assert_eq!(ids, (2..2 + ids.len() as u64).collect::<Vec<_>>(), "from episode 2, in order, no hole");
    let put = put.lock().unwrap();
    for b in &answered {
        assert!(put.contains(b), "episode {} answered differently from what was put", id(b));
    }
}

/// A lockstep agent whose learner announced a policy version it never received (the push was
/// lost) does not wait out `--lockstep-timeout-s`: once training has caught up it queries the
/// learner's policy queryable and goes on with the weights that query returns.
#[test]
fn a_lockstep_agent_fetches_weights_whose_push_it_missed() {
    let stand_in = StandInLearner::listen("refetchtest");
    let (keys, learner, episodes) = (&stand_in.keys, &stand_in.session, &stand_in.episodes);
    let _alive = learner.liveliness().declare_token(keys.learner_alive()).wait().unwrap();
    // The policy queryable answers only once the first episode is over, so the agent's query at
    // start-up comes back empty and version 1 reaches it by a later query or not at all.
    let queries = Arc::new(AtomicU64::new(0));
    let (q_count, eps_seen, key) = (queries.clone(), episodes.clone(), keys.learner_policy());
    let _policy = learner
        .declare_queryable(keys.learner_policy())
        .callback(move |q| {
            q_count.fetch_add(1, Ordering::Relaxed);
            if !eps_seen.lock().unwrap().is_empty() {
                let msg = Envelope::new(Header::new("learner", 1), Body::PolicyWeights(weights(1)));
                q.reply(&key, encode(&msg).unwrap()).wait().unwrap();
            }
        })
        .wait()
        .unwrap();

    let mut child = Command::new(env!("CARGO_BIN_EXE_robot-agent"))
        .args(["run", "--method", "kgrl", "--episodes", "4", "--seed", "4", "--agent-id", "a5"])
        .args([
            "--rate-hz",
            "4000",
            "--state-every",
            "0",
            "--ack-grace-s",
            "10",
            "--lockstep-timeout-s",
            "120",
        ])
        .args(["--prefix", "refetchtest", "--connect", &stand_in.endpoint])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    // Acknowledge and report training caught up with everything received, at version 1 (never
    // pushed), until the agent exits.
    let deadline = Instant::now() + Duration::from_secs(90);
    let status = loop {
        if let Some(stream) = *stand_in.stream.lock().unwrap() {
            let next = stand_in.next_expected();
            let ack =
                TransitionAck { agent_id: "a5".into(), stream, next_expected: next, durable_through: next };
            let progress =
                TrainingProgress { agent_id: "a5".into(), stream, trained_through: next, policy_version: 1 };
            for body in [Body::TransitionAck(ack), Body::TrainingProgress(progress)] {
                let msg = encode(&Envelope::new(Header::new("learner", 2), body)).unwrap();
                learner.put(keys.agent_ack("a5").unwrap(), msg).wait().unwrap();
            }
        }
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("the agent did not finish: it waited for policy 1 and never fetched it");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "agent exited with {status}");
    let eps = episodes.lock().unwrap().clone();
    let versions: Vec<u64> = eps.iter().map(|e| e.policy_version).collect();
    assert_eq!(versions, vec![0, 1, 1, 1], "episode 0 before any weights, the rest on the fetched version 1");
    assert!(queries.load(Ordering::Relaxed) >= 2, "the start-up query and at least one refetch");
}
