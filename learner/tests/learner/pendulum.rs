//! Pendulum-v1 dynamics.

use kgrl_learner::pendulum::{angle_normalize, Pendulum, DT, MAX_EPISODE_STEPS, MAX_SPEED};
use std::f64::consts::PI;

#[test]
fn angle_normalize_is_floor_modulo() {
    for &(x, want) in &[
        (0.0, 0.0),
        (PI / 2.0, PI / 2.0),
        (3.0 * PI / 2.0, -PI / 2.0),
        (-3.0 * PI / 2.0, PI / 2.0),
        (7.0, 7.0 - 2.0 * PI),
    ] {
        assert!((angle_normalize(x) - want).abs() < 1e-12, "{x}");
    }
    assert_eq!(angle_normalize(PI), -PI);
}

#[test]
fn one_step_follows_gymnasium_equations() {
    let mut env = Pendulum::new(0);
    env.reset();
    env.theta = 0.4;
    env.theta_dot = -0.3;
    let s = env.step(5.0); // clipped to 2
    let cost = 0.4f64.powi(2) + 0.1 * 0.09 + 0.001 * 4.0;
    assert!((s.reward as f64 + cost).abs() < 1e-6);
    let thdot = -0.3 + (3.0 * 10.0 / 2.0 * 0.4f64.sin() + 3.0 * 2.0) * DT;
    assert!((env.theta_dot - thdot).abs() < 1e-12);
    assert!((env.theta - (0.4 + thdot * DT)).abs() < 1e-12);
    assert_eq!(s.obs, [env.theta.cos() as f32, env.theta.sin() as f32, env.theta_dot as f32]);
    assert!(!s.terminated && !s.truncated);
}

#[test]
fn resets_in_range_speed_clipped_truncated_at_200() {
    let mut env = Pendulum::new(3);
    for _ in 0..50 {
        env.reset();
        assert!((-PI..PI).contains(&env.theta) && (-1.0..1.0).contains(&env.theta_dot));
    }
    env.reset();
    let mut n = 0;
    loop {
        let s = env.step(2.0);
        n += 1;
        assert!(env.theta_dot.abs() <= MAX_SPEED);
        assert!(!s.terminated);
        if s.truncated {
            break;
        }
    }
    assert_eq!(n, MAX_EPISODE_STEPS);
    // Upright at rest with no torque stays put with zero cost.
    env.reset();
    env.theta = 0.0;
    env.theta_dot = 0.0;
    assert_eq!(env.step(0.0).reward, 0.0);
}
