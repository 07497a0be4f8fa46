//! A gymnasium environment as a gac [`Env`].
//!
//! Translation only: `reset(seed)` is gymnasium's `reset(seed=...)`, `step` returns gymnasium's
//! `terminated` and `truncated` as they are, observations and actions cross as float64 numpy
//! arrays (flattened; actions reshaped to the action space's shape). Every Python exception
//! becomes an [`EnvError::Backend`] carrying the exception's type and message, with the fix
//! spelled out where there is one (a missing package); a result outside gymnasium's API (not a
//! tuple, the wrong arity, an observation that is not numeric, a reward that is not a number: a
//! TypeError or ValueError while reading it) is an [`EnvError::Malformed`] saying what came back.
//! Messages of `reset` and `step` name the call but not the env: the trainer's errors add the env's
//! id, which role it plays, and the step. Nothing here panics.
//!
//! The env holds a `Py<PyAny>` and attaches to the interpreter for each call, so it is `Send`:
//! the trainer may move it to another thread. Wrap it in [`gac_core::env::Checked`] (as
//! [`make_env`] does) to turn a NaN in an observation into [`EnvError::NonFinite`].

use std::path::Path;

use gac_core::env::{BoxSpace, Checked, Env, EnvError, Step};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::exceptions::{PyImportError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

/// A gymnasium environment with Box observation and action spaces.
pub struct GymEnv {
    env: Py<PyAny>,
    numpy: Py<PyModule>,
    id: String,
    observation_space: BoxSpace,
    action_space: BoxSpace,
    /// The action space's shape (MuJoCo's are 1-D; others may not be).
    action_shape: Vec<usize>,
    /// Before the first reset and after an episode ended.
    needs_reset: bool,
    /// The action space's dtype where actions are cast to it before `step` (an env object whose
    /// space is not float64: its own `action_space.contains` checks would refuse float64).
    action_dtype: Option<Py<PyAny>>,
}

impl std::fmt::Debug for GymEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GymEnv")
            .field("id", &self.id)
            .field("observation_space", &self.observation_space)
            .field("action_space", &self.action_space)
            .finish_non_exhaustive()
    }
}

/// A Python thread state kept alive for the life of an OS thread that Python did not create.
///
/// Attaching from such a thread otherwise creates and destroys a thread state on every call
/// (`PyGILState_Ensure` / `PyGILState_Release` with a count back to zero), which costs about
/// 5 us per attach and roughly doubles the bridge's cost on a cheap env such as
/// InvertedPendulum-v5 (`examples/bridge_overhead.rs`). Holding one `PyGILState_Ensure` per
/// thread, with the GIL released, makes later attaches find the thread state and only take the
/// GIL.
struct KeptThreadState {
    gstate: pyo3::ffi::PyGILState_STATE,
    tstate: *mut pyo3::ffi::PyThreadState,
}

impl Drop for KeptThreadState {
    fn drop(&mut self) {
        // SAFETY: on the thread that made it (thread-local), which does not hold the GIL here
        // (it is dropped at thread exit, outside any attach); skipped once Python is gone.
        unsafe {
            if pyo3::ffi::Py_IsInitialized() != 0 {
                pyo3::ffi::PyEval_RestoreThread(self.tstate);
                pyo3::ffi::PyGILState_Release(self.gstate);
            }
        }
    }
}

thread_local! {
    static KEPT_THREAD_STATE: std::cell::RefCell<Option<KeptThreadState>> = const { std::cell::RefCell::new(None) };
}

/// Gives this thread a lasting Python thread state if it has none (see [`KeptThreadState`]).
fn keep_thread_state() {
    // SAFETY: these calls may be made from any thread once Python is initialised; the thread
    // has no thread state, so it holds no GIL, and the Ensure/SaveThread pair leaves it so.
    unsafe {
        use pyo3::ffi;
        if ffi::Py_IsInitialized() == 0 || !ffi::PyGILState_GetThisThreadState().is_null() {
            return;
        }
        let _ = KEPT_THREAD_STATE.try_with(|kept| {
            let mut kept = kept.borrow_mut();
            if kept.is_none() {
                let gstate = ffi::PyGILState_Ensure();
                let tstate = ffi::PyEval_SaveThread();
                *kept = Some(KeptThreadState { gstate, tstate });
            }
        });
    }
}

