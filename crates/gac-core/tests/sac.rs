//! SAC: the squashed Gaussian's log-probability (stable form, closed form, normalisation), the
//! whole actor loss against finite differences in f64, Pendulum within TD3's budget, and its
//! exactness (bit-identical resume, 1 and 2 product threads alike).
//!
//! Run in release mode: `cargo test --release -p gac-core --test sac`.

use std::ops::ControlFlow;

use gac_core::agent::Agent;
use gac_core::config::{SacConfig, TrainConfig};
use gac_core::envs;
use gac_core::replay::ReplayBuffer;
use gac_core::sac::{actor_loss_backward, log1m_tanh_sq, squashed_sample, ActorLossBuffers, Sac};
use gac_core::trainer::{Event, Trainer};
use gac_nn::gradcheck::{check, test_values};
use gac_nn::io::{TensorFile, TensorWriter};
use gac_nn::param::Module;
use gac_nn::{Activation, Mlp};
use rand::{RngExt, SeedableRng};

#[test]
fn log1m_tanh_sq_is_exact_and_stable() {
    for u in [-3.0f64, -0.7, 0.0, 0.2, 1.5, 4.0] {
        let direct = (1.0 - u.tanh().powi(2)).ln();
        assert!((log1m_tanh_sq(u) - direct).abs() < 1e-12, "u = {u}");
        // d/du log(1 - tanh^2 u) = -2 tanh u
        let h = 1e-6;
        let fd = (log1m_tanh_sq(u + h) - log1m_tanh_sq(u - h)) / (2.0 * h);
        assert!((fd + 2.0 * u.tanh()).abs() < 1e-8, "u = {u}: {fd}");
    }
    // Where tanh rounds to +-1 the direct form is -inf; the exact one is ln 4 - 2|u| - ...
    for u in [30.0f64, -30.0, 400.0] {
        assert!((1.0 - u.tanh().powi(2)).ln().is_infinite());
        let v = log1m_tanh_sq(u);
        assert!(v.is_finite() && (v - (4f64.ln() - 2.0 * u.abs())).abs() < 1e-9, "u = {u}: {v}");
    }
}

/// The log-density of a = tanh(u), u ~ N(m, s^2), is log N(u; m, s) - log(1 - a^2); in one
/// dimension it integrates to one over (-1, 1).
#[test]
fn squashed_log_prob_is_the_change_of_variables() {
    let (m, log_std) = (0.4f64, -0.3f64);
    let s = log_std.exp();
    for eps in [-1.7, -0.2, 0.0, 0.9, 2.5] {
        let mut a = [0.0];
        let lp = squashed_sample(&[m, log_std], &[eps], &mut a);
        let u = m + s * eps;
        assert!((a[0] - u.tanh()).abs() < 1e-15);
        let gauss = -0.5 * ((u - m) / s).powi(2) - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        assert!((lp - (gauss - (1.0 - a[0] * a[0]).ln())).abs() < 1e-10, "eps {eps}");
    }
    // Midpoint rule over a = tanh(u) on a fine grid: the density integrates to 1.
    let k = 200_000;
    let mut total = 0.0;
    for i in 0..k {
        let a = -1.0 + (i as f64 + 0.5) * 2.0 / k as f64;
        let eps = (a.atanh() - m) / s;
        let lp = squashed_sample(&[m, log_std], &[eps], &mut [0.0]);
        total += lp.exp() * 2.0 / k as f64;
    }
    assert!((total - 1.0).abs() < 1e-4, "integral {total}");
    // Log-stds outside SB3's [-20, 2] are clamped.
    let (mut a1, mut a2) = ([0.0], [0.0]);
    assert_eq!(squashed_sample(&[0.1, 5.0], &[0.3], &mut a1), squashed_sample(&[0.1, 2.0], &[0.3], &mut a2));
    assert_eq!(a1, a2);
}

/// The actor loss as a function of the actor's parameters, through fixed critics, against
/// finite differences, and each piece of the loss alone (alpha = 0: only the critics).
#[test]
fn actor_loss_gradient_in_f64() {
    let (obs, dims, n) = (3, 2, 5);
    let states = test_values(n * obs, 11, -1.0, 1.0);
    let eps = test_values(n * dims, 12, -1.5, 1.5);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let mut actor = Mlp::<f64>::new("actor", &[obs, 8, 2 * dims], Activation::Relu, Activation::Identity, &mut rng);
    // Keep the log-stds inside the clamp so that every parameter has a gradient to check.
    actor.layers.last_mut().unwrap().bias.value[dims..].iter_mut().for_each(|b| *b = -0.5);
    let mut q1 = Mlp::<f64>::new("q1", &[obs + dims, 8, 1], Activation::Relu, Activation::Identity, &mut rng);
    let mut q2 = Mlp::<f64>::new("q2", &[obs + dims, 8, 1], Activation::Relu, Activation::Identity, &mut rng);
    for alpha in [0.3, 0.0] {
        let mut b = ActorLossBuffers::default();
        actor.zero_grad();
        actor_loss_backward(&mut actor, [&mut q1, &mut q2], &states, n, obs, dims, &eps, alpha, &mut b);
        let (x0, grads) = (actor.flat_values(), actor.flat_grads());
        let mut loss = |p: &[f64]| {
            actor.set_flat_values(p);
            let mut b = ActorLossBuffers::default();
            actor_loss_backward(&mut actor, [&mut q1, &mut q2], &states, n, obs, dims, &eps, alpha, &mut b).0
        };
        check(&format!("SAC actor loss, alpha {alpha}"), &mut loss, &x0, &grads, 1e-6);
        actor.set_flat_values(&x0);
    }
}

