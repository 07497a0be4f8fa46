//! `gac.GAC` and `gac.TD3`: an agent, its envs and its replay buffer behind a Stable-Baselines3
//! style API (`learn`, `predict`, `save`, `load`, pickling).
//!
//! The state is a [`Trainer`], so `learn` is the same loop as the example's and a model saved
//! here is an ordinary checkpoint (`gac_core::checkpoint`): `load` continues bit-identically,
//! mid-episode included, and pickling goes through the same bytes. The trainer sits in a mutex
//! that is only ever taken with the GIL released, so a second Python thread calling `predict`
//! while `learn` runs waits for it instead of deadlocking on the GIL.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};

use gac_core::agent::Agent;
use gac_core::checkpoint::{self, Checkpoint};
use gac_core::config::{Algorithm, Config};
use gac_core::env::{Env, EnvError};
use gac_core::gac::Gac;
use gac_core::sac::Sac;
use gac_core::td3::Td3;
use gac_core::trainer::{Event, TrainError, Trainer};
use indicatif::{ProgressBar, ProgressDrawTarget};
use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyKeyboardInterrupt, PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use super::interrupt::{Poller, SigintGuard};
use crate::runner::{algo_name, Interrupt};

// Boxed: a GAC trainer is about 10 kB inline, a TD3 or SAC one about 1 kB.
enum AnyTrainer {
    Gac(Box<Trainer<Gac>>),
    Td3(Box<Trainer<Td3>>),
    Sac(Box<Trainer<Sac>>),
}

/// Runs `$body` with `$t` bound to the trainer, whichever algorithm it trains.
macro_rules! each {
    ($trainer:expr, $t:ident => $body:expr) => {
        match $trainer {
            AnyTrainer::Gac($t) => $body,
            AnyTrainer::Td3($t) => $body,
            AnyTrainer::Sac($t) => $body,
        }
    };
}

pub(crate) struct Model {
    trainer: AnyTrainer,
    config: Config,
    /// Mean evaluation returns `(step, return)` of this object's `learn` calls (the config's
    /// `eval_every`); not stored in checkpoints.
    evaluations: Vec<(u64, f64)>,
    /// Why the model refuses work: a panic (a gac bug) interrupted a call and may have left its
    /// state half-updated.
    broken: Option<String>,
}

/// How a `learn` call ended.
enum Learned {
    Done,
    Interrupted,
}

fn config_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

impl Model {
    fn new(
        py: Python<'_>,
        algorithm: Algorithm,
        env: &Bound<'_, PyAny>,
        preset: &str,
        seed: u64,
        overrides: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        // The per-task presets follow the env's id, or a gymnasium env object's spec id.
        let env_id: Option<String> = env.extract::<String>().ok().or_else(|| {
            env.getattr("spec").and_then(|spec| spec.getattr("id")).and_then(|id| id.extract::<String>()).ok()
        });
        let mut config = Config::preset_for(preset, env_id.as_deref()).map_err(config_error)?;
        config.algorithm = algorithm;
        config.train.seed = seed;
        crate::overrides::apply(&mut config, &super::overrides_from(overrides)?).map_err(config_error)?;
        let (env, eval_env) = super::envs_for(py, env)?;
        Self::build(config, env, eval_env, None)
    }

    /// A new trainer for `config`, or the one `ckpt` holds.
    fn build(config: Config, env: Box<dyn Env>, eval_env: Box<dyn Env>, ckpt: Option<&Checkpoint>) -> PyResult<Self> {
        let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
        let c = &config;
        let setup = |e: TrainError| PyValueError::new_err(e.to_string());
        let restore = |e: checkpoint::CheckpointError| PyValueError::new_err(e.to_string());
        let trainer = match c.algorithm {
            Algorithm::Gac => {
                let agent = Gac::new(od, ad, &c.gac, c.train.seed, c.train.threads);
                AnyTrainer::Gac(Box::new(match ckpt {
                    Some(ckpt) => ckpt.restore(agent, env, eval_env).map_err(restore)?,
                    None => Trainer::new(agent, env, eval_env, c.train.clone()).map_err(setup)?,
                }))
            }
            Algorithm::Td3 => {
                let agent = Td3::new(od, ad, &c.td3, c.train.seed);
                AnyTrainer::Td3(Box::new(match ckpt {
                    Some(ckpt) => ckpt.restore(agent, env, eval_env).map_err(restore)?,
                    None => Trainer::new(agent, env, eval_env, c.train.clone()).map_err(setup)?,
                }))
            }
            Algorithm::Sac => {
                let agent = Sac::new(od, ad, &c.sac, c.train.seed);
                AnyTrainer::Sac(Box::new(match ckpt {
                    Some(ckpt) => ckpt.restore(agent, env, eval_env).map_err(restore)?,
                    None => Trainer::new(agent, env, eval_env, c.train.clone()).map_err(setup)?,
                }))
            }
        };
        Ok(Self { trainer, config, evaluations: Vec::new(), broken: None })
    }

