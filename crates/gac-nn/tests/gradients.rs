//! Every layer's backward pass against central finite differences in f64 (max relative error
//! below 1e-6), and f32 forwards against f64 forwards.

mod common;

use common::{dot, Composite};
use gac_nn::gradcheck::{check, test_values};
use gac_nn::param::{convert_values, Module};
use gac_nn::{Activation, ActivationLayer, CosineEmbedding, Gru, Linear, Mlp, Mode};
use rand::SeedableRng;

const TOL: f64 = 1e-6;

fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

/// Checks the parameter gradients of `module` for loss = <forward(params), w>.
fn check_params<M: Module<f64>>(
    what: &str,
    module: &mut M,
    forward: &mut dyn FnMut(&mut M) -> Vec<f64>,
    backward: &mut dyn FnMut(&mut M, &[f64]),
) {
    let out = forward(module);
    let w = test_values(out.len(), 99, -1.0, 1.0);
    module.zero_grad();
    forward(module);
    backward(module, &w);
    let analytical = module.flat_grads();
    let x0 = module.flat_values();
    let mut loss = |p: &[f64]| {
        module.set_flat_values(p);
        dot(&forward(module), &w)
    };
    check(what, &mut loss, &x0, &analytical, TOL);
}

#[test]
fn linear_parameter_and_input_gradients() {
    let (rows, i, o) = (5, 7, 4);
    let x = test_values(rows * i, 1, -1.0, 1.0);
    let mut lin = Linear::<f64>::new("fc", i, o, &mut rng(1));
    let xc = x.clone();
    check_params("linear params", &mut lin, &mut |l| l.forward(&xc, rows, Mode::Train).to_vec(), &mut |l, w| {
        l.backward(w, None)
    });
    let w = test_values(rows * o, 2, -1.0, 1.0);
    lin.forward(&x, rows, Mode::Train);
    let mut dx = vec![0.0; rows * i];
    lin.backward(&w, Some(&mut dx));
    let mut loss = |x: &[f64]| dot(lin.clone().forward(x, rows, Mode::Infer), &w);
    check("linear input", &mut loss, &x, &dx, TOL);
}

#[test]
fn activation_gradients() {
    // Keep inputs away from the kink at 0, where the derivative is not defined.
    let x: Vec<f64> =
        test_values(40, 3, -2.0, 2.0).into_iter().map(|v| if v.abs() < 0.05 { v + 0.1 } else { v }).collect();
    let w = test_values(40, 4, -1.0, 1.0);
    for kind in
        [Activation::Relu, Activation::LEAKY, Activation::LeakyRelu(0.2), Activation::Tanh, Activation::Identity]
    {
        let mut layer = ActivationLayer::<f64>::new(kind);
        layer.forward(&x, Mode::Train);
        let mut dx = vec![0.0; 40];
        layer.backward(&w, &mut dx);
        let mut loss = |x: &[f64]| dot(ActivationLayer::new(kind).forward(x, Mode::Infer), &w);
        check(&format!("{kind:?}"), &mut loss, &x, &dx, TOL);
    }
}

#[test]
fn cosine_embedding_gradient() {
    for (lo, hi) in [(0.0, 1.0), (-1.0, 1.0)] {
        let x = test_values(9, 5, lo, hi);
        let mut cos = CosineEmbedding::<f64>::new(6);
        let w = test_values(9 * 6, 6, -1.0, 1.0);
        cos.forward(&x, Mode::Train);
        let mut dx = vec![0.0; 9];
        cos.backward(&w, &mut dx);
        let mut loss = |x: &[f64]| dot(CosineEmbedding::new(6).forward(x, Mode::Infer), &w);
        check("cosine", &mut loss, &x, &dx, TOL);
    }
}