/// Runs `f` attached to the interpreter (starting it first in the embedded build), with
/// Python errors turned into [`EnvError::Backend`] messages prefixed by `context`.
pub(crate) fn with_python<R>(context: &str, f: impl FnOnce(Python<'_>) -> PyResult<R>) -> Result<R, EnvError> {
    #[cfg(feature = "embed")]
    crate::embed::ensure_initialized().map_err(|e| EnvError::Backend(format!("{context}: {e}")))?;
    keep_thread_state();
    Python::try_attach(|py| f(py).map_err(|e| python_error(py, context, &e))).unwrap_or_else(|| {
        Err(EnvError::Backend(format!(
            "{context}: the Python interpreter is not running (build with gac-py's `embed` feature to start it from Rust)"
        )))
    })
}

/// `context: Type: message` of a Python exception (no prefix for an empty context), with install
/// instructions for a missing package.
pub(crate) fn python_error(py: Python<'_>, context: &str, err: &PyErr) -> EnvError {
    let context = if context.is_empty() { String::new() } else { format!("{context}: ") };
    let value = err.value(py);
    let type_name = value.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "Exception".into());
    let message = value.str().map(|s| s.to_string()).unwrap_or_default();
    let executable = py
        .import("sys")
        .and_then(|sys| sys.getattr("executable"))
        .and_then(|e| e.extract::<String>())
        .unwrap_or_else(|_| "python".into());
    if err.is_instance_of::<PyImportError>(py) {
        let module: Option<String> = value.getattr("name").ok().and_then(|n| n.extract().ok());
        let top = module.as_deref().map(|m| m.split('.').next().unwrap_or(m).to_string());
        return EnvError::Backend(match top {
            Some(package) if crate::BRIDGE_PACKAGES.contains(&package.as_str()) => format!(
                "{context}the Python package `{package}` is missing for {executable} ({type_name}: {message}). {}",
                crate::install_hint(&executable)
            ),
            Some(package) => format!(
                "{context}the Python module `{package}` is missing for {executable} ({type_name}: {message}); \
                 install the package that provides it, e.g. `{executable} -m pip install {package}`"
            ),
            None => format!("{context}{type_name}: {message} (Python {executable})"),
        });
    }
    if type_name == "DependencyNotInstalled" {
        return EnvError::Backend(format!("{context}{type_name}: {message} {}", crate::install_hint(&executable)));
    }
    EnvError::Backend(format!("{context}{type_name}: {message}"))
}

/// `np.ascontiguousarray(x, dtype=np.float64).ravel()` as a Vec; the fast path reads a 1-D
/// float64 array directly.
fn to_f64_vec<'py>(numpy: &Bound<'py, PyModule>, x: &Bound<'py, PyAny>) -> PyResult<Vec<f64>> {
    if let Ok(a) = x.cast::<PyArray1<f64>>() {
        if let Ok(slice) = a.readonly().as_slice() {
            return Ok(slice.to_vec());
        }
    }
    let kwargs = PyDict::new(numpy.py());
    kwargs.set_item("dtype", numpy.getattr("float64")?)?;
    let flat = numpy.call_method("ascontiguousarray", (x,), Some(&kwargs))?.call_method0("ravel")?;
    let a = flat.cast_into::<PyArray1<f64>>()?;
    let v = a.readonly().as_slice().map(<[f64]>::to_vec);
    v.map_err(|e| pyo3::exceptions::PyValueError::new_err(format!("reading an array: {e}")))
}

/// A gymnasium Box space as a [`BoxSpace`] and its shape; any other space is an error naming it.
fn box_space<'py>(
    numpy: &Bound<'py, PyModule>,
    box_type: &Bound<'py, PyAny>,
    space: &Bound<'py, PyAny>,
    what: &str,
) -> PyResult<Result<(BoxSpace, Vec<usize>), String>> {
    if !space.is_instance(box_type)? {
        let repr = space.repr().map(|r| r.to_string()).unwrap_or_else(|_| "?".into());
        let kind = space.get_type().name().map(|n| n.to_string()).unwrap_or_default();
        return Ok(Err(format!(
            "its {what} space is {repr} ({kind}); the bridge needs gymnasium.spaces.Box observation and action spaces \
             (gac learns continuous control)"
        )));
    }
    let shape: Vec<usize> = space.getattr("shape")?.extract()?;
    let low = to_f64_vec(numpy, &space.getattr("low")?)?;
    let high = to_f64_vec(numpy, &space.getattr("high")?)?;
    Ok(BoxSpace::new(low, high).map(|b| (b, shape)).map_err(|e| format!("its {what} space: {e}")))
}

