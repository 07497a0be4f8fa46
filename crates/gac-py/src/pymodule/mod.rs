//! The extension module `gac._gac` (feature `python`; the wheel, built by maturin from
//! `pyproject.toml`): [`agent`] (`gac.GAC`, `gac.TD3`), [`run`] (`gac.run`, the example's training
//! program) and the pieces they share: envs made in the running Python, conversions, and
//! [`interrupt`] (KeyboardInterrupt while Rust trains with the GIL released).
//!
//! Python is already running here: nothing provisions, initialises or re-executes it, and
//! gymnasium comes from the user's environment; a missing one is an `ImportError` that names the
//! pinned install command. Errors keep Python's own exception where there is one (gymnasium's
//! `NameNotFound` for an unknown id), and every Rust error becomes a Python exception with the
//! Rust message; nothing panics across the boundary.

mod agent;
mod interrupt;
mod progress;
mod run;

use gac_core::env::{Checked, Env, EnvError};
use pyo3::exceptions::{PyImportError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use serde_json::Value;

use crate::GymEnv;

/// What to install when gymnasium or its MuJoCo environments are missing: the wheel's `mujoco`
/// extra (pyproject.toml), named as packages, since the wheel itself is not on PyPI.
pub(crate) const INSTALL: &str = "pip install \"gymnasium[mujoco]>=1.4,<2\" \"mujoco>=4.0,<5\"";

#[pymodule]
#[pyo3(name = "_gac")]
fn gac_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<agent::PyGac>()?;
    m.add_class::<agent::PyTd3>()?;
    m.add_class::<agent::PySac>()?;
    m.add_function(wrap_pyfunction!(agent::from_checkpoint_bytes, m)?)?;
    m.add_function(wrap_pyfunction!(run::run, m)?)?;
    Ok(())
}

fn executable(py: Python<'_>) -> String {
    py.import("sys")
        .and_then(|s| s.getattr("executable"))
        .and_then(|e| e.extract::<String>())
        .unwrap_or_else(|_| "python".into())
}

/// An ImportError that names the fix, with the original exception as its cause.
fn missing_dependency(py: Python<'_>, err: PyErr) -> PyErr {
    let value = err.value(py);
    let kind = value.get_type().name().map(|n| n.to_string()).unwrap_or_default();
    let new = PyImportError::new_err(format!(
        "gac needs gymnasium with its MuJoCo environments in this Python ({}): install them with `{} -m {INSTALL}` \
         ({kind}: {value})",
        executable(py),
        executable(py)
    ));
    new.set_cause(py, Some(err));
    new
}

/// Whether a failure of `gymnasium.make` is a missing package (an ImportError, or gymnasium's
/// `DependencyNotInstalled`, which MuJoCo envs raise without `mujoco`).
fn is_missing_dependency(py: Python<'_>, err: &PyErr) -> bool {
    let kind = err.value(py).get_type().name().map(|n| n.to_string()).unwrap_or_default();
    err.is_instance_of::<PyImportError>(py) || kind == "DependencyNotInstalled"
}

pub(crate) fn import_gymnasium(py: Python<'_>) -> PyResult<Bound<'_, PyModule>> {
    py.import("gymnasium").map_err(|e| if is_missing_dependency(py, &e) { missing_dependency(py, e) } else { e })
}

/// An [`EnvError`] as the Python exception a caller expects: a space or config gac cannot use is
/// a `ValueError`, anything else (a failure inside the env) a `RuntimeError`.
pub(crate) fn env_error(context: &str, e: EnvError) -> PyErr {
    match e {
        EnvError::InvalidConfig(_) | EnvError::ActionShape { .. } => PyValueError::new_err(format!("{context}: {e}")),
        _ => PyRuntimeError::new_err(format!("{context}: {e}")),
    }
}

/// A caught panic's message.
pub(crate) fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
}

/// A Python env object behind the `Env` trait, NaN-checked.
fn wrap_env(env: Py<PyAny>) -> PyResult<Box<dyn Env>> {
    let env = GymEnv::from_python(env).map_err(|e| env_error("gac", e))?;
    Ok(Box::new(Checked::new(env)))
}

/// An env by id: a pure-Rust one (`Pendulum-v1`, ..., as in the example) or `gymnasium.make(id)`
/// in this Python, whose exception (e.g. `NameNotFound`) is raised as it is.
pub(crate) fn env_by_id(py: Python<'_>, id: &str, kwargs: &toml::Table) -> PyResult<Box<dyn Env>> {
    if gac_core::envs::KNOWN_IDS.contains(&id) {
        return crate::make_env_with(id, kwargs).map_err(|e| env_error(id, e));
    }
    let gym = import_gymnasium(py)?;
    let kwargs = crate::bridge::kwargs_dict(py, kwargs)?;
    let env = gym.call_method("make", (id,), Some(&kwargs)).map_err(|e| {
        if is_missing_dependency(py, &e) {
            missing_dependency(py, e)
        } else {
            e
        }
    })?;
    wrap_env(env.unbind())
}

