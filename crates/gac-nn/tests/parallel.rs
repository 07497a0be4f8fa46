//! The element-wise loops split over threads (`gac_nn::par`) give the bits of one thread.
//!
//! The gradient checks (tests/gradients.rs) run on a few rows, where nothing splits; here the
//! same layers run on enough rows that 2 threads cut the loops into parts, and every output and
//! gradient must equal the 1-thread run bit for bit.

use gac_nn::gradcheck::test_values;
use gac_nn::kernel::{MatMut, MatRef};
use gac_nn::param::Module;
use gac_nn::{kernel, CosineEmbedding, Gru, Mode, Projection, StepScratch};
use rand::SeedableRng;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Output, input gradient, initial-state gradient and parameter gradients of one GRU
/// forward/backward over `rows` rows.
fn gru_run(threads: usize, rows: usize, given_h0: bool) -> Vec<Vec<u32>> {
    let (steps, input, hidden) = (3, 24, 40);
    let x: Vec<f32> = test_values(steps * rows * input, 1, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let h0: Vec<f32> = test_values(rows * hidden, 2, -0.8, 0.8).into_iter().map(|v| v as f32).collect();
    let w: Vec<f32> = test_values(steps * rows * hidden, 3, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let mut gru = Gru::<f32>::new("gru", input, hidden, &mut rand_chacha::ChaCha8Rng::seed_from_u64(4));
    gac_nn::par::with_threads(threads, || {
        let out = gru.forward(&x, steps, rows, given_h0.then_some(h0.as_slice()), Mode::Train).to_vec();
        let mut dx = vec![0.0; x.len()];
        let mut dh0 = vec![0.0; rows * hidden];
        gru.backward(&w, Some(&mut dx), Some(&mut dh0));
        let mut all = vec![bits(&out), bits(&dx), bits(&dh0)];
        gru.visit_params(&mut |p| all.push(bits(&p.grad)));
        all
    })
}

#[test]
fn gru_forward_and_backward_do_not_depend_on_the_thread_count() {
    // 600 rows of 40 hidden units: about 290k gate updates a step, which 2 threads split.
    assert!(gac_nn::par::with_threads(2, || gac_nn::par::parts(600, 12 * 40)) >= 2, "the test must split");
    #[cfg(target_arch = "x86_64")]
    let helper_before = gac_nn::par::HELPER_CALLS.load(std::sync::atomic::Ordering::Relaxed);
    for given_h0 in [false, true] {
        let one = gru_run(1, 600, given_h0);
        let two = gru_run(2, 600, given_h0);
        assert!(one[0].iter().all(|&b| f32::from_bits(b).is_finite()));
        for (i, (a, b)) in one.iter().zip(&two).enumerate() {
            assert_eq!(a, b, "tensor {i} (h0 given: {given_h0}): 1 against 2 threads");
        }
    }
    // The products here are f32 (not AMX), so only the split loops use the helper thread (the
    // other tests of this binary split too, so this shows the helper ran, not which test used it).
    #[cfg(target_arch = "x86_64")]
    if std::env::var("GAC_AMX_FORK").map_or(true, |v| v != "rayon") {
        assert!(gac_nn::par::HELPER_CALLS.load(std::sync::atomic::Ordering::Relaxed) > helper_before);
    }
}

#[test]
fn cosine_embedding_does_not_depend_on_the_thread_count() {
    let rows = 5000;
    let x: Vec<f32> = test_values(rows, 5, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let dy: Vec<f32> = test_values(rows * 64, 6, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let cos = CosineEmbedding::<f32>::new(64);
    let run = |threads| {
        gac_nn::par::with_threads(threads, || {
            let mut out = vec![0.0; rows * 64];
            cos.forward_into(&x, &mut out);
            let mut dx = vec![0.0; rows];
            cos.backward_from(&x, &dy, &mut dx);
            (bits(&out), bits(&dx))
        })
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn mlp_forward_and_backward_do_not_depend_on_the_thread_count() {
    // 3000 rows of 128 hidden units: the activations, their backward, the input cache and the
    // bias sums all split on 2 threads.
    use gac_nn::{Activation, Mlp};
    let rows = 3000;
    let x: Vec<f32> = test_values(rows * 64, 7, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let dy: Vec<f32> = test_values(rows * 32, 8, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let run = |threads: usize| {
        let mut mlp = Mlp::<f32>::new(
            "m",
            &[64, 128, 32],
            Activation::LEAKY,
            Activation::Tanh,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(9),
        );
        gac_nn::par::with_threads(threads, || {
            let out = bits(mlp.forward(&x, rows, Mode::Train));
            let mut dx = vec![0.0; x.len()];
            mlp.backward(&dy, Some(&mut dx));
            let mut all = vec![out, bits(&dx)];
            mlp.visit_params(&mut |p| all.push(bits(&p.grad)));
            all
        })
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn mlp_with_a_borrowed_input_and_banded_dx_gives_the_bits_of_the_plain_passes() {
    // forward_train_borrowed keeps no copy of the input, and backward_with_input_bands hands
    // d loss / d x over band by band (bands on two threads, in any order) instead of storing it:
    // outputs, dx and every gradient must be the plain passes' bits, in f32 and in bf16 (where
    // the bands come from the AMX kernel's workers), on 1 and 2 threads.
    use gac_nn::{Activation, Mlp};
    let rows = 3000;
    let x: Vec<f32> = test_values(rows * 64, 17, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let dy: Vec<f32> = test_values(rows * 32, 18, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let fresh = || {
        Mlp::<f32>::new(
            "m",
            &[64, 128, 32],
            Activation::LEAKY,
            Activation::Tanh,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(19),
        )
    };
    for precision in [kernel::Precision::F32, kernel::Precision::Bf16] {
        for threads in [1, 2] {
            kernel::with_precision(precision, || {
                gac_nn::par::with_threads(threads, || {
                    let mut plain = fresh();
                    let out = bits(plain.forward(&x, rows, Mode::Train));
                    let mut dx = vec![0.0; x.len()];
                    plain.backward(&dy, Some(&mut dx));
                    let mut want = vec![out, bits(&dx)];
                    plain.visit_params(&mut |p| want.push(bits(&p.grad)));

                    let mut borrowed = fresh();
                    let out = bits(borrowed.forward_train_borrowed(&x, rows));
                    let banded: Vec<std::sync::Mutex<Option<Vec<f32>>>> =
                        (0..rows).map(|_| Default::default()).collect();
                    borrowed.backward_with_input_bands(&x, &dy, &|range, band| {
                        for (i, r) in range.enumerate() {
                            let mut slot = banded[r].lock().unwrap();
                            assert!(slot.is_none(), "row {r} twice");
                            *slot = Some(band[i * 64..(i + 1) * 64].to_vec());
                        }
                    });
                    let dx: Vec<f32> =
                        banded.iter().flat_map(|s| s.lock().unwrap().take().expect("every row")).collect();
                    let mut got = vec![out, bits(&dx)];
                    borrowed.visit_params(&mut |p| got.push(bits(&p.grad)));
                    assert_eq!(got, want, "{precision:?}, {threads} thread(s)");

                    let mut again = fresh();
                    again.forward_train_borrowed(&x, rows);
                    let mut dx2 = vec![0.0; x.len()];
                    again.backward_with_input(&x, &dy, Some(&mut dx2));
                    assert_eq!(bits(&dx2), want[1], "backward_with_input, {precision:?}, {threads} thread(s)");
                })
            });
        }
    }
}

#[test]
#[should_panic(expected = "use backward_with_input")]
fn mlp_backward_after_a_borrowed_forward_is_refused() {
    use gac_nn::{Activation, Mlp};
    let mut mlp = Mlp::<f32>::new(
        "m",
        &[4, 8, 2],
        Activation::LEAKY,
        Activation::Tanh,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
    );
    mlp.forward_train_borrowed(&[0.5; 12], 3);
    mlp.backward(&[1.0; 6], None);
}

#[test]
fn mlp_scalar_head_is_the_same_in_training_and_inference_and_right() {
    // With one output the last hidden layer runs in bands, its activation and the dot product
    // with the output row taken band by band (16 running sums in a fixed order): inference and
    // the training forward must give the same bits on 1 and 2 threads, in f32 and bf16, and the
    // value must be the layers' own arithmetic (checked in f64 from the kept activations).
    use gac_nn::{Activation, Mlp, MlpScratch};
    let rows = 3000;
    let x: Vec<f32> = test_values(rows * 64, 27, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    for precision in [kernel::Precision::F32, kernel::Precision::Bf16] {
        let mut outs = Vec::new();
        for threads in [1, 2] {
            let mut mlp = Mlp::<f32>::new(
                "m",
                &[64, 128, 37, 1],
                Activation::LEAKY,
                Activation::Tanh,
                &mut rand_chacha::ChaCha8Rng::seed_from_u64(29),
            );
            let (train, infer) = kernel::with_precision(precision, || {
                gac_nn::par::with_threads(threads, || {
                    let train = mlp.forward(&x, rows, Mode::Train).to_vec();
                    let infer = mlp.infer(&x, rows, &mut MlpScratch::default()).to_vec();
                    (train, infer)
                })
            });
            assert_eq!(bits(&train), bits(&infer), "{precision:?}, {threads} thread(s)");
            // The last layer by hand from a plain forward of the hidden layers.
            let mut hidden = x.clone();
            for layer in &mlp.layers[..2] {
                let mut out = vec![0.0f32; rows * layer.out_features];
                kernel::with_precision(precision, || layer.forward_into(&hidden, rows, &mut out));
                Activation::LEAKY.apply(&mut out);
                hidden = out;
            }
            let (w, b) = (&mlp.layers[2].weight.value, mlp.layers[2].bias.value[0]);
            for r in 0..rows {
                let dot: f64 = hidden[r * 37..(r + 1) * 37].iter().zip(w).map(|(&h, &w)| h as f64 * w as f64).sum();
                let want = (dot + b as f64).tanh();
                assert!((train[r] as f64 - want).abs() < 1e-5, "{precision:?} row {r}: {} against {want}", train[r]);
            }
            outs.push(bits(&train));
        }
        assert_eq!(outs[0], outs[1], "{precision:?}: 1 against 2 threads");
    }
}

#[test]
fn gru_inference_gives_the_training_outputs() {
    // Inference writes only h' (not the gates the backward pass reads): the same arithmetic, so
    // the same bits, split or not.
    let (steps, rows, input, hidden) = (3, 700, 24, 40);
    let x: Vec<f32> = test_values(steps * rows * input, 11, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let h0: Vec<f32> = test_values(rows * hidden, 12, -0.8, 0.8).into_iter().map(|v| v as f32).collect();
    let mut gru = Gru::<f32>::new("gru", input, hidden, &mut rand_chacha::ChaCha8Rng::seed_from_u64(13));
    for threads in [1, 2] {
        gac_nn::par::with_threads(threads, || {
            let train = bits(gru.forward(&x, steps, rows, Some(&h0), Mode::Train));
            let infer = bits(gru.forward(&x, steps, rows, Some(&h0), Mode::Infer));
            assert_eq!(train, infer, "{threads} threads");
        });
    }
}

#[test]
fn shared_projection_step_equals_the_gathered_step() {
    // step_shared_infer adds a per-group projection inside the gates instead of gathering it into
    // every row, with h_prev_grouped reads one previous state per group, and takes its own
    // projection as rows or as a product (band by band when grouped): in f64 the same as one
    // step on the gathered projection and states up to rounding order, and in f32 the same bits
    // from rows as from the product, on 1 and 2 threads.
    let (rows, per, hidden, input) = (700, 7, 40, 24);
    let g = 3 * hidden;
    let x = test_values(rows * input, 21, -1.0, 1.0);
    let w = test_values(input * g, 26, -0.3, 0.3);
    let own: Vec<f64> =
        (0..rows * g).map(|e| (0..input).map(|i| x[e / g * input + i] * w[i * g + e % g]).sum()).collect();
    let shared = test_values(rows / per * g, 22, -1.0, 1.0);
    let h_rows = test_values(rows * hidden, 23, -0.8, 0.8);
    let h_groups = test_values(rows / per * hidden, 25, -0.8, 0.8);
    let gathered: Vec<f64> =
        (0..rows).flat_map(|b| h_groups[b / per * hidden..(b / per + 1) * hidden].to_vec()).collect();
    let gru = Gru::<f64>::new("gru", 5, hidden, &mut rand_chacha::ChaCha8Rng::seed_from_u64(24));
    let (xm, wm) = (MatRef::row_major(&x, rows, input), MatRef::row_major(&w, input, g));
    for (h0, grouped) in [(&h_rows, false), (&h_groups, true)] {
        let reference_h0 = if grouped { &gathered } else { &h_rows };
        let mut cache = gac_nn::GruCache::new();
        let gi = cache.projection_mut(1, rows, hidden);
        for (b, row) in gi.chunks_exact_mut(g).enumerate() {
            for (j, x) in row.iter_mut().enumerate() {
                *x = own[b * g + j] + shared[b / per * g + j];
            }
        }
        gru.forward_projected_with(&mut cache, 1, rows, Some(reference_h0), Mode::Infer);
        for projection in [Projection::Rows(&own), Projection::Product(xm.into(), wm)] {
            let mut h1 = vec![0.0; rows * hidden];
            gru.step_shared_infer(projection, &shared, per, rows, h0, grouped, &mut StepScratch::default(), &mut h1);
            let moved = h1.iter().zip(reference_h0).filter(|(a, b)| (*a - *b).abs() > 1e-3).count();
            assert!(moved > rows * hidden / 2, "the step changed only {moved} values");
            for (a, b) in h1.iter().zip(cache.outputs()) {
                assert!((a - b).abs() <= 1e-13, "grouped {grouped}: {a} vs {b}");
            }
        }
    }
    let gru32 = Gru::<f32>::new("gru", 5, hidden, &mut rand_chacha::ChaCha8Rng::seed_from_u64(24));
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let (x32, w32, shared32) = (f(&x), f(&w), f(&shared));
    let mut own32 = vec![0.0f32; rows * g];
    kernel::matmul(
        MatMut::row_major(&mut own32, rows, g),
        MatRef::row_major(&x32, rows, input),
        MatRef::row_major(&w32, input, g),
        false,
    );
    for (h0, grouped) in [(f(&h_rows), false), (f(&h_groups), true)] {
        let run = |threads: usize, product: bool| {
            gac_nn::par::with_threads(threads, || {
                let projection = if product {
                    Projection::Product(MatRef::row_major(&x32, rows, input).into(), MatRef::row_major(&w32, input, g))
                } else {
                    Projection::Rows(&own32)
                };
                let mut h1 = vec![0.0f32; rows * hidden];
                gru32.step_shared_infer(
                    projection,
                    &shared32,
                    per,
                    rows,
                    &h0,
                    grouped,
                    &mut StepScratch::default(),
                    &mut h1,
                );
                bits(&h1)
            })
        };
        let one = run(1, false);
        for (threads, product) in [(2, false), (1, true), (2, true)] {
            assert_eq!(one, run(threads, product), "grouped {grouped}, {threads} threads, product {product}");
        }
    }
}

/// Rows `[rows, w]` summed into their groups `[groups, w]`, in row order.
fn group_sums(v: &[f64], w: usize, row_state: &[usize], groups: usize) -> Vec<f64> {
    let mut out = vec![0.0; groups * w];
    for (row, &s) in v.chunks_exact(w).zip(row_state.iter().cycle()) {
        out[s * w..(s + 1) * w].iter_mut().zip(row).for_each(|(o, &x)| *o += x);
    }
    out
}

#[test]
fn grouped_training_run_equals_the_gathered_run() {
    // forward_projected_shared_with (the state's projection added in the gates, each row starting
    // from its group's h0) against the same run on gathered projections and initial states: the
    // outputs, the projection gradient and the parameter gradients agree in f64 up to rounding
    // order, the per-group dh0 and shared_grad equal the gathered run's sums per group, whether
    // the rows come group by group (split at group boundaries) or in any order (one part), and
    // whether the first step's own projection is in the cache or given as a product (then the
    // cache's step 0 is not read); in f32 the forward and backward give the bits of one thread
    // on two, with the product or the stored rows.
    let (steps, rows, hidden, input) = (2, 600, 40, 24);
    let g = 3 * hidden;
    let x = test_values(rows * input, 36, -1.0, 1.0);
    let wx = test_values(input * g, 37, -0.3, 0.3);
    let sorted: Vec<usize> = (0..rows).map(|r| r * r / (rows * 9)).collect();
    let shuffled: Vec<usize> = (0..rows).map(|r| sorted[(r * 7919) % rows]).collect();
    let groups = sorted[rows - 1] + 1;
    let mut own = test_values(steps * rows * g, 31, -1.0, 1.0);
    for (e, v) in own[..rows * g].iter_mut().enumerate() {
        *v = (0..input).map(|i| x[e / g * input + i] * wx[i * g + e % g]).sum();
    }
    let shared = test_values(groups * g, 32, -1.0, 1.0);
    let h0 = test_values(groups * hidden, 33, -0.8, 0.8);
    let w = test_values(steps * rows * hidden, 34, -1.0, 1.0);
    let product = Some((MatRef::row_major(&x, rows, input), MatRef::row_major(&wx, input, g)));
    let run = |gathered: bool, row_state: &[usize], first: Option<(MatRef<'_, f64>, MatRef<'_, f64>)>| {
        let mut gru = Gru::<f64>::new("gru", 5, hidden, &mut rand_chacha::ChaCha8Rng::seed_from_u64(35));
        let mut cache = gac_nn::GruCache::new();
        let gi = cache.projection_mut(steps, rows, hidden);
        gi.copy_from_slice(&own);
        let mut dh0 = vec![0.0; rows * hidden];
        if gathered {
            for (i, row) in gi.chunks_exact_mut(g).enumerate() {
                let s = row_state[i % rows];
                row.iter_mut().zip(&shared[s * g..(s + 1) * g]).for_each(|(x, &v)| *x += v);
            }
            let h0_rows: Vec<f64> = row_state.iter().flat_map(|&s| h0[s * hidden..(s + 1) * hidden].to_vec()).collect();
            gru.forward_projected_with(&mut cache, steps, rows, Some(&h0_rows), Mode::Train);
        } else {
            if first.is_some() {
                gi[..rows * g].fill(f64::NAN);
            }
            gru.forward_projected_shared_with(
                &mut cache,
                steps,
                rows,
                Some(&h0),
                Mode::Train,
                &shared,
                row_state,
                first.map(|(x, w)| gac_nn::Projection::Product(x.into(), w)),
            );
        }
        let out = cache.outputs().to_vec();
        gru.backward_projected_with(&mut cache, &w, Some(&mut dh0));
        let dgi = cache.projection_grad().values().to_vec();
        let (dh0, dshared) = if gathered {
            (group_sums(&dh0, hidden, row_state, groups), group_sums(&dgi, g, row_state, groups))
        } else {
            assert_eq!(cache.groups(), groups);
            (dh0[..groups * hidden].to_vec(), cache.shared_grad().to_vec())
        };
        let mut all = vec![out, dh0, dshared, dgi];
        gru.visit_params(&mut |p| all.push(p.grad.clone()));
        all
    };
    for (row_state, first) in [(&sorted, None), (&shuffled, None), (&sorted, product), (&shuffled, product)] {
        let (a, b) = (run(false, row_state, first), run(true, row_state, None));
        assert!(a[0].iter().zip(&w).filter(|(x, _)| x.abs() > 1e-3).count() > rows * hidden / 2);
        assert!(a[2].iter().filter(|x| x.abs() > 1e-6).count() > groups * g / 2, "shared gradient flowed");
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert_eq!(x.len(), y.len(), "tensor {i}");
            for (u, v) in x.iter().zip(y) {
                assert!((u - v).abs() <= 1e-12 * v.abs().max(1.0), "tensor {i}: {u} vs {v}");
            }
        }
    }
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let (own32, shared32, h032, w32, x32, wx32) = (f(&own), f(&shared), f(&h0), f(&w), f(&x), f(&wx));
    let mut own32 = own32;
    kernel::matmul(
        MatMut::row_major(&mut own32[..rows * g], rows, g),
        MatRef::row_major(&x32, rows, input),
        MatRef::row_major(&wx32, input, g),
        false,
    );
    let threads = |n: usize, product: bool| {
        gac_nn::par::with_threads(n, || {
            let mut gru32 = Gru::<f32>::new("gru", 5, hidden, &mut rand_chacha::ChaCha8Rng::seed_from_u64(35));
            let mut cache = gac_nn::GruCache::new();
            cache.projection_mut(steps, rows, hidden).copy_from_slice(&own32);
            let first = product.then(|| (MatRef::row_major(&x32, rows, input), MatRef::row_major(&wx32, input, g)));
            gru32.forward_projected_shared_with(
                &mut cache,
                steps,
                rows,
                Some(&h032),
                Mode::Train,
                &shared32,
                &sorted,
                first.map(|(x, w)| gac_nn::Projection::Product(x.into(), w)),
            );
            let out = bits(cache.outputs());
            let mut dh0 = vec![0.0f32; groups * hidden];
            gru32.backward_projected_with(&mut cache, &w32, Some(&mut dh0));
            let mut all = vec![out, bits(&dh0), bits(cache.shared_grad()), bits(&cache.projection_grad().values())];
            gru32.visit_params(&mut |p| all.push(bits(&p.grad)));
            all
        })
    };
    assert!(gac_nn::par::with_threads(2, || gac_nn::par::parts(rows, 16 * hidden)) >= 2, "must split");
    let one = threads(1, false);
    for (n, product) in [(2, false), (1, true), (2, true)] {
        assert_eq!(one, threads(n, product), "{n} threads, product {product}");
    }
}
