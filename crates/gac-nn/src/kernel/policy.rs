//! The kernel's settings and the rules that read them: the operand precision ([`set_precision`],
//! [`with_precision`]), the size rules that decide which products split over threads and which
//! run on AMX, whether a producer may store an operand as bf16 ([`bf16_operands`]), and the
//! frozen-weights scope. Every rule a layer may ask about is a function here; the layers keep no
//! copy of any of them.

use std::fmt;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicUsize, Ordering};

use crate::par::threads;
use crate::scalar::Scalar;

/// The operand precision of the products. Master weights, gradients and optimiser state stay f32
/// either way; `Bf16` only rounds the two operands of each (large enough) product to bf16.
/// `Default` and the kernel's process-wide setting until someone sets it are `F32`: this crate
/// multiplies exactly as asked. The training configuration of gac-core chooses its own default
/// (`TrainConfig::precision`) and applies it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
#[repr(u8)]
pub enum Precision {
    #[default]
    F32 = 0,
    Bf16 = 1,
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        })
    }
}

impl FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            other => Err(format!("unknown precision {other:?}: expected \"f32\" or \"bf16\"")),
        }
    }
}

/// Work (`m * n * k`) below which a product runs on the calling thread.
static PARALLEL_THRESHOLD: AtomicUsize = AtomicUsize::new(DEFAULT_PARALLEL_THRESHOLD);

/// Default for [`set_parallel_threshold`] (BENCHMARKS.md, tuning constants:
/// `DEFAULT_PARALLEL_THRESHOLD`): splitting a product over 2 threads lost up to 256 x 300 x 400
/// (work 31M: 419-438 us on one thread against 464-499 us on two) and won from 128 x 1200 x 400 and
/// 1024 x 300 x 400 on (61M: 843 against 1053 us; 123M: 1.29 against 1.65 ms); in between it is a
/// wash. Every product of the 128-row critic step (at most 128 x 400 x 300, 15M) stays on one
/// thread: the step took 1.27 ms so against 2.15 ms split.
pub const DEFAULT_PARALLEL_THRESHOLD: usize = 4 * 128 * 400 * 300;

/// Products with `m * n * k` below this run single-threaded.
pub fn set_parallel_threshold(work: usize) {
    PARALLEL_THRESHOLD.store(work, Ordering::Relaxed);
}

pub fn parallel_threshold() -> usize {
    PARALLEL_THRESHOLD.load(Ordering::Relaxed)
}

/// Whether an operand read by products of these shapes (`m x n x k` each) is better stored in
/// bf16 by its producer: only when every one of them runs on AMX ([`uses_bf16`]) and `T` is f32.
/// The one storage decision of gac-nn and gac-core: the owner of a buffer, a
/// [`crate::stored::RowStore`], asks it once a pass ([`crate::stored::RowStore::prepare`]), with
/// the readers listed by the layers whose products read the buffer (`Linear::input_readers`,
/// `Linear::output_grad_readers`, `Linear::weight_grad_readers`, `Mlp::input_readers`), then
/// writes the buffer through a `RowWriter`, which stores values or bits, and hands it on as a
/// `bf16::Operand`.
pub fn bf16_operands<T: Scalar>(shapes: &[(usize, usize, usize)]) -> bool {
    static FROM_ENV: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let allowed = *FROM_ENV.get_or_init(|| std::env::var("GAC_BF16_OPERANDS").map_or(true, |v| v != "0"));
    crate::mat::same_type::<T, f32>()
        && allowed
        && BF16_OPERANDS_ON.with(|c| c.get())
        && !shapes.is_empty()
        && shapes.iter().all(|&(m, n, k)| uses_bf16(m, n, k))
}

thread_local! {
    static BF16_OPERANDS_ON: std::cell::Cell<bool> = const { std::cell::Cell::new(true) };
}