/// The training and evaluation envs for `env`: an id string gives two made by id; an env object
/// is used for training and a second copy is made for evaluation (`gymnasium.make(env.spec)`,
/// which keeps its registered wrappers and arguments, or else `copy.deepcopy(env)`), so that
/// evaluating never disturbs the training episode.
pub(crate) fn envs_for(
    py: Python<'_>,
    env: &Bound<'_, PyAny>,
    kwargs: &toml::Table,
) -> PyResult<(Box<dyn Env>, Box<dyn Env>)> {
    if let Ok(id) = env.cast::<PyString>() {
        let id = id.to_str()?;
        return Ok((env_by_id(py, id, kwargs)?, env_by_id(py, id, kwargs)?));
    }
    if !kwargs.is_empty() {
        return Err(PyValueError::new_err(
            "env_kwargs go with an env id (gymnasium.make(id, **env_kwargs)); an env object is already made",
        ));
    }
    if env.hasattr("num_envs")? {
        // SB3's VecEnv and gymnasium's VectorEnv: batched spaces and a reset without a seed.
        let kind = env.get_type().name().map(|n| n.to_string()).unwrap_or_default();
        return Err(PyTypeError::new_err(format!(
            "env is a vectorised env ({kind} with num_envs = {}); gac trains on one environment: pass a single \
             gymnasium.Env or its id",
            env.getattr("num_envs")?
        )));
    }
    if !env.hasattr("step")? || !env.hasattr("action_space")? {
        let kind = env.get_type().name().map(|n| n.to_string()).unwrap_or_default();
        return Err(PyTypeError::new_err(format!(
            "env must be a gymnasium environment id (str) or a gymnasium.Env with Box spaces, not {kind}"
        )));
    }
    let spec = env.getattr("spec").ok().filter(|s| !s.is_none());
    let mut second = None;
    let mut why = Vec::new();
    if let Some(spec) = spec {
        match import_gymnasium(py)?.call_method1("make", (spec,)) {
            Ok(e) => second = Some(e),
            Err(e) => why.push(format!("gymnasium.make(env.spec): {e}")),
        }
    }
    if second.is_none() {
        match py.import("copy")?.call_method1("deepcopy", (env,)) {
            Ok(e) => second = Some(e),
            Err(e) => why.push(format!("copy.deepcopy(env): {e}")),
        }
    }
    let Some(second) = second else {
        return Err(PyTypeError::new_err(format!(
            "gac evaluates on a second copy of the env, and none could be made ({}); pass a registered env id instead",
            why.join("; ")
        )));
    };
    let train = wrap_env(env.clone().unbind())?;
    Ok((train, wrap_env(second.unbind())?))
}

/// A `seed` argument: a whole number in [0, 2^64) (gymnasium's reset seeds are non-negative);
/// anything else is a ValueError that says so, rather than an OverflowError.
pub(crate) struct Seed(pub(crate) u64);

impl<'a, 'py> FromPyObject<'a, 'py> for Seed {
    type Error = PyErr;

    fn extract(obj: pyo3::Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        if obj.is_instance_of::<PyBool>() {
            return Err(PyTypeError::new_err("seed must be an int, got a bool"));
        }
        obj.extract::<u64>().map(Seed).map_err(|_| {
            let shown = obj.repr().map(|r| r.to_string()).unwrap_or_else(|_| "?".into());
            PyValueError::new_err(format!("seed must be a whole number in [0, 2**64), got {shown}"))
        })
    }
}

/// What `train.env_spec` records of an env: nothing for an id; for an object, its gymnasium spec
/// as JSON where it has one that gymnasium can make again (a registered env, wrappers that record
/// their arguments), else `UNRECORDED`.
pub(crate) fn env_spec_of(py: Python<'_>, env: &Bound<'_, PyAny>) -> String {
    if env.is_instance_of::<PyString>() {
        return String::new();
    }
    let json = (|| -> PyResult<Option<String>> {
        let spec = env.getattr("spec")?;
        if spec.is_none() {
            return Ok(None);
        }
        let json: String = spec.call_method0("to_json")?.extract()?;
        // The spec must make an env again: a wrapper without recorded arguments makes none.
        import_gymnasium(py)?;
        crate::bridge::make_from_spec(py, &json, None)?.call_method0("close")?;
        Ok(Some(json))
    })();
    json.ok().flatten().unwrap_or_else(|| UNRECORDED.to_string())
}

/// `train.env_spec` of an env object that gymnasium cannot make again from a spec.
pub(crate) const UNRECORDED: &str = "unrecorded";