    /// Restores a checkpoint file; `env` as in the constructor, or `None` for the checkpoint's
    /// own env id.
    fn restore(py: Python<'_>, algorithm: Algorithm, path: &Path, env: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
        if !path.exists() {
            return Err(PyFileNotFoundError::new_err(format!("no gac checkpoint at {}", path.display())));
        }
        let ckpt = Checkpoint::open(path).map_err(config_error)?;
        if !ckpt.has_checksum() {
            let message = format!("{} has no checksum (written before gac had them); loaded unchecked", path.display());
            PyErr::warn(py, &py.get_type::<pyo3::exceptions::PyUserWarning>(), &std::ffi::CString::new(message)?, 1)?;
        }
        let config = ckpt.config().clone();
        if config.algorithm != algorithm {
            let (have, want) = (algo_name(config.algorithm).to_uppercase(), algo_name(algorithm).to_uppercase());
            return Err(PyValueError::new_err(format!(
                "{} holds a {have} agent, not a {want} one: load it with gac.{have}.load",
                path.display()
            )));
        }
        let env_id = ckpt.env_id().map_err(config_error)?.to_string();
        let (env, eval_env) = match env {
            Some(env) => super::envs_for(py, env)?,
            None => (super::env_by_id(py, &env_id)?, super::env_by_id(py, &env_id)?),
        };
        Self::build(config, env, eval_env, Some(&ckpt))
    }

    fn step(&self) -> u64 {
        each!(&self.trainer, t => t.step())
    }

    fn env_id(&self) -> String {
        each!(&self.trainer, t => t.env().id().to_string())
    }

    fn dims(&self) -> (usize, usize) {
        each!(&self.trainer, t => (t.agent.obs_dim(), t.agent.act_dim()))
    }

    fn save(&self, path: &Path, contents: checkpoint::Contents) -> Result<(), String> {
        each!(&self.trainer, t => checkpoint::save_with(path, t, &self.config, contents)).map_err(|e| e.to_string())
    }

    /// Actions in the env's bounds for `rows` observations.
    fn predict(&mut self, obs: &[f32], rows: usize, deterministic: bool) -> Vec<f32> {
        let (_, ad) = self.dims();
        let mut unit = vec![0.0f32; rows * ad];
        let mut out = vec![0.0f32; rows * ad];
        let mut row = vec![0.0f64; ad];
        each!(&mut self.trainer, t => {
            if rows > 0 {
                t.agent.predict(obs, rows, deterministic, &mut unit);
            }
            let space = t.env().action_space().clone();
            for (u, o) in unit.chunks_exact(ad).zip(out.chunks_exact_mut(ad)) {
                space.from_unit(u, &mut row);
                // The bounds come from float32 spaces (MuJoCo's), so rounding to f32 stays inside.
                for (o, &r) in o.iter_mut().zip(&row) {
                    *o = r as f32;
                }
            }
        });
        out
    }

    fn learn(&mut self, steps: u64, progress_bar: bool, poller: &mut Poller) -> Result<Learned, TrainError> {
        let evaluations = &mut self.evaluations;
        each!(&mut self.trainer, t => learn(t, steps, progress_bar, poller, evaluations))
    }

    fn evaluate(&mut self, episodes: usize) -> Result<f64, TrainError> {
        each!(&mut self.trainer, t => t.evaluate(episodes)).map(|r| r.mean_return)
    }
}

