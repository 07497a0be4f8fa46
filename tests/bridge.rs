//! The Python bridge against gymnasium itself, on the embedded interpreter (gac-py's `embed`).
//!
//! Needs the project's Python environment: `gac_py::setup` provisions `<repo>/.venv` on first use
//! (pinned gymnasium[mujoco], mujoco, numpy from PyPI; about a minute once), exactly as
//! `examples/hopper.rs` does.
//!
//! - equality: the same seeds and actions through the bridge and through a plain gymnasium loop
//!   in Python give bit-identical observations, rewards and episode ends (Hopper-v5), with
//!   `terminated` and `truncated` kept apart;
//! - bad input: unknown id, missing package, non-Box space, wrong action shape, step before
//!   reset, an exception inside the env, NaN observations, corrupt checkpoints: each a clear
//!   error, never a panic;
//! - learning: GAC (fast preset, short warm-up) balances InvertedPendulum-v5 through the bridge.

use std::ffi::CString;
use std::ops::ControlFlow;
use std::time::Instant;

use gac_core::checkpoint::{self, Checkpoint};
use gac_core::config::Config;
use gac_core::env::{Checked, Env, EnvError};
use gac_core::gac::Gac;
use gac_core::trainer::{Event, Trainer};
use gac_py::pyo3::prelude::*;
use gac_py::pyo3::types::PyDict;
use gac_py::GymEnv;

fn python() {
    if let Err(e) = gac_py::setup() {
        panic!("the bridge tests need the project's Python environment: {e}");
    }
}

/// Runs `code` with `vars` as its globals and returns them.
fn run_python<'py>(py: Python<'py>, code: &str, vars: Bound<'py, PyDict>) -> Bound<'py, PyDict> {
    let code = CString::new(code).unwrap();
    if let Err(e) = py.run(&code, Some(&vars), None) {
        e.display(py);
        panic!("inline Python failed: {e}");
    }
    vars
}

/// A Python object built by `code`, which must assign it to `env`.
fn python_env(code: &str) -> Py<PyAny> {
    Python::attach(|py| {
        let vars = run_python(py, code, PyDict::new(py));
        vars.get_item("env").unwrap().expect("the snippet assigns `env`").unbind()
    })
}

/// A deterministic action sequence that covers the box and falls over often (several episodes).
fn actions(n: usize, dim: usize, scale: f64) -> Vec<Vec<f64>> {
    let mut x = 0x2545_f491_4f6c_dd1du64;
    (0..n)
        .map(|_| {
            (0..dim)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    scale * ((x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0)
                })
                .collect()
        })
        .collect()
}

/// One trajectory: after every step (obs, reward, terminated, truncated); resets are recorded as
/// (obs, NaN, false, false). The episode after the first is reset with `None` (gymnasium
/// continues its generator), the others with seeds `seed + episode`.
type Trace = Vec<(Vec<f64>, f64, bool, bool)>;

fn rust_trace(env: &mut dyn Env, seed: u64, acts: &[Vec<f64>]) -> Trace {
    let mut trace = Vec::new();
    let mut episode = 0u64;
    let reset_seed = |e: u64| if e == 1 { None } else { Some(seed + e) };
    trace.push((env.reset(reset_seed(0)).unwrap(), f64::NAN, false, false));
    for a in acts {
        let s = env.step(a).unwrap();
        let done = s.terminated || s.truncated;
        trace.push((s.obs, s.reward, s.terminated, s.truncated));
        if done {
            episode += 1;
            trace.push((env.reset(reset_seed(episode)).unwrap(), f64::NAN, false, false));
        }
    }
    trace
}

const PYTHON_LOOP: &str = r#"
import gymnasium as gym
import numpy as np
env = make()
trace = []
episode = 0
def reset_seed(e):
    return None if e == 1 else seed + e
obs, _ = env.reset(seed=reset_seed(0))
trace.append((obs.tolist(), float("nan"), False, False))
for a in actions:
    obs, r, term, trunc, _ = env.step(np.array(a, dtype=np.float64))
    trace.append((obs.tolist(), float(r), bool(term), bool(trunc)))
    if term or trunc:
        episode += 1
        obs, _ = env.reset(seed=reset_seed(episode))
        trace.append((obs.tolist(), float("nan"), False, False))
env.close()
"#;

fn python_trace(make: &str, seed: u64, acts: &[Vec<f64>]) -> Trace {
    Python::attach(|py| {
        let vars = PyDict::new(py);
        vars.set_item("seed", seed).unwrap();
        vars.set_item("actions", acts.to_vec()).unwrap();
        let code = format!("import gymnasium as gym\ndef make():\n    return {make}\n{PYTHON_LOOP}");
        let vars = run_python(py, &code, vars);
        vars.get_item("trace").unwrap().unwrap().extract().unwrap()
    })
}

