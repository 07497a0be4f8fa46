//! Criterion benches of gac-core at Hopper sizes (obs 11, action 3): a full GAC iteration of the
//! `paper` and `fast` presets, a TD3 update, a SAC update, and actor sampling; and one update of
//! GAC `fast`, TD3 and SAC at each of the six grid tasks' sizes (`task/...`, [`tasks`]). Threads from
//! `GAC_THREADS` (default 2), product precision from `GAC_PRECISION` (`f32`, the default, or
//! `bf16`), the f32 kernel from `GAC_BACKEND` (`auto`, the default, `faer` or `gemm`). The GAC
//! iterations keep half of each state's candidates (`gac.keep_top_fraction = 0.5`), as
//! `benches/reference/gac_iteration.py --keep-fraction 0.5` does, so both sides do the same actor
//! work. `GAC_BENCH_BACKENDS=auto,faer` compares f32 kernels on the iteration instead ([`backends_interleaved`]; with
//! `GAC_GEMM_THRESHOLD=122880000`, `auto` is the AVX-512 rule); `GAC_BENCH_PRODUCTS=gac,td3,sac`
//! splits the tasks' updates among their products instead ([`products_traced`]). Results and the
//! PyTorch ratios are in BENCHMARKS.md.

use criterion::{Criterion, Throughput};
use gac::core::actor::{Actor, SampleScratch};
use gac::core::agent::Agent;
use gac::core::config::{Config, Task};
use gac::core::gac::Gac;
use gac::core::replay::ReplayBuffer;
use gac::core::sac::Sac;
use gac::core::td3::Td3;
use rand::{RngExt, SeedableRng};
use rayon::prelude::*;

const OBS: usize = 11;
const ACT: usize = 3;

fn threads() -> usize {
    std::env::var("GAC_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(2)
}

/// `GAC_PRECISION=bf16` runs the products on AMX tiles (default f32).
fn set_precision() {
    let p = std::env::var("GAC_PRECISION").map_or(Ok(Default::default()), |v| v.parse());
    let p: gac::nn::kernel::Precision = p.unwrap_or_else(|e| panic!("GAC_PRECISION: {e}"));
    gac::nn::kernel::set_precision(p);
    if p != gac::nn::kernel::effective_precision() {
        panic!("GAC_PRECISION={p} requested but the products would run in f32 here");
    }
}

/// `GAC_BACKEND=faer|gemm` forces one f32 kernel (default `auto`, the per-shape rule);
/// `GAC_GEMM_THRESHOLD=work` moves `auto`'s switch to gemm (default: this CPU's).
fn set_backend() {
    let backend = std::env::var("GAC_BACKEND").map_or(Ok(Default::default()), |v| v.parse());
    gac::nn::kernel::set_backend(backend.unwrap_or_else(|e| panic!("GAC_BACKEND: {e}")));
    if let Ok(work) = std::env::var("GAC_GEMM_THRESHOLD") {
        gac::nn::kernel::set_gemm_threshold(work.parse().expect("GAC_GEMM_THRESHOLD: a number"));
    }
}

fn replay() -> ReplayBuffer {
    replay_of(OBS, ACT)
}

/// 10,000 uniform random transitions of `obs` and `act` dimensions.
fn replay_of(obs: usize, act: usize) -> ReplayBuffer {
    let mut replay = ReplayBuffer::new(20_000, obs, act).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for _ in 0..10_000 {
        let s: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..act).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s2: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        replay.push(&s, &a, rng.random_range(-1.0..1.0), &s2, rng.random::<f64>() < 0.01);
    }
    replay
}

/// A GAC agent of `preset` that keeps half of each state's candidates, after one warm-up update.
fn bench_agent(preset: &str, threads: usize, replay: &ReplayBuffer) -> Gac {
    let mut cfg = Config::preset(preset).unwrap();
    cfg.gac.keep_top_fraction = Some(0.5);
    let mut agent = Gac::new(OBS, ACT, &cfg.gac, 0, threads);
    agent.update(replay);
    agent
}