fn learn<A: Agent>(
    trainer: &mut Trainer<A>,
    steps: u64,
    progress_bar: bool,
    poller: &mut Poller,
    evaluations: &mut Vec<(u64, f64)>,
) -> Result<Learned, TrainError> {
    let start = trainer.step();
    let until = start.saturating_add(steps);
    let target = if progress_bar { ProgressDrawTarget::stderr_with_hz(4) } else { ProgressDrawTarget::hidden() };
    let bar = ProgressBar::with_draw_target(Some(steps), target);
    bar.set_style(crate::runner::progress_style());
    let mut level = Interrupt::None;
    let result = trainer.run(until, &mut |ev| {
        match ev {
            Event::Update { step, .. } => {
                bar.set_position(step - start);
                level = level.max(poller.poll(false));
            }
            Event::EpisodeEnd { step, .. } => {
                bar.set_position(step - start);
                level = level.max(poller.poll(true));
                if level >= Interrupt::AtEpisodeEnd {
                    return ControlFlow::Break(());
                }
            }
            Event::Eval { step, result } => {
                evaluations.push((*step, result.mean_return));
                bar.set_message(format!("{:.1}", result.mean_return));
            }
        }
        if level >= Interrupt::Now {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    });
    bar.abandon();
    match result {
        Err(e) => Err(e),
        Ok(()) if trainer.step() < until => Ok(Learned::Interrupted),
        Ok(()) => Ok(Learned::Done),
    }
}

/// Takes the model's lock without the GIL (see the module's comment).
fn lock(model: &Mutex<Model>) -> MutexGuard<'_, Model> {
    model.lock().unwrap_or_else(|e| e.into_inner())
}

/// Runs `f` on the model without the GIL. A panic inside (a bug in gac, never the user's input)
/// becomes a RuntimeError instead of crossing into Python, and marks the model unusable, since
/// its state may be half-updated; later calls say so, and a saved checkpoint still loads.
fn with_model<R>(
    py: Python<'_>,
    model: &Mutex<Model>,
    call: &str,
    f: impl FnOnce(&mut Model) -> R + Send,
) -> PyResult<R>
where
    R: Send,
{
    py.detach(|| {
        let mut m = lock(model);
        if let Some(why) = &m.broken {
            return Err(format!(
                "this model is unusable: {why}. Load a saved model (`load`) to continue; `{call}` was not run"
            ));
        }
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&mut m))) {
            Ok(r) => Ok(r),
            Err(payload) => {
                let message = super::panic_message(payload.as_ref());
                let why = format!(
                    "an internal error in gac (a bug: please report it) stopped `{call}` after {} steps: {message}",
                    m.step()
                );
                m.broken = Some(why.clone());
                Err(format!("{why}; the model refuses further calls, since its state may be half-updated"))
            }
        }
    })
    .map_err(PyRuntimeError::new_err)
}

/// A training or evaluation error as the fitting Python exception: ValueError for values the env
/// returned that break its contract, KeyboardInterrupt for a Ctrl-C that reached the env,
/// RuntimeError for the rest (an exception inside the env, an episode that never ends).
fn train_error(call: &str, e: &TrainError) -> PyErr {
    let message = format!("{call}: {e}");
    if e.is_bad_value() {
        PyValueError::new_err(message)
    } else if matches!(e.env_error(), Some(EnvError::Backend(m)) if m.starts_with("KeyboardInterrupt: ")) {
        PyKeyboardInterrupt::new_err(message)
    } else {
        PyRuntimeError::new_err(message)
    }
}

/// Reads an observation or a batch as f32 rows, refusing wrong shapes and non-finite values.
fn observations(py: Python<'_>, obs: &Bound<'_, PyAny>, obs_dim: usize) -> PyResult<(Vec<f32>, usize, bool)> {
    let numpy = py.import("numpy")?;
    let kwargs = PyDict::new(py);
    kwargs.set_item("dtype", numpy.getattr("float64")?)?;
    let array = numpy
        .call_method("ascontiguousarray", (obs,), Some(&kwargs))
        .map_err(|e| PyValueError::new_err(format!("predict: the observation is not a numeric array: {e}")))?;
    let array = array.cast_into::<PyArrayDyn<f64>>().map_err(|e| PyValueError::new_err(e.to_string()))?;
    let shape = array.shape().to_vec();
    let (rows, single) = match shape.as_slice() {
        [d] if *d == obs_dim => (1, true),
        [n, d] if *d == obs_dim => (*n, false),
        _ => {
            return Err(PyValueError::new_err(format!(
                "predict: expected one observation of shape ({obs_dim},) or a batch of shape (n, {obs_dim}), got shape \
                 {shape:?}"
            )))
        }
    };
    let readonly = array.readonly();
    let values = readonly.as_slice().map_err(|e| PyValueError::new_err(e.to_string()))?;
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "predict: the observation holds a non-finite value ({}) at flat index {i}",
            values[i]
        )));
    }
    Ok((values.iter().map(|&v| v as f32).collect(), rows, single))
}

