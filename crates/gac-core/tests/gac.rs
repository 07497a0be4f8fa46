//! GAC end to end on problems with a known answer, and its exactness properties: thread-count
//! equality, bit-identical resume, the whole actor loss against finite differences.

use gac_core::actor::{AiqnActor, SampleScratch};
use gac_core::agent::Agent;
use gac_core::config::{ActorKind, GacConfig, TargetDistribution, WeightNormalization};
use gac_core::envs::{Bandit, BanditConfig, CorrelatedBandit, CorrelatedConfig};
use gac_core::gac::{ActorBuffers, Gac};
use gac_core::replay::ReplayBuffer;
use gac_core::sampler::Evaluation;
use gac_core::target::{candidate_weights, quantile_huber_loss};
use gac_nn::gradcheck::{check, test_values};
use gac_nn::io::{TensorFile, TensorWriter};
use gac_nn::param::Module;
use gac_nn::polyak_update;
use rand::{RngExt, SeedableRng};

/// Small networks for one-state bandits: gamma 0 (one-step episodes), a fast delayed actor.
fn bandit_config(actor: ActorKind) -> GacConfig {
    GacConfig {
        actor,
        actor_hidden: 32,
        iqn_hidden: 32,
        cosine_features: 16,
        critic_hidden: vec![64, 64],
        samples: 16,
        uniform_samples: 16,
        batch_size: 32,
        actor_lr: 1e-3,
        gamma: 0.0,
        exploration_noise: 0.02,
        polyak: 0.05,
        ..GacConfig::default()
    }
}

/// Trains on a one-state, one-step bandit: `warmup` uniform actions, then `iters` steps of
/// acting (with the agent's exploration) and one update each.
fn train_bandit(
    agent: &mut dyn Agent,
    reward: &dyn Fn(&[f32]) -> f64,
    dims: usize,
    seed: u64,
    warmup: usize,
    iters: usize,
) {
    let mut replay = ReplayBuffer::new(10_000, 1, dims).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xBAD);
    for _ in 0..warmup {
        let a: Vec<f32> = (0..dims).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        replay.push(&[1.0], &a, reward(&a) as f32, &[1.0], true);
    }
    let mut a = vec![0.0f32; dims];
    for step in 0..iters {
        agent.explore(&[1.0], step as u64, &mut a);
        replay.push(&[1.0], &a, reward(&a) as f32, &[1.0], true);
        agent.update(&replay);
    }
}

fn policy_samples(agent: &mut dyn Agent, n: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; n * agent.act_dim()];
    agent.predict(&vec![1.0f32; n], n, false, &mut out);
    out
}

/// Proposition 1: started at the local mode, GAC moves its mass to the global mode (TD3's side
/// of the proposition, that it stays, is in tests/td3.rs).
#[test]
fn proposition_1_gac_finds_the_global_mode_in_5_of_5_seeds() {
    for mirrored in [false, true] {
        let cfg = if mirrored { BanditConfig::mirrored() } else { BanditConfig::default() };
        let bandit = Bandit::new(cfg).unwrap();
        let (g0, g1) = bandit.global_interval();
        for seed in 0..5 {
            let mut agent = Gac::new(1, 1, &bandit_config(ActorKind::Aiqn), seed, 1);
            agent.init_actor_at(&[bandit.local_mode() as f32]);
            let start = policy_samples(&mut agent, 500);
            assert!(start.iter().all(|&a| (a as f64 - bandit.local_mode()).abs() < 1e-3), "starts at the local mode");
            train_bandit(&mut agent, &|a| bandit.reward(a[0] as f64), 1, seed, 500, 600);
            let samples = policy_samples(&mut agent, 1000);
            let global = samples.iter().filter(|&&a| (g0..=g1).contains(&(a as f64))).count() as f64 / 1000.0;
            assert!(global >= 0.8, "mirrored={mirrored} seed {seed}: {global:.2} of the mass on the global mode");
        }
    }
}

