//! Deterministic re-simulation of a real control loop: episodes of the 2-D simulation (EU-KGRL
//! primitive, stochastic policy, weights swapped between episodes, one ζ = 0 fallback episode)
//! are captured as the messages the agent would publish, through the wire format, and
//! `resim::resimulate` reproduces every action and commanded pose bit for bit. Perturbed
//! weights, observations, actions, commanded poses and RNG positions are reported at the right
//! episode, step and field; a log that lacks something gets a named error.

use std::sync::Arc;

use crossbeam_queue::ArrayQueue;
use kgrl_protocol::{
    decode, encode, Activation, Body, Envelope, Header, Method as WireMethod, PolicyArchitecture,
    PolicyWeights, TransitionBatch,
};
use kgrl_robot_agent::control::{ControlLoop, LoopConfig, Rate, WeightMailbox};
use kgrl_robot_agent::link::{agent_state, episode_summary, to_transition};
use kgrl_robot_agent::policy::ActMode;
use kgrl_robot_agent::primitives::{ExternalCovariance, Method};
use kgrl_robot_agent::resim::{resimulate, run_config, AgentLog, ResimError, RunFacts, Value};
use kgrl_robot_agent::sim2d::setup::{build, reference, Sim2dPrimitiveParams};
use kgrl_robot_agent::sim2d::{Sim2dGeometry, Sim2dRules};
use kgrl_robot_agent::task::Sim2dTask;

const EPISODES: u64 = 5;
/// Episode 3 runs with ζ = 0 (as a stale policy would).
const FALLBACK_EPISODE: u64 = 3;

fn actor(version: u64) -> PolicyWeights {
    let arch = PolicyArchitecture::unit_range(2, 2, &[16, 16], Activation::Tanh);
    PolicyWeights::from_fn(version, 10 * version, arch, |t, i| {
        (((t * 31 + i * 7919 + version as usize * 104_729) % 1009) as f32 / 1009.0 - 0.5) * 1.5
    })
}

/// Through the wire: what a recorder would have logged.
fn wire(body: Body) -> Body {
    let bytes = encode(&Envelope::new(Header::new("a0", 1), body)).expect("valid message");
    decode(&bytes).expect("decodes").body
}

/// Runs the real loop for [`EPISODES`] episodes and returns every message the agent's link would
/// publish (config, transitions in batches of 8, every step's state, summaries) plus the weights.
fn capture() -> Vec<Body> {
    let g = Sim2dGeometry::default();
    let params = Sim2dPrimitiveParams {
        sigma_e: Some(ExternalCovariance::from_row_major(&[2e-4, 1e-5, 1e-5, 3e-4]).unwrap()),
        ..Default::default()
    };
    let prim = build(Method::EuKgrl, &params, &g, reference(&params).unwrap()).unwrap();
    let task = Sim2dTask::new(g, Sim2dRules::default(), 7);
    let queue = Arc::new(ArrayQueue::new(4096));
    let mailbox = WeightMailbox::default();
    let cfg = LoopConfig {
        mode: ActMode::Stochastic,
        rate: Rate::AsFastAsPossible,
        weight_staleness: None,
        seed: 7 + 0x5eed,
    };
    let mut lp = ControlLoop::new(task, prim, cfg, queue.clone(), mailbox.clone());
    let facts = RunFacts {
        agent_id: "a0",
        method: WireMethod::EuKgrl,
        adapter: "sim2d",
        params: &params,
        demos_source: "robot-agent/data/sim2d",
        state_every: 1,
    };
    let mut out = vec![Body::AgentRunConfig(run_config(&lp, &facts))];
    let mut seq = 0u64;
    for e in 0..EPISODES {
        // Episode 0 acts before any weights (uniform); then a new version per episode but one.
        if e >= 1 && e != 2 {
            let w = actor(e);
            out.push(Body::PolicyWeights(w.clone()));
            mailbox.post(w);
            assert_eq!(lp.swap_weights(), Some(Ok(e)));
        }
        let rec = lp.run_episode_with(e, e == FALLBACK_EPISODE).unwrap();
        let mut records = Vec::new();
        while let Some(r) = queue.pop() {
            records.push(r);
        }
        assert_eq!(records.len(), rec.length as usize);
        for chunk in records.chunks(8) {
            out.push(Body::TransitionBatch(TransitionBatch {
                agent_id: "a0".into(),
                stream: 1,
                oldest_kept: 0,
                obs_dim: 2,
                act_dim: 2,
                transitions: chunk
                    .iter()
                    .map(|r| {
                        seq += 1;
                        to_transition(r, seq)
                    })
                    .collect(),
            }));
        }
        out.extend(records.iter().map(|r| Body::AgentState(agent_state("a0", r))));
        out.push(Body::EpisodeSummary(episode_summary("a0", WireMethod::EuKgrl, &rec)));
    }
    out.into_iter().map(wire).collect()
}