/// A fresh temporary path for checkpoint bytes (pickling).
fn temp_path() -> PathBuf {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    std::env::temp_dir().join(format!("gac-pickle-{}-{nanos}-{n}.safetensors", std::process::id()))
}

/// Removes its file when dropped.
struct TempFile(PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// `learn` for either class: trains without the GIL, then raises what stopped it.
fn learn_py(py: Python<'_>, model: &Mutex<Model>, total_timesteps: u64, progress_bar: bool) -> PyResult<()> {
    let guard = SigintGuard::install(py)?;
    let mut poller = guard.poller();
    let result = with_model(py, model, "learn", |m| m.learn(total_timesteps, progress_bar, &mut poller));
    drop(guard);
    if let Some(e) = poller.pending.take() {
        return Err(e);
    }
    match result? {
        Ok(Learned::Done) => Ok(()),
        Ok(Learned::Interrupted) => {
            let step = py.detach(|| lock(model).step());
            Err(PyKeyboardInterrupt::new_err(format!(
                "gac: learn stopped at step {step}; the model holds that state, and learn() continues from it"
            )))
        }
        // A third Ctrl-C raises inside the env's step, which the trainer reports as an env error.
        Err(e) => Err(train_error("learn", &e)),
    }
}

fn predict_py<'py>(
    py: Python<'py>,
    model: &Mutex<Model>,
    obs: &Bound<'py, PyAny>,
    deterministic: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let (od, ad) = py.detach(|| lock(model).dims());
    let (obs, rows, single) = observations(py, obs, od)?;
    let actions = with_model(py, model, "predict", |m| m.predict(&obs, rows, deterministic))?;
    let array = PyArray1::from_vec(py, actions);
    if single {
        Ok(array.into_any())
    } else {
        Ok(array.reshape([rows, ad])?.into_any())
    }
}

fn save_py(py: Python<'_>, model: &Mutex<Model>, path: &Path, contents: checkpoint::Contents) -> PyResult<()> {
    with_model(py, model, "save", |m| m.save(path, contents))?.map_err(PyOSError::new_err)
}

fn checkpoint_bytes<'py>(py: Python<'py>, model: &Mutex<Model>) -> PyResult<Bound<'py, PyBytes>> {
    let file = TempFile(temp_path());
    save_py(py, model, &file.0, checkpoint::Contents::Everything)?;
    let bytes = std::fs::read(&file.0).map_err(|e| PyOSError::new_err(format!("{}: {e}", file.0.display())))?;
    Ok(PyBytes::new(py, &bytes))
}

/// Unpickles a model: `(algorithm, checkpoint bytes)` from `__reduce__`, its env made again from
/// the stored env id.
#[pyfunction]
#[pyo3(name = "_from_checkpoint_bytes")]
pub(crate) fn from_checkpoint_bytes(py: Python<'_>, algorithm: &str, data: &[u8]) -> PyResult<Py<PyAny>> {
    let file = TempFile(temp_path());
    std::fs::write(&file.0, data).map_err(|e| PyOSError::new_err(format!("{}: {e}", file.0.display())))?;
    match algorithm {
        "gac" => {
            Ok(Py::new(py, PyGac { inner: Mutex::new(Model::restore(py, Algorithm::Gac, &file.0, None)?) })?.into_any())
        }
        "td3" => {
            Ok(Py::new(py, PyTd3 { inner: Mutex::new(Model::restore(py, Algorithm::Td3, &file.0, None)?) })?.into_any())
        }
        "sac" => {
            Ok(Py::new(py, PySac { inner: Mutex::new(Model::restore(py, Algorithm::Sac, &file.0, None)?) })?.into_any())
        }
        other => Err(PyValueError::new_err(format!("unknown algorithm `{other}` in a pickled gac model"))),
    }
}

