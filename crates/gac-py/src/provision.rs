//! First-run provisioning (feature `embed`): a project-local virtual environment made with the
//! Python this binary is linked against, holding pinned versions of gymnasium, MuJoCo and numpy.
//!
//! The venv lives at `<repository root>/.venv` (ignored by git), or wherever `GAC_VENV` points.
//! [`ensure_venv`] is cheap when everything is in place (it reads `pyvenv.cfg` and looks for the
//! pinned packages' `.dist-info` folders); otherwise it runs `python -m venv` and
//! `python -m pip install`, saying so on stderr, and turns any failure into an error that names
//! the command to run by hand. Processes that provision at the same time (two test binaries, a
//! test and the example) take turns through a lock file next to the venv.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::embed::{BASE_EXECUTABLE, PYTHON_FULL_VERSION, PYTHON_VERSION};
use crate::SetupError;

/// What the bridge needs, pinned: gymnasium's MuJoCo extra brings imageio, which the MuJoCo
/// environments import (a bare `gymnasium` + `mujoco` install fails on `gym.make("Hopper-v5")`).
pub const REQUIREMENTS: &[&str] = &["gymnasium[mujoco]==1.4.0", "mujoco==4.0.1", "numpy==2.4.6"];
/// What `--video` adds: gymnasium's `RecordVideo` writes MP4 through MoviePy (which brings
/// imageio-ffmpeg and its own ffmpeg binary). Installed on the first `--video` run only.
pub const VIDEO_REQUIREMENTS: &[&str] = &[crate::VIDEO_REQUIREMENT];

/// Environment variable that overrides the venv's location.
pub const VENV_ENV_VAR: &str = "GAC_VENV";

/// The repository root this crate was built from (`crates/gac-py/../..`).
pub fn repository_root() -> PathBuf {
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    let root = here.parent().and_then(Path::parent).unwrap_or(here);
    std::fs::canonicalize(root).unwrap_or_else(|_| root.to_path_buf())
}

/// `$GAC_VENV` if set, else `<repository root>/.venv`.
pub fn default_venv_dir() -> PathBuf {
    match std::env::var_os(VENV_ENV_VAR) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => repository_root().join(".venv"),
    }
}

/// A provisioned virtual environment.
#[derive(Clone, Debug, PartialEq)]
pub struct Venv {
    pub dir: PathBuf,
    /// `dir/bin/python`.
    pub python: PathBuf,
    pub site_packages: PathBuf,
}

