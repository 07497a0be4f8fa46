//! bf16 products on AMX tiles (issue 6) against the f32 kernels (faer, gemm), per shape, 1 and 2
//! threads, with and without the packing (f32 -> bf16 conversion and tile layout) in the timing.
//! `benches/reference/amx_bench.py` times PyTorch's bf16 matmul on the same shapes.
//!
//! ```sh
//! cargo bench --features bench --bench amx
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

/// A case run on a pool thread while the calling thread waits for it.
struct Caller<'a>(Box<dyn FnMut() + 'a>);
// SAFETY: the closure runs on one thread at a time (the caller blocks in `install` meanwhile), and
// what it captures (RefCells of the bench's buffers) is touched by no other thread then.
unsafe impl Send for Caller<'_> {}

/// The case `f` called from inside `pool` (a pool thread calls and takes part), as the GAC
/// iteration calls its products, instead of from outside the pool.
fn in_pool<'a>(pool: &'a rayon::ThreadPool, f: Box<dyn FnMut() + 'a>) -> Box<dyn FnMut() + 'a> {
    let mut f = Caller(f);
    Box::new(move || {
        let f = &mut f;
        pool.install(move || (f.0)())
    })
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
    let status = gac::nn::kernel::amx::status();
    println!("AMX: {status:?}; {rounds} rounds, {min_time} s per round and case; parallel threshold 0\n");
    assert!(status.is_ok(), "this bench needs AMX");
    kernel::set_parallel_threshold(0);
    kernel::set_bf16_parallel_threshold(0);
    let mut rng = StdRng::seed_from_u64(6);
    // Probes of the 2-thread scaling (issue 6), each of them one shape or loop, then exit.
    if std::env::var("GAC_AMX_PEAK").is_ok() {
        probe_peak(rounds);
        return;
    }
    if let Ok(shape) = std::env::var("GAC_AMX_PROBE") {
        probe_calls(&shape, rounds, min_time, &mut rng);
        return;
    }
    if let Ok(shape) = std::env::var("GAC_AMX_FREE") {
        probe_free(&shape, rounds, &mut rng);
        return;
    }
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
    println!("| M x N x K | layout | use | faer 1t | gemm 1t | bf16 1t | tiles 1t | faer 2t | gemm 2t | bf16 2t | tiles 2t | bf16 2t / best f32 2t | bf16 2t in pool | tiles 2t in pool | bf16 2t rayon | tiles 2t rayon | load |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().expect("a pool");
    for sh in shapes {
        let (m, n, k) = (sh.m, sh.n, sh.k);
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let av = if sh.ta { MatRef::row_major(&a, k, m).t() } else { MatRef::row_major(&a, m, k) };
        let bv = if sh.tb { MatRef::row_major(&b, n, k).t() } else { MatRef::row_major(&b, k, n) };
        let mut pre = gac::nn::kernel::amx::Prepacked::new(av, bv);
        let c = std::cell::RefCell::new(vec![0.0f32; m * n]);
        let f32_case = |backend: Backend, threads: usize| {
            let c = &c;
            Box::new(move || {
                kernel::set_backend(backend);
                gac_nn::par::with_threads(threads, || {
                    kernel::matmul(MatMut::row_major(&mut c.borrow_mut(), m, n), av, bv, false)
                });
                black_box(&c);
            }) as Box<dyn FnMut() + '_>
        };
        let bf16_case = |threads: usize| {
            let c = &c;
            Box::new(move || {
                gac_nn::par::with_threads(threads, || {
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
        // The same 2-thread bf16 cases called from inside a 2-thread pool (a pool thread calls
        // and takes part), as the GAC iteration calls its products, instead of from outside.
        let mut cases: Vec<Box<dyn FnMut() + '_>> = vec![
            f32_case(Backend::Faer, 1),
            f32_case(Backend::Gemm, 1),
            bf16_case(1),
            tiles_case(1),
            f32_case(Backend::Faer, 2),
            f32_case(Backend::Gemm, 2),
            bf16_case(2),
            tiles_case(2),
            in_pool(&pool, bf16_case(2)),
            in_pool(&pool, tiles_case(2)),
            on_rayon(bf16_case(2)),
            on_rayon(tiles_case(2)),
        ];
        // `GAC_AMX_KC=a,b,...`: the tile loop alone with those chunk sizes, interleaved.
        if let Ok(list) = std::env::var("GAC_AMX_KC") {
            let kcs: Vec<usize> = list.split(',').map(|x| x.trim().parse().expect("GAC_AMX_KC: numbers")).collect();
            let cells: Vec<_> = kcs
                .iter()
                .map(|&kc| std::cell::RefCell::new(gac::nn::kernel::amx::Prepacked::with_kc(av, bv, kc)))
                .collect();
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
        // `GAC_AMX_CASE=i` runs only case i (0-11, in the table's order), for `perf record`.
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
            "| {m}x{n}x{k} | {layout} | {} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.2} | {:.0} | {:.0} | {:.0} | {:.0} | {load:.2} |",
            sh.what,
            g[0],
            g[1],
            g[2],
            g[3],
            g[4],
            g[5],
            g[6],
            g[7],
            g[6] / g[4].max(g[5]),
            g[8],
            g[9],
            g[10],
            g[11]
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

/// The case with 2-part products split by rayon's fork-join instead of the AMX helper thread.
fn on_rayon<'a>(mut f: Box<dyn FnMut() + 'a>) -> Box<dyn FnMut() + 'a> {
    Box::new(move || {
        gac::nn::par::USE_HELPER.store(false, std::sync::atomic::Ordering::Relaxed);
        f();
        gac::nn::par::USE_HELPER.store(true, std::sync::atomic::Ordering::Relaxed);
    })
}

/// `GAC_AMX_PEAK=1`: the tile unit alone, 1 thread against 2 running at once: 4 `tdpbf16ps` a
/// step on tiles in registers, then with 4 tile loads a step from a buffer of the given size
/// (zeros or random bf16), then also storing the 4 C tiles every 13 steps.
#[cfg(target_arch = "x86_64")]
fn probe_peak(rounds: usize) {
    let iters = 500_000;
    let flops = 4.0 * 16384.0 * iters as f64;
    let cases =
        [(0, false, false), (16384, false, true), (262144, false, false), (262144, false, true), (262144, true, true)];
    for round in 0..rounds {
        for (bytes, store, random) in cases {
            let one = gac::nn::kernel::amx::amx_peak(iters, bytes, store, random);
            let two: Vec<f64> = std::thread::scope(|sc| {
                let hs: Vec<_> = (0..2)
                    .map(|_| sc.spawn(move || gac::nn::kernel::amx::amx_peak(iters, bytes, store, random)))
                    .collect();
                hs.into_iter().map(|h| h.join().expect("probe thread")).collect()
            });
            println!(
                "round {round} loads over {} KiB (random {random}), stores {store}: 1 thread {:.0} GFLOP/s; 2 threads at once {:.0} + {:.0}",
                bytes / 1024,
                flops / one / 1e9,
                flops / two[0] / 1e9,
                flops / two[1] / 1e9
            );
        }
    }
}

#[cfg(target_arch = "x86_64")]
fn prepacked(shape: &str, rng: &mut StdRng) -> (gac::nn::kernel::amx::Prepacked, f64) {
    let v: Vec<usize> = shape.split('x').map(|x| x.parse().expect("MxNxK")).collect();
    let (m, n, k) = (v[0], v[1], v[2]);
    let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
    let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let pre = gac::nn::kernel::amx::Prepacked::new(MatRef::row_major(&a, m, k), MatRef::row_major(&b, k, n));
    (pre, 2.0 * (m * n * k) as f64)
}

/// `GAC_AMX_PROBE=MxNxK`: the tile loop on prepacked operands call by call, 1 thread, 2 threads
/// called from outside the pool (as the bench's table does) and from inside a 2-thread pool (as
/// the GAC iteration does): the spread of the per-call times, and per half of the 2-thread split
/// its median time by CPU and by whether it ran on the same CPU as at the call before.
#[cfg(target_arch = "x86_64")]
fn probe_calls(shape: &str, rounds: usize, min_time: f64, rng: &mut StdRng) {
    let (mut pre, flops) = prepacked(shape, rng);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().expect("a pool");
    for round in 0..rounds {
        for (name, threads, inside) in
            [("1t", 1, false), ("2t from outside", 2, false), ("2t inside the pool", 2, true)]
        {
            let mut times = Vec::new();
            let mut spans = Vec::new();
            let mut timed = || {
                let t0 = Instant::now();
                while t0.elapsed().as_secs_f64() < min_time {
                    let t = Instant::now();
                    let s = pre.run_spans(threads);
                    times.push(t.elapsed().as_secs_f64());
                    spans.push(s);
                }
            };
            if inside {
                pool.install(timed);
            } else {
                timed();
            }
            let mut sorted = times.clone();
            sorted.sort_by(|a, b| a.partial_cmp(b).expect("no NaN"));
            let q = |f: f64| flops / sorted[((sorted.len() - 1) as f64 * f) as usize] / 1e9;
            println!(
                "round {round} {name}: {} calls, GFLOP/s mean {:.0}, best {:.0}, median {:.0}, p90 {:.0}, worst {:.0}",
                times.len(),
                flops * times.len() as f64 / times.iter().sum::<f64>() / 1e9,
                q(0.0),
                q(0.5),
                q(0.9),
                q(1.0)
            );
            if threads == 2 {
                let mut classes: std::collections::BTreeMap<(usize, u32, bool), Vec<f64>> = Default::default();
                for c in 1..spans.len() {
                    for h in 0..2 {
                        let (cpu, prev) = (spans[c][h].0, spans[c - 1][h].0);
                        classes.entry((h, cpu, cpu == prev)).or_default().push((spans[c][h].3 - spans[c][h].2) * 1e6);
                    }
                }
                let late: Vec<f64> = spans.iter().map(|s| s[0].2.max(s[1].2) * 1e6).collect();
                println!("    later half starts after {:.0} us (median)", median(late));
                for ((h, cpu, same), v) in classes {
                    println!(
                        "    half {h} on cpu{cpu}, same cpu as before {same}: {} calls, median {:.0} us",
                        v.len(),
                        median(v)
                    );
                }
            }
        }
    }
}

/// `GAC_AMX_FREE=MxNxK`: 1 and 2 OS threads, each running its half of the row split 50 times
/// with no synchronisation between calls.
#[cfg(target_arch = "x86_64")]
fn probe_free(shape: &str, rounds: usize, rng: &mut StdRng) {
    let (mut pre, flops) = prepacked(shape, rng);
    for round in 0..rounds {
        let mut spin = pre.run_spin(100);
        spin.sort_by(|a, b| a.partial_cmp(b).expect("no NaN"));
        println!(
            "round {round}: 2 threads, the helper spin-waiting between calls: 100 calls, GFLOP/s best {:.0}, median {:.0}, p90 {:.0}",
            flops / spin[0] / 1e9,
            flops / spin[50] / 1e9,
            flops / spin[90] / 1e9
        );
        for t in [1, 2] {
            let spans = pre.run_free(t, 50);
            let g: Vec<String> =
                spans.iter().map(|(s, e)| format!("{:.0}", 50.0 * flops / t as f64 / (e - s) / 1e9)).collect();
            println!("round {round}: {t} free-running threads, 50 calls each: {} GFLOP/s", g.join(" + "));
        }
    }
}
