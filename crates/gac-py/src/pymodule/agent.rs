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
use gac_core::env::{BoxSpace, Env, EnvError};
use gac_core::gac::Gac;
use gac_core::sac::Sac;
use gac_core::td3::Td3;
use gac_core::trainer::{Event, TrainError, Trainer};
use indicatif::ProgressBar;
use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{
    PyFileNotFoundError, PyKeyboardInterrupt, PyOSError, PyRuntimeError, PyTypeError, PyValueError,
};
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
    /// When this object was made or loaded: the clock of the episodes' `t` in the callbacks'
    /// `infos`, as SB3's Monitor counts from its env's creation, across `learn` calls.
    created: std::time::Instant,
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
        env_kwargs: Option<&Bound<'_, PyDict>>,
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
        config.train.env_kwargs = super::env_kwargs_from(env_kwargs)?;
        config.validate().map_err(config_error)?;
        let (made, eval_env) = super::envs_for(py, env, &config.train.env_kwargs)?;
        config.train.env_spec = super::env_spec_of(py, env);
        Self::build(config, made, eval_env, None)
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
        Ok(Self { trainer, config, evaluations: Vec::new(), broken: None, created: std::time::Instant::now() })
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
        let mut config = ckpt.config().clone();
        if config.algorithm != algorithm {
            let (have, want) = (algo_name(config.algorithm).to_uppercase(), algo_name(algorithm).to_uppercase());
            return Err(PyValueError::new_err(format!(
                "{} holds a {have} agent, not a {want} one: load it with gac.{have}.load",
                path.display()
            )));
        }
        let env_id = ckpt.env_id().map_err(config_error)?.to_string();
        // An env object given here is used as it was made; an id gets the stored arguments.
        // An env object made at construction comes back from its recorded spec (wrappers and all).
        let kwargs = &config.train.env_kwargs;
        let (made, eval_env) = match env {
            Some(env) if env.is_instance_of::<pyo3::types::PyString>() => super::envs_for(py, env, kwargs)?,
            Some(env) => super::envs_for(py, env, &toml::Table::new())?,
            None if !config.train.env_spec.is_empty() => super::envs_from_spec(py, &config.train.env_spec, &env_id)?,
            None => (super::env_by_id(py, &env_id, kwargs)?, super::env_by_id(py, &env_id, kwargs)?),
        };
        if let Some(env) = env {
            config.train.env_spec = super::env_spec_of(py, env);
        }
        Self::build(config, made, eval_env, Some(&ckpt))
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

    /// The training env's observation and action spaces.
    fn spaces(&self) -> (BoxSpace, BoxSpace) {
        each!(&self.trainer, t => (t.env().observation_space().clone(), t.env().action_space().clone()))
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

    fn learn_until(&mut self, until: u64, run: &mut LearnRun, poller: &mut Poller) -> Result<Learned, TrainError> {
        let evaluations = &mut self.evaluations;
        each!(&mut self.trainer, t => learn_until(t, until, run, poller, evaluations))
    }

    /// Evaluation episodes on a recording env of the same id and arguments, or of the env
    /// object's recorded spec (RecordVideo).
    fn record_video(
        &mut self,
        folder: &Path,
        prefix: &str,
        episodes: usize,
    ) -> Result<gac_core::trainer::EvalResult, String> {
        let spec = &self.config.train.env_spec;
        if spec == super::UNRECORDED {
            return Err(format!(
                "the videos come from a new env, and this model's env object ({}) is one gymnasium cannot make again \
                 from a spec (no registration, or a wrapper that does not record its arguments); wrap your env in \
                 gymnasium.wrappers.RecordVideo and step it with predict() instead",
                self.env_id()
            ));
        }
        let (id, kwargs) = (self.env_id(), &self.config.train.env_kwargs);
        each!(&mut self.trainer, t => crate::runner::record_evaluation(t, &id, kwargs, spec, folder, prefix, episodes))
    }

    /// Every tensor the agent checkpoints, `(name, shape, values)` in name order: networks,
    /// targets and Adam moments, under their PyTorch `state_dict` names.
    fn parameters(&self) -> Result<Vec<NamedTensor>, String> {
        let mut w = gac_nn::io::TensorWriter::new();
        each!(&self.trainer, t => t.agent.write_checkpoint("", &mut w));
        let bytes = w.to_bytes().map_err(|e| e.to_string())?;
        let f =
            gac_nn::io::TensorFile::from_bytes("the agent's parameters".into(), bytes).map_err(|e| e.to_string())?;
        let mut names: Vec<&str> = f.names().collect();
        names.sort_unstable();
        names
            .into_iter()
            .map(|name| {
                let shape = f.shape(name).unwrap_or(&[]).to_vec();
                // A diverged model's NaNs are what its user wants to see.
                let values = f.get_raw::<f32>(name, None).map_err(|e| e.to_string())?;
                Ok((name.to_string(), shape, values))
            })
            .collect()
    }

    /// Whether `mean_return`, the latest of `evaluations`, beats every earlier one.
    fn is_best_evaluation(&self, mean_return: f64) -> bool {
        let earlier = &self.evaluations[..self.evaluations.len().saturating_sub(1)];
        earlier.iter().all(|&(_, r)| mean_return > r)
    }

    fn evaluate(&mut self, episodes: usize) -> Result<f64, TrainError> {
        each!(&mut self.trainer, t => t.evaluate(episodes)).map(|r| r.mean_return)
    }
}

