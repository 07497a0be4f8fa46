//! bf16 products on AMX tiles (issue 6) against the f32 kernels (faer, gemm), per shape, 1 and 2
//! threads, with and without the packing (f32 -> bf16 conversion and tile layout) in the timing.
//! `benches/reference/amx_bench.py` times PyTorch's bf16 matmul on the same shapes.
//!
//! ```sh
//! CARGO_TARGET_DIR=/work/target-amx cargo bench --bench amx
//! ```
//!
//! Shapes are M x N x K (c is M x N, inner K), in the layouts the layers use: `x W^T` is the
//! forward (b transposed), `dy^T x` the weight gradient (a transposed, the batch inner), plain
//! the input gradient. The products of the criterion bench `matmul/8192x400x300` ([8192,400]
//! times [400,300]) are `8192x300x400` here.
//!
//! Method: every case is warmed up and calibrated to at least `GAC_AMX_MIN_TIME` seconds a round
//! (default 0.1); `GAC_AMX_ROUNDS` rounds (default 9) interleave the cases of one shape; the
//! median over rounds of the mean time per call is reported, as GFLOP/s = 2MNK / time. The
//! parallel threshold is 0, so "2t" always splits. Each table row also prints the CPU other
//! processes used meanwhile ("load", in cores, from /proc/stat). `GAC_AMX_SHAPES=small` or
//! `=large` picks a subset.

use std::hint::black_box;
use std::time::Instant;

use gac::nn::kernel::{self, Backend, MatMut, MatRef};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

fn env_f64(name: &str, default: f64) -> f64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn cpu_ticks() -> (u64, u64) {
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let total: u64 = stat
        .lines()
        .next()
        .map(|l| {
            let v: Vec<u64> = l.split_whitespace().skip(1).filter_map(|x| x.parse().ok()).collect();
            // user nice system idle iowait irq softirq steal: all but idle and iowait.
            v.iter().take(8).enumerate().filter(|(i, _)| *i != 3 && *i != 4).map(|(_, x)| x).sum()
        })
        .unwrap_or(0);
    let own = std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let rest = &s[s.rfind(')')? + 2..];
            let f: Vec<&str> = rest.split_whitespace().collect();
            Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
        })
        .unwrap_or(0);
    (total, own)
}

fn time_calls(f: &mut dyn FnMut(), n: usize) -> f64 {
    let t0 = Instant::now();
    for _ in 0..n {
        f();
    }
    t0.elapsed().as_secs_f64() / n as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).expect("no NaN timings"));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Medians of interleaved rounds, and the other load in cores.