/// One Python class per algorithm, with the same methods.
macro_rules! agent_class {
    ($rust:ident, $name:literal, $algo:expr, $algo_name:literal, $doc:literal) => {
        #[doc = $doc]
        #[pyclass(module = "gac._gac", name = $name)]
        pub(crate) struct $rust {
            inner: Mutex<Model>,
        }

        #[pymethods]
        impl $rust {
            /// Builds the agent and its envs. `env`: a gymnasium id (the MuJoCo v5 family, ...) or
            /// a pure-Rust id (`Pendulum-v1`, ...), or a gymnasium environment object with Box
            /// spaces (a second copy of it is made for evaluation). `preset`: `"fast"`,
            /// `"paper"` (both with the env's per-task settings where it is one of the paper's
            /// six tasks), `"reference"`, or a per-task name (`"paper-walker2d"`). `seed` drives networks, exploration, replay sampling and env resets.
            /// `**overrides`: config fields by name (`batch_size=32`, `actor_lr=1e-4`,
            /// `warmup_steps=1000`, `gac.samples=16` through `**{...}`); an unknown name is a
            /// ValueError listing the valid ones.
            #[new]
            #[pyo3(signature = (env, preset = "fast", seed = 0, **overrides))]
            fn new(
                py: Python<'_>,
                env: &Bound<'_, PyAny>,
                preset: &str,
                seed: u64,
                overrides: Option<&Bound<'_, PyDict>>,
            ) -> PyResult<Self> {
                Ok(Self { inner: Mutex::new(Model::new(py, $algo, env, preset, seed, overrides)?) })
            }

            /// Trains for `total_timesteps` more environment steps (a later call continues, as
            /// with Stable-Baselines3's `reset_num_timesteps=False`) and returns self. The GIL is
            /// released while Rust updates the agent, and taken only for the env's steps.
            /// KeyboardInterrupt: the first press stops at the end of the episode, the second
            /// after the current step; either way the model keeps a consistent state and
            /// KeyboardInterrupt is raised. Evaluations (the config's `eval_every`) are kept in
            /// `evaluations`.
            #[pyo3(signature = (total_timesteps, progress_bar = false))]
            fn learn(slf: Bound<'_, Self>, total_timesteps: u64, progress_bar: bool) -> PyResult<Bound<'_, Self>> {
                learn_py(slf.py(), &slf.borrow().inner, total_timesteps, progress_bar)?;
                Ok(slf)
            }

            /// Stable-Baselines3's `predict`: `(actions, None)` for one observation (shape
            /// `(obs_dim,)`, giving `(act_dim,)`) or a batch (`(n, obs_dim)`, giving
            /// `(n, act_dim)`), as float32 within the env's action bounds, so that SB3's
            /// `evaluate_policy(model, env)` works on a gac model. `state` and `episode_start`
            /// are accepted and ignored (gac's policies are not recurrent); the second value is
            /// always None. `deterministic` (SB3's default, False): a sample of the policy
            /// (GAC's quantile actor, SAC's squashed Gaussian); True: its point action (GAC: the
            /// per-dimension median, SAC: tanh of the mean); TD3's actor gives its output either
            /// way, as in SB3. A wrong shape or a non-finite value is a ValueError.
            #[pyo3(signature = (observation, state = None, episode_start = None, deterministic = false))]
            fn predict<'py>(
                &self,
                py: Python<'py>,
                observation: &Bound<'py, PyAny>,
                state: Option<&Bound<'py, PyAny>>,
                episode_start: Option<&Bound<'py, PyAny>>,
                deterministic: bool,
            ) -> PyResult<(Bound<'py, PyAny>, Py<PyAny>)> {
                let _ = (state, episode_start);
                Ok((predict_py(py, &self.inner, observation, deterministic)?, py.None()))
            }

            /// Mean return of `n_episodes` episodes of the deterministic policy on the evaluation
            /// env, with the same reset seeds as the evaluations during training; changes no
            /// training state.
            #[pyo3(signature = (n_episodes = 10))]
            fn evaluate(&self, py: Python<'_>, n_episodes: usize) -> PyResult<f64> {
                with_model(py, &self.inner, "evaluate", |m| m.evaluate(n_episodes))?
                    .map_err(|e| train_error("evaluate", &e))
            }

            /// Panics inside a model call, for the test that a panic becomes a RuntimeError and
            /// the model then refuses work. Not part of the API.
            fn _panic_for_tests(&self, py: Python<'_>) -> PyResult<()> {
                with_model(py, &self.inner, "_panic_for_tests", |_| -> () {
                    panic!("a panic raised on purpose by _panic_for_tests")
                })
            }

            /// Writes everything needed to continue bit-identically (networks, optimiser state,
            /// replay buffer, counters, config) to `path`, atomically: a gac checkpoint, the same
            /// format as the example's `checkpoint.safetensors`. `weights_only`: without the
            /// replay buffer and the episode in progress (most of a long run's checkpoint), for
            /// sharing a policy; it loads the same way, and training from it starts with an empty replay
            /// buffer.
            #[pyo3(signature = (path, weights_only = false))]
            fn save(&self, py: Python<'_>, path: PathBuf, weights_only: bool) -> PyResult<()> {
                let contents =
                    if weights_only { checkpoint::Contents::WeightsOnly } else { checkpoint::Contents::Everything };
                save_py(py, &self.inner, &path, contents)
            }

            /// Loads a model saved with `save` (or an example run's `checkpoint.safetensors`).
            /// `env`: None makes the checkpoint's env again by its id; otherwise an id or an env
            /// object as in the constructor, which must have the same id.
            #[staticmethod]
            #[pyo3(signature = (path, env = None))]
            fn load(py: Python<'_>, path: PathBuf, env: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
                Ok(Self { inner: Mutex::new(Model::restore(py, $algo, &path, env)?) })
            }

            /// Pickles through the checkpoint bytes; unpickling makes the env again by its id.
            fn __reduce__<'py>(
                slf: &Bound<'py, Self>,
            ) -> PyResult<(Bound<'py, PyAny>, (&'static str, Bound<'py, PyBytes>))> {
                let py = slf.py();
                let restore = py.import("gac._gac")?.getattr("_from_checkpoint_bytes")?;
                Ok((restore, ($algo_name, checkpoint_bytes(py, &slf.borrow().inner)?)))
            }

            /// Environment steps trained so far.
            #[getter]
            fn num_timesteps(&self, py: Python<'_>) -> u64 {
                py.detach(|| lock(&self.inner).step())
            }

            /// The id of the training env.
            #[getter]
            fn env_id(&self, py: Python<'_>) -> String {
                py.detach(|| lock(&self.inner).env_id())
            }

            /// The whole configuration, as a dict of sections (`train`, `gac`, `td3`, `sac`).
            #[getter]
            fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
                let config = py.detach(|| lock(&self.inner).config.clone());
                let value = serde_json::to_value(&config).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
                super::from_json(py, &value)
            }

            /// `(step, mean evaluation return)` of the evaluations run by this object's `learn`
            /// calls (not saved in checkpoints).
            #[getter]
            fn evaluations(&self, py: Python<'_>) -> Vec<(u64, f64)> {
                py.detach(|| lock(&self.inner).evaluations.clone())
            }

            fn __repr__(&self, py: Python<'_>) -> String {
                let (id, step) = py.detach(|| {
                    let m = lock(&self.inner);
                    (m.env_id(), m.step())
                });
                format!("{}(env={id:?}, num_timesteps={step})", $name)
            }

            #[classattr]
            fn algorithm() -> &'static str {
                $algo_name
            }
        }
    };
}

agent_class!(
    PyGac,
    "GAC",
    Algorithm::Gac,
    "gac",
    "The Generative Actor Critic (Tessler, Tennenholtz & Mannor, NeurIPS 2019): an autoregressive \
     implicit-quantile actor trained towards the critic's better actions, with twin critics and a value \
     network."
);

agent_class!(
    PyTd3,
    "TD3",
    Algorithm::Td3,
    "td3",
    "TD3 (Fujimoto et al. 2018), the baseline of the GAC paper, with the same API as gac.GAC."
);

agent_class!(
    PySac,
    "SAC",
    Algorithm::Sac,
    "sac",
    "SAC (Haarnoja et al. 2018) with the learned entropy temperature, as Stable-Baselines3 runs it by \
     default, with the same API as gac.GAC."
);
