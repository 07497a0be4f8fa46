//! Where `progress_bar=True` draws: straight to the process's stderr when Python's `sys.stderr`
//! is a terminal, else through `sys.stderr` itself. Jupyter, IDE consoles and pytest's capture
//! replace `sys.stderr` with an object that is not fd 2, so a bar drawn on fd 2 lands in the
//! kernel's log or nowhere; there the bar is written as `\r`-led lines, which notebooks redraw
//! in place as they do tqdm's.

use std::io;
use std::sync::Mutex;

use indicatif::{ProgressDrawTarget, TermLike};
use pyo3::prelude::*;

/// Redraws a second through `sys.stderr`: each is a Python call, and a redirected log keeps them.
const PYTHON_STDERR_HZ: u8 = 1;

/// The bar's target for `progress_bar` (hidden when false or when `sys.stderr` is None).
pub(crate) fn target(py: Python<'_>, progress_bar: bool) -> ProgressDrawTarget {
    if !progress_bar {
        return ProgressDrawTarget::hidden();
    }
    let Ok(stderr) = py.import("sys").and_then(|sys| sys.getattr("stderr")) else {
        return ProgressDrawTarget::hidden();
    };
    if stderr.is_none() {
        return ProgressDrawTarget::hidden();
    }
    let is_tty = stderr.call_method0("isatty").and_then(|t| t.is_truthy()).unwrap_or(false);
    if is_tty {
        return ProgressDrawTarget::stderr_with_hz(4);
    }
    let width = py
        .import("shutil")
        .and_then(|shutil| shutil.call_method0("get_terminal_size"))
        .and_then(|size| size.getattr("columns"))
        .and_then(|c| c.extract::<u16>())
        .unwrap_or(100)
        .clamp(40, 200);
    ProgressDrawTarget::term_like_with_hz(
        Box::new(PythonStderr { width, pending: Mutex::new(String::new()) }),
        PYTHON_STDERR_HZ,
    )
}

/// `line` and a newline on `sys.stderr`, so that `gac.run`'s lines reach a notebook; on fd 2 if
/// that fails (None, or a broken stream).
pub(crate) fn say(py: Python<'_>, line: &str) {
    let written = py.import("sys").and_then(|sys| sys.getattr("stderr")).and_then(|stderr| {
        if stderr.is_none() {
            return Err(pyo3::exceptions::PyValueError::new_err("sys.stderr is None"));
        }
        stderr.call_method1("write", (format!("{line}\n"),))?;
        stderr.call_method0("flush").map(|_| ())
    });
    if written.is_err() {
        eprintln!("{line}");
    }
}

/// A one-line terminal on `sys.stderr`: it cannot move the cursor up, so only a single bar fits.
#[derive(Debug)]
struct PythonStderr {
    width: u16,
    /// What the current draw wrote so far; sent on `flush`.
    pending: Mutex<String>,
}

impl PythonStderr {
    fn push(&self, s: &str) {
        self.pending.lock().unwrap_or_else(|e| e.into_inner()).push_str(s);
    }
}

impl TermLike for PythonStderr {
    fn width(&self) -> u16 {
        self.width
    }

    fn height(&self) -> u16 {
        1
    }

    fn move_cursor_up(&self, _n: usize) -> io::Result<()> {
        Ok(())
    }

    fn move_cursor_down(&self, _n: usize) -> io::Result<()> {
        Ok(())
    }

    fn move_cursor_right(&self, _n: usize) -> io::Result<()> {
        Ok(())
    }

    fn move_cursor_left(&self, _n: usize) -> io::Result<()> {
        Ok(())
    }

    fn write_line(&self, s: &str) -> io::Result<()> {
        self.push(s);
        self.push("\n");
        Ok(())
    }

    fn write_str(&self, s: &str) -> io::Result<()> {
        self.push(s);
        Ok(())
    }

    fn clear_line(&self) -> io::Result<()> {
        // Blanks as well, for consoles that take `\r` as only a carriage return.
        self.push(&format!("\r{}\r", " ".repeat(usize::from(self.width))));
        Ok(())
    }

    fn flush(&self) -> io::Result<()> {
        let text = std::mem::take(&mut *self.pending.lock().unwrap_or_else(|e| e.into_inner()));
        if text.is_empty() {
            return Ok(());
        }
        Python::attach(|py| {
            let stderr = py.import("sys")?.getattr("stderr")?;
            if !stderr.is_none() {
                stderr.call_method1("write", (text,))?;
                stderr.call_method0("flush")?;
            }
            Ok::<_, PyErr>(())
        })
        .map_err(|e| io::Error::other(e.to_string()))
    }
}
