//! The actors: agreement with PyTorch, the exact savings against the plain computation,
//! sampling against teacher forcing, and gradient checks in f64.

use std::path::PathBuf;

use gac_core::actor::{AiqnActor, IqnActor, SampleConstants, SampleScratch};
use gac_nn::gradcheck::{check, test_values};
use gac_nn::io::TensorFile;
use gac_nn::param::Module;
use rand::SeedableRng;

fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[test]
fn aiqn_training_forward_and_backward_match_pytorch() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../gac-nn/tests/fixtures/composite.safetensors");
    let f = TensorFile::open(&path).unwrap();
    let get = |n: &str| f.get::<f32>(n, None).unwrap();
    let mut actor = AiqnActor::<f32>::new(5, 3, 8, 6, &mut rng(0));
    actor.prev_embedding = gac_core::actor::PrevActionEmbedding::Reference;
    f.load_module("", &mut actor).unwrap_or_else(|e| panic!("{e}"));
    let rows: Vec<usize> = (0..4).collect();
    let pred = actor.train_forward(&get("state"), 4, &rows, &get("target_action"), &get("tau")).to_vec();
    let want = get("output");
    for (a, b) in pred.iter().zip(&want) {
        assert!((a - b).abs() < 1e-5 * b.abs().max(1.0), "{a} vs {b}");
    }
    actor.zero_grad();
    actor.train_forward(&get("state"), 4, &rows, &get("target_action"), &get("tau"));
    actor.train_backward(&get("upstream"));
    let mut checked = 0;
    actor.visit_params(&mut |p| {
        let want = get(&format!("grad.{}", p.name));
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1.0);
        for (a, b) in p.grad.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5 * scale, "{}: {a} vs {b}", p.name);
        }
        checked += 1;
    });
    assert_eq!(checked, 14);
}

/// Two candidates per state, computed once with the per-state savings (3 states, 6 rows) and
/// once plainly (each row its own copy of the state).
#[test]
fn per_state_savings_change_no_number() {
    let (obs, dims, hidden, n_cos) = (4, 3, 6, 5);
    let states = test_values(3 * obs, 1, -1.0, 1.0);
    let row_state = [0usize, 0, 1, 2, 2, 2];
    let dup: Vec<f64> = row_state.iter().flat_map(|&s| states[s * obs..(s + 1) * obs].to_vec()).collect();
    let identity: Vec<usize> = (0..row_state.len()).collect();
    let targets = test_values(6 * dims, 2, -0.9, 0.9);
    let taus = test_values(6 * dims, 3, 0.0, 1.0);
    let w = test_values(6 * dims, 4, -1.0, 1.0);
    let mut shared = AiqnActor::<f64>::new(obs, dims, hidden, n_cos, &mut rng(1));
    let mut plain = shared.clone();
    let a = shared.train_forward(&states, 3, &row_state, &targets, &taus).to_vec();
    let b = plain.train_forward(&dup, 6, &identity, &targets, &taus).to_vec();
    assert_eq!(a, b, "forward values");
    shared.train_backward(&w);
    plain.train_backward(&w);
    let (ga, gb) = (shared.flat_grads(), plain.flat_grads());
    for (x, y) in ga.iter().zip(&gb) {
        assert!((x - y).abs() <= 1e-12 * y.abs().max(1.0), "{x} vs {y}");
    }
    // The same holds for sampling: the grouped call equals per-row calls.
    let sample_taus = test_values(3 * 4 * dims, 5, 0.0, 1.0);
    let mut grouped = vec![0.0; 3 * 4 * dims];
    shared.sample(&mut SampleScratch::default(), &states, 3, 4, &sample_taus, &mut grouped);
    let dup4: Vec<f64> = (0..12).flat_map(|r| states[(r / 4) * obs..(r / 4 + 1) * obs].to_vec()).collect();
    let mut single = vec![0.0; 12 * dims];
    shared.sample(&mut SampleScratch::default(), &dup4, 12, 1, &sample_taus, &mut single);
    assert_eq!(grouped, single);
}

#[test]
fn sampling_equals_teacher_forcing_on_its_own_samples() {
    let (obs, dims) = (3, 4);
    let states = test_values(2 * obs, 10, -1.0, 1.0);
    let taus = test_values(2 * 5 * dims, 11, 0.0, 1.0);
    let row_state: Vec<usize> = (0..10).map(|r| r / 5).collect();
    let mut aiqn = AiqnActor::<f64>::new(obs, dims, 8, 6, &mut rng(2));
    let mut iqn = IqnActor::<f64>::new(obs, dims, 8, 7, 6, &mut rng(3));
    let mut scratch = SampleScratch::default();
    let mut samples = vec![0.0; 10 * dims];
    aiqn.sample(&mut scratch, &states, 2, 5, &taus, &mut samples);
    let forced = aiqn.train_forward(&states, 2, &row_state, &samples, &taus).to_vec();
    for (a, b) in forced.iter().zip(&samples) {
        assert!((a - b).abs() < 1e-14, "aiqn {a} vs {b}");
    }
    assert!(samples.iter().all(|a| a.abs() < 1.0));
    iqn.sample(&mut scratch, &states, 2, 5, &taus, &mut samples);
    let forced = iqn.train_forward(&states, 2, &row_state, &taus).to_vec();
    for (a, b) in forced.iter().zip(&samples) {
        assert!((a - b).abs() < 1e-14, "iqn {a} vs {b}");
    }
}

