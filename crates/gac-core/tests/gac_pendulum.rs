//! GAC learns Pendulum-v1 (gymnasium's dynamics, reward and 200-step limit).

use std::ops::ControlFlow;
use std::time::Instant;

use gac_core::agent::Agent;
use gac_core::config::{GacConfig, TrainConfig};
use gac_core::envs;
use gac_core::gac::Gac;
use gac_core::trainer::{Event, Trainer};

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

#[test]
fn gac_learns_pendulum() {
    gac_nn::kernel::set_threads(1);
    let budget = 20_000;
    for seed in [1, 2] {
        let train = TrainConfig {
            seed,
            warmup_steps: 1_000,
            replay_capacity: 50_000,
            eval_every: 2_000,
            eval_episodes: 10,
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
