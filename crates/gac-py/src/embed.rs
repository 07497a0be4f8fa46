//! Starting Python inside a Rust program (feature `embed`): the libpython check, and
//! initialisation with a virtual environment's interpreter as `sys.executable`.
//!
//! Two things go wrong silently when a Rust binary embeds CPython:
//! - the loader finds another libpython of the same SONAME than the one the binary was built
//!   against (Debian ships `/lib/x86_64-linux-gnu/libpython3.11.so.1.0`; pyenv's lives in its own
//!   prefix). [`check_libpython`] compares the file actually mapped with the one recorded at build
//!   time, and [`reexec_if_wrong_libpython`] starts a bare binary again with the right loader
//!   path.
//! - Python started with its defaults does not see a venv: `sys.prefix` is the base install and
//!   the venv's site-packages, its `.pth` files and `sys.executable` (which multiprocessing
//!   children run) are wrong. [`initialize`] sets `PyConfig.executable` to the venv's
//!   interpreter before `Py_InitializeFromConfig`, which makes CPython's own path computation
//!   read the venv's `pyvenv.cfg` exactly as when that interpreter is started from a shell.
//!
//! Python's signal handlers are not installed, so Ctrl-C stays with the Rust program.

use std::ffi::{CStr, CString};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use pyo3::prelude::*;

use crate::SetupError;

/// `X.Y` of the Python this crate was built against.
pub const PYTHON_VERSION: &str = env!("GAC_PY_VERSION");
/// `X.Y.Z` of the Python this crate was built against (empty if it could not be asked).
pub const PYTHON_FULL_VERSION: &str = env!("GAC_PY_FULL_VERSION");
/// The base interpreter (not a venv's) of that Python: the one that creates the project's venv.
pub const BASE_EXECUTABLE: &str = env!("GAC_PY_BASE_EXECUTABLE");
/// The real path of the libpython linked at build time (empty for a static build).
pub const LIBPYTHON: &str = env!("GAC_PY_LIBRARY");
/// The folder that holds it.
pub const LIBPYTHON_DIR: &str = env!("GAC_PY_LIBDIR");

/// Set on the re-started process, so that a still-wrong libpython is an error, not a loop.
const REEXEC_MARK: &str = "GAC_PY_REEXEC";

/// The libpython file mapped into this process, read from `/proc/self/maps` (Linux only).
pub fn loaded_libpython() -> Option<PathBuf> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines().filter_map(|line| line.find('/').map(|i| &line[i..])).find_map(|path| {
        let name = Path::new(path).file_name()?.to_str()?;
        name.starts_with("libpython").then(|| PathBuf::from(path))
    })
}

/// Errors when the process runs another libpython than the one it was built against, naming
/// both and the fix. Passes where it cannot tell (not Linux, static build).
pub fn check_libpython() -> Result<(), SetupError> {
    let (Some(loaded), false) = (loaded_libpython(), LIBPYTHON.is_empty()) else { return Ok(()) };
    let expected = PathBuf::from(LIBPYTHON);
    let same = |a: &Path, b: &Path| match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    };
    if same(&loaded, &expected) {
        Ok(())
    } else {
        Err(SetupError::WrongLibpython { loaded, expected })
    }
}

/// For a program's `main`, before anything touches Python: when the loader picked another
/// libpython than the build's (a bare binary started without `cargo run`, with a system
/// libpython of the same name on the loader's path), starts this program again with the build's
/// libpython folder first on `LD_LIBRARY_PATH`. Returns only when the right library is loaded
/// (or the check cannot tell), or with an error when the restart did not help.
pub fn reexec_if_wrong_libpython() -> Result<(), SetupError> {
    let err = match check_libpython() {
        Ok(()) => return Ok(()),
        Err(e) => e,
    };
    if std::env::var_os(REEXEC_MARK).is_some() || LIBPYTHON_DIR.is_empty() {
        return Err(err);
    }
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        let exe = std::env::current_exe().map_err(|e| SetupError::Init(format!("current_exe: {e}")))?;
        let mut path = std::ffi::OsString::from(LIBPYTHON_DIR);
        if let Some(old) = std::env::var_os("LD_LIBRARY_PATH") {
            path.push(":");
            path.push(old);
        }
        let e = std::process::Command::new(exe)
            .args(std::env::args_os().skip(1))
            .env("LD_LIBRARY_PATH", path)
            .env(REEXEC_MARK, "1")
            .exec();
        Err(SetupError::Init(format!("{err}; restarting with LD_LIBRARY_PATH={LIBPYTHON_DIR} failed: {e}")))
    }
    #[cfg(not(unix))]
    Err(err)
}

/// What the running interpreter says about itself.
#[derive(Clone, Debug, PartialEq)]
pub struct Interpreter {
    /// `sys.executable`: the venv's interpreter when started through a venv.
    pub executable: String,
    /// `sys.prefix`: the venv's folder when started through a venv.
    pub prefix: String,
    /// `sys.version`, first word.
    pub version: String,
}