/// The training and evaluation envs a checkpoint's `train.env_spec` names (not empty).
pub(crate) fn envs_from_spec(py: Python<'_>, spec: &str, env_id: &str) -> PyResult<(Box<dyn Env>, Box<dyn Env>)> {
    if spec == UNRECORDED {
        return Err(PyValueError::new_err(format!(
            "this model was trained on a gymnasium env object ({env_id}) that gymnasium cannot make again from a \
             spec (no registration, or a wrapper that does not record its arguments): pass the env, load(path, \
             env=...)"
        )));
    }
    import_gymnasium(py)?;
    let make = || wrap_env(crate::bridge::make_from_spec(py, spec, None)?.unbind());
    Ok((make()?, make()?))
}

/// A Python value as JSON, for config overrides: None, bools, ints, floats, strings, lists,
/// tuples, dicts with str keys, and numpy scalars.
pub(crate) fn to_json(v: &Bound<'_, PyAny>) -> PyResult<Value> {
    if v.is_none() {
        return Ok(Value::Null);
    }
    if let Ok(b) = v.cast::<PyBool>() {
        return Ok(Value::Bool(b.is_true()));
    }
    if v.is_instance_of::<PyInt>() {
        if let Ok(i) = v.extract::<i64>() {
            return Ok(Value::from(i));
        }
        return Ok(Value::from(v.extract::<u64>()?));
    }
    if v.is_instance_of::<PyFloat>() {
        return float_json(v.extract::<f64>()?);
    }
    if let Ok(s) = v.cast::<PyString>() {
        return Ok(Value::String(s.to_str()?.to_string()));
    }
    if v.is_instance_of::<PyList>() || v.is_instance_of::<PyTuple>() {
        return v.try_iter()?.map(|x| to_json(&x?)).collect::<PyResult<Vec<_>>>().map(Value::Array);
    }
    if let Ok(d) = v.cast::<PyDict>() {
        let mut map = serde_json::Map::new();
        for (k, x) in d.iter() {
            let key =
                k.extract::<String>().map_err(|_| PyTypeError::new_err(format!("config keys must be str, not {k}")))?;
            map.insert(key, to_json(&x)?);
        }
        return Ok(Value::Object(map));
    }
    // numpy scalars and other numbers: integers through __index__, the rest through __float__.
    if v.hasattr("__index__")? {
        return Ok(Value::from(v.extract::<i64>()?));
    }
    if let Ok(f) = v.extract::<f64>() {
        return float_json(f);
    }
    let kind = v.get_type().name().map(|n| n.to_string()).unwrap_or_default();
    Err(PyTypeError::new_err(format!("a config value must be a number, bool, str, None, list or dict, not {kind}")))
}

fn float_json(f: f64) -> PyResult<Value> {
    serde_json::Number::from_f64(f)
        .map(Value::Number)
        .ok_or_else(|| PyValueError::new_err(format!("a config value must be finite, got {f}")))
}

/// JSON as Python objects (the `config` property).
pub(crate) fn from_json<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => PyBool::new(py, *b).to_owned().into_any(),
        Value::Number(n) => match (n.as_i64(), n.as_u64()) {
            (Some(i), _) => i.into_pyobject(py)?.into_any(),
            (None, Some(u)) => u.into_pyobject(py)?.into_any(),
            _ => n.as_f64().unwrap_or(f64::NAN).into_pyobject(py)?.into_any(),
        },
        Value::String(s) => PyString::new(py, s).into_any(),
        Value::Array(a) => {
            PyList::new(py, a.iter().map(|x| from_json(py, x)).collect::<PyResult<Vec<_>>>()?)?.into_any()
        }
        Value::Object(m) => {
            let d = PyDict::new(py);
            for (k, x) in m {
                d.set_item(k, from_json(py, x)?)?;
            }
            d.into_any()
        }
    })
}

/// `env_kwargs=` of the classes as a config table.
pub(crate) fn env_kwargs_from(kwargs: Option<&Bound<'_, PyDict>>) -> PyResult<toml::Table> {
    let Some(kwargs) = kwargs else { return Ok(toml::Table::new()) };
    let text = to_json(kwargs.as_any())?.to_string();
    crate::runner::parse_env_kwargs(&text)
        .map_err(|e| PyValueError::new_err(e.replacen("--env-kwargs", "env_kwargs", 1)))
}

/// `**overrides` as (name, value) pairs.
pub(crate) fn overrides_from(kwargs: Option<&Bound<'_, PyDict>>) -> PyResult<Vec<crate::overrides::Override>> {
    let Some(kwargs) = kwargs else { return Ok(Vec::new()) };
    kwargs.iter().map(|(k, v)| Ok((k.extract::<String>()?, to_json(&v)?))).collect()
}