fn interleaved(cases: &mut [Box<dyn FnMut() + '_>], rounds: usize, min_time: f64) -> (Vec<f64>, f64) {
    let (t0, o0) = cpu_ticks();
    let start = Instant::now();
    let mut calls = Vec::new();
    for f in cases.iter_mut() {
        f();
        let mut n = 1usize;
        loop {
            let per = time_calls(&mut **f, n);
            if per * n as f64 >= min_time {
                break;
            }
            n = (min_time / per.max(1e-9) * 1.1) as usize + 1;
        }
        calls.push(n);
    }
    let mut per_round = vec![Vec::new(); cases.len()];
    for _ in 0..rounds {
        for (i, f) in cases.iter_mut().enumerate() {
            per_round[i].push(time_calls(&mut **f, calls[i]));
        }
    }
    let wall = start.elapsed().as_secs_f64();
    let (t1, o1) = cpu_ticks();
    let others = (t1.saturating_sub(t0) as f64 - o1.saturating_sub(o0) as f64).max(0.0) / 100.0 / wall;
    (per_round.into_iter().map(median).collect(), others)
}

struct Shape {
    m: usize,
    n: usize,
    k: usize,
    ta: bool,
    tb: bool,
    what: &'static str,
}

const fn s(m: usize, n: usize, k: usize, ta: bool, tb: bool, what: &'static str) -> Shape {
    Shape { m, n, k, ta, tb, what }
}

const LARGE: &[Shape] = &[
    s(2048, 2048, 2048, false, false, "ceiling"),
    s(8192, 300, 400, false, false, "matmul/8192x400x300"),
    s(8192, 300, 400, false, true, "critic fwd layer 2, x W^T"),
    s(8192, 1200, 800, false, true, "GRU gi = x W_ih^T"),
    s(8192, 1200, 400, false, true, "GRU gh = h W_hh^T"),
    s(1200, 800, 8192, true, false, "GRU dW_ih = dgi^T x"),
    s(8192, 800, 1200, false, false, "GRU dx = dgi W_ih"),
    s(300, 400, 8192, true, false, "critic dW2 at 8192 rows"),
];

const SMALL: &[Shape] = &[
    s(128, 300, 400, false, true, "critic step layer 2"),
    s(128, 400, 300, false, false, "critic step dx2"),
    s(300, 400, 128, true, false, "critic step dW2"),
    s(128, 400, 14, false, true, "critic step layer 1 (k 14)"),
    s(400, 14, 128, true, false, "critic step dW1"),
    s(64, 256, 14, false, true, "tiny, k 14"),
    s(64, 256, 32, false, true, "tiny, k 32"),
    s(64, 256, 64, false, true, "tiny, k 64"),
    s(128, 1200, 400, false, true, "actor GRU gh, 128 rows"),
    s(128, 64, 64, false, true, "64-wide layer"),
    s(32, 32, 32, false, false, "one block"),
    s(128, 300, 1, false, false, "critic step dx3 (k 1)"),
    s(1, 300, 128, true, false, "critic step dW3 (m 1)"),
    s(128, 1, 300, false, true, "critic step layer 3 (n 1)"),
    s(1024, 300, 400, false, true, "mid"),
];

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    eprintln!("benches/amx.rs: the AMX kernel exists only on x86_64");
}