impl GymEnv {
    /// `gymnasium.make(id)`: a registered environment with its default wrappers (time limit,
    /// order enforcing, passive checker), exactly as a Python loop would get it.
    pub fn make(id: &str) -> Result<Self, EnvError> {
        Self::make_with(id, &toml::Table::new())
    }

    /// `gymnasium.make(id, **kwargs)`: the env's constructor arguments (`ctrl_cost_weight`, ...)
    /// from a table, whose values reach Python as `json.loads` would give them.
    pub fn make_with(id: &str, kwargs: &toml::Table) -> Result<Self, EnvError> {
        let context = if kwargs.is_empty() {
            format!("gymnasium.make({id:?})")
        } else {
            format!("gymnasium.make({id:?}, **{})", serde_json::to_string(kwargs).unwrap_or_default())
        };
        let env = with_python(&context, |py| {
            py.import("numpy")?;
            let gym = py.import("gymnasium")?;
            let kwargs = kwargs_dict(py, kwargs)?;
            Ok(gym.call_method("make", (id,), Some(&kwargs))?.unbind())
        })?;
        Self::from_python_with_id(env, Some(id.to_string()))
    }

    /// Wraps an existing Python environment object (a gymnasium `Env`, possibly wrapped); the
    /// id is its `spec.id`, or its class name.
    /// A user's env (one not of gymnasium's own classes) gets its actions in the action space's
    /// dtype, as SB3 hands them over, so that its own `action_space.contains` checks pass;
    /// gymnasium's envs get float64, as they do when made by id, so that an env object and its
    /// id give the same numbers.
    pub fn from_python(env: Py<PyAny>) -> Result<Self, EnvError> {
        let mut made = Self::from_python_with_id(env, None)?;
        made.action_dtype = with_python("gymnasium env", |py| {
            let e = made.env.bind(py);
            let module: String = e.getattr("unwrapped")?.get_type().getattr("__module__")?.extract()?;
            let dtype = e.getattr("action_space")?.getattr("dtype")?;
            let float64 = py.import("numpy")?.getattr("dtype")?.call1(("float64",))?;
            let own = module.starts_with("gymnasium.envs.");
            Ok((!own && !dtype.eq(&float64)?).then(|| dtype.unbind()))
        })?;
        Ok(made)
    }

    fn from_python_with_id(env: Py<PyAny>, id: Option<String>) -> Result<Self, EnvError> {
        let context = id.as_deref().map(|i| format!("gymnasium env {i:?}")).unwrap_or_else(|| "gymnasium env".into());
        let built = with_python(&context, |py| {
            let numpy = py.import("numpy")?;
            let spaces = py.import("gymnasium.spaces")?;
            let box_type = spaces.getattr("Box")?;
            let e = env.bind(py);
            let id = match id.clone() {
                Some(id) => id,
                None => {
                    let spec = e.getattr("spec").ok().filter(|s| !s.is_none());
                    match spec.and_then(|s| s.getattr("id").ok()).and_then(|i| i.extract::<String>().ok()) {
                        Some(id) => id,
                        None => e.get_type().name()?.to_string(),
                    }
                }
            };
            let obs = box_space(&numpy, &box_type, &e.getattr("observation_space")?, "observation")?;
            let act = box_space(&numpy, &box_type, &e.getattr("action_space")?, "action")?;
            Ok((id, numpy.unbind(), obs, act))
        });
        let (id, numpy, obs, act) = match built {
            Ok(b) => b,
            Err(e) => {
                close(&env);
                return Err(e);
            }
        };
        let spaces = obs.and_then(|(o, _)| act.map(|(a, shape)| (o, a, shape)));
        let (observation_space, action_space, action_shape) = match spaces {
            Ok(s) => s,
            Err(msg) => {
                close(&env);
                return Err(EnvError::InvalidConfig(format!("{id}: {msg}")));
            }
        };
        if !action_space.is_bounded() {
            close(&env);
            return Err(EnvError::InvalidConfig(format!(
                "{id}: its action space {action_space:?} is unbounded; gac maps actions onto finite bounds"
            )));
        }
        Ok(Self {
            env,
            numpy,
            id,
            observation_space,
            action_space,
            action_shape,
            needs_reset: true,
            action_dtype: None,
        })
    }

