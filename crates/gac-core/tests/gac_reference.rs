//! Two GAC iterations against PyTorch's, parameter by parameter (llm.c style), as
//! `baselines_reference.rs` does for TD3 and SAC.
//!
//! The fixture is made in two steps, so that gac's update runs here unchanged, drawing its own
//! random numbers:
//! 1. `cargo test --release -p gac-core --test gac_reference -- --ignored write_gac_inputs`
//!    writes what the update consumes: the starting networks (gac's initialisation), both
//!    iterations' minibatches (drawn from the replay buffer below by the update's own stream) and
//!    every random number each iteration draws, read from the same streams in the order the
//!    sampler and the update read them;
//! 2. `python benches/reference/make_gac_fixture.py` runs Algorithm 2 on those inputs in PyTorch
//!    (written from the paper and `GacConfig`'s documentation, not from gac's code) and writes
//!    every network after each iteration and the iteration's statistics.
//!
//! The test then runs `Gac::update` twice and compares all eight networks (actor, twin critics,
//! value, each with its target), the four optimisers' Adam moments and the statistics. The learning rates (0.05) and Polyak rate
//! (0.3) are far above the usual ones, so that Adam's first moves (lr sign(g)) and the targets'
//! moves dwarf the tolerance: a wrong sign, a missing term, a wrong weight normalisation, a
//! candidate kept or dropped, or a target fed by the wrong network fails here. If the draws'
//! order in the sampler changes, step 1 must be rerun (and the test fails until it is).

use std::path::PathBuf;

use gac_core::agent::Agent;
use gac_core::config::{ActorKind, Config, GacConfig, TargetDistribution, Task, WeightNormalization};
use gac_core::gac::Gac;
use gac_core::replay::{Batch, ReplayBuffer};
use gac_core::rng::{normal, stream, Purpose};
use gac_nn::io::{TensorFile, TensorWriter};
use gac_nn::Module;
use rand::{RngExt, SeedableRng};

mod reference;
use reference::assert_moments;

const OBS: usize = 3;
const ACT: usize = 3;
const ITERATIONS: u64 = 2;

/// The fixtures' cases and their seeds, chosen so that both iterations keep some candidates and
/// drop others: a task's `fast` preset (Hopper: exp(A) weights clipped at 20 and every gradient
/// clipped; Walker2d: Boltzmann weights; HalfCheetah: linear weights; both without clipping) and
/// the `reference` preset (the authors' code: the value target as the mean of the top 70% of
/// K = 4 samples drawn at s', raw weights with the plain mean over candidate and dimension, one
/// clip over both critics' joint norm, the even previous-action embedding). Two changes make the
/// differences show at these sizes, where the gradients' norms are 0.03-1.5 and the advantages
/// well under 1: the clips of Hopper and the reference are scaled down so that each binds in one
/// of the two iterations or both (actor 0.04, critics 1, value 0.2), and Walker2d's temperature
/// is 0.2 rather than 1 (at 1 its weights would equal Hopper's exp(A), which the clip at 20 never
/// reaches here). Three action dimensions, so that the AIQN's recurrence runs past its second step.
///
/// Four more cases reach the choices that no preset makes: `iqn`, the IQN actor with each
/// state's weights normalised to one (Table 1's per-state distribution, the loss divided by N)
/// and exp(A) clipped at 1.05, so that the clip binds; `top`, each state's best third of the
/// candidates by advantage (`keep_top_fraction`, negative advantages included) with per-state
/// Boltzmann weights at temperature 0.1; `reference_linear`, the reference preset with linear
/// weights, which its quirk collapses to 1; `empty`, the Hopper preset at a seed whose first
/// iteration keeps no candidate (every advantage negative) and whose second keeps 40%, so that
/// the actor skips a step (its loss NaN, its optimiser untouched) and then takes Adam's first.
/// Two reach the weights' edges: `uniform`, every kept candidate weighing the same, and `cold`,
/// Boltzmann weights at temperature 1e-4 over the batch, where A / T reaches the thousands, so
/// that exp overflows unless shifted by the largest advantage (PyTorch's softmax shifts).
const CASES: [(&str, u64); 10] = [
    ("hopper", 9),
    ("walker2d", 9),
    ("halfcheetah", 9),
    ("reference", 9),
    ("iqn", 5),
    ("top", 9),
    ("reference_linear", 9),
    ("empty", 10),
    ("uniform", 9),
    ("cold", 9),
];

fn fixture_path(case: &str, what: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/gac_{case}_{what}.safetensors"))
}

