//! The learning scenarios with a known answer, shared by the f32 test binaries (`gac.rs`,
//! `gac_pendulum.rs`) and the bf16 one (`bf16.rs`), so that both precisions are held to exactly
//! the same assertions. Each binary sets the products' precision before calling them.

#![allow(dead_code)]

use std::ops::ControlFlow;
use std::time::Instant;

use gac_core::actor::SampleScratch;
use gac_core::agent::Agent;
use gac_core::config::{ActorKind, GacConfig, Precision, TargetDistribution, TrainConfig};
use gac_core::envs::{self, Bandit, BanditConfig, CorrelatedBandit, CorrelatedConfig};
use gac_core::gac::{ActorBuffers, Gac};
use gac_core::replay::ReplayBuffer;
use gac_core::sampler::Evaluation;
use gac_core::trainer::{Event, Trainer};
use gac_nn::polyak_update;
use rand::{RngExt, SeedableRng};

/// Small networks for one-state bandits: gamma 0 (one-step episodes), a fast delayed actor.
pub fn bandit_config(actor: ActorKind) -> GacConfig {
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
pub fn train_bandit(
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

pub fn policy_samples(agent: &mut dyn Agent, n: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; n * agent.act_dim()];
    agent.predict(&vec![1.0f32; n], n, false, &mut out);
    out
}

/// Proposition 1: started at the local mode, GAC moves its mass to the global mode (TD3's side
/// of the proposition, that it stays, is in tests/td3.rs).
pub fn proposition_1_gac_finds_the_global_mode_in_5_of_5_seeds() {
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
pub fn correlated_bandit_aiqn_captures_the_correlation_iqn_cannot() {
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

/// Pendulum-sized networks: the `fast` preset's structure, smaller.
fn pendulum_config() -> GacConfig {
    GacConfig {
        actor_hidden: 64,
        cosine_features: 16,
        critic_hidden: vec![64, 64],
        samples: 8,
        uniform_samples: 8,
        batch_size: 128,
        actor_lr: 1e-3,
        polyak: 0.01,
        ..GacConfig::default()
    }
}

/// GAC reaches -300 on Pendulum-v1 within 20k steps, seeds 1 and 2, with the products at
/// `precision` (which the trainer applies).
pub fn gac_learns_pendulum(precision: Precision) {
    gac_nn::par::set_threads(1);
    let budget = 20_000;
    for seed in [1, 2] {
        let train = TrainConfig {
            seed,
            warmup_steps: 1_000,
            replay_capacity: 50_000,
            eval_every: 2_000,
            eval_episodes: 10,
            precision,
            ..TrainConfig::default()
        };
        let env = envs::make("Pendulum-v1").unwrap();
        let agent = Gac::new(env.observation_space().dim(), env.action_space().dim(), &pendulum_config(), seed, 1);
        let mut trainer = Trainer::new(agent, env, envs::make("Pendulum-v1").unwrap(), train).unwrap();
        let start = Instant::now();
        let mut evals = Vec::new();
        trainer
            .run(budget, &mut |ev| match ev {
                Event::Eval { step, result } => {
                    evals.push((*step, result.mean_return));
                    eprintln!("step {step}: {:.1} ({:.1?})", result.mean_return, start.elapsed());
                    if result.mean_return >= -300.0 {
                        ControlFlow::Break(())
                    } else {
                        ControlFlow::Continue(())
                    }
                }
                _ => ControlFlow::Continue(()),
            })
            .unwrap();
        let (step, last) = *evals.last().expect("at least one evaluation");
        eprintln!("seed {seed}: {last:.1} at step {step} in {:.1?}; evaluations {evals:?}", start.elapsed());
        assert!(last >= -300.0, "seed {seed}: GAC did not reach -300 on Pendulum within {budget} steps: {evals:?}");
        assert_eq!(trainer.agent.name(), "gac");
    }
}
