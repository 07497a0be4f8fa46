//! The training loop's reproducibility contract: a run checkpointed and resumed (at an episode
//! boundary or in the middle of one) is bit-identical to the same run done in one go; a bad
//! checkpoint is an error, not a panic; evaluation episodes are the same every time, differ from
//! training's, and do not disturb training.

use std::ops::ControlFlow;
use std::path::PathBuf;

use gac_core::agent::Agent;
use gac_core::checkpoint::{self, Checkpoint};
use gac_core::config::{Algorithm, Config, Td3Config, TrainConfig};
use gac_core::envs;
use gac_core::td3::Td3;
use gac_core::trainer::{Event, Trainer};
use gac_nn::io::TensorFile;
use gac_nn::Module;

fn config(eval_every: u64) -> Config {
    let mut c = Config::paper();
    c.algorithm = Algorithm::Td3;
    c.td3 =
        Td3Config { actor_hidden: vec![16, 16], critic_hidden: vec![16, 16], batch_size: 32, ..Td3Config::default() };
    c.train = TrainConfig {
        seed: 11,
        total_steps: 1_000,
        warmup_steps: 150,
        replay_capacity: 400, // smaller than either half, so the ring has wrapped at the save
        eval_every,
        eval_episodes: 2,
        ..TrainConfig::default()
    };
    c
}

fn trainer(c: &Config) -> Trainer<Td3> {
    let env = envs::make("Pendulum-v1").unwrap();
    let agent = Td3::new(3, 1, &c.td3, c.train.seed);
    Trainer::new(agent, env, envs::make("Pendulum-v1").unwrap(), c.train.clone()).unwrap()
}

fn temp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("gac-trainer-test-{}-{name}.safetensors", std::process::id()))
}

/// Everything the callback saw, as comparable values.
#[derive(Debug, Default, PartialEq)]
struct Log {
    /// `(step, reward, terminated, truncated)` of every training step.
    steps: Vec<(u64, f64, bool, bool)>,
    /// The observation after every training step.
    observations: Vec<Vec<f64>>,
    episodes: Vec<(u64, u64, f64, u64)>,
    evals: Vec<(u64, Vec<f64>)>,
    critic_losses: Vec<f64>,
}

impl Log {
    fn record(&mut self, ev: &Event<'_>) {
        match ev {
            Event::Step { step, obs, reward, terminated, truncated, .. } => {
                self.steps.push((*step, *reward, *terminated, *truncated));
                self.observations.push(obs.to_vec());
            }
            Event::EpisodeEnd { step, episode, ret, length } => self.episodes.push((*step, *episode, *ret, *length)),
            Event::Eval { step, result } => self.evals.push((*step, result.returns.clone())),
            Event::Update { stats, .. } => self.critic_losses.push(stats.get("critic_loss").unwrap()),
        }
    }
    fn extend(&mut self, other: Log) {
        self.steps.extend(other.steps);
        self.observations.extend(other.observations);
        self.episodes.extend(other.episodes);
        self.evals.extend(other.evals);
        self.critic_losses.extend(other.critic_losses);
    }
}

fn run(t: &mut Trainer<Td3>, until: u64) -> Log {
    let mut log = Log::default();
    t.run(until, &mut |ev| {
        log.record(ev);
        ControlFlow::Continue(())
    })
    .unwrap();
    log
}

fn networks(t: &Trainer<Td3>) -> Vec<Vec<f32>> {
    let a = &t.agent;
    let mut v = vec![a.actor().flat_values(), a.actor_target().flat_values()];
    for i in 0..a.num_critics() {
        v.push(a.critic(i).flat_values());
        v.push(a.critic_target(i).flat_values());
    }
    v
}

