//! `gac.run`: the example's training program (`cargo run --release --example hopper`) called from
//! Python, one run per call, through [`crate::runner::run_with`]: the same files under `out`, the
//! same `resume` rules, so a run started by either one is continued by the other. Only the front
//! end differs: Python is already running (gymnasium from the user's environment), interrupts come
//! through Python's signal handling ([`super::interrupt`]), and evaluations can be reported to a
//! callback (a Ray Tune trial's `tune.report`).

use std::path::{Path, PathBuf};

use gac_core::config::Config;
use gac_core::env::Env;
use gac_core::trainer::EvalResult;
use pyo3::exceptions::{PyKeyboardInterrupt, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use super::interrupt::{Poller, SigintGuard};
use crate::runner::{self, AlgoArg, Args, Frontend, Interrupt, Outcome, RunError};

struct PythonFrontend {
    poller: Poller,
    callback: Option<Py<PyAny>>,
    progress_bar: bool,
    /// Ends the bar's line on `sys.stderr` once it is done.
    line_end: Option<super::progress::LineEnd>,
    out: Option<PathBuf>,
    evaluations: Vec<(u64, f64)>,
}

impl PythonFrontend {
    /// Keeps `err` to raise after the run, and gives its message to the runner.
    fn keep(&mut self, err: PyErr) -> String {
        let msg = Python::attach(|py| {
            let kind = err.value(py).get_type().name().map(|n| n.to_string()).unwrap_or_default();
            format!("{kind}: {}", err.value(py))
        });
        self.poller.pending.get_or_insert(err);
        msg
    }
}

impl Frontend for PythonFrontend {
    fn prepare_python(&mut self) -> Result<(), String> {
        match Python::attach(|py| super::import_gymnasium(py).map(|_| ())) {
            Ok(()) => Ok(()),
            Err(e) => Err(self.keep(e)),
        }
    }

    fn make_env(&mut self, id: &str, kwargs: &toml::Table) -> Result<Box<dyn Env>, String> {
        match Python::attach(|py| super::env_by_id(py, id, kwargs)) {
            Ok(env) => Ok(env),
            Err(e) => Err(self.keep(e)),
        }
    }

    fn interrupt(&mut self, at_episode_end: bool) -> Interrupt {
        self.poller.poll(at_episode_end)
    }

    fn on_eval(&mut self, step: u64, result: &EvalResult) -> Interrupt {
        self.evaluations.push((step, result.mean_return));
        let Some(callback) = &self.callback else { return Interrupt::None };
        let called = Python::attach(|py| -> PyResult<()> {
            let report = PyDict::new(py);
            report.set_item("step", step)?;
            report.set_item("eval_return", result.mean_return)?;
            report.set_item("returns", result.returns.clone())?;
            report.set_item("lengths", result.lengths.clone())?;
            callback.call1(py, (report,))?;
            Ok(())
        });
        match called {
            Ok(()) => Interrupt::None,
            Err(e) => {
                self.keep(e);
                Interrupt::Now
            }
        }
    }

    fn progress_target(&mut self) -> indicatif::ProgressDrawTarget {
        let (target, line_end) = Python::attach(|py| super::progress::target(py, self.progress_bar));
        self.line_end = Some(line_end);
        target
    }

    fn progress_finished(&mut self) {
        if let Some(line_end) = self.line_end.take() {
            Python::attach(|py| line_end.finish(py));
        }
    }

    fn say(&self, line: &str) {
        Python::attach(|py| super::progress::say(py, line));
    }

    fn on_start(&mut self, out: &Path, _env_id: &str, _config: &Config) {
        self.out = Some(out.to_path_buf());
    }
}

/// Runs the example's training program once; every argument left at None takes the example's
/// default (and, with `resume`, the checkpoint's value). See `gac/__init__.pyi` for the whole
/// contract.
#[pyfunction]
#[pyo3(signature = (
    env = None, algo = None, preset = None, steps = None, seed = None, threads = None, out = None, resume = false,
    eval_every = None, eval_episodes = None, warmup = None, config = None, progress_bar = false, callback = None,
    on_interrupt = "raise", precision = None, tensorboard = true, env_kwargs = None, video = 0
))]
pub(crate) fn run<'py>(
    py: Python<'py>,
    env: Option<String>,
    algo: Option<String>,
    preset: Option<String>,
    steps: Option<u64>,
    seed: Option<super::Seed>,
    threads: Option<usize>,
    out: Option<PathBuf>,
    resume: bool,
    eval_every: Option<u64>,
    eval_episodes: Option<usize>,
    warmup: Option<u64>,
    config: Option<&Bound<'py, PyAny>>,
    progress_bar: bool,
    callback: Option<Py<PyAny>>,
    on_interrupt: &str,
    precision: Option<&str>,
    tensorboard: bool,
    env_kwargs: Option<&Bound<'py, PyDict>>,
    video: usize,
) -> PyResult<Bound<'py, PyDict>> {
    let env_kwargs = env_kwargs.map(|d| Ok::<_, PyErr>(super::to_json(d.as_any())?.to_string())).transpose()?;
    let precision = precision.map(str::parse).transpose().map_err(PyValueError::new_err)?;
    let return_on_interrupt = match on_interrupt {
        "raise" => false,
        "return" => true,
        other => {
            return Err(PyValueError::new_err(format!("on_interrupt must be \"raise\" or \"return\", not {other:?}")))
        }
    };
    let algo = match algo.as_deref() {
        None => None,
        Some("gac") => Some(AlgoArg::Gac),
        Some("td3") => Some(AlgoArg::Td3),
        Some("sac") => Some(AlgoArg::Sac),
        Some(other) => {
            return Err(PyValueError::new_err(format!("algo must be \"gac\", \"td3\" or \"sac\", not {other:?}")))
        }
    };
    let (mut config_path, mut overrides) = (None, Vec::new());
    match config {
        None => {}
        Some(c) if c.is_instance_of::<PyDict>() => overrides = super::overrides_from(Some(c.cast::<PyDict>()?))?,
        Some(c) if c.is_instance_of::<PyString>() || c.hasattr("__fspath__")? => {
            config_path = Some(c.extract::<PathBuf>()?)
        }
        Some(c) => {
            let kind = c.get_type().name().map(|n| n.to_string()).unwrap_or_default();
            return Err(PyTypeError::new_err(format!(
                "config must be a TOML file's path or a dict of config fields, not {kind}"
            )));
        }
    }
    if config_path.is_some() && preset.is_some() {
        return Err(PyValueError::new_err("give preset or a config file, not both (the file holds the whole config)"));
    }
    let args = Args {
        env,
        algo,
        preset,
        config: config_path,
        steps,
        seed: seed.map(|s| s.0),
        threads,
        out,
        resume,
        eval_every,
        eval_episodes,
        warmup,
        overrides,
        precision,
        no_tensorboard: !tensorboard,
        env_kwargs,
        video,
    };

    let guard = SigintGuard::install(py)?;
    let mut frontend = PythonFrontend {
        poller: guard.poller(),
        callback,
        progress_bar,
        line_end: None,
        out: None,
        evaluations: Vec::new(),
    };
    // A panic (a gac bug) becomes a RuntimeError rather than crossing into Python; the run's
    // files are as the last checkpoint left them.
    let result = py.detach(|| {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| runner::run_with(&args, &mut frontend))).map_err(
            |payload| {
                format!(
                    "an internal error in gac (a bug: please report it) stopped the run: {}; --resume continues from \
                     its last checkpoint",
                    super::panic_message(payload.as_ref())
                )
            },
        )
    });
    let result = result.map_err(PyRuntimeError::new_err)?;
    let presses = guard.presses();
    drop(guard);
    if let Some(e) = frontend.poller.pending.take() {
        // After an interrupt by a handler's exception or the callback's, the checkpoint is saved.
        return Err(e);
    }
    let (outcome, step) = match result {
        Ok(Outcome::Finished { step }) => ("finished", step),
        Ok(Outcome::Interrupted { step }) if return_on_interrupt => ("interrupted", step),
        Ok(Outcome::Interrupted { step }) => {
            let out = frontend.out.as_deref().map(|p| p.display().to_string()).unwrap_or_default();
            return Err(PyKeyboardInterrupt::new_err(format!(
                "gac.run stopped at step {step} with a checkpoint in {out}; continue with gac.run(out={out:?}, resume=True)"
            )));
        }
        Err(RunError::Usage(msg) | RunError::BadEnv(msg)) => return Err(PyValueError::new_err(msg)),
        Err(RunError::Failed(msg)) if presses >= 2 && msg.contains("KeyboardInterrupt") => {
            return Err(PyKeyboardInterrupt::new_err(msg))
        }
        Err(RunError::Failed(msg) | RunError::Diverged { message: msg, .. }) => {
            return Err(PyRuntimeError::new_err(msg))
        }
    };
    let report = PyDict::new(py);
    report.set_item("outcome", outcome)?;
    report.set_item("step", step)?;
    report.set_item("out", frontend.out.as_deref().map(|p| p.display().to_string()))?;
    report.set_item("eval_return", frontend.evaluations.last().map(|e| e.1))?;
    report.set_item("evaluations", frontend.evaluations)?;
    Ok(report)
}
