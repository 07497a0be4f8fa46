//! GAC end to end on problems with a known answer, and its exactness properties: thread-count
//! equality, bit-identical resume, the whole actor loss against finite differences.

use gac_core::actor::AiqnActor;
use gac_core::agent::Agent;
use gac_core::config::{GacConfig, TargetDistribution, WeightNormalization};
use gac_core::gac::Gac;
use gac_core::replay::ReplayBuffer;
use gac_core::target::{candidate_weights, quantile_huber_loss};
use gac_nn::gradcheck::{check, test_values};
use gac_nn::io::{TensorFile, TensorWriter};
use gac_nn::param::Module;
use rand::{RngExt, SeedableRng};

mod learning;

/// Proposition 1: started at the local mode, GAC moves its mass to the global mode (TD3's side
/// of the proposition, that it stays, is in tests/td3.rs).
#[test]
fn proposition_1_gac_finds_the_global_mode_in_5_of_5_seeds() {
    learning::proposition_1_gac_finds_the_global_mode_in_5_of_5_seeds();
}

/// AIQN represents the correlated bandit's two diagonal clusters; IQN cannot.
#[test]
fn correlated_bandit_aiqn_captures_the_correlation_iqn_cannot() {
    learning::correlated_bandit_aiqn_captures_the_correlation_iqn_cannot();
}

fn small_config() -> GacConfig {
    GacConfig {
        actor_hidden: 24,
        cosine_features: 8,
        critic_hidden: vec![32, 32],
        samples: 8,
        uniform_samples: 8,
        batch_size: 40,
        sampler_block: 8,
        gamma: 0.9,
        ..GacConfig::default()
    }
}

fn random_replay(obs: usize, act: usize, seed: u64) -> ReplayBuffer {
    let mut replay = ReplayBuffer::new(500, obs, act).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..300 {
        let s: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..act).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s2: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        replay.push(&s, &a, rng.random_range(-1.0..1.0), &s2, rng.random::<f64>() < 0.1);
    }
    replay
}

fn all_values(agent: &Gac) -> Vec<f32> {
    let mut v = agent.actor.flat_values();
    for net in [&agent.q1, &agent.q2, &agent.value, &agent.q1_target, &agent.q2_target, &agent.value_target] {
        v.extend(net.flat_values());
    }
    v.extend(agent.actor_target.flat_values());
    v
}

#[test]
fn keep_top_fraction_keeps_a_fixed_share_of_each_states_candidates() {
    let replay = random_replay(5, 3, 2);
    for (fraction, want) in [(0.5, 0.5), (0.25, 0.25), (1.0, 1.0), (0.0, 0.0)] {
        let cfg = GacConfig { keep_top_fraction: Some(fraction), ..small_config() };
        let mut agent = Gac::new(5, 3, &cfg, 3, 1);
        // A high delayed value leaves no candidate with positive advantage: the paper's rule
        // would keep none, the fixed share keeps round(f * 16) per state regardless.
        agent.value_target.layers.last_mut().unwrap().bias.value[0] = 50.0;
        for _ in 0..2 {
            let kept = agent.update(&replay).get("kept_fraction").unwrap();
            assert_eq!(kept, want, "fraction {fraction}");
        }
    }
    let mut paper = Gac::new(5, 3, &small_config(), 3, 1);
    paper.value_target.layers.last_mut().unwrap().bias.value[0] = 50.0;
    assert_eq!(paper.update(&replay).get("kept_fraction").unwrap(), 0.0);
}

#[test]
fn one_and_two_threads_give_identical_numbers() {
    // Force even small products onto both threads, so that the kernels' splitting is exercised.
    gac_nn::kernel::set_parallel_threshold(0);
    let replay = random_replay(5, 3, 1);
    let mut results = Vec::new();
    for threads in [1, 2] {
        gac_nn::par::set_threads(threads);
        let mut agent = Gac::new(5, 3, &small_config(), 7, threads);
        // A low delayed value keeps every candidate at first, so the actor step runs.
        agent.value_target.layers.last_mut().unwrap().bias.value[0] = -3.0;
        let mut losses = Vec::new();
        for _ in 0..4 {
            let stats = agent.update(&replay);
            losses.push(stats.values.iter().map(|(n, v)| (*n, v.to_bits())).collect::<Vec<_>>());
            assert!(stats.get("kept_fraction").unwrap() > 0.0);
        }
        results.push((all_values(&agent), losses));
    }
    gac_nn::kernel::set_parallel_threshold(gac_nn::kernel::DEFAULT_PARALLEL_THRESHOLD);
    gac_nn::par::set_threads(0);
    assert_eq!(results[0].1, results[1].1, "losses");
    assert!(results[0].0 == results[1].0, "parameters differ between 1 and 2 threads");
}

