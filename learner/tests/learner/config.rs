//! Configuration: sb3 defaults, thesis presets, `ent_coef` / `target_entropy` spellings, TOML.

use kgrl_learner::config::{DeviceChoice, EntCoef, TargetEntropy, TqcConfig};

#[test]
fn defaults_are_sb3_contrib_defaults() {
    let c = TqcConfig::default();
    assert_eq!(c.learning_rate, 3e-4);
    assert_eq!(c.buffer_size, 1_000_000);
    assert_eq!(c.learning_starts, 100);
    assert_eq!(c.batch_size, 256);
    assert_eq!(c.tau, 0.005);
    assert_eq!(c.gamma, 0.99);
    assert_eq!((c.train_freq, c.gradient_steps), (1, 1));
    assert_eq!(c.ent_coef, EntCoef::Auto { init: 1.0 });
    assert_eq!(c.target_entropy, TargetEntropy::Auto);
    assert_eq!(c.target_entropy.resolve(6), -6.0);
    assert_eq!(c.target_update_interval, 1);
    assert_eq!(c.top_quantiles_to_drop_per_net, 2);
    assert_eq!((c.n_quantiles, c.n_critics), (25, 2));
    assert_eq!(c.net_arch, vec![256, 256]);
    assert_eq!(c.adam_betas, (0.9, 0.999));
    assert_eq!(c.adam_eps, 1e-8);
    assert_eq!(c.n_target_quantiles(), 46);
    assert!(c.validate().is_ok());
}

#[test]
fn thesis_presets() {
    let s = TqcConfig::thesis_sim();
    assert_eq!((s.learning_rate, s.tau, s.gamma), (1e-3, 0.02, 0.99));
    assert_eq!((s.train_freq, s.gradient_steps), (8, 8));
    assert_eq!(s.ent_coef, EntCoef::Auto { init: 1.0 });
    assert_eq!(s.target_entropy.resolve(2), -2.0);
    assert_eq!(s.net_arch, vec![256, 256]);
    let r = TqcConfig::thesis_robot();
    assert_eq!((r.learning_rate, r.tau, r.gamma), (1e-3, 0.01, 0.995));
    assert_eq!((r.train_freq, r.gradient_steps), (8, 8));
    assert_eq!(r.ent_coef, EntCoef::Auto { init: 0.1 });
    assert_eq!(r.target_entropy.resolve(6), -6.0);
    // Everything else is the default.
    let d = TqcConfig::default();
    assert_eq!((r.batch_size, r.buffer_size, r.n_quantiles), (d.batch_size, d.buffer_size, d.n_quantiles));
}

#[test]
fn ent_coef_spellings() {
    assert_eq!("auto".parse::<EntCoef>().unwrap(), EntCoef::Auto { init: 1.0 });
    assert_eq!("auto_0.1".parse::<EntCoef>().unwrap(), EntCoef::Auto { init: 0.1 });
    assert_eq!("0.05".parse::<EntCoef>().unwrap(), EntCoef::Fixed(0.05));
    for bad in ["", "autox", "auto_", "auto_-1", "auto_0", "abc", "-0.1"] {
        assert!(bad.parse::<EntCoef>().is_err(), "{bad:?} should be rejected");
    }
    for e in [EntCoef::Auto { init: 1.0 }, EntCoef::Auto { init: 0.25 }, EntCoef::Fixed(0.3)] {
        assert_eq!(e.to_string().parse::<EntCoef>().unwrap(), e);
    }
}

#[test]
fn toml_round_trip_and_partial_tables() {
    let c = TqcConfig::from_toml(
        r#"
        learning_rate = 0.001
        ent_coef = "auto_0.1"
        target_entropy = -6
        device = "cpu"
        net_arch = [64, 64]
        "#,
    )
    .unwrap();
    assert_eq!(c.learning_rate, 1e-3);
    assert_eq!(c.ent_coef, EntCoef::Auto { init: 0.1 });
    assert_eq!(c.target_entropy, TargetEntropy::Value(-6.0));
    assert_eq!(c.device, DeviceChoice::Cpu);
    assert_eq!(c.net_arch, vec![64, 64]);
    assert_eq!(c.batch_size, 256, "missing keys keep the default");

    let fixed = TqcConfig::from_toml("ent_coef = 0.2\ntarget_entropy = \"auto\"").unwrap();
    assert_eq!(fixed.ent_coef, EntCoef::Fixed(0.2));
    assert_eq!(fixed.target_entropy, TargetEntropy::Auto);

    for preset in [TqcConfig::default(), TqcConfig::thesis_sim(), TqcConfig::thesis_robot()] {
        let s = toml::to_string(&preset).unwrap();
        assert_eq!(TqcConfig::from_toml(&s).unwrap(), preset, "{s}");
    }
    assert!(TqcConfig::from_toml("ent_coef = \"sometimes\"").is_err());
    assert!(TqcConfig::from_toml("no_such_key = 1").is_err());
}