/// The case's preset at sizes small enough to read, with large steps. Five states in blocks of
/// two: the sampler's blocks, and a short last one.
fn config(case: &str) -> GacConfig {
    let mut c = match case {
        "reference" | "reference_linear" => Config::reference().gac,
        "hopper" | "iqn" | "top" | "empty" | "uniform" => Config::fast_for(Task::Hopper).gac,
        "walker2d" | "cold" => Config::fast_for(Task::Walker2d).gac,
        "halfcheetah" => Config::fast_for(Task::HalfCheetah).gac,
        other => panic!("no case {other}"),
    };
    c.actor_hidden = 8;
    c.cosine_features = 6;
    c.critic_hidden = vec![8, 8];
    c.samples = if case.starts_with("reference") { 4 } else { 3 };
    c.uniform_samples = 3;
    c.batch_size = 5;
    c.sampler_block = 2;
    c.actor_lr = 0.05;
    c.critic_lr = 0.05;
    c.value_lr = 0.05;
    c.polyak = 0.3;
    match case {
        "hopper" | "reference" => {
            c.actor_grad_clip = Some(0.04);
            c.critic_grad_clip = Some(1.0);
            c.value_grad_clip = Some(0.2);
        }
        "walker2d" => c.target = TargetDistribution::Boltzmann { temperature: 0.2 },
        "iqn" => {
            c.actor = ActorKind::Iqn;
            c.iqn_hidden = 5;
            c.weight_normalization = WeightNormalization::State;
            c.target = TargetDistribution::ExpClipped { clip: 1.05 };
        }
        "top" => {
            c.keep_top_fraction = Some(0.34);
            c.weight_normalization = WeightNormalization::State;
            c.target = TargetDistribution::Boltzmann { temperature: 0.1 };
        }
        "reference_linear" => c.target = TargetDistribution::Linear,
        "uniform" => c.target = TargetDistribution::Uniform,
        "cold" => c.target = TargetDistribution::Boltzmann { temperature: 1e-4 },
        _ => {}
    }
    c
}

/// 32 transitions with a few terminal ones.
fn replay() -> ReplayBuffer {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut replay = ReplayBuffer::new(64, OBS, ACT).unwrap();
    let mut v = |n: usize, lo: f32, hi: f32| (0..n).map(|_| rng.random_range(lo..hi)).collect::<Vec<f32>>();
    for i in 0..32 {
        let (obs, action, next_obs) = (v(OBS, -1.5, 1.5), v(ACT, -0.95, 0.95), v(OBS, -1.5, 1.5));
        let reward = v(1, -1.0, 2.0)[0];
        replay.push(&obs, &action, reward, &next_obs, i % 7 == 3);
    }
    replay
}

/// Every random number iteration `it` of the update draws, by the streams and in the order that
/// `sampler.rs` and `gac.rs` read them (per state: the value samples' taus, the candidates' taus,
/// their noise, the uniform candidates; then the critics' action noise; and per state enough of
/// the actor's taus for every candidate to be kept).
fn write_draws(w: &mut TensorWriter, cfg: &GacConfig, seed: u64, it: u64, batch: &Batch) {
    let (n, k, u) = (cfg.batch_size, cfg.samples, cfg.uniform_samples);
    let c = k + u;
    let (mut value_taus, mut cand_taus, mut cand_noise, mut uniform, mut actor_taus) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for i in 0..n as u64 {
        let mut rng = stream(seed, Purpose::ValueSamples, it, i);
        value_taus.extend((0..k * ACT).map(|_| rng.random::<f32>()));
        let mut rng = stream(seed, Purpose::CandidateSamples, it, i);
        cand_taus.extend((0..k * ACT).map(|_| rng.random::<f32>()));
        let mut noise = stream(seed, Purpose::CandidateSamples, it, i ^ (1 << 63));
        cand_noise.extend((0..k * ACT).map(|_| {
            (cfg.candidate_noise * normal(&mut noise)).clamp(-cfg.candidate_noise_clip, cfg.candidate_noise_clip) as f32
        }));
        let mut rng = stream(seed, Purpose::UniformCandidates, it, i);
        uniform.extend((0..u * ACT).map(|_| rng.random_range(-1.0f32..=1.0)));
        let mut rng = stream(seed, Purpose::ActorTaus, it, i);
        actor_taus.extend((0..c * ACT).map(|_| rng.random::<f32>()));
    }
    let mut rng = stream(seed, Purpose::CriticNoise, it, 0);
    let e = cfg.critic_action_noise;
    let critic_noise: Vec<f32> = (0..n * ACT).map(|_| rng.random_range(-e..e) as f32).collect();
    let p = format!("batch{}", it + 1);
    w.add(&format!("{p}.obs"), &[n, OBS], &batch.obs)
        .add(&format!("{p}.action"), &[n, ACT], &batch.action)
        .add(&format!("{p}.reward"), &[n], &batch.reward)
        .add(&format!("{p}.next_obs"), &[n, OBS], &batch.next_obs)
        .add(&format!("{p}.terminated"), &[n], &batch.terminated)
        .add(&format!("{p}.value_taus"), &[n, k, ACT], &value_taus)
        .add(&format!("{p}.candidate_taus"), &[n, k, ACT], &cand_taus)
        .add(&format!("{p}.candidate_noise"), &[n, k, ACT], &cand_noise)
        .add(&format!("{p}.uniform_candidates"), &[n, u, ACT], &uniform)
        .add(&format!("{p}.critic_noise"), &[n, ACT], &critic_noise)
        .add(&format!("{p}.actor_taus"), &[n, c, ACT], &actor_taus);
}