fn assert_same(a: &Trace, b: &Trace, tag: &str) {
    assert_eq!(a.len(), b.len(), "{tag}: trace lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let bits = |v: &[f64]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&x.0), bits(&y.0), "{tag}: observation {i}");
        assert!(x.1.to_bits() == y.1.to_bits() || (x.1.is_nan() && y.1.is_nan()), "{tag}: reward {i}");
        assert_eq!((x.2, x.3), (y.2, y.3), "{tag}: terminated/truncated {i}");
    }
}

#[test]
fn bridge_equals_plain_gymnasium_on_hopper() {
    python();
    let acts = actions(400, 3, 1.0);
    let mut env = Checked::new(GymEnv::make("Hopper-v5").unwrap());
    assert_eq!(env.id(), "Hopper-v5");
    assert_eq!(env.observation_space().dim(), 11);
    assert_eq!(env.action_space().low, vec![-1.0; 3]);
    assert_eq!(env.action_space().high, vec![1.0; 3]);
    let ours = rust_trace(&mut env, 7, &acts);
    let theirs = python_trace("gym.make(\"Hopper-v5\")", 7, &acts);
    let ends = ours.iter().filter(|t| t.2).count();
    assert!(ends >= 3, "the sequence should end several episodes, ended {ends}");
    assert!(ours.iter().all(|t| !t.3), "Hopper falls long before its time limit");
    assert_same(&ours, &theirs, "Hopper-v5");
    // Another seed gives another start: seeding really reaches gymnasium.
    let other = rust_trace(&mut env, 8, &acts[..1]);
    assert_ne!(other[0].0, ours[0].0);
}

#[test]
fn truncation_is_not_termination() {
    python();
    let make = "gym.make(\"InvertedPendulum-v5\", max_episode_steps=25)";
    let acts = actions(80, 1, 0.05);
    let mut env = GymEnv::from_python(python_env(&format!("import gymnasium as gym\nenv = {make}"))).unwrap();
    assert_eq!(env.id(), "InvertedPendulum-v5");
    assert_eq!(env.action_space().high, vec![3.0]);
    let ours = rust_trace(&mut env, 3, &acts);
    let truncations: Vec<usize> = ours.iter().enumerate().filter(|(_, t)| t.3).map(|(i, _)| i).collect();
    assert!(!truncations.is_empty() && ours.iter().all(|t| !t.2), "small actions keep the pole up: {truncations:?}");
    assert_same(&ours, &python_trace(make, 3, &acts), "InvertedPendulum-v5 with a 25-step limit");
}

fn backend_message(r: Result<impl std::fmt::Debug, EnvError>) -> String {
    match r {
        Err(EnvError::Backend(msg)) => {
            eprintln!("error message: {msg}");
            msg
        }
        other => panic!("expected a Backend error, got {other:?}"),
    }
}

#[test]
fn unknown_env_id_carries_gymnasiums_message() {
    python();
    let msg = backend_message(GymEnv::make("NoSuchEnv-v0"));
    assert!(msg.contains("NameNotFound") && msg.contains("NoSuchEnv") && msg.contains("doesn't exist"), "{msg}");
    let msg = backend_message(GymEnv::make("Hopper-v99"));
    assert!(msg.contains("VersionNotFound") && msg.contains("v5"), "{msg}");
    // The pure-Rust ids still work through make_env, and others go to gymnasium.
    assert_eq!(gac_py::make_env("Pendulum-v1").unwrap().id(), "Pendulum-v1");
    assert!(gac_py::make_env("NoSuchEnv-v0").is_err());
}

#[test]
fn missing_package_names_it_and_the_fix() {
    python();
    let code = "import gymnasium as gym\n\
                gym.register(id='GacMissingPackage-v0', entry_point='gac_no_such_package.envs:Env')\n";
    Python::attach(|py| {
        run_python(py, code, PyDict::new(py));
    });
    let msg = backend_message(GymEnv::make("GacMissingPackage-v0"));
    assert!(msg.contains("gac_no_such_package") && msg.contains("missing"), "{msg}");
    assert!(msg.contains("pip install gac_no_such_package"), "{msg}");
}

#[test]
fn non_box_space_is_refused() {
    python();
    match GymEnv::make("CartPole-v1") {
        Err(EnvError::InvalidConfig(msg)) => {
            eprintln!("error message: {msg}");
            assert!(msg.contains("CartPole-v1") && msg.contains("Discrete") && msg.contains("Box"), "{msg}")
        }
        other => panic!("expected InvalidConfig, got {other:?}"),
    }
}