/// A tensor of `get_parameters()`: its name, shape and values.
type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// One `learn` call's state across the stretches it trains between callback calls.
struct LearnRun {
    bar: ProgressBar,
    /// The step the call started at, for the progress bar.
    start: u64,
    /// End a stretch right after an evaluation (so that the callback sees it).
    stop_at_eval: bool,
    level: Interrupt,
    /// Whether the last stretch stopped for a Ctrl-C (or a signal handler's exception).
    interrupted: bool,
    /// The latest finished training episode `(return, length)`.
    last_episode: Option<(f64, u64)>,
    /// Whether a training episode ended during the last stretch (SB3's `dones`).
    episode_ended: bool,
    /// The latest training step's action (the env's units) and reward, and whether the latest
    /// episode to end was truncated without terminating (SB3's `actions`, `rewards` and
    /// `TimeLimit.truncated`).
    last_action: Vec<f64>,
    last_reward: f64,
    last_truncated: bool,
    /// The latest training step's observation, as the agent stores it (f32; SB3's `new_obs`),
    /// and the last observation of the latest episode to end (its `terminal_observation`).
    last_obs: Vec<f32>,
    terminal_obs: Vec<f32>,
    /// The model's [`Model::created`], for the episodes' `t` in `infos`.
    created: std::time::Instant,
    /// The mean return of an evaluation at the stretch's last step.
    evaluated: Option<f64>,
    /// `tensorboard_log`: the event file and the episode's update statistics so far.
    tensorboard: Option<LearnTensorboard>,
}

/// `learn(tensorboard_log=...)`: the runner's TensorBoard scalars, with its names (CleanRL's),
/// per episode and per evaluation.
struct LearnTensorboard {
    writer: crate::tensorboard::EventWriter,
    /// `(statistic, sum, count)` over the episode in progress.
    sums: Vec<(&'static str, f64, u64)>,
    since: (u64, std::time::Instant),
    error: Option<String>,
}

impl LearnTensorboard {
    fn update(&mut self, stats: &gac_core::agent::UpdateStats) {
        for &(name, v) in stats.values.iter().filter(|(_, v)| v.is_finite()) {
            match self.sums.iter_mut().find(|s| s.0 == name) {
                Some(s) => (s.1, s.2) = (s.1 + v, s.2 + 1),
                None => self.sums.push((name, v, 1)),
            }
        }
    }

    fn write(&mut self, step: u64, values: &[(&str, f64)]) {
        if self.error.is_none() {
            if let Err(e) = self.writer.scalars(step, values).and_then(|()| self.writer.flush()) {
                self.error = Some(format!("learn: writing {}: {e}", self.writer.path().display()));
            }
        }
    }