/// Every tensor of two checkpoints (networks, Adam moments, replay) and the counters agree.
fn assert_same_checkpoint(a: &Trainer<Td3>, b: &Trainer<Td3>, c: &Config, tag: &str) {
    let (pa, pb) = (temp_path(&format!("{tag}-a")), temp_path(&format!("{tag}-b")));
    checkpoint::save(&pa, a, c).unwrap();
    checkpoint::save(&pb, b, c).unwrap();
    let (fa, fb) = (TensorFile::open(&pa).unwrap(), TensorFile::open(&pb).unwrap());
    let mut names: Vec<&str> = fa.names().collect();
    names.sort();
    let mut names_b: Vec<&str> = fb.names().collect();
    names_b.sort();
    assert_eq!(names, names_b);
    assert!(names.iter().any(|n| n.contains("exp_avg_sq")) && names.contains(&"replay.obs"));
    for name in names {
        assert_eq!(fa.get::<f32>(name, None).unwrap(), fb.get::<f32>(name, None).unwrap(), "{tag}: tensor {name}");
    }
    for key in ["trainer.step", "trainer.episode", "trainer.episode_return", "agent.iterations", "replay.next"] {
        assert_eq!(fa.meta(key), fb.meta(key), "{tag}: {key}");
    }
    let _ = std::fs::remove_file(pa);
    let _ = std::fs::remove_file(pb);
}

/// Straight to 1000 steps, against: to `split`, save, load into a fresh trainer, on to 1000.
fn check_resume(split_at_boundary: bool, tag: &str) {
    gac_nn::par::set_threads(1);
    let c = config(300);
    let total = c.train.total_steps;

    let mut straight = trainer(&c);
    let straight_log = run(&mut straight, total);

    let mut first = trainer(&c);
    let mut log = Log::default();
    if split_at_boundary {
        // The Ctrl-C pattern: ask to stop, and stop at the next episode end.
        first
            .run(total, &mut |ev| {
                log.record(ev);
                match ev {
                    Event::EpisodeEnd { step, .. } if *step >= 500 => ControlFlow::Break(()),
                    _ => ControlFlow::Continue(()),
                }
            })
            .unwrap();
        assert_eq!(first.step(), 600);
        assert!(first.at_episode_boundary());
    } else {
        log = run(&mut first, 530);
        assert!(!first.at_episode_boundary());
        assert_eq!(first.episode_progress().1, 130);
    }
    let path = temp_path(tag);
    checkpoint::save(&path, &first, &c).unwrap();
    drop(first);

    let ckpt = Checkpoint::open(&path).unwrap();
    assert_eq!(ckpt.config(), &c);
    let fresh = Td3::new(3, 1, &ckpt.config().td3, ckpt.config().train.seed);
    let mut resumed =
        ckpt.restore(fresh, envs::make("Pendulum-v1").unwrap(), envs::make("Pendulum-v1").unwrap()).unwrap();
    let _ = std::fs::remove_file(&path);
    log.extend(run(&mut resumed, total));

    assert_eq!(resumed.step(), straight.step());
    assert_eq!(resumed.episode(), straight.episode());
    assert_eq!(resumed.agent.iterations(), straight.agent.iterations());
    assert_eq!(log.steps, straight_log.steps, "step rewards");
    assert_eq!(log.observations, straight_log.observations, "step observations");
    assert_eq!(log.episodes, straight_log.episodes, "episode returns");
    assert_eq!(log.evals, straight_log.evals, "evaluation returns");
    assert_eq!(log.critic_losses, straight_log.critic_losses, "critic losses");
    assert_eq!(networks(&resumed), networks(&straight), "network parameters");
    assert_same_checkpoint(&resumed, &straight, &c, tag);
    assert_eq!(straight_log.episodes.len(), 5);
    assert_eq!(straight_log.evals.len(), 3);
    // A step event for every step, numbered from 1; each episode's return is its steps' rewards,
    // and only its last step is truncated (Pendulum's time limit; it never terminates).
    let steps: Vec<u64> = straight_log.steps.iter().map(|s| s.0).collect();
    assert_eq!(steps, (1..=total).collect::<Vec<_>>());
    let mut from = 0;
    for &(end, _, ret, length) in &straight_log.episodes {
        let episode = &straight_log.steps[from..end as usize];
        assert_eq!(episode.len() as u64, length);
        assert_eq!(episode.iter().map(|s| s.1).sum::<f64>(), ret, "episode ending at {end}");
        assert!(
            episode.iter().all(|s| !s.2) && episode.iter().filter(|s| s.3).count() == 1 && episode[episode.len() - 1].3
        );
        from = end as usize;
    }
    // Each step's observation is its transition's next one in replay (the ring holds the last
    // 400), and, but at an episode's end, the next transition's first.
    let held = straight.replay.len();
    assert_eq!(held, 400);
    for i in 0..held {
        let at = total as usize - held + i;
        let as_f32: Vec<f32> = straight_log.observations[at].iter().map(|&v| v as f32).collect();
        assert_eq!(straight.replay.get(i).next_obs, &as_f32[..], "step {}", at + 1);
        let ended = straight_log.steps[at].2 || straight_log.steps[at].3;
        if i + 1 < held && !ended {
            assert_eq!(straight.replay.get(i + 1).obs, &as_f32[..], "step {}", at + 1);
        }
    }
}