    /// The Python environment object.
    pub fn python_env(&self) -> &Py<PyAny> {
        &self.env
    }
}

/// `env.close()`, ignoring errors (a failed close must not hide the error that led to it).
///
/// It may run while an exception is already set: a model dropped as the last reference to it
/// goes while its method's exception is on its way to the caller (`gac.TD3(env).learn(n)`).
/// Calling Python then, or fetching close's own error, would swallow that exception and leave
/// `SystemError: error return without exception set`, so it is set aside and put back. With the
/// raw calls: PyO3's `PyErr::take` would resume a pending `PanicException` as a panic, here in a
/// `Drop`.
fn close(env: &Py<PyAny>) {
    let _ = Python::try_attach(|py| {
        // SAFETY: attached to the interpreter; the fetched references are handed back by
        // `PyErr_Restore`, which takes ownership of them, before this closure returns.
        unsafe {
            let (mut kind, mut value, mut traceback) =
                (std::ptr::null_mut(), std::ptr::null_mut(), std::ptr::null_mut());
            pyo3::ffi::PyErr_Fetch(&mut kind, &mut value, &mut traceback);
            if let Err(e) = env.bind(py).call_method0("close") {
                drop(e);
            }
            pyo3::ffi::PyErr_Clear();
            if !kind.is_null() {
                pyo3::ffi::PyErr_Restore(kind, value, traceback);
            }
        }
    });
}

impl Drop for GymEnv {
    fn drop(&mut self) {
        close(&self.env);
    }
}

/// What is wrong with a value an env returned, for [`EnvError::Malformed`]; an exception raised
/// while reading it (a user's `__array__` or `__float__`, a KeyboardInterrupt) stays a `PyErr`.
type Read<T> = PyResult<Result<T, String>>;

/// A value's repr cut to a readable length for an error message (only built on the error path:
/// it costs more than a step, and runs user code).
fn describe(x: &Bound<'_, PyAny>) -> String {
    const MAX: usize = 120;
    let s = x.repr().map(|r| r.to_string()).unwrap_or_else(|_| "?".into());
    match s.char_indices().nth(MAX) {
        Some((i, _)) => format!("{}...", &s[..i]),
        None => s,
    }
}

/// A conversion's error as the env's malformed value when it is a TypeError or ValueError (the
/// value is not what gymnasium's API says), and as the exception itself otherwise.
fn malformed<T>(py: Python<'_>, result: PyResult<T>, what: impl FnOnce(&PyErr) -> String) -> Read<T> {
    match result {
        Ok(v) => Ok(Ok(v)),
        Err(e) if e.is_instance_of::<PyTypeError>(py) || e.is_instance_of::<PyValueError>(py) => Ok(Err(what(&e))),
        Err(e) => Err(e),
    }
}

/// Unpacks `(obs, info)` or `(obs, reward, terminated, truncated, info)`.
fn tuple_of<'py>(x: Bound<'py, PyAny>, n: usize, call: &str) -> Result<Bound<'py, PyTuple>, String> {
    let t = x
        .cast_into::<PyTuple>()
        .map_err(|e| format!("{call} returned {}, not a tuple", describe(e.into_inner().as_any())))?;
    if t.len() != n {
        let expected = if n == 2 { "(obs, info)" } else { "(obs, reward, terminated, truncated, info)" };
        return Err(format!("{call} returned {} values; gymnasium's API returns {n}: {expected}", t.len()));
    }
    Ok(t)
}

/// The observation of a `reset` or `step` result as float64 values.
fn observation_of<'py>(numpy: &Bound<'py, PyModule>, x: &Bound<'py, PyAny>, call: &str) -> Read<Vec<f64>> {
    malformed(numpy.py(), to_f64_vec(numpy, x), |e| {
        format!("{call} returned an observation that is not a numeric array: {} ({e})", describe(x))
    })
}

