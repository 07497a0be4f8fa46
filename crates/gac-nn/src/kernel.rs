//! The one matrix-product entry point of gac-nn.
//!
//! Every product of every layer is `c (+)= a * b` on strided views ([`MatRef`], [`MatMut`]), so a
//! transpose is a swap of strides and a column block of a weight is a narrower view of the same
//! buffer. Behind [`matmul`] sit two f32 kernels by the same author, faer and the gemm crate with
//! its AVX-512 path; which one runs is chosen per shape and CPU ([`Backend::Auto`]), and a later
//! bf16 tile kernel slots in here without the layers changing.
//!
//! Threads: [`set_threads`] is the knob; products whose work `m * n * k` is below
//! [`set_parallel_threshold`] run on the calling thread, since splitting small products across
//! threads costs more than it saves (`../shared/PERFORMANCE-NOTES.md`; the default is measured in
//! `BENCHMARKS.md`). Both kernels split the output into fixed blocks, so for a given thread count
//! the result does not depend on scheduling.
//!
//! Precision: [`set_precision`]`(`[`Precision::Bf16`]`)` runs the f32 products with operands
//! rounded to bf16 and f32 accumulation on AMX tiles ([`crate::amx`]) where the CPU and the OS
//! allow it ([`bf16_available`]); elsewhere, and for products too small to gain
//! ([`set_bf16_min_work`]), the f32 kernels run. f64 products are never rounded.
//!
//! Fused forms: [`matmul_bias`] (a layer's bias seeds the product), [`matmul_bias_act`] (and its
//! activation; on AVX-512 an f32 layer with at most 16 inputs runs row by row in registers, the
//! activation on each row while it is in L1), [`matmul_bands`] (the product handed over band by
//! band, never stored whole) and [`matmul_tn_column_sums`] (a weight gradient with its bias
//! gradient).
//!
//! bf16 operands: where every product that reads an operand runs on AMX ([`bf16_operands`]), its
//! producer may store it as bf16 bits ([`store_bf16`], the packing's rounding) and the products
//! take it as such ([`matmul_a16`], [`matmul_bands_a16`] for a bf16 left operand,
//! [`matmul_ab16`] for both): the same product bits, half the bytes.

use std::sync::atomic::{AtomicBool, AtomicU8, AtomicUsize, Ordering};

pub use crate::amx::{bf16_to_f32, f32_to_bf16, round_to_bf16, Precision};

use crate::activation::Activation;
use crate::scalar::Scalar;

/// A read-only strided matrix view over a slice: element (i, j) is `data[i * rs + j * cs]`.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a, T> {
    data: &'a [T],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

/// A mutable strided matrix view; element (i, j) is `data[i * rs + j * cs]`.
#[derive(Debug)]
pub struct MatMut<'a, T> {
    data: &'a mut [T],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

fn check_extent(len: usize, rows: usize, cols: usize, rs: usize, cs: usize, what: &str) {
    if rows == 0 || cols == 0 {
        return;
    }
    let last = (rows - 1) * rs + (cols - 1) * cs;
    assert!(
        last < len,
        "{what}: a {rows}x{cols} view with strides ({rs}, {cs}) needs {} elements, the slice has {len}",
        last + 1
    );
}

impl<'a, T> MatRef<'a, T> {
    /// A row-major `rows x cols` matrix stored contiguously.
    #[track_caller]
    pub fn row_major(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self::strided(data, rows, cols, cols, 1)
    }
    /// A general strided view (for example a column block of a row-major matrix: `rs` = full width).
    #[track_caller]
    pub fn strided(data: &'a [T], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        check_extent(data.len(), rows, cols, rs, cs, "MatRef");
        Self { data, rows, cols, rs, cs }
    }
    /// The transposed view (no copy).
    pub fn t(self) -> Self {
        Self { data: self.data, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }
    /// Columns `start..start + len` of this view.
    #[track_caller]
    pub fn cols_range(self, start: usize, len: usize) -> Self {
        assert!(start + len <= self.cols, "cols_range {start}+{len} past {} columns", self.cols);
        let offset = if len == 0 || self.rows == 0 { 0 } else { start * self.cs };
        Self { data: &self.data[offset..], rows: self.rows, cols: len, rs: self.rs, cs: self.cs }
    }
    /// Rows `start..start + len` of this view.
    #[track_caller]
    pub fn rows_range(self, start: usize, len: usize) -> Self {
        self.t().cols_range(start, len).t()
    }
    pub fn rows(&self) -> usize {
        self.rows
    }
    pub fn cols(&self) -> usize {
        self.cols
    }
    pub fn row_stride(&self) -> usize {
        self.rs
    }
    pub fn col_stride(&self) -> usize {
        self.cs
    }
    pub fn data(&self) -> &'a [T] {
        self.data
    }
    #[inline]
    pub fn at(&self, i: usize, j: usize) -> &T {
        &self.data[i * self.rs + j * self.cs]
    }
}

impl<'a, T> MatMut<'a, T> {
    /// A row-major `rows x cols` matrix stored contiguously.
    #[track_caller]
    pub fn row_major(data: &'a mut [T], rows: usize, cols: usize) -> Self {
        Self::strided(data, rows, cols, cols, 1)
    }
    #[track_caller]
    pub fn strided(data: &'a mut [T], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        check_extent(data.len(), rows, cols, rs, cs, "MatMut");
        Self { data, rows, cols, rs, cs }
    }
    pub fn rows(&self) -> usize {
        self.rows
    }
    pub fn cols(&self) -> usize {
        self.cols
    }
    pub fn rb(&self) -> MatRef<'_, T> {
        MatRef { data: self.data, rows: self.rows, cols: self.cols, rs: self.rs, cs: self.cs }
    }
    pub fn row_stride(&self) -> usize {
        self.rs
    }
    pub fn col_stride(&self) -> usize {
        self.cs
    }
    pub(crate) fn as_mut_ptr(&mut self) -> *mut T {
        self.data.as_mut_ptr()
    }
    /// The elements of a contiguous row-major view, in order.
    #[track_caller]
    pub(crate) fn into_contiguous(self) -> &'a mut [T] {
        assert!(self.cs == 1 && self.rs == self.cols, "a contiguous row-major view is needed here");
        &mut self.data[..self.rows * self.cols]
    }
}

/// Which f32 kernel runs a product.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(u8)]
pub enum Backend {
    /// Per shape: gemm's AVX-512 path for large products, faer for small ones and for every
    /// product on CPUs without AVX-512 (measured: [`default_gemm_threshold`]).
    #[default]
    Auto = 0,
    /// faer 0.24 everywhere.
    Faer = 1,
    /// The gemm crate everywhere.
    Gemm = 2,
}

