//! TD3 learns Pendulum, and (Proposition 1 for a deterministic policy) stays at the bandit's
//! local mode when it starts there with exploration noise small against the hump width.
//!
//! Run in release mode: `cargo test --release -p gac-core --test td3`.

use std::ops::ControlFlow;
use std::time::Instant;

use gac_core::agent::Agent;
use gac_core::config::{Td3Config, TrainConfig};
use gac_core::envs::{self, Bandit, BanditConfig};
use gac_core::td3::Td3;
use gac_core::trainer::{Event, Trainer};

fn pendulum_td3(seed: u64) -> Trainer<Td3> {
    let cfg = Td3Config {
        actor_hidden: vec![64, 64],
        critic_hidden: vec![64, 64],
        batch_size: 128,
        actor_lr: 1e-3,
        critic_lr: 1e-3,
        ..Td3Config::default()
    };
    let train = TrainConfig {
        seed,
        warmup_steps: 1_000,
        replay_capacity: 50_000,
        eval_every: 2_000,
        eval_episodes: 10,
        ..TrainConfig::default()
    };
    let env = envs::make("Pendulum-v1").unwrap();
    let agent = Td3::new(env.observation_space().dim(), env.action_space().dim(), &cfg, seed);
    Trainer::new(agent, env, envs::make("Pendulum-v1").unwrap(), train).unwrap()
}

/// [64, 64] networks at lr 1e-3 pass -300 at 6-10k steps on seeds 0-2 (about 0.2 ms per update
/// here, so a few seconds); [256, 256] at batch 256 learns no faster per step at ~6 ms per update.
/// Evaluation every 2000 steps stops the run at the first mean of -300 or better.
#[test]
fn td3_learns_pendulum() {
    gac_nn::par::set_threads(1);
    let budget = 20_000;
    for seed in [1, 2] {
        let mut trainer = pendulum_td3(seed);
        let start = Instant::now();
        let mut evals = Vec::new();
        trainer
            .run(budget, &mut |ev| match ev {
                Event::Eval { step, result } => {
                    evals.push((*step, result.mean_return));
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
        assert!(last >= -300.0, "seed {seed}: TD3 did not reach -300 on Pendulum within {budget} steps: {evals:?}");
    }
}

fn bandit_td3(start_action: f32, seed: u64) -> Trainer<Td3> {
    let cfg = Td3Config {
        actor_hidden: vec![32, 32],
        critic_hidden: vec![64, 64],
        batch_size: 64,
        // One-step episodes all terminate, so the target is the reward whatever gamma is.
        gamma: 0.0,
        // Adam moves every parameter by about `lr` per step whatever the gradient's size, so at
        // 1e-3 the policy's action moves ~0.02 per update, as much as its exploration noise: in
        // the first ~200 updates it follows the *untrained* critic's random slope out of the
        // local hump (4 of 8 seeds ended at the global mode). At 1e-4 (the reference's actor
        // rate) the critic fits the explored neighbourhood before the actor has moved, which is
        // Proposition 1's premise of a policy following the true local gradient.
        actor_lr: 1e-4,
        critic_lr: 1e-3,
        exploration_noise: 0.02,
        // Smoothing noise is about target actions at s', which terminal transitions never use.
        ..Td3Config::default()
    };
    let train = TrainConfig {
        seed,
        // No uniform warm-up: the critic sees only what the policy's own noise explores, which
        // is Proposition 1's setting (a local method started in the local basin).
        warmup_steps: 0,
        replay_capacity: 10_000,
        eval_every: 0,
        ..TrainConfig::default()
    };
    let env = envs::make("Bandit-v0").unwrap();
    let mut agent = Td3::new(1, 1, &cfg, seed);
    agent.init_actor_bias_to(&[start_action]);
    Trainer::new(agent, env, envs::make("Bandit-v0").unwrap(), train).unwrap()
}

fn deterministic_action(t: &mut Trainer<Td3>) -> f32 {
    let mut a = [0.0f32];
    t.agent.predict(&[1.0], 1, true, &mut a);
    a[0]
}

#[test]
fn td3_stays_at_the_bandit_local_mode() {
    gac_nn::par::set_threads(1);
    let bandit = Bandit::new(BanditConfig::default()).unwrap();
    let (lo, hi) = bandit.local_interval();
    let (glo, ghi) = bandit.global_interval();
    for seed in 0..4 {
        let mut t = bandit_td3(bandit.local_mode() as f32, seed);
        assert_eq!(deterministic_action(&mut t), 0.0);
        t.run(3_000, &mut |_| ControlFlow::Continue(())).unwrap();
        let a = f64::from(deterministic_action(&mut t));
        let eval = t.evaluate(1).unwrap();
        eprintln!("seed {seed}: action {a:.4}, return {:.4}", eval.mean_return);
        assert!(lo < a && a < hi, "seed {seed}: TD3 left the local interval ({lo}, {hi}): action {a}");
        assert!(!(glo..=ghi).contains(&a));
        assert!(eval.mean_return <= bandit.config().eps + 1e-9, "return {} above the local hump", eval.mean_return);
    }
}

/// Guards against a vacuous pass (an actor that never moves also "stays"): started off-centre in
/// the local hump, on the side facing the global one, TD3 climbs to the local peak rather than
/// over the valley.
#[test]
fn td3_climbs_to_the_local_peak_not_over_the_valley() {
    gac_nn::par::set_threads(1);
    let start = 0.12f32;
    for seed in 0..2 {
        let mut t = bandit_td3(start, seed);
        t.run(3_000, &mut |_| ControlFlow::Continue(())).unwrap();
        let a = deterministic_action(&mut t);
        eprintln!("seed {seed}: started at {start}, ended at {a:.4}");
        assert!(a.abs() < 0.05, "seed {seed}: expected the local peak 0, got {a}");
        assert_eq!(t.agent.iterations(), 3_000);
    }
}