    fn episode(&mut self, step: u64, ret: f64, length: u64) {
        let seconds = self.since.1.elapsed().as_secs_f64().max(1e-6);
        let sps = step.saturating_sub(self.since.0) as f64 / seconds;
        self.since = (step, std::time::Instant::now());
        let means = self.sums.iter().map(|s| (s.0, s.1 / s.2 as f64));
        let values = crate::tensorboard::episode_scalars(ret, length, sps, means);
        let values: Vec<(&str, f64)> = values.iter().map(|(t, v)| (t.as_str(), *v)).collect();
        self.write(step, &values);
        self.sums.clear();
    }
}

/// Trains until step `until`, a callback's next call or an interrupt, whichever comes first.
fn learn_until<A: Agent>(
    trainer: &mut Trainer<A>,
    until: u64,
    run: &mut LearnRun,
    poller: &mut Poller,
    evaluations: &mut Vec<(u64, f64)>,
) -> Result<Learned, TrainError> {
    run.evaluated = None;
    run.episode_ended = false;
    let LearnRun {
        bar,
        start,
        stop_at_eval,
        level,
        interrupted,
        last_episode,
        episode_ended,
        last_action,
        last_reward,
        last_truncated,
        last_obs,
        terminal_obs,
        evaluated,
        tensorboard,
        ..
    } = run;
    let result = trainer.run(until, &mut |ev| {
        match ev {
            Event::Step { action, obs, reward, terminated, truncated, .. } => {
                last_action.clear();
                last_action.extend_from_slice(action);
                last_obs.clear();
                last_obs.extend(obs.iter().map(|&v| v as f32));
                *last_reward = *reward;
                if *terminated || *truncated {
                    *last_truncated = *truncated && !*terminated;
                    terminal_obs.clone_from(last_obs);
                }
            }
            Event::Update { step, stats, .. } => {
                bar.set_position(step - *start);
                if let Some(tb) = tensorboard.as_mut() {
                    tb.update(stats);
                }
                *level = (*level).max(poller.poll(false));
            }
            Event::EpisodeEnd { step, ret, length, .. } => {
                bar.set_position(step - *start);
                *last_episode = Some((*ret, *length));
                *episode_ended = true;
                if let Some(tb) = tensorboard.as_mut() {
                    tb.episode(*step, *ret, *length);
                }
                *level = (*level).max(poller.poll(true));
                if *level >= Interrupt::AtEpisodeEnd {
                    *interrupted = true;
                    return ControlFlow::Break(());
                }
            }
            Event::Eval { step, result } => {
                if let Some(tb) = tensorboard.as_mut() {
                    tb.write(*step, &[("eval/mean_return", result.mean_return)]);
                }
                evaluations.push((*step, result.mean_return));
                *evaluated = Some(result.mean_return);
                bar.set_message(format!("{:.1}", result.mean_return));
                if *stop_at_eval {
                    return ControlFlow::Break(());
                }
            }
        }
        if *level >= Interrupt::Now {
            *interrupted = true;
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    });
    match result {
        Err(e) => Err(e),
        Ok(()) if *interrupted => Ok(Learned::Interrupted),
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
    let message = match e.diverged_at() {
        Some(_) => format!("{call}: the agent diverged: {e}"),
        None => format!("{call}: {e}"),
    };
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

/// A `learn` callback: a callable given a dict of locals, or an object with Stable-Baselines3's
/// `BaseCallback` methods (`init_callback`, `on_training_start`, `update_locals`, `on_step`,
/// `on_training_end`), or a list of either.
enum Callback {
    Function(Py<PyAny>),
    Sb3(Py<PyAny>),
}

impl Callback {
    fn from_python(callback: &Bound<'_, PyAny>) -> PyResult<Vec<Self>> {
        if callback.is_none() {
            return Ok(Vec::new());
        }
        if let Ok(list) = callback.cast::<pyo3::types::PyList>() {
            let mut all = Vec::new();
            for item in list.iter() {
                all.extend(Self::from_python(&item)?);
            }
            return Ok(all);
        }
        let has = |name: &str| callback.hasattr(name).unwrap_or(false);
        if has("on_step") && has("init_callback") && has("update_locals") {
            Ok(vec![Self::Sb3(callback.clone().unbind())])
        } else if callback.is_callable() {
            Ok(vec![Self::Function(callback.clone().unbind())])
        } else {
            Err(PyValueError::new_err(format!(
                "learn: callback must be a callable taking a dict of locals, a Stable-Baselines3 BaseCallback, or a \
                 list of them; got {}",
                callback.get_type().name()?
            )))
        }
    }

    fn start(&self, py: Python<'_>, model: &Bound<'_, PyAny>, locals: &Bound<'_, PyDict>) -> PyResult<()> {
        if let Self::Sb3(cb) = self {
            let cb = cb.bind(py);
            cb.call_method1("init_callback", (model,))?;
            cb.call_method1("on_training_start", (locals, PyDict::new(py)))?;
        }
        Ok(())
    }

    /// Whether training goes on: a function's `False` (or another false value but None) stops,
    /// as does `on_step()` returning False.
    fn call(&self, py: Python<'_>, locals: &Bound<'_, PyDict>) -> PyResult<bool> {
        let verdict = match self {
            Self::Function(f) => f.bind(py).call1((locals,))?,
            Self::Sb3(cb) => {
                let cb = cb.bind(py);
                cb.call_method1("update_locals", (locals,))?;
                cb.call_method0("on_step")?
            }
        };
        Ok(verdict.is_none() || verdict.is_truthy()?)
    }

    fn end(&self, py: Python<'_>) -> PyResult<()> {
        if let Self::Sb3(cb) = self {
            cb.bind(py).call_method0("on_training_end")?;
        }
        Ok(())
    }
}

/// The dict a callback sees (SB3 calls these `locals`). `dones`, `rewards`, `actions`, `new_obs`
/// and `infos` are SB3's for one env: whether an episode ended since the previous call (at its
/// step when `callback_every` is 1), the latest step's reward, action and observation, and at an
/// episode's end its Monitor-style `{"episode": {"r", "l", "t"}}` and `terminal_observation`,
/// with `TimeLimit.truncated` at every call. Unlike a VecEnv's, `new_obs` after a step that ended
/// its episode is the terminal observation too: gac resets the env at the next step, not in this one.
fn callback_locals<'py>(
    py: Python<'py>,
    model: &Bound<'py, PyAny>,
    step: u64,
    total: u64,
    run: &LearnRun,
) -> PyResult<Bound<'py, PyDict>> {
    let locals = PyDict::new(py);
    locals.set_item("self", model)?;
    locals.set_item("model", model)?;
    locals.set_item("num_timesteps", step)?;
    locals.set_item("total_timesteps", total)?;
    locals.set_item("episode_return", run.last_episode.map(|e| e.0))?;
    locals.set_item("episode_length", run.last_episode.map(|e| e.1))?;
    locals.set_item("eval_return", run.evaluated)?;
    locals.set_item("dones", PyArray1::from_slice(py, &[run.episode_ended]))?;
    locals.set_item("rewards", PyArray1::from_slice(py, &[run.last_reward as f32]))?;
    if !run.last_action.is_empty() {
        let actions = PyArray1::from_slice(py, &run.last_action).reshape([1, run.last_action.len()])?;
        locals.set_item("actions", actions)?;
    }
    let info = PyDict::new(py);
    if !run.last_obs.is_empty() {
        locals.set_item("new_obs", PyArray1::from_slice(py, &run.last_obs).reshape([1, run.last_obs.len()])?)?;
    }
    if run.episode_ended {
        info.set_item("terminal_observation", PyArray1::from_slice(py, &run.terminal_obs))?;
    }
    info.set_item("TimeLimit.truncated", run.episode_ended && run.last_truncated)?;
    if let (true, Some((ret, length))) = (run.episode_ended, run.last_episode) {
        let episode = PyDict::new(py);
        episode.set_item("r", ret)?;
        episode.set_item("l", length)?;
        episode.set_item("t", (run.created.elapsed().as_secs_f64() * 1e6).round() / 1e6)?;
        info.set_item("episode", episode)?;
    }
    locals.set_item("infos", pyo3::types::PyList::new(py, [info])?)?;
    Ok(locals)
}

/// `learn`'s step count: an int, or a float with a whole value (SB3's call sites pass `1e5`).
fn whole_steps(total: &Bound<'_, PyAny>) -> PyResult<u64> {
    if let Ok(n) = total.extract::<u64>() {
        return Ok(n);
    }
    match total.extract::<f64>() {
        Ok(x) if x.is_finite() && x >= 0.0 && x.fract() == 0.0 && x <= u64::MAX as f64 => Ok(x as u64),
        _ => Err(PyTypeError::new_err(format!(
            "learn: total_timesteps must be a non-negative whole number of steps, got {}",
            total.repr().map(|r| r.to_string()).unwrap_or_else(|_| "?".into())
        ))),
    }
}

/// A seed for `seed=None` (SB3's "draw one"): from the clock and the process, recorded in the
/// model's config (`config["train"]["seed"]`), so the run can be repeated.
fn fresh_seed() -> u64 {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let mut x = (nanos as u64) ^ (u64::from(std::process::id()) << 32);
    // splitmix64's finaliser: neighbouring clocks give unrelated seeds.
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// `get_env()`'s stand-in (`gac._sb3_env`), or None without stable_baselines3.
/// `get_env()`'s stand-in (`gac._sb3_env`) with the model's own space objects, or None without
/// stable_baselines3.
fn sb3_env(py: Python<'_>, spaces: &(Py<PyAny>, Py<PyAny>), id: &str) -> PyResult<Py<PyAny>> {
    if py.import("stable_baselines3.common.vec_env").is_err() {
        return Ok(py.None());
    }
    let make = py.import("gac")?.getattr("_sb3_env")?;
    Ok(make.call1((spaces.0.clone_ref(py), spaces.1.clone_ref(py), id))?.unbind())
}

/// An SB3 Logger that writes nowhere, or None without stable_baselines3.
fn sb3_logger(py: Python<'_>) -> PyResult<Py<PyAny>> {
    let Ok(module) = py.import("stable_baselines3.common.logger") else {
        return Ok(py.None());
    };
    let kwargs = PyDict::new(py);
    kwargs.set_item("folder", py.None())?;
    kwargs.set_item("output_formats", pyo3::types::PyList::empty(py))?;
    Ok(module.getattr("Logger")?.call((), Some(&kwargs))?.unbind())
}

/// `learn` for every class: trains without the GIL in stretches between the callbacks' calls
/// (taken with the GIL and the model's lock free, so that a callback may `predict`, `save` or
/// `evaluate`), then raises what stopped it.
fn learn_py(
    model_obj: &Bound<'_, PyAny>,
    model: &Mutex<Model>,
    total_timesteps: u64,
    callback: &Bound<'_, PyAny>,
    callback_every: u64,
    progress_bar: bool,
    tensorboard_log: Option<&Path>,
    best_model_path: Option<&Path>,
) -> PyResult<()> {
    let py = model_obj.py();
    if callback_every == 0 {
        return Err(PyValueError::new_err("learn: callback_every must be at least 1 (environment steps)"));
    }
    let callbacks = Callback::from_python(callback)?;
    let (start, created) = py.detach(|| {
        let m = lock(model);
        (m.step(), m.created)
    });
    let until = start.saturating_add(total_timesteps);
    let (target, line_end) = super::progress::target(py, progress_bar);
    let bar = ProgressBar::with_draw_target(Some(total_timesteps), target);
    bar.set_style(crate::runner::progress_style());
    let tensorboard = match tensorboard_log {
        None => None,
        Some(dir) => Some(LearnTensorboard {
            writer: crate::tensorboard::EventWriter::create(dir, (start > 0).then_some(start)).map_err(|e| {
                PyOSError::new_err(format!("learn: creating a TensorBoard event file in {}: {e}", dir.display()))
            })?,
            sums: Vec::new(),
            since: (start, std::time::Instant::now()),
            error: None,
        }),
    };
    let mut run = LearnRun {
        bar,
        start,
        stop_at_eval: !callbacks.is_empty() || best_model_path.is_some(),
        level: Interrupt::None,
        tensorboard,
        interrupted: false,
        last_episode: None,
        episode_ended: false,
        last_action: Vec::new(),
        last_reward: 0.0,
        last_truncated: false,
        last_obs: Vec::new(),
        terminal_obs: Vec::new(),
        created,
        evaluated: None,
    };
    let locals = callback_locals(py, model_obj, start, total_timesteps, &run)?;
    for cb in &callbacks {
        cb.start(py, model_obj, &locals)?;
    }
    let guard = SigintGuard::install(py)?;
    let mut poller = guard.poller();
    let mut step = start;
    let outcome = loop {
        // The callbacks' calls fall every `callback_every` steps counted from this call's start.
        let next = if callbacks.is_empty() {
            until
        } else {
            until.min(start + ((step - start) / callback_every + 1) * callback_every)
        };
        let result = with_model(py, model, "learn", |m| {
            let r = m.learn_until(next, &mut run, &mut poller);
            let saved = match (best_model_path, run.evaluated) {
                (Some(path), Some(now)) if m.is_best_evaluation(now) => m
                    .save(path, checkpoint::Contents::WeightsOnly)
                    .map_err(|e| format!("learn: saving the best model: {e}")),
                _ => Ok(()),
            };
            (r, saved, m.step())
        });
        let (result, saved, now) = match result {
            Ok(r) => r,
            Err(e) => break Err(e),
        };
        if let Err(e) = saved {
            break Err(PyOSError::new_err(e));
        }
        if let Some(e) = run.tensorboard.as_mut().and_then(|tb| tb.error.take()) {
            break Err(PyOSError::new_err(e));
        }
        let took_steps = now > step;
        step = now;
        match result {
            Ok(Learned::Done) => {}
            other => break Ok(other),
        }
        // As SB3's on_step, only after a step (learn(0) takes none).
        if !callbacks.is_empty() && took_steps && (step == next || run.evaluated.is_some()) {
            let called = callback_locals(py, model_obj, step, total_timesteps, &run).and_then(|locals| {
                let mut go_on = true;
                for cb in &callbacks {
                    go_on &= cb.call(py, &locals)?;
                }
                Ok(go_on)
            });
            // A callback's exception ends the call as a stop does, the bar left at its step.
            match called {
                Ok(true) => {}
                Ok(false) => break Ok(Ok(Learned::Done)),
                Err(e) => break Err(e),
            }
        }
        if step >= until {
            break Ok(Ok(Learned::Done));
        }
    };
    run.bar.abandon();
    line_end.finish(py);
    // A first press asks for a stop at the episode's end; if the call's last step came first,
    // the press is still the user's: raise it rather than return as if nothing was pressed.
    let pressed = guard.presses() > 0;
    drop(guard);
    if let Some(e) = poller.pending.take() {
        return Err(e);
    }
    let result = match outcome? {
        Ok(Learned::Done) if pressed => Ok(Learned::Interrupted),
        other => other,
    };
    if matches!(result, Ok(Learned::Done)) {
        for cb in &callbacks {
            cb.end(py)?;
        }
    }
    match result {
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

/// Unpickles a model: `(algorithm, checkpoint bytes)` from `__reduce__`, its env made again as
/// `load` without an env makes it.
#[pyfunction]
#[pyo3(name = "_from_checkpoint_bytes")]
pub(crate) fn from_checkpoint_bytes(py: Python<'_>, algorithm: &str, data: &[u8]) -> PyResult<Py<PyAny>> {
    let file = TempFile(temp_path());
    std::fs::write(&file.0, data).map_err(|e| PyOSError::new_err(format!("{}: {e}", file.0.display())))?;
    match algorithm {
        "gac" => Ok(Py::new(py, PyGac::wrap(Model::restore(py, Algorithm::Gac, &file.0, None)?))?.into_any()),
        "td3" => Ok(Py::new(py, PyTd3::wrap(Model::restore(py, Algorithm::Td3, &file.0, None)?))?.into_any()),
        "sac" => Ok(Py::new(py, PySac::wrap(Model::restore(py, Algorithm::Sac, &file.0, None)?))?.into_any()),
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
            /// `get_env()`'s stand-in and `logger`, made on first use: one object each for the
            /// model's life, as SB3's are, so that what a callback records stays there.
            sb3_env: pyo3::sync::PyOnceLock<Py<PyAny>>,
            sb3_logger: pyo3::sync::PyOnceLock<Py<PyAny>>,
            /// `observation_space` and `action_space`, gymnasium Boxes made on first use.
            spaces: pyo3::sync::PyOnceLock<(Py<PyAny>, Py<PyAny>)>,
        }

        impl $rust {
            fn box_spaces(&self, py: Python<'_>) -> PyResult<&(Py<PyAny>, Py<PyAny>)> {
                self.spaces.get_or_try_init(py, || {
                    let (obs, act) = py.detach(|| lock(&self.inner).spaces());
                    let make = py.import("gac")?.getattr("_box")?;
                    let obs = make.call1((obs.low.clone(), obs.high.clone()))?.unbind();
                    Ok::<_, PyErr>((obs, make.call1((act.low.clone(), act.high.clone()))?.unbind()))
                })
            }

            fn wrap(model: Model) -> Self {
                Self {
                    inner: Mutex::new(model),
                    sb3_env: pyo3::sync::PyOnceLock::new(),
                    sb3_logger: pyo3::sync::PyOnceLock::new(),
                    spaces: pyo3::sync::PyOnceLock::new(),
                }
            }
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
            /// ValueError listing the valid ones. `env_kwargs`: a dict for
            /// `gymnasium.make(env, **env_kwargs)` (an id only), kept in the config and in saved
            /// models, so `load` makes the same env.
            #[new]
            #[pyo3(signature = (env, preset = "fast", seed = Some(super::Seed(0)), env_kwargs = None, **overrides))]
            fn new(
                py: Python<'_>,
                env: &Bound<'_, PyAny>,
                preset: &str,
                seed: Option<super::Seed>,
                env_kwargs: Option<&Bound<'_, PyDict>>,
                overrides: Option<&Bound<'_, PyDict>>,
            ) -> PyResult<Self> {
                let seed = seed.map_or_else(fresh_seed, |s| s.0);
                Ok(Self::wrap(Model::new(py, $algo, env, preset, seed, env_kwargs, overrides)?))
            }

            /// Trains for `total_timesteps` more environment steps and returns self. The GIL is
            /// released while Rust updates the agent, and taken only for the env's steps and the
            /// callback. `callback`: called every `callback_every` steps (counted from this
            /// call's start) and after every evaluation, once when both fall on a step; a
            /// callable gets a dict (`num_timesteps`, `total_timesteps`, `episode_return` and
            /// `episode_length` of the latest finished episode or None, `eval_return` of an
            /// evaluation at this step or None, SB3's `dones`, `rewards`, `actions`, `new_obs`
            /// and `infos` for one env (`infos[0]` has `TimeLimit.truncated`, and at an
            /// episode's end Monitor's `episode` {r, l, t}, t counted from the model's making or
            /// loading, and `terminal_observation`; `new_obs` after a step that ended its
            /// episode is that terminal observation, as gac resets at the next step), `model`),
            /// no call before a step is taken; a Stable-Baselines3 `BaseCallback`
            /// gets `init_callback(model)`, `on_training_start`, then `update_locals(dict)` and
            /// `on_step()` per call, and `on_training_end()`; a list of either is called in
            /// order. False from any stops training there (learn returns normally); the model's
            /// lock is free during the call, so it may `predict`, `evaluate` or `save`.
            /// `total_timesteps` may be a whole float (`1e5`). `log_interval` is accepted for SB3's
            /// call sites and ignored (gac logs every episode); `tb_log_name` names a subfolder of
            /// `tensorboard_log` for this call's event file, as SB3's run name does.
            /// `reset_num_timesteps` is accepted for SB3's call sites and changes nothing:
            /// `num_timesteps` is the agent's own step count, which drives its warm-up and
            /// evaluation schedule and its checkpoints, so both values train `total_timesteps`
            /// more steps from the model's state, as SB3's do. KeyboardInterrupt: the first press
            /// stops at the end of the episode, the second after the current step; either way
            /// the model keeps a consistent state and KeyboardInterrupt is raised. Evaluations
            /// (the config's `eval_every`) are kept in `evaluations`. `tensorboard_log`: a folder
            /// for a TensorBoard event file with the runner's names (`charts/episodic_return`,
            /// `eval/mean_return`, `losses/critic_loss`, ...; off by default, as in SB3).
            /// `best_model_path`: after each evaluation above every earlier one of this object's,
            /// the policy is saved there without the replay buffer (SB3's EvalCallback's best
            /// model; `load` it to `predict`).
            #[pyo3(signature = (
                total_timesteps, callback = None, log_interval = None, tb_log_name = None, reset_num_timesteps = true,
                progress_bar = false, callback_every = 1, tensorboard_log = None, best_model_path = None
            ))]
            #[allow(clippy::too_many_arguments)]
            fn learn<'py>(
                slf: Bound<'py, Self>,
                total_timesteps: &Bound<'py, PyAny>,
                callback: Option<Bound<'py, PyAny>>,
                log_interval: Option<&Bound<'py, PyAny>>,
                tb_log_name: Option<String>,
                reset_num_timesteps: bool,
                progress_bar: bool,
                callback_every: u64,
                tensorboard_log: Option<PathBuf>,
                best_model_path: Option<PathBuf>,
            ) -> PyResult<Bound<'py, Self>> {
                let _ = (reset_num_timesteps, log_interval);
                let total_timesteps = whole_steps(total_timesteps)?;
                let tensorboard_log = match (tensorboard_log, tb_log_name) {
                    (Some(dir), Some(name)) => Some(dir.join(name)),
                    (dir, _) => dir,
                };
                let none = slf.py().None().into_bound(slf.py());
                let callback = callback.unwrap_or(none);
                learn_py(
                    slf.as_any(),
                    &slf.borrow().inner,
                    total_timesteps,
                    &callback,
                    callback_every,
                    progress_bar,
                    tensorboard_log.as_deref(),
                    best_model_path.as_deref(),
                )?;
                Ok(slf)
            }

            /// Stable-Baselines3's `predict`: `(actions, None)` for one observation (shape
            /// `(obs_dim,)`, giving `(act_dim,)`) or a batch (`(n, obs_dim)`, giving
            /// `(n, act_dim)`), as float32 within the env's action bounds, so that SB3's
            /// `evaluate_policy(model, env)` works on a gac model. `state` and `episode_start`
            /// are accepted and ignored (gac's policies are not recurrent); the second value is
            /// always None. `deterministic` (SB3's default, False): a sample of the policy
            /// (GAC's quantile actor, SAC's squashed Gaussian); True: its evaluation action (GAC:
            /// the config's `gac.eval_policy`, by default the per-dimension median, random only
            /// with `sample` or `best_of_n`; SAC: tanh of the mean); TD3's actor gives its output
            /// either way, as in SB3. A wrong shape or a non-finite value is a ValueError.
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
                if n_episodes == 0 {
                    return Err(PyValueError::new_err("evaluate: n_episodes must be at least 1"));
                }
                with_model(py, &self.inner, "evaluate", |m| m.evaluate(n_episodes))?
                    .map_err(|e| train_error("evaluate", &e))
            }

