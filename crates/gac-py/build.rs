//! Records which Python this crate is built against, and makes embedding programs load exactly
//! that libpython.
//!
//! PyO3's own build script links `-lpython3.X` and adds `-L <libdir>`, but nothing tells the
//! dynamic loader where that library lives at run time, so a binary can silently load another
//! libpython of the same name (Debian ships one in /lib) than the one it was built for. With the `embed` feature, and unless maturin is building
//! the extension module (`PYO3_BUILD_EXTENSION_MODULE`), this script:
//! - adds `-Wl,-rpath,<libdir>` to this crate's own binaries, tests and examples (Cargo applies a
//!   build script's link arguments to its own package only);
//! - puts a link to the exact libpython in `OUT_DIR/libpython/` and declares that folder a
//!   native search path, which `cargo run` and `cargo test` put first on the loader's path for
//!   every binary that depends on this crate (the root package's example and tests);
//! - exports the library's real path, so that [`crate::embed`] can check at start-up which file
//!   was loaded and, for a bare binary started without Cargo, start itself again with the right
//!   loader path.
//!
//! It also exports the interpreter's version, prefix and base executable (the one that creates
//! the project's virtual environment), so that the venv is made with the Python the binary is
//! linked against.

use std::env;
use std::path::{Path, PathBuf};
use std::process::Command;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=PYO3_BUILD_EXTENSION_MODULE");
    let config = pyo3_build_config::get();
    let extension_module = env::var_os("PYO3_BUILD_EXTENSION_MODULE").is_some();
    let embed = env::var_os("CARGO_FEATURE_EMBED").is_some();

    let executable = config.executable().map(str::to_owned).unwrap_or_default();
    // What the interpreter says about itself: version, base prefix, the base install's bin
    // folder (sysconfig describes the base install even when run from inside a venv).
    let facts = if executable.is_empty() { None } else { interpreter_facts(&executable) };
    let (full_version, base_prefix, bindir) = facts.unwrap_or_default();
    let version = format!("{}.{}", config.version().major, config.version().minor);
    let base_executable = if bindir.is_empty() {
        executable.clone()
    } else {
        let candidate = Path::new(&bindir).join(format!("python{version}"));
        if candidate.exists() {
            candidate.display().to_string()
        } else {
            executable.clone()
        }
    };
    println!("cargo:rustc-env=GAC_PY_VERSION={version}");
    println!("cargo:rustc-env=GAC_PY_FULL_VERSION={full_version}");
    println!("cargo:rustc-env=GAC_PY_BASE_PREFIX={base_prefix}");
    println!("cargo:rustc-env=GAC_PY_BASE_EXECUTABLE={base_executable}");

    let mut library = String::new();
    let mut libdir = String::new();
    if let (Some(dir), Some(name), true) = (config.lib_dir(), config.lib_name(), config.shared()) {
        libdir = dir.to_owned();
        let linked = Path::new(dir).join(format!("lib{name}.so"));
        // The loader opens the file named by the library's SONAME (libpython3.11.so.1.0), which
        // the unversioned link name points to: the real path identifies both.
        if let Ok(real) = std::fs::canonicalize(&linked) {
            library = real.display().to_string();
        }
    }
    println!("cargo:rustc-env=GAC_PY_LIBDIR={libdir}");
    println!("cargo:rustc-env=GAC_PY_LIBRARY={library}");

    if embed && !extension_module && !libdir.is_empty() && cfg!(target_os = "linux") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{libdir}");
        if !library.is_empty() {
            if let Some(dir) = loader_dir(&library) {
                println!("cargo:rustc-link-search=native={}", dir.display());
            }
        }
    }
}

/// `(full version, base prefix, base bindir)` from the interpreter itself.
fn interpreter_facts(executable: &str) -> Option<(String, String, String)> {
    let script = "import sys, sysconfig\n\
                  print(sys.version.split()[0])\n\
                  print(sys.base_prefix)\n\
                  print(sysconfig.get_config_var('BINDIR') or '')\n";
    let out = Command::new(executable).args(["-I", "-c", script]).output().ok()?;
    if !out.status.success() {
        return None;
    }
    let text = String::from_utf8(out.stdout).ok()?;
    let mut lines = text.lines().map(str::to_owned);
    Some((lines.next()?, lines.next()?, lines.next().unwrap_or_default()))
}

/// `OUT_DIR/libpython/` holding a link, named by the library's file name (its SONAME on
/// CPython builds), to the exact libpython this build links.
fn loader_dir(library: &str) -> Option<PathBuf> {
    let out = PathBuf::from(env::var_os("OUT_DIR")?);
    let dir = out.join("libpython");
    std::fs::create_dir_all(&dir).ok()?;
    let name = Path::new(library).file_name()?;
    let link = dir.join(name);
    let _ = std::fs::remove_file(&link);
    #[cfg(unix)]
    std::os::unix::fs::symlink(library, &link).ok()?;
    Some(dir)
}