fn log_of(messages: &[Body]) -> AgentLog {
    let mut log = AgentLog::new("a0");
    for m in messages {
        log.add(m.clone());
    }
    log
}

fn transitions_mut(messages: &mut [Body], episode: u64, step: u32) -> &mut kgrl_protocol::Transition {
    messages
        .iter_mut()
        .find_map(|m| match m {
            Body::TransitionBatch(b) => {
                b.transitions.iter_mut().find(|t| t.episode_id == episode && t.step == step)
            }
            _ => None,
        })
        .expect("the step is in the capture")
}

fn next_up(x: f32) -> f32 {
    f32::from_bits(x.to_bits() + 1)
}

#[test]
fn a_real_control_loop_re_simulates_bit_for_bit() {
    let messages = capture();
    let log = log_of(&messages);
    assert_eq!(log.episodes.len() as u64, EPISODES);
    let versions: Vec<u64> = log.episodes.values().map(|s| s.policy_version).collect();
    assert_eq!(versions, [0, 1, 1, 3, 4]);
    assert!(log.episodes[&FALLBACK_EPISODE].null_space_fallback);
    let steps: u64 = log.episodes.values().map(|s| s.length as u64).sum();

    let report = resimulate(&log, None).unwrap();
    assert!(report.identical(), "{report}");
    assert_eq!(report.episodes.len() as u64, EPISODES);
    assert_eq!(report.steps(), steps);
    assert_eq!(report.commanded_checked(), steps, "every step's commanded pose compared");
    assert!(
        report.to_string().contains(&format!("{EPISODES} episodes, {steps} steps identical")),
        "{report}"
    );

    // One episode alone, from its logged RNG position: the same.
    let one = resimulate(&log, Some(2)).unwrap();
    assert!(one.identical(), "{one}");
    assert_eq!(one.episodes.len(), 1);
    assert_eq!(one.steps(), log.episodes[&2].length as u64);

    // The fallback episode commanded the null trajectory: ζ = 0 at every step.
    let fb = &log.transitions[&FALLBACK_EPISODE];
    assert!(fb.values().all(|t| t.action.iter().all(|&a| a == 0.0)));
}

#[test]
fn perturbed_inputs_and_outputs_are_reported_at_their_step() {
    let messages = capture();

    // Weights: version 4's mean bias moves → episode 4's first action differs.
    let mut m = messages.clone();
    for b in &mut m {
        if let Body::PolicyWeights(w) = b {
            if w.version == 4 {
                let t = w.tensors.iter_mut().find(|t| t.name == "mean.bias").unwrap();
                t.data[0] += 0.1;
                w.checksum = w.compute_checksum();
            }
        }
    }
    let r = resimulate(&log_of(&m), None).unwrap();
    let first = r.first_mismatch().expect("a mismatch").clone();
    assert_eq!((first.episode, first.step, first.field.as_str()), (4, 1, "action[0]"), "{r}");
    assert_eq!(r.episodes.iter().filter(|e| e.mismatch.is_some()).count(), 1, "{r}");

    // An observation (step 50 of episode 1, consistently as step 49's next observation too): the
    // policy sees it at step 50.
    let mut m = messages.clone();
    let x = transitions_mut(&mut m, 1, 50).obs[0] + 1e-3;
    transitions_mut(&mut m, 1, 50).obs[0] = x;
    transitions_mut(&mut m, 1, 49).next_obs[0] = x;
    let r = resimulate(&log_of(&m), None).unwrap();
    let first = r.first_mismatch().expect("a mismatch");
    assert_eq!((first.episode, first.step), (1, 50), "{r}");
    assert!(first.field.starts_with("action["), "{r}");

    // An observation that is not the previous step's next observation: the log contradicts the
    // loop, which carries its next observation over.
    let mut m = messages.clone();
    let t = transitions_mut(&mut m, 2, 30);
    let (logged, carried) = (next_up(t.obs[1]), t.obs[1]);
    t.obs[1] = logged;
    let r = resimulate(&log_of(&m), None).unwrap();
    let first = r.first_mismatch().unwrap();
    assert_eq!((first.episode, first.step, first.field.as_str()), (2, 30, "obs[1]"));
    assert_eq!((first.logged, first.resimulated), (Value::F32(logged), Value::F32(carried)));

    // An action, one ulp off: reported with both values.
    let mut m = messages.clone();
    let t = transitions_mut(&mut m, 0, 10);
    let (orig, bad) = (t.action[1], next_up(t.action[1]));
    t.action[1] = bad;
    let r = resimulate(&log_of(&m), None).unwrap();
    let first = r.first_mismatch().unwrap().clone();
    assert_eq!((first.episode, first.step, first.field.as_str()), (0, 10, "action[1]"));
    assert_eq!((first.logged, first.resimulated), (Value::F32(bad), Value::F32(orig)));
    assert!(r.to_string().contains("MISMATCH at episode 0 step 10: action[1]"), "{r}");

    // A commanded pose.
    let mut m = messages.clone();
    for b in &mut m {
        if let Body::AgentState(s) = b {
            if s.episode_id == 1 && s.step == 20 {
                s.commanded_pose[0] = f64::from_bits(s.commanded_pose[0].to_bits() ^ 1);
            }
        }
    }
    let first = resimulate(&log_of(&m), None).unwrap().first_mismatch().cloned().unwrap();
    assert_eq!((first.episode, first.step, first.field.as_str()), (1, 20, "commanded_pose[0]"));

    // The RNG position of episode 2: episode 1 no longer ends where episode 2 starts, and
    // episode 2 draws other noise from its first step.
    let mut m = messages.clone();
    for b in &mut m {
        if let Body::EpisodeSummary(s) = b {
            if s.episode_id == 2 {
                s.rng_word_pos += 4;
            }
        }
    }
    let r = resimulate(&log_of(&m), None).unwrap();
    let first = r.first_mismatch().unwrap();
    assert_eq!((first.episode, first.field.as_str()), (1, "rng_word_pos_at_end"), "{r}");
    let e2 = r.episodes.iter().find(|e| e.episode == 2).unwrap().mismatch.clone().unwrap();
    assert_eq!((e2.step, e2.field.as_str()), (1, "action[0]"));
}

