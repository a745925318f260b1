//! Stopping a robot agent with SIGTERM (what `kgrl run`, systemd and Ctrl-C do) loses nothing it
//! recorded: the episode in flight ends at once, truncated; every transition numbered is sent,
//! acknowledged by the real learner and covered by an episode summary; the agent's own MCAP log
//! (`--mcap`) is finished (summary and footer, no `.part`) with no sample dropped; the process
//! exits with status 0. Without a learner the agent does not wait `--ack-grace-s` for acks that
//! cannot come. Real processes over a real Zenoh session on loopback.

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_log::recorder::{part_path, RECORDER_METADATA};
use kgrl_log_tools::LogFile;
use kgrl_protocol::{decode, Body, EpisodeSummary, TransitionAck, TransitionBatch};
use kgrl_session::free_loopback_port;
use kgrl_tests::{bin, wait_until, Proc};
use zenoh::Wait;

/// The agent's control rate: 8 s an episode, so that the signal lands mid-episode.
const RATE_HZ: &str = "50";
/// The step of the first episode after which the test sends SIGTERM.
const SIGNAL_AFTER_STEP: u32 = 40;
const HORIZON: u32 = 400;

/// What the agent's own MCAP log holds.
#[derive(Default)]
struct AgentLog {
    batches: Vec<TransitionBatch>,
    episodes: Vec<EpisodeSummary>,
    acks: Vec<TransitionAck>,
    /// The recorder's `kgrl.recorder` metadata (written when the log is finished).
    recorder: Option<std::collections::BTreeMap<String, String>>,
    complete: bool,
}

fn read_log(path: &Path) -> AgentLog {
    let file = LogFile::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut log = AgentLog::default();
    let end = file.scan(|m| match decode(m.data).map(|e| e.body) {
        Ok(Body::TransitionBatch(b)) => log.batches.push(b),
        Ok(Body::EpisodeSummary(e)) => log.episodes.push(e),
        Ok(Body::TransitionAck(a)) => log.acks.push(a),
        _ => {}
    });
    log.complete = end.complete;
    log.recorder = end.metadata.into_iter().find(|m| m.name == RECORDER_METADATA).map(|m| m.metadata);
    log
}

fn agent(endpoints: &[&str], mcap: &Path, log: &Path, ack_grace_s: &str) -> Proc {
    let out = std::fs::File::create(log).unwrap();
    let mut c = Command::new(bin("robot-agent"));
    c.args(["run", "--adapter", "sim2d", "--method", "eu-kgrl", "--agent-id", "a0", "--seed", "2"])
        .args(["--episodes", "100", "--rate-hz", RATE_HZ, "--state-every", "0"])
        .args(["--ack-grace-s", ack_grace_s, "--prefix", "st"])
        .arg("--mcap")
        .arg(mcap);
    for e in endpoints {
        c.args(["--connect", e]);
    }
    Proc::spawn(c.env("RUST_LOG", "info,zenoh=warn").stdout(out.try_clone().unwrap()).stderr(out))
}

/// Declares on `session` a subscriber that watches the agent's transitions; returns the steps seen of
/// episode 0 and every sequence number seen.
type Seen = (Arc<Mutex<u32>>, Arc<Mutex<BTreeSet<u64>>>);
fn watch_transitions(session: &zenoh::Session) -> (zenoh::pubsub::Subscriber<()>, Seen) {
    let keys = kgrl_protocol::KeySpace::new("st").unwrap();
    let (step, seqs) = (Arc::new(Mutex::new(0u32)), Arc::new(Mutex::new(BTreeSet::new())));
    let (s, q) = (step.clone(), seqs.clone());
    let sub = session
        .declare_subscriber(keys.agent_transitions("a0").unwrap())
        .callback(move |sample| {
            if let Ok(Body::TransitionBatch(b)) = decode(&sample.payload().to_bytes()).map(|e| e.body) {
                let mut s = s.lock().unwrap();
                for t in &b.transitions {
                    if t.episode_id == 0 {
                        *s = (*s).max(t.step);
                    }
                    q.lock().unwrap().insert(t.seq);
                }
            }
        })
        .wait()
        .unwrap();
    (sub, (step, seqs))
}

