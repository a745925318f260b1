//! The 2-D simulation's rules one by one, its geometry against the six requirements of
//! method.md §14.1, and the control loop over it.

use std::sync::Arc;

use crossbeam_queue::ArrayQueue;
use kgrl_robot_agent::control::{ControlLoop, LoopConfig, Rate, StepRecord, WeightMailbox};
use kgrl_robot_agent::policy::ActMode;
use kgrl_robot_agent::primitives::Method;
use kgrl_robot_agent::sim2d::demos::{generate, to_csv, DEMO_COUNT, DEMO_SEED, DEMO_STEPS};
use kgrl_robot_agent::sim2d::geometry::segment_distance;
use kgrl_robot_agent::sim2d::setup::{build, committed_demos, reference, Sim2dPrimitiveParams, DEMO_CSV};
use kgrl_robot_agent::sim2d::{GoalSampler, Sim2d, Sim2dGeometry, Sim2dRules};
use kgrl_robot_agent::task::Sim2dTask;

fn sim() -> Sim2d {
    Sim2d::new(Sim2dGeometry::default(), Sim2dRules::default())
}

#[test]
fn moving_against_a_wall_resets_to_the_previous_position_and_counts_blocking() {
    let mut s = sim();
    s.reset([0.0, 0.30], [2.0, 2.0]);
    let st = s.step([0.0, 0.20]);
    assert!(st.blocked && st.p == [0.0, 0.30] && s.blocked_count() == 1);
    assert_eq!(st.action_cost, 0.0, "a refused move executes no motion");
    let st = s.step([0.05, 0.30]);
    assert!(!st.blocked && st.p == [0.05, 0.30] && s.blocked_count() == 0, "a free move resets the count");
}

#[test]
fn twenty_consecutive_blocked_steps_end_the_episode_as_failure() {
    let mut s = sim();
    s.reset([0.0, 0.30], [2.0, 2.0]);
    for n in 1..=19 {
        let st = s.step([0.0, 0.10]);
        assert!(!st.terminated, "step {n}");
    }
    let st = s.step([0.0, 0.10]);
    assert!(st.terminated && !st.success && !st.truncated);
    assert!(s.is_done());
}

#[test]
fn success_uses_the_segment_distance() {
    let mut s = sim();
    // The goal lies between two executed points, more than 3 cm from both.
    s.reset([0.40, 0.088], [0.469, 0.090]);
    let st = s.step([0.54, 0.088]);
    assert!(segment_distance([0.469, 0.090], [0.40, 0.088], [0.54, 0.088]) < 0.03);
    assert!(st.success && st.terminated && st.terminal_reward == 200.0);
    assert!((st.reward - (200.0 + st.action_cost)).abs() < 1e-12);
}

#[test]
fn rewards_follow_the_thesis_formulas() {
    let mut s = sim();
    let g = Sim2dGeometry::default();
    s.reset([g.obstacle[0] - 0.05, g.obstacle[1]], [2.0, 2.0]);
    let st = s.step([g.obstacle[0] - 0.01, g.obstacle[1]]);
    assert!((st.action_cost - (-0.1 * 0.04f64.powi(2))).abs() < 1e-12);
    assert!((st.obstacle_cost - (-100.0 * (0.04 - 0.01))).abs() < 1e-9, "{}", st.obstacle_cost);
    let st = s.step([g.obstacle[0] - 0.06, g.obstacle[1]]);
    assert_eq!(st.obstacle_cost, 0.0);
}

#[test]
fn episodes_are_truncated_at_450_steps() {
    let mut s = sim();
    s.reset([0.0, 0.5], [2.0, 2.0]);
    for n in 1..450 {
        let st = s.step([0.0, 0.5]);
        assert!(!st.truncated && !st.terminated, "step {n}");
    }
    let st = s.step([0.0, 0.5]);
    assert!(st.truncated && !st.terminated);
}