#[test]
fn resume_at_an_episode_boundary_is_bit_identical() {
    check_resume(true, "boundary");
}

#[test]
fn resume_mid_episode_is_bit_identical() {
    check_resume(false, "mid-episode");
}

#[test]
fn bad_checkpoints_are_clear_errors() {
    gac_nn::par::set_threads(1);
    let c = config(0);
    let mut t = trainer(&c);
    run(&mut t, 250);
    let path = temp_path("good");
    checkpoint::save(&path, &t, &c).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let open = |name: &str, bytes: &[u8]| {
        let p = temp_path(name);
        std::fs::write(&p, bytes).unwrap();
        let r = Checkpoint::open(&p).map(|_| ());
        let _ = std::fs::remove_file(&p);
        r.map_err(|e| e.to_string())
    };
    assert!(open("copy", &bytes).is_ok());

    let truncated = open("truncated", &bytes[..bytes.len() / 2]).unwrap_err();
    assert!(truncated.contains("truncated or corrupt"), "{truncated}");
    assert!(truncated.contains("truncated.safetensors"), "names the file: {truncated}");
    let mut garbled = bytes.clone();
    garbled[8..40].fill(b'#');
    let e = open("garbled", &garbled).unwrap_err();
    assert!(e.contains("truncated or corrupt"), "{e}");
    let e = open("empty", &[]).unwrap_err();
    assert!(e.contains("truncated or corrupt"), "{e}");
    let missing = Checkpoint::open(&temp_path("does-not-exist")).unwrap_err().to_string();
    assert!(missing.contains("does-not-exist"), "{missing}");

    // A valid safetensors file that is not a checkpoint.
    let weights = temp_path("weights");
    gac_nn::io::save_module(&weights, t.agent.actor()).unwrap();
    let e = Checkpoint::open(&weights).unwrap_err().to_string();
    assert!(e.contains("not a gac checkpoint"), "{e}");
    let _ = std::fs::remove_file(&weights);

    // A checkpoint restored into the wrong agent or env.
    let ckpt = Checkpoint::open(&path).unwrap();
    let pend = || envs::make("Pendulum-v1").unwrap();
    let wider = Td3Config { actor_hidden: vec![32, 16], ..c.td3.clone() };
    let e = ckpt.restore(Td3::new(3, 1, &wider, 0), pend(), pend()).err().expect("wrong size").to_string();
    assert!(e.contains("shape"), "{e}");
    let single = Td3Config { twin: false, ..c.td3.clone() };
    let e = ckpt.restore(Td3::new(3, 1, &single, 0), pend(), pend()).err().expect("one critic").to_string();
    assert!(e.contains("critic"), "{e}");
    let bandit = || envs::make("Bandit-v0").unwrap();
    let e = ckpt.restore(Td3::new(1, 1, &c.td3, 0), bandit(), bandit()).err().expect("wrong env").to_string();
    assert!(e.contains("Pendulum-v1"), "{e}");
    assert!(ckpt.restore(Td3::new(3, 1, &c.td3, 0), pend(), pend()).is_ok());
    let _ = std::fs::remove_file(&path);
}

