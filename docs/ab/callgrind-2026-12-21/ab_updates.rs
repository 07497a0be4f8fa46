//! Temporary A/B driver (not committed): a fixed workload for callgrind's instruction count.
//! `ab_updates ALGO TASK N`: one untimed update then N updates inside `measured`.
use gac::core::actor::{Actor, SampleScratch};
use gac::core::agent::Agent;
use gac::core::config::{Config, Task};
use gac::core::gac::Gac;
use gac::core::replay::ReplayBuffer;
use gac::core::sac::Sac;
use gac::core::td3::Td3;
use rand::{RngExt, SeedableRng};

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

#[inline(never)]
fn measured(agent: &mut dyn Agent, replay: &ReplayBuffer, n: usize) {
    for _ in 0..n {
        agent.update(replay);
    }
}

#[inline(never)]
fn measured_sampling(actor: &Actor<f32>, sc: &mut SampleScratch<f32>, s: &[f32], rows: usize, k: usize, tau: &[f32], out: &mut [f32], n: usize) {
    for _ in 0..n {
        let frozen = gac::nn::kernel::FrozenWeights::new();
        frozen.run(|| actor.sample(sc, s, rows, k, tau, out));
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (algo, task, n) = (args[1].as_str(), args[2].as_str(), args[3].parse::<usize>().unwrap());
    SET_THREADS(1);
    let (task, obs, act) = match task {
        "hopper" => (Task::Hopper, 11, 3),
        "walker2d" => (Task::Walker2d, 17, 6),
        _ => panic!("task"),
    };
    let cfg = Config::fast_for(task);
    if algo == "sampling" {
        let g = cfg.gac;
        let k = g.samples;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let actor: Actor<f32> = Actor::new(obs, act, &g, &mut rng);
        let rows = g.sampler_block;
        let states: Vec<f32> = (0..rows * obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        let taus: Vec<f32> = (0..rows * k * act).map(|_| rng.random()).collect();
        let mut out = vec![0.0f32; rows * k * act];
        let mut sc = SampleScratch::default();
        measured_sampling(&actor, &mut sc, &states, rows, k, &taus, &mut out, 1);
        measured_sampling(&actor, &mut sc, &states, rows, k, &taus, &mut out, n);
        println!("{algo} {:?} {}", task, out.iter().map(|&x| x as f64).sum::<f64>());
        return;
    }
    let replay = replay_of(obs, act);
    let mut agent: Box<dyn Agent> = match algo {
        "gac" => Box::new(Gac::new(obs, act, &cfg.gac, 0, 1)),
        "td3" => Box::new(Td3::new(obs, act, &cfg.td3, 0)),
        "sac" => Box::new(Sac::new(obs, act, &cfg.sac, 0)),
        _ => panic!("algo"),
    };
    agent.update(&replay);
    measured(agent.as_mut(), &replay, n);
    println!("{algo} {:?} done", task);
}