#[test]
fn wrong_action_shape_and_step_before_reset() {
    python();
    let mut env = GymEnv::make("Hopper-v5").unwrap();
    assert_eq!(env.step(&[0.0; 3]).unwrap_err(), EnvError::NotReset);
    env.reset(Some(1)).unwrap();
    assert_eq!(env.step(&[0.0; 2]).unwrap_err(), EnvError::ActionShape { expected: 3, got: 2 });
    assert_eq!(env.step(&[0.0; 4]).unwrap_err(), EnvError::ActionShape { expected: 3, got: 4 });
    // Still usable: the refused actions never reached Python.
    env.step(&[0.0; 3]).unwrap();
}

#[test]
fn python_exceptions_and_nan_observations_are_errors() {
    python();
    let code = r#"
import gymnasium as gym
import numpy as np
class Broken(gym.Wrapper):
    def step(self, action):
        if self.unwrapped.data.time > 0.03:
            raise RuntimeError("the simulator exploded")
        return self.env.step(action)
env = Broken(gym.make("Hopper-v5"))
"#;
    let mut env = GymEnv::from_python(python_env(code)).unwrap();
    env.reset(Some(0)).unwrap();
    let mut msg = String::new();
    for _ in 0..10 {
        if let Err(e) = env.step(&[0.0; 3]) {
            msg = backend_message(Err::<(), _>(e));
            break;
        }
    }
    assert!(msg.contains("RuntimeError") && msg.contains("the simulator exploded"), "{msg}");
    assert_eq!(env.step(&[0.0; 3]).unwrap_err(), EnvError::NotReset, "after an exception the env needs a reset");

    let code = r#"
import gymnasium as gym
import numpy as np
class NanObs(gym.ObservationWrapper):
    def observation(self, obs):
        obs = np.array(obs, dtype=np.float64)
        if self.unwrapped.data.time > 0.02:
            obs[4] = np.nan
        return obs
env = NanObs(gym.make("Hopper-v5"))
"#;
    let mut env = Checked::new(GymEnv::from_python(python_env(code)).unwrap());
    env.reset(Some(0)).unwrap();
    let mut err = None;
    for _ in 0..10 {
        if let Err(e) = env.step(&[0.0; 3]) {
            err = Some(e);
            break;
        }
    }
    match err {
        Some(EnvError::NonFinite { what: "observation", index: 4, value }) => assert!(value.is_nan()),
        other => panic!("expected a NaN observation at index 4, got {other:?}"),
    }
}