/// Runs `f` with bf16-stored operands allowed or not on this thread (tests compare both; the
/// iteration bench's `GAC_BF16_OPERANDS=0` switches them off process-wide).
#[doc(hidden)]
pub fn with_bf16_operands<R>(on: bool, f: impl FnOnce() -> R) -> R {
    let previous = BF16_OPERANDS_ON.with(|c| c.replace(on));
    let result = f();
    BF16_OPERANDS_ON.with(|c| c.set(previous));
    result
}

pub(crate) fn work(m: usize, n: usize, k: usize) -> usize {
    m.saturating_mul(n).saturating_mul(k)
}

pub(crate) fn thread_count_for(m: usize, n: usize, k: usize) -> usize {
    if work(m, n, k) < parallel_threshold() {
        1
    } else {
        threads()
    }
}

static PRECISION: AtomicU8 = AtomicU8::new(Precision::F32 as u8);
static BF16_MIN_WORK: AtomicUsize = AtomicUsize::new(DEFAULT_BF16_MIN_WORK);
static BF16_MIN_DIM: AtomicUsize = AtomicUsize::new(DEFAULT_BF16_MIN_DIM);
static BF16_CALLS: AtomicUsize = AtomicUsize::new(0);

/// Default for [`set_bf16_min_work`]'s work: 0. BENCHMARKS.md, tuning constants:
/// `DEFAULT_BF16_MIN_WORK`: on one thread the AMX kernel, packing included, was as fast as or
/// faster than both f32 kernels on every small shape whose dimensions are all 14 or more
/// (64 x 256 x 14: 4.4 against 4.9 us; 128 x 64 x 64: 5.2 against 8.6 us; 32 x 32 x 32: 0.5 against
/// 0.6 us), although the tiles pad each dimension to 32.
pub const DEFAULT_BF16_MIN_WORK: usize = 0;
/// Default for [`set_bf16_min_work`]'s smallest dimension: products with m, n or k below 16 run
/// in f32. With one dimension of 1 (the critic's 300 -> 1 layer and its gradients) the padding to
/// 32 costs more than the tiles save: 128 x 300 x 1 took 8.5 us against 3.2 us in f32, 1 x 300 x
/// 128 7.7 against 3.4 us, 128 x 1 x 300 12.9 against 2.1 us; at 14 it is about a tie
/// (400 x 14 x 128: 18.1 against 17.8 us; 128 x 400 x 14: 13.1 against 14.2 us).
pub const DEFAULT_BF16_MIN_DIM: usize = 16;
/// Work below which AMX products run on the calling thread ([`set_bf16_parallel_threshold`]):
/// the tile kernel finishes a product several times sooner than the f32 kernels, so splitting
/// pays later. Measured with the helper thread (BENCHMARKS.md, tuning constants:
/// `DEFAULT_BF16_PARALLEL_THRESHOLD`; packing included): the critics' 128 x 300 x 400 (15M) took
/// 43 us on one thread and 63 on two, the actor's per-state 128 x 1200 x 400 (61M) 204 against 160,
/// 128 x 400 x 1200 250 against 162. (Before the helper thread, rayon's fork made 61M twice as slow
/// on two threads.)
pub const DEFAULT_BF16_PARALLEL_THRESHOLD: usize = 32 * 1024 * 1024;
static BF16_PARALLEL_THRESHOLD: AtomicUsize = AtomicUsize::new(DEFAULT_BF16_PARALLEL_THRESHOLD);

/// AMX products with `m * n * k` below this run single-threaded.
pub fn set_bf16_parallel_threshold(work: usize) {
    BF16_PARALLEL_THRESHOLD.store(work, Ordering::Relaxed);
}