#[test]
fn two_sample_sets_at_the_same_states_give_the_bits_of_two_calls() {
    // The sampler draws the value samples and the candidates at the same states with one
    // per-state pass: each set must be exactly what a call of its own gives, also when a call
    // at other states came in between.
    let (obs, dims, n, per) = (4, 3, 3, 6);
    let states: Vec<f32> = test_values(n * obs, 20, -1.0, 1.0).into_iter().map(|x| x as f32).collect();
    let others: Vec<f32> = test_values(n * obs, 21, -1.0, 1.0).into_iter().map(|x| x as f32).collect();
    let tau =
        |seed| -> Vec<f32> { test_values(n * per * dims, seed, 0.0, 1.0).into_iter().map(|x| x as f32).collect() };
    let (ta, tb) = (tau(22), tau(23));
    let actor = AiqnActor::<f32>::new(obs, dims, 16, 8, &mut rng(4));
    let mut scratch = SampleScratch::default();
    let (mut a1, mut b1) = (vec![0.0f32; n * per * dims], vec![0.0f32; n * per * dims]);
    actor.sample(&mut scratch, &states, n, per, &ta, &mut a1);
    actor.sample(&mut scratch, &states, n, per, &tb, &mut b1);
    let mut elsewhere = vec![0.0f32; n * per * dims];
    actor.sample(&mut scratch, &others, n, per, &ta, &mut elsewhere);
    assert_ne!(elsewhere, a1, "the states must matter");
    let (mut a2, mut b2) = (vec![0.0f32; n * per * dims], vec![0.0f32; n * per * dims]);
    actor.sample_twice(&mut scratch, &states, n, per, (&ta, &mut a2), (&tb, &mut b2));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a1), bits(&a2));
    assert_eq!(bits(&b1), bits(&b2));
    assert_ne!(a1, b1, "the two sets differ");
    // The weights' part made once beforehand (the sampler's way) gives the same bits; made by
    // another actor, it is refused.
    let mut constants = SampleConstants::default();
    actor.sample_constants(&mut constants);
    let (mut a3, mut b3) = (vec![0.0f32; n * per * dims], vec![0.0f32; n * per * dims]);
    actor.sample_twice_with(Some(&constants), &mut scratch, &states, n, per, (&ta, &mut a3), (&tb, &mut b3));
    assert_eq!(bits(&a1), bits(&a3));
    assert_eq!(bits(&b1), bits(&b3));
    let other = AiqnActor::<f32>::new(obs, dims, 16, 8, &mut rng(5));
    let misuse = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        other.sample_twice_with(Some(&constants), &mut scratch, &states, n, per, (&ta, &mut a3), (&tb, &mut b3))
    }));
    assert!(misuse.is_err(), "constants of another actor must be refused");
}

#[test]
fn actor_parameter_gradients_in_f64() {
    let (obs, dims) = (3, 3);
    let states = test_values(2 * obs, 20, -1.0, 1.0);
    let row_state = [0usize, 1, 1, 0, 1];
    let targets = test_values(5 * dims, 21, -0.9, 0.9);
    let taus = test_values(5 * dims, 22, 0.0, 1.0);
    let w = test_values(5 * dims, 23, -1.0, 1.0);
    let mut aiqn = AiqnActor::<f64>::new(obs, dims, 5, 4, &mut rng(4));
    aiqn.zero_grad();
    aiqn.train_forward(&states, 2, &row_state, &targets, &taus);
    aiqn.train_backward(&w);
    let (x0, grads) = (aiqn.flat_values(), aiqn.flat_grads());
    let mut loss = |p: &[f64]| {
        aiqn.set_flat_values(p);
        dot(aiqn.train_forward(&states, 2, &row_state, &targets, &taus), &w)
    };
    check("aiqn", &mut loss, &x0, &grads, 1e-6);
    let mut iqn = IqnActor::<f64>::new(obs, dims, 5, 6, 4, &mut rng(5));
    iqn.zero_grad();
    iqn.train_forward(&states, 2, &row_state, &taus);
    iqn.train_backward(&w);
    let (x0, grads) = (iqn.flat_values(), iqn.flat_grads());
    let mut loss = |p: &[f64]| {
        iqn.set_flat_values(p);
        dot(iqn.train_forward(&states, 2, &row_state, &taus), &w)
    };
    check("iqn", &mut loss, &x0, &grads, 1e-6);
}

