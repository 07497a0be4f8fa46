//! The AMX packing of the weight-gradient operands, step by step with prefetch (the default)
//! against strip by strip and panel by panel (`gac_nn::kernel::amx::STEPWISE_PACKING = false`), in one
//! process: the two settings alternate call by call, 20 calls each, medians. Needs AMX.
//!
//! `cargo bench --bench packing`; results in BENCHMARKS.md, tuning constants: `STEPWISE_PACKING`
//! (the sitting: docs/perf-log.md, session 4).

use std::sync::atomic::Ordering;

use gac::nn::kernel::{self, MatMut, MatRef, Precision};

fn main() {
    if !kernel::bf16_available() {
        eprintln!("packing bench: no AMX here ({:?}); nothing to measure", gac::nn::kernel::amx::status());
        return;
    }
    kernel::set_precision(Precision::Bf16);
    kernel::set_bf16_parallel_threshold(0);
    // (m, n, k, a transposed): the weight gradients d^T x, and a row-major product as control.
    let shapes = [(1200, 800, 8192, true), (300, 400, 8192, true), (1200, 400, 4096, true), (8192, 300, 400, false)];
    println!("| M x N x K | layout | threads | old GFLOP/s | new GFLOP/s | old / new time |");
    println!("|---|---|---|---|---|---|");
    for threads in [1, 2] {
        for &(m, n, k, ta) in &shapes {
            let a: Vec<f32> = (0..m * k).map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5).collect();
            let b: Vec<f32> = (0..k * n).map(|i| ((i * 104_729) % 1000) as f32 * 1e-3 - 0.5).collect();
            let mut c = vec![0.0f32; m * n];
            let am = if ta { MatRef::row_major(&a, k, m).t() } else { MatRef::row_major(&a, m, k) };
            let bm = MatRef::row_major(&b, k, n);
            let mut times = [Vec::new(), Vec::new()];
            gac_nn::par::with_threads(threads, || {
                for call in 0..40 {
                    let stepwise = call % 2 == 0;
                    gac::nn::kernel::amx::STEPWISE_PACKING.store(stepwise, Ordering::Relaxed);
                    let t0 = std::time::Instant::now();
                    kernel::matmul(MatMut::row_major(&mut c, m, n), am, bm, false);
                    times[stepwise as usize].push(t0.elapsed().as_secs_f64());
                }
            });
            gac::nn::kernel::amx::STEPWISE_PACKING.store(true, Ordering::Relaxed);
            let median = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            let (old, new) = (median(&mut times[0]), median(&mut times[1]));
            let gflops = |s: f64| 2.0 * (m * n * k) as f64 / s / 1e9;
            let layout = if ta { "a^T b" } else { "a b" };
            println!(
                "| {m}x{n}x{k} | {layout} | {threads} | {:.0} | {:.0} | {:.2} |",
                gflops(old),
                gflops(new),
                old / new
            );
        }
    }
}