impl std::str::FromStr for Backend {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Backend::Auto),
            "faer" => Ok(Backend::Faer),
            "gemm" => Ok(Backend::Gemm),
            other => Err(format!("unknown backend {other:?}: expected \"auto\", \"faer\" or \"gemm\"")),
        }
    }
}

static THREADS: AtomicUsize = AtomicUsize::new(0);
/// Work (`m * n * k`) below which a product runs on the calling thread.
static PARALLEL_THRESHOLD: AtomicUsize = AtomicUsize::new(DEFAULT_PARALLEL_THRESHOLD);
/// Work at and above which [`Backend::Auto`] picks gemm rather than faer; 0 until set, meaning
/// this CPU's [`default_gemm_threshold`].
static GEMM_THRESHOLD: AtomicUsize = AtomicUsize::new(0);
static BACKEND: AtomicU8 = AtomicU8::new(Backend::Auto as u8);

/// Default for [`set_parallel_threshold`] (BENCHMARKS.md, "gac-nn kernels and layers (issue 2)"):
/// splitting a product over 2 threads lost up to 256 x 300 x 400 (work 31M: 419-438 us on one thread against
/// 464-499 us on two) and won from 128 x 1200 x 400 and 1024 x 300 x 400 on (61M: 843 against
/// 1053 us; 123M: 1.29 against 1.65 ms); in between it is a wash. Every product of the 128-row
/// critic step (at most 128 x 400 x 300, 15M) stays on one thread: the step took 1.27 ms so
/// against 2.15 ms split.
pub const DEFAULT_PARALLEL_THRESHOLD: usize = 4 * 128 * 400 * 300;
/// Work at and above which `Auto` uses gemm on CPUs with AVX-512 (BENCHMARKS.md, "gac-nn kernels
/// and layers (issue 2)"). On one thread gemm was 10-20% faster than faer per product from 128 x 300 x 400 up; on two threads
/// the two tie between 61M and 250M of work, and gemm wins on the large shapes (2048^3: 80 against
/// 96 ms; the 8192-row GRU products 250 against 195-210 GFLOP/s). But gemm allocates one or two
/// packing buffers on every call (up to 512 KB for the critic's shapes) where faer allocates
/// nothing, so below this size, where calls are short, faer keeps the steady state free of
/// allocations (tests/no_alloc.rs); the whole 128-row critic step on faer is as fast as on gemm
/// within the noise (1.27-1.33 against 1.20-1.41 ms).
pub const GEMM_THRESHOLD_AVX512: usize = 1024 * 400 * 300;

/// The work at and above which `Auto` uses gemm on this CPU: [`GEMM_THRESHOLD_AVX512`] where the
/// CPU has AVX-512, since gemm's win was its AVX-512 kernel. Without AVX-512 (measured on an AMD
/// EPYC of the Zen 1 family, AVX2 only: BENCHMARKS.md, "An AVX2-only machine") faer's AVX2 kernel
/// was faster than gemm's on 9 of the 11 large shapes at 2 threads in each of two sittings (by up
/// to 55%; which two gemm won varied) and the paper iteration ran 5-13% faster on faer alone, so
/// there `Auto` is faer everywhere (`usize::MAX`), which also allocates nothing per call. Other
/// architectures keep the AVX-512 rule: nothing was measured there.
pub fn default_gemm_threshold() -> usize {
    #[cfg(target_arch = "x86_64")]
    if !crate::avx512() {
        return usize::MAX;
    }
    GEMM_THRESHOLD_AVX512
}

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

/// Products with `m * n * k` below this run single-threaded.
pub fn set_parallel_threshold(work: usize) {
    PARALLEL_THRESHOLD.store(work, Ordering::Relaxed);
}

pub fn parallel_threshold() -> usize {
    PARALLEL_THRESHOLD.load(Ordering::Relaxed)
}

/// With [`Backend::Auto`], products with `m * n * k` at or above this use gemm, below it faer
/// (`usize::MAX`: faer always; 0: back to [`default_gemm_threshold`]).
pub fn set_gemm_threshold(work: usize) {
    GEMM_THRESHOLD.store(work, Ordering::Relaxed);
}

/// The threshold [`Backend::Auto`] uses now.
pub fn gemm_threshold() -> usize {
    match GEMM_THRESHOLD.load(Ordering::Relaxed) {
        0 => default_gemm_threshold(),
        work => work,
    }
}

pub fn set_backend(backend: Backend) {
    BACKEND.store(backend as u8, Ordering::Relaxed);
}

pub fn backend() -> Backend {
    match BACKEND.load(Ordering::Relaxed) {
        1 => Backend::Faer,
        2 => Backend::Gemm,
        _ => Backend::Auto,
    }
}

/// `c = a * b` (or `c += a * b` when `accumulate`), the one product of gemm-nn.
///
/// Shapes must agree (`a` is m x k, `b` is k x n, `c` is m x n); a mismatch is a programming
/// error and panics with the shapes. An empty inner dimension leaves `c` zeroed (or unchanged).
#[track_caller]
pub fn matmul<T: Scalar>(c: MatMut<'_, T>, a: MatRef<'_, T>, b: MatRef<'_, T>, accumulate: bool) {
    matmul_checked(c, a, b, accumulate, T::matmul_dispatch)
}

/// `c (+)= a b` where `a` holds bf16 bits (row-major, or transposed with unit row stride): for
/// operands that their producer stored in bf16 because only bf16 products read them (see
/// [`bf16_operands`]). On AMX the same bits as [`matmul`] on the f32 values they were rounded
/// from; elsewhere the values are widened and multiplied in `T`.
#[track_caller]
pub fn matmul_a16<T: Scalar>(c: MatMut<'_, T>, a: MatRef<'_, u16>, b: MatRef<'_, T>, accumulate: bool) {
    matmul_checked(c, a, b, accumulate, T::matmul_a16_dispatch)
}

/// `c (+)= a * b` with both operands given as bf16 bits (`a` row-major or transposed, `b`
/// row-major): for a weight gradient `d^T x` whose `d` and `x` only bf16 products read. The
/// bits of [`matmul`] on the values the bits were rounded from, under `Bf16` on AMX; elsewhere
/// both are widened and multiplied as [`matmul`] multiplies.
#[track_caller]
pub fn matmul_ab16<T: Scalar>(c: MatMut<'_, T>, a: MatRef<'_, u16>, b: MatRef<'_, u16>, accumulate: bool) {
    matmul_checked(c, a, b, accumulate, T::matmul_ab16_dispatch)
}

