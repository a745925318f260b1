//! The async side: the Zenoh session, its subscriber / queryable / liveliness token, the
//! publisher and metrics tasks, signals and the orderly shutdown.

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{sync_channel, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use kgrl_protocol::{encode, Body, Envelope, Header, KeySpace, LearnerMetrics};
use kgrl_session::shared_memory::{SharedMemoryPool, POLICY_POOL_BYTES};
use kgrl_session::ConnectArgs;
use tokio::sync::{mpsc, oneshot, watch};
use zenoh::Wait;

use super::config::ServiceConfig;
use super::error::{zenoh_error, ServiceError};
use super::ingest::screen;
use super::progress::{Line, Progress};
use super::trainer::{self, Channels, Outbound, Published, Shared, Snapshot, TrainerArgs};

/// Everything `learner` needs to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub net: ConnectArgs,
    pub settings: ServiceConfig,
    /// `Some(dir)`: restore the newest usable checkpoint of `dir` (and keep saving there).
    pub resume: Option<PathBuf>,
    /// Stop (final checkpoint, exit 0) once this many gradient steps are done in total.
    pub max_updates: Option<u64>,
    /// Stop (final checkpoint, exit 0) after this long.
    pub exit_after: Option<Duration>,
    /// Allow the progress bar (it is shown only when stderr is a terminal).
    pub progress_bar: bool,
}

/// How [`run`] ended.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub reason: String,
    pub final_checkpoint: PathBuf,
    pub updates: u64,
    pub policy_version: u64,
}

async fn shutdown_signal(
    mut int: tokio::signal::unix::Signal,
    mut term: tokio::signal::unix::Signal,
) -> &'static str {
    tokio::select! {
        _ = int.recv() => "SIGINT",
        _ = term.recv() => "SIGTERM",
    }
}

