//! KeyboardInterrupt while Rust trains with the GIL released.
//!
//! Python's default SIGINT handler raises KeyboardInterrupt in whatever Python code runs next on
//! the main thread, which during training is gymnasium's `step`: the env would fail half-way
//! through a step and the episode be lost. So for the length of a `learn` / `run` call on the
//! main thread, [`SigintGuard`] replaces the default handler with one that only counts presses,
//! and the training loop reads the count between steps ([`Poller`]), with the example's three
//! levels: once, stop at the end of the episode; twice, after this step; a third press meets the
//! default handler again, which the second press put back, and raises at once. A handler the user
//! installed is left alone; what it raises comes out of `py.check_signals()` at the next poll and
//! stops the run after that step. The ctrlc crate's process-wide handler is never installed here.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use pyo3::prelude::*;
use pyo3::types::PyCFunction;

use crate::runner::Interrupt;

/// How often, at most, a poll between updates attaches to Python to run pending signal
/// handlers: attaching waits for the GIL, which a busy Python thread may hold for its whole
/// switch interval (5 ms), so once per update would slow training while another thread runs.
const POLL_EVERY: Duration = Duration::from_millis(50);

/// The counting SIGINT handler, installed for one call; dropping it puts the previous one back.
pub(crate) struct SigintGuard {
    previous: Option<Py<PyAny>>,
    presses: Arc<AtomicUsize>,
}

impl SigintGuard {
    /// Installs the counting handler if this is the main thread and SIGINT has Python's default
    /// handler; otherwise changes nothing (the count then stays 0).
    pub(crate) fn install(py: Python<'_>) -> PyResult<Self> {
        let presses = Arc::new(AtomicUsize::new(0));
        let threading = py.import("threading")?;
        let signal = py.import("signal")?;
        let on_main = threading.call_method0("current_thread")?.is(&threading.call_method0("main_thread")?);
        let sigint = signal.getattr("SIGINT")?;
        let current = signal.call_method1("getsignal", (&sigint,))?;
        if !on_main || !current.is(&signal.getattr("default_int_handler")?) {
            return Ok(Self { previous: None, presses });
        }
        let count = presses.clone();
        let handler = PyCFunction::new_closure(py, Some(c"gac_sigint"), None, move |args, _kwargs| -> PyResult<()> {
            let py = args.py();
            let n = count.fetch_add(1, Ordering::SeqCst) + 1;
            let msg = if n == 1 {
                "\ngac: KeyboardInterrupt: stopping at the end of this episode (again: after this step)\n"
            } else {
                "\ngac: KeyboardInterrupt: stopping after this step (again: at once, losing the episode in progress)\n"
            };
            let _ = py.import("sys").and_then(|s| s.getattr("stderr")).and_then(|e| e.call_method1("write", (msg,)));
            if n >= 2 {
                let signal = py.import("signal")?;
                signal.call_method1("signal", (signal.getattr("SIGINT")?, signal.getattr("default_int_handler")?))?;
            }
            Ok(())
        })?;
        signal.call_method1("signal", (&sigint, handler))?;
        Ok(Self { previous: Some(current.unbind()), presses })
    }

    pub(crate) fn poller(&self) -> Poller {
        Poller { presses: self.presses.clone(), last: Instant::now(), pending: None }
    }

    /// Key presses seen so far.
    pub(crate) fn presses(&self) -> usize {
        self.presses.load(Ordering::SeqCst)
    }
}

impl Drop for SigintGuard {
    fn drop(&mut self) {
        if let Some(previous) = self.previous.take() {
            Python::attach(|py| {
                let restored =
                    py.import("signal").and_then(|s| s.call_method1("signal", (s.getattr("SIGINT")?, previous)));
                if let Err(e) = restored {
                    e.print(py);
                }
            });
        }
    }
}

/// Read by the training loop (without the GIL) between steps.
pub(crate) struct Poller {
    presses: Arc<AtomicUsize>,
    last: Instant,
    /// An exception raised by a signal handler (a user's own), to raise once training stopped.
    pub(crate) pending: Option<PyErr>,
}

impl Poller {
    /// The interrupt level now; `force` runs Python's pending signal handlers whatever the time
    /// since the last poll (at episode ends, where stopping is cheapest).
    pub(crate) fn poll(&mut self, force: bool) -> Interrupt {
        if self.pending.is_some() {
            return Interrupt::Now;
        }
        if force || self.last.elapsed() >= POLL_EVERY {
            self.last = Instant::now();
            if let Err(e) = Python::attach(|py| py.check_signals()) {
                self.pending = Some(e);
                return Interrupt::Now;
            }
        }
        match self.presses.load(Ordering::SeqCst) {
            0 => Interrupt::None,
            1 => Interrupt::AtEpisodeEnd,
            _ => Interrupt::Now,
        }
    }
}