impl Interpreter {
    /// Asks the running interpreter (attaching to it).
    pub fn current() -> Result<Self, SetupError> {
        Python::try_attach(|py| -> PyResult<Self> {
            let sys = py.import("sys")?;
            let version: String = sys.getattr("version")?.extract()?;
            Ok(Self {
                executable: sys.getattr("executable")?.extract()?,
                prefix: sys.getattr("prefix")?.extract()?,
                version: version.split_whitespace().next().unwrap_or_default().to_string(),
            })
        })
        .ok_or_else(|| SetupError::Init("Python is not initialised".into()))?
        .map_err(|e| SetupError::Init(format!("asking the interpreter about itself: {e}")))
    }
}

static INIT: Mutex<()> = Mutex::new(());

/// Initialises the embedded interpreter once, with `venv`'s `bin/python` as its executable (or
/// Python's defaults for `None`). A second call is a no-op when it asks for the same thing and an
/// error when the interpreter already runs with another prefix (one process has one Python).
pub fn initialize(venv: Option<&Path>) -> Result<Interpreter, SetupError> {
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    check_libpython()?;
    // SAFETY: `Py_IsInitialized` may be called at any time.
    if unsafe { pyo3::ffi::Py_IsInitialized() } == 0 {
        let executable = venv.map(|dir| dir.join("bin").join("python"));
        // SAFETY: the interpreter is not initialised and the lock keeps other threads of this
        // crate out; the config is initialised before use and cleared after.
        unsafe { init_from_config(executable.as_deref())? };
    }
    let interp = Interpreter::current()?;
    if let Some(dir) = venv {
        let want = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
        let have = std::fs::canonicalize(&interp.prefix).unwrap_or_else(|_| PathBuf::from(&interp.prefix));
        if want != have {
            return Err(SetupError::Init(format!(
                "Python already runs with sys.prefix {} (executable {}), not the virtual environment {}: \
                 initialise through gac_py::setup before anything else starts Python",
                interp.prefix,
                interp.executable,
                dir.display()
            )));
        }
    }
    Ok(interp)
}

/// Starts Python if nothing has yet, with the project's venv when it exists (without installing
/// anything), so that a bridge call made without [`crate::setup`] still finds the provisioned
/// packages.
pub fn ensure_initialized() -> Result<(), SetupError> {
    // SAFETY: `Py_IsInitialized` may be called at any time.
    if unsafe { pyo3::ffi::Py_IsInitialized() } != 0 {
        return Ok(());
    }
    let dir = crate::provision::default_venv_dir();
    let venv = dir.join("bin").join("python").exists().then_some(dir.as_path());
    initialize(venv).map(|_| ())
}

/// `Py_InitializeFromConfig` with `executable` (if any), no signal handlers, then releases the
/// GIL as PyO3's own initialisation does, so that any thread can attach.
///
/// # Safety
/// Python must not be initialised, and no other thread may initialise it meanwhile.
unsafe fn init_from_config(executable: Option<&Path>) -> Result<(), SetupError> {
    use pyo3::ffi;
    let status_error = |what: &str, status: ffi::PyStatus| {
        let text = |p: *const std::ffi::c_char| {
            // SAFETY: CPython's PyStatus strings are static C strings or null.
            (!p.is_null()).then(|| unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned())
        };
        let msg = text(status.err_msg).unwrap_or_else(|| "unknown error".into());
        let func = text(status.func).map(|f| format!(" (in {f})")).unwrap_or_default();
        SetupError::Init(format!("{what}: {msg}{func}"))
    };
    let mut config = std::mem::MaybeUninit::<ffi::PyConfig>::uninit();
    let c = config.as_mut_ptr();
    // SAFETY: PyConfig_InitPythonConfig fills every field of the config.
    unsafe {
        ffi::PyConfig_InitPythonConfig(c);
        (*c).install_signal_handlers = 0;
    }
    if let Some(exe) = executable {
        use std::os::unix::ffi::OsStrExt;
        let bytes = CString::new(exe.as_os_str().as_bytes())
            .map_err(|_| SetupError::Init(format!("interpreter path {} contains a NUL byte", exe.display())))?;
        // SAFETY: `c` is an initialised config and `executable` one of its string fields.
        let status =
            unsafe { ffi::PyConfig_SetBytesString(c, std::ptr::addr_of_mut!((*c).executable), bytes.as_ptr()) };
        // SAFETY: reading a status returned by CPython.
        if unsafe { ffi::PyStatus_Exception(status) } != 0 {
            // SAFETY: the config was initialised above.
            unsafe { ffi::PyConfig_Clear(c) };
            return Err(status_error("setting the interpreter path", status));
        }
    }
    // SAFETY: an initialised config; Python is not running (the caller's contract).
    let status = unsafe { ffi::Py_InitializeFromConfig(c) };
    // SAFETY: the config was initialised above and is not used again.
    unsafe { ffi::PyConfig_Clear(c) };
    // SAFETY: reading a status returned by CPython.
    if unsafe { ffi::PyStatus_Exception(status) } != 0 {
        let exe = executable.map(|e| format!(" with executable {}", e.display())).unwrap_or_default();
        return Err(status_error(&format!("initialising Python{exe}"), status));
    }
    // SAFETY: this thread holds the GIL right after initialisation; release it for PyO3.
    unsafe { ffi::PyEval_SaveThread() };
    Ok(())
}
