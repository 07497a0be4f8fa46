//! Criterion benchmarks of gac-nn's products and layers, f32, on the shapes that
//! `benches/reference/nn_bench.py` times in PyTorch (FLOPs counted the same way, so the rows
//! compare; see `BENCHMARKS.md` for the numbers and the method).
//!
//! ```sh
//! GAC_THREADS=2 cargo bench --bench nn
//! ```
//!
//! Benchmark ids (FLOPs per call, reported as criterion's `Elements` throughput, so its
//! "Gelem/s" reads as GFLOP/s):
//! - `matmul/2048`: C = A B, 2048^3, 2MNK (the ceiling);
//! - `matmul/8192x400x300`: [8192,400] times [400,300], 2MNK;
//! - `critic_fwd/8192`: Mlp [14,400,300,1], LeakyReLU(0.01), inference forward, 2 rows sum(in*out);
//! - `critic_step/128`: zero_grad, training forward, MSE gradient to a fixed target, backward,
//!   clip_grad_norm(5), Adam (lr 1e-3), 128 rows; 3x the forward products;
//! - `gru_step_fwd/8192`: Gru(800, 400), one step, nonzero h0, `Mode::Infer`,
//!   2 rows (800*1200 + 400*1200);
//! - `gru_step_fwdbwd/8192`: zero_grad, the same step in `Mode::Train` and the backward pass with
//!   dx and dh0; 3x the forward products.
//!
//! Environment:
//! - `GAC_THREADS` (default 2): applied with `gac_nn::par::set_threads`;
//! - `GAC_BACKEND` (`auto`, the default, `faer` or `gemm`): `kernel::set_backend`;
//! - `GAC_BENCH_SWEEP=1`: instead of the criterion benches, run the measurements behind the
//!   kernel defaults (faer against gemm per shape at 1 and 2 threads, the critic step at 1 and 2
//!   threads and several thresholds, and the time split of the critic and GRU steps) with an
//!   interleaved timer like `nn_bench.py`'s, and print markdown tables. `GAC_SWEEP_ROUNDS`
//!   (default 9) and `GAC_SWEEP_MIN_TIME` (seconds per round and case, default 0.05) tune it;
//!   `GAC_SWEEP_PARTS` (comma-separated subset of `backends,threads,pieces,critic_fwd,trap`)
//!   picks sections, `GAC_SWEEP_ONLY` (`;`-separated shape labels as printed, e.g.
//!   `128x300x400 (x W^T)`) reruns single rows of the backend table;
//! - `GAC_PROFILE=critic_fwd|critic_step|gru_fwd|gru_fwdbwd` (with `GAC_PROFILE_SECS`, default
//!   10): run one case in a loop, for `perf record`.
//!
//! The machine is shared: every criterion bench and every sweep table also prints the CPU that
//! other processes used while it ran ("other load", in cores, from `/proc/stat`), so that a
//! disturbed number can be recognised and rerun (`cargo bench --bench nn -- '^critic_step/128$'`).

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::measurement::WallTime;
use criterion::{BenchmarkGroup, Criterion, SamplingMode, Throughput};
use gac::nn::kernel::{self, Backend, MatMut, MatRef};
use gac::nn::{clip_grad_norm, Activation, Adam, AdamConfig, Gru, Mlp, Mode, Module};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

const CRITIC_SIZES: [usize; 4] = [14, 400, 300, 1];
const GRU_IN: usize = 800;
const GRU_H: usize = 400;

fn env_usize(name: &str, default: usize) -> usize {
    match std::env::var(name) {
        Ok(v) => v.trim().parse().unwrap_or_else(|_| panic!("{name}={v:?} is not a number")),
        Err(_) => default,
    }
}

fn env_threads() -> usize {
    env_usize("GAC_THREADS", 2)
}

fn env_backend() -> Backend {
    let backend = std::env::var("GAC_BACKEND").map_or(Ok(Backend::Auto), |v| v.parse());
    backend.unwrap_or_else(|e| panic!("GAC_BACKEND: {e}"))
}

fn random_vec(rng: &mut StdRng, len: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..len).map(|_| rng.random_range(lo..hi)).collect()
}

/// What the binary was compiled for: the check that a `RUSTFLAGS` override really applied.
fn target_line() -> String {
    format!(
        "compiled with target features: avx={} avx2={} fma={} avx512f={}",
        cfg!(target_feature = "avx"),
        cfg!(target_feature = "avx2"),
        cfg!(target_feature = "fma"),
        cfg!(target_feature = "avx512f")
    )
}

fn mlp_fwd_flops(rows: usize) -> u64 {
    2 * rows as u64 * CRITIC_SIZES.windows(2).map(|w| (w[0] * w[1]) as u64).sum::<u64>()
}

fn gru_fwd_flops(rows: usize) -> u64 {
    2 * rows as u64 * (GRU_IN * 3 * GRU_H + GRU_H * 3 * GRU_H) as u64
}

// ---------------------------------------------------------------------------------------------
// The cases.