/// The portable [`matmul_ab16`]: both widened to `T`, then [`matmul`].
pub(crate) fn matmul_ab16_widened<T: Scalar>(
    c: MatMut<'_, T>,
    a: MatRef<'_, u16>,
    b: MatRef<'_, u16>,
    accumulate: bool,
) {
    let wide_b = widen(b);
    matmul_a16(c, a, MatRef::row_major(&wide_b, b.rows, b.cols), accumulate)
}

pub(crate) fn matmul_ab16_f32(c: MatMut<'_, f32>, a: MatRef<'_, u16>, b: MatRef<'_, u16>, accumulate: bool) {
    if bf16_ready() && (a.cs == 1 || a.rs == 1) && b.cs == 1 {
        let threads = amx_call_threads(c.rows, c.cols, a.cols);
        return crate::amx::matmul_ab16(c, a, b, accumulate, threads);
    }
    matmul_ab16_widened(c, a, b, accumulate)
}

/// The portable [`matmul_a16`]: `a` widened to `T`, then [`matmul`].
pub(crate) fn matmul_a16_widened<T: Scalar>(c: MatMut<'_, T>, a: MatRef<'_, u16>, b: MatRef<'_, T>, accumulate: bool) {
    let wide = widen(a);
    matmul(c, MatRef::row_major(&wide, a.rows, a.cols), b, accumulate)
}

/// The values of a bf16 view, row-major.
fn widen<T: Scalar>(a: MatRef<'_, u16>) -> Vec<T> {
    (0..a.rows * a.cols)
        .map(|i| T::of(crate::amx::bf16_to_f32(a.data[(i / a.cols) * a.rs + (i % a.cols) * a.cs]) as f64))
        .collect()
}

pub(crate) fn matmul_a16_f32(c: MatMut<'_, f32>, a: MatRef<'_, u16>, b: MatRef<'_, f32>, accumulate: bool) {
    if bf16_ready() && (a.cs == 1 || a.rs == 1) {
        let threads = amx_call_threads(c.rows, c.cols, a.cols);
        return crate::amx::matmul_a16(c, a, b, accumulate, threads);
    }
    matmul_a16_widened(c, a, b, accumulate)
}

