//! The thread knob ([`set_threads`], [`with_threads`]), the fork every parallel part of gac-nn
//! goes through ([`fork`]: 2 parts on one spinning helper thread, more on rayon), and element-wise
//! loops over rows split over those threads. It imports nothing from the kernels: the products
//! and the loops between them both call into it.
//!
//! Measured in the paper-preset iteration (BENCHMARKS.md, tuning constants: `par::parts`): once
//! the products ran on both cores, the GRU gates, their backward, the cosine embeddings and the
//! actor's gathers still ran on one and took about a fifth of the time. The rows of such a loop
//! do not depend on one another, so a part computes exactly the bits the whole loop would: the
//! results are the same for every thread count (tested here and in tests/parallel.rs).
//!
//! Two parts go to the helper thread when it is free (as the products' two parts do), so the one
//! thread that spins between products also takes the loops between them and stays warm.

use std::ops::Range;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};

use rayon::prelude::*;

static THREADS: AtomicUsize = AtomicUsize::new(0);

/// Sets the number of threads products may use (0: rayon's global pool size).
pub fn set_threads(n: usize) {
    THREADS.store(n, Ordering::Relaxed);
}

thread_local! {
    static THREAD_OVERRIDE: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Runs `f` with products on this thread limited to `n` threads (1: single-threaded), whatever
/// the global setting; for tasks that are themselves spread over a thread pool.
pub fn with_threads<R>(n: usize, f: impl FnOnce() -> R) -> R {
    let previous = THREAD_OVERRIDE.with(|c| c.replace(n));
    let result = f();
    THREAD_OVERRIDE.with(|c| c.set(previous));
    result
}

/// The thread count products use now.
pub fn threads() -> usize {
    let local = THREAD_OVERRIDE.with(|c| c.get());
    if local > 0 {
        return local;
    }
    match THREADS.load(Ordering::Relaxed) {
        0 => rayon::current_num_threads().max(1),
        n => n,
    }
}

/// Whether 2-part AMX products may use the helper thread (else rayon); benches and tests compare
/// both. `GAC_AMX_FORK=rayon` in the environment also switches it off.
#[doc(hidden)]
pub static USE_HELPER: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// How many 2-part splits ran their second part on the helper thread (tests check it moves).
#[doc(hidden)]
pub static HELPER_CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// How long the helper thread spin-waits for the next job before it parks.
const HELPER_SPIN: std::time::Duration = std::time::Duration::from_micros(500);

/// `USE_HELPER`, unless `GAC_AMX_FORK=rayon` was set when the first product split.
fn use_helper() -> bool {
    static FROM_ENV: OnceLock<bool> = OnceLock::new();
    *FROM_ENV.get_or_init(|| std::env::var("GAC_AMX_FORK").map_or(true, |v| v != "rayon"))
        && USE_HELPER.load(Ordering::Relaxed)
}

/// One helper thread for the 2-part splits. Measured (BENCHMARKS.md, tuning constants:
/// `helper thread for 2-part splits`): with rayon's workers, which sleep between and at the end
/// of calls, both halves of a product ran at about half speed on this VM (the 2-thread tile
/// loop no faster than one thread), while a helper that spin-waits between calls, as OpenMP's
/// workers do, ran them at full speed (1.7-1.9x one thread).
struct Helper {
    /// Taken by the one caller that uses the helper at a time (others fall back to rayon);
    /// an atomic flag rather than a mutex, so that a panicking part cannot poison it.
    busy: AtomicBool,
    /// Call number of the job posted, and of the job finished.
    go: AtomicUsize,
    done: AtomicUsize,
    /// The payload of a panic in the helper's part, handed to the caller.
    panic: Mutex<Option<Box<dyn std::any::Any + Send>>>,
    /// The job: the address of the caller's `Job` (a local of `fork`); valid while the caller
    /// waits for `done` (it does, also when unwinding).
    job: std::sync::atomic::AtomicPtr<()>,
    thread: std::thread::Thread,
    /// The process that started the thread: a child made by fork(2) has no helper thread.
    pid: u32,
}

/// The helper, started on first use; None if the thread could not be started.
fn helper() -> Option<&'static Helper> {
    static HELPER: OnceLock<Option<&'static Helper>> = OnceLock::new();
    *HELPER.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::channel::<&'static Helper>();
        let handle = std::thread::Builder::new()
            .name("gac-amx-helper".into())
            .spawn(move || {
                if let Ok(h) = rx.recv() {
                    helper_loop(h)
                }
            })
            .ok()?;
        let h: &'static Helper = Box::leak(Box::new(Helper {
            busy: AtomicBool::new(false),
            go: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            panic: Mutex::new(None),
            job: std::sync::atomic::AtomicPtr::new(std::ptr::null_mut()),
            thread: handle.thread().clone(),
            pid: std::process::id(),
        }));
        tx.send(h).ok()?;
        Some(h)
    })
}