fn pendulum_sac(seed: u64, cfg: &SacConfig) -> Trainer<Sac> {
    let train = TrainConfig {
        seed,
        warmup_steps: 1_000,
        replay_capacity: 50_000,
        eval_every: 2_000,
        eval_episodes: 10,
        ..TrainConfig::default()
    };
    let env = envs::make("Pendulum-v1").unwrap();
    let agent = Sac::new(env.observation_space().dim(), env.action_space().dim(), cfg, seed);
    Trainer::new(agent, env, envs::make("Pendulum-v1").unwrap(), train).unwrap()
}

/// The TD3 test's networks, learning rate and budget: -300 within 20k steps.
#[test]
fn sac_learns_pendulum() {
    gac_nn::par::set_threads(1);
    let cfg = SacConfig {
        actor_hidden: vec![64, 64],
        critic_hidden: vec![64, 64],
        batch_size: 128,
        actor_lr: 1e-3,
        critic_lr: 1e-3,
        alpha_lr: 1e-3,
        ..SacConfig::default()
    };
    let budget = 20_000;
    for seed in [1, 2] {
        let mut trainer = pendulum_sac(seed, &cfg);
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
        eprintln!("seed {seed}: {last:.1} at step {step}; evaluations {evals:?}");
        assert!(last >= -300.0, "seed {seed}: SAC did not reach -300 on Pendulum within {budget} steps: {evals:?}");
    }
}

fn random_replay(obs: usize, act: usize, seed: u64) -> ReplayBuffer {
    let mut replay = ReplayBuffer::new(300, obs, act).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..300 {
        let s: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        let a: Vec<f32> = (0..act).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s2: Vec<f32> = (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect();
        replay.push(&s, &a, rng.random_range(-1.0..1.0), &s2, rng.random::<f64>() < 0.1);
    }
    replay
}

fn values(sac: &Sac) -> Vec<f32> {
    let mut v = sac.actor().flat_values();
    v.extend(sac.critic(0).flat_values());
    v.extend(sac.critic(1).flat_values());
    v.push(sac.alpha() as f32);
    v
}

#[test]
fn resume_is_bit_identical_and_threads_change_nothing() {
    let cfg =
        SacConfig { actor_hidden: vec![32, 32], critic_hidden: vec![32, 32], batch_size: 64, ..SacConfig::default() };
    let replay = random_replay(4, 2, 1);
    let run = |threads: usize, steps: usize| {
        gac_nn::par::set_threads(threads);
        let mut sac = Sac::new(4, 2, &cfg, 3);
        let mut stats = Vec::new();
        for _ in 0..steps {
            stats.push(sac.update(&replay));
        }
        gac_nn::par::set_threads(1);
        (sac, stats)
    };
    let (straight, stats) = run(1, 6);
    let alpha_moved = stats.iter().map(|s| s.get("alpha").unwrap()).collect::<Vec<_>>();
    assert!(alpha_moved.windows(2).all(|w| w[0] != w[1]), "the temperature is learned: {alpha_moved:?}");
    assert_eq!(values(&straight), values(&run(2, 6).0), "2 product threads differ from 1");

    let (first, _) = run(1, 3);
    let path = std::env::temp_dir().join(format!("gac-sac-resume-{}.safetensors", std::process::id()));
    let mut w = TensorWriter::new();
    first.write_checkpoint("agent", &mut w);
    w.write(&path).unwrap();
    let mut resumed = Sac::new(4, 2, &cfg, 3);
    resumed.read_checkpoint("agent", &TensorFile::open(&path).unwrap()).unwrap();
    assert_eq!(resumed.iterations(), 3);
    for _ in 0..3 {
        resumed.update(&replay);
    }
    assert_eq!(values(&straight), values(&resumed), "resumed run differs");
    // Another algorithm's checkpoint is refused by name.
    let mut td3 = TensorWriter::new();
    gac_core::td3::Td3::new(4, 2, &Default::default(), 0).write_checkpoint("agent", &mut td3);
    td3.write(&path).unwrap();
    let err = resumed.read_checkpoint("agent", &TensorFile::open(&path).unwrap()).unwrap_err();
    assert!(err.to_string().contains("not a SAC agent"), "{err}");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn deterministic_action_is_tanh_of_the_mean_and_samples_stay_in_bounds() {
    let mut sac = Sac::new(3, 2, &SacConfig { actor_hidden: vec![16], ..SacConfig::default() }, 5);
    let obs = [0.1f32, -0.4, 0.8, 0.3, 0.3, -0.9];
    let mut det = [0.0f32; 4];
    sac.predict(&obs, 2, true, &mut det);
    let mut scratch = Default::default();
    let head = sac.actor().infer(&obs, 2, &mut scratch).to_vec();
    assert_eq!(det, [head[0].tanh(), head[1].tanh(), head[4].tanh(), head[5].tanh()]);
    let (mut s1, mut s2) = ([0.0f32; 4], [0.0f32; 4]);
    sac.predict(&obs, 2, false, &mut s1);
    sac.predict(&obs, 2, false, &mut s2);
    assert_ne!(s1, s2);
    assert!(s1.iter().chain(&s2).all(|a| (-1.0..=1.0).contains(a)));
}