#[test]
fn evaluation_repeats_its_episodes_and_leaves_training_alone() {
    gac_nn::par::set_threads(1);
    let mut t = trainer(&config(0));
    run(&mut t, 400);
    let a = t.evaluate(3).unwrap();
    let b = t.evaluate(3).unwrap();
    assert_eq!(a, b, "same agent, same evaluation episodes");
    assert_eq!(a.lengths, vec![200; 3]);
    assert!(a.returns[0] != a.returns[1] && a.returns[1] != a.returns[2], "distinct episodes: {:?}", a.returns);

    // Evaluation starts are not training starts.
    let train_seeds: Vec<u64> = (0..1000).map(|e| t.train_reset_seed(e)).collect();
    assert!((0..1000).all(|i| !train_seeds.contains(&t.eval_reset_seed(i))));
    let first_training_obs = t.replay.get(0).obs.to_vec();
    let mut probe = envs::make("Pendulum-v1").unwrap();
    let first_eval_obs: Vec<f32> = probe.reset(Some(t.eval_reset_seed(0))).unwrap().iter().map(|&v| v as f32).collect();
    assert_ne!(first_training_obs, first_eval_obs);

    // Evaluating during training changes nothing about training.
    let with_evals = {
        let mut t = trainer(&config(100));
        let log = run(&mut t, 600);
        assert_eq!(log.evals.len(), 6);
        (log.episodes, networks(&t))
    };
    let without = {
        let mut t = trainer(&config(0));
        (run(&mut t, 600).episodes, networks(&t))
    };
    assert_eq!(with_evals, without);
}

/// Pendulum whose resets drift with the number of calls: not deterministic given its seed, so a
/// mid-episode checkpoint cannot be replayed.
struct Drifting {
    inner: gac_core::envs::Pendulum,
    resets: u64,
}

impl gac_core::env::Env for Drifting {
    fn id(&self) -> &str {
        "Drifting-v0"
    }
    fn observation_space(&self) -> &gac_core::env::BoxSpace {
        self.inner.observation_space()
    }
    fn action_space(&self) -> &gac_core::env::BoxSpace {
        self.inner.action_space()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, gac_core::env::EnvError> {
        self.resets += 1;
        self.inner.reset(seed.map(|s| s.wrapping_add(self.resets)))
    }
    fn step(&mut self, action: &[f64]) -> Result<gac_core::env::Step, gac_core::env::EnvError> {
        self.inner.step(action)
    }
}

#[test]
fn mid_episode_resume_of_a_non_deterministic_env_is_refused() {
    gac_nn::par::set_threads(1);
    let c = config(0);
    let drifting = || -> Box<dyn gac_core::env::Env> { Box::new(Drifting { inner: Default::default(), resets: 0 }) };
    let make = || Trainer::new(Td3::new(3, 1, &c.td3, 0), drifting(), drifting(), c.train.clone()).unwrap();
    let mut t = make();
    run(&mut t, 250);
    let path = temp_path("drifting");
    checkpoint::save(&path, &t, &c).unwrap();
    let e = checkpoint::load(&path, Td3::new(3, 1, &c.td3, 0), drifting(), drifting()).err().expect("refused");
    assert!(e.to_string().contains("not deterministic"), "{e}");
    // At an episode boundary nothing needs replaying.
    run(&mut t, 400);
    checkpoint::save(&path, &t, &c).unwrap();
    assert!(checkpoint::load(&path, Td3::new(3, 1, &c.td3, 0), drifting(), drifting()).is_ok());
    let _ = std::fs::remove_file(&path);
}