/// `c = a b` with `a` m x k and `b` k x n; `ta`/`tb` store the operand transposed (row-major
/// k x m or n x k) and pass a transposed view, as the layers do (`x W^T` has `tb`, `dy^T x`
/// has `ta`).
struct Product {
    m: usize,
    n: usize,
    k: usize,
    ta: bool,
    tb: bool,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
}

impl Product {
    fn new(m: usize, n: usize, k: usize, ta: bool, tb: bool, rng: &mut StdRng) -> Self {
        Self {
            m,
            n,
            k,
            ta,
            tb,
            a: random_vec(rng, m * k, -1.0, 1.0),
            b: random_vec(rng, k * n, -1.0, 1.0),
            c: vec![0.0; m * n],
        }
    }

    fn flops(&self) -> u64 {
        2 * (self.m * self.n * self.k) as u64
    }

    fn run(&mut self) {
        let (m, n, k) = (self.m, self.n, self.k);
        let a = if self.ta { MatRef::row_major(&self.a, k, m).t() } else { MatRef::row_major(&self.a, m, k) };
        let b = if self.tb { MatRef::row_major(&self.b, n, k).t() } else { MatRef::row_major(&self.b, k, n) };
        kernel::matmul(MatMut::row_major(&mut self.c, m, n), a, b, false);
        black_box(&mut self.c);
    }

    fn label(&self) -> String {
        let layout = match (self.ta, self.tb) {
            (false, false) => "",
            (false, true) => " (x W^T)",
            (true, false) => " (dy^T x)",
            (true, true) => " (a^T b^T)",
        };
        format!("{}x{}x{}{}", self.m, self.n, self.k, layout)
    }
}

struct Critic {
    mlp: Mlp<f32>,
    adam: Adam<f32>,
    x: Vec<f32>,
    target: Vec<f32>,
    dy: Vec<f32>,
    rows: usize,
}

impl Critic {
    fn new(rows: usize, rng: &mut StdRng) -> Self {
        let mlp = Mlp::<f32>::new("q", &CRITIC_SIZES, Activation::LEAKY, Activation::Identity, rng);
        let adam = Adam::for_module(AdamConfig::with_lr(1e-3), &mlp);
        Self {
            mlp,
            adam,
            x: random_vec(rng, rows * CRITIC_SIZES[0], -1.0, 1.0),
            target: random_vec(rng, rows, -1.0, 1.0),
            dy: vec![0.0; rows],
            rows,
        }
    }

    fn forward_infer(&mut self) {
        black_box(self.mlp.forward(&self.x, self.rows, Mode::Infer));
    }

    /// Forward in training mode and d(MSE)/dy into `self.dy`.
    fn forward_train(&mut self) {
        let y = self.mlp.forward(&self.x, self.rows, Mode::Train);
        let scale = 2.0 / self.rows as f32;
        for ((d, &y), &t) in self.dy.iter_mut().zip(y).zip(&self.target) {
            *d = scale * (y - t);
        }
    }

    fn backward(&mut self) {
        self.mlp.backward(&self.dy, None);
    }

    fn clip(&mut self) {
        black_box(clip_grad_norm(&mut self.mlp, 5.0));
    }

    fn adam(&mut self) {
        self.adam.step(&mut self.mlp);
    }

    fn step(&mut self) {
        self.mlp.zero_grad();
        self.forward_train();
        self.backward();
        self.clip();
        self.adam();
    }
}

struct GruCase {
    gru: Gru<f32>,
    x: Vec<f32>,
    h0: Vec<f32>,
    dout: Vec<f32>,
    dx: Vec<f32>,
    dh0: Vec<f32>,
    gi: Vec<f32>,
    rows: usize,
}

impl GruCase {
    fn new(rows: usize, rng: &mut StdRng) -> Self {
        Self {
            gru: Gru::<f32>::new("gru", GRU_IN, GRU_H, rng),
            x: random_vec(rng, rows * GRU_IN, -1.0, 1.0),
            h0: random_vec(rng, rows * GRU_H, -1.0, 1.0),
            dout: random_vec(rng, rows * GRU_H, -1.0, 1.0),
            dx: vec![0.0; rows * GRU_IN],
            dh0: vec![0.0; rows * GRU_H],
            gi: vec![0.0; rows * 3 * GRU_H],
            rows,
        }
    }

    fn fwd(&mut self) {
        black_box(self.gru.forward(&self.x, 1, self.rows, Some(&self.h0), Mode::Infer));
    }

    fn fwdbwd(&mut self) {
        self.gru.zero_grad();
        self.gru.forward(&self.x, 1, self.rows, Some(&self.h0), Mode::Train);
        self.gru.backward(&self.dout, Some(&mut self.dx), Some(&mut self.dh0));
        black_box((&mut self.dx, &mut self.dh0));
    }

    /// The input projection alone (bias fill and the 8192x1200x800 product).
    fn projection(&mut self) {
        self.gru.input_projection_into(&self.x, self.rows, &mut self.gi);
        black_box(&mut self.gi);
    }

    /// The recurrence alone on precomputed projections: bias fill, the h W_hh^T product, gates.
    fn recurrence(&mut self) {
        black_box(self.gru.forward_projected(1, self.rows, Some(&self.h0), Mode::Infer));
    }
}

// ---------------------------------------------------------------------------------------------
// Criterion benches.