/// `(obs, reward, terminated, truncated, info)` as a [`Step`], or what is wrong with it.
fn step_of<'py>(numpy: &Bound<'py, PyModule>, out: Bound<'py, PyAny>) -> Read<Step> {
    let py = numpy.py();
    let t = match tuple_of(out, 5, "step") {
        Ok(t) => t,
        Err(m) => return Ok(Err(m)),
    };
    let obs = match observation_of(numpy, &t.get_item(0)?, "step")? {
        Ok(obs) => obs,
        Err(m) => return Ok(Err(m)),
    };
    let reward = t.get_item(1)?;
    let reward = match malformed(py, reward.extract::<f64>(), |e| {
        format!("step returned a reward that is not a number: {} ({e})", describe(&reward))
    })? {
        Ok(r) => r,
        Err(m) => return Ok(Err(m)),
    };
    let mut flags = [false; 2];
    for (flag, (i, name)) in flags.iter_mut().zip([(2, "terminated"), (3, "truncated")]) {
        let v = t.get_item(i)?;
        match malformed(py, v.is_truthy(), |e| {
            format!("step returned a `{name}` that is not a bool: {} ({e})", describe(&v))
        })? {
            Ok(b) => *flag = b,
            Err(m) => return Ok(Err(m)),
        }
    }
    Ok(Ok(Step { obs, reward, terminated: flags[0], truncated: flags[1] }))
}

impl Env for GymEnv {
    fn id(&self) -> &str {
        &self.id
    }

    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }

    fn action_space(&self) -> &BoxSpace {
        &self.action_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        // No env id or call in the messages: the trainer's error names both.
        let obs = with_python("", |py| {
            let kwargs = PyDict::new(py);
            if let Some(seed) = seed {
                kwargs.set_item("seed", seed)?;
            }
            let out = self.env.bind(py).call_method(pyo3::intern!(py, "reset"), (), Some(&kwargs))?;
            match tuple_of(out, 2, "reset") {
                Ok(t) => observation_of(self.numpy.bind(py), &t.get_item(0)?, "reset"),
                Err(m) => Ok(Err(m)),
            }
        })?
        .map_err(EnvError::Malformed)?;
        self.needs_reset = false;
        Ok(obs)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        let expected = self.action_space.dim();
        if action.len() != expected {
            return Err(EnvError::ActionShape { expected, got: action.len() });
        }
        if self.needs_reset {
            return Err(EnvError::NotReset);
        }
        let shape = &self.action_shape;
        let step = with_python("", |py| {
            let mut a = PyArray1::from_slice(py, action).into_any();
            if shape.len() != 1 {
                a = a.call_method1(pyo3::intern!(py, "reshape"), (PyTuple::new(py, shape)?,))?;
            }
            if let Some(dtype) = &self.action_dtype {
                a = a.call_method1(pyo3::intern!(py, "astype"), (dtype.bind(py),))?;
            }
            let out = self.env.bind(py).call_method1(pyo3::intern!(py, "step"), (a,))?;
            step_of(self.numpy.bind(py), out)
        })
        .and_then(|s| s.map_err(EnvError::Malformed));
        match step {
            Ok(s) => {
                self.needs_reset = s.terminated || s.truncated;
                Ok(s)
            }
            Err(e) => {
                // The env's state is unknown after an exception: a reset must come first.
                self.needs_reset = true;
                Err(e)
            }
        }
    }
}

/// An environment by id with its default arguments, pure-Rust first (`gac_core::envs::KNOWN_IDS`,
/// no Python involved), then gymnasium, wrapped in [`Checked`] either way.
pub fn make_env(id: &str) -> Result<Box<dyn Env>, EnvError> {
    make_env_with(id, &toml::Table::new())
}

/// [`make_env`] with constructor arguments (a config's `train.env_kwargs`): gymnasium's
/// `make(id, **kwargs)`; the pure-Rust envs take none, so any is an error there.
pub fn make_env_with(id: &str, kwargs: &toml::Table) -> Result<Box<dyn Env>, EnvError> {
    if gac_core::envs::KNOWN_IDS.contains(&id) {
        if let Some(key) = kwargs.keys().next() {
            return Err(EnvError::InvalidConfig(format!(
                "{id} is one of gac's pure-Rust envs, which take no env_kwargs (got `{key}`)"
            )));
        }
        return gac_core::envs::make(id);
    }
    Ok(Box::new(Checked::new(GymEnv::make_with(id, kwargs)?)))
}

/// Whether this Python can record videos (gymnasium's RecordVideo needs MoviePy), checked
/// before training rather than after it.
pub fn check_video_support() -> Result<(), String> {
    with_python("", |py| py.import("moviepy").map(|_| ())).map_err(|e| {
        format!(
            "--video needs MoviePy in this Python (`pip install \"{}\"`; the example's venv gets it on its own): {e}",
            crate::VIDEO_REQUIREMENT
        )
    })
}