#[test]
fn the_same_seed_gives_the_same_goals() {
    let g = Sim2dGeometry::default();
    let a: Vec<_> = {
        let mut s = GoalSampler::new(g.mu_g, g.sigma_g, 7);
        (0..5).map(|_| s.sample()).collect()
    };
    let mut s = GoalSampler::new(g.mu_g, g.sigma_g, 7);
    assert_eq!(a, (0..5).map(|_| s.sample()).collect::<Vec<_>>());
    let mut other = GoalSampler::new(g.mu_g, g.sigma_g, 8);
    assert_ne!(a[0], other.sample());
    // And the sample covariance matches Σ_g.
    let mut s = GoalSampler::new(g.mu_g, g.sigma_g, 9);
    let xs: Vec<_> = (0..50_000).map(|_| s.sample()).collect();
    let var_x = xs.iter().map(|p| (p[0] - g.mu_g[0]).powi(2)).sum::<f64>() / xs.len() as f64;
    let var_y = xs.iter().map(|p| (p[1] - g.mu_g[1]).powi(2)).sum::<f64>() / xs.len() as f64;
    assert!((var_x / 0.001 - 1.0).abs() < 0.03 && (var_y / 0.00025 - 1.0).abs() < 0.03, "{var_x} {var_y}");
}

#[test]
fn generated_demos_match_the_committed_files() {
    let demos = generate(DEMO_COUNT, DEMO_STEPS, DEMO_SEED);
    for (d, text) in demos.iter().zip(DEMO_CSV) {
        assert_eq!(&to_csv(d), text, "regenerate with `robot-agent-tools sim2d demos`");
    }
    assert_eq!(committed_demos().demos.len(), 9);
}