/// The correlated bandit's good actions are two clusters on the diagonal. With the exact
/// advantage (reward minus a fixed value) the GAC actor step's target is uniform over the two
/// discs (only uniform candidates are scored, so the target does not follow the actor); the
/// AIQN actor represents it, the IQN actor (independent taus, a product of marginals)
/// cannot and puts about half its mass on the off-diagonal.
#[test]
fn correlated_bandit_aiqn_captures_the_correlation_iqn_cannot() {
    let env = CorrelatedBandit::new(CorrelatedConfig::default()).unwrap();
    let mut fractions = Vec::new();
    for kind in [ActorKind::Aiqn, ActorKind::Iqn] {
        let mut cfg = bandit_config(kind);
        cfg.actor_hidden = 64;
        cfg.iqn_hidden = 64;
        cfg.samples = 16;
        cfg.uniform_samples = 64;
        cfg.target = TargetDistribution::Uniform;
        cfg.huber_kappa = 0.01;
        let mut agent = Gac::new(1, 2, &cfg, 3, 1);
        let (n, c) = (cfg.batch_size, cfg.samples + cfg.uniform_samples);
        let states = vec![1.0f32; n];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut scratch = SampleScratch::default();
        let mut ab = ActorBuffers::default();
        let mut eval = Evaluation {
            value_target: vec![0.0; n],
            state_value: vec![0.5; n],
            candidates: vec![0.0; n * c * 2],
            candidate_q: vec![0.0; n * c],
        };
        for _ in 0..1500 {
            let taus: Vec<f32> = (0..n * cfg.samples * 2).map(|_| rng.random()).collect();
            let mut delayed = vec![0.0f32; n * cfg.samples * 2];
            agent.actor_target.sample(&mut scratch, &states, n, cfg.samples, &taus, &mut delayed);
            for i in 0..n {
                for j in 0..c {
                    let a = if j < cfg.samples {
                        [delayed[(i * cfg.samples + j) * 2], delayed[(i * cfg.samples + j) * 2 + 1]]
                    } else {
                        [rng.random_range(-1.0f32..1.0), rng.random_range(-1.0f32..1.0)]
                    };
                    eval.candidates[(i * c + j) * 2..(i * c + j) * 2 + 2].copy_from_slice(&a);
                    // Only the uniform candidates may be kept, so that the target does not depend
                    // on where the actor already is: uniform over the two discs.
                    eval.candidate_q[i * c + j] =
                        if j < cfg.samples { -1.0 } else { env.reward(&[a[0] as f64, a[1] as f64]) as f32 };
                }
            }
            agent.actor_step(&states, n, &eval, &mut ab);
            polyak_update(&mut agent.actor_target, &agent.actor, cfg.polyak);
        }
        let samples = policy_samples(&mut agent, 2000);
        let good =
            samples.chunks(2).filter(|a| env.in_good_cluster(&[a[0] as f64, a[1] as f64], 0.3)).count() as f64 / 2000.0;
        let off = samples.chunks(2).filter(|a| a[0] * a[1] < -0.09).count() as f64 / 2000.0;
        let both = [(1.0, 1.0), (-1.0, -1.0)]
            .map(|(x, y)| samples.chunks(2).filter(|a| a[0] * x > 0.3 && a[1] * y > 0.3).count());
        fractions.push((kind, good, off, both));
    }
    println!("(kind, good-cluster fraction, off-diagonal fraction, [++, --] counts): {fractions:?}");
    let (_, aiqn_good, aiqn_off, aiqn_both) = fractions[0];
    let (_, iqn_good, iqn_off, _) = fractions[1];
    assert!(aiqn_good >= 0.8, "AIQN in the good clusters: {fractions:?}");
    assert!(aiqn_both.iter().all(|&c| c >= 400), "AIQN keeps both clusters (of 2000 samples): {fractions:?}");
    assert!(aiqn_off <= 0.1, "AIQN off-diagonal mass: {fractions:?}");
    assert!(iqn_off >= 0.3 && iqn_good <= 0.7, "IQN spreads over the off-diagonal: {fractions:?}");
    assert!(aiqn_good - iqn_good >= 0.25, "{fractions:?}");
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
fn one_and_two_threads_give_identical_numbers() {
    // Force even small products onto both threads, so that the kernels' splitting is exercised.
    gac_nn::kernel::set_parallel_threshold(0);
    let replay = random_replay(5, 3, 1);
    let mut results = Vec::new();
    for threads in [1, 2] {
        gac_nn::kernel::set_threads(threads);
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
    gac_nn::kernel::set_threads(0);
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
    for (target, kappa) in [
        (TargetDistribution::ExpClipped { clip: 20.0 }, 1.0),
        (TargetDistribution::Boltzmann { temperature: 0.7 }, 0.05),
    ] {
        let mut weights = Vec::new();
        candidate_weights(target, WeightNormalization::PerState, false, &adv, &rows, 3, &mut weights);
        let mut actor = AiqnActor::<f64>::new(obs, dims, 6, 5, &mut rand_chacha::ChaCha8Rng::seed_from_u64(9));
        let mut dpred = vec![0.0; 6 * dims];
        actor.zero_grad();
        let pred = actor.train_forward(&states, 3, &rows, &targets, &taus).to_vec();
        quantile_huber_loss(&pred, &targets, &taus, &weights, dims, kappa, 3.0, &mut dpred);
        actor.train_backward(&dpred);
        let (x0, grads) = (actor.flat_values(), actor.flat_grads());
        let mut loss = |p: &[f64]| {
            actor.set_flat_values(p);
            let pred = actor.train_forward(&states, 3, &rows, &targets, &taus).to_vec();
            let mut scratch = vec![0.0; 6 * dims];
            quantile_huber_loss(&pred, &targets, &taus, &weights, dims, kappa, 3.0, &mut scratch)
        };
        check(&format!("actor loss {target:?}"), &mut loss, &x0, &grads, 1e-6);
    }
}