/// Run the service until SIGINT / SIGTERM (or `--max-updates` / `--exit-after-seconds`).
pub async fn run(opts: RunOptions) -> Result<Outcome, ServiceError> {
    // Installed first, so a signal during start-up is held until the service can act on it.
    use tokio::signal::unix::{signal as unix_signal, SignalKind};
    let int = unix_signal(SignalKind::interrupt())
        .map_err(|error| ServiceError::Signal { signal: "SIGINT", error })?;
    let term = unix_signal(SignalKind::terminate())
        .map_err(|error| ServiceError::Signal { signal: "SIGTERM", error })?;
    let signal = shutdown_signal(int, term);
    tokio::pin!(signal);

    let cfg = opts.settings.clone();
    let keys: KeySpace = opts.net.key_space()?;
    // The connection flags and their files are checked before anything starts.
    let zenoh_config = opts.net.zenoh_config()?;
    let spec = cfg.env.spec()?;
    let limits = cfg.env.input_limits()?;
    let checkpoint_dir = opts.resume.clone().unwrap_or_else(|| cfg.checkpoint.dir.clone());

    // Channels between the Zenoh callbacks / async tasks and the training thread.
    let (inbox_tx, inbox_rx) = sync_channel(cfg.queue_capacity);
    let shared = Arc::new(Shared::default());
    let (out_tx, mut out_rx) = mpsc::unbounded_channel::<Outbound>();
    let (weights_tx, weights_rx) = watch::channel::<Option<Published>>(None);
    let (snap_tx, snap_rx) = watch::channel(Snapshot::default());
    let (ready_tx, ready_rx) = oneshot::channel();
    let handle = trainer::spawn(
        TrainerArgs {
            cfg: cfg.clone(),
            checkpoint_dir: checkpoint_dir.clone(),
            resume: opts.resume.is_some(),
            max_updates: opts.max_updates,
            exit_after: opts.exit_after,
        },
        Channels {
            inbox: inbox_rx,
            shared: shared.clone(),
            outbox: out_tx,
            weights: weights_tx,
            snapshot: snap_tx,
            ready: ready_tx,
        },
    )
    .map_err(ServiceError::SpawnTrainer)?;
    let mut join = tokio::task::spawn_blocking(move || handle.join());
    let ready = match ready_rx.await {
        Ok(r) => r?,
        Err(_) => return Err(ServiceError::TrainerGone),
    };
    match &ready.restored_from {
        Some(p) => tracing::info!(
            path = %p.display(),
            updates = ready.updates,
            env_steps = ready.env_steps,
            policy_version = ready.policy_version,
            agents = ready.state.acks.agents.len(),
            "resumed"
        ),
        None => tracing::info!(dir = %checkpoint_dir.display(), "fresh learner"),
    }

    // Policy pushes go from a shared-memory pool where the session may use shared memory
    // (same-host agents get a descriptor, others the bytes; kgrl_session::shared_memory).
    let push_pool = Arc::new(SharedMemoryPool::for_config(&zenoh_config, POLICY_POOL_BYTES));
    tracing::info!(
        shared_memory = push_pool.is_active(),
        pool_bytes = if push_pool.is_active() { POLICY_POOL_BYTES } else { 0 },
        "policy pushes"
    );
    // Zenoh. If the session cannot open, the training thread is stopped before the error returns
    // (the runtime would otherwise wait for it forever).
    let session = match zenoh::open(zenoh_config).await {
        Ok(s) => s,
        Err(e) => {
            shared.stop.store(true, Ordering::Relaxed);
            let _ = join.await;
            return Err(zenoh_error("opening the zenoh session")(e));
        }
    };
    let mcap = kgrl_log::McapRecorder::for_connect_args(&opts.net, &session, &cfg.sender_id)?;
    let token = session
        .liveliness()
        .declare_token(keys.learner_alive())
        .await
        .map_err(zenoh_error("declaring the learner's liveliness token"))?;
    let policy_key = keys.learner_policy();
    let queryable = {
        let weights = weights_rx.clone();
        let reply_key = policy_key.clone();
        session
            .declare_queryable(&policy_key)
            .callback(move |q| {
                let latest = weights.borrow().as_ref().map(|p| p.payload.clone());
                if let Some(payload) = latest {
                    if let Err(e) = q.reply(&reply_key, payload).wait() {
                        tracing::warn!(error = %e, "answering a policy query failed");
                    }
                }
            })
            .await
            .map_err(zenoh_error("declaring the policy queryable"))?
    };
    let subscriber = {
        let keys = keys.clone();
        let shared = shared.clone();
        session
            .declare_subscriber(keys.all_agents("transitions"))
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let agent = keys.agent_id_of(key);
                match screen(agent, key, &sample.payload().to_bytes(), &spec, &limits, kgrl_protocol::now_ns()) {
                    Ok(batch) => match inbox_tx.try_send(batch) {
                        Ok(()) => {}
                        Err(TrySendError::Full(b)) => {
                            let n = shared.queue_full.fetch_add(1, Ordering::Relaxed) + 1;
                            if n.is_power_of_two() {
                                tracing::warn!(agent = %b.agent_id, total = n, "queue full: batch dropped unacknowledged (agent resends)");
                            }
                        }
                        Err(TrySendError::Disconnected(_)) => {}
                    },
                    Err(reason) => {
                        shared.rejected.fetch_add(1, Ordering::Relaxed);
                        tracing::warn!(key, agent = agent.unwrap_or("?"), %reason, "transition batch rejected");
                    }
                }
            })
            .await
            .map_err(zenoh_error("declaring the transitions subscriber"))?
    };
    // Human-in-the-loop: PauseTraining on <prefix>/command (ingestion and acks go on; the
    // schedule's debt is kept, so the update-to-data ratio holds after resuming).
    // ManualReward (on the all-agents key or one agent's) goes to the training thread, which adds
    // it to the episode's final transition in the replay buffer.
    let mut _commands = Vec::new();
    for key in [keys.command_all(), keys.all_agents("command")] {
        let shared = shared.clone();
        _commands.push(
            session
                .declare_subscriber(key)
                .callback(move |sample| {
                    use kgrl_protocol::CommandKind;
                    match kgrl_protocol::decode_body(&sample.payload().to_bytes(), "Command") {
                        Ok(kgrl_protocol::Envelope { body: kgrl_protocol::Body::Command(c), .. }) => {
                            match c.kind {
                                CommandKind::PauseTraining(paused) => {
                                    shared.paused.store(paused, Ordering::Relaxed);
                                    tracing::info!(
                                        paused,
                                        "operator: training {}",
                                        if paused { "paused" } else { "resumed" }
                                    );
                                }
                                CommandKind::ManualReward { episode_id, reward }
                                    if reward.abs() > limits.reward as f64 =>
                                {
                                    shared.rejected.fetch_add(1, Ordering::Relaxed);
                                    tracing::warn!(
                                        episode_id,
                                        "command rejected: manual reward {reward:e} outside ±{:e} ([env] reward_limit)",
                                        limits.reward
                                    );
                                }
                                CommandKind::ManualReward { episode_id, reward } => {
                                    if let Ok(mut m) = shared.manual_rewards.lock() {
                                        m.push((c.target, episode_id, reward));
                                    }
                                }
                                _ => {}
                            }
                        }
                        Ok(_) => {}
                        Err(e) => {
                            shared.rejected.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!(error = %e, "command rejected");
                        }
                    }
                })
                .await
                .map_err(zenoh_error("declaring a command subscriber"))?,
        );
    }
    tracing::info!(
        transitions = %keys.all_agents("transitions"),
        policy = %policy_key,
        metrics = %keys.learner_metrics(),
        "learner service up"
    );

    // Publisher: acks (every one) and weights (latest only). Weights first: a push is at most one
    // per publish interval, so it cannot starve the acks, while agents that flood the learner
    // keep the ack queue full (behind them a push waited up to 1.2 s in the saturated 8-agent fleet
    // bench; BENCHMARKS.md, "Fleet").
    let publisher = {
        let session = session.clone();
        let keys = keys.clone();
        let policy_key = policy_key.clone();
        let mut weights = weights_rx.clone();
        let pool = push_pool.clone();
        tokio::spawn(async move {
            let (mut acks_open, mut weights_open) = (true, true);
            while acks_open || weights_open {
                tokio::select! {
                    biased;
                    changed = weights.changed(), if weights_open => {
                        if changed.is_err() {
                            weights_open = false;
                            continue;
                        }
                        let latest = weights.borrow_and_update().clone();
                        if let Some(p) = latest {
                            let payload = pool.payload(p.payload);
                            match session.put(&policy_key, payload).await {
                                Ok(()) => tracing::debug!(version = p.version, updates = p.updates, "weights put"),
                                Err(e) => tracing::warn!(error = %e, "weights not sent"),
                            }
                        }
                    }
                    msg = out_rx.recv(), if acks_open => match msg {
                        Some(Outbound::Ack { agent_id, payload }) => {
                            let Ok(key) = keys.agent_ack(&agent_id) else { continue };
                            if let Err(e) = session.put(key, payload).await {
                                tracing::warn!(agent = %agent_id, error = %e, "ack not sent");
                            }
                        }
                        None => acks_open = false,
                    },
                }
            }
        })
    };

    // Metrics + progress.
    let metrics_key = keys.learner_metrics();
    let period = Duration::from_secs_f64(cfg.metrics_every_seconds);
    let mut progress =
        Progress::new(opts.progress_bar, opts.max_updates, Duration::from_secs(10).max(period));
    let mut metrics_seq = 0u64;
    let mut rate = (Instant::now(), ready.updates);
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut publish_metrics = |progress: &mut Progress| {
        let snap = snap_rx.borrow().clone();
        let dt = rate.0.elapsed().as_secs_f64();
        let updates_per_s = if dt > 0.0 { snap.updates.saturating_sub(rate.1) as f64 / dt } else { 0.0 };
        rate = (Instant::now(), snap.updates);
        let rejected = shared.rejected.load(Ordering::Relaxed);
        let queue_full = shared.queue_full.load(Ordering::Relaxed);
        progress.tick(&Line { snap: &snap, rejected, queue_full, updates_per_s });
        let m = LearnerMetrics {
            updates: snap.updates,
            transitions: snap.env_steps,
            rejected,
            critic_loss: snap.critic_loss,
            actor_loss: snap.actor_loss,
            ent_coef: snap.ent_coef,
            ent_coef_loss: snap.ent_coef_loss,
            buffer_len: snap.buffer_len,
            buffer_capacity: snap.buffer_capacity,
            update_to_data: if snap.env_steps > 0 {
                snap.updates as f64 / snap.env_steps as f64
            } else {
                0.0
            },
            policy_version: snap.policy_version,
            updates_per_s,
            fault: snap.fault.clone(),
        };
        let env = Envelope::new(Header::new(cfg.sender_id.clone(), metrics_seq), Body::LearnerMetrics(m));
        metrics_seq += 1;
        match encode(&env) {
            Ok(bytes) => Some(bytes),
            Err(e) => {
                tracing::warn!(error = %e, "metrics not encodable");
                None
            }
        }
    };

    let finished_early = loop {
        tokio::select! {
            sig = &mut signal => {
                tracing::info!(signal = sig, "shutting down: final checkpoint");
                break None;
            }
            r = &mut join => break Some(r),
            _ = ticker.tick() => {
                if let Some(bytes) = publish_metrics(&mut progress) {
                    if let Err(e) = session.put(&metrics_key, bytes).await {
                        tracing::warn!(error = %e, "metrics not sent");
                    }
                }
            }
        }
    };

    // Stop taking input, let the training thread drain its queue and save.
    subscriber.undeclare().await.map_err(zenoh_error("undeclaring the transitions subscriber"))?;
    shared.stop.store(true, Ordering::Relaxed);
    let joined = match finished_early {
        Some(r) => r,
        None => join.await,
    };
    let finished =
        joined.map_err(|_| ServiceError::TrainerPanicked)?.map_err(|_| ServiceError::TrainerPanicked)?;
    // Last metrics and the remaining acks go out before the session closes.
    if let Some(bytes) = publish_metrics(&mut progress) {
        let _ = session.put(&metrics_key, bytes).await;
    }
    progress.finish();
    let _ = publisher.await;
    let (in_shared_memory, as_bytes) = push_pool.counts();
    tracing::info!(in_shared_memory, as_bytes, "policy pushes put");
    queryable.undeclare().await.map_err(zenoh_error("undeclaring the policy queryable"))?;
    token.undeclare().await.map_err(zenoh_error("undeclaring the liveliness token"))?;
    if let Some(m) = mcap {
        m.finish()?;
    }
    session.close().await.map_err(zenoh_error("closing the zenoh session"))?;
    let finished = finished?;
    Ok(Outcome {
        reason: finished.own_reason.unwrap_or_else(|| "signal".into()),
        final_checkpoint: finished.final_checkpoint,
        updates: finished.updates,
        policy_version: finished.policy_version,
    })
}