/// `group.bench_function(id, ..)`, printing the other processes' load while it ran.
fn bench(group: &mut BenchmarkGroup<'_, WallTime>, name: &str, id: &str, mut f: impl FnMut()) {
    let ((), load) = with_load(|| {
        group.bench_function(id, |b| b.iter(&mut f));
    });
    eprintln!("{name}/{id}: other load {load:.2} cores");
}

fn criterion_benches(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(0);

    let mut group = c.benchmark_group("matmul");
    group.sampling_mode(SamplingMode::Flat).sample_size(20).measurement_time(Duration::from_secs(4));
    let mut p = Product::new(2048, 2048, 2048, false, false, &mut rng);
    group.throughput(Throughput::Elements(p.flops()));
    bench(&mut group, "matmul", "2048", || p.run());
    drop(p);
    // [8192,400] times [400,300]: M = 8192, K = 400, N = 300.
    let mut p = Product::new(8192, 300, 400, false, false, &mut rng);
    group.throughput(Throughput::Elements(p.flops()));
    group.sample_size(30).measurement_time(Duration::from_secs(3));
    bench(&mut group, "matmul", "8192x400x300", || p.run());
    drop(p);
    group.finish();

    let mut group = c.benchmark_group("critic_fwd");
    group.sample_size(30).measurement_time(Duration::from_secs(3));
    let mut critic = Critic::new(8192, &mut rng);
    group.throughput(Throughput::Elements(mlp_fwd_flops(8192)));
    bench(&mut group, "critic_fwd", "8192", || critic.forward_infer());
    drop(critic);
    group.finish();

    let mut group = c.benchmark_group("critic_step");
    group.sample_size(50).measurement_time(Duration::from_secs(4));
    let mut critic = Critic::new(128, &mut rng);
    group.throughput(Throughput::Elements(3 * mlp_fwd_flops(128)));
    bench(&mut group, "critic_step", "128", || critic.step());
    drop(critic);
    group.finish();

    let mut gru = GruCase::new(8192, &mut rng);
    let mut group = c.benchmark_group("gru_step_fwd");
    group.sampling_mode(SamplingMode::Flat).sample_size(15).measurement_time(Duration::from_secs(4));
    group.throughput(Throughput::Elements(gru_fwd_flops(8192)));
    bench(&mut group, "gru_step_fwd", "8192", || gru.fwd());
    group.finish();

    let mut group = c.benchmark_group("gru_step_fwdbwd");
    group.sampling_mode(SamplingMode::Flat).sample_size(12).measurement_time(Duration::from_secs(6));
    group.throughput(Throughput::Elements(3 * gru_fwd_flops(8192)));
    bench(&mut group, "gru_step_fwdbwd", "8192", || gru.fwdbwd());
    group.finish();
}

// ---------------------------------------------------------------------------------------------
// The sweeps behind the kernel defaults: an interleaved timer like nn_bench.py's.

/// CPU ticks (1/100 s) the whole machine spent busy (steal included) and this process used:
/// their difference over a measurement is what other processes took, the check that a number
/// was not disturbed on a shared machine.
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
            // Fields from the state on (field 3): utime and stime are fields 14 and 15.
            let f: Vec<&str> = rest.split_whitespace().collect();
            Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
        })
        .unwrap_or(0);
    (total, own)
}

/// Measures what other processes used while `f` ran, in cores (0.0 = a quiet machine).
fn with_load<R>(f: impl FnOnce() -> R) -> (R, f64) {
    let (t0, o0) = cpu_ticks();
    let start = Instant::now();
    let r = f();
    let wall = start.elapsed().as_secs_f64();
    let (t1, o1) = cpu_ticks();
    let others = (t1.saturating_sub(t0) as f64 - o1.saturating_sub(o0) as f64).max(0.0) / 100.0;
    (r, others / wall.max(1e-9))
}

/// One configuration of the global kernel knobs.
#[derive(Clone, Copy, Debug)]
struct Knobs {
    backend: Backend,
    threads: usize,
    parallel_threshold: usize,
    gemm_threshold: usize,
}

impl Knobs {
    fn defaults(threads: usize) -> Self {
        Self {
            backend: Backend::Auto,
            threads,
            parallel_threshold: kernel::DEFAULT_PARALLEL_THRESHOLD,
            gemm_threshold: kernel::default_gemm_threshold(),
        }
    }
    fn apply(&self) {
        kernel::set_backend(self.backend);
        gac_nn::par::set_threads(self.threads);
        kernel::set_parallel_threshold(self.parallel_threshold);
        kernel::set_gemm_threshold(self.gemm_threshold);
    }
}

struct Timer {
    rounds: usize,
    min_time: f64,
}

impl Timer {
    fn from_env() -> Self {
        let min_time = std::env::var("GAC_SWEEP_MIN_TIME").ok().and_then(|v| v.parse().ok()).unwrap_or(0.05);
        Self { rounds: env_usize("GAC_SWEEP_ROUNDS", 9), min_time }
    }