#[cfg(target_arch = "x86_64")]
fn main() {
    let rounds = env_f64("GAC_AMX_ROUNDS", 9.0) as usize;
    let min_time = env_f64("GAC_AMX_MIN_TIME", 0.1);
    let which = std::env::var("GAC_AMX_SHAPES").unwrap_or_else(|_| "all".into());
    let status = gac::nn::amx::status();
    println!("AMX: {status:?}; {rounds} rounds, {min_time} s per round and case; parallel threshold 0\n");
    assert!(status.is_ok(), "this bench needs AMX");
    kernel::set_parallel_threshold(0);
    kernel::set_bf16_parallel_threshold(0);
    let mut rng = StdRng::seed_from_u64(6);
    // `GAC_AMX_SHAPES=MxNxK` (row-major operands) times one shape.
    let custom: Vec<Shape> = which
        .split(',')
        .filter_map(|w| {
            let v: Vec<usize> = w.split('x').map(|x| x.parse().ok()).collect::<Option<_>>()?;
            (v.len() == 3).then(|| s(v[0], v[1], v[2], false, false, "custom"))
        })
        .collect();
    let shapes: Vec<&Shape> = match which.as_str() {
        "small" => SMALL.iter().collect(),
        "large" => LARGE.iter().collect(),
        "all" => LARGE.iter().chain(SMALL).collect(),
        _ => custom.iter().collect(),
    };
    println!(
        "GFLOP/s (median); bf16 includes packing and conversion, 'tiles' is the tile loop on prepacked operands.\n"
    );
    println!("| M x N x K | layout | use | faer 1t | gemm 1t | bf16 1t | tiles 1t | faer 2t | gemm 2t | bf16 2t | tiles 2t | bf16 2t / best f32 2t | load |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for sh in shapes {
        let (m, n, k) = (sh.m, sh.n, sh.k);
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let av = if sh.ta { MatRef::row_major(&a, k, m).t() } else { MatRef::row_major(&a, m, k) };
        let bv = if sh.tb { MatRef::row_major(&b, n, k).t() } else { MatRef::row_major(&b, k, n) };
        let mut pre = gac::nn::amx::Prepacked::new(av, bv);
        let c = std::cell::RefCell::new(vec![0.0f32; m * n]);
        let f32_case = |backend: Backend, threads: usize| {
            let c = &c;
            Box::new(move || {
                kernel::set_backend(backend);
                kernel::with_threads(threads, || {
                    kernel::matmul(MatMut::row_major(&mut c.borrow_mut(), m, n), av, bv, false)
                });
                black_box(&c);
            }) as Box<dyn FnMut() + '_>
        };
        let bf16_case = |threads: usize| {
            let c = &c;
            Box::new(move || {
                kernel::with_threads(threads, || {
                    assert!(kernel::matmul_bf16(MatMut::row_major(&mut c.borrow_mut(), m, n), av, bv, false))
                });
                black_box(&c);
            }) as Box<dyn FnMut() + '_>
        };
        let pre_cell = std::cell::RefCell::new(&mut pre);
        let tiles_case = |threads: usize| {
            let p = &pre_cell;
            Box::new(move || {
                p.borrow_mut().run(threads);
                black_box(&p.borrow().c);
            }) as Box<dyn FnMut() + '_>
        };
        let mut cases: Vec<Box<dyn FnMut() + '_>> = vec![
            f32_case(Backend::Faer, 1),
            f32_case(Backend::Gemm, 1),
            bf16_case(1),
            tiles_case(1),
            f32_case(Backend::Faer, 2),
            f32_case(Backend::Gemm, 2),
            bf16_case(2),
            tiles_case(2),
        ];
        // `GAC_AMX_KC=a,b,...`: the tile loop alone with those chunk sizes, interleaved.
        if let Ok(list) = std::env::var("GAC_AMX_KC") {
            let kcs: Vec<usize> = list.split(',').map(|x| x.trim().parse().expect("GAC_AMX_KC: numbers")).collect();
            let cells: Vec<_> =
                kcs.iter().map(|&kc| std::cell::RefCell::new(gac::nn::amx::Prepacked::with_kc(av, bv, kc))).collect();
            for threads in [1, 2] {
                let mut fs: Vec<Box<dyn FnMut() + '_>> = cells
                    .iter()
                    .map(|p| Box::new(move || p.borrow_mut().run(threads)) as Box<dyn FnMut() + '_>)
                    .collect();
                let (t, load) = interleaved(&mut fs, rounds, min_time);
                let g: Vec<String> = t
                    .iter()
                    .zip(&kcs)
                    .map(|(t, kc)| format!("kc {kc}: {:.0}", 2.0 * (m * n * k) as f64 / t / 1e9))
                    .collect();
                println!("{m}x{n}x{k} tiles {threads}t: {} GFLOP/s (load {load:.2})", g.join(", "));
            }
            continue;
        }
        // `GAC_AMX_CASE=i` runs only case i (0-7, in the table's order), for `perf record`.
        if let Ok(i) = std::env::var("GAC_AMX_CASE") {
            let i: usize = i.parse().expect("GAC_AMX_CASE: a case number");
            let (t, _) = interleaved(&mut cases[i..=i], rounds, min_time);
            println!("{m}x{n}x{k} case {i}: {:.0} GFLOP/s", 2.0 * (m * n * k) as f64 / t[0] / 1e9);
            continue;
        }
        let (t, load) = interleaved(&mut cases, rounds, min_time);
        kernel::set_backend(Backend::Auto);
        let flops = 2.0 * (m * n * k) as f64;
        let g: Vec<f64> = t.iter().map(|t| flops / t / 1e9).collect();
        let layout = match (sh.ta, sh.tb) {
            (false, false) => "a b",
            (false, true) => "a b^T",
            (true, false) => "a^T b",
            (true, true) => "a^T b^T",
        };
        println!(
            "| {m}x{n}x{k} | {layout} | {} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.2} | {load:.2} |",
            sh.what,
            g[0],
            g[1],
            g[2],
            g[3],
            g[4],
            g[5],
            g[6],
            g[7],
            g[6] / g[4].max(g[5])
        );
        if m * n * k <= 128 * 1200 * 400 {
            // Small shapes: the absolute times decide the size rule.
            println!(
                "|  | times | | {:.1} us | {:.1} us | {:.1} us | {:.1} us | {:.1} us | {:.1} us | {:.1} us | {:.1} us | | |",
                t[0] * 1e6,
                t[1] * 1e6,
                t[2] * 1e6,
                t[3] * 1e6,
                t[4] * 1e6,
                t[5] * 1e6,
                t[6] * 1e6,
                t[7] * 1e6
            );
        }
    }
}