            /// Records `n_episodes` evaluation episodes (the evaluations' seeds, the deterministic
            /// policy) as MP4 in `video_folder`, `<name_prefix>-episode-<i>.mp4` (default prefix
            /// `step<num_timesteps>`), with gymnasium's RecordVideo on a new env of this model's
            /// id and env_kwargs, or of an env object's recorded spec (`train.env_spec`);
            /// offscreen (MUJOCO_GL=egl unless set); needs moviepy. Returns `{"returns": [...],
            /// "lengths": [...], "files": [...]}`; changes no training state.
            #[pyo3(signature = (video_folder, n_episodes = 1, name_prefix = None))]
            fn record_video<'py>(
                &self,
                py: Python<'py>,
                video_folder: PathBuf,
                n_episodes: usize,
                name_prefix: Option<String>,
            ) -> PyResult<Bound<'py, PyDict>> {
                if n_episodes == 0 {
                    return Err(PyValueError::new_err("record_video: n_episodes must be at least 1"));
                }
                let id = py.detach(|| lock(&self.inner).env_id());
                if gac_core::envs::KNOWN_IDS.contains(&id.as_str()) {
                    return Err(PyValueError::new_err(format!(
                        "record_video: {id} is one of gac's pure-Rust envs, which do not render"
                    )));
                }
                crate::bridge::check_video_support()
                    .map_err(|e| PyValueError::new_err(e.replacen("--video", "record_video", 1)))?;
                let prefix = match name_prefix {
                    Some(p) => p,
                    None => format!("step{}", py.detach(|| lock(&self.inner).step())),
                };
                let result = with_model(py, &self.inner, "record_video", |m| m.record_video(&video_folder, &prefix, n_episodes))?
                    .map_err(|e| PyRuntimeError::new_err(format!("record_video: {e}")))?;
                let files: Vec<PathBuf> =
                    (0..n_episodes).map(|i| video_folder.join(format!("{prefix}-episode-{i}.mp4"))).collect();
                let report = PyDict::new(py);
                report.set_item("returns", result.returns)?;
                report.set_item("lengths", result.lengths)?;
                report.set_item("files", files)?;
                Ok(report)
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
            /// `env`: None makes the checkpoint's env again (by its id and `env_kwargs`, or for a
            /// model built on an env object from the gymnasium spec recorded then, wrappers
            /// included; an object gymnasium cannot make again is a ValueError asking for `env`);
            /// otherwise an id or an env object as in the constructor, which must have the same id.
            #[staticmethod]
            #[pyo3(signature = (path, env = None))]
            fn load(py: Python<'_>, path: PathBuf, env: Option<&Bound<'_, PyAny>>) -> PyResult<Self> {
                Ok(Self::wrap(Model::restore(py, $algo, &path, env)?))
            }

            /// Pickles through the checkpoint bytes; unpickling makes the env again by its id.
            fn __reduce__<'py>(
                slf: &Bound<'py, Self>,
            ) -> PyResult<(Bound<'py, PyAny>, (&'static str, Bound<'py, PyBytes>))> {
                let py = slf.py();
                let restore = py.import("gac._gac")?.getattr("_from_checkpoint_bytes")?;
                Ok((restore, ($algo_name, checkpoint_bytes(py, &slf.borrow().inner)?)))
            }

            /// Stable-Baselines3's `get_env()`, which its callbacks read: a one-env `DummyVecEnv`
            /// with the training env's spaces that stands in for it (gac's training env lives in
            /// Rust; stepping the stand-in raises, saying so); None without stable_baselines3.
            fn get_env(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
                let env = self.sb3_env.get_or_try_init(py, || {
                    sb3_env(py, self.box_spaces(py)?, &py.detach(|| lock(&self.inner).env_id()))
                })?;
                Ok(env.clone_ref(py))
            }

            /// Stable-Baselines3's `get_vec_normalize_env()` (EvalCallback asks): None, as gac
            /// normalises no observations.
            fn get_vec_normalize_env(&self, py: Python<'_>) -> Py<PyAny> {
                py.None()
            }

            /// A Stable-Baselines3 `Logger` with no output formats, for its callbacks (what
            /// they record goes nowhere; gac's own metrics go to `learn`'s `tensorboard_log`);
            /// None where stable_baselines3 is not installed.
            #[getter]
            fn logger(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
                Ok(self.sb3_logger.get_or_try_init(py, || sb3_logger(py))?.clone_ref(py))
            }

            /// The training env's observation space, as SB3's `observation_space`: a gymnasium
            /// `Box`, float32 (the agent's precision) where SB3 keeps the env's dtype (MuJoCo's
            /// float64).
            #[getter]
            fn observation_space(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
                Ok(self.box_spaces(py)?.0.clone_ref(py))
            }

            /// The training env's action space (SB3's `action_space`), in the env's units.
            #[getter]
            fn action_space(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
                Ok(self.box_spaces(py)?.1.clone_ref(py))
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

            /// Stable-Baselines3's `get_parameters()`, flat: every tensor of the agent as a
            /// float32 numpy copy under its PyTorch `state_dict` name (`actor.*`, `q1.*`,
            /// `target.*` or `*_target.*`, and the Adam moments `opt.*.exp_avg` or
            /// `*_opt.*.exp_avg`), as `save` writes them without the `agent.` prefix.
            fn get_parameters<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
                let tensors = with_model(py, &self.inner, "get_parameters", |m| m.parameters())?
                    .map_err(PyRuntimeError::new_err)?;
                let out = PyDict::new(py);
                for (name, shape, values) in tensors {
                    out.set_item(name, PyArray1::from_vec(py, values).reshape(shape)?)?;
                }
                Ok(out)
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