/// An env that records every episode to MP4 (gymnasium's `RecordVideo` around
/// `gymnasium.make(id, render_mode="rgb_array", **kwargs)`), for evaluation episodes. Rendering
/// is offscreen: where `MUJOCO_GL` is unset it becomes `egl` (MuJoCo's headless backend; with
/// Mesa's EGL it needs no GPU), since MuJoCo's default, GLFW, needs a display. Videos are
/// written as `<folder>/<name_prefix>-episode-<i>.mp4` when the next episode starts and by
/// [`RecordingEnv::close`]; RecordVideo needs `moviepy`.
pub struct RecordingEnv {
    env: Checked<GymEnv>,
    python: Py<PyAny>,
}

impl RecordingEnv {
    /// By `id` and `kwargs`, or where `spec` is not empty by gymnasium's spec JSON (an env
    /// object's, wrappers included: `train.env_spec`).
    pub fn make(
        id: &str,
        kwargs: &toml::Table,
        spec: &str,
        folder: &Path,
        name_prefix: &str,
    ) -> Result<Self, EnvError> {
        if gac_core::envs::KNOWN_IDS.contains(&id) {
            return Err(EnvError::InvalidConfig(format!(
                "{id} is one of gac's pure-Rust envs, which do not render: videos need a gymnasium env"
            )));
        }
        let context = format!("recording videos of {id} to {}", folder.display());
        let (python, copy) = with_python(&context, |py| {
            let environ = py.import("os")?.getattr("environ")?;
            environ.call_method1("setdefault", ("MUJOCO_GL", "egl"))?;
            if environ.get_item("MUJOCO_GL")?.extract::<String>()? == "egl" {
                environ.call_method1("setdefault", ("PYOPENGL_PLATFORM", "egl"))?;
            }
            let gym = py.import("gymnasium")?;
            let kwargs = kwargs_dict(py, kwargs)?;
            kwargs.set_item("render_mode", "rgb_array")?;
            let env = if spec.is_empty() {
                gym.call_method("make", (id,), Some(&kwargs))?
            } else {
                make_from_spec(py, spec, Some(&kwargs))?
            };
            let record = PyDict::new(py);
            record.set_item("video_folder", folder)?;
            record.set_item("name_prefix", name_prefix)?;
            record.set_item("episode_trigger", py.eval(c"lambda episode: True", None, None)?)?;
            record.set_item("disable_logger", true)?;
            let env = gym.getattr("wrappers")?.getattr("RecordVideo")?.call((env,), Some(&record))?;
            Ok((env.clone().unbind(), env.unbind()))
        })?;
        Ok(Self { env: Checked::new(GymEnv::from_python_with_id(copy, Some(id.to_string()))?), python })
    }

    /// Writes the last episode's video and closes the env.
    pub fn close(self) -> Result<(), EnvError> {
        with_python("closing the recording env", |py| self.python.bind(py).call_method0("close").map(|_| ()))
    }
}

impl Env for RecordingEnv {
    fn id(&self) -> &str {
        self.env.id()
    }
    fn observation_space(&self) -> &BoxSpace {
        self.env.observation_space()
    }
    fn action_space(&self) -> &BoxSpace {
        self.env.action_space()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        self.env.reset(seed)
    }
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        self.env.step(action)
    }
}

/// `gymnasium.make` of a spec's JSON (`EnvSpec.to_json`: the id, its arguments and the wrappers
/// that record theirs), with `kwargs` on top.
pub fn make_from_spec<'py>(
    py: Python<'py>,
    spec_json: &str,
    kwargs: Option<&Bound<'py, PyDict>>,
) -> PyResult<Bound<'py, PyAny>> {
    let gym = py.import("gymnasium")?;
    let spec =
        gym.getattr("envs")?.getattr("registration")?.getattr("EnvSpec")?.call_method1("from_json", (spec_json,))?;
    gym.call_method("make", (spec,), kwargs)
}

/// A table of env arguments as a Python dict, through JSON (numbers, strings, booleans, lists
/// and nested dicts; the config's validation refuses TOML's dates).
pub fn kwargs_dict<'py>(py: Python<'py>, kwargs: &toml::Table) -> PyResult<Bound<'py, PyDict>> {
    if kwargs.is_empty() {
        return Ok(PyDict::new(py));
    }
    let text = serde_json::to_string(kwargs).map_err(|e| PyValueError::new_err(format!("env_kwargs: {e}")))?;
    py.import("json")?.call_method1("loads", (text,))?.cast_into::<PyDict>().map_err(PyErr::from)
}
