//! End to end: the real `learner` binary on a real Zenoh session (peer to peer on loopback),
//! fed by a scripted two-agent publisher, then stopped with SIGTERM and resumed.
//!
//! Checks: acks carry the right `next_expected` (new data, a duplicate batch, a batch after a
//! gap); bad input (wrong obs dim, unknown protocol version) is counted in
//! `LearnerMetrics.rejected` while training goes on; `PolicyWeights` arrive, validate, have
//! increasing versions and changing tensors; a late `get` returns the latest weights; SIGTERM
//! exits 0 with a checkpoint; `--resume` restores the counters, the ack table and the policy
//! version.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{bail, ensure, Context};
use kgrl_protocol::*;
use kgrl_session::{free_loopback_port, ConnectArgs};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

const PREFIX: &str = "e2e";
const BATCH: u64 = 16;
const WAIT: Duration = Duration::from_secs(30);
/// The stand-in agents' stream (one process for the whole test).
const STREAM: u64 = 1;

/// Where a stand-in agent's sequence numbers start (what it keeps from the first batch on).
fn first_seq(agent: &str) -> u64 {
    if agent == "a1" {
        1000
    } else {
        0
    }
}

/// Kills the child if the test fails half-way.
struct Learner {
    child: Child,
    log: std::path::PathBuf,
}

impl Learner {
    fn spawn(settings: &Path, endpoint: &str, resume: bool, log: &Path) -> anyhow::Result<Self> {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_learner"));
        cmd.arg("--settings").arg(settings).args(["--listen", endpoint, "--prefix", PREFIX, "--no-progress"]);
        if resume {
            cmd.arg("--resume");
        }
        let out = std::fs::File::create(log)?;
        cmd.env("RUST_LOG", "info").stdin(Stdio::null()).stdout(out.try_clone()?).stderr(out);
        Ok(Learner { child: cmd.spawn().context("spawning learner")?, log: log.to_path_buf() })
    }