#[test]
fn a_sigterm_ends_the_episode_and_loses_nothing_recorded() {
    let tmp = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_learner_settings(tmp.path());
    // `kgrl run`'s mesh: the test's session listens (and sees the wire), the learner listens and
    // connects to it, the agent connects to both.
    let own = format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap());
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap());
    let session = kgrl_session::ConnectArgs::listening(&own).open_blocking().unwrap();
    let (_sub, (step, seqs)) = watch_transitions(&session);
    let learner_log = std::fs::File::create(tmp.path().join("learner.log")).unwrap();
    let mut learner = Proc::spawn(
        Command::new(bin("learner"))
            .arg("--settings")
            .arg(&settings)
            .arg("--checkpoint-dir")
            .arg(tmp.path().join("ck"))
            .args([
                "--no-progress",
                "--threads",
                "1",
                "--prefix",
                "st",
                "--listen",
                &endpoint,
                "--connect",
                &own,
            ])
            .env("RUST_LOG", "info,zenoh=warn")
            .stdout(learner_log.try_clone().unwrap())
            .stderr(learner_log),
    );

    // The learner is up (its metrics arrive) before the agent starts.
    let metrics = Arc::new(Mutex::new(0u32));
    let m = metrics.clone();
    let _metrics_sub = session
        .declare_subscriber(kgrl_protocol::KeySpace::new("st").unwrap().learner_metrics())
        .callback(move |_| *m.lock().unwrap() += 1)
        .wait()
        .unwrap();
    wait_until("the learner's metrics", Duration::from_secs(120), || *metrics.lock().unwrap() > 0);
    let (mcap, log) = (tmp.path().join("a0.mcap"), tmp.path().join("a0.log"));
    let mut a0 = agent(&[&own, &endpoint], &mcap, &log, "60");
    let text = || std::fs::read_to_string(&log).unwrap_or_default();
    // Mid-episode, with the learner's liveliness token in view (else there is no one to wait for).
    wait_until("episode 0 under way, the learner in view", Duration::from_secs(60), || {
        *step.lock().unwrap() >= SIGNAL_AFTER_STEP && text().contains("learner link up")
    });
    let at_signal = *step.lock().unwrap();
    assert!(at_signal < HORIZON - 100, "episode 0 was nearly over ({at_signal}) at the signal");
    a0.terminate();
    let st = a0.wait_exit(Duration::from_secs(60));
    assert!(st.success(), "the agent exited with {st}\n{}", text());
    assert!(text().contains("stopping on a signal after 1 episodes"), "{}", text());

    // The log is finished, nothing was dropped on the way in.
    assert!(
        mcap.is_file() && !part_path(&mcap).exists(),
        "the agent's MCAP log was not finished\n{}",
        text()
    );
    let a = read_log(&mcap);
    assert!(a.complete, "the finished log reads as incomplete");
    let recorder = a.recorder.as_ref().expect("the recorder's metadata");
    assert_eq!(recorder["dropped"], "0", "{recorder:?}");

    // The episode in flight: cut short, truncated, and summarised.
    assert_eq!(a.episodes.len(), 1, "one episode, cut by the signal: {:?}", a.episodes.len());
    let e = &a.episodes[0];
    assert!(e.truncated, "the cut episode is not truncated");
    assert!(
        e.length >= at_signal && e.length < HORIZON,
        "episode length {} (signal at step {at_signal})",
        e.length
    );
    // Every transition of it went out, in order, without gaps, and the learner acknowledged all.
    let put: BTreeSet<u64> = a.batches.iter().flat_map(|b| b.transitions.iter().map(|t| t.seq)).collect();
    let want: BTreeSet<u64> = (0..e.length as u64).collect();
    assert_eq!(put, want, "the agent put other transitions than its episode's");
    wait_until("the wire to settle", Duration::from_secs(5), || *seqs.lock().unwrap() == want);
    let last_ack = a.acks.iter().map(|k| k.next_expected).max().unwrap_or(0);
    assert_eq!(
        last_ack,
        e.length as u64,
        "the learner acknowledged {last_ack} of {}\n{}\n{}",
        e.length,
        text(),
        std::fs::read_to_string(tmp.path().join("learner.log")).unwrap_or_default()
    );

    learner.terminate();
    assert!(learner.wait_exit(Duration::from_secs(60)).success());
}

#[test]
fn without_a_learner_a_sigterm_does_not_wait_for_acks() {
    let tmp = tempfile::tempdir().unwrap();
    // The test's session listens and watches the wire, but it is no learner (no liveliness
    // token, no acks): the agent runs on its own.
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port().unwrap());
    let session = kgrl_session::ConnectArgs::listening(&endpoint).open_blocking().unwrap();
    let (_sub, (step, _)) = watch_transitions(&session);
    let (mcap, log) = (tmp.path().join("a0.mcap"), tmp.path().join("a0.log"));
    let mut a0 = agent(&[&endpoint], &mcap, &log, "3600");
    let text = || std::fs::read_to_string(&log).unwrap_or_default();
    wait_until("episode 0 under way", Duration::from_secs(60), || *step.lock().unwrap() >= SIGNAL_AFTER_STEP);
    let t0 = Instant::now();
    a0.terminate();
    // An hour of `--ack-grace-s`; with no learner alive there is nothing to wait for.
    let st = a0.wait_exit(Duration::from_secs(60));
    assert!(st.success(), "the agent exited with {st}\n{}", text());
    assert!(mcap.is_file(), "the MCAP log was not finished\n{}", text());
    let a = read_log(&mcap);
    assert_eq!(a.episodes.len(), 1, "{}", text());
    assert!(a.episodes[0].truncated && a.episodes[0].length < HORIZON);
    assert!(a.acks.is_empty());
    eprintln!("stopped {:?} after the signal", t0.elapsed());
}