/// Whether an operand of products of these shapes (`m x n x k` each) is better stored in bf16
/// by its producer: only when every one of them runs on AMX ([`uses_bf16`]) and `T` is f32.
pub fn bf16_operands<T: Scalar>(shapes: &[(usize, usize, usize)]) -> bool {
    static FROM_ENV: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let allowed = *FROM_ENV.get_or_init(|| std::env::var("GAC_BF16_OPERANDS").map_or(true, |v| v != "0"));
    T::BF16_OPERANDS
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

/// `dst[i] = bf16(src[i])`, round to nearest even (vectorised on AVX-512): what the packing
/// would make of them.
pub fn store_bf16<T: Scalar>(src: &[T], dst: &mut [u16]) {
    assert_eq!(src.len(), dst.len(), "store_bf16: lengths differ");
    T::store_bf16_dispatch(src, dst)
}

#[track_caller]
fn matmul_checked<T: Scalar, A, B>(
    c: MatMut<'_, T>,
    a: MatRef<'_, A>,
    b: MatRef<'_, B>,
    accumulate: bool,
    run: impl FnOnce(MatMut<'_, T>, MatRef<'_, A>, MatRef<'_, B>, bool),
) {
    check_shapes(&c, &a, &b);
    if c.rows == 0 || c.cols == 0 {
        return;
    }
    if a.cols == 0 {
        if !accumulate {
            fill_view(c, T::zero());
        }
        return;
    }
    run(c, a, b, accumulate)
}

#[track_caller]
fn check_shapes<T, A, B>(c: &MatMut<'_, T>, a: &MatRef<'_, A>, b: &MatRef<'_, B>) {
    assert!(
        c.rows == a.rows && c.cols == b.cols && a.cols == b.rows,
        "matmul shapes: c {}x{} = a {}x{} * b {}x{}",
        c.rows,
        c.cols,
        a.rows,
        a.cols,
        b.rows,
        b.cols
    );
}

fn fill_view<T: Copy>(c: MatMut<'_, T>, value: T) {
    for i in 0..c.rows {
        for j in 0..c.cols {
            c.data[i * c.rs + j * c.cs] = value;
        }
    }
}

fn work(m: usize, n: usize, k: usize) -> usize {
    m.saturating_mul(n).saturating_mul(k)
}

fn thread_count_for(m: usize, n: usize, k: usize) -> usize {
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

/// Default for [`set_bf16_min_work`]'s work: 0. BENCHMARKS.md, "bf16 on AMX (issue 6)": on one
/// thread the AMX kernel, packing included, was as fast as or faster than both f32 kernels on
/// every small shape whose dimensions are all 14 or more (64 x 256 x 14: 4.4 against 4.9 us;
/// 128 x 64 x 64: 5.2 against 8.6 us; 32 x 32 x 32: 0.5 against 0.6 us), although the tiles pad
/// each dimension to 32.
pub const DEFAULT_BF16_MIN_WORK: usize = 0;
/// Default for [`set_bf16_min_work`]'s smallest dimension: products with m, n or k below 16 run
/// in f32. With one dimension of 1 (the critic's 300 -> 1 layer and its gradients) the padding to
/// 32 costs more than the tiles save: 128 x 300 x 1 took 8.5 us against 3.2 us in f32, 1 x 300 x
/// 128 7.7 against 3.4 us, 128 x 1 x 300 12.9 against 2.1 us; at 14 it is about a tie
/// (400 x 14 x 128: 18.1 against 17.8 us; 128 x 400 x 14: 13.1 against 14.2 us).
pub const DEFAULT_BF16_MIN_DIM: usize = 16;
/// Work below which AMX products run on the calling thread ([`set_bf16_parallel_threshold`]):
/// the tile kernel finishes a product several times sooner than the f32 kernels, so splitting
/// pays later. Measured with the helper thread (BENCHMARKS.md, session 8; packing included):
/// the critics' 128 x 300 x 400 (15M) took 43 us on one thread and 63 on two, the actor's
/// per-state 128 x 1200 x 400 (61M) 204 against 160, 128 x 400 x 1200 250 against 162. (Before
/// the helper thread, rayon's fork made 61M twice as slow on two threads.)
pub const DEFAULT_BF16_PARALLEL_THRESHOLD: usize = 32 * 1024 * 1024;
static BF16_PARALLEL_THRESHOLD: AtomicUsize = AtomicUsize::new(DEFAULT_BF16_PARALLEL_THRESHOLD);

/// AMX products with `m * n * k` below this run single-threaded.
pub fn set_bf16_parallel_threshold(work: usize) {
    BF16_PARALLEL_THRESHOLD.store(work, Ordering::Relaxed);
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
    crate::amx::available()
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
fn bf16_ready() -> bool {
    static NOTICE: AtomicBool = AtomicBool::new(false);
    match crate::amx::status() {
        Ok(()) => true,
        Err(why) => {
            if !NOTICE.swap(true, Ordering::Relaxed) {
                eprintln!("gac-nn: bf16 products requested but unavailable ({why}); running them in f32");
            }
            false
        }
    }
}

/// `c (+)= a * b` with bf16 operands on AMX regardless of the precision setting and the size rule
/// (f32 kernels where AMX is unavailable, with the notice). Returns whether AMX ran.
#[track_caller]
pub fn matmul_bf16(c: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>, accumulate: bool) -> bool {
    let amx = bf16_ready();
    if amx {
        matmul_checked(c, a, b, accumulate, run_amx);
    } else {
        matmul_checked(c, a, b, accumulate, matmul_f32_kernels);
    }
    amx
}

fn run_amx(c: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>, accumulate: bool) {
    run_amx_with(c, a, b, accumulate, None, None)
}

fn run_amx_with(
    c: MatMut<'_, f32>,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    accumulate: bool,
    bias: Option<&[f32]>,
    a_sums: Option<&mut [f32]>,
) {
    let threads = amx_call_threads(c.rows, c.cols, a.cols);
    crate::amx::matmul(c, a, b, accumulate, bias, a_sums, threads)
}

/// The threads an AMX product of `m x n x k` runs on (one below the parallel threshold); counts
/// the call for [`bf16_calls`].
fn amx_call_threads(m: usize, n: usize, k: usize) -> usize {
    BF16_CALLS.fetch_add(1, Ordering::Relaxed);
    if work(m, n, k) < BF16_PARALLEL_THRESHOLD.load(Ordering::Relaxed) {
        1
    } else {
        threads()
    }
}

static FROZEN_SCOPES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

thread_local! {
    static FROZEN_SCOPE: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// A scope in which AMX products keep the packed form of their weights, the right-hand operands
/// given as transposed views `W^T` of row-major matrices (as in `x W^T`), from one product to the
/// next; several threads may run under one scope ([`FrozenWeights::run`] on each), each keeping
/// its own copies. Measured (BENCHMARKS.md, session 4): the sampler packed every target-network
/// weight once per block of 16 states, about 5% of the paper iteration. Products with other
/// operand layouts, and in f32, are unaffected.
///
/// Packed copies are found again by the operand's address and shape, so the scope is only for
/// weights that stay borrowed, unchanged, for its whole life: make one per pass over networks
/// held by shared reference (the sampler makes one per call), never keep one across an update,
/// and keep any `W^T` operand that is not such a weight out of it (a buffer freed and allocated
/// again at the same address inside the scope would be multiplied in its old form). Neither
/// `Clone` nor `Copy`, so that it cannot outlive such a pass by accident; every scope is new.
#[derive(Debug)]
pub struct FrozenWeights {
    id: u64,
}

impl FrozenWeights {
    pub fn new() -> Self {
        Self { id: FROZEN_SCOPES.fetch_add(1, Ordering::Relaxed) + 1 }
    }

    /// Runs `f` on this thread under the scope. Jobs that `f` hands to other threads (rayon,
    /// [`crate::par`]) do not inherit it.
    pub fn run<R>(&self, f: impl FnOnce() -> R) -> R {
        struct Restore(u64);
        impl Drop for Restore {
            fn drop(&mut self) {
                FROZEN_SCOPE.with(|c| c.set(self.0));
            }
        }
        let _restore = Restore(FROZEN_SCOPE.with(|c| c.replace(self.id)));
        f()
    }
}

impl Default for FrozenWeights {
    fn default() -> Self {
        Self::new()
    }
}

/// The frozen scope this thread is in, if any.
pub(crate) fn frozen_scope() -> Option<u64> {
    Some(FROZEN_SCOPE.with(|c| c.get())).filter(|&s| s != 0)
}

/// `c = a * b + bias`, the bias (one value per column of c) added to every row: the forward of a
/// dense layer. On the AMX path the bias seeds the tiles (no copy of it into c first); elsewhere
/// it is copied into c's rows and the product accumulated onto it. Panics as [`matmul`] does, and
/// when `bias` does not hold one value per column.
#[track_caller]
pub fn matmul_bias<T: Scalar>(c: MatMut<'_, T>, a: MatRef<'_, T>, b: MatRef<'_, T>, bias: &[T]) {
    assert_eq!(bias.len(), c.cols, "matmul_bias: {} bias values for {} columns", bias.len(), c.cols);
    check_shapes(&c, &a, &b);
    if c.rows == 0 || c.cols == 0 {
        return;
    }
    let mut c = c;
    if a.cols == 0 {
        // Nothing to multiply: c is the bias.
        return fill_rows(&mut c, bias);
    }
    T::matmul_bias_dispatch(c, a, b, bias)
}

fn fill_rows<T: Copy>(c: &mut MatMut<'_, T>, bias: &[T]) {
    if c.cs == 1 && c.rs == c.cols {
        for row in c.data[..c.rows * c.cols].chunks_exact_mut(c.cols) {
            row.copy_from_slice(bias);
        }
        return;
    }
    for i in 0..c.rows {
        for (j, &v) in bias.iter().enumerate() {
            c.data[i * c.rs + j * c.cs] = v;
        }
    }
}

/// A layer's weight gradient and bias gradient from one read of `d`: `c (+)= d^T x` and
/// `sums[j] += sum over r of d[r][j]` (`d` row-major `rows x m`, `x` `rows x n`, `c` `m x n`,
/// `sums` m values). The sums are added row by row, as [`crate::par::add_column_sums`] adds them,
/// so they are its bits; on AMX the packing of `d^T`, which reads all of `d`, adds them as it goes
/// (BENCHMARKS.md, session 5: the bias sums were a pass of their own, 3.9% of the iteration).
#[track_caller]
pub fn matmul_tn_column_sums<T: Scalar>(
    c: MatMut<'_, T>,
    d: &[T],
    rows: usize,
    x: MatRef<'_, T>,
    accumulate: bool,
    sums: &mut [T],
) {
    let m = sums.len();
    assert!(d.len() >= rows * m, "matmul_tn_column_sums: d holds {} values, need {rows}x{m}", d.len());
    let d = &d[..rows * m];
    check_shapes(&c, &MatRef::row_major(d, rows, m).t(), &x);
    T::tn_column_sums_dispatch(c, d, x, accumulate, sums)
}

/// The portable [`matmul_tn_column_sums`] (`d` holds `x.rows() x sums.len()` values): the
/// product, then the column sums.
pub(crate) fn matmul_tn_column_sums_by_pass<T: Scalar>(
    c: MatMut<'_, T>,
    d: &[T],
    x: MatRef<'_, T>,
    accumulate: bool,
    sums: &mut [T],
) {
    matmul(c, MatRef::row_major(d, x.rows, sums.len()).t(), x, accumulate);
    crate::par::add_column_sums(sums, d);
}

pub(crate) fn matmul_tn_column_sums_f32(
    c: MatMut<'_, f32>,
    d: &[f32],
    x: MatRef<'_, f32>,
    accumulate: bool,
    sums: &mut [f32],
) {
    // A single column of d (m = 1) makes d^T a contiguous row, which the packing reads as a
    // row-major a, without the sums.
    if c.rows > 1 && c.cols > 0 && x.rows > 0 && uses_bf16(c.rows, c.cols, x.rows) {
        let a = MatRef::row_major(d, x.rows, sums.len()).t();
        return run_amx_with(c, a, x, accumulate, None, Some(sums));
    }
    matmul_tn_column_sums_by_pass(c, d, x, accumulate, sums)
}

/// The portable `matmul_bias`: the bias copied into the rows, then `c += a b`.
pub(crate) fn matmul_bias_by_rows<T: Scalar>(c: MatMut<'_, T>, a: MatRef<'_, T>, b: MatRef<'_, T>, bias: &[T]) {
    let mut c = c;
    fill_rows(&mut c, bias);
    T::matmul_dispatch(c, a, b, true)
}

pub(crate) fn matmul_bias_f32(c: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>, bias: &[f32]) {
    if uses_bf16(c.rows, c.cols, a.cols) {
        return run_amx_with(c, a, b, false, Some(bias), None);
    }
    #[cfg(target_arch = "x86_64")]
    if short_k_applies(&c, &a) {
        return short_k_bias(c, a, b, bias, Activation::Identity);
    }
    matmul_bias_by_rows(c, a, b, bias)
}

/// `c = act(a b + bias)`, c row-major and contiguous: a dense layer's forward with its
/// activation. Panics as [`matmul_bias`] does. The bits are those of [`matmul_bias`] followed by
/// [`Activation::apply`]; on the short-inner-size path the activation runs on each row while it
/// is in L1 (the sampler's critics: a pass over 2.4 MB a block less).
#[track_caller]
pub fn matmul_bias_act<T: Scalar>(c: MatMut<'_, T>, a: MatRef<'_, T>, b: MatRef<'_, T>, bias: &[T], act: Activation) {
    check_shapes(&c, &a, &b);
    assert_eq!(bias.len(), c.cols, "matmul_bias_act: {} bias values for {} columns", bias.len(), c.cols);
    assert!(c.cs == 1 && c.rs == c.cols, "matmul_bias_act: c must be row-major and contiguous");
    if c.rows == 0 || c.cols == 0 {
        return;
    }
    T::matmul_bias_act_dispatch(c, a, b, bias, act)
}

/// The portable [`matmul_bias_act`]: [`matmul_bias`], then the activation.
pub(crate) fn matmul_bias_then_act<T: Scalar>(
    c: MatMut<'_, T>,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    bias: &[T],
    act: Activation,
) {
    let (rows, cols) = (c.rows, c.cols);
    let data = c.into_contiguous();
    matmul_bias(MatMut::row_major(&mut *data, rows, cols), a, b, bias);
    act.apply(data);
}

pub(crate) fn matmul_bias_act_f32(
    c: MatMut<'_, f32>,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    bias: &[f32],
    act: Activation,
) {
    #[cfg(target_arch = "x86_64")]
    if !uses_bf16(c.rows, c.cols, a.cols) && short_k_applies(&c, &a) {
        return short_k_bias(c, a, b, bias, act);
    }
    matmul_bias_then_act(c, a, b, bias, act)
}

/// Inner sizes up to which a layer's forward in f32 runs [`short_k_bias`]: the critics' first
/// layer ([state, action], 14 inputs at Hopper sizes) on the sampler's 1536 rows a block.
const SHORT_K_MAX: usize = 16;

/// Whether [`short_k_bias`] takes an f32 product: a short inner size, rows of a contiguous, c
/// contiguous, and AVX-512.
#[cfg(target_arch = "x86_64")]
fn short_k_applies(c: &MatMut<'_, f32>, a: &MatRef<'_, f32>) -> bool {
    (1..=SHORT_K_MAX).contains(&a.cols) && a.cs == 1 && c.cs == 1 && c.rs == c.cols && crate::avx512()
}

thread_local! {
    static SHORT_K_B: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `c = act(a b + bias)` for a short inner size k, row by row on AVX-512 registers: each row's
/// outputs start from the bias and take k fused multiply-adds with the rows of b (copied
/// contiguous first, `k x n`, a few KB in L1), and each part's rows take the activation while
/// they are in cache. gemm's path copied the bias into every row of c first, ran a general
/// kernel whose blocking is for long k, and the activation was a pass of its own: with the
/// activation about 8% of the sampler at the paper preset (BENCHMARKS.md, session 8). Rows are
/// independent: the same bits for any split.
#[cfg(target_arch = "x86_64")]
fn short_k_bias(c: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>, bias: &[f32], act: Activation) {
    let (m, n, k) = (c.rows, c.cols, a.cols);
    SHORT_K_B.with(|buf| {
        let mut bt = buf.borrow_mut();
        crate::ensure_len(&mut bt, k * n);
        for kk in 0..k {
            for (j, v) in bt[kk * n..(kk + 1) * n].iter_mut().enumerate() {
                *v = b.data[kk * b.rs + j * b.cs];
            }
        }
        let bt = &bt[..k * n];
        crate::par::for_rows(c.data, n, m, n * k, |rows, out| {
            // SAFETY: the CPU has AVX-512F (the caller checked); `out` holds rows `rows` of c,
            // `a` rows of k values at stride a.rs, `bt` k rows of n, `bias` n values.
            unsafe { short_k_rows(out, rows, a, bt, bias, act) }
        });
    });
}

/// Rows `rows` of [`short_k_bias`] into `out` (row-major, n = bias.len() a row): up to 8 full
/// vectors of 16 outputs at a time in registers over all k, then the last partial vector
/// masked; then the row's activation.
///
/// # Safety
/// The CPU must have AVX-512F; shapes as in [`short_k_bias`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn short_k_rows(
    out: &mut [f32],
    rows: std::ops::Range<usize>,
    a: MatRef<'_, f32>,
    bt: &[f32],
    bias: &[f32],
    act: Activation,
) {
    let (n, k) = (bias.len(), a.cols);
    assert!(out.len() >= rows.len() * n && bt.len() >= k * n && a.data.len() >= (rows.end - 1) * a.rs + k);
    let full = n / 16;
    for (i, r) in rows.enumerate() {
        let x = &a.data[r * a.rs..r * a.rs + k];
        let y = &mut out[i * n..(i + 1) * n];
        let mut v0 = 0;
        // SAFETY (all calls): vectors v0.. of the row lie inside y, bias and each row of bt.
        unsafe {
            while v0 < full {
                let nv = (full - v0).min(8);
                match nv {
                    8 => short_k_vectors::<8>(x, bt, bias, y, 16 * v0, u16::MAX),
                    7 => short_k_vectors::<7>(x, bt, bias, y, 16 * v0, u16::MAX),
                    6 => short_k_vectors::<6>(x, bt, bias, y, 16 * v0, u16::MAX),
                    5 => short_k_vectors::<5>(x, bt, bias, y, 16 * v0, u16::MAX),
                    4 => short_k_vectors::<4>(x, bt, bias, y, 16 * v0, u16::MAX),
                    3 => short_k_vectors::<3>(x, bt, bias, y, 16 * v0, u16::MAX),
                    2 => short_k_vectors::<2>(x, bt, bias, y, 16 * v0, u16::MAX),
                    _ => short_k_vectors::<1>(x, bt, bias, y, 16 * v0, u16::MAX),
                }
                v0 += nv;
            }
            if n % 16 != 0 {
                short_k_vectors::<1>(x, bt, bias, y, 16 * full, (1u16 << (n % 16)) - 1);
            }
        }
        act.apply_serial(y);
    }
}

/// `V` vectors of one row of [`short_k_rows`] from column `j`, the lanes of `mask` in the last.
///
/// # Safety
/// AVX-512F; the masked lanes of columns `j..j + 16 V` lie inside `y`, `bias` and each of the
/// `x.len()` rows of `bt` (`bias.len()` values each).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn short_k_vectors<const V: usize>(x: &[f32], bt: &[f32], bias: &[f32], y: &mut [f32], j: usize, mask: u16) {
    use std::arch::x86_64::*;
    let n = bias.len();
    let lanes = |v: usize| if v + 1 == V { mask } else { u16::MAX };
    // SAFETY: as documented on the function.
    unsafe {
        let mut acc = [_mm512_setzero_ps(); V];
        for (v, acc) in acc.iter_mut().enumerate() {
            *acc = _mm512_maskz_loadu_ps(lanes(v), bias.as_ptr().add(j + 16 * v));
        }
        for (kk, &xv) in x.iter().enumerate() {
            let xv = _mm512_set1_ps(xv);
            let row = bt.as_ptr().add(kk * n + j);
            for (v, acc) in acc.iter_mut().enumerate() {
                *acc = _mm512_fmadd_ps(xv, _mm512_maskz_loadu_ps(lanes(v), row.add(16 * v)), *acc);
            }
        }
        for (v, acc) in acc.iter().enumerate() {
            _mm512_mask_storeu_ps(y.as_mut_ptr().add(j + 16 * v), lanes(v), *acc);
        }
    }
}

/// The row unit of [`matmul_bands`]' bands: the AMX kernel's row blocks.
pub const BAND_ROWS: usize = 32;

/// The consumer of [`matmul_bands`]: `f(rows, c_rows)`.
pub type BandFn<'a, T> = &'a (dyn Fn(std::ops::Range<usize>, &[T]) + Sync);

/// `f(rows, c_rows)` on the rows of `c = a b (+ bias)` (`[m, n]`, the bias added to every row),
/// band by band, every row once, `c_rows` holding rows `rows` of c row-major: for a consumer (a
/// GRU's gates, an activation and what reads it) that uses each band while it is still in
/// cache. On the AMX path the product is never stored whole: each worker computes a band of 32
/// rows or more into a buffer of its own, then calls `f` on it (BENCHMARKS.md, session 6).
/// Elsewhere the product goes into `scratch` (grown to `m * n`) and `f` runs on parts of it,
/// split as [`crate::par::parts`] splits the blocks of [`BAND_ROWS`] rows. Either way every band
/// starts at a multiple of [`BAND_ROWS`] and ends at one or at `m`, so a consumer may keep
/// per-block partial results (the bf16 producers' column sums). The bits of `c_rows` are those
/// of [`matmul_bias`] (or of [`matmul`] without a bias) on the same thread count.
///
/// Bands may run on several threads at once and in any order: `f` must write only outputs of
/// its own rows, and, like [`crate::par::run`]'s parts, may run on a thread that does not see
/// this one's settings, so it must not call products or `par` itself. Panics as [`matmul_bias`].
#[track_caller]
pub fn matmul_bands<T: Scalar>(
    scratch: &mut Vec<T>,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    bias: Option<&[T]>,
    row_work: usize,
    f: BandFn<'_, T>,
) {
    if check_bands(&a, &b, bias) {
        T::matmul_bands_dispatch(scratch, a, b, bias, row_work, f)
    }
}

/// [`matmul_bands`] with `a` as bf16 bits, as [`matmul_a16`] is [`matmul`] with them.
#[track_caller]
pub fn matmul_bands_a16<T: Scalar>(
    scratch: &mut Vec<T>,
    a: MatRef<'_, u16>,
    b: MatRef<'_, T>,
    bias: Option<&[T]>,
    row_work: usize,
    f: BandFn<'_, T>,
) {
    if check_bands(&a, &b, bias) {
        T::matmul_bands_a16_dispatch(scratch, a, b, bias, row_work, f)
    }
}

/// The shape checks of the band products; whether there is anything to compute.
#[track_caller]
fn check_bands<T, A>(a: &MatRef<'_, A>, b: &MatRef<'_, T>, bias: Option<&[T]>) -> bool {
    assert_eq!(a.cols, b.rows, "matmul_bands: a is {}x{}, b is {}x{}", a.rows, a.cols, b.rows, b.cols);
    if let Some(bias) = bias {
        assert_eq!(bias.len(), b.cols, "matmul_bands: {} bias values for {} columns", bias.len(), b.cols);
    }
    a.rows > 0
}

/// The portable [`matmul_bands_a16`]: `a` widened to `T`, then [`matmul_bands`].
pub(crate) fn matmul_bands_a16_widened<T: Scalar>(
    scratch: &mut Vec<T>,
    a: MatRef<'_, u16>,
    b: MatRef<'_, T>,
    bias: Option<&[T]>,
    row_work: usize,
    f: BandFn<'_, T>,
) {
    let wide = widen(a);
    matmul_bands_by_parts(scratch, MatRef::row_major(&wide, a.rows, a.cols), b, bias, row_work, f)
}

pub(crate) fn matmul_bands_a16_f32(
    scratch: &mut Vec<f32>,
    a: MatRef<'_, u16>,
    b: MatRef<'_, f32>,
    bias: Option<&[f32]>,
    row_work: usize,
    f: BandFn<'_, f32>,
) {
    let (m, n, k) = (a.rows, b.cols, a.cols);
    if n > 0 && k > 0 && bf16_ready() && (a.cs == 1 || a.rs == 1) {
        return crate::amx::matmul_bands_a16(a, b, bias, f, amx_call_threads(m, n, k));
    }
    matmul_bands_a16_widened(scratch, a, b, bias, row_work, f)
}

/// The portable [`matmul_bands`]: the whole product into `scratch`, then `f` on parts.
pub(crate) fn matmul_bands_by_parts<T: Scalar>(
    scratch: &mut Vec<T>,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    bias: Option<&[T]>,
    row_work: usize,
    f: BandFn<'_, T>,
) {
    let (m, n) = (a.rows, b.cols);
    if scratch.len() < m * n {
        scratch.resize(m * n, T::zero());
    }
    let c = MatMut::row_major(&mut scratch[..m * n], m, n);
    match bias {
        Some(bias) => matmul_bias(c, a, b, bias),
        None => matmul(c, a, b, false),
    }
    let c = &scratch[..m * n];
    let blocks = m.div_ceil(BAND_ROWS);
    let parts = crate::par::parts(blocks, BAND_ROWS * row_work);
    crate::par::run((0..parts).map(|i| crate::par::part_rows(blocks, parts, i)), |b| {
        let r = b.start * BAND_ROWS..(b.end * BAND_ROWS).min(m);
        f(r.clone(), &c[r.start * n..r.end * n])
    });
}

pub(crate) fn matmul_bands_f32(
    scratch: &mut Vec<f32>,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    bias: Option<&[f32]>,
    row_work: usize,
    f: BandFn<'_, f32>,
) {
    let (m, n, k) = (a.rows, b.cols, a.cols);
    if n > 0 && uses_bf16(m, n, k) {
        return crate::amx::matmul_bands(a, b, bias, f, amx_call_threads(m, n, k));
    }
    matmul_bands_by_parts(scratch, a, b, bias, row_work, f)
}

pub(crate) fn matmul_f32(c: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>, accumulate: bool) {
    if uses_bf16(c.rows, c.cols, a.cols) {
        return run_amx(c, a, b, accumulate);
    }
    matmul_f32_kernels(c, a, b, accumulate)
}

/// Whether an f32 product of this shape runs on gemm (else faer).
fn uses_gemm(m: usize, n: usize, k: usize) -> bool {
    match backend() {
        Backend::Faer => false,
        Backend::Gemm => true,
        Backend::Auto => work(m, n, k) >= gemm_threshold(),
    }
}

fn matmul_f32_kernels(c: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>, accumulate: bool) {
    if uses_gemm(c.rows, c.cols, a.cols) {
        matmul_gemm(c, a, b, accumulate)
    } else {
        matmul_faer(c, a, b, accumulate)
    }
}

/// f64 products (gradient checks, references) go through faer; speed matters less there.
pub(crate) fn matmul_generic<T: Scalar + faer::traits::ComplexField>(
    c: MatMut<'_, T>,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    accumulate: bool,
) {
    matmul_faer(c, a, b, accumulate)
}

fn matmul_faer<T: Scalar + faer::traits::ComplexField>(
    c: MatMut<'_, T>,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    accumulate: bool,
) {
    let (m, n, k) = (c.rows, c.cols, a.cols);
    let threads = thread_count_for(m, n, k);
    let par = if threads <= 1 {
        faer::Par::Seq
    } else {
        faer::Par::Rayon(std::num::NonZeroUsize::new(threads).expect("threads > 1"))
    };
    // SAFETY: the extents were checked against the slices when the views were made, and `c`
    // is borrowed mutably, so it aliases neither `a` nor `b`.
    unsafe {
        let a_f = faer::MatRef::from_raw_parts(a.data.as_ptr(), m, k, a.rs as isize, a.cs as isize);
        let b_f = faer::MatRef::from_raw_parts(b.data.as_ptr(), k, n, b.rs as isize, b.cs as isize);
        let c_f = faer::MatMut::from_raw_parts_mut(c.data.as_mut_ptr(), m, n, c.rs as isize, c.cs as isize);
        let accum = if accumulate { faer::Accum::Add } else { faer::Accum::Replace };
        faer::linalg::matmul::matmul(c_f, accum, a_f, b_f, T::one(), par);
    }
}

fn matmul_gemm(c: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>, accumulate: bool) {
    let (m, n, k) = (c.rows, c.cols, a.cols);
    let threads = thread_count_for(m, n, k);
    let par = if threads <= 1 { gemm::Parallelism::None } else { gemm::Parallelism::Rayon(threads) };
    // SAFETY: as in `matmul_faer`. gemm computes dst = alpha * dst + beta * lhs * rhs and reads
    // dst only when `read_dst`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.data.as_mut_ptr(),
            c.cs as isize,
            c.rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Vec<f64> {
        let mut out = vec![0.0; a.rows() * b.cols()];
        for i in 0..a.rows() {
            for j in 0..b.cols() {
                out[i * b.cols() + j] = (0..a.cols()).map(|p| a.at(i, p) * b.at(p, j)).sum();
            }
        }
        out
    }

    fn pseudo(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 33) as f64 / (1u64 << 31) as f64) - 0.5
            })
            .collect()
    }

    /// `Auto` takes gemm from the threshold's work on where the CPU has AVX-512, and never on
    /// x86_64 without it (on AVX2 faer and gemm gave the same bits for 1024x400x300, so the
    /// choice is checked, not the kernel's output).
    #[test]
    fn auto_picks_the_kernel_this_cpu_measured_faster() {
        assert_eq!(backend(), Backend::Auto, "no unit test sets the backend");
        assert_eq!(gemm_threshold(), default_gemm_threshold(), "no unit test sets the threshold");
        #[cfg(target_arch = "x86_64")]
        {
            let avx512 = crate::avx512();
            assert_eq!(default_gemm_threshold(), if avx512 { GEMM_THRESHOLD_AVX512 } else { usize::MAX });
            assert_eq!(uses_gemm(1024, 400, 300), avx512, "at the AVX-512 threshold");
            assert_eq!(uses_gemm(8192, 1200, 800), avx512, "the GRU's largest product");
        }
        assert!(!uses_gemm(1023, 400, 300), "below the threshold faer runs everywhere");
    }

    #[test]
    fn all_transpose_combinations_and_backends_match_reference() {
        let (m, n, k) = (37, 29, 53);
        for backend in [Backend::Faer, Backend::Gemm, Backend::Auto] {
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let a64 = pseudo(m * k, 1);
                let b64 = pseudo(k * n, 2);
                let a_view = if ta { MatRef::row_major(&a64, k, m).t() } else { MatRef::row_major(&a64, m, k) };
                let b_view = if tb { MatRef::row_major(&b64, n, k).t() } else { MatRef::row_major(&b64, k, n) };
                let want = reference(a_view, b_view);
                let a32: Vec<f32> = a64.iter().map(|&x| x as f32).collect();
                let b32: Vec<f32> = b64.iter().map(|&x| x as f32).collect();
                let a_v = if ta { MatRef::row_major(&a32, k, m).t() } else { MatRef::row_major(&a32, m, k) };
                let b_v = if tb { MatRef::row_major(&b32, n, k).t() } else { MatRef::row_major(&b32, k, n) };
                let mut c = vec![1.0f32; m * n];
                // Direct call of the backend so that the global setting is not raced by other tests.
                match backend {
                    Backend::Faer => matmul_faer(MatMut::row_major(&mut c, m, n), a_v, b_v, true),
                    Backend::Gemm => matmul_gemm(MatMut::row_major(&mut c, m, n), a_v, b_v, true),
                    Backend::Auto => matmul(MatMut::row_major(&mut c, m, n), a_v, b_v, true),
                }
                for (got, want) in c.iter().zip(&want) {
                    assert!((*got as f64 - (want + 1.0)).abs() < 1e-4, "{backend:?} ta={ta} tb={tb}");
                }
                let mut c64 = vec![7.0f64; m * n];
                matmul(
                    MatMut::row_major(&mut c64, m, n),
                    if ta { MatRef::row_major(&a64, k, m).t() } else { MatRef::row_major(&a64, m, k) },
                    if tb { MatRef::row_major(&b64, n, k).t() } else { MatRef::row_major(&b64, k, n) },
                    false,
                );
                for (got, want) in c64.iter().zip(&want) {
                    assert!((got - want).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn short_inner_products_with_a_bias_match_the_reference() {
        if !crate::avx512() {
            return;
        }
        // Inner sizes 1..=16, widths around the 16-lane vectors and the 8-vector passes, a
        // strided a (a column block of a wider matrix) and b as the transposed weight.
        for (m, n, k) in [(1, 1, 1), (7, 16, 14), (37, 400, 14), (5, 129, 16), (3, 300, 11), (40, 17, 3)] {
            let a64 = pseudo(m * (k + 3), 1);
            let w64 = pseudo(n * k, 2);
            let bias64 = pseudo(n, 3);
            let a_view = MatRef::row_major(&a64, m, k + 3).cols_range(2, k);
            let mut want = reference(a_view, MatRef::row_major(&w64, n, k).t());
            for (i, v) in want.iter_mut().enumerate() {
                *v += bias64[i % n];
            }
            let (a32, w32, bias32): (Vec<f32>, Vec<f32>, Vec<f32>) = (
                a64.iter().map(|&x| x as f32).collect(),
                w64.iter().map(|&x| x as f32).collect(),
                bias64.iter().map(|&x| x as f32).collect(),
            );
            for act in [Activation::Identity, Activation::LEAKY] {
                let mut c = vec![f32::NAN; m * n];
                short_k_bias(
                    MatMut::row_major(&mut c, m, n),
                    MatRef::row_major(&a32, m, k + 3).cols_range(2, k),
                    MatRef::row_major(&w32, n, k).t(),
                    &bias32,
                    act,
                );
                for (got, want) in c.iter().zip(&want) {
                    let want = act.of(*want);
                    assert!((*got as f64 - want).abs() < 1e-5, "{m}x{n}x{k} {act:?}: {got} vs {want}");
                }
            }
        }
    }

    #[test]
    fn column_block_of_a_weight_is_a_view() {
        // W is 3 x 5; the product with its columns 1..4 equals the product with a copied block.
        let w: Vec<f64> = (0..15).map(|x| x as f64).collect();
        let x: Vec<f64> = vec![1.0, -2.0, 0.5, 3.0, 1.0, 1.0];
        let block = MatRef::row_major(&w, 3, 5).cols_range(1, 3);
        let mut got = vec![0.0; 2 * 3];
        matmul(MatMut::row_major(&mut got, 2, 3), MatRef::row_major(&x, 2, 3), block.t(), false);
        let copied: Vec<f64> = (0..3).flat_map(|i| (1..4).map(move |j| (i * 5 + j) as f64)).collect();
        let mut want = vec![0.0; 6];
        matmul(
            MatMut::row_major(&mut want, 2, 3),
            MatRef::row_major(&x, 2, 3),
            MatRef::row_major(&copied, 3, 3).t(),
            false,
        );
        assert_eq!(got, want);
    }

    #[test]
    #[should_panic(expected = "matmul shapes")]
    fn shape_mismatch_panics_with_shapes() {
        let a = vec![0.0f32; 6];
        let mut c = vec![0.0f32; 4];
        matmul(MatMut::row_major(&mut c, 2, 2), MatRef::row_major(&a, 2, 3), MatRef::row_major(&a, 2, 3), false);
    }

    #[test]
    fn parallel_and_serial_results_are_identical() {
        let (m, n, k) = (300, 200, 150);
        let a: Vec<f32> = pseudo(m * k, 3).iter().map(|&x| x as f32).collect();
        let b: Vec<f32> = pseudo(k * n, 4).iter().map(|&x| x as f32).collect();
        let mut serial = vec![0.0f32; m * n];
        let mut parallel = vec![0.0f32; m * n];
        // Call the kernels with explicit parallelism rather than through the global knob.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                serial.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                1,
                k as isize,
                b.as_ptr(),
                1,
                n as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
            gemm::gemm(
                m,
                n,
                k,
                parallel.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                1,
                k as isize,
                b.as_ptr(),
                1,
                n as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::Rayon(2),
            );
        }
        assert_eq!(serial, parallel);
    }
}