#[test]
fn resuming_from_a_checkpoint_continues_bit_identically() {
    let replay = random_replay(4, 2, 2);
    let cfg = small_config();
    let mut straight = Gac::new(4, 2, &cfg, 3, 1);
    for _ in 0..6 {
        straight.update(&replay);
    }
    let mut first = Gac::new(4, 2, &cfg, 3, 1);
    for _ in 0..3 {
        first.update(&replay);
    }
    let path = std::env::temp_dir().join(format!("gac-resume-{}.safetensors", std::process::id()));
    let mut w = TensorWriter::new();
    first.write_checkpoint("agent", &mut w);
    w.write(&path).unwrap();
    let mut resumed = Gac::new(4, 2, &cfg, 3, 1);
    resumed.read_checkpoint("agent", &TensorFile::open(&path).unwrap()).unwrap();
    assert_eq!(resumed.iterations(), 3);
    for _ in 0..3 {
        resumed.update(&replay);
    }
    assert!(all_values(&straight) == all_values(&resumed), "resumed run differs");
    // A checkpoint cut short is an error, not a panic.
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
    let err = TensorFile::open(&path).unwrap_err();
    assert!(err.to_string().contains("truncated or corrupt"), "{err}");
    let _ = std::fs::remove_file(&path);
}

/// Under an empty prefix the checkpoint's names start at the networks, as TD3's and SAC's do
/// (not with a dot), and read back.
#[test]
fn checkpoint_under_an_empty_prefix() {
    let cfg = small_config();
    let mut agent = Gac::new(4, 2, &cfg, 3, 1);
    agent.update(&random_replay(4, 2, 2));
    let mut w = TensorWriter::new();
    agent.write_checkpoint("", &mut w);
    let f = TensorFile::from_bytes("checkpoint".into(), w.to_bytes().unwrap()).unwrap();
    assert!(f.names().all(|n| !n.starts_with('.')), "{:?}", f.names().find(|n| n.starts_with('.')));
    assert!(f.names().any(|n| n.starts_with("actor_opt.")) && f.meta("iteration") == Some("1"));
    let mut resumed = Gac::new(4, 2, &cfg, 3, 1);
    resumed.read_checkpoint("", &f).unwrap();
    assert_eq!(resumed.iterations(), 1);
    assert!(all_values(&agent) == all_values(&resumed));
}

/// The actor loss as a function of the actor's parameters: candidate weights (from fixed
/// advantages) times the Huber quantile loss of the AIQN's teacher-forced predictions.
#[test]
fn whole_actor_loss_gradient_in_f64() {
    let (obs, dims) = (3, 3);
    let states = test_values(3 * obs, 40, -1.0, 1.0);
    let rows = [0usize, 0, 1, 2, 2, 2];
    let targets = test_values(6 * dims, 41, -0.95, 0.95);
    let taus = test_values(6 * dims, 42, 0.0, 1.0);
    let adv = test_values(6, 43, 0.01, 2.0);
    for (target, kappa, normalization) in [
        (TargetDistribution::ExpClipped { clip: 20.0 }, 1.0, WeightNormalization::State),
        (TargetDistribution::ExpClipped { clip: 20.0 }, 1.0, WeightNormalization::None),
        (TargetDistribution::Boltzmann { temperature: 0.7 }, 0.05, WeightNormalization::Batch),
    ] {
        let mut weights = Vec::new();
        let divisor = candidate_weights(target, normalization, false, &adv, &rows, 3, dims, &mut weights);
        let mut actor = AiqnActor::<f64>::new(obs, dims, 6, 5, &mut rand_chacha::ChaCha8Rng::seed_from_u64(9));
        let mut dpred = vec![0.0; 6 * dims];
        actor.zero_grad();
        let pred = actor.train_forward(&states, 3, &rows, &targets, &taus).to_vec();
        quantile_huber_loss(&pred, &targets, &taus, &weights, dims, kappa, divisor, &mut dpred);
        actor.train_backward(&dpred);
        let (x0, grads) = (actor.flat_values(), actor.flat_grads());
        let mut loss = |p: &[f64]| {
            actor.set_flat_values(p);
            let pred = actor.train_forward(&states, 3, &rows, &targets, &taus).to_vec();
            let mut scratch = vec![0.0; 6 * dims];
            quantile_huber_loss(&pred, &targets, &taus, &weights, dims, kappa, divisor, &mut scratch)
        };
        check(&format!("actor loss {target:?} {normalization:?}"), &mut loss, &x0, &grads, 1e-6);
    }
}