    /// Median over interleaved rounds of the mean seconds per call, for each case; the knobs
    /// of a case are applied before each of its rounds.
    /// Also returns the cores other processes used meanwhile (see [`with_load`]).
    fn run(&self, cases: &mut [(Knobs, &mut dyn FnMut())]) -> (Vec<f64>, f64) {
        with_load(|| self.run_quiet(cases))
    }

    fn run_quiet(&self, cases: &mut [(Knobs, &mut dyn FnMut())]) -> Vec<f64> {
        let mut calls = Vec::with_capacity(cases.len());
        for (knobs, f) in cases.iter_mut() {
            knobs.apply();
            let t_end = Instant::now() + Duration::from_secs_f64((4.0 * self.min_time).min(0.3));
            f();
            while Instant::now() < t_end {
                f();
            }
            let mut n = 1usize;
            loop {
                let per = time_calls(*f, n);
                if per * n as f64 >= self.min_time {
                    break;
                }
                n = (n + 1).max((n as f64 * self.min_time / (per * n as f64).max(1e-9) * 1.2) as usize + 1);
            }
            calls.push(n);
        }
        let mut per_round = vec![Vec::with_capacity(self.rounds); cases.len()];
        for _ in 0..self.rounds {
            for (i, (knobs, f)) in cases.iter_mut().enumerate() {
                knobs.apply();
                per_round[i].push(time_calls(*f, calls[i]));
            }
        }
        Knobs::defaults(env_threads()).apply();
        per_round.into_iter().map(median).collect()
    }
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

fn fmt_time(s: f64) -> String {
    if s >= 1e-1 {
        format!("{:.1} ms", s * 1e3)
    } else if s >= 1e-3 {
        format!("{:.3} ms", s * 1e3)
    } else {
        format!("{:.1} us", s * 1e6)
    }
}

fn gflops(flops: u64, s: f64) -> f64 {
    flops as f64 / s / 1e9
}

fn sweep_backends(timer: &Timer, rng: &mut StdRng) {
    // M x N x K (c is M x N, the inner dimension K), in the layout the layers use.
    let shapes: &[(usize, usize, usize, bool, bool, &str)] = &[
        (2048, 2048, 2048, false, false, "ceiling"),
        (8192, 300, 400, false, false, "matmul/8192x400x300"),
        (8192, 400, 14, false, true, "critic fwd 8192, layer 1"),
        (8192, 300, 400, false, true, "critic fwd 8192, layer 2"),
        (8192, 1200, 800, false, true, "GRU gi = x W_ih^T"),
        (8192, 1200, 400, false, true, "GRU gh = h W_hh^T"),
        (1200, 800, 8192, true, false, "GRU dW_ih = dgi^T x"),
        (1200, 400, 8192, true, false, "GRU dW_hh = dgh^T h"),
        (8192, 800, 1200, false, false, "GRU dx = dgi W_ih"),
        (8192, 400, 1200, false, false, "GRU dh = dgh W_hh"),
        (4096, 300, 400, false, true, "mid"),
        (2048, 300, 400, false, true, "mid"),
        (1024, 300, 400, false, true, "mid"),
        (512, 300, 400, false, true, "mid"),
        (384, 300, 400, false, true, "mid"),
        (256, 300, 400, false, true, "mid"),
        (512, 1200, 400, false, true, "mid"),
        (256, 1200, 400, false, true, "mid"),
        (128, 1200, 800, false, true, "actor GRU gi at 128 rows"),
        (128, 1200, 400, false, true, "actor GRU gh at 128 rows"),
        (128, 400, 14, false, true, "critic step: layer 1 fwd"),
        (128, 300, 400, false, true, "critic step: layer 2 fwd"),
        (128, 1, 300, false, true, "critic step: layer 3 fwd"),
        (1, 300, 128, true, false, "critic step: dW3"),
        (128, 300, 1, false, false, "critic step: dx3"),
        (300, 400, 128, true, false, "critic step: dW2"),
        (128, 400, 300, false, false, "critic step: dx2"),
        (400, 14, 128, true, false, "critic step: dW1"),
    ];
    println!("\n### faer against gemm per shape (M x N x K, parallel threshold 0 so 2 threads always split)\n");
    println!("Median of interleaved rounds; GFLOP/s = 2MNK / time.\n");
    println!("| M x N x K | use | faer 1t | gemm 1t | faer 2t | gemm 2t | best | other load |");
    println!("|---|---|---|---|---|---|---|---|");
    let only = std::env::var("GAC_SWEEP_ONLY").ok();
    for &(m, n, k, ta, tb, what) in shapes {
        let mut p = Product::new(m, n, k, ta, tb, rng);
        if only.as_deref().is_some_and(|o| !o.split(';').any(|o| p.label() == o.trim())) {
            continue;
        }
        let flops = p.flops();
        let label = p.label();
        let knobs = |backend, threads| Knobs { backend, threads, parallel_threshold: 0, gemm_threshold: 0 };
        let configs =
            [knobs(Backend::Faer, 1), knobs(Backend::Gemm, 1), knobs(Backend::Faer, 2), knobs(Backend::Gemm, 2)];
        // The same buffers serve every configuration: one product at a time.
        let cell = std::cell::RefCell::new(&mut p);
        let mut fs: Vec<Box<dyn FnMut() + '_>> =
            (0..4).map(|_| Box::new(|| cell.borrow_mut().run()) as Box<dyn FnMut() + '_>).collect();
        let mut cases: Vec<(Knobs, &mut dyn FnMut())> =
            configs.iter().zip(fs.iter_mut()).map(|(k, f)| (*k, &mut **f as &mut dyn FnMut())).collect();
        let (t, load) = timer.run(&mut cases);
        let names = ["faer 1t", "gemm 1t", "faer 2t", "gemm 2t"];
        let best = (0..4).min_by(|&a, &b| t[a].partial_cmp(&t[b]).unwrap()).unwrap();
        let cellf = |i: usize| format!("{} ({:.0})", fmt_time(t[i]), gflops(flops, t[i]));
        println!(
            "| {label} | {what} | {} | {} | {} | {} | {} | {load:.2} |",
            cellf(0),
            cellf(1),
            cellf(2),
            cellf(3),
            names[best]
        );
    }
}

fn sweep_threads(timer: &Timer, rng: &mut StdRng) {
    let threads = env_threads().max(2);
    println!("\n### The critic step (128 rows) and the GRU step (8192 rows) under kernel settings\n");
    let big = usize::MAX;
    let d = Knobs::defaults(threads);
    let configs: Vec<(&str, Knobs)> = vec![
        ("defaults, 1 thread", Knobs { threads: 1, ..d }),
        ("defaults, 2 threads", d),
        ("2 threads, every product split (parallel threshold 0)", Knobs { parallel_threshold: 0, ..d }),
        ("faer only, 1 thread", Knobs { backend: Backend::Faer, threads: 1, ..d }),
        ("faer only, 2 threads, threshold 0", Knobs { backend: Backend::Faer, parallel_threshold: 0, ..d }),
        ("gemm only, 1 thread", Knobs { backend: Backend::Gemm, threads: 1, ..d }),
        ("gemm only, 2 threads, threshold 0", Knobs { backend: Backend::Gemm, parallel_threshold: 0, ..d }),
        ("2 threads, gemm threshold off (faer everywhere), default split", Knobs { gemm_threshold: big, ..d }),
    ];
    let mut critic = Critic::new(128, rng);
    let flops = 3 * mlp_fwd_flops(128);
    let cell = std::cell::RefCell::new(&mut critic);
    let mut fs: Vec<Box<dyn FnMut() + '_>> =
        configs.iter().map(|_| Box::new(|| cell.borrow_mut().step()) as Box<dyn FnMut() + '_>).collect();
    let mut cases: Vec<(Knobs, &mut dyn FnMut())> =
        configs.iter().zip(fs.iter_mut()).map(|((_, k), f)| (*k, &mut **f as &mut dyn FnMut())).collect();
    let (t, load) = timer.run(&mut cases);
    println!("other load: {load:.2} cores\n");
    println!("| critic_step/128 settings | median | GFLOP/s |");
    println!("|---|---|---|");
    for (i, (name, _)) in configs.iter().enumerate() {
        println!("| {name} | {} | {:.1} |", fmt_time(t[i]), gflops(flops, t[i]));
    }
    drop(fs);

    let mut gru = GruCase::new(8192, rng);
    let configs: Vec<(&str, Knobs)> = vec![
        ("defaults, 2 threads", d),
        ("faer only, 2 threads", Knobs { backend: Backend::Faer, ..d }),
        ("gemm only, 2 threads", Knobs { backend: Backend::Gemm, ..d }),
    ];
    let cell = std::cell::RefCell::new(&mut gru);
    let mut fs: Vec<Box<dyn FnMut() + '_>> = configs
        .iter()
        .flat_map(|_| {
            [
                Box::new(|| cell.borrow_mut().fwd()) as Box<dyn FnMut() + '_>,
                Box::new(|| cell.borrow_mut().fwdbwd()) as Box<dyn FnMut() + '_>,
            ]
        })
        .collect();
    let knobs: Vec<Knobs> = configs.iter().flat_map(|(_, k)| [*k, *k]).collect();
    let mut cases: Vec<(Knobs, &mut dyn FnMut())> =
        knobs.iter().zip(fs.iter_mut()).map(|(k, f)| (*k, &mut **f as &mut dyn FnMut())).collect();
    let (t, load) = timer.run(&mut cases);
    println!("\nother load: {load:.2} cores\n");
    println!("| GRU step 8192 settings | gru_step_fwd | gru_step_fwdbwd |");
    println!("|---|---|---|");
    for (i, (name, _)) in configs.iter().enumerate() {
        let (f, fb) = (t[2 * i], t[2 * i + 1]);
        println!(
            "| {name} | {} ({:.0} GFLOP/s) | {} ({:.0} GFLOP/s) |",
            fmt_time(f),
            gflops(gru_fwd_flops(8192), f),
            fmt_time(fb),
            gflops(3 * gru_fwd_flops(8192), fb)
        );
    }
}

/// `vzeroupper` on the calling thread (a no-op where AVX is missing).
fn zeroupper() {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx")]
        unsafe fn zu() {
            std::arch::x86_64::_mm256_zeroupper();
        }
        if std::is_x86_feature_detected!("avx") {
            // SAFETY: AVX was detected at run time.
            unsafe { zu() }
        }
    }
}

/// Leaves the upper halves of the vector registers dirty on the calling thread, as faer 0.24's
/// assembly kernels do (they end without `vzeroupper`): loads nonzero data into zmm0 (or ymm0
/// without AVX-512). A no-op without AVX.
fn dirty_upper() {
    #[cfg(target_arch = "x86_64")]
    {
        static ONES: [f32; 16] = [1.0; 16];
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F was detected; zmm0 is caller-saved, and the code outside never
            // keeps a value in its upper bits (it is declared clobbered as xmm0 so that the
            // compiler does not insert a vzeroupper of its own).
            unsafe { std::arch::asm!("vmovups zmm0, [{p}]", p = in(reg) ONES.as_ptr(), out("xmm0") _) }
        } else if std::is_x86_feature_detected!("avx") {
            // SAFETY: as above, with ymm0.
            unsafe { std::arch::asm!("vmovups ymm0, [{p}]", p = in(reg) ONES.as_ptr(), out("xmm0") _) }
        }
    }
}

/// The faer `vzeroupper` trap in isolation: ordinary code of this build after a dirty upper
/// state against the same code after `vzeroupper`, on the calling thread.
fn sweep_trap(timer: &Timer, rng: &mut StdRng) {
    let d = Knobs::defaults(env_threads());
    println!("\n### Dirty upper vector state (faer's missing vzeroupper) against a clean one\n");
    let mut act = random_vec(rng, 8192 * 700, -1.0, 1.0);
    let mut critic = Critic::new(128, rng);
    critic.step();
    let mut gru = GruCase::new(8192, rng);
    gru.fwd();
    let ccell = &std::cell::RefCell::new(&mut critic);
    let gcell = &std::cell::RefCell::new(&mut gru);
    // Each pass starts from the same values (half of them negative): repeated passes over one
    // buffer would shrink the negative values into subnormals.
    let src = &act.clone();
    let acell = &std::cell::RefCell::new(&mut act);
    let leaky = move || {
        let mut a = acell.borrow_mut();
        a.copy_from_slice(src);
        Activation::LEAKY.apply(&mut a[..]);
    };
    let names = [
        "copy + LeakyReLU pass, 8192x700",
        "Adam step (critic, 126k parameters)",
        "clip_grad_norm(5) (critic)",
        "critic_step/128 (whole)",
        "GRU recurrence 8192 (product + gate loop)",
    ];
    let mut fs: Vec<Box<dyn FnMut() + '_>> = Vec::new();
    for clean in [false, true] {
        let prep = move || {
            dirty_upper();
            if clean {
                zeroupper();
            }
        };
        fs.push(Box::new(move || {
            prep();
            leaky()
        }));
        fs.push(Box::new(move || {
            prep();
            ccell.borrow_mut().adam()
        }));
        fs.push(Box::new(move || {
            prep();
            ccell.borrow_mut().clip()
        }));
        fs.push(Box::new(move || {
            prep();
            ccell.borrow_mut().step()
        }));
        fs.push(Box::new(move || {
            prep();
            gcell.borrow_mut().recurrence()
        }));
    }
    let mut cases: Vec<(Knobs, &mut dyn FnMut())> = fs.iter_mut().map(|f| (d, &mut **f as &mut dyn FnMut())).collect();
    let (t, load) = timer.run(&mut cases);
    println!("other load: {load:.2} cores\n");
    println!("| piece | dirty upper state | after vzeroupper | dirty / clean |");
    println!("|---|---|---|---|");
    for (i, name) in names.iter().enumerate() {
        let (dirty, clean) = (t[i], t[i + names.len()]);
        println!("| {name} | {} | {} | {:.2} |", fmt_time(dirty), fmt_time(clean), dirty / clean);
    }
}

fn sweep_critic_fwd(timer: &Timer, rng: &mut StdRng) {
    let d = Knobs::defaults(env_threads());
    println!("\n### critic_fwd/8192, piece by piece (defaults, {} thread(s))\n", env_threads());
    let mut critic = Critic::new(8192, rng);
    let mut products: Vec<Product> =
        [(8192, 400, 14, false, true), (8192, 300, 400, false, true), (8192, 1, 300, false, true)]
            .iter()
            .map(|&(m, n, k, ta, tb)| Product::new(m, n, k, ta, tb, rng))
            .collect();
    let mut act = random_vec(rng, 8192 * 700, -1.0, 1.0);
    let src = &act.clone();
    let bias = random_vec(rng, 400, -1.0, 1.0);
    let ccell = std::cell::RefCell::new(&mut critic);
    let pcell = std::cell::RefCell::new(&mut products);
    let acell = std::cell::RefCell::new(&mut act);
    let names = [
        "critic_fwd/8192 (whole)",
        "product 8192x400x14 (x W^T)",
        "product 8192x300x400 (x W^T)",
        "product 8192x1x300 (x W^T)",
        "bias fill, 8192x(400+300+1)",
        "copy + LeakyReLU passes, 8192x(400+300)",
        "the copy alone",
    ];
    let mut fs: Vec<Box<dyn FnMut() + '_>> = vec![
        Box::new(|| ccell.borrow_mut().forward_infer()),
        Box::new(|| pcell.borrow_mut()[0].run()),
        Box::new(|| pcell.borrow_mut()[1].run()),
        Box::new(|| pcell.borrow_mut()[2].run()),
        Box::new(|| {
            let mut a = acell.borrow_mut();
            for w in [400usize, 300, 1] {
                for row in a[..8192 * w].chunks_exact_mut(w) {
                    row.copy_from_slice(&bias[..w]);
                }
            }
            black_box(&mut a);
        }),
        Box::new(|| {
            let mut a = acell.borrow_mut();
            a.copy_from_slice(src);
            Activation::LEAKY.apply(&mut a[..8192 * 700]);
        }),
        Box::new(|| {
            acell.borrow_mut().copy_from_slice(src);
        }),
    ];
    let mut cases: Vec<(Knobs, &mut dyn FnMut())> = fs.iter_mut().map(|f| (d, &mut **f as &mut dyn FnMut())).collect();
    let (t, load) = timer.run(&mut cases);
    println!("other load: {load:.2} cores\n");
    println!("| piece | median | share of the forward |");
    println!("|---|---|---|");
    for (i, name) in names.iter().enumerate() {
        println!("| {name} | {} | {:.0}% |", fmt_time(t[i]), 100.0 * t[i] / t[0]);
    }
}

