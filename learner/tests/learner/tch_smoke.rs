//! libtorch through `tch` for real: a small MLP trained a few Adam steps on CPU; the loss must
//! fall.

use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

#[test]
fn mlp_trains_with_adam_on_cpu_and_the_loss_falls() {
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let p = vs.root();
    let net = nn::seq()
        .add(nn::linear(&p / "l1", 2, 64, Default::default()))
        .add_fn(|x| x.relu())
        .add(nn::linear(&p / "l2", 64, 1, Default::default()));
    let mut opt = nn::Adam::default().build(&vs, 1e-2).unwrap();
    let x = Tensor::rand([512, 2], (Kind::Float, Device::Cpu)) * 4.0 - 2.0;
    let y = (x.select(1, 0).sin() + x.select(1, 1).square()).unsqueeze(1);
    let mut losses = Vec::new();
    for _ in 0..200 {
        let loss = net.forward(&x).mse_loss(&y, tch::Reduction::Mean);
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
    }
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(losses[199] < 0.1 * losses[0], "loss {} -> {}", losses[0], losses[199]);
}