    /// SIGTERM, then wait for the exit status.
    async fn terminate(&mut self) -> anyhow::Result<std::process::ExitStatus> {
        let st = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status()?;
        ensure!(st.success(), "kill -TERM failed");
        for _ in 0..600 {
            if let Some(status) = self.child.try_wait()? {
                return Ok(status);
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        bail!("learner did not exit within 60 s of SIGTERM")
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Learner {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn transition(rng: &mut ChaCha8Rng, seq: u64, obs_dim: usize) -> Transition {
    let step = (seq % 50) as u32 + 1;
    let mut v = |n: usize| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
    let obs = v(obs_dim);
    let next_obs = v(obs_dim);
    let action = v(2);
    let terms =
        RewardTerms { action: -0.1 * action.iter().map(|a| a * a).sum::<f32>(), ..Default::default() };
    Transition {
        seq,
        episode_id: seq / 50,
        step,
        obs,
        action,
        reward: terms.total(),
        terms,
        next_obs,
        terminated: false,
        truncated: step == 50,
    }
}

fn batch_bytes(rng: &mut ChaCha8Rng, agent: &str, seqs: std::ops::Range<u64>, obs_dim: usize) -> Vec<u8> {
    let b = TransitionBatch {
        agent_id: agent.into(),
        stream: STREAM,
        oldest_kept: first_seq(agent),
        obs_dim: obs_dim as u32,
        act_dim: 2,
        transitions: seqs.clone().map(|s| transition(rng, s, obs_dim)).collect(),
    };
    encode(&Envelope::new(Header::new(agent, seqs.start), Body::TransitionBatch(b))).unwrap()
}

struct Client {
    session: zenoh::Session,
    keys: KeySpace,
    policy: Subscriber<FifoChannelHandler<Sample>>,
    acks: Subscriber<FifoChannelHandler<Sample>>,
    metrics: Subscriber<FifoChannelHandler<Sample>>,
    /// Every weight message seen, in arrival order.
    weights: Vec<PolicyWeights>,
}

impl Client {
    /// Connect and wait until the learner's metrics arrive (its subscriber is declared by then).
    async fn connect(endpoint: &str) -> anyhow::Result<Self> {
        let args = ConnectArgs { prefix: PREFIX.into(), ..ConnectArgs::connecting(endpoint) };
        let keys = args.key_space()?;
        let session = tokio::time::timeout(WAIT, async {
            loop {
                match args.open().await {
                    Ok(s) => return s,
                    Err(_) => tokio::time::sleep(Duration::from_millis(200)).await,
                }
            }
        })
        .await
        .context("opening the test session")?;
        let e = anyhow::Error::msg;
        let policy = session.declare_subscriber(keys.learner_policy()).await.map_err(e)?;
        let acks = session.declare_subscriber(keys.all_agents("ack")).await.map_err(e)?;
        let metrics = session.declare_subscriber(keys.learner_metrics()).await.map_err(e)?;
        let c = Client { session, keys, policy, acks, metrics, weights: Vec::new() };
        c.next_metrics().await.context("waiting for the learner's first metrics")?;
        Ok(c)
    }

    async fn put(&self, agent: &str, bytes: Vec<u8>) -> anyhow::Result<()> {
        self.session.put(self.keys.agent_transitions(agent)?, bytes).await.map_err(anyhow::Error::msg)
    }

    async fn next_metrics(&self) -> anyhow::Result<LearnerMetrics> {
        let s = tokio::time::timeout(WAIT, self.metrics.recv_async()).await?.map_err(anyhow::Error::msg)?;
        match decode_body(&s.payload().to_bytes(), "LearnerMetrics")?.body {
            Body::LearnerMetrics(m) => Ok(m),
            _ => unreachable!(),
        }
    }

    /// Metrics until `pred` holds.
    async fn metrics_until(
        &self,
        what: &str,
        pred: impl Fn(&LearnerMetrics) -> bool,
    ) -> anyhow::Result<LearnerMetrics> {
        tokio::time::timeout(WAIT, async {
            loop {
                let m = self.next_metrics().await?;
                if pred(&m) {
                    return anyhow::Ok(m);
                }
            }
        })
        .await
        .with_context(|| format!("metrics never showed {what}"))?
    }

    /// Send a batch and return the next ack for `agent` (resending if none comes).
    async fn send_and_ack(&self, agent: &str, bytes: Vec<u8>) -> anyhow::Result<u64> {
        for _attempt in 0..10 {
            self.put(agent, bytes.clone()).await?;
            let deadline = tokio::time::Instant::now() + Duration::from_secs(3);
            while let Ok(r) = tokio::time::timeout_at(deadline, self.acks.recv_async()).await {
                let s = r.map_err(anyhow::Error::msg)?;
                // The ack key also carries TrainingProgress (training caught up); not an answer.
                let ack = match decode(&s.payload().to_bytes())?.body {
                    Body::TransitionAck(ack) => ack,
                    Body::TrainingProgress(p) => {
                        ensure!(
                            s.key_expr().as_str() == self.keys.agent_ack(&p.agent_id)?,
                            "training progress on the wrong key"
                        );
                        continue;
                    }
                    other => bail!("unexpected {} on an ack key", other.kind()),
                };
                ensure!(s.key_expr().as_str() == self.keys.agent_ack(&ack.agent_id)?, "ack on the wrong key");
                if ack.agent_id == agent {
                    return Ok(ack.next_expected);
                }
            }
        }
        bail!("no ack for {agent}")
    }

    /// Collect the weight messages that have arrived so far (validated by decode and again here).
    fn drain_weights(&mut self) -> anyhow::Result<()> {
        while let Ok(Some(s)) = self.policy.try_recv() {
            let Body::PolicyWeights(w) = decode_body(&s.payload().to_bytes(), "PolicyWeights")?.body else {
                unreachable!()
            };
            w.validate()?;
            self.weights.push(w);
        }
        Ok(())
    }

    async fn get_latest(&self) -> anyhow::Result<PolicyWeights> {
        let replies = self
            .session
            .get(self.keys.learner_policy())
            .timeout(Duration::from_secs(5))
            .await
            .map_err(anyhow::Error::msg)?;
        let reply = tokio::time::timeout(WAIT, replies.recv_async()).await?.map_err(anyhow::Error::msg)?;
        let sample = reply.result().map_err(|e| anyhow::anyhow!("reply error: {e:?}"))?;
        let Body::PolicyWeights(w) = decode_body(&sample.payload().to_bytes(), "PolicyWeights")?.body else {
            unreachable!()
        };
        w.validate()?;
        Ok(w)
    }
}

fn checkpoints(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|r| r.flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    v.sort();
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn learner_service_end_to_end() -> anyhow::Result<()> {
    let tmp = tempfile::tempdir()?;
    let ckpt_dir = tmp.path().join("ckpt");
    let settings = tmp.path().join("learner.toml");
    std::fs::write(
        &settings,
        format!(
            "metrics_every_seconds = 0.2\n\
             [tqc]\nlearning_starts = 100\nbatch_size = 64\nbuffer_size = 5000\nnet_arch = [64, 64]\n\
             threads = 1\ndevice = \"cpu\"\nseed = 7\n\
             [publish]\nevery_updates = 16\nevery_seconds = 0.0\n\
             [checkpoint]\ndir = {:?}\nevery_updates = 0\nkeep_last = 2\n",
            ckpt_dir.display().to_string()
        ),
    )?;
    let result = run(tmp.path(), &settings, &ckpt_dir).await;
    // The learner's logs (shown by the test harness on failure, or with --nocapture).
    for name in ["learner-1.log", "learner-2.log"] {
        eprintln!("---- {name}\n{}", std::fs::read_to_string(tmp.path().join(name)).unwrap_or_default());
    }
    result
}

async fn run(tmp: &Path, settings: &Path, ckpt_dir: &Path) -> anyhow::Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(1);

    // ---- first run ------------------------------------------------------------------------
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port()?);
    let mut learner = Learner::spawn(settings, &endpoint, false, &tmp.join("learner-1.log"))?;
    let mut c = Client::connect(&endpoint).await?;

    // Two agents, stop-and-wait on the acks. Start at different sequence numbers.
    let mut next = [(String::from("a0"), first_seq("a0")), (String::from("a1"), first_seq("a1"))];
    let start_a1 = next[1].1;
    let mut stored = 0u64;
    for round in 0..12 {
        for (agent, seq) in next.iter_mut() {
            let ack = c.send_and_ack(agent, batch_bytes(&mut rng, agent, *seq..*seq + BATCH, 2)).await?;
            ensure!(ack == *seq + BATCH, "{agent}: ack {ack}, expected {}", *seq + BATCH);
            *seq += BATCH;
            stored += BATCH;
        }
        if round == 1 {
            // Bad input (once the routes are surely up): wrong obs dimension, unknown version.
            c.put("a0", batch_bytes(&mut rng, "a0", 0..BATCH, 3)).await?;
            let mut future = Envelope::new(
                Header::new("a0", 0),
                Body::TransitionBatch(TransitionBatch {
                    agent_id: "a0".into(),
                    stream: STREAM,
                    oldest_kept: 0,
                    obs_dim: 2,
                    act_dim: 2,
                    transitions: vec![transition(&mut rng, 0, 2)],
                }),
            );
            future.header.version = PROTOCOL_VERSION + 1;
            c.put("a0", encode_unvalidated(&future)?).await?;
        }
        if round == 3 {
            // Duplicate of a0's last batch: ignored, same ack.
            let s = next[0].1;
            let ack = c.send_and_ack("a0", batch_bytes(&mut rng, "a0", s - BATCH..s, 2)).await?;
            ensure!(ack == s, "duplicate batch: ack {ack}, expected {s}");
            // A batch after a gap: dropped, the ack asks for the gap.
            let ack = c.send_and_ack("a0", batch_bytes(&mut rng, "a0", s + BATCH..s + 2 * BATCH, 2)).await?;
            ensure!(ack == s, "batch after a gap: ack {ack}, expected {s}");
            // Half overlapping resend: the new half is stored.
            let ack =
                c.send_and_ack("a0", batch_bytes(&mut rng, "a0", s - BATCH / 2..s + BATCH / 2, 2)).await?;
            ensure!(ack == s + BATCH / 2, "overlapping batch: ack {ack}, expected {}", s + BATCH / 2);
            next[0].1 += BATCH / 2;
            stored += BATCH / 2;
        }
    }
    ensure!(next[1].1 > start_a1);

    // Metrics: everything unique stored, both bad messages counted, training went on.
    let m = c
        .metrics_until("all transitions, 2 rejections, updates", |m| {
            m.transitions == stored && m.rejected >= 2 && m.updates > 0
        })
        .await?;
    ensure!(m.rejected == 2, "rejected {}", m.rejected);
    ensure!(m.buffer_len == stored && m.buffer_capacity == 5000);
    // Owed updates (8 per 8 transitions after learning_starts) all done.
    let entitled = (stored / 8 - 100 / 8) * 8;
    let m = c.metrics_until("all owed updates done", |m| m.updates == entitled).await?;
    ensure!(m.update_to_data > 0.0 && m.critic_loss.is_finite());

    // Weights: validated, versions increasing, tensors changing.
    tokio::time::sleep(Duration::from_millis(500)).await;
    c.drain_weights()?;
    ensure!(c.weights.len() >= 3, "only {} weight messages", c.weights.len());
    for pair in c.weights.windows(2) {
        ensure!(pair[1].version > pair[0].version, "versions {} then {}", pair[0].version, pair[1].version);
        ensure!(pair[1].updates > pair[0].updates);
    }
    let (first, last) = (&c.weights[0], c.weights.last().unwrap());
    ensure!(first.version == 1, "first published version {}", first.version);
    ensure!(first.tensors != last.tensors, "weights did not change between versions");
    ensure!(last.architecture.hidden == vec![64, 64] && last.architecture.obs_dim == 2);

    // A late joiner's query returns the latest weights.
    let latest = c.get_latest().await?;
    ensure!(latest == *last, "query gave version {}, last published {}", latest.version, last.version);
    let last_version = last.version;

    // Operator's manual reward for a0's episode 0 (seqs 0..50, final transition seq 49): added to
    // that one transition in the replay buffer (every stored reward is an action cost ≤ 0).
    let reward = kgrl_protocol::Command {
        target: CommandTarget::Agent("a0".into()),
        kind: CommandKind::ManualReward { episode_id: 0, reward: 1000.0 },
    };
    let env = Envelope::new(Header::new("operator", 1), Body::Command(reward));
    c.session.put(c.keys.agent_command("a0")?, encode(&env)?).await.map_err(anyhow::Error::msg)?;
    tokio::time::sleep(Duration::from_millis(500)).await;

    // ---- SIGTERM: exit 0 with a checkpoint -------------------------------------------------
    let status = learner.terminate().await?;
    ensure!(status.success(), "learner exited with {status}\n{}", learner.log_text());
    let files = checkpoints(ckpt_dir);
    let ckpt = files.iter().find(|f| f.ends_with(".kgrl")).context("no checkpoint file")?;
    kgrl_learner::checkpoint::verify(&ckpt_dir.join(ckpt))?;
    let cfg = kgrl_learner::service::ServiceConfig::from_file(settings)?;
    let mut restored = kgrl_learner::learner::Learner::new(cfg.tqc.clone(), cfg.env.spec()?)?;
    kgrl_learner::checkpoint::decode_into(&mut restored, &std::fs::read(ckpt_dir.join(ckpt))?)?;
    let b = &restored.buffer;
    let rewarded: Vec<usize> = (0..b.len).filter(|&i| b.rewards[i] > 500.0).collect();
    ensure!(rewarded.len() == 1, "manual reward landed on slots {rewarded:?}\n{}", learner.log_text());
    ensure!(b.truncated[rewarded[0]] == 1.0, "the rewarded transition is not an episode's last");
    ensure!(learner.log_text().contains("manual reward added"), "no log line of the manual reward");
    ensure!(files.iter().any(|f| f.ends_with(".service.json")), "no service sidecar: {files:?}");
    drop(c);

    // ---- resume ----------------------------------------------------------------------------
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port()?);
    let mut learner = Learner::spawn(settings, &endpoint, true, &tmp.join("learner-2.log"))?;
    let mut c = Client::connect(&endpoint).await?;
    let m = c.next_metrics().await?;
    ensure!(m.transitions == stored && m.updates == entitled && m.rejected == 2, "restored metrics {m:?}");
    // The restored policy is served at once, with a version after the last one before.
    let restored = c.get_latest().await?;
    ensure!(
        restored.version > last_version,
        "version {} after resume, {} before",
        restored.version,
        last_version
    );
    ensure!(restored.updates == entitled);
    // The ack table was restored: an old batch is a duplicate.
    let s = next[0].1;
    let ack = c.send_and_ack("a0", batch_bytes(&mut rng, "a0", s - BATCH..s, 2)).await?;
    ensure!(ack == s, "after resume, duplicate ack {ack}, expected {s}");
    // New data trains on, with no catch-up burst: new weights with higher versions.
    for _ in 0..4 {
        for (agent, seq) in next.iter_mut() {
            let ack = c.send_and_ack(agent, batch_bytes(&mut rng, agent, *seq..*seq + BATCH, 2)).await?;
            ensure!(ack == *seq + BATCH);
            *seq += BATCH;
            stored += BATCH;
        }
    }
    let m = c.metrics_until("the new transitions", |m| m.transitions == stored).await?;
    ensure!(m.rejected == 2);
    let m = c.metrics_until("updates on the new data", |m| m.updates == entitled + 8 * BATCH).await?;
    ensure!(m.policy_version > restored.version);
    tokio::time::sleep(Duration::from_millis(500)).await;
    c.drain_weights()?;
    // (The restored policy's own put may or may not have reached this subscriber.)
    ensure!(c.weights.iter().all(|w| w.version >= restored.version));
    ensure!(c.weights.iter().any(|w| w.version > restored.version), "no new weights after resume");
    for pair in c.weights.windows(2) {
        ensure!(pair[1].version > pair[0].version);
    }

    let status = learner.terminate().await?;
    ensure!(status.success(), "learner exited with {status}\n{}", learner.log_text());
    ensure!(checkpoints(ckpt_dir).iter().filter(|f| f.ends_with(".kgrl")).count() == 2, "keep_last = 2");
    Ok(())
}
