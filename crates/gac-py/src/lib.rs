//! The Python bridge (issue 4): gymnasium environments as gac [`Env`](gac_core::env::Env)s, the
//! provisioning of the Python they need, and the `gac` Python module.
//!
//! - [`GymEnv`]: any gymnasium environment with Box spaces (the MuJoCo v5 family: Hopper,
//!   Walker2d, HalfCheetah, Ant, Humanoid, Swimmer, InvertedPendulum, ...) behind the `Env`
//!   trait, with gymnasium's seeding and its `terminated` / `truncated` kept apart. Python
//!   exceptions become [`EnvError::Backend`](gac_core::env::EnvError::Backend) with Python's
//!   message, results outside gymnasium's API
//!   [`EnvError::Malformed`](gac_core::env::EnvError::Malformed).
//! - [`make_env`]: an env by id, pure-Rust (`Pendulum-v1`, ...) or gymnasium, wrapped in
//!   [`Checked`](gac_core::env::Checked).
//!
//! Linking modes. With the `embed` feature (examples, tests) the program starts Python itself:
//! [`setup`] checks that the libpython the build linked is the one loaded, provisions the
//! project's virtual environment ([`provision`]) and initialises Python with that venv's
//! interpreter ([`embed`]). Without it (the wheel, built by maturin, which sets
//! `PYO3_BUILD_EXTENSION_MODULE`) libpython is not linked and Python is already running.
//! The `runner` feature adds [`runner`], the training program behind `examples/hopper.rs` and
//! `gac.run`; `python` adds the extension module `gac._gac` (the wheel, `pyproject.toml`).

#[cfg(all(feature = "embed", feature = "python"))]
compile_error!(
    "gac-py's `embed` (a Rust program that starts Python) and `python` (an extension module loaded by Python) \
     are two linking modes: enable one"
);

pub mod bridge;
#[cfg(feature = "embed")]
pub mod embed;
pub mod overrides;
#[cfg(feature = "runner")]
pub mod plot_font;
#[cfg(feature = "embed")]
pub mod provision;
#[cfg(feature = "python")]
mod pymodule;
#[cfg(feature = "runner")]
pub mod runner;
#[cfg(feature = "runner")]
pub mod tensorboard;

pub use bridge::{make_env, make_env_with, GymEnv};

/// The package `--video` needs (gymnasium's RecordVideo writes MP4 through MoviePy), pinned as
/// the project's venv installs it (`provision::VIDEO_REQUIREMENTS`).
pub const VIDEO_REQUIREMENT: &str = "moviepy==2.2.1";
/// The PyO3 and numpy versions the bridge is built with, for callers that build Python objects
/// to hand to [`GymEnv::from_python`] (the tests do).
pub use {numpy, pyo3};

use std::fmt;
use std::path::PathBuf;

/// Why Python could not be made ready.
#[derive(Clone, Debug, PartialEq)]
pub enum SetupError {
    /// The process loaded another libpython than the one it was built against.
    WrongLibpython { loaded: PathBuf, expected: PathBuf },
    /// Creating the virtual environment or installing packages failed at `step`.
    Provision { step: String, message: String },
    /// Python could not be initialised as asked.
    Init(String),
}

impl fmt::Display for SetupError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SetupError::WrongLibpython { loaded, expected } => write!(
                f,
                "this program loaded {} but was built against {}: start it with `cargo run` / `cargo test`, \
                 or put {} first on LD_LIBRARY_PATH",
                loaded.display(),
                expected.display(),
                expected.parent().map(|p| p.display().to_string()).unwrap_or_default()
            ),
            SetupError::Provision { step, message } => write!(f, "Python environment: {step}: {message}"),
            SetupError::Init(msg) => write!(f, "starting Python: {msg}"),
        }
    }
}

impl std::error::Error for SetupError {}

/// The top-level Python modules the bridge itself needs; a missing one gets the install command
/// of the pinned set.
pub(crate) const BRIDGE_PACKAGES: &[&str] = &["gymnasium", "mujoco", "numpy", "imageio"];

/// How to install what the bridge needs with `python` (pinned in the embedded build).
pub(crate) fn install_hint(python: &str) -> String {
    #[cfg(feature = "embed")]
    {
        format!(
            "Install the bridge's pinned packages with `{}`, or remove {} and let gac_py::setup (the hopper \
             example, the bridge tests) provision it again.",
            provision::install_command(std::path::Path::new(python)),
            provision::default_venv_dir().display()
        )
    }
    #[cfg(not(feature = "embed"))]
    {
        format!("Install the bridge's packages with `{python} -m pip install \"gymnasium[mujoco]==1.4.0\" numpy`.")
    }
}

/// Makes Python ready in an embedding program: checks the loaded libpython, provisions the
/// project's venv ([`provision::default_venv_dir`]: `<repo>/.venv` or `$GAC_VENV`) on first use,
/// and initialises Python with its interpreter. Idempotent, thread-safe; returns the interpreter's
/// description.
#[cfg(feature = "embed")]
pub fn setup() -> Result<embed::Interpreter, SetupError> {
    static READY: std::sync::Mutex<Option<embed::Interpreter>> = std::sync::Mutex::new(None);
    let mut ready = READY.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(interp) = ready.as_ref() {
        return Ok(interp.clone());
    }
    embed::check_libpython()?;
    let venv = provision::ensure_venv(&provision::default_venv_dir())?;
    let interp = embed::initialize(Some(&venv.dir))?;
    *ready = Some(interp.clone());
    Ok(interp)
}
