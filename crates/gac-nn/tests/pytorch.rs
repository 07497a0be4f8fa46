//! Agreement with PyTorch, tensor by tensor, on the fixtures written by
//! `benches/reference/make_nn_fixtures.py` (f32; tolerance 1e-5 relative to each tensor's scale).

mod common;

use std::path::PathBuf;

use common::Composite;
use gac_nn::io::TensorFile;
use gac_nn::param::Module;
use gac_nn::{clip_grad_norm, Activation, ActivationLayer, Adam, AdamConfig, CosineEmbedding, Gru, Linear, Mode};
use rand::SeedableRng;

fn fixture(name: &str) -> TensorFile {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name);
    TensorFile::open(&path).unwrap_or_else(|e| panic!("{e}"))
}

fn get(f: &TensorFile, name: &str) -> Vec<f32> {
    f.get::<f32>(name, None).unwrap_or_else(|e| panic!("{e}"))
}

#[track_caller]
fn assert_close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= 1e-5 * scale.max(1.0), "{what}[{i}]: rust {g} vs torch {w} (scale {scale})");
    }
}

fn rng() -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(0)
}

fn load_linear(f: &TensorFile) -> Linear<f32> {
    let mut lin = Linear::<f32>::new("", 7, 5, &mut rng());
    lin.weight.value = get(f, "weight");
    lin.bias.value = get(f, "bias");
    lin
}

#[test]
fn linear_matches_pytorch() {
    let f = fixture("linear.safetensors");
    let mut lin = load_linear(&f);
    assert_eq!(lin.param_names(), ["weight", "bias"]);
    let out = lin.forward(&get(&f, "input"), 4, Mode::Train).to_vec();
    assert_close("output", &out, &get(&f, "output"));
    let mut dx = vec![0.0; 4 * 7];
    lin.backward(&get(&f, "upstream"), Some(&mut dx));
    assert_close("grad.weight", &lin.weight.grad, &get(&f, "grad.weight"));
    assert_close("grad.bias", &lin.bias.grad, &get(&f, "grad.bias"));
    assert_close("grad.input", &dx, &get(&f, "grad.input"));
}

#[test]
fn adam_with_clipping_matches_pytorch() {
    let f = fixture("linear.safetensors");
    for case in ["adam", "adam_varying"] {
        let mut lin = load_linear(&f);
        let mut adam = Adam::<f32>::new(AdamConfig::with_lr(1e-2));
        for step in 1..=3 {
            let (input, upstream) = if case == "adam" {
                (get(&f, "input"), get(&f, "upstream"))
            } else {
                (get(&f, &format!("{case}.step{step}.input")), get(&f, &format!("{case}.step{step}.upstream")))
            };
            lin.zero_grad();
            lin.forward(&input, 4, Mode::Train);
            lin.backward(&upstream, None);
            let norm = clip_grad_norm(&mut lin, 0.5);
            let want_norm = get(&f, &format!("{case}.step{step}.total_norm"))[0];
            assert!(
                (norm as f32 - want_norm).abs() <= 1e-5 * want_norm,
                "{case} step {step}: norm {norm} vs {want_norm}"
            );
            adam.step(&mut lin);
            assert_close(
                &format!("{case} step {step} weight"),
                &lin.weight.value,
                &get(&f, &format!("{case}.step{step}.weight")),
            );
            assert_close(
                &format!("{case} step {step} bias"),
                &lin.bias.value,
                &get(&f, &format!("{case}.step{step}.bias")),
            );
        }
        assert_close("exp_avg.weight", &adam.exp_avg[0], &get(&f, &format!("{case}.exp_avg.weight")));
        assert_close("exp_avg_sq.weight", &adam.exp_avg_sq[0], &get(&f, &format!("{case}.exp_avg_sq.weight")));
        assert_close("exp_avg.bias", &adam.exp_avg[1], &get(&f, &format!("{case}.exp_avg.bias")));
        assert_close("exp_avg_sq.bias", &adam.exp_avg_sq[1], &get(&f, &format!("{case}.exp_avg_sq.bias")));
    }
}