thread_local! {
    static EMULATE_AMX: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with this thread's bf16 products emulated where the CPU has no AMX: operands rounded
/// to bf16 as the packing rounds them, then multiplied by the f32 kernels (`kernel/tiles.rs`). For
/// tests: the layers' bf16 storage paths then run on any machine, where bf16-stored operands must
/// give the bits of f32-stored ones as they do on AMX. Where AMX is available it changes nothing.
#[doc(hidden)]
pub fn with_emulated_amx<R>(f: impl FnOnce() -> R) -> R {
    let previous = EMULATE_AMX.with(|c| c.replace(true));
    let result = f();
    EMULATE_AMX.with(|c| c.set(previous));
    result
}

/// Whether this thread's bf16 products run the emulation ([`with_emulated_amx`]).
pub(crate) fn emulating_amx() -> bool {
    EMULATE_AMX.with(|c| c.get()) && !super::amx::available()
}

thread_local! {
    static PRECISION_OVERRIDE: std::cell::Cell<Option<Precision>> = const { std::cell::Cell::new(None) };
}

/// Sets the operand precision of the f32 products, process-wide (f64 products are unaffected).
/// `Bf16` where AMX is unavailable runs f32 and says so once on stderr.
pub fn set_precision(p: Precision) {
    PRECISION.store(p as u8, Ordering::Relaxed);
}

/// Runs `f` with the products on this thread at precision `p`, whatever the global setting.
pub fn with_precision<R>(p: Precision, f: impl FnOnce() -> R) -> R {
    let previous = PRECISION_OVERRIDE.with(|c| c.replace(Some(p)));
    let result = f();
    PRECISION_OVERRIDE.with(|c| c.set(previous));
    result
}

/// The precision requested for this thread's products (the setting, not what runs).
pub fn precision() -> Precision {
    if let Some(p) = PRECISION_OVERRIDE.with(|c| c.get()) {
        return p;
    }
    match PRECISION.load(Ordering::Relaxed) {
        1 => Precision::Bf16,
        _ => Precision::F32,
    }
}

/// Whether the bf16 AMX kernel can run in this process (CPU, OS and the kernel's tile-data grant;
/// asked once). `GAC_NO_AMX=1` makes it false.
pub fn bf16_available() -> bool {
    super::amx::available()
}

/// What the large products of this thread really run in: `Bf16` only if requested and available.
pub fn effective_precision() -> Precision {
    match precision() {
        Precision::Bf16 if bf16_available() => Precision::Bf16,
        _ => Precision::F32,
    }
}

/// Under `Bf16`, products whose work `m * n * k` is below `work`, or with a dimension (m, n or k)
/// below `min_dim`, run in f32 instead; see [`DEFAULT_BF16_MIN_WORK`] and [`DEFAULT_BF16_MIN_DIM`].
pub fn set_bf16_min_work(work: usize, min_dim: usize) {
    BF16_MIN_WORK.store(work, Ordering::Relaxed);
    BF16_MIN_DIM.store(min_dim, Ordering::Relaxed);
}

/// Whether a product of this shape would run on AMX now (precision, availability, size rule).
pub fn uses_bf16(m: usize, n: usize, k: usize) -> bool {
    precision() == Precision::Bf16
        && m.min(n).min(k) >= BF16_MIN_DIM.load(Ordering::Relaxed)
        && work(m, n, k) >= BF16_MIN_WORK.load(Ordering::Relaxed)
        && bf16_ready()
}

/// The number of products the AMX kernel has run in this process (for tests and benches that
/// must know the bf16 path really ran).
pub fn bf16_calls() -> usize {
    BF16_CALLS.load(Ordering::Relaxed)
}

/// [`bf16_available`], printing the one-line fallback notice the first time it says no.
pub(crate) fn bf16_ready() -> bool {
    if emulating_amx() {
        return true;
    }
    static NOTICE: AtomicBool = AtomicBool::new(false);
    match super::amx::status() {
        Ok(()) => true,
        Err(why) => {
            if !NOTICE.swap(true, Ordering::Relaxed) {
                eprintln!("gac-nn: bf16 products requested but unavailable ({why}); running them in f32");
            }
            false
        }
    }
}

/// The threads an AMX product of `m x n x k` runs on (one below the parallel threshold); counts
/// the call for [`bf16_calls`].
pub(crate) fn amx_call_threads(m: usize, n: usize, k: usize) -> usize {
    BF16_CALLS.fetch_add(1, Ordering::Relaxed);
    if work(m, n, k) < BF16_PARALLEL_THRESHOLD.load(Ordering::Relaxed) {
        1
    } else {
        threads()
    }
}