/// `GAC_PROFILE=case` runs one case in a loop for `GAC_PROFILE_SECS` (default 10) seconds, for
/// `perf record`: `critic_fwd`, `critic_step`, `gru_fwd`, `gru_fwdbwd`.
fn profile(case: &str) {
    let secs = env_usize("GAC_PROFILE_SECS", 10) as f64;
    let mut rng = StdRng::seed_from_u64(2);
    let mut run: Box<dyn FnMut()> = match case {
        "critic_fwd" => {
            let mut c = Critic::new(8192, &mut rng);
            Box::new(move || c.forward_infer())
        }
        "critic_step" => {
            let mut c = Critic::new(128, &mut rng);
            Box::new(move || c.step())
        }
        "gru_fwd" => {
            let mut g = GruCase::new(8192, &mut rng);
            Box::new(move || g.fwd())
        }
        "gru_fwdbwd" => {
            let mut g = GruCase::new(8192, &mut rng);
            Box::new(move || g.fwdbwd())
        }
        other => panic!("GAC_PROFILE={other:?}: expected critic_fwd, critic_step, gru_fwd or gru_fwdbwd"),
    };
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed().as_secs_f64() < secs {
        run();
        n += 1;
    }
    eprintln!("{case}: {n} calls, {} per call", fmt_time(start.elapsed().as_secs_f64() / n as f64));
}

