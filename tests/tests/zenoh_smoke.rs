//! Smoke test of the real Zenoh stack: two sessions in peer mode on loopback (multicast scouting
//! off, explicit endpoints) exchange protocol messages by pub/sub and by query/reply.

use std::time::Duration;

use kgrl_protocol::*;
use kgrl_session::{free_loopback_port, ConnectArgs};

fn weights(version: u64) -> Envelope {
    let arch = PolicyArchitecture::unit_range(2, 2, &[3], Activation::Relu);
    let w = PolicyWeights::from_fn(version, 8 * version, arch, |_, i| i as f32 * 0.1);
    Envelope::new(Header::new("learner", version), Body::PolicyWeights(w))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_peers_exchange_messages_by_pub_sub_and_query() -> anyhow::Result<()> {
    let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port()?);
    let keys = KeySpace::new("smoke")?;
    let a = ConnectArgs::listening(&endpoint).open().await?;
    let b = ConnectArgs::connecting(&endpoint).open().await?;

    // Pub/sub: B subscribes to every agent's transitions, A publishes.
    let sub = b.declare_subscriber(keys.all_agents("transitions")).await.map_err(anyhow::Error::msg)?;
    // Queryable on A answering the latest weights.
    let published = weights(3);
    let latest = encode(&published)?;
    let reply_bytes = latest.clone();
    let policy_key = keys.learner_policy();
    let _queryable = a
        .declare_queryable(&policy_key)
        .callback(move |q| {
            use zenoh::Wait;
            q.reply(q.key_expr().clone(), reply_bytes.clone()).wait().expect("reply");
        })
        .await
        .map_err(anyhow::Error::msg)?;

    let batch = TransitionBatch {
        agent_id: "a0".into(),
        stream: 1,
        oldest_kept: 0,
        obs_dim: 2,
        act_dim: 2,
        transitions: vec![Transition {
            seq: 0,
            episode_id: 0,
            step: 1,
            obs: vec![0.1, 0.2],
            action: vec![-0.5, 0.5],
            reward: -0.1,
            terms: RewardTerms { action: -0.1, ..Default::default() },
            next_obs: vec![0.2, 0.3],
            terminated: false,
            truncated: false,
        }],
    };
    let sent = Envelope::new(Header::new("a0", 0), Body::TransitionBatch(batch));
    let bytes = encode(&sent)?;
    // Publish until the subscriber sees it (routes take a moment to establish).
    let got = tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            a.put(keys.agent_transitions("a0")?, bytes.clone()).await.map_err(anyhow::Error::msg)?;
            if let Ok(Ok(sample)) = tokio::time::timeout(Duration::from_millis(200), sub.recv_async()).await {
                assert_eq!(sample.key_expr().as_str(), "smoke/agent/a0/transitions");
                return anyhow::Ok(decode(&sample.payload().to_bytes())?);
            }
        }
    })
    .await??;
    assert_eq!(got, sent);
    assert_eq!(keys.agent_id_of(sub.key_expr().as_str()), Some("*"));

    // Query/reply: B asks for the latest weights.
    let replies = b.get(&policy_key).timeout(Duration::from_secs(5)).await.map_err(anyhow::Error::msg)?;
    let reply = replies.recv_async().await.map_err(anyhow::Error::msg)?;
    let sample = reply.result().map_err(|e| anyhow::anyhow!("reply error: {e:?}"))?;
    let answer = decode_body(&sample.payload().to_bytes(), "PolicyWeights")?;
    assert_eq!(answer, published);

    a.close().await.map_err(anyhow::Error::msg)?;
    b.close().await.map_err(anyhow::Error::msg)?;
    Ok(())
}

/// A 300 kB policy push put from the learner's kind of shared-memory pool reaches a same-host
/// peer over a real TCP link as a shared-memory buffer, byte for byte; a peer that runs with
/// `--no-shared-memory` gets the same bytes through the socket.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_push_from_the_pool_arrives_in_shared_memory_unless_the_peer_opts_out() -> anyhow::Result<()> {
    use kgrl_session::shared_memory::{memlock_allows_shared_memory, SharedMemoryPool, POLICY_POOL_BYTES};
    if let Err(why) = memlock_allows_shared_memory() {
        eprintln!("skipped: {why}");
        return Ok(());
    }
    let keys = KeySpace::new("shmsmoke")?;
    let arch = PolicyArchitecture::unit_range(4, 2, &[256, 256], Activation::Relu);
    let w = PolicyWeights::from_fn(7, 56, arch, |_, i| (i % 97) as f32 * 0.01);
    let bytes = encode(&Envelope::new(Header::new("learner", 7), Body::PolicyWeights(w)))?;
    assert!(bytes.len() > 250_000, "a push of the thesis's size, {} bytes", bytes.len());

    for peer_opts_out in [false, true] {
        let endpoint = format!("tcp/127.0.0.1:{}", free_loopback_port()?);
        let learner_config = ConnectArgs::listening(&endpoint).zenoh_config()?;
        let pool = SharedMemoryPool::for_config(&learner_config, POLICY_POOL_BYTES);
        assert!(pool.is_active());
        let learner = zenoh::open(learner_config).await.map_err(anyhow::Error::msg)?;
        let agent_args =
            ConnectArgs { no_shared_memory: peer_opts_out, ..ConnectArgs::connecting(&endpoint) };
        let agent = agent_args.open().await?;
        let sub = agent.declare_subscriber(keys.learner_policy()).await.map_err(anyhow::Error::msg)?;
        let sample = tokio::time::timeout(Duration::from_secs(20), async {
            loop {
                learner
                    .put(keys.learner_policy(), pool.payload(zenoh::bytes::ZBytes::from(bytes.clone())))
                    .await
                    .map_err(anyhow::Error::msg)?;
                if let Ok(Ok(s)) = tokio::time::timeout(Duration::from_millis(200), sub.recv_async()).await {
                    return anyhow::Ok(s);
                }
            }
        })
        .await??;
        assert_eq!(sample.payload().to_bytes().as_ref(), bytes.as_slice(), "opted out: {peer_opts_out}");
        assert_eq!(
            sample.payload().as_shm().is_some(),
            !peer_opts_out,
            "in shared memory exactly when both ends allow it (peer opted out: {peer_opts_out})"
        );
        agent.close().await.map_err(anyhow::Error::msg)?;
        learner.close().await.map_err(anyhow::Error::msg)?;
    }
    Ok(())
}
