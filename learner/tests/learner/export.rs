//! Export: plain tensors, evaluated by naive pure-Rust matrix-vector products, give the tch
//! actor's deterministic action.

use crate::common;

use common::{filled_learner, host};
use kgrl_learner::export::ExportedActor;
use tch::Tensor;

#[test]
fn naive_evaluation_of_export_equals_tch_actor() {
    let mut l = filled_learner(71, 7, 3, 100);
    for _ in 0..3 {
        l.train_step();
    }
    let e = l.export_policy();
    assert_eq!(e.version, 1);
    assert_eq!(l.export_policy().version, 2);
    assert_eq!(e.layer_sizes, vec![7, 32, 32]);
    assert_eq!((e.obs_dim, e.act_dim), (7, 3));
    assert_eq!(e.activation, "relu");
    let names: Vec<&str> = e.tensors.iter().map(|(n, _, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "trunk.0.weight",
            "trunk.0.bias",
            "trunk.1.weight",
            "trunk.1.bias",
            "mu.weight",
            "mu.bias",
            "log_std.weight",
            "log_std.bias"
        ]
    );
    assert_eq!(e.tensor("trunk.0.weight").unwrap().0, &[32, 7]);
    assert_eq!(e.tensor("mu.weight").unwrap().0, &[3, 32]);
    for (n, shape, v) in &e.tensors {
        assert_eq!(shape.iter().product::<usize>(), v.len(), "{n}");
    }

    let mut worst = 0.0f32;
    for k in 0..50 {
        let obs: Vec<f32> = (0..7).map(|i| ((k * 7 + i) as f32 * 0.731).sin() * 2.0).collect();
        let naive = e.deterministic_action(&obs);
        let tch_a = host(&tch::no_grad(|| l.tqc.actor.deterministic(&Tensor::from_slice(&obs).view([1, 7]))));
        assert_eq!(l.act(&obs, None), tch_a);
        for (a, b) in naive.iter().zip(&tch_a) {
            worst = worst.max((a - b).abs());
        }
    }
    assert!(worst < 1e-5, "naive vs tch: {worst:e}");

    // Plain data: round-trips through serde.
    let json = serde_json::to_string(&e).unwrap();
    assert_eq!(serde_json::from_str::<ExportedActor>(&json).unwrap(), e);
}