type Job<'a> = &'a (dyn Fn(usize) + Sync);

fn helper_loop(h: &'static Helper) {
    let mut last = 0;
    loop {
        let start = std::time::Instant::now();
        let mut spins = 0u32;
        let call = loop {
            let c = h.go.load(Ordering::Acquire);
            if c != last {
                break c;
            }
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(256) && start.elapsed() > HELPER_SPIN {
                std::thread::park_timeout(std::time::Duration::from_millis(100));
            } else {
                std::hint::spin_loop();
            }
        };
        last = call;
        // SAFETY: the caller stored the address of a live `Job` before `go` (Release, read
        // above with Acquire) and keeps it alive until `done` says `call`.
        let job: Job<'_> = unsafe { *h.job.load(Ordering::Relaxed).cast::<Job<'_>>() };
        if let Err(payload) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job(1))) {
            *h.panic.lock().unwrap_or_else(|e| e.into_inner()) = Some(payload);
        }
        h.done.store(call, Ordering::Release);
    }
}

/// How long a caller spins for the helper's part before it yields between checks.
const CALLER_SPIN: std::time::Duration = std::time::Duration::from_micros(100);

/// Waits (spinning, then yielding) until the helper finished call `call`, then frees it.
struct WaitHelper(&'static Helper, usize);

impl Drop for WaitHelper {
    fn drop(&mut self) {
        let start = std::time::Instant::now();
        let mut spins = 0u32;
        while self.0.done.load(Ordering::Acquire) != self.1 {
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) && start.elapsed() > CALLER_SPIN {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
        self.0.busy.store(false, Ordering::Release);
    }
}

/// Runs `f(0)`, ..., `f(t - 1)` in parallel: with t = 2 part 1 on the helper thread (when no
/// other product holds it) and part 0 here, else on rayon. The partition is the caller's, so
/// the results do not depend on which thread runs a part.
pub fn fork(t: usize, f: Job<'_>) {
    if t <= 1 {
        f(0);
        return;
    }
    if t == 2 && use_helper() {
        if let Some(h) = helper() {
            if h.pid != std::process::id() {
                // A child of fork(2): neither the helper nor rayon's workers exist here.
                f(0);
                f(1);
                return;
            }
            if h.busy.compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed).is_ok() {
                let call = h.go.load(Ordering::Relaxed) + 1;
                // A payload left by a call whose own part panicked too is not this call's.
                h.panic.lock().unwrap_or_else(|e| e.into_inner()).take();
                // The helper reads `f` through this address only until `WaitHelper` below
                // has seen `done == call`, before `f` and this local go out of scope.
                let job: Job<'_> = f;
                h.job.store((&job as *const Job<'_>).cast_mut().cast(), Ordering::Relaxed);
                h.go.store(call, Ordering::Release);
                h.thread.unpark();
                HELPER_CALLS.fetch_add(1, Ordering::Relaxed);
                {
                    let _wait = WaitHelper(h, call);
                    f(0);
                }
                if let Some(payload) = h.panic.lock().unwrap_or_else(|e| e.into_inner()).take() {
                    std::panic::resume_unwind(payload);
                }
                return;
            }
        }
    }
    (0..t).into_par_iter().for_each(f);
}

/// Elements (rows x row work) below which a loop stays on the calling thread: handing a part to
/// another thread costs some microseconds, about what 20-30k simple element updates take.
pub const MIN_PART_WORK: usize = 32 * 1024;

/// How many parts to cut `rows` rows of about `row_work` element updates each into: one below
/// 2 x [`MIN_PART_WORK`], else up to [`threads`].
pub fn parts(rows: usize, row_work: usize) -> usize {
    let work = rows.saturating_mul(row_work);
    let t = threads();
    if t <= 1 || work < 2 * MIN_PART_WORK {
        return 1;
    }
    t.min(rows).min(work / MIN_PART_WORK).max(1)
}

/// The rows of part `i` of `parts` over `rows` rows: contiguous, in order, sizes differing by at
/// most one.
pub fn part_rows(rows: usize, parts: usize, i: usize) -> Range<usize> {
    i * rows / parts..(i + 1) * rows / parts
}

/// `buf` (rows of `row_len`) cut into the row ranges of [`part_rows`], in order; `buf` may be
/// longer than `rows * row_len` (the rest is left out). Allocates nothing.
pub fn split_rows<T>(buf: &mut [T], row_len: usize, rows: usize, parts: usize) -> impl Iterator<Item = &mut [T]> {
    assert!(buf.len() >= rows * row_len, "split_rows: {} values for {rows} rows of {row_len}", buf.len());
    let mut rest = &mut buf[..rows * row_len];
    (0..parts).map(move |i| {
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(part_rows(rows, parts, i).len() * row_len);
        rest = tail;
        head
    })
}

/// Runs `f` on every state, in parallel where there are several: the states are the parts' own
/// data (their row range and the output rows they write), built by the caller with
/// [`part_rows`] and [`split_rows`]. Up to [`INLINE_PARTS`] states need no allocation.
///
/// A part may run on another thread, which does not see this thread's settings
/// ([`with_threads`], [`crate::kernel::with_precision`], frozen scopes): parts are element-wise
/// loops and must not call products or `par` themselves.
pub fn run<S: Send>(states: impl IntoIterator<Item = S>, f: impl Fn(S) + Sync) {
    let mut states = states.into_iter();
    let Some(first) = states.next() else { return };
    let Some(second) = states.next() else { return f(first) };
    let inline: [Mutex<Option<S>>; INLINE_PARTS] = std::array::from_fn(|_| Mutex::new(None));
    let mut overflow = Vec::new();
    let mut n = 0;
    for s in [first, second].into_iter().chain(states) {
        match inline.get(n) {
            Some(cell) => *cell.lock().unwrap_or_else(|e| e.into_inner()) = Some(s),
            None => overflow.push(Mutex::new(Some(s))),
        }
        n += 1;
    }
    fork(n, &|i| {
        let cell = inline.get(i).unwrap_or_else(|| &overflow[i - INLINE_PARTS]);
        let state = cell.lock().unwrap_or_else(|e| e.into_inner()).take();
        f(state.expect("par::run: every part runs once"))
    });
}

/// A buffer of rows written from several threads at once, each thread its own rows: the outputs
/// of [`crate::kernel::matmul_bands`]'s callbacks, whose row ranges the kernel hands out
/// disjoint.
pub struct DisjointRows<'a, T> {
    ptr: *mut T,
    rows: usize,
    row_len: usize,
    _buf: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: the rows handed out by `rows` are disjoint (its contract), so sharing the wrapper
// shares no element between threads.
unsafe impl<T: Send> Send for DisjointRows<'_, T> {}
// SAFETY: as above.
unsafe impl<T: Send> Sync for DisjointRows<'_, T> {}

impl<'a, T> DisjointRows<'a, T> {
    /// The whole rows of `buf` (`row_len` values each; a shorter tail is left out).
    pub fn new(buf: &'a mut [T], row_len: usize) -> Self {
        let rows = buf.len().checked_div(row_len).unwrap_or(0);
        Self { ptr: buf.as_mut_ptr(), rows, row_len, _buf: std::marker::PhantomData }
    }

    /// Rows `r` of the buffer.
    ///
    /// # Safety
    /// No two slices alive at the same time may share a row.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn rows(&self, r: Range<usize>) -> &mut [T] {
        assert!(r.start <= r.end && r.end <= self.rows, "DisjointRows: rows {r:?} of {}", self.rows);
        // SAFETY: inside the buffer (checked); exclusive by the caller's contract.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(r.start * self.row_len), r.len() * self.row_len) }
    }
}

/// Parts whose states [`run`] keeps on the stack.
pub const INLINE_PARTS: usize = 8;

/// `f(rows, out_rows)` over the parts of `rows` rows, `out` holding `row_len` values per row:
/// the common case of a loop with one output.
pub fn for_rows<T: Send>(
    out: &mut [T],
    row_len: usize,
    rows: usize,
    row_work: usize,
    f: impl Fn(Range<usize>, &mut [T]) + Sync,
) {
    let n = parts(rows, row_work);
    run(split_rows(out, row_len, rows, n).enumerate(), |(i, o)| f(part_rows(rows, n, i), o));
}

/// `acc[j] += sum over rows of m[row][j]`, `m` row-major with rows of `acc.len()`: the bias
/// gradients. Split by columns, each part summing all rows for its columns in order, so every
/// sum is added up in the same order whatever the thread count.
pub fn add_column_sums<T: crate::Scalar>(acc: &mut [T], m: &[T]) {
    let width = acc.len();
    if width == 0 {
        return;
    }
    let rows = m.len() / width;
    let n = parts(width, rows);
    let mut start = 0;
    let states = split_rows(acc, 1, width, n).map(|part| {
        let cols = start..start + part.len();
        start = cols.end;
        (cols, part)
    });
    run(states, |(cols, part)| {
        for row in m.chunks_exact(width) {
            for (a, &v) in part.iter_mut().zip(&row[cols.clone()]) {
                *a += v;
            }
        }
    });
}

/// `dst.copy_from_slice(src)`, large copies split over the product threads.
pub fn copy<T: Copy + Send + Sync>(dst: &mut [T], src: &[T]) {
    assert_eq!(dst.len(), src.len(), "par::copy: lengths differ");
    let len = dst.len();
    for_rows(dst, 1, len, 1, |rows, part| part.copy_from_slice(&src[rows]));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_parts_cover_every_row_once_in_order() {
        for rows in [1, 2, 3, 7, 100, 8193] {
            for n in 1..=5usize.min(rows) {
                let mut next = 0;
                for i in 0..n {
                    let r = part_rows(rows, n, i);
                    assert_eq!(r.start, next);
                    assert!(r.len() == rows / n || r.len() == rows / n + 1);
                    next = r.end;
                }
                assert_eq!(next, rows);
            }
        }
    }

    #[test]
    fn small_loops_stay_on_one_thread_and_large_ones_split() {
        with_threads(2, || {
            assert_eq!(parts(10, 10), 1);
            assert_eq!(parts(1, 1 << 20), 1, "one row cannot be split");
            assert_eq!(parts(8192, 400), 2);
        });
        with_threads(1, || assert_eq!(parts(8192, 400), 1));
    }

    #[test]
    fn every_part_writes_its_own_rows() {
        let (rows, w) = (1001, 97);
        let mut out = vec![0.0f64; rows * w + 5];
        with_threads(3, || {
            for_rows(&mut out, w, rows, 1 << 10, |range, o| {
                for (r, row) in range.zip(o.chunks_exact_mut(w)) {
                    for (j, v) in row.iter_mut().enumerate() {
                        *v += (r * w + j) as f64;
                    }
                }
            })
        });
        for (i, v) in out[..rows * w].iter().enumerate() {
            assert_eq!(*v, i as f64);
        }
        assert!(out[rows * w..].iter().all(|&v| v == 0.0), "past the rows nothing is written");
    }

    #[test]
    fn a_panic_in_a_part_reaches_the_caller() {
        let result = std::panic::catch_unwind(|| {
            with_threads(2, || {
                run(vec![0usize, 1], |i| {
                    if i == 1 {
                        panic!("part 1 failed");
                    }
                })
            })
        });
        assert!(result.is_err());
        // The helper is free again afterwards.
        let mut out = vec![0u8; 2 * MIN_PART_WORK];
        with_threads(2, || for_rows(&mut out, 1, 2 * MIN_PART_WORK, 1, |_, o| o.fill(1)));
        assert!(out.iter().all(|&v| v == 1));
    }

    #[test]
    fn column_sums_are_the_same_bits_on_any_thread_count() {
        let (rows, width) = (3000, 1200);
        let m: Vec<f32> = (0..rows * width).map(|i| ((i * 7919) % 2001) as f32 * 1e-3 - 1.0).collect();
        let sums = |threads| {
            let mut acc: Vec<f32> = (0..width).map(|j| j as f32 * 0.5).collect();
            with_threads(threads, || add_column_sums(&mut acc, &m));
            acc
        };
        let one = sums(1);
        assert_eq!(one, sums(2));
        assert_eq!(one, sums(3));
        let by_rows: Vec<f32> =
            (0..width).map(|j| (0..rows).fold(j as f32 * 0.5, |acc, r| acc + m[r * width + j])).collect();
        assert_eq!(one, by_rows, "row by row, in order");
    }
}
