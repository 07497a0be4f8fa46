//! Criterion benches of gac-core at Hopper sizes (obs 11, action 3): a full GAC iteration of the
//! `paper` and `fast` presets, a TD3 update, and actor sampling. Threads from `GAC_THREADS`
//! (default 2), product precision from `GAC_PRECISION` (`f32`, the default, or `bf16`). The GAC
//! iterations keep half of each state's candidates (`bench_keep_fraction`), as
//! `benches/reference/gac_iteration.py --keep-fraction 0.5` does, so both sides do the same actor
//! work. Results and the PyTorch ratios are in BENCHMARKS.md.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use gac::core::actor::{Actor, SampleScratch};
use gac::core::agent::Agent;
use gac::core::config::Config;
use gac::core::gac::Gac;
use gac::core::replay::ReplayBuffer;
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

fn replay() -> ReplayBuffer {
    let mut replay = ReplayBuffer::new(20_000, OBS, ACT).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for _ in 0..10_000 {
        let s: Vec<f32> = (0..OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..ACT).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s2: Vec<f32> = (0..OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
        replay.push(&s, &a, rng.random_range(-1.0..1.0), &s2, rng.random::<f64>() < 0.01);
    }
    replay
}

fn iterations(c: &mut Criterion) {
    let t = threads();
    gac::nn::kernel::set_threads(t);
    set_precision();
    let replay = replay();
    let mut group = c.benchmark_group("iteration");
    group.sample_size(10);
    for preset in ["paper", "fast"] {
        let cfg = Config::preset(preset).unwrap();
        let mut agent = Gac::new(OBS, ACT, &cfg.gac, 0, t);
        agent.bench_keep_fraction = Some(0.5);
        agent.update(&replay);
        group.bench_function(format!("gac_{preset}"), |b| b.iter(|| agent.update(&replay)));
    }
    let cfg = Config::paper();
    let mut td3 = Td3::new(OBS, ACT, &cfg.td3, 0);
    td3.update(&replay);
    group.sample_size(50);
    group.bench_function("td3", |b| b.iter(|| td3.update(&replay)));
    group.finish();
}

fn sampling(c: &mut Criterion) {
    let t = threads();
    gac::nn::kernel::set_threads(t);
    set_precision();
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
                            gac::nn::kernel::with_threads(1, || frozen.run(|| actor.sample(sc, s, block, k, tau, out)));
                        },
                    )
                })
            })
        });
    }
    group.finish();
}

criterion_group!(benches, iterations, sampling);
criterion_main!(benches);