fn iterations(c: &mut Criterion) {
    let t = threads();
    gac::nn::par::set_threads(t);
    set_precision();
    set_backend();
    let replay = replay();
    let mut group = c.benchmark_group("iteration");
    group.sample_size(10);
    for preset in ["paper", "fast"] {
        let mut agent = bench_agent(preset, t, &replay);
        group.bench_function(format!("gac_{preset}"), |b| b.iter(|| agent.update(&replay)));
    }
    let cfg = Config::paper();
    let mut td3 = Td3::new(OBS, ACT, &cfg.td3, 0);
    td3.update(&replay);
    group.sample_size(50);
    group.bench_function("td3", |b| b.iter(|| td3.update(&replay)));
    let mut sac = Sac::new(OBS, ACT, &cfg.sac, 0);
    sac.update(&replay);
    group.bench_function("sac", |b| b.iter(|| sac.update(&replay)));
    group.finish();
}

fn sampling(c: &mut Criterion) {
    let t = threads();
    gac::nn::par::set_threads(t);
    set_precision();
    set_backend();
    let mut group = c.benchmark_group("sampling");
    group.sample_size(10);
    for preset in ["paper", "fast"] {
        let cfg = Config::preset(preset).unwrap().gac;
        let k = cfg.samples;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let actor: Actor<f32> = Actor::new(OBS, ACT, &cfg, &mut rng);
        let states: Vec<f32> = (0..4096 * OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
        let taus: Vec<f32> = (0..4096 * k * ACT).map(|_| rng.random()).collect();
        let mut out = vec![0.0f32; 4096 * k * ACT];
        // As the sampler runs it: blocks of `sampler_block` states, one task each, single-threaded
        // products inside a task, and the weights packed once per call per thread (a frozen
        // scope, as `Sampler::evaluate` makes one per call).
        let block = cfg.sampler_block;
        let mut scratch: Vec<SampleScratch<f32>> = (0..4096 / block).map(|_| SampleScratch::default()).collect();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap();
        group.throughput(Throughput::Elements((4096 * k) as u64));
        group.bench_function(format!("aiqn_{preset}_4096x{k}"), |b| {
            b.iter(|| {
                let frozen = gac::nn::kernel::FrozenWeights::new();
                pool.install(|| {
                    scratch.par_iter_mut().zip(out.par_chunks_mut(block * k * ACT)).enumerate().for_each(
                        |(i, (sc, out))| {
                            let s = &states[i * block * OBS..(i + 1) * block * OBS];
                            let tau = &taus[i * block * k * ACT..(i + 1) * block * k * ACT];
                            gac::nn::par::with_threads(1, || frozen.run(|| actor.sample(sc, s, block, k, tau, out)));
                        },
                    )
                })
            })
        });
    }
    group.finish();
}

/// The six tasks of the results grid by their gymnasium v5 sizes (observation, action).
const TASKS: [(Task, usize, usize); 6] = [
    (Task::Hopper, 11, 3),
    (Task::Walker2d, 17, 6),
    (Task::HalfCheetah, 17, 6),
    (Task::Ant, 105, 8),
    (Task::Humanoid, 348, 17),
    (Task::Swimmer, 8, 2),
];

/// The tasks `GAC_BENCH_TASKS=hopper,walker2d` names (default all six).
fn selected_tasks() -> Vec<(Task, usize, usize)> {
    let wanted = std::env::var("GAC_BENCH_TASKS").ok();
    TASKS
        .into_iter()
        .filter(|(task, _, _)| {
            wanted.as_deref().is_none_or(|w| w.split(',').any(|n| n.eq_ignore_ascii_case(task.name())))
        })
        .collect()
}

/// One update of GAC's `fast` preset for each task (`Config::fast_for`, every candidate kept as
/// the update decides, not the iteration benches' half), TD3 and SAC at each task's sizes:
/// `task/<task>/{gac_fast,td3,sac}`. What a results-grid trial pays per environment step in its
/// learning phase; run with `GAC_THREADS=1` as the grid runs. `GAC_BENCH_TASKS=hopper,walker2d`
/// picks tasks (default all six).
fn tasks(c: &mut Criterion) {
    let t = threads();
    gac::nn::par::set_threads(t);
    set_precision();
    set_backend();
    let mut group = c.benchmark_group("task");
    for (task, obs, act) in selected_tasks() {
        let replay = replay_of(obs, act);
        let cfg = Config::fast_for(task);
        let mut agent = Gac::new(obs, act, &cfg.gac, 0, t);
        agent.update(&replay);
        group.sample_size(10);
        group.bench_function(format!("{}/gac_fast", task.name()), |b| b.iter(|| agent.update(&replay)));
        let mut td3 = Td3::new(obs, act, &cfg.td3, 0);
        td3.update(&replay);
        group.sample_size(30);
        group.bench_function(format!("{}/td3", task.name()), |b| b.iter(|| td3.update(&replay)));
        let mut sac = Sac::new(obs, act, &cfg.sac, 0);
        sac.update(&replay);
        group.bench_function(format!("{}/sac", task.name()), |b| b.iter(|| sac.update(&replay)));
    }
    group.finish();
}

/// `GAC_BENCH_BACKENDS=auto,faer[,gemm]`: instead of criterion, GAC iterations of
/// `GAC_BENCH_PRESET` (default `paper`) with the f32 kernel alternating between the listed
/// backends, one update each (the order reversed every other round), `GAC_BENCH_ROUNDS` rounds
/// (default 16). Prints each backend's median and the median, min and max over rounds of its time
/// over the first backend's in the same round: on a shared machine whose speed drifts by tens of
/// percent within minutes, neighbouring updates compare where separate criterion runs do not.
fn backends_interleaved(list: &str) {
    let backends: Vec<gac::nn::kernel::Backend> =
        list.split(',').map(|b| b.parse().unwrap_or_else(|e| panic!("GAC_BENCH_BACKENDS: {e}"))).collect();
    assert!(backends.len() >= 2, "GAC_BENCH_BACKENDS: name two backends or more");
    let preset = std::env::var("GAC_BENCH_PRESET").unwrap_or_else(|_| "paper".into());
    let rounds: usize = std::env::var("GAC_BENCH_ROUNDS").ok().and_then(|v| v.parse().ok()).unwrap_or(16);
    let t = threads();
    gac::nn::par::set_threads(t);
    set_precision();
    set_backend();
    let replay = replay();
    let mut agent = bench_agent(&preset, t, &replay);
    // Short iterations are timed over several updates so each sample lasts about as long.
    let reps = if preset == "paper" { 1 } else { 20 };
    let mut times = vec![Vec::with_capacity(rounds); backends.len()];
    for round in 0..rounds {
        for i in 0..backends.len() {
            let i = if round % 2 == 0 { i } else { backends.len() - 1 - i };
            gac::nn::kernel::set_backend(backends[i]);
            let start = std::time::Instant::now();
            for _ in 0..reps {
                agent.update(&replay);
            }
            times[i].push(start.elapsed().as_secs_f64() * 1e3 / reps as f64);
        }
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "GAC iteration `{preset}`, {t} threads, {rounds} rounds, ms per update (median; per-round ratio to {:?})",
        backends[0]
    );
    for (b, ts) in backends.iter().zip(&times) {
        let ratios: Vec<f64> = ts.iter().zip(&times[0]).map(|(x, first)| x / first).collect();
        let (lo, hi) = ratios.iter().fold((f64::MAX, 0.0f64), |(lo, hi), &r| (lo.min(r), hi.max(r)));
        println!(
            "{b:?}: {:.1} ms (min {:.1}); ratio median {:.3} (min {lo:.3}, max {hi:.3})",
            median(ts.clone()),
            ts.iter().cloned().fold(f64::MAX, f64::min),
            median(ratios.clone())
        );
    }
}

/// `GAC_BENCH_PRODUCTS=gac,td3,sac` (any of them): instead of criterion, `GAC_BENCH_UPDATES`
/// updates (default 200, after one untimed) of each named algorithm at each task's sizes
/// (`GAC_BENCH_TASKS`, as [`tasks`]), with every product timed ([`gac::nn::kernel::trace`]). Prints
/// per task and algorithm the update's time, the products' share of it and their GFLOP/s, then
/// the shapes that take the most time: where an update goes, product by product, which a sampling
/// profile's call graphs were too shallow to show.
fn products_traced(list: &str) {
    use gac::nn::kernel::trace;
    let algos: Vec<&str> = list.split(',').map(str::trim).collect();
    if let Some(bad) = algos.iter().find(|a| !["gac", "td3", "sac"].contains(a)) {
        panic!("GAC_BENCH_PRODUCTS: {bad:?} is not one of gac, td3, sac");
    }
    let updates: usize = std::env::var("GAC_BENCH_UPDATES").ok().and_then(|v| v.parse().ok()).unwrap_or(200);
    let top: usize = std::env::var("GAC_BENCH_TOP").ok().and_then(|v| v.parse().ok()).unwrap_or(12);
    let t = threads();
    gac::nn::par::set_threads(t);
    set_precision();
    set_backend();
    for (task, obs, act) in selected_tasks() {
        let replay = replay_of(obs, act);
        let cfg = Config::fast_for(task);
        for &algo in &algos {
            let mut agent: Box<dyn Agent> = match algo {
                "gac" => Box::new(Gac::new(obs, act, &cfg.gac, 0, t)),
                "td3" => Box::new(Td3::new(obs, act, &cfg.td3, 0)),
                _ => Box::new(Sac::new(obs, act, &cfg.sac, 0)),
            };
            agent.update(&replay);
            trace::start();
            let start = std::time::Instant::now();
            for _ in 0..updates {
                agent.update(&replay);
            }
            let seconds = start.elapsed().as_secs_f64();
            let totals = trace::finish();
            let per_update = |s: f64| s * 1e3 / updates as f64;
            let in_products: f64 = totals.iter().map(|p| p.seconds).sum();
            let flops: f64 = totals.iter().map(|p| p.flops()).sum();
            println!(
                "{} {algo}, {t} thread(s), {:?}: {:.2} ms an update, products {:.2} ms ({:.0}%, {:.2} GFLOP at {:.1} GFLOP/s), \
                 the rest {:.2} ms",
                task.name(),
                gac::nn::kernel::effective_precision(),
                per_update(seconds),
                per_update(in_products),
                100.0 * in_products / seconds,
                flops / updates as f64 / 1e9,
                flops / in_products / 1e9,
                per_update(seconds - in_products)
            );
            println!("  path       m x n x k        accumulate  calls/update  ms/update  share  GFLOP/s");
            for p in totals.iter().take(top) {
                println!(
                    "  {:<9} {:>5} x {:>4} x {:>4}  {:<10}  {:>12.1}  {:>9.3}  {:>4.1}%  {:>7.1}",
                    format!("{:?}", p.path),
                    p.m,
                    p.n,
                    p.k,
                    p.accumulate,
                    p.calls as f64 / updates as f64,
                    per_update(p.seconds),
                    100.0 * p.seconds / seconds,
                    p.flops() / p.seconds / 1e9
                );
            }
        }
    }
}

fn main() {
    if let Ok(list) = std::env::var("GAC_BENCH_BACKENDS") {
        backends_interleaved(&list);
        return;
    }
    if let Ok(list) = std::env::var("GAC_BENCH_PRODUCTS") {
        products_traced(&list);
        return;
    }
    let mut c = Criterion::default().configure_from_args();
    iterations(&mut c);
    sampling(&mut c);
    tasks(&mut c);
    c.final_summary();
}