#[test]
#[ignore = "writes the fixtures' inputs; run it, then benches/reference/make_gac_fixture.py"]
fn write_gac_inputs() {
    for (case, seed) in CASES {
        let cfg = config(case);
        let agent = Gac::new(OBS, ACT, &cfg, seed, 1);
        let replay = replay();
        let mut w = TensorWriter::new();
        w.add_module("init.actor", &agent.actor)
            .add_module("init.q1", &agent.q1)
            .add_module("init.q2", &agent.q2)
            .add_module("init.value", &agent.value);
        for it in 0..ITERATIONS {
            let mut batch = Batch::default();
            replay.sample(&mut stream(seed, Purpose::Replay, it, 0), cfg.batch_size, &mut batch);
            write_draws(&mut w, &cfg, seed, it, &batch);
        }
        w.meta("obs_dim", &OBS.to_string()).meta("act_dim", &ACT.to_string());
        w.meta("case", case).meta("seed", &seed.to_string());
        w.meta("config", &toml::to_string(&cfg).unwrap());
        let path = fixture_path(case, "inputs");
        w.write(&path).unwrap();
        println!("wrote {}", path.display());
    }
}

fn close(what: &str, got: f64, want: f64) {
    assert!((got - want).abs() <= 2e-6 + 2e-5 * want.abs(), "{what}: gac {got}, PyTorch {want}");
}

/// Which elements of `param` of `net` had a gradient within 10 eps of zero at one of the first
/// `k` steps, by the fixture's Adam moments (exp_avg_k = 0.9 exp_avg_{k-1} + 0.1 g_k). There Adam's
/// step, lr g / (|g| + eps) on the first, turns the last bits of a gradient that cancels to ~1e-8
/// into a move of up to lr, so two implementations part by more than rounding; the test compares
/// those elements to within lr k (their sign is all a step of them can tell). An iteration
/// before the optimiser's first step (all second moments 0) moved nothing and flags nothing.
fn near_zero_gradient(f: &TensorFile, net: &str, param: &str, k: u64, len: usize) -> Vec<bool> {
    let mut near = vec![false; len];
    let mut before = vec![0.0f64; len];
    for j in 1..=k {
        let name = format!("after{j}.opt.{net}_opt.{param}.exp_avg");
        let m = f.get::<f32>(&name, None).unwrap_or_else(|e| panic!("{name}: {e}"));
        let second = f.get::<f32>(&format!("{name}_sq"), None).unwrap();
        if second.iter().all(|&v| v == 0.0) {
            continue; // the optimiser has not stepped yet (no candidate kept): nothing moved
        }
        for (i, &m) in m.iter().enumerate() {
            let g = (f64::from(m) - 0.9 * before[i]) / 0.1;
            near[i] |= g.abs() < 10.0 * 1e-8;
            before[i] = f64::from(m);
        }
    }
    near
}

/// Every parameter of `net` (`name`, `target.<name>` for a target network) against the fixture
/// after iteration `k` (0: the starting networks); returns (tensors, elements compared loosely).
fn assert_params(f: &TensorFile, name: &str, k: u64, lr: f64, net: &dyn Module<f32>) -> (usize, usize) {
    let prefix = if k == 0 { format!("init.{name}") } else { format!("after{k}.{name}") };
    let (mut tensors, mut loose) = (0, 0);
    net.visit_params(&mut |p| {
        let key = format!("{prefix}.{}", p.name);
        let want = f.get::<f32>(&key, Some(&p.shape)).unwrap_or_else(|e| panic!("{key}: {e}"));
        let near = if k == 0 {
            vec![false; want.len()]
        } else {
            near_zero_gradient(f, name.trim_start_matches("target."), &p.name, k, want.len())
        };
        for (i, (&got, &w)) in p.value.iter().zip(&want).enumerate() {
            let (got, w) = (f64::from(got), f64::from(w));
            if near[i] {
                assert!((got - w).abs() <= lr * k as f64, "{key}[{i}] (a near-zero gradient): gac {got}, PyTorch {w}");
                loose += 1;
            } else {
                close(&format!("{key}[{i}]"), got, w);
            }
        }
        tensors += 1;
    });
    (tensors, loose)
}

