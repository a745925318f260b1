//! Fault tests of the three-machine deployment, on several hosts made on this machine: network
//! namespaces and veth links (`kgrl_tests::netns`), the learner alone in the router host's
//! namespace, each robot agent in its own. Every link is the secured one: the committed
//! `deploy/zenoh/router.json5` (TLS with mutual authentication, passwords, access control) on the
//! learner, `client.json5` on the agents, certificates from `deploy/security/make-certs.sh` for the
//! router's test-subnet address.
//!
//! 1. The learner is killed (SIGKILL) mid-training and started again with `--resume`: not one
//!    transition is lost, the agent ran on its last weights meanwhile, the resumed policy is the
//!    checkpoint's (same outputs as that policy before the kill), and no catch-up burst.
//! 2. An agent's cable is pulled for longer than its weight-staleness limit and plugged back in:
//!    it falls back to ζ = 0, keeps its transitions within its bound, resends them from the
//!    learner's last ack and goes on with new weights.
//! 3. An agent is killed and started again: the learner trains on from the other agent meanwhile
//!    and takes the restarted one as a new stream (no hang, no learner restart).
//! 4. The camera host (the vision process, a client with the `vision` identity, on its own host)
//!    is cut off while an agent trains on its estimates: the agent holds before its next episode
//!    (`WaitingForTarget`), runs none without a fresh estimate, and trains on once the camera is
//!    back, every episode on an estimate of the true target.
//!
//! What the processes did is read back from their own MCAP logs (`--mcap`; an agent's holds what
//! it put and what it heard) and the learner's checkpoints. Needs root (namespaces), `ip`,
//! `openssl` and the workspace binaries.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use kgrl_log::recorder::part_path;
use kgrl_log_tools::LogFile;
use kgrl_protocol::{
    decode, Body, EpisodeSummary, LearnerMetrics, LinkState, PolicyWeights, TransitionAck, TransitionBatch,
};
use kgrl_robot_agent::policy::{ActMode, PolicyMlp};
use kgrl_tests::netns::{TestNet, ROUTER_ADDR};
use kgrl_tests::{bin, repo_root, Proc};
use rand::SeedableRng;

#[path = "common/synthetic_camera.rs"]
mod synthetic_camera;

/// Episodes each agent runs (the kill / cut happens part-way).
const EPISODES: u32 = 24;
/// The thesis schedule's `train_freq` (8 gradient steps every 8 transitions).
const TRAIN_FREQ: u64 = 8;
/// Agents step at 500 Hz (about 0.7 s an episode): an agent that starts before its learner's
/// token is visible runs without waiting for it, and unpaced it could finish every episode before
/// the fault is injected.
const PACED: &[&str] = &["--rate-hz", "500"];
/// Episodes of the agent whose cable is pulled.
const CUT_EPISODES: u32 = 40;
/// The learner checkpoints every this many updates (its policy is published with each).
const CHECKPOINT_EVERY: u64 = 400;

/// Everything a test's processes share: the namespaces, certificates, folders.
struct Fleet {
    net: TestNet,
    dir: tempfile::TempDir,
}