fn sweep_pieces(timer: &Timer, rng: &mut StdRng) {
    let d = Knobs::defaults(env_threads());
    println!("\n### Where the time goes (defaults, {} thread(s))\n", env_threads());

    // The critic step, piece by piece; the pieces run in the order of a step so that each sees
    // the state (gradients, caches) it would see inside one.
    let mut critic = Critic::new(128, rng);
    critic.step();
    let cell = std::cell::RefCell::new(&mut critic);
    let mut products: Vec<Product> = [
        (128, 400, 14, false, true),
        (128, 300, 400, false, true),
        (128, 1, 300, false, true),
        (1, 300, 128, true, false),
        (128, 300, 1, false, false),
        (300, 400, 128, true, false),
        (128, 400, 300, false, false),
        (400, 14, 128, true, false),
    ]
    .iter()
    .map(|&(m, n, k, ta, tb)| Product::new(m, n, k, ta, tb, rng))
    .collect();
    let pcell = std::cell::RefCell::new(&mut products);
    let names = [
        "full step",
        "zero_grad",
        "forward (Train) + MSE gradient",
        "backward",
        "clip_grad_norm(5)",
        "Adam step",
        "vzeroupper + Adam step",
        "the 8 products alone (same shapes and layouts)",
    ];
    let mut fs: Vec<Box<dyn FnMut() + '_>> = vec![
        Box::new(|| cell.borrow_mut().step()),
        Box::new(|| cell.borrow_mut().mlp.zero_grad()),
        Box::new(|| cell.borrow_mut().forward_train()),
        Box::new(|| {
            let mut c = cell.borrow_mut();
            c.mlp.zero_grad();
            c.backward()
        }),
        Box::new(|| cell.borrow_mut().clip()),
        Box::new(|| cell.borrow_mut().adam()),
        Box::new(|| {
            zeroupper();
            cell.borrow_mut().adam()
        }),
        Box::new(|| pcell.borrow_mut().iter_mut().for_each(|p| p.run())),
    ];
    let mut cases: Vec<(Knobs, &mut dyn FnMut())> = fs.iter_mut().map(|f| (d, &mut **f as &mut dyn FnMut())).collect();
    let (t, load) = timer.run(&mut cases);
    println!("other load: {load:.2} cores\n");
    println!("| critic_step/128 piece | median | share of the step |");
    println!("|---|---|---|");
    for (i, name) in names.iter().enumerate() {
        let note = if i == 3 { " (zero_grad included)" } else { "" };
        println!("| {name}{note} | {} | {:.0}% |", fmt_time(t[i]), 100.0 * t[i] / t[0]);
    }
    drop(fs);

    // The GRU step at 8192 rows.
    let mut gru = GruCase::new(8192, rng);
    gru.fwdbwd();
    let mut prods: Vec<Product> = [
        (8192, 1200, 800, false, true),
        (8192, 1200, 400, false, true),
        (1200, 800, 8192, true, false),
        (1200, 400, 8192, true, false),
        (8192, 800, 1200, false, false),
        (8192, 400, 1200, false, false),
    ]
    .iter()
    .map(|&(m, n, k, ta, tb)| Product::new(m, n, k, ta, tb, rng))
    .collect();
    let cell = std::cell::RefCell::new(&mut gru);
    let pcell = std::cell::RefCell::new(&mut prods);
    let names = [
        "gru_step_fwd (Infer)",
        "input projection (bias fill + 8192x1200x800)",
        "recurrence (bias fill + 8192x1200x400 + gate loop)",
        "the 2 forward products alone",
        "vzeroupper + recurrence",
        "gru_step_fwdbwd",
        "the 6 forward and backward products alone",
    ];
    let mut fs: Vec<Box<dyn FnMut() + '_>> = vec![
        Box::new(|| cell.borrow_mut().fwd()),
        Box::new(|| cell.borrow_mut().projection()),
        Box::new(|| cell.borrow_mut().recurrence()),
        Box::new(|| pcell.borrow_mut()[..2].iter_mut().for_each(|p| p.run())),
        Box::new(|| {
            zeroupper();
            cell.borrow_mut().recurrence()
        }),
        Box::new(|| cell.borrow_mut().fwdbwd()),
        Box::new(|| pcell.borrow_mut().iter_mut().for_each(|p| p.run())),
    ];
    let mut cases: Vec<(Knobs, &mut dyn FnMut())> = fs.iter_mut().map(|f| (d, &mut **f as &mut dyn FnMut())).collect();
    let (t, load) = timer.run(&mut cases);
    println!("\nother load: {load:.2} cores\n");
    println!("| GRU step 8192 piece | median |");
    println!("|---|---|");
    for (i, name) in names.iter().enumerate() {
        println!("| {name} | {} |", fmt_time(t[i]));
    }
    // The single products, to split the remainder.
    let mut fs: Vec<Box<dyn FnMut() + '_>> = (0..6)
        .map(|i| {
            let pcell = &pcell;
            Box::new(move || pcell.borrow_mut()[i].run()) as Box<dyn FnMut() + '_>
        })
        .collect();
    let mut cases: Vec<(Knobs, &mut dyn FnMut())> = fs.iter_mut().map(|f| (d, &mut **f as &mut dyn FnMut())).collect();
    let (t, load) = timer.run(&mut cases);
    println!("\nother load: {load:.2} cores\n");
    println!("| GRU product (defaults) | median | GFLOP/s |");
    println!("|---|---|---|");
    for (i, p) in pcell.borrow().iter().enumerate() {
        println!("| {} | {} | {:.0} |", p.label(), fmt_time(t[i]), gflops(p.flops(), t[i]));
    }
}

