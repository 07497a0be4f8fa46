//! Where products spend their time, by path and shape: a profiling aid (`benches/products.rs`)
//! that splits an update's time among its products where a sampling profiler's call graphs are too
//! shallow to. [`start`] turns it on, [`finish`] turns it off and returns the totals. Off, the
//! default, it costs one relaxed atomic load per product and allocates nothing.
//!
//! A product is timed from its entry into a kernel to its return, on the calling thread,
//! whatever threads it uses inside; a product called inside another (the bf16 emulation's f32
//! products) counts once, in the outer one. Band products on the bf16 tiles
//! ([`super::matmul_bands`]) run their consumer inside the kernel, so its time is in theirs.

use std::cell::Cell;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// Which kernel ran a product.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Path {
    /// faer's f32 or f64 kernel.
    Faer,
    /// the gemm crate's f32 kernel.
    Gemm,
    /// gac-nn's short-inner-size layer kernel (AVX-512, k <= 16, bias and activation fused).
    ShortK,
    /// the bf16 tile kernel (AMX, or its test emulation).
    Bf16Tiles,
}

/// The calls of one (path, shape, accumulate) between [`start`] and [`finish`].
#[derive(Clone, Debug, PartialEq)]
pub struct ProductTime {
    pub path: Path,
    /// `c` is m x n, the inner size k.
    pub m: usize,
    pub n: usize,
    pub k: usize,
    /// `c += a b` rather than `c = a b`.
    pub accumulate: bool,
    pub calls: u64,
    pub seconds: f64,
}

impl ProductTime {
    /// The multiply-adds of all the calls, counted as two flops each.
    pub fn flops(&self) -> f64 {
        2.0 * (self.m * self.n * self.k) as f64 * self.calls as f64
    }
}

type Key = (Path, usize, usize, usize, bool);

static ON: AtomicBool = AtomicBool::new(false);
static TOTALS: Mutex<Option<HashMap<Key, (u64, f64)>>> = Mutex::new(None);

thread_local! {
    static INSIDE: Cell<bool> = const { Cell::new(false) };
}

/// Clears the totals and starts timing every product.
pub fn start() {
    *TOTALS.lock().unwrap_or_else(|e| e.into_inner()) = Some(HashMap::new());
    ON.store(true, Ordering::SeqCst);
}

/// Stops timing and returns the totals since [`start`], the most time first (empty when
/// [`start`] was not called).
pub fn finish() -> Vec<ProductTime> {
    ON.store(false, Ordering::SeqCst);
    let totals = TOTALS.lock().unwrap_or_else(|e| e.into_inner()).take().unwrap_or_default();
    let mut out: Vec<ProductTime> = totals
        .into_iter()
        .map(|((path, m, n, k, accumulate), (calls, seconds))| ProductTime {
            path,
            m,
            n,
            k,
            accumulate,
            calls,
            seconds,
        })
        .collect();
    out.sort_by(|a, b| b.seconds.total_cmp(&a.seconds).then((a.path, a.m, a.n, a.k).cmp(&(b.path, b.m, b.n, b.k))));
    out
}

/// `f()`, timed under (path, m, n, k, accumulate) while tracing is on.
#[inline]
pub(crate) fn timed<R>(path: Path, m: usize, n: usize, k: usize, accumulate: bool, f: impl FnOnce() -> R) -> R {
    if !ON.load(Ordering::Relaxed) || INSIDE.with(Cell::get) {
        return f();
    }
    // Cleared on the way out, a panic's too.
    struct Inside;
    impl Drop for Inside {
        fn drop(&mut self) {
            INSIDE.with(|i| i.set(false));
        }
    }
    INSIDE.with(|i| i.set(true));
    let inside = Inside;
    let t = Instant::now();
    let r = f();
    let seconds = t.elapsed().as_secs_f64();
    drop(inside);
    if let Some(totals) = TOTALS.lock().unwrap_or_else(|e| e.into_inner()).as_mut() {
        let e = totals.entry((path, m, n, k, accumulate)).or_insert((0, 0.0));
        e.0 += 1;
        e.1 += seconds;
    }
    r
}