impl Venv {
    fn at(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
            python: dir.join("bin").join("python"),
            site_packages: dir.join("lib").join(format!("python{PYTHON_VERSION}")).join("site-packages"),
        }
    }

    /// The requirements not installed at their pinned version.
    pub fn missing(&self) -> Vec<&'static str> {
        self.missing_of(REQUIREMENTS)
    }

    /// Those of `requirements` not installed at their pinned version.
    pub fn missing_of(&self, requirements: &[&'static str]) -> Vec<&'static str> {
        let installed: Vec<String> = std::fs::read_dir(&self.site_packages)
            .map(|rd| rd.filter_map(|e| e.ok()?.file_name().into_string().ok()).collect())
            .unwrap_or_default();
        requirements
            .iter()
            .copied()
            .filter(|req| {
                let (name, version) = pin(req);
                let want = format!("{}-{version}.dist-info", normalise(name));
                !installed.iter().any(|d| d.eq_ignore_ascii_case(&want))
            })
            .collect()
    }
}

/// `("gymnasium", "1.4.0")` from `"gymnasium[mujoco]==1.4.0"`.
fn pin(req: &str) -> (&str, &str) {
    let (name, version) = req.split_once("==").unwrap_or((req, ""));
    (name.split('[').next().unwrap_or(name), version)
}

/// The name as `.dist-info` folders spell it (PEP 503 / wheel: runs of `-_.` become `_`).
fn normalise(name: &str) -> String {
    name.replace(['-', '.'], "_").to_ascii_lowercase()
}

/// The pip command that installs [`REQUIREMENTS`] with `python`, quoted for a shell.
pub fn install_command(python: &Path) -> String {
    let reqs: Vec<String> = REQUIREMENTS.iter().map(|r| format!("\"{r}\"")).collect();
    format!("{} -m pip install {}", python.display(), reqs.join(" "))
}

/// Installs those of `requirements` (pinned, like [`VIDEO_REQUIREMENTS`]) that the venv at `dir`,
/// already provisioned by [`ensure_venv`], lacks.
pub fn ensure_extra(dir: &Path, requirements: &[&'static str]) -> Result<(), SetupError> {
    let venv = Venv::at(dir);
    let missing = venv.missing_of(requirements);
    if missing.is_empty() {
        return Ok(());
    }
    let _lock = Lock::acquire(dir)?;
    eprintln!("gac: installing {} into {} (first use only; needs PyPI)", missing.join(" "), dir.display());
    let mut cmd = Command::new(&venv.python);
    cmd.args(["-m", "pip", "install", "--disable-pip-version-check", "--no-input", "-q"]).args(&missing);
    run(&mut cmd).map_err(|m| SetupError::Provision {
        step: "installing the Python packages".into(),
        message: format!(
            "pip could not install {}: {m}\nTry by hand: {} -m pip install {}",
            missing.join(", "),
            venv.python.display(),
            missing.iter().map(|r| format!("\"{r}\"")).collect::<Vec<_>>().join(" ")
        ),
    })
}

/// Makes sure `dir` is a venv of the linked Python with [`REQUIREMENTS`] installed, creating and
/// installing what is missing.
pub fn ensure_venv(dir: &Path) -> Result<Venv, SetupError> {
    ensure_venv_with(dir, &[])
}

/// [`ensure_venv`] with extra arguments for `pip install` (the tests point pip at an empty index).
fn ensure_venv_with(dir: &Path, pip_extra: &[&str]) -> Result<Venv, SetupError> {
    let venv = Venv::at(dir);
    if venv.python.exists() && check_pyvenv_cfg(dir).is_ok() && venv.missing().is_empty() {
        return Ok(venv);
    }
    let _lock = Lock::acquire(dir)?;
    let fail = |step: &str, message: String| SetupError::Provision { step: step.into(), message };
    if !venv.python.exists() {
        if BASE_EXECUTABLE.is_empty() || !Path::new(BASE_EXECUTABLE).exists() {
            return Err(fail(
                "finding the Python to create the venv with",
                format!(
                    "this binary was built against Python {PYTHON_VERSION} whose interpreter `{BASE_EXECUTABLE}` \
                     does not exist here; rebuild with PYO3_PYTHON pointing at a Python {PYTHON_VERSION}"
                ),
            ));
        }
        eprintln!(
            "gac: creating the project's Python environment at {} with {BASE_EXECUTABLE} (Python {}); first run only",
            dir.display(),
            if PYTHON_FULL_VERSION.is_empty() { PYTHON_VERSION } else { PYTHON_FULL_VERSION }
        );
        let mut cmd = Command::new(BASE_EXECUTABLE);
        cmd.arg("-m").arg("venv").arg(dir);
        run(&mut cmd).map_err(|m| {
            fail(
                "creating the virtual environment",
                format!(
                    "`{BASE_EXECUTABLE} -m venv {}` failed: {m}\n(on Debian the venv module may need \
                     `apt-get install python3-venv`; or point {VENV_ENV_VAR} at an existing venv of Python {PYTHON_VERSION})",
                    dir.display()
                ),
            )
        })?;
    }
    check_pyvenv_cfg(dir)?;
    let missing = venv.missing();
    if !missing.is_empty() {
        eprintln!(
            "gac: installing {} into {} (first run only; needs PyPI, about a minute)",
            REQUIREMENTS.join(" "),
            dir.display()
        );
        let mut cmd = Command::new(&venv.python);
        cmd.args(["-m", "pip", "install", "--disable-pip-version-check", "--no-input", "-q"])
            .args(pip_extra)
            .args(REQUIREMENTS);
        run(&mut cmd).map_err(|m| {
            fail(
                "installing the Python packages",
                format!(
                    "pip could not install {}: {m}\nTry by hand: {}",
                    missing.join(", "),
                    install_command(&venv.python)
                ),
            )
        })?;
        let still = venv.missing();
        if !still.is_empty() {
            return Err(fail(
                "installing the Python packages",
                format!(
                    "pip finished but {} are still not installed in {}; try by hand: {}",
                    still.join(", "),
                    venv.site_packages.display(),
                    install_command(&venv.python)
                ),
            ));
        }
        eprintln!("gac: Python environment ready");
    }
    Ok(venv)
}

/// A venv made by another Python (another version, or the same version from another install)
/// would load extension modules built for another interpreter: refuse it with the fix.
fn check_pyvenv_cfg(dir: &Path) -> Result<(), SetupError> {
    let path = dir.join("pyvenv.cfg");
    let text = std::fs::read_to_string(&path).map_err(|e| SetupError::Provision {
        step: "reading the venv's pyvenv.cfg".into(),
        message: format!(
            "{}: {e}; {} is not a virtual environment (remove it and run again)",
            path.display(),
            dir.display()
        ),
    })?;
    let get = |key: &str| {
        text.lines().find_map(|l| {
            let (k, v) = l.split_once('=')?;
            (k.trim() == key).then(|| v.trim().to_string())
        })
    };
    let version = get("version").or_else(|| get("version_info")).unwrap_or_default();
    let home = get("home").unwrap_or_default();
    let base_home = Path::new(BASE_EXECUTABLE).parent().map(Path::to_path_buf).unwrap_or_default();
    let same_home = std::fs::canonicalize(&home).ok() == std::fs::canonicalize(&base_home).ok();
    let want_version = if PYTHON_FULL_VERSION.is_empty() { PYTHON_VERSION } else { PYTHON_FULL_VERSION };
    if !version.starts_with(want_version) || !same_home {
        return Err(SetupError::Provision {
            step: "checking the existing virtual environment".into(),
            message: format!(
                "{} was made by Python {version} from {home}, but this binary is linked against Python {want_version} \
                 from {}; remove it (rm -rf {}) and run again, or point {VENV_ENV_VAR} at another folder",
                dir.display(),
                base_home.display(),
                dir.display()
            ),
        });
    }
    Ok(())
}

/// Runs a provisioning command with its output captured; the error holds the exit status and
/// the last lines it printed.
fn run(cmd: &mut Command) -> Result<(), String> {
    let out = cmd.stdin(Stdio::null()).output().map_err(|e| format!("could not start it: {e}"))?;
    if out.status.success() {
        return Ok(());
    }
    let mut text = String::from_utf8_lossy(&out.stdout).into_owned();
    text.push_str(&String::from_utf8_lossy(&out.stderr));
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let tail = lines[lines.len().saturating_sub(15)..].join("\n  ");
    Err(format!("{}; its last output:\n  {tail}", out.status))
}

/// An exclusive lock on provisioning `dir`: a file `<dir>.provision-lock` holding the owner's
/// pid, created atomically. A lock whose owner is gone is taken over.
struct Lock(PathBuf);

impl Lock {
    fn acquire(dir: &Path) -> Result<Self, SetupError> {
        let mut name = dir.file_name().map(|n| n.to_os_string()).unwrap_or_else(|| ".venv".into());
        name.push(".provision-lock");
        let path = dir.with_file_name(name);
        if let Some(parent) = path.parent() {
            let _ = std::fs::create_dir_all(parent);
        }
        let start = Instant::now();
        let mut told = false;
        loop {
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut f) => {
                    let _ = write!(f, "{}", std::process::id());
                    return Ok(Self(path));
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let owner = std::fs::read_to_string(&path).ok().and_then(|s| s.trim().parse::<u32>().ok());
                    let alive = owner.is_some_and(|pid| Path::new(&format!("/proc/{pid}")).exists());
                    if !alive && start.elapsed() > Duration::from_secs(2) {
                        // The owner died (or never wrote its pid): take the lock over.
                        let _ = std::fs::remove_file(&path);
                        continue;
                    }
                    if !told {
                        eprintln!("gac: waiting for another process to finish provisioning {}", dir.display());
                        told = true;
                    }
                    if start.elapsed() > Duration::from_secs(1800) {
                        return Err(SetupError::Provision {
                            step: "waiting for the provisioning lock".into(),
                            message: format!(
                                "{} is still held after 30 minutes; remove it if no gac process runs",
                                path.display()
                            ),
                        });
                    }
                    std::thread::sleep(Duration::from_millis(200));
                }
                Err(e) => {
                    return Err(SetupError::Provision {
                        step: "taking the provisioning lock".into(),
                        message: format!("{}: {e}", path.display()),
                    })
                }
            }
        }
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pins_parse_and_normalise() {
        assert_eq!(pin("gymnasium[mujoco]==1.4.0"), ("gymnasium", "1.4.0"));
        assert_eq!(pin("numpy==2.4.6"), ("numpy", "2.4.6"));
        assert_eq!(normalise("Farama-Notifications"), "farama_notifications");
    }

    #[test]
    fn missing_lists_what_is_not_installed() {
        let dir = std::env::temp_dir().join(format!("gac-py-missing-{}", std::process::id()));
        let venv = Venv::at(&dir);
        std::fs::create_dir_all(&venv.site_packages).unwrap();
        assert_eq!(venv.missing(), REQUIREMENTS.to_vec());
        std::fs::create_dir_all(venv.site_packages.join("gymnasium-1.4.0.dist-info")).unwrap();
        std::fs::create_dir_all(venv.site_packages.join("numpy-1.0.0.dist-info")).unwrap();
        assert_eq!(venv.missing(), vec!["mujoco==4.0.1", "numpy==2.4.6"]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A fresh venv is created with the linked Python; pip failing (here: an empty package
    /// index, so no network is needed) is an error that names the packages and the command.
    #[test]
    fn provisioning_creates_the_venv_and_reports_a_failed_install() {
        let root = std::env::temp_dir().join(format!("gac-py-provision-{}", std::process::id()));
        let (dir, index) = (root.join("venv"), root.join("empty-index"));
        std::fs::create_dir_all(&index).unwrap();
        let index_arg = index.display().to_string();
        let err = ensure_venv_with(&dir, &["--no-index", "--find-links", &index_arg]).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, SetupError::Provision { .. }), "{msg}");
        assert!(msg.contains("gymnasium[mujoco]==1.4.0") && msg.contains("-m pip install"), "{msg}");
        assert!(msg.contains("No matching distribution") || msg.contains("Could not find"), "{msg}");
        // The venv itself was made, by the linked Python.
        assert!(dir.join("bin").join("python").exists());
        check_pyvenv_cfg(&dir).unwrap();
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_foreign_venv_is_refused_with_the_fix() {
        let dir = std::env::temp_dir().join(format!("gac-py-foreign-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("pyvenv.cfg"), "home = /nowhere/bin\nversion = 3.1.0\n").unwrap();
        let msg = check_pyvenv_cfg(&dir).unwrap_err().to_string();
        assert!(msg.contains("rm -rf") && msg.contains("3.1.0"), "{msg}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