fn sweep() {
    let timer = Timer::from_env();
    let parts = std::env::var("GAC_SWEEP_PARTS").unwrap_or_else(|_| "backends,threads,pieces,critic_fwd,trap".into());
    println!(
        "gac-nn sweep: {}; GAC_THREADS={}; defaults: parallel threshold {}, gemm threshold {}; {} rounds, {} s per round",
        target_line(),
        env_threads(),
        kernel::DEFAULT_PARALLEL_THRESHOLD,
        kernel::default_gemm_threshold(),
        timer.rounds,
        timer.min_time
    );
    let mut rng = StdRng::seed_from_u64(1);
    for part in parts.split(',').map(str::trim) {
        match part {
            "backends" => sweep_backends(&timer, &mut rng),
            "threads" => sweep_threads(&timer, &mut rng),
            "pieces" => sweep_pieces(&timer, &mut rng),
            "trap" => sweep_trap(&timer, &mut rng),
            "critic_fwd" => sweep_critic_fwd(&timer, &mut rng),
            "" => {}
            other => panic!("GAC_SWEEP_PARTS: unknown part {other:?}"),
        }
    }
}

fn main() {
    let threads = env_threads();
    gac_nn::par::set_threads(threads);
    kernel::set_backend(env_backend());
    if let Ok(case) = std::env::var("GAC_PROFILE") {
        profile(&case);
        return;
    }
    if std::env::var("GAC_BENCH_SWEEP").is_ok_and(|v| v != "0" && !v.is_empty()) {
        sweep();
        return;
    }
    eprintln!(
        "gac-nn benches: {}; GAC_THREADS={threads}; backend {:?}; parallel threshold {}, gemm threshold {}",
        target_line(),
        kernel::backend(),
        kernel::parallel_threshold(),
        kernel::gemm_threshold()
    );
    let mut c = Criterion::default().configure_from_args();
    criterion_benches(&mut c);
    c.final_summary();
}