#[test]
fn gru_unrolled_one_to_six_steps() {
    let (rows, input, hidden) = (3, 5, 4);
    for steps in 1..=6 {
        for given_h0 in [false, true] {
            let x = test_values(steps * rows * input, 10 + steps as u64, -1.0, 1.0);
            let h0 = test_values(rows * hidden, 20, -0.8, 0.8);
            let h0_opt = given_h0.then_some(h0.as_slice());
            let mut gru = Gru::<f64>::new("gru", input, hidden, &mut rng(steps as u64));
            let what = format!("gru params steps={steps} h0={given_h0}");
            let (xc, h0c) = (x.clone(), h0_opt.map(|h| h.to_vec()));
            check_params(
                &what,
                &mut gru,
                &mut |g| g.forward(&xc, steps, rows, h0c.as_deref(), Mode::Train).to_vec(),
                &mut |g, w| g.backward(w, None, None),
            );
            // Input and initial-state gradients.
            let w = test_values(steps * rows * hidden, 30, -1.0, 1.0);
            gru.forward(&x, steps, rows, h0_opt, Mode::Train);
            let mut dx = vec![0.0; x.len()];
            let mut dh0 = vec![0.0; rows * hidden];
            gru.backward(&w, Some(&mut dx), Some(&mut dh0));
            let mut loss_x = |x: &[f64]| dot(gru.clone().forward(x, steps, rows, h0_opt, Mode::Infer), &w);
            check(&format!("gru input steps={steps} h0={given_h0}"), &mut loss_x, &x, &dx, TOL);
            let mut loss_h = |h: &[f64]| dot(gru.clone().forward(&x, steps, rows, Some(h), Mode::Infer), &w);
            let at = if given_h0 { h0.clone() } else { vec![0.0; rows * hidden] };
            check(&format!("gru h0 steps={steps} h0={given_h0}"), &mut loss_h, &at, &dh0, TOL);
        }
    }
}

#[test]
fn gru_projected_path_equals_plain_path() {
    let (steps, rows, input, hidden) = (3, 4, 6, 5);
    let x = test_values(steps * rows * input, 41, -1.0, 1.0);
    let w = test_values(steps * rows * hidden, 42, -1.0, 1.0);
    let mut plain = Gru::<f64>::new("gru", input, hidden, &mut rng(7));
    let mut projected = plain.clone();
    let out_plain = plain.forward(&x, steps, rows, None, Mode::Train).to_vec();
    plain.backward(&w, None, None);
    let mut gi = vec![0.0; steps * rows * 3 * hidden];
    projected.input_projection_into(&x, steps * rows, &mut gi);
    projected.projection_mut(steps, rows).copy_from_slice(&gi);
    let out_proj = projected.forward_projected(steps, rows, None, Mode::Train).to_vec();
    assert_eq!(out_plain, out_proj);
    projected.backward_projected(&w, None);
    assert_eq!(plain.weight_hh.grad, projected.weight_hh.grad);
    assert_eq!(plain.projection_grad(), projected.projection_grad());
}

#[test]
fn mlp_gradients() {
    // Also with one output, whose last layer's backward is fused with the hidden activation's.
    let rows = 6;
    let x = test_values(rows * 5, 50, -1.0, 1.0);
    let kinds = [
        (Activation::LEAKY, Activation::Identity),
        (Activation::Tanh, Activation::Tanh),
        (Activation::Relu, Activation::Tanh),
    ];
    for ((hidden, output), sizes) in kinds.into_iter().flat_map(|k| [(k, [5, 7, 4, 3]), (k, [5, 7, 4, 1])]) {
        let mut mlp = Mlp::<f64>::new("q", &sizes, hidden, output, &mut rng(3));
        let xc = x.clone();
        check_params("mlp params", &mut mlp, &mut |m| m.forward(&xc, rows, Mode::Train).to_vec(), &mut |m, w| {
            m.backward(w, None)
        });
        let w = test_values(rows * sizes[3], 51, -1.0, 1.0);
        mlp.forward(&x, rows, Mode::Train);
        let mut dx = vec![0.0; x.len()];
        mlp.backward(&w, Some(&mut dx));
        let mut loss = |x: &[f64]| dot(mlp.clone().forward(x, rows, Mode::Infer), &w);
        check("mlp input", &mut loss, &x, &dx, TOL);
    }
    let names =
        Mlp::<f64>::new("q1", &[5, 7, 4, 3], Activation::LEAKY, Activation::Identity, &mut rng(3)).param_names();
    assert_eq!(names, ["q1.0.weight", "q1.0.bias", "q1.2.weight", "q1.2.bias", "q1.4.weight", "q1.4.bias"]);
}

