//! Where `progress_bar=True` draws: straight to the process's stderr when Python's `sys.stderr`
//! is a terminal, else through `sys.stderr` itself. Jupyter, IDE consoles and pytest's capture
//! replace `sys.stderr` with an object that is not fd 2, so a bar drawn on fd 2 lands in the
//! kernel's log or nowhere; there the bar is written as `\r`-led lines, which notebooks redraw
//! in place as they do tqdm's.

use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use indicatif::{ProgressDrawTarget, TermLike};
use pyo3::prelude::*;

/// Redraws a second through `sys.stderr`: each is a Python call, and a redirected log keeps them.
const PYTHON_STDERR_HZ: u8 = 1;

/// The bar's target for `progress_bar` (hidden when false or when `sys.stderr` is None), and what
/// ends its line once the bar is done.
pub(crate) fn target(py: Python<'_>, progress_bar: bool) -> (ProgressDrawTarget, LineEnd) {
    let none = LineEnd(None);
    if !progress_bar {
        return (ProgressDrawTarget::hidden(), none);
    }
    let Ok(stderr) = py.import("sys").and_then(|sys| sys.getattr("stderr")) else {
        return (ProgressDrawTarget::hidden(), none);
    };
    if stderr.is_none() {
        return (ProgressDrawTarget::hidden(), none);
    }
    let is_tty = stderr.call_method0("isatty").and_then(|t| t.is_truthy()).unwrap_or(false);
    if is_tty {
        return (ProgressDrawTarget::stderr_with_hz(4), none);
    }
    // At least the template's fixed text, so that the bar stays one line (indicatif skips a
    // draw taller than `height`).
    let width = py
        .import("shutil")
        .and_then(|shutil| shutil.call_method0("get_terminal_size"))
        .and_then(|size| size.getattr("columns"))
        .and_then(|c| c.extract::<u16>())
        .unwrap_or(100)
        .clamp(100, 200);
    let shared = Arc::new(Shared::default());
    let term = PythonStderr { width, pending: Mutex::new(String::new()), shared: shared.clone() };
    (ProgressDrawTarget::term_like_with_hz(Box::new(term), PYTHON_STDERR_HZ), LineEnd(Some(shared)))
}

/// What the bar's target and its [`LineEnd`] share.
#[derive(Debug, Default)]
struct Shared {
    /// Whether the last line written is the bar's, not yet ended.
    open: AtomicBool,
    /// The newest frame not written yet (it came under a second after the last one), and when
    /// a frame was last written.
    held: Mutex<(Option<String>, Option<Instant>)>,
}

/// Writes the bar's last frame if it was held back, then ends its line on `sys.stderr`, so that
/// what is written next starts a line of its own; nothing for a terminal, which wraps by itself.
pub(crate) struct LineEnd(Option<Arc<Shared>>);

/// Any exit, an error's or a panic's included, leaves no frame held back and no line open.
impl Drop for LineEnd {
    fn drop(&mut self) {
        let Some(shared) = &self.0 else { return };
        let held = shared.held.lock().unwrap_or_else(|e| e.into_inner()).0.is_some();
        if held || shared.open.load(Ordering::SeqCst) {
            Python::attach(|py| self.finish(py));
        }
    }
}

impl LineEnd {
    pub(crate) fn finish(&self, py: Python<'_>) {
        let Some(shared) = &self.0 else { return };
        let held = shared.held.lock().unwrap_or_else(|e| e.into_inner()).0.take();
        if let Some(frame) = held {
            let _ = write_stderr(py, &frame);
            shared.open.store(true, Ordering::SeqCst);
        }
        if shared.open.swap(false, Ordering::SeqCst) {
            say(py, "");
        }
    }
}

/// `line` and a newline on `sys.stderr`, so that `gac.run`'s lines reach a notebook; on fd 2 if
/// that fails (None, or a broken stream).
pub(crate) fn say(py: Python<'_>, line: &str) {
    if write_stderr(py, &format!("{line}\n")).is_err() {
        eprintln!("{line}");
    }
}

/// `text` written to `sys.stderr` and flushed; an error where it is None or the write fails (a
/// Ctrl-C raised inside the write is raised again, `keep_interrupt`).
fn write_stderr(py: Python<'_>, text: &str) -> PyResult<()> {
    let written = py.import("sys").and_then(|sys| sys.getattr("stderr")).and_then(|stderr| {
        if stderr.is_none() {
            return Err(pyo3::exceptions::PyValueError::new_err("sys.stderr is None"));
        }
        stderr.call_method1("write", (text,))?;
        stderr.call_method0("flush").map(|_| ())
    });
    if let Err(e) = &written {
        keep_interrupt(py, e);
    }
    written
}

/// A Ctrl-C whose handler raised inside a write (Python runs pending signal handlers there) is
/// raised again at the next signal check, so that the training loop still sees the press.
fn keep_interrupt(py: Python<'_>, e: &PyErr) {
    if e.is_instance_of::<pyo3::exceptions::PyKeyboardInterrupt>(py) {
        // SAFETY: called with the GIL held (`py`); it only flags SIGINT as pending.
        unsafe { pyo3::ffi::PyErr_SetInterrupt() };
    }
}

/// A one-line terminal on `sys.stderr`: it cannot move the cursor up, so only a single bar fits.
/// It writes about a frame a second: indicatif's rate limit lets a burst of 20 through
/// at the start, each a line in a redirected log.
#[derive(Debug)]
struct PythonStderr {
    width: u16,
    /// What the current draw wrote so far; sent on `flush`.
    pending: Mutex<String>,
    shared: Arc<Shared>,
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
        // Lines are never counted as wrapped (`width` fits the template), so any height works.
        u16::MAX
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
        // A frame's line: what follows its last newline, less the `\r`s and blanks of clearing.
        let shows_bar = !text.rsplit('\n').next().unwrap_or("").trim_matches(['\r', ' ']).is_empty();
        let now = Instant::now();
        {
            let mut held = self.shared.held.lock().unwrap_or_else(|e| e.into_inner());
            let recent = held.1.is_some_and(|at| now - at < Duration::from_millis(900));
            // Only a redraw of a bar already on the line waits; a clear (before a line of text)
            // or the first frame after one is written at once.
            if shows_bar && recent && self.shared.open.load(Ordering::SeqCst) && !text.contains('\n') {
                held.0 = Some(text);
                return Ok(());
            }
            *held = (None, if shows_bar { Some(now) } else { held.1 });
        }
        self.shared.open.store(shows_bar, Ordering::SeqCst);
        Python::attach(|py| write_stderr(py, &text).map_err(|e| io::Error::other(e.to_string())))
    }
}