#[test]
fn what_the_log_lacks_is_named() {
    let messages = capture();
    let without = |keep: &dyn Fn(&Body) -> bool| -> AgentLog {
        log_of(&messages.iter().filter(|b| keep(b)).cloned().collect::<Vec<_>>())
    };

    let log = without(&|b| !matches!(b, Body::PolicyWeights(w) if w.version == 3));
    let e = resimulate(&log, None).unwrap_err();
    assert!(matches!(e, ResimError::MissingWeights { episode: 3, version: 3, .. }), "{e}");
    assert!(e.to_string().contains("versions logged: 1, 4"), "{e}");

    let e = resimulate(&log_of(&messages), Some(99)).unwrap_err();
    assert!(matches!(e, ResimError::UnknownEpisode { episode: 99, .. }), "{e}");
    assert!(e.to_string().contains("logged episodes: 0-4"), "{e}");

    let mut other = AgentLog::new("a9");
    for m in &messages {
        other.add(m.clone());
    }
    let e = resimulate(&other, None).unwrap_err();
    assert!(e.to_string().contains("no AgentRunConfig of agent `a9`") && e.to_string().contains("a0"), "{e}");

    let log = without(&|b| !matches!(b, Body::AgentRunConfig(_)));
    assert!(matches!(resimulate(&log, None), Err(ResimError::NoConfig { .. })));

    // A lost batch: the episode's steps are incomplete.
    let log = without(&|b| match b {
        Body::TransitionBatch(t) => !(t.transitions[0].episode_id == 1 && t.transitions[0].step == 9),
        _ => true,
    });
    assert_eq!(log.transitions[&1].len() + 8, log.episodes[&1].length as usize);
    let e = resimulate(&log, None).unwrap_err();
    assert!(matches!(e, ResimError::MissingSteps { episode: 1, missing: 9, .. }), "{e}");

    // Another primitive than the one the config describes.
    let mut m = messages.clone();
    if let Body::AgentRunConfig(c) = &mut m[0] {
        c.primitive.c_mod = 41.0;
    }
    let e = resimulate(&log_of(&m), None).unwrap_err();
    assert!(matches!(e, ResimError::PrimitiveDiffers { .. }), "{e}");

    // Custom demonstrations, without the PrimitiveSummary that carries them.
    let mut m = messages.clone();
    if let Body::AgentRunConfig(c) = &mut m[0] {
        c.demos_digest ^= 1;
    }
    let e = resimulate(&log_of(&m), None).unwrap_err();
    assert!(matches!(e, ResimError::Demos(_)), "{e}");
}