fn two_iterations_match_pytorch(case: &str, seed: u64, threads: usize) {
    let path = fixture_path(case, "update");
    let f = TensorFile::open(&path)
        .unwrap_or_else(|e| panic!("{e}: run write_gac_inputs, then benches/reference/make_gac_fixture.py"));
    let cfg = config(case);
    assert_eq!(f.meta("config"), Some(toml::to_string(&cfg).unwrap().as_str()), "the fixture's config is this test's");
    assert_eq!(f.meta("seed"), Some(seed.to_string().as_str()));
    let mut agent = Gac::new(OBS, ACT, &cfg, seed, threads);
    // The starting networks are gac's own initialisation: the fixture's copy must be the same.
    let nets = |a: &Gac| -> Vec<(&'static str, Box<dyn Module<f32>>)> {
        vec![
            ("actor", Box::new(a.actor.clone())),
            ("q1", Box::new(a.q1.clone())),
            ("q2", Box::new(a.q2.clone())),
            ("value", Box::new(a.value.clone())),
            ("target.actor", Box::new(a.actor_target.clone())),
            ("target.q1", Box::new(a.q1_target.clone())),
            ("target.q2", Box::new(a.q2_target.clone())),
            ("target.value", Box::new(a.value_target.clone())),
        ]
    };
    for (name, net) in nets(&agent).iter().take(4) {
        assert_params(&f, name, 0, 0.0, net.as_ref());
    }
    let replay = replay();
    for k in 1..=ITERATIONS {
        let stats = agent.update(&replay);
        let (mut compared, mut loose, mut elements) = (0, 0, 0);
        for (name, net) in nets(&agent) {
            let lr = if name.ends_with("actor") { cfg.actor_lr } else { cfg.critic_lr.max(cfg.value_lr) };
            let (tensors, near_zero) = assert_params(&f, name, k, lr, net.as_ref());
            compared += tensors;
            loose += near_zero;
            net.visit_params(&mut |p| elements += p.value.len());
        }
        let actor_tensors = if cfg.actor == ActorKind::Iqn { 8 } else { 14 };
        assert_eq!(compared, 2 * (actor_tensors + 3 * 6), "every parameter of the eight networks");
        assert!(loose * 10 <= elements, "{loose} of {elements} elements had near-zero gradients: change the data");
        // Adam's moments (exp_avg is 0.1 g after one step): the gradients' sizes.
        let moments = assert_moments(&f, k, &agent, "gac", "gac.", 1e-9);
        assert_eq!(moments, 2 * (actor_tensors + 3 * 6), "both moments of every trained parameter");
        for stat in ["critic_loss", "value_loss", "kept_fraction", "actor_loss"] {
            let got = stats.get(stat).unwrap();
            let name = format!("after{k}.{stat}");
            if f.shape(&name).is_none() {
                // Nothing kept: the fixture has no actor loss, gac's is NaN, and no step was taken.
                assert!(stat == "actor_loss" && got.is_nan(), "iteration {k}: {stat}: gac {got}, none in the fixture");
            } else {
                close(&format!("iteration {k}: {stat}"), got, f64::from(f.get::<f32>(&name, Some(&[1])).unwrap()[0]));
            }
        }
    }
}

/// One test per case, so that a failure names its case.
macro_rules! cases {
    ($($test:ident: $index:expr),* $(,)?) => {$(
        #[test]
        fn $test() {
            two_iterations_match_pytorch(CASES[$index].0, CASES[$index].1, 1);
        }
    )*};
}

cases! {
    two_hopper_fast_iterations_match_pytorch: 0,
    two_walker2d_fast_iterations_match_pytorch: 1,
    two_halfcheetah_fast_iterations_match_pytorch: 2,
    two_reference_iterations_match_pytorch: 3,
    two_iqn_iterations_match_pytorch: 4,
    two_top_fraction_iterations_match_pytorch: 5,
    two_reference_linear_iterations_match_pytorch: 6,
    two_empty_keep_set_iterations_match_pytorch: 7,
    two_uniform_iterations_match_pytorch: 8,
    two_cold_boltzmann_iterations_match_pytorch: 9,
}

/// The update's answer does not depend on the thread count (the sampler's blocks and the
/// products' row splits are fixed): the Hopper case on two threads against the same fixture.
#[test]
fn two_hopper_fast_iterations_on_two_threads_match_pytorch() {
    two_iterations_match_pytorch(CASES[0].0, CASES[0].1, 2);
}