#[test]
fn training_pass_does_not_depend_on_the_thread_count() {
    // Enough candidates that 2 threads split the element-wise loops (gathers, the scatter of the
    // state gradients, the gates, the bias sums): every prediction and gradient must equal the
    // 1-thread pass bit for bit. Candidates come state by state, as the GAC update keeps them.
    let (obs, dims, hidden, n_cos, n_states, rows) = (5, 3, 48, 16, 60, 2400);
    assert!(gac_nn::par::with_threads(2, || gac_nn::par::parts(rows, 2 * hidden)) >= 2, "must split");
    let f = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
    let states = f(test_values(n_states * obs, 1, -1.0, 1.0));
    let row_state: Vec<usize> = (0..rows).map(|r| r * n_states / rows).collect();
    let targets = f(test_values(rows * dims, 2, -0.9, 0.9));
    let taus = f(test_values(rows * dims, 3, 0.0, 1.0));
    let w = f(test_values(rows * dims, 4, -1.0, 1.0));
    let run = |threads: usize| {
        let mut actor = AiqnActor::<f32>::new(obs, dims, hidden, n_cos, &mut rng(2));
        gac_nn::par::with_threads(threads, || {
            let pred = actor.train_forward(&states, n_states, &row_state, &targets, &taus).to_vec();
            actor.train_backward(&w);
            (
                pred.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                actor.flat_grads().iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            )
        })
    };
    let (one, two) = (run(1), run(2));
    assert!(one.1.iter().any(|&b| b != 0), "gradients flowed");
    assert_eq!(one.0, two.0, "predictions");
    assert_eq!(one.1, two.1, "gradients");
}

#[test]
fn bf16_operands_change_only_the_bias_sums_and_do_not_depend_on_the_thread_count() {
    // With the products on AMX (bf16 precision) the training backward stores the left operands
    // that only products read as bf16 bits (the GRU's dgi and dgh, the head's hidden gradient),
    // rounded as the packing would round them. Against the run that stores them in f32: every
    // weight gradient has the same bits; the biases, whose sums now come per state or per block
    // of rows, and the head's output weight, summed per block in the pass that writes the hidden
    // gradient, agree to f32 rounding (and differ somewhere, so the bf16 path ran); 1 and 2
    // threads give the same bits.
    use gac_nn::kernel::{self, Precision};
    let (obs, dims, hidden, n_cos, n_states, rows) = (5, 3, 48, 16, 60, 2400);
    let f = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
    let states = f(test_values(n_states * obs, 11, -1.0, 1.0));
    let row_state: Vec<usize> = (0..rows).map(|r| r * n_states / rows).collect();
    let targets = f(test_values(rows * dims, 12, -0.9, 0.9));
    let taus = f(test_values(rows * dims, 13, 0.0, 1.0));
    let w = f(test_values(rows * dims, 14, -1.0, 1.0));
    // Also under the emulated tile kernel, which runs the bf16 storage paths on a CPU without
    // AMX too (on AMX it changes nothing).
    for emulate in [false, true] {
        let run = |threads: usize, a16: bool| {
            let mut actor = AiqnActor::<f32>::new(obs, dims, hidden, n_cos, &mut rng(3));
            let mut train = || {
                kernel::with_precision(Precision::Bf16, || {
                    kernel::with_bf16_operands(a16, || {
                        gac_nn::par::with_threads(threads, || {
                            actor.train_forward(&states, n_states, &row_state, &targets, &taus);
                            actor.train_backward(&w);
                        })
                    })
                })
            };
            if emulate {
                kernel::with_emulated_amx(train);
            } else {
                train();
            }
            let mut grads = Vec::new();
            actor.visit_params(&mut |p| grads.push((p.name.clone(), p.grad.clone())));
            grads
        };
        let (f32_stored, two, one) = (run(2, false), run(2, true), run(1, true));
        let bits = |g: &[(String, Vec<f32>)]| {
            g.iter().map(|(_, v)| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()).collect::<Vec<_>>()
        };
        assert!(bits(&one) == bits(&two), "1 and 2 threads");
        let mut differing_biases = 0;
        for ((name, a), (_, b)) in two.iter().zip(&f32_stored) {
            let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(scale > 0.0, "{name}: the gradient flowed");
            if name.contains("bias") || name == "head.2.weight" {
                assert!(a.iter().zip(b).all(|(u, v)| (u - v).abs() <= 1e-5 * scale), "{name}: within f32 rounding");
                differing_biases += a.iter().zip(b).any(|(u, v)| u.to_bits() != v.to_bits()) as usize;
            } else {
                assert!(
                    a.iter().zip(b).all(|(u, v)| u.to_bits() == v.to_bits()),
                    "{name}: the same bits (emulated: {emulate})"
                );
            }
        }
        if kernel::bf16_available() || emulate {
            assert!(differing_biases > 0, "with AMX or its emulation the bf16 operands must have been used");
        }
    }
}