#[test]
fn composite_actor_shaped_network() {
    let (obs, hidden, n_cos, rows, dims) = (4, 6, 5, 3, 3);
    let state = test_values(rows * obs, 60, -1.0, 1.0);
    let tau = test_values(rows * dims, 61, 0.0, 1.0);
    let target = test_values(rows * dims, 62, -0.9, 0.9);
    let mut net = Composite::<f64>::new(obs, hidden, n_cos, 5);
    let (s, t, a) = (state.clone(), tau.clone(), target.clone());
    check_params("composite params", &mut net, &mut |n| n.forward(&s, &t, &a, rows, dims).to_vec(), &mut |n, w| {
        n.backward(w);
    });
    let w = test_values(rows * dims, 63, -1.0, 1.0);
    net.forward(&state, &tau, &target, rows, dims);
    let (dstate, dtau) = net.backward(&w);
    let values = net.flat_values();
    let mut loss_s = |s: &[f64]| {
        let mut n = Composite::<f64>::new(obs, hidden, n_cos, 5);
        n.set_flat_values(&values);
        dot(n.forward(s, &tau, &target, rows, dims), &w)
    };
    check("composite state", &mut loss_s, &state, &dstate, TOL);
    let mut loss_t = |t: &[f64]| {
        let mut n = Composite::<f64>::new(obs, hidden, n_cos, 5);
        n.set_flat_values(&values);
        dot(n.forward(&state, t, &target, rows, dims), &w)
    };
    check("composite tau", &mut loss_t, &tau, &dtau, TOL);
}

#[test]
fn f32_and_f64_forwards_agree() {
    let (obs, hidden, n_cos, rows, dims) = (5, 16, 8, 7, 4);
    let state = test_values(rows * obs, 70, -1.0, 1.0);
    let tau = test_values(rows * dims, 71, 0.0, 1.0);
    let target = test_values(rows * dims, 72, -0.9, 0.9);
    let mut n64 = Composite::<f64>::new(obs, hidden, n_cos, 9);
    let mut n32 = Composite::<f32>::new(obs, hidden, n_cos, 9);
    convert_values(&n64, &mut n32);
    let out64 = n64.forward(&state, &tau, &target, rows, dims).to_vec();
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let out32 = n32.forward(&f(&state), &f(&tau), &f(&target), rows, dims).to_vec();
    let scale = out64.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for (a, b) in out32.iter().zip(&out64) {
        assert!((*a as f64 - b).abs() <= 1e-5 * scale.max(1e-3), "f32 {a} vs f64 {b}");
    }
    // And a wide MLP, where f32 rounding accumulates over long sums.
    let x = test_values(32 * 14, 73, -1.0, 1.0);
    let mut m64 = Mlp::<f64>::new("q", &[14, 400, 300, 1], Activation::LEAKY, Activation::Identity, &mut rng(4));
    let mut m32 = Mlp::<f32>::new("q", &[14, 400, 300, 1], Activation::LEAKY, Activation::Identity, &mut rng(4));
    convert_values(&m64, &mut m32);
    let y64 = m64.forward(&x, 32, Mode::Infer).to_vec();
    let y32 = m32.forward(&f(&x), 32, Mode::Infer).to_vec();
    let scale = y64.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for (a, b) in y32.iter().zip(&y64) {
        assert!((*a as f64 - b).abs() <= 1e-5 * scale, "mlp f32 {a} vs f64 {b}");
    }
}

#[test]
fn mlp_infer_with_scratch_equals_forward() {
    for sizes in [&[5usize, 7, 3][..], &[5, 7, 4, 3], &[5, 3]] {
        let mut mlp = Mlp::<f64>::new("q", sizes, Activation::LEAKY, Activation::Tanh, &mut rng(8));
        let x = test_values(4 * 5, 80, -1.0, 1.0);
        let mut scratch = gac_nn::MlpScratch::default();
        let a = mlp.infer(&x, 4, &mut scratch).to_vec();
        assert_eq!(a, mlp.forward(&x, 4, Mode::Infer));
    }
}
