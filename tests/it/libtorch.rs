//! Real libtorch through tch: a module built in Rust trains, and its TorchScript
//! export loads back with the shapes and values it had.

use tch::nn::{self, Module, OptimizerConfig};
use tch::{CModule, Device, Kind, Tensor};

use crate::support::assert_close;

fn mlp(vs: &nn::Path<'_>) -> nn::Sequential {
    nn::seq().add(nn::linear(vs / "l1", 4, 32, Default::default())).add_fn(|x| x.relu()).add(nn::linear(
        vs / "l2",
        32,
        3,
        Default::default(),
    ))
}

/// Forward gives `[batch, 3]`, and 200 Adam steps on a linear target cut the
/// mean-squared error at least tenfold.
#[test]
fn small_module_trains_with_adam() {
    tch::manual_seed(7);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = mlp(&vs.root());
    let x = Tensor::randn([256, 4], (Kind::Float, Device::Cpu));
    let w =
        Tensor::from_slice(&[1.0f32, -2.0, 0.5, 0.0, 3.0, 1.0, -1.0, 0.5, 2.0, 0.0, 1.0, -0.5]).view([4, 3]);
    let y = x.matmul(&w) + 0.25;

    assert_eq!(net.forward(&x).size(), [256, 3]);
    let loss = |net: &nn::Sequential| net.forward(&x).mse_loss(&y, tch::Reduction::Mean);
    let before = loss(&net).double_value(&[]);
    let mut opt = nn::Adam::default().build(&vs, 1e-2).unwrap();
    for _ in 0..200 {
        opt.backward_step(&loss(&net));
    }
    let after = loss(&net).double_value(&[]);
    assert!(after < before / 10.0, "loss went from {before} to only {after}");
}

/// A frozen module traced to TorchScript, saved and loaded again, maps `[5, 4]` to
/// `[5, 3]` and gives the same numbers as the Rust module.
#[test]
fn torchscript_file_round_trips() {
    tch::manual_seed(11);
    let mut vs = nn::VarStore::new(Device::Cpu);
    let net = mlp(&vs.root());
    vs.freeze();
    let example = Tensor::randn([1, 4], (Kind::Float, Device::Cpu));
    let traced =
        CModule::create_by_tracing("Mlp", "forward", &[example], &mut |inputs| vec![net.forward(&inputs[0])])
            .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mlp.pt");
    traced.save(&path).unwrap();

    let loaded = CModule::load(&path).unwrap();
    let x = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
    let got = tch::no_grad(|| loaded.forward_ts(&[&x])).unwrap();
    assert_eq!(got.size(), [5, 3]);
    let want = tch::no_grad(|| net.forward(&x));
    let max_diff = (got - want).abs().max().double_value(&[]);
    assert_close("max |torchscript - rust|", max_diff, 0.0, 1e-6);
}