#[test]
fn corrupt_checkpoints_are_clear_errors() {
    python();
    let mut config = Config::fast();
    config.train.warmup_steps = 100;
    config.train.replay_capacity = 1000;
    config.train.eval_every = 0;
    config.gac.batch_size = 16;
    let new_agent = |c: &Config| Gac::new(4, 1, &c.gac, c.train.seed, 1);
    let env = |id: &str| gac_py::make_env(id).unwrap();
    let mut trainer =
        Trainer::new(new_agent(&config), env("InvertedPendulum-v5"), env("InvertedPendulum-v5"), config.train.clone())
            .unwrap();
    trainer.run(120, &mut |_| ControlFlow::Continue(())).unwrap();
    let dir = std::env::temp_dir().join(format!("gac-bridge-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("run.safetensors");
    checkpoint::save(&path, &trainer, &config).unwrap();

    // A good one restores, mid-episode, through the bridge (the episode is replayed).
    let ckpt = Checkpoint::open(&path).unwrap();
    let restored = ckpt.restore(new_agent(&config), env("InvertedPendulum-v5"), env("InvertedPendulum-v5")).unwrap();
    assert_eq!(restored.step(), 120);

    // Into another env: refused by name.
    let bad_env = |id: &str| -> Box<dyn Env> { gac_py::make_env(id).unwrap() };
    let err = ckpt
        .restore(Gac::new(4, 1, &config.gac, 0, 1), bad_env("InvertedPendulum-v5"), bad_env("Pendulum-v1"))
        .err()
        .expect("a checkpoint of another env must not restore");
    eprintln!("error message: {err}");
    assert!(err.to_string().contains("InvertedPendulum-v5"), "{err}");

    // Truncated, garbage, empty: errors naming the file.
    let bytes = std::fs::read(&path).unwrap();
    for (tag, content) in [
        ("truncated", bytes[..bytes.len() / 2].to_vec()),
        ("garbage", b"not a checkpoint at all".to_vec()),
        ("empty", vec![]),
    ] {
        let p = dir.join(format!("{tag}.safetensors"));
        std::fs::write(&p, content).unwrap();
        let msg = Checkpoint::open(&p).err().unwrap_or_else(|| panic!("{tag} checkpoint opened")).to_string();
        eprintln!("error message: {msg}");
        assert!(msg.contains(&*p.to_string_lossy()), "{tag}: {msg}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// The example's runner: a run stopped part-way (mid-episode, so resume replays the episode
/// through Python) and resumed ends in exactly the state of the same run done in one go, and
/// its CSV log holds the same rows.
#[test]
fn runner_resume_is_bit_identical_through_the_bridge() {
    use gac_py::runner::{self, Args, Outcome};
    python();
    let root = std::env::temp_dir().join(format!("gac-bridge-runner-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let args = |out: &str, steps: u64| Args {
        env: Some("InvertedPendulum-v5".into()),
        steps: Some(steps),
        seed: Some(3),
        warmup: Some(200),
        eval_every: Some(250),
        eval_episodes: Some(2),
        out: Some(root.join(out)),
        ..Args::default()
    };
    assert_eq!(runner::run(&args("straight", 600)), Ok(Outcome::Finished { step: 600 }));
    assert_eq!(runner::run(&args("split", 410)), Ok(Outcome::Finished { step: 410 }));
    let split = root.join("split").join(runner::CHECKPOINT);
    let mid_episode = gac_nn::io::TensorFile::open(&split).unwrap().meta("trainer.episode_length").unwrap() != "0";
    assert!(mid_episode, "the split should fall inside an episode, to exercise the replay");
    let again = runner::run(&args("split", 600)).unwrap_err().to_string();
    assert!(again.contains("--resume"), "{again}");
    let resume = Args { resume: true, steps: Some(600), out: Some(root.join("split")), ..Args::default() };
    assert_eq!(runner::run(&resume), Ok(Outcome::Finished { step: 600 }));

    let (a, b) = (
        gac_nn::io::TensorFile::open(&root.join("straight").join(runner::CHECKPOINT)).unwrap(),
        gac_nn::io::TensorFile::open(&split).unwrap(),
    );
    let mut names: Vec<&str> = a.names().collect();
    names.sort();
    assert!(names.contains(&"replay.obs") && names.len() > 20, "{names:?}");
    for name in names {
        assert_eq!(a.get::<f32>(name, None).unwrap(), b.get::<f32>(name, None).unwrap(), "tensor {name}");
    }
    for key in ["trainer.step", "trainer.episode", "trainer.episode_return", "trainer.episode_length"] {
        assert_eq!(a.meta(key), b.meta(key), "{key}");
    }
    // The same rows but for the timing columns (wall_clock_s, steps_per_s).
    let rows = |run: &str| -> Vec<Vec<String>> {
        let text = std::fs::read_to_string(root.join(run).join(runner::CSV)).unwrap();
        text.lines()
            .map(|l| l.split(',').enumerate().filter(|(i, _)| *i != 1 && *i != 2).map(|(_, c)| c.to_string()).collect())
            .collect()
    };
    let (ra, rb) = (rows("straight"), rows("split"));
    assert!(ra.len() > 10 && ra[0][0] == "step", "{:?}", ra.first());
    assert_eq!(ra, rb);
    assert!(root.join("split").join(runner::CURVE).exists());
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn gac_learns_inverted_pendulum_through_the_bridge() {
    python();
    gac_nn::par::set_threads(0);
    let mut config = Config::fast();
    let t = &mut config.train;
    t.seed = 1;
    t.warmup_steps = 1_000;
    t.replay_capacity = 100_000;
    t.eval_every = 1_000;
    t.eval_episodes = 10;
    let budget = 15_000;
    let env = gac_py::make_env("InvertedPendulum-v5").unwrap();
    let eval_env = gac_py::make_env("InvertedPendulum-v5").unwrap();
    let agent = Gac::new(4, 1, &config.gac, t.seed, 0);
    let mut trainer = Trainer::new(agent, env, eval_env, config.train.clone()).unwrap();
    let start = Instant::now();
    let mut evals = Vec::new();
    trainer
        .run(budget, &mut |ev| match ev {
            Event::Eval { step, result } => {
                evals.push((*step, result.mean_return));
                eprintln!("InvertedPendulum-v5 step {step}: {:.1} ({:.1?})", result.mean_return, start.elapsed());
                if result.mean_return >= 900.0 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            }
            _ => ControlFlow::Continue(()),
        })
        .unwrap();
    let (step, last) = *evals.last().expect("at least one evaluation");
    eprintln!("GAC on InvertedPendulum-v5: {last:.1} at step {step} in {:.1?}; curve {evals:?}", start.elapsed());
    assert!(last >= 900.0, "GAC did not reach 900 on InvertedPendulum-v5 within {budget} steps: {evals:?}");
}
