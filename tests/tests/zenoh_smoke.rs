//! Smoke test of the real Zenoh stack: two sessions in peer mode on loopback (multicast scouting
//! off, explicit endpoints) exchange protocol messages by pub/sub and by query/reply.

use std::time::Duration;

use kgrl_deploy::session::{free_loopback_port, ConnectArgs};
use kgrl_protocol::*;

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