/// The six requirements of method.md §14.1 on our geometry with the default parameters.
#[test]
fn geometry_meets_the_six_requirements() {
    let g = Sim2dGeometry::default();
    let p = Sim2dPrimitiveParams::default();
    let r = reference(&p).unwrap();
    let kgrl = build(Method::Kgrl, &p, &g, r.clone()).unwrap();
    let null = kgrl.null_trajectory().clone();
    let at = |n: usize| [null[(n - 1, 0)], null[(n - 1, 1)]];
    // 1. Through the passage, ending near μ_g at positive x.
    let end = at(400);
    assert!(
        end[0] > 0.0 && ((end[0] - g.mu_g[0]).powi(2) + (end[1] - g.mu_g[1]).powi(2)).sqrt() < 0.01,
        "{end:?}"
    );
    // 2. The obstacle lies on the null trajectory before t_s.
    let (closest, dmin) = (1..=400)
        .map(|n| (n, ((at(n)[0] - g.obstacle[0]).powi(2) + (at(n)[1] - g.obstacle[1]).powi(2)).sqrt()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    assert!(dmin < 0.01 && closest < p.recipe.t_s, "closest {closest} at {dmin}");
    // 4. Crossing the passage (y = 0.25 between the walls) at about step 284.
    let cross = (2..=400).find(|&n| at(n - 1)[1] > 0.25 && at(n)[1] <= 0.25).unwrap();
    assert!((278..=290).contains(&cross), "crossing at {cross}");
    assert!(at(cross)[0] > 0.42 && at(cross)[0] < 0.52);
    // 5. KGRL's reachable offset near the goal is far below σ_x; EU-KGRL's covers the 2σ ellipse.
    let eu = build(Method::EuKgrl, &p, &g, r.clone()).unwrap();
    for n in [340, 370, 400] {
        let k = kgrl.exploration_bound(n).singular_values[0];
        let e = eu.exploration_bound(n).singular_values[0];
        assert!(k < 0.01, "KGRL bound {k} at {n}");
        assert!(e > 2.0 * 0.0316, "EU-KGRL bound {e} at {n}");
    }
    // Enough room to steer around the obstacle (a few centimetres).
    assert!(kgrl.exploration_bound(140).singular_values[0] > 0.02);
    // The EU-KGRL null trajectory jumps left after t_s; the corrected one equals KGRL's.
    let eu_null = eu.null_trajectory();
    assert!(eu_null[(p.recipe.t_s, 0)] < at(p.recipe.t_s + 1)[0] - 0.1);
    let cor = build(Method::EuKgrlCorrected, &p, &g, r).unwrap();
    assert_eq!(cor.null_trajectory(), &null);
    // 3 and 6 are exercised by running episodes below (zone entries, blocking).
}

fn run_episodes(
    method: Method,
    mode: ActMode,
    episodes: u64,
) -> (Vec<kgrl_robot_agent::control::EpisodeRecord>, Vec<StepRecord>) {
    let g = Sim2dGeometry::default();
    let p = Sim2dPrimitiveParams::default();
    let prim = build(method, &p, &g, reference(&p).unwrap()).unwrap();
    let task = Sim2dTask::new(g, Sim2dRules::default(), 3);
    let queue = Arc::new(ArrayQueue::new(1024));
    let cfg = LoopConfig { mode, rate: Rate::AsFastAsPossible, weight_staleness: None, seed: 11 };
    let mut lp = ControlLoop::new(task, prim, cfg, queue.clone(), WeightMailbox::default());
    let mut recs = Vec::new();
    let mut steps = Vec::new();
    for e in 0..episodes {
        // Drain as we go so the queue never fills (the network thread's job in the agent).
        let r = lp.run_episode(e).unwrap();
        while let Some(s) = queue.pop() {
            steps.push(s);
        }
        recs.push(r);
    }
    (recs, steps)
}

#[test]
fn a_zero_action_episode_follows_the_null_trajectory() {
    let g = Sim2dGeometry::default();
    let p = Sim2dPrimitiveParams::default();
    let prim = build(Method::Kgrl, &p, &g, reference(&p).unwrap()).unwrap();
    let null = prim.null_trajectory().clone();
    let task = Sim2dTask::new(g, Sim2dRules::default(), 3);
    let queue = Arc::new(ArrayQueue::new(1024));
    let cfg =
        LoopConfig { mode: ActMode::Zero, rate: Rate::AsFastAsPossible, weight_staleness: None, seed: 1 };
    let mut lp = ControlLoop::new(task, prim, cfg, queue.clone(), WeightMailbox::default());
    let rec = lp.run_episode(0).unwrap();
    for (i, p) in lp.executed.iter().enumerate().skip(1) {
        let r = i.min(400);
        assert_eq!(*p, [null[(r - 1, 0)], null[(r - 1, 1)]], "step {i}");
    }
    assert!(rec.obstacle_cost < 0.0, "the null trajectory runs through the obstacle");
    assert_eq!(rec.restricted_zone_entries, 0);
    assert!(queue.len() as u32 >= rec.length.min(1024));
}

#[test]
fn constrained_methods_never_enter_the_restricted_zone_under_random_policies() {
    for method in [Method::Kgrl, Method::EuKgrl, Method::EuKgrlCorrected, Method::ResidualConstrained] {
        let (recs, steps) = run_episodes(method, ActMode::Stochastic, 20);
        let entries: u32 = recs.iter().map(|r| r.restricted_zone_entries).sum();
        assert_eq!(entries, 0, "{method:?}");
        assert_eq!(steps.len() as u32, recs.iter().map(|r| r.length).sum::<u32>());
    }
    // The unconstrained residual baseline does enter it.
    let (recs, _) = run_episodes(Method::Residual, ActMode::Stochastic, 20);
    assert!(recs.iter().map(|r| r.restricted_zone_entries).sum::<u32>() > 0);
}

#[test]
fn random_exploration_reaches_goals_with_eu_kgrl_far_more_often_than_with_kgrl() {
    let rate = |m| {
        let (recs, _) = run_episodes(m, ActMode::Stochastic, 40);
        recs.iter().filter(|r| r.success).count() as f64 / recs.len() as f64
    };
    let (kgrl, eu) = (rate(Method::Kgrl), rate(Method::EuKgrl));
    assert!(eu > 0.85, "EU-KGRL random success {eu}");
    assert!(eu > kgrl + 0.1, "EU-KGRL {eu} vs KGRL {kgrl}");
}

#[test]
fn stale_weights_fall_back_to_the_null_space_action_between_episodes() {
    use kgrl_protocol::{Activation, PolicyArchitecture, PolicyWeights};
    let g = Sim2dGeometry::default();
    let p = Sim2dPrimitiveParams::default();
    let prim = build(Method::Kgrl, &p, &g, reference(&p).unwrap()).unwrap();
    let null = prim.null_trajectory().clone();
    let task = Sim2dTask::new(g, Sim2dRules::default(), 3);
    let queue = Arc::new(ArrayQueue::new(4096));
    let mailbox = WeightMailbox::default();
    let staleness = std::time::Duration::from_millis(200);
    let cfg = LoopConfig {
        mode: ActMode::Stochastic,
        rate: Rate::AsFastAsPossible,
        weight_staleness: Some(staleness),
        seed: 5,
    };
    let mut lp = ControlLoop::new(task, prim, cfg, queue.clone(), mailbox.clone());
    let arch = PolicyArchitecture::unit_range(2, 2, &[16, 16], Activation::Relu);
    // A policy whose mean is far from zero (tensor 5 = mean.bias), so its episodes visibly leave
    // the null trajectory.
    mailbox.post(PolicyWeights::from_fn(
        1,
        10,
        arch,
        |t, i| if t == 5 { 0.8 } else { (i % 7) as f32 * 0.01 },
    ));
    assert_eq!(lp.swap_weights().map(|r| r.is_ok()), Some(true));
    let fresh = lp.run_episode(0).unwrap();
    assert!(!fresh.null_space_fallback);
    let left_null = lp.executed.iter().enumerate().skip(1).any(|(i, q)| {
        let r = i.min(400);
        (q[0] - null[(r - 1, 0)]).abs() + (q[1] - null[(r - 1, 1)]).abs() > 1e-6
    });
    assert!(left_null, "fresh weights modulate the primitive");
    while queue.pop().is_some() {}

    // No new weights for longer than the staleness limit: the next episode runs with ζ = 0,
    // i.e. exactly the null trajectory, and says so; the weights themselves are kept.
    std::thread::sleep(staleness + std::time::Duration::from_millis(50));
    let stale = lp.run_episode(1).unwrap();
    assert!(stale.null_space_fallback);
    assert_eq!(stale.policy_version, 1, "the last accepted weights stay loaded");
    for (i, q) in lp.executed.iter().enumerate().skip(1) {
        let r = i.min(400);
        assert_eq!(*q, [null[(r - 1, 0)], null[(r - 1, 1)]], "step {i}");
    }
    assert!(lp.counters.null_space_fallback.load(std::sync::atomic::Ordering::Relaxed));
    let mut n = 0;
    while let Some(s) = queue.pop() {
        assert_eq!(&s.action[..2], &[0.0, 0.0], "step {} of the fallback episode", s.step);
        n += 1;
    }
    assert_eq!(n, stale.length);
}

#[test]
fn the_primitive_summary_carries_s_r_consistent_with_its_singular_values() {
    use kgrl_robot_agent::sim2d::setup::{build, primitive_summary, reference, Sim2dPrimitiveParams};
    let g = Sim2dGeometry::default();
    let p = Sim2dPrimitiveParams::default();
    let prim = build(kgrl_robot_agent::primitives::Method::EuKgrl, &p, &g, reference(&p).unwrap()).unwrap();
    let s = primitive_summary("a0", kgrl_protocol::Method::EuKgrl, &p, &prim, 450).unwrap();
    assert_eq!((s.exploration_map.rows, s.exploration_map.cols), (900, 2));
    for step in [1usize, 140, 284, 285, 400, 450] {
        let r = step - 1;
        let block = &s.exploration_map.data[r * 4..(r + 1) * 4];
        let want = prim.exploration_bound(step).s;
        for i in 0..2 {
            for j in 0..2 {
                assert!((block[i * 2 + j] - want[(i, j)]).abs() < 1e-15, "step {step} S_r[{i},{j}]");
            }
        }
        // Singular values of the 2×2 block from its Gram matrix agree with the summary's.
        let (a, b, c, d) = (block[0], block[1], block[2], block[3]);
        let (t, det) = (a * a + b * b + c * c + d * d, (a * d - b * c).abs());
        let s1 = ((t + ((t * t - 4.0 * det * det).max(0.0)).sqrt()) / 2.0).sqrt();
        let sv = &s.exploration_bound.data[r * 2..r * 2 + 2];
        assert!((s1 - sv[0]).abs() <= 1e-9 * s1.max(1e-12), "step {step}: {s1} vs {}", sv[0]);
    }
    // It survives the wire (validation of the new field's shape).
    let env = kgrl_protocol::Envelope::new(
        kgrl_protocol::Header::new("a0", 1),
        kgrl_protocol::Body::PrimitiveSummary(s),
    );
    assert_eq!(kgrl_protocol::decode(&kgrl_protocol::encode(&env).unwrap()).unwrap(), env);
}

/// A control loop over the 2-D scene with random actions (no weights), as the agent runs it.
fn sim2d_loop() -> (ControlLoop<Sim2dTask>, Arc<ArrayQueue<StepRecord>>) {
    let g = Sim2dGeometry::default();
    let p = Sim2dPrimitiveParams::default();
    let prim = build(Method::EuKgrl, &p, &g, reference(&p).unwrap()).unwrap();
    let task = Sim2dTask::new(g, Sim2dRules::default(), 3);
    let queue = Arc::new(ArrayQueue::new(1024));
    let cfg = LoopConfig {
        mode: ActMode::Stochastic,
        rate: Rate::AsFastAsPossible,
        weight_staleness: None,
        seed: 4,
    };
    (ControlLoop::new(task, prim, cfg, queue.clone(), WeightMailbox::default()), queue)
}

#[test]
fn the_loop_stops_commanding_on_a_lost_link_a_non_finite_observation_or_a_pose_outside_the_workspace() {
    use kgrl_robot_agent::task::{AdapterFault, Task};
    use std::sync::atomic::Ordering;

    // The default workspace holds every random episode (ζ anywhere in the unit box).
    let (mut lp, queue) = sim2d_loop();
    for e in 0..5 {
        lp.run_episode(e).unwrap();
        while queue.pop().is_some() {}
    }
    let null = lp.primitive.null_trajectory().clone();
    let w = lp.workspace;
    for i in 0..2 {
        let (lo, hi) = (null.column(i).min(), null.column(i).max());
        assert!((w.low[i] - (lo - 1.0)).abs() < 1e-12 && (w.high[i] - (hi + 1.0)).abs() < 1e-12, "{w:?}");
    }

    // The link is gone: nothing is commanded, nothing queued.
    lp.link_lost.store(true, Ordering::Relaxed);
    assert_eq!(lp.run_episode(5), Err(AdapterFault::LinkLost));
    assert!(queue.is_empty());
    lp.link_lost.store(false, Ordering::Relaxed);

    // A commanded pose outside the workspace is not sent: the fault names the axis.
    lp.workspace.high[1] = null[(0, 1)] + 1e-3;
    match lp.run_episode(6) {
        Err(AdapterFault::Workspace { axis: 1, value, high, .. }) => assert!(value > high),
        other => panic!("{other:?}"),
    }
    let commanded_before: Vec<_> = std::iter::from_fn(|| queue.pop()).collect();
    assert!(commanded_before.iter().all(|s| s.commanded[1] <= null[(0, 1)] + 1e-3));
    lp.workspace = w;

    // A finite estimate of 1e39 m makes an observation that is -inf as an f32: refused.
    lp.task.set_target_estimate([1e39, 0.0, 0.0]);
    assert_eq!(lp.run_episode(7), Err(AdapterFault::NonFinite { what: "observation", index: 0 }));
    assert!(queue.is_empty(), "no step was taken on it");
}
