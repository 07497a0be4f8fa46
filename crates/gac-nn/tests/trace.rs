//! The product trace (`kernel::trace`): what it records, and that it changes no result.

use gac_nn::activation::Activation;
use gac_nn::kernel::trace::{self, Path};
use gac_nn::kernel::{self, MatMut, MatRef};

fn values(n: usize, seed: u32) -> Vec<f32> {
    (0..n).map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 1000) as f32 / 500.0 - 1.0).collect()
}

// One test: the trace is process-wide, so a second test running beside it would add its products.
#[test]
fn records_each_product_once_by_path_and_shape_and_changes_no_bits() {
    let (a, b) = (values(37 * 29, 1), values(29 * 23, 2));
    let product = |c: &mut Vec<f32>, accumulate: bool| {
        kernel::matmul(
            MatMut::row_major(c, 37, 23),
            MatRef::row_major(&a, 37, 29),
            MatRef::row_major(&b, 29, 23),
            accumulate,
        )
    };
    let mut untraced = vec![0.5f32; 37 * 23];
    product(&mut untraced, false);
    product(&mut untraced, true);
    assert!(trace::finish().is_empty(), "nothing is recorded before start");

    trace::start();
    let mut traced = vec![0.5f32; 37 * 23];
    product(&mut traced, false);
    product(&mut traced, true);
    // A layer with a short inner size (k = 7) and its activation.
    let (x, w, bias) = (values(41 * 7, 3), values(7 * 19, 4), values(19, 5));
    let mut y = vec![0.0f32; 41 * 19];
    kernel::matmul_bias_act(
        MatMut::row_major(&mut y, 41, 19),
        MatRef::row_major(&x, 41, 7),
        MatRef::row_major(&w, 7, 19),
        &bias,
        Activation::Relu,
    );
    // A bf16 product: on the tiles (or their emulation, whose inner f32 product must not count).
    let mut z = vec![0.0f32; 37 * 23];
    kernel::with_emulated_amx(|| {
        kernel::matmul_bf16(
            MatMut::row_major(&mut z, 37, 23),
            MatRef::row_major(&a, 37, 29),
            MatRef::row_major(&b, 29, 23),
            false,
        )
    });
    let totals = trace::finish();

    assert_eq!(traced, untraced, "tracing changed the product's bits");
    let calls = |path: Path, m, n, k, accumulate| {
        totals
            .iter()
            .filter(|t| t.path == path && (t.m, t.n, t.k, t.accumulate) == (m, n, k, accumulate))
            .map(|t| t.calls)
            .sum::<u64>()
    };
    // Below gemm's threshold an f32 product runs on faer.
    assert_eq!(calls(Path::Faer, 37, 23, 29, false), 1, "{totals:#?}");
    assert_eq!(calls(Path::Faer, 37, 23, 29, true), 1, "{totals:#?}");
    let short_k = if is_x86_feature_detected!("avx512f") { Path::ShortK } else { Path::Faer };
    let layer_accumulates = short_k == Path::Faer; // off AVX-512 the bias is copied in, then accumulated onto
    assert_eq!(calls(short_k, 41, 19, 7, layer_accumulates), 1, "{totals:#?}");
    assert_eq!(calls(Path::Bf16Tiles, 37, 23, 29, false), 1, "{totals:#?}");
    let all: u64 = totals.iter().map(|t| t.calls).sum();
    assert_eq!(all, 4, "every product counted once: {totals:#?}");
    // By shape: off AVX-512 the layer's product is a second accumulating faer entry, and the
    // totals are ordered by time, so the first such entry is either.
    let t =
        totals.iter().find(|t| t.path == Path::Faer && (t.m, t.n, t.k, t.accumulate) == (37, 23, 29, true)).unwrap();
    assert_eq!(t.flops(), 2.0 * (37 * 23 * 29) as f64);
    assert!(totals.iter().all(|t| t.seconds > 0.0));
    assert!(totals.windows(2).all(|w| w[0].seconds >= w[1].seconds), "the most time first");
    assert!(trace::finish().is_empty(), "finish clears");
}