#[test]
fn activations_match_pytorch() {
    let f = fixture("activations.safetensors");
    let x = get(&f, "input");
    let up = get(&f, "upstream");
    for (name, kind) in [("leaky_relu", Activation::LEAKY), ("relu", Activation::Relu), ("tanh", Activation::Tanh)] {
        let mut layer = ActivationLayer::<f32>::new(kind);
        assert_close(name, layer.forward(&x, Mode::Train), &get(&f, &format!("{name}.output")));
        let mut dx = vec![0.0; x.len()];
        layer.backward(&up, &mut dx);
        assert_close(name, &dx, &get(&f, &format!("grad.{name}.input")));
    }
}

#[test]
fn cosine_embedding_matches_pytorch() {
    let f = fixture("cosine.safetensors");
    for suffix in ["", "_signed"] {
        let x = get(&f, &format!("input{suffix}"));
        let mut cos = CosineEmbedding::<f32>::new(6);
        assert_close("cos output", cos.forward(&x, Mode::Train), &get(&f, &format!("output{suffix}")));
        let mut dx = vec![0.0; x.len()];
        cos.backward(&get(&f, &format!("upstream{suffix}")), &mut dx);
        // cos(6 pi x) has derivatives up to 6 pi; f32 rounding of the argument scales with it.
        let want = get(&f, &format!("grad.input{suffix}"));
        for (g, w) in dx.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-5 * 6.0 * std::f32::consts::PI * w.abs().max(1.0), "cos grad {g} vs {w}");
        }
    }
}

#[test]
fn gru_unroll_matches_pytorch() {
    let f = fixture("gru.safetensors");
    let mut gru = Gru::<f32>::new("", 6, 5, &mut rng());
    assert_eq!(gru.param_names(), ["weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"]);
    f.load_module("", &mut gru).unwrap();
    let x = get(&f, "input");
    for zero in [false, true] {
        let p = if zero { "zero_h0." } else { "" };
        gru.zero_grad();
        let h0 = get(&f, "h0");
        let out = gru.forward(&x, 4, 3, (!zero).then_some(h0.as_slice()), Mode::Train).to_vec();
        assert_close("gru output", &out, &get(&f, &format!("{p}output")));
        let mut dx = vec![0.0; x.len()];
        let mut dh0 = vec![0.0; 15];
        gru.backward(&get(&f, &format!("{p}upstream")), Some(&mut dx), Some(&mut dh0));
        for name in ["weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"] {
            let mut grad = Vec::new();
            gru.visit_params(&mut |q| {
                if q.name == name {
                    grad = q.grad.clone()
                }
            });
            assert_close(name, &grad, &get(&f, &format!("{p}grad.{name}")));
        }
        assert_close("grad.input", &dx, &get(&f, &format!("{p}grad.input")));
        if !zero {
            assert_close("grad.h0", &dh0, &get(&f, "grad.h0"));
        }
    }
}

#[test]
fn composite_network_matches_pytorch() {
    let f = fixture("composite.safetensors");
    let mut net = Composite::<f32>::new(5, 8, 6, 0);
    // The fixture also holds inputs and gradients, so the non-strict load (names and shapes).
    f.load_module("", &mut net).unwrap_or_else(|e| panic!("{e}"));
    let out = net.forward(&get(&f, "state"), &get(&f, "tau"), &get(&f, "target_action"), 4, 3).to_vec();
    assert_close("composite output", &out, &get(&f, "output"));
    let (dstate, dtau) = net.backward(&get(&f, "upstream"));
    let mut checked = 0;
    net.visit_params(&mut |p| {
        assert_close(&p.name, &p.grad, &get(&f, &format!("grad.{}", p.name)));
        checked += 1;
    });
    assert_eq!(checked, 14);
    assert_close("grad.state", &dstate, &get(&f, "grad.state"));
    assert_close("grad.tau", &dtau, &get(&f, "grad.tau"));
}