impl Fleet {
    fn new(agents: &[&str]) -> Self {
        let net = TestNet::new("learner", agents).unwrap_or_else(|e| {
            panic!("these tests make network namespaces and need root and iproute2: {e}")
        });
        // The committed kernel settings of fleet hosts (a dead link noticed in seconds).
        net.apply_sysctl_file(&repo_root().join("deploy/sysctl/90-kgrl.conf")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut ids = vec!["learner".to_string(), "vision".to_string()];
        ids.extend(agents.iter().map(|a| format!("agent-{a}")));
        let status = Command::new(repo_root().join("deploy/security/make-certs.sh"))
            .arg(dir.path().join("certs"))
            .args(["--ip", ROUTER_ADDR])
            .args(&ids)
            .stdout(Stdio::null())
            .status()
            .expect("running make-certs.sh");
        assert!(status.success(), "make-certs.sh exited with {status}");
        std::fs::write(
            dir.path().join("learner.toml"),
            format!(
                "metrics_every_seconds = 0.2\n\
                 [tqc]\npreset = \"thesis-sim\"\nnet_arch = [32, 32]\nbatch_size = 32\nlearning_starts = 100\n\
                 [publish]\nevery_updates = 128\nevery_seconds = 0.0\n\
                 [checkpoint]\ndir = {:?}\nevery_updates = {CHECKPOINT_EVERY}\nkeep_last = 3\n",
                dir.path().join("ckpt").display().to_string()
            ),
        )
        .unwrap();
        Fleet { net, dir }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    fn certs(&self) -> PathBuf {
        self.path("certs")
    }

    fn endpoint() -> String {
        format!("tls/{ROUTER_ADDR}:7447")
    }

    /// The learner on its host: the TLS router with access control. Run `run` logs to
    /// `learner-<run>.log` and `learner-<run>.mcap`.
    fn learner(&self, run: u32, resume: bool) -> Proc {
        let log = std::fs::File::create(self.path(&format!("learner-{run}.log"))).unwrap();
        let mut c = self.net.command("learner", &bin("learner"));
        c.args(["--no-progress", "--threads", "1", "--seed", "0"])
            .arg("--settings")
            .arg(self.path("learner.toml"))
            .arg("--config")
            .arg(repo_root().join("deploy/zenoh/router.json5"))
            .args(["--listen", &Self::endpoint(), "--identity", "learner"])
            .arg("--tls-certs")
            .arg(self.certs())
            .arg("--users-file")
            .arg(self.certs().join("users.txt"))
            .arg("--mcap")
            .arg(self.path(&format!("learner-{run}.mcap")));
        if resume {
            c.arg("--resume");
        }
        Proc::spawn(c.stdout(log.try_clone().unwrap()).stderr(log))
    }

    /// Robot agent `id` (sim2d, EU-KGRL) on its host, a client of the learner's router; `run`
    /// names its log files `<id>-<run>.log` / `.mcap`.
    fn agent(&self, id: &str, run: u32, episodes: u32, extra: &[&str]) -> Proc {
        let log = std::fs::File::create(self.path(&format!("{id}-{run}.log"))).unwrap();
        let identity = format!("agent-{id}");
        let mut c = self.net.command(id, &bin("robot-agent"));
        c.args(["run", "--adapter", "sim2d", "--method", "eu-kgrl", "--agent-id", id])
            .args(["--episodes", &episodes.to_string(), "--seed", "3"])
            .args(["--state-every", "0", "--status-every-s", "0.2", "--ack-grace-s", "60"])
            .arg("--config")
            .arg(repo_root().join("deploy/zenoh/client.json5"))
            .args(["--connect", &Self::endpoint(), "--identity", &identity])
            .arg("--tls-certs")
            .arg(self.certs())
            .arg("--password-file")
            .arg(self.certs().join(format!("{identity}.password")))
            .arg("--mcap")
            .arg(self.path(&format!("{id}-{run}.mcap")))
            .args(extra);
        Proc::spawn(c.stdout(log.try_clone().unwrap()).stderr(log))
    }

    /// Like `wait_until`, but a timeout shows the tail of every process's log.
    fn wait(&self, what: &str, limit: Duration, mut ready: impl FnMut() -> bool) {
        let deadline = Instant::now() + limit;
        while !ready() {
            if Instant::now() > deadline {
                let mut logs = String::new();
                let mut names: Vec<PathBuf> = std::fs::read_dir(self.dir.path())
                    .unwrap()
                    .flatten()
                    .map(|e| e.path())
                    .filter(|p| p.extension().is_some_and(|x| x == "log"))
                    .collect();
                names.sort();
                for p in names {
                    let text = std::fs::read_to_string(&p).unwrap_or_default();
                    let tail: Vec<&str> = text.lines().rev().take(25).collect();
                    logs += &format!("---- {}\n", p.display());
                    logs += &tail.into_iter().rev().collect::<Vec<_>>().join("\n");
                    logs += "\n";
                }
                panic!("timed out after {limit:?} waiting for {what}\n{logs}");
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.path(name)).unwrap_or_default()
    }

    /// The newest checkpoint's service sidecar (acks, lost, stale), if any.
    fn newest_sidecar(&self) -> Option<serde_json::Value> {
        let mut sides: Vec<PathBuf> = std::fs::read_dir(self.path("ckpt"))
            .ok()?
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.to_string_lossy().ends_with(".service.json"))
            .collect();
        sides.sort();
        let bytes = std::fs::read(sides.last()?).ok()?;
        serde_json::from_slice(&bytes).ok()
    }
}

/// The decoded messages of an MCAP log (the finished file, or the `.part` of a running or killed
/// process up to its last flushed chunk), with their receive times (ns).
fn messages(path: &Path) -> Vec<(u64, Body)> {
    let file = match LogFile::open(path) {
        Ok(f) => f,
        Err(_) => match LogFile::open(&part_path(path)) {
            Ok(f) => f,
            Err(_) => return Vec::new(),
        },
    };
    let mut out = Vec::new();
    file.scan(|m| {
        if let Ok(env) = decode(m.data) {
            out.push((m.log_time, env.body));
        }
    });
    out
}

/// What one agent's own log says it did.
#[derive(Default)]
struct AgentLog {
    /// Every transition batch it put (resends included), with the time.
    batches: Vec<(u64, TransitionBatch)>,
    episodes: Vec<(u64, EpisodeSummary)>,
    weights: Vec<(u64, PolicyWeights)>,
    acks: Vec<(u64, TransitionAck)>,
    statuses: Vec<(u64, kgrl_protocol::AgentStatus)>,
}

impl AgentLog {
    fn read(path: &Path) -> Self {
        let mut log = AgentLog::default();
        for (t, body) in messages(path) {
            match body {
                Body::TransitionBatch(b) => log.batches.push((t, b)),
                Body::EpisodeSummary(e) => log.episodes.push((t, e)),
                Body::PolicyWeights(w) => log.weights.push((t, w)),
                Body::TransitionAck(a) => log.acks.push((t, a)),
                Body::AgentStatus(s) => log.statuses.push((t, s)),
                _ => {}
            }
        }
        log
    }

    /// Transitions numbered so far (the highest sequence number put, plus one).
    fn numbered(&self) -> u64 {
        self.batches.iter().filter_map(|(_, b)| b.transitions.last()).map(|t| t.seq + 1).max().unwrap_or(0)
    }

    /// The highest `next_expected` of the acks it heard (0 before the first).
    fn last_ack(&self) -> u64 {
        self.acks.iter().map(|(_, a)| a.next_expected).max().unwrap_or(0)
    }

    /// The transitions of all its episodes (each counted once, by episode length).
    fn total(&self) -> u64 {
        let mut by_episode = BTreeMap::new();
        for (_, e) in &self.episodes {
            by_episode.insert(e.episode_id, e.length as u64);
        }
        by_episode.values().sum()
    }

    fn stream(&self) -> u64 {
        let streams: std::collections::BTreeSet<u64> = self.batches.iter().map(|(_, b)| b.stream).collect();
        assert_eq!(streams.len(), 1, "one agent process, one stream: {streams:?}");
        *streams.first().unwrap()
    }
}

/// One past the highest sequence number of `agent`'s `stream` in the learner's log (run 1).
fn heard_by_learner(f: &Fleet, agent: &str, stream: u64) -> u64 {
    AgentLog::read(&f.path("learner-1.mcap"))
        .batches
        .iter()
        .filter(|(_, b)| b.agent_id == agent && b.stream == stream)
        .filter_map(|(_, b)| b.transitions.last())
        .map(|t| t.seq + 1)
        .max()
        .unwrap_or(0)
}

fn learner_metrics(path: &Path) -> Vec<LearnerMetrics> {
    messages(path)
        .into_iter()
        .filter_map(|(_, b)| match b {
            Body::LearnerMetrics(m) => Some(m),
            _ => None,
        })
        .collect()
}

/// The policy's deterministic outputs on a fixed set of observations.
fn outputs(w: &PolicyWeights) -> Vec<f32> {
    let (od, ad) = (w.architecture.obs_dim as usize, w.architecture.act_dim as usize);
    let mut p = PolicyMlp::untrained(od, ad);
    p.load(w).expect("the weights load into the agent's policy");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut out = Vec::new();
    for k in 0..16 {
        let obs: Vec<f32> = (0..od).map(|i| ((k * 7 + i * 3) as f32 * 0.37).sin()).collect();
        let mut a = vec![0.0; ad];
        p.act(&obs, ActMode::Deterministic, &mut rng, &mut a);
        out.extend(a);
    }
    out
}

fn now_ns() -> u64 {
    kgrl_protocol::now_ns()
}

/// Sends `SIG<name>` to `p`.
fn signal(p: &Proc, name: &str) {
    let st = Command::new("kill").arg(format!("-{name}")).arg(p.0.id().to_string()).status().unwrap();
    assert!(st.success(), "kill -{name} {}", p.0.id());
}

/// Blocks until `p`, sent SIGSTOP, has stopped: the kernel reports a stop to the parent (this
/// test) only once every thread of the process has stopped.
fn wait_stopped(p: &Proc) {
    let pid = p.0.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: waits on a child of this process; `WUNTRACED` reports its stop and does not reap it.
    let r = unsafe { libc::waitpid(pid, &mut status, libc::WUNTRACED) };
    assert!(
        r == pid && libc::WIFSTOPPED(status),
        "process {pid} did not stop (waitpid: {r}, status {status:#x})"
    );
}

/// The next expected sequence number of `agent`'s stream in a checkpoint's sidecar.
fn sidecar_next_expected(side: &serde_json::Value, agent: &str) -> u64 {
    side["acks"]["agents"][agent]["next_expected"].as_u64().unwrap_or(0)
}

/// The final learner state after a clean stop: the sidecar's view of `agent`.
fn final_position(f: &Fleet, agent: &str) -> (u64, u64) {
    let side = f.newest_sidecar().expect("a final checkpoint with its sidecar");
    let pos = &side["acks"]["agents"][agent];
    (pos["stream"].as_u64().unwrap(), pos["next_expected"].as_u64().unwrap())
}

#[test]
fn learner_killed_mid_training_resumes_without_losing_a_transition() {
    let f = Fleet::new(&["a0"]);
    let mut learner = f.learner(1, false);
    let mut agent = f.agent("a0", 1, EPISODES, PACED);
    let agent_log = f.path("a0-1.mcap");

    // Something to lose: a periodic checkpoint, and 150 transitions past it that the learner has
    // stored and acked (the agent heard the ack), so that the resumed learner must ask from behind
    // the agent's ack. Transitions the agent merely numbered are not enough: a learner that lags
    // (two cores, the other tests' processes) may have acked nothing past its checkpoint, and then
    // nothing is rewound. The learner is frozen (SIGSTOP) before it is killed and the check
    // repeated on the frozen state, so that a checkpoint written between the check and the kill
    // cannot cover the acks.
    let ckpt_at_kill = loop {
        f.wait("a checkpoint, and 150 transitions acked past it", Duration::from_secs(400), || {
            let at_ckpt = f.newest_sidecar().map_or(0, |s| sidecar_next_expected(&s, "a0"));
            at_ckpt > 0 && AgentLog::read(&agent_log).last_ack() > at_ckpt + 150
        });
        signal(&learner, "STOP");
        wait_stopped(&learner);
        let ckpt = sidecar_next_expected(&f.newest_sidecar().unwrap(), "a0");
        if AgentLog::read(&agent_log).last_ack() > ckpt + 150 {
            break ckpt;
        }
        signal(&learner, "CONT");
    };
    assert!(agent.is_running(), "the agent finished before the kill: more EPISODES\n{}", f.log("a0-1.log"));
    signal(&learner, "KILL");
    let killed_at = now_ns();
    learner.wait_exit(Duration::from_secs(10));

    // The agent goes on without its learner, on the weights it has.
    f.wait("three episodes with the learner down", Duration::from_secs(120), || {
        AgentLog::read(&agent_log).episodes.iter().filter(|(t, _)| *t > killed_at).count() >= 3
    });
    let resumed_at = now_ns();
    let mut learner = f.learner(2, true);
    let st = agent.wait_exit(Duration::from_secs(600));
    assert!(st.success(), "agent exited with {st}\n{}", f.log("a0-1.log"));
    learner.terminate();
    let st = learner.wait_exit(Duration::from_secs(60));
    assert!(st.success(), "resumed learner exited with {st}\n{}", f.log("learner-2.log"));

    let a = AgentLog::read(&agent_log);
    let total = a.total();
    assert_eq!(a.episodes.len() as u32, EPISODES);
    assert_eq!(a.numbered(), total, "every step of every episode numbered once");

    // Zero transitions lost: the learner's ack position of the agent's stream is its total, every
    // transition stored once (contiguous from 0), none skipped or stale.
    let (stream, next) = final_position(&f, "a0");
    assert_eq!((stream, next), (a.stream(), total), "learner's position of a0");
    let side = f.newest_sidecar().unwrap();
    assert_eq!((side["lost"].as_u64(), side["stale"].as_u64()), (Some(0), Some(0)), "{side}");
    let m = learner_metrics(&f.path("learner-2.mcap"));
    let last = m.last().expect("the resumed learner's metrics");
    assert_eq!((last.transitions, last.buffer_len), (total, total), "all stored once: {last:?}");
    assert!(total > ckpt_at_kill + 150, "the kill put transitions at risk");

    // The agent resent from the restored learner's ack: batches starting at the checkpoint's
    // position after the resume, though it had numbered far beyond.
    let resent_from_ckpt =
        a.batches.iter().any(|(t, b)| *t > resumed_at && b.transitions[0].seq == ckpt_at_kill);
    assert!(resent_from_ckpt, "no resend from {ckpt_at_kill} after the resume");
    let went_back = a.acks.iter().any(|(t, k)| *t > resumed_at && k.next_expected == ckpt_at_kill);
    assert!(went_back, "the resumed learner never asked from its checkpoint ({ckpt_at_kill})");
    assert!(f.log("a0-1.log").contains("resending"), "the agent did not log the rewind");

    // The agent kept running on its last weights while the learner was down.
    let before: Vec<&PolicyWeights> =
        a.weights.iter().filter(|(t, _)| *t < killed_at).map(|(_, w)| w).collect();
    let last_version = before.iter().map(|w| w.version).max().expect("weights before the kill");
    let down: Vec<&EpisodeSummary> =
        a.episodes.iter().filter(|(t, _)| *t > killed_at && *t < resumed_at).map(|(_, e)| e).collect();
    assert!(down.len() >= 3);
    // The first may have started before the last weights arrived; every later one began with the
    // learner gone and used the last weights.
    assert!(down[0].policy_version <= last_version, "{:?}", down[0]);
    assert!(down[1..].iter().all(|e| e.policy_version == last_version), "episodes while down: {down:?}");

    // The resumed policy is the checkpoint's: the first one the resumed learner put has the same
    // outputs as the policy of the same update count that the agent received before the kill.
    let resumed_policy = messages(&f.path("learner-2.mcap"))
        .into_iter()
        .find_map(|(_, b)| match b {
            Body::PolicyWeights(w) => Some(w),
            _ => None,
        })
        .expect("the resumed learner's first policy");
    let same = before.iter().find(|w| w.updates == resumed_policy.updates).unwrap_or_else(|| {
        panic!("no policy of {} updates reached the agent before the kill", resumed_policy.updates)
    });
    assert_eq!(outputs(&resumed_policy), outputs(same), "actor outputs after the resume");
    assert!(resumed_policy.version > last_version, "versions go on after the resume");

    // No catch-up burst: from the checkpoint's updates on, no more than one gradient step per
    // new transition (thesis schedule: 8 steps per 8 transitions, so up to 8 ahead of any count
    // that is not a multiple of 8).
    let (u0, t0) = (resumed_policy.updates, ckpt_at_kill);
    assert!(m[0].updates >= u0 && m[0].transitions >= t0, "first metrics {:?}", m[0]);
    for x in &m {
        assert!(
            x.updates <= u0 + (x.transitions - t0) + TRAIN_FREQ,
            "burst after resume: {} updates for {} transitions (checkpoint: {u0} / {t0})",
            x.updates,
            x.transitions,
        );
    }
    assert!(last.updates > u0, "no training after the resume");
}

#[test]
fn an_agent_cut_off_longer_than_its_staleness_limit_falls_back_then_resends_and_resumes() {
    const BOUND: u64 = 100_000;
    let f = Fleet::new(&["a0"]);
    let mut learner = f.learner(1, false);
    let bound = BOUND.to_string();
    // Paced at 300 Hz (about a second an episode), so that it is still running when cut off.
    let args = ["--weight-staleness-s", "2", "--resend-capacity", &bound, "--rate-hz", "300"];
    let mut agent = f.agent("a0", 1, CUT_EPISODES, &args);
    let agent_log = f.path("a0-1.mcap");
    f.wait("four episodes on learned weights", Duration::from_secs(400), || {
        let a = AgentLog::read(&agent_log);
        a.episodes.iter().filter(|(_, e)| e.policy_version > 0).count() >= 4
    });
    f.net.cut("a0").unwrap();
    let cut_at = now_ns();
    // The agent finds out by its Zenoh lease, then runs episodes on ζ = 0 once its weights are
    // older than the limit.
    f.wait("the link down and two fallback episodes", Duration::from_secs(120), || {
        let a = AgentLog::read(&agent_log);
        let down = a.statuses.iter().any(|(t, s)| *t > cut_at && s.learner_link == LinkState::Disconnected);
        down && a.episodes.iter().filter(|(t, e)| *t > cut_at && e.null_space_fallback).count() >= 2
    });
    assert!(agent.is_running(), "the agent finished while cut off: more EPISODES");
    f.net.restore("a0").unwrap();
    let restored_at = now_ns();
    let st = agent.wait_exit(Duration::from_secs(600));
    assert!(st.success(), "agent exited with {st}\n{}", f.log("a0-1.log"));
    learner.terminate();
    assert!(learner.wait_exit(Duration::from_secs(60)).success(), "{}", f.log("learner-1.log"));

    let a = AgentLog::read(&agent_log);
    let total = a.total();
    assert_eq!(a.episodes.len() as u32, CUT_EPISODES);

    // Fallback: ζ = 0, so every action of those episodes is 0.
    let fallback: Vec<u64> =
        a.episodes.iter().filter(|(_, e)| e.null_space_fallback).map(|(_, e)| e.episode_id).collect();
    assert!(fallback.len() >= 2);
    for (_, b) in &a.batches {
        for t in b.transitions.iter().filter(|t| fallback.contains(&t.episode_id)) {
            assert!(t.action.iter().all(|&x| x == 0.0), "episode {} acted {:?}", t.episode_id, t.action);
        }
    }
    // Within its bound, nothing dropped; what piled up while cut off was resent after.
    let max_unacked = a.statuses.iter().map(|(_, s)| s.unacked_transitions).max().unwrap();
    let last_status = &a.statuses.last().unwrap().1;
    assert!(max_unacked > 0 && max_unacked <= BOUND, "unacked peaked at {max_unacked}");
    assert_eq!(last_status.dropped_transitions, 0);
    let acked_before_restore =
        a.acks.iter().filter(|(t, _)| *t < restored_at).map(|(_, k)| k.next_expected).max().unwrap();
    let numbered_at_restore = a
        .batches
        .iter()
        .filter(|(t, _)| *t < restored_at)
        .filter_map(|(_, b)| b.transitions.last())
        .map(|t| t.seq + 1)
        .max()
        .unwrap();
    assert!(numbered_at_restore > acked_before_restore, "nothing piled up while cut off");
    // Resent after the restore: transitions numbered before it, from a position the learner
    // acknowledged (acks lost in the cut may have moved it past the last one heard before).
    let resent: Vec<u64> = a
        .batches
        .iter()
        .filter(|(t, b)| *t > restored_at && b.transitions[0].seq < numbered_at_restore)
        .map(|(_, b)| b.transitions[0].seq)
        .collect();
    let from = *resent.first().expect("nothing resent after the restore");
    assert!(from >= acked_before_restore, "resent from {from}, acked before: {acked_before_restore}");
    assert!(
        from == acked_before_restore || a.acks.iter().any(|(_, k)| k.next_expected == from),
        "resent from {from}, which no ack asked for"
    );
    let (stream, next) = final_position(&f, "a0");
    assert_eq!((stream, next), (a.stream(), total));
    let side = f.newest_sidecar().unwrap();
    assert_eq!(side["lost"].as_u64(), Some(0), "{side}");
    let m = learner_metrics(&f.path("learner-1.mcap"));
    assert_eq!(m.last().map(|m| m.transitions), Some(total));

    // New weights after the restore, and episodes that use them.
    let version_at_cut = a.weights.iter().filter(|(t, _)| *t < cut_at).map(|(_, w)| w.version).max().unwrap();
    assert!(a.weights.iter().any(|(t, w)| *t > restored_at && w.version > version_at_cut));
    assert!(
        a.episodes
            .iter()
            .any(|(t, e)| *t > restored_at && !e.null_space_fallback && e.policy_version > version_at_cut),
        "no episode on new weights after the restore"
    );
}

#[test]
fn a_restarted_agent_is_taken_back_while_the_learner_trains_on() {
    let f = Fleet::new(&["a0", "a1"]);
    let mut learner = f.learner(1, false);
    let mut a0 = f.agent("a0", 1, EPISODES, PACED);
    let a1 = f.agent("a1", 1, EPISODES, PACED);
    f.wait("a1 three episodes in", Duration::from_secs(400), || {
        AgentLog::read(&f.path("a1-1.mcap")).episodes.len() >= 3
    });
    signal(&a1, "KILL");
    let killed_at = now_ns();
    drop(a1);
    // The learner trains on from a0 alone: a0 hears new weights.
    f.wait("three new policies for a0 after a1's death", Duration::from_secs(300), || {
        AgentLog::read(&f.path("a0-1.mcap")).weights.iter().filter(|(t, _)| *t > killed_at).count() >= 3
    });
    let started = Instant::now();
    let mut a1 = f.agent("a1", 2, 5, &["--lockstep-timeout-s", "120", "--rate-hz", "500"]);
    let st = a1.wait_exit(Duration::from_secs(400));
    assert!(st.success(), "restarted a1 exited with {st}\n{}", f.log("a1-2.log"));
    let a1_took = started.elapsed();
    let st = a0.wait_exit(Duration::from_secs(600));
    assert!(st.success(), "a0 exited with {st}\n{}", f.log("a0-1.log"));
    learner.terminate();
    assert!(learner.wait_exit(Duration::from_secs(60)).success(), "{}", f.log("learner-1.log"));

    let first = AgentLog::read(&f.path("a1-1.mcap"));
    let second = AgentLog::read(&f.path("a1-2.mcap"));
    let a0_log = AgentLog::read(&f.path("a0-1.mcap"));
    assert!(second.stream() > first.stream());
    assert_eq!(second.episodes.len(), 5, "the restarted agent ran all its episodes");
    assert!(!f.log("a1-2.log").contains("not caught up"), "lockstep waits timed out:\n{}", f.log("a1-2.log"));
    assert!(
        second.acks.iter().all(|(_, k)| k.stream == second.stream()),
        "the restarted agent heard acks of its old stream"
    );
    // The learner follows the new stream to its end, and says so.
    assert_eq!(final_position(&f, "a1"), (second.stream(), second.total()));
    assert_eq!(final_position(&f, "a0"), (a0_log.stream(), a0_log.total()));
    assert!(f.log("learner-1.log").contains("agent restarted"), "{}", f.log("learner-1.log"));
    // Everything of a0 and of a1's second run, and of a1's first run at least what got
    // acknowledged and at most what was sent. SIGKILL loses the tail of a1's own log (its
    // recorder writes behind the link), so what a1 sent before it died is taken from the
    // learner's log, which heard the same puts and was closed cleanly.
    let acked_first = first.acks.iter().map(|(_, k)| k.next_expected).max().unwrap();
    let sent_first = first.numbered().max(heard_by_learner(&f, "a1", first.stream()));
    let m = learner_metrics(&f.path("learner-1.mcap"));
    let stored = m.last().unwrap().transitions;
    let want = a0_log.total() + second.total();
    assert!(
        stored >= want + acked_first && stored <= want + sent_first,
        "stored {stored}: a0 {} + a1 second run {} + a1 first run {acked_first}..={sent_first} \
         (its own log: {})",
        a0_log.total(),
        second.total(),
        first.numbered()
    );
    eprintln!("restarted a1 ran 5 episodes in {a1_took:?}");
}

/// Where the synthetic camera of test 4 puts the target (robot frame, m) and its yaw.
const CAMERA_TRUTH: [f64; 3] = [0.47, 0.10, 0.0];

#[test]
fn a_cut_off_camera_host_holds_the_agent_until_fresh_estimates_return() {
    const EPISODES: u32 = 30;
    let f = Fleet::new(&["a0", "camera"]);
    let cam0 = synthetic_camera::cam0_seeing_the_board(f.dir.path(), 25.0, CAMERA_TRUTH, 20.0);
    std::fs::write(f.path("vision.toml"), cam0).unwrap();
    let mut learner = f.learner(1, false);
    let log = std::fs::File::create(f.path("camera-1.log")).unwrap();
    let mut vision = Proc::spawn(
        f.net
            .command("camera", &bin("vision"))
            .arg("--settings")
            .arg(f.path("vision.toml"))
            .arg("--config")
            .arg(repo_root().join("deploy/zenoh/client.json5"))
            .args(["--connect", &Fleet::endpoint(), "--identity", "vision"])
            .arg("--tls-certs")
            .arg(f.certs())
            .arg("--password-file")
            .arg(f.certs().join("vision.password"))
            .stdout(log.try_clone().unwrap())
            .stderr(log),
    );
    let target = ["--target-object", "board", "--target-camera", "cam0", "--target-max-age-s", "0.5"];
    let mut agent = f.agent("a0", 1, EPISODES, &[PACED, &target[..]].concat());
    let agent_log = f.path("a0-1.mcap");
    f.wait("three episodes on the camera's estimates", Duration::from_secs(300), || {
        AgentLog::read(&agent_log).episodes.len() >= 3
    });
    f.net.cut("camera").unwrap();
    let cut_at = now_ns();
    f.wait("the agent waiting for a target", Duration::from_secs(60), || {
        AgentLog::read(&agent_log)
            .statuses
            .iter()
            .any(|(t, s)| *t > cut_at && s.phase == kgrl_protocol::Phase::WaitingForTarget)
    });
    // Held for a while: longer than an episode and the estimate's age limit, shorter than the
    // Zenoh lease (the camera's link survives the cut).
    std::thread::sleep(Duration::from_secs(4));
    let held_until = now_ns();
    assert!(agent.is_running(), "the agent finished while the camera was cut off: more EPISODES");
    f.net.restore("camera").unwrap();
    let st = agent.wait_exit(Duration::from_secs(600));
    assert!(st.success(), "agent exited with {st}\n{}", f.log("a0-1.log"));
    vision.terminate();
    assert!(vision.wait_exit(Duration::from_secs(30)).success(), "{}", f.log("camera-1.log"));
    learner.terminate();
    assert!(learner.wait_exit(Duration::from_secs(60)).success(), "{}", f.log("learner-1.log"));

    let a = AgentLog::read(&agent_log);
    assert_eq!(a.episodes.len() as u32, EPISODES);
    // No episode ran through the cut: the one under way at the cut may end (about 0.7 s at 500
    // Hz, started on an estimate at most 0.5 s old), then none until the camera is back.
    let grace = cut_at + 2_000_000_000;
    let during: Vec<u64> =
        a.episodes.iter().filter(|(t, _)| *t > grace && *t < held_until).map(|(_, e)| e.episode_id).collect();
    assert!(during.is_empty(), "episodes {during:?} ended while the camera was cut off");
    assert!(a.episodes.iter().any(|(t, _)| *t > held_until), "no episode after the camera came back");
    // Every episode on an estimate of the true target, from the camera.
    for (_, e) in &a.episodes {
        let g = &e.target_estimate;
        assert!(
            g.len() == 2 && (g[0] - CAMERA_TRUTH[0]).abs() < 1e-3 && (g[1] - CAMERA_TRUTH[1]).abs() < 1e-3,
            "episode {} used the target {g:?}",
            e.episode_id
        );
    }
    // And the learner trained on all of them.
    let (_, next) = final_position(&f, "a0");
    assert_eq!(next, a.total());
}
