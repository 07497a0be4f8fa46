//! bf16 products with f32 accumulation on Intel AMX tiles (issue 6), behind [`crate::kernel`].
//!
//! `c (+)= a * b` with `a`, `b` rounded to bf16 (round to nearest even) while they are packed, and
//! every product accumulated in f32 by `tdpbf16ps`. The packed layouts are the ones the instruction
//! reads: an A tile is 16 rows of 32 consecutive k (64 bytes a row), a B tile is 16 rows of k
//! pairs, each row holding `(b[2r][j], b[2r + 1][j])` for 16 columns j. Shapes are padded with zeros
//! to multiples of 32 in the packed buffers, so the tile loop never sees an edge; partial output
//! blocks (and outputs whose columns are not contiguous) go through a 32 x 32 staging block.
//!
//! Blocking for this CPU (48 KiB L1d, 2 MiB L2 per core): an inner dimension longer than
//! [`KC_SINGLE`] ([`KC_SINGLE_ROW_MAJOR_A`] for a row-major A) is cut into equal chunks of at
//! most [`KC`], so that one 32-row A panel of a chunk
//! (32 x 256 bf16 = 16 KiB) stays in L1 while the chunk's B (256 x n bf16) streams from L2; the
//! rows are taken in groups whose partial sums (kept in an aligned per-thread scratch between
//! chunks) fit in L2 beside that chunk of B. Shorter inner dimensions run as one chunk, which
//! measured faster. Each output block is 2 x 2 tiles (32 x 32 f32), which with two A and two B
//! tiles uses all eight tile registers. B's tiles are loaded with the T1 hint (`tileloaddt1`:
//! cached in L2, not L1), so that the streaming B strips do not evict the A panel from L1.
//!
//! Determinism: the chunks of k depend only on k and on whether A is row-major, and every output
//! element is accumulated over them in the same order whichever thread owns its block, so results
//! do not depend on the thread count or the partition (tests/bf16.rs checks 1 against 2 threads
//! bit for bit).
//!
//! Linux hands out the tile state per process only on request (`arch_prctl(ARCH_REQ_XCOMP_PERM)`),
//! which [`available`] makes once, after checking CPUID and XCR0; where any of it fails the kernel
//! layer falls back to f32 and says so once on stderr.

use std::sync::atomic::Ordering;

use crate::bf16::f32_to_bf16;

static FROZEN_SCOPES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

thread_local! {
    static FROZEN_SCOPE: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

/// A scope in which AMX products keep the packed form of their weights, the right-hand operands
/// given as transposed views `W^T` of row-major matrices (as in `x W^T`), from one product to the
/// next; several threads may run under one scope ([`FrozenWeights::run`] on each), each keeping
/// its own copies. Measured (BENCHMARKS.md, tuning constants: `FrozenWeights`): the sampler packed
/// every target-network weight once per block of 16 states, about 5% of the paper iteration.
/// Products with other operand layouts, and in f32, are unaffected.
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

/// Inner-dimension chunk (a multiple of 32) for long inner dimensions: see the module notes on
/// blocking.
pub const KC: usize = 256;

/// Inner dimensions up to this run as one chunk: measured in one interleaved sitting
/// (BENCHMARKS.md, tuning constants: `KC_SINGLE`), the tile loop on 8192 x 320 x 416 ran at
/// 765-789 GFLOP/s unchunked against 489 in chunks of 256, and on 8192 x 1200 x 800 at 687 against
/// 337; only the 8192-long inner dimension of the weight gradients gained from chunks of 256 (838
/// against 647 on 1200 x 800 x 8192).
pub const KC_SINGLE: usize = 1024;

/// With a row-major A (the forward products and `dy W`), inner dimensions up to this run as one
/// chunk: measured in one process, interleaved (BENCHMARKS.md, tuning constants:
/// `KC_SINGLE_ROW_MAJOR_A`), 8192 x 800 x 1200 ran at 727-767 GFLOP/s on one thread unchunked
/// against 474-515 in chunks of 256, 8192 x 400 x 1600 at 715-747 against 392-419; the weight
/// gradients (A transposed, k the batch) still gain from chunks (1200 x 800 x 8192: 749 against 493
/// unchunked).
pub const KC_SINGLE_ROW_MAJOR_A: usize = 2048;

/// The chunk of k in steps of 32: a function of k and of whether A is row-major alone, so
/// results do not depend on threads.
pub(crate) fn chunk_steps(k: usize, a_row_major: bool) -> usize {
    let steps = k.div_ceil(32);
    if k <= KC_SINGLE || (a_row_major && k <= KC_SINGLE_ROW_MAJOR_A) {
        steps
    } else {
        steps.div_ceil(steps.div_ceil(KC / 32))
    }
}

/// The part of a core's 2 MiB L2 that one chunk of B and a group of output rows may fill.
const L2_BUDGET: usize = 1280 * 1024;

/// Whether the AMX kernel can run in this process: the CPU has AMX-TILE and AMX-BF16, the OS
/// enabled the tile state in XCR0 and granted this process the tile data. Asks the kernel once;
/// later calls read the cached answer. `GAC_NO_AMX=1` in the environment answers no (to test the
/// fallback on a machine that has AMX).
pub fn available() -> bool {
    status().is_ok()
}

/// Why [`available`] says no, or `Ok(())`.
pub fn status() -> Result<(), &'static str> {
    static STATUS: std::sync::OnceLock<Result<(), &'static str>> = std::sync::OnceLock::new();
    *STATUS.get_or_init(|| {
        if std::env::var("GAC_NO_AMX").is_ok_and(|v| !v.is_empty() && v != "0") {
            return Err("GAC_NO_AMX is set");
        }
        imp::detect_and_request()
    })
}

#[cfg(target_arch = "x86_64")]
pub(crate) use imp::tile_product;

/// `dst[i] = f32_to_bf16(src[i])`, 32 at a time on AVX-512 (the packing's conversion; subnormal
/// inputs may become zero with the CPU's conversion, as `tdpbf16ps` treats them anyway).
pub(crate) fn store_bf16(src: &[f32], dst: &mut [u16]) {
    #[cfg(target_arch = "x86_64")]
    if available() {
        // SAFETY: AVX-512F/BW were detected in `available()`.
        return unsafe { imp::store_bf16_avx512(src, dst) };
    }
    for (d, &x) in dst.iter_mut().zip(src) {
        *d = f32_to_bf16(x);
    }
}

/// The callback of a band-mode product: `f(rows, band)`, see [`crate::kernel::matmul_bands`].
pub(crate) type BandFn<'a> = &'a (dyn Fn(std::ops::Range<usize>, &[f32]) + Sync);

/// Where a tile product's output goes ([`tile_product`]).
pub(crate) enum TileOut<'a> {
    /// Into a view: `c (+)= a b`, or `c = a b + bias`.
    Store(crate::mat::MatMut<'a, f32>),
    /// To a callback, band by band: `f(rows, band)` on the rows of `a b + bias`.
    Bands(BandFn<'a>),
}

/// One bf16 product on the tiles, as the kernel layer hands it to [`tile_product`]. The caller
/// checked shapes (`bias` holds the output's column count), [`available`] and that nothing is
/// empty. bf16 bits give the bits of the f32 values they were rounded from.
pub(crate) struct TileProduct<'a> {
    /// Where the output goes.
    pub out: TileOut<'a>,
    /// Values in any strides; bf16 bits row-major, or transposed with unit row stride.
    pub a: crate::mat::MatOperand<'a, f32>,
    /// As bf16 bits only row-major, and then with no bands, bias or row sums.
    pub b: crate::mat::MatOperand<'a, f32>,
    /// `c += a b` instead of `c = a b` (not with a bias, nor with bands).
    pub accumulate: bool,
    /// `c = a b + bias`, the bias seeding the tiles.
    pub bias: Option<&'a [f32]>,
    /// `a_sums[i] +=` the sum of row i of a transposed f32 `a` (the bias gradient of `d^T x`),
    /// taken while `a` is packed.
    pub a_sums: Option<&'a mut [f32]>,
    /// The thread count the kernel layer chose for this shape.
    pub threads: usize,
}

/// Bench probes: the tile loop on operands packed up front, and the tile unit alone.
#[cfg(all(target_arch = "x86_64", feature = "bench"))]
pub use imp::{amx_peak, Prepacked};

/// Whether the weight-gradient operands (k down the rows of a row-major matrix) are packed step
/// by step across strips and row blocks (else strip by strip, panel by panel, as before); benches
/// compare both in one process.
#[doc(hidden)]
pub static STEPWISE_PACKING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Whether the packing converts with the CPU's `vcvtne2ps2bf16` (AVX512-BF16: round to nearest
/// even in one instruction, subnormal inputs as zero, which `tdpbf16ps` does to them anyway) where
/// the CPU has it, else with integer arithmetic; tests check both give the same products, benches
/// compare them in one process.
#[doc(hidden)]
pub static HW_CONVERSION: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// How many products found their packed weight in a frozen scope's cache (tests check it moves).
#[doc(hidden)]
pub static FROZEN_HITS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

#[cfg(target_arch = "x86_64")]
mod imp {
    use std::arch::asm;
    use std::cell::Cell;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[cfg(feature = "bench")]
    use rayon::prelude::*;

    use super::L2_BUDGET;
    use crate::bf16::f32_to_bf16;
    use crate::mat::{MatOperand, MatRef};

    const ARCH_GET_XCOMP_PERM: usize = 0x1022;
    const ARCH_REQ_XCOMP_PERM: usize = 0x1023;
    const XFEATURE_XTILEDATA: usize = 18;
    const SYS_ARCH_PRCTL: isize = 158;

    /// One bf16 tile: 16 rows of 32 elements.
    const TILE: usize = 512;

    pub(super) fn detect_and_request() -> Result<(), &'static str> {
        // CPUID exists on every x86_64 CPU; leaf 7 is only read when the maximum leaf reaches it.
        let (max_leaf, leaf1, leaf7) = {
            let l0 = std::arch::x86_64::__cpuid(0);
            let l1 = std::arch::x86_64::__cpuid(1);
            let l7 = if l0.eax >= 7 { std::arch::x86_64::__cpuid_count(7, 0) } else { l0 };
            (l0.eax, l1, l7)
        };
        if max_leaf < 7 || leaf7.edx & (1 << 24) == 0 || leaf7.edx & (1 << 22) == 0 {
            return Err("the CPU has no AMX-TILE/AMX-BF16");
        }
        if leaf1.ecx & (1 << 27) == 0 {
            return Err("the OS does not enable XSAVE (no OSXSAVE)");
        }
        if !(std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512bw")) {
            return Err("no AVX-512F/BW for the packing");
        }
        let xcr0: u64;
        // SAFETY: xgetbv with ecx = 0 is valid once CPUID reported OSXSAVE (checked above).
        unsafe {
            let (lo, hi): (u32, u32);
            asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") hi, options(nomem, nostack, preserves_flags));
            xcr0 = (hi as u64) << 32 | lo as u64;
        }
        if xcr0 & (0b11 << 17) != 0b11 << 17 {
            return Err("the OS does not enable the tile state (XCR0 bits 17, 18)");
        }
        // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) only changes this process's
        // permitted xsave features; syscall clobbers rcx and r11, declared below.
        let ret = unsafe { syscall2(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) };
        if ret != 0 {
            return Err("the Linux kernel refused ARCH_REQ_XCOMP_PERM for the tile data");
        }
        let mut mask: u64 = 0;
        // SAFETY: ARCH_GET_XCOMP_PERM writes one u64 to the address given, which is `mask`.
        let ret = unsafe { syscall2(ARCH_GET_XCOMP_PERM, &mut mask as *mut u64 as usize) };
        if ret != 0 || mask & (1 << XFEATURE_XTILEDATA) == 0 {
            return Err("ARCH_GET_XCOMP_PERM does not report the tile data as granted");
        }
        Ok(())
    }

    /// `arch_prctl(code, arg)` as a raw system call (no libc dependency).
    unsafe fn syscall2(code: usize, arg: usize) -> isize {
        let ret: isize;
        // SAFETY: the caller passes an arch_prctl request whose argument is valid for it.
        unsafe {
            asm!(
                "syscall",
                inlateout("rax") SYS_ARCH_PRCTL => ret,
                in("rdi") code,
                in("rsi") arg,
                lateout("rcx") _,
                lateout("r11") _,
                options(nostack),
            );
        }
        ret
    }

    /// Palette 1, eight tiles of 16 rows x 64 bytes (the layout ldtilecfg reads).
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    impl TileConfig {
        fn all_16x64() -> Self {
            let mut c = [0u8; 64];
            c[0] = 1;
            for t in 0..8 {
                c[16 + 2 * t] = 64;
                c[48 + t] = 16;
            }
            TileConfig(c)
        }
    }

    /// Raw output pointer shared by the workers: each writes a disjoint set of 32 x 32 blocks.
    #[derive(Clone, Copy)]
    struct OutPtr(*mut f32);
    // SAFETY: the workers write disjoint blocks of the output (the partition in `matmul`).
    unsafe impl Send for OutPtr {}
    // SAFETY: as above.
    unsafe impl Sync for OutPtr {}

    impl OutPtr {
        /// The pointer, through a method so that closures capture the `Sync` wrapper rather
        /// than its raw field.
        fn get(self) -> *mut f32 {
            self.0
        }
    }

    /// One 64-byte line of bf16: packed buffers are made of these so that every tile row
    /// `tileloadd` reads is one cache line (a misaligned row would touch two).
    #[derive(Clone, Copy)]
    #[repr(C, align(64))]
    struct Line([u16; 32]);

    /// A 64-byte-aligned bf16 buffer (a whole number of lines).
    #[derive(Default)]
    pub(super) struct Buf(Vec<Line>);

    impl Buf {
        #[cfg(feature = "bench")]
        fn zeros(len: usize) -> Self {
            Buf(vec![Line([0; 32]); len.div_ceil(32)])
        }
        fn grow(&mut self, len: usize) {
            if self.0.len() * 32 < len {
                self.0.resize(len.div_ceil(32), Line([0; 32]));
            }
        }
    }

    impl std::ops::Deref for Buf {
        type Target = [u16];
        fn deref(&self) -> &[u16] {
            // SAFETY: `Line` is `repr(C)` around `[u16; 32]`: the lines are 32 u16 each, contiguous.
            unsafe { std::slice::from_raw_parts(self.0.as_ptr().cast(), self.0.len() * 32) }
        }
    }

    impl std::ops::DerefMut for Buf {
        fn deref_mut(&mut self) -> &mut [u16] {
            // SAFETY: as in `deref`.
            unsafe { std::slice::from_raw_parts_mut(self.0.as_mut_ptr().cast(), self.0.len() * 32) }
        }
    }

    thread_local! {
        // Taken out for the duration of a call (not borrowed), so that a product started by a
        // rayon job that this thread picks up while waiting gets a fresh buffer instead of a
        // RefCell panic; in the steady state nothing allocates.
        static B_PACK: Cell<Buf> = const { Cell::new(Buf(Vec::new())) };
        static A_PACK: Cell<Buf> = const { Cell::new(Buf(Vec::new())) };
        // The f32 partial sums of a row group between chunks of k (as pairs of u16: the buffer
        // only provides the 64-byte alignment).
        static C_SCRATCH: Cell<Buf> = const { Cell::new(Buf(Vec::new())) };
        // A worker's band of output rows in band mode (`matmul_bands`), likewise.
        static BAND: Cell<Buf> = const { Cell::new(Buf(Vec::new())) };
    }

    fn take(key: &'static std::thread::LocalKey<Cell<Buf>>, len: usize) -> Buf {
        let mut v = key.with(|c| c.take());
        v.grow(len);
        v
    }

    fn give_back(key: &'static std::thread::LocalKey<Cell<Buf>>, v: Buf) {
        key.with(|c| {
            let other = c.take();
            c.set(if other.len() > v.len() { other } else { v });
        });
    }

    /// The geometry of one product, shared by the workers.
    struct Plan<'a> {
        a: ASrc<'a>,
        c_ptr: OutPtr,
        c_rs: usize,
        c_cs: usize,
        m: usize,
        n: usize,
        /// Steps of 32 along k over the padded inner dimension.
        steps: usize,
        /// The chunks of k, in steps: `chunk_steps` each, the last may be shorter.
        chunk_steps: usize,
        accumulate: bool,
        b_pack: &'a [u16],
        /// All of A packed in advance (benches only): per 32-row block `2 * steps` tiles, chunk by
        /// chunk in the layout [`pack_a`] writes.
        a_pre: Option<&'a [u16]>,
        /// `c = a b + bias` (the bias added to every row, `n` values; `accumulate` is false):
        /// the first chunk of k starts its C tiles from the bias instead of from zero.
        bias: Option<&'a [f32]>,
        /// `sums[i] += sum over k of a[i][k]` as well (m values, `a` with unit row stride: the
        /// weight gradients' d^T, whose row sums are the bias gradients), from the f32 values
        /// the packing loads anyway, in k order.
        a_sums: Option<OutPtr>,
        /// The row of the output that `c_ptr` points at (nonzero only in a worker's band).
        c_row0: usize,
        /// Band mode: the output is never stored whole; each worker computes its groups of row
        /// blocks into a band buffer of its own and hands each finished band to this callback.
        bands: Option<super::BandFn<'a>>,
    }

    /// The A operand: f32 values (converted by the packing) or bf16 bits already rounded.
    #[derive(Clone, Copy)]
    enum ASrc<'a> {
        F32(MatRef<'a, f32>),
        Bf16(MatRef<'a, u16>),
    }

    impl ASrc<'_> {
        fn cols(&self) -> usize {
            match self {
                ASrc::F32(a) => a.cols(),
                ASrc::Bf16(a) => a.cols(),
            }
        }
        fn row_stride(&self) -> usize {
            match self {
                ASrc::F32(a) => a.row_stride(),
                ASrc::Bf16(a) => a.row_stride(),
            }
        }
        fn col_stride(&self) -> usize {
            match self {
                ASrc::F32(a) => a.col_stride(),
                ASrc::Bf16(a) => a.col_stride(),
            }
        }
    }

    /// The B operand: f32 values (converted by the packing) or bf16 bits already rounded
    /// (row-major only).
    #[derive(Clone, Copy)]
    enum BSrc<'a> {
        F32(MatRef<'a, f32>),
        Bf16(MatRef<'a, u16>),
    }

    /// The AMX product. Bands: `f(rows, band)` on every band of rows of `a b + bias`, each row
    /// once, the product never stored whole: `band` holds the rows `rows` (row-major, `n` values a
    /// row) in a buffer of the worker that computed them, still in its L2; bands may run on two
    /// threads at once and in any order.
    pub(crate) fn tile_product(p: super::TileProduct<'_>) {
        let super::TileProduct { out, a, b, accumulate, bias, a_sums, threads } = p;
        let m = a.rows();
        let a = match a {
            MatOperand::Values(a) => ASrc::F32(a),
            MatOperand::Bf16(a) => ASrc::Bf16(a),
        };
        let b = match b {
            MatOperand::Values(b) => BSrc::F32(b),
            MatOperand::Bf16(b) => {
                assert_eq!(b.col_stride(), 1, "tile_product: a bf16 b must be row-major");
                assert!(bias.is_none() && a_sums.is_none(), "tile_product: a bf16 b takes no bias or row sums");
                BSrc::Bf16(b)
            }
        };
        let n = match &b {
            BSrc::F32(b) => b.cols(),
            BSrc::Bf16(b) => b.cols(),
        };
        match out {
            super::TileOut::Store(mut c) => {
                let out = Output {
                    ptr: OutPtr(c.as_mut_ptr()),
                    rs: c.row_stride(),
                    cs: c.col_stride(),
                    m: c.rows(),
                    n: c.cols(),
                };
                product(out, None, a, b, accumulate, bias, a_sums, threads)
            }
            super::TileOut::Bands(f) => {
                assert!(matches!(b, BSrc::F32(_)), "tile_product: bands need an f32 b");
                let out = Output { ptr: OutPtr(std::ptr::null_mut()), rs: n, cs: 1, m, n };
                product(out, Some(f), a, b, false, bias, a_sums, threads)
            }
        }
    }

    /// Where a product's output goes: c's pointer, strides and shape.
    struct Output {
        ptr: OutPtr,
        rs: usize,
        cs: usize,
        m: usize,
        n: usize,
    }

    #[allow(clippy::too_many_arguments)]
    fn product(
        out: Output,
        bands: Option<super::BandFn<'_>>,
        a: ASrc<'_>,
        b: BSrc<'_>,
        accumulate: bool,
        bias: Option<&[f32]>,
        a_sums: Option<&mut [f32]>,
        threads: usize,
    ) {
        assert!(
            a_sums.as_ref().is_none_or(|v| v.len() == out.m && a.row_stride() == 1 && matches!(a, ASrc::F32(_))),
            "a_sums: one value per row of a transposed f32 a"
        );
        let a_sums = a_sums.map(|v| OutPtr(v.as_mut_ptr()));
        // The stride-0 tile loads of the bias read 32 values from every full block's column.
        assert!(bias.is_none_or(|v| v.len() == out.n && !accumulate), "bias: one value per column");
        assert!(bands.is_none() || !accumulate, "bands: nothing to accumulate onto");
        let (n, k) = (out.n, a.cols());
        let steps = k.div_ceil(32);
        let chunk_steps = super::chunk_steps(k, a.col_stride() == 1);
        let n16 = n.div_ceil(32) * 2;

        // A weight seen earlier in this frozen scope (see `kernel::FrozenWeights`): its
        // packed copy, taken out of the cache for the call (a nested product on this thread
        // misses and packs its own) and put back after.
        let frozen = match b {
            BSrc::F32(b) => super::frozen_scope()
                .filter(|_| b.row_stride() == 1 && b.col_stride() != 1)
                .map(|scope| (scope, (b.data().as_ptr() as usize, k, n, b.col_stride()))),
            BSrc::Bf16(_) => None,
        };
        if let Some((scope, key)) = frozen {
            let cached = FROZEN.with(|f| {
                let mut f = f.borrow_mut();
                f.enter(scope);
                let i = f.entries.iter().position(|(k, _)| *k == key)?;
                Some(f.entries.swap_remove(i).1)
            });
            if let Some(packed) = cached {
                super::FROZEN_HITS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                run_plan(
                    &Plan { b_pack: &packed, ..plan_for(&out, bands, a, steps, chunk_steps, accumulate, bias, a_sums) },
                    threads,
                );
                FROZEN.with(|f| {
                    let mut f = f.borrow_mut();
                    if f.scope == scope {
                        f.entries.push((key, packed));
                    } else {
                        f.spare.push(packed);
                    }
                });
                return;
            }
        }

        let mut b_pack = match frozen {
            // Buffers of earlier scopes are reused: fresh pages every iteration cost page faults.
            Some(_) => {
                let mut spare = FROZEN.with(|f| f.borrow_mut().spare.pop()).unwrap_or_default();
                spare.grow(n16 * steps * TILE);
                spare
            }
            None => take(&B_PACK, n16 * steps * TILE),
        };
        {
            let per_block = steps * TILE;
            let buf = &mut b_pack[..n16 * per_block];
            if threads > 1 && n16 >= 2 {
                let t = threads.min(n16);
                let out = OutPtr(buf.as_mut_ptr().cast());
                crate::par::fork(t, &|i| {
                    let js = i * n16 / t..(i + 1) * n16 / t;
                    // SAFETY: blocks js of the buffer (n16 blocks of `per_block`); the parts take
                    // disjoint ranges of j.
                    let blocks = unsafe {
                        std::slice::from_raw_parts_mut(
                            out.get().cast::<u16>().add(js.start * per_block),
                            js.len() * per_block,
                        )
                    };
                    pack_b_src(b, js, steps, blocks);
                });
            } else {
                pack_b_src(b, 0..n16, steps, buf);
            }
        }

        run_plan(
            &Plan { b_pack: &b_pack, ..plan_for(&out, bands, a, steps, chunk_steps, accumulate, bias, a_sums) },
            threads,
        );
        match frozen {
            Some((scope, key)) => FROZEN.with(|f| {
                let mut f = f.borrow_mut();
                if f.scope == scope && f.bytes + 2 * b_pack.len() <= FROZEN_BYTES {
                    f.bytes += 2 * b_pack.len();
                    f.entries.push((key, b_pack));
                } else {
                    f.spare.push(b_pack);
                }
            }),
            None => give_back(&B_PACK, b_pack),
        }
    }

    /// The plan of a product whose packed B is filled in by the caller.
    #[allow(clippy::too_many_arguments)]
    fn plan_for<'a>(
        out: &Output,
        bands: Option<super::BandFn<'a>>,
        a: ASrc<'a>,
        steps: usize,
        chunk_steps: usize,
        accumulate: bool,
        bias: Option<&'a [f32]>,
        a_sums: Option<OutPtr>,
    ) -> Plan<'a> {
        Plan {
            a,
            c_ptr: out.ptr,
            c_rs: out.rs,
            c_cs: out.cs,
            m: out.m,
            n: out.n,
            steps,
            chunk_steps,
            accumulate,
            b_pack: &[],
            a_pre: None,
            bias,
            a_sums,
            c_row0: 0,
            bands,
        }
    }

    /// Packed weights kept within one frozen scope, per thread: (address, k, n, column stride)
    /// of the weight's transposed view, and its packed tiles.
    #[derive(Default)]
    struct Frozen {
        scope: u64,
        bytes: usize,
        entries: Vec<((usize, usize, usize, usize), Buf)>,
        /// Buffers of earlier scopes, for the misses of this one.
        spare: Vec<Buf>,
    }

    impl Frozen {
        fn enter(&mut self, scope: u64) {
            if self.scope != scope {
                self.spare.extend(self.entries.drain(..).map(|(_, buf)| buf));
                self.bytes = 0;
                self.scope = scope;
            }
        }
    }

    /// At most this many bytes of packed weights per thread and scope (the paper preset's four
    /// target networks need about 6 MB); past it products pack as usual.
    const FROZEN_BYTES: usize = 64 << 20;

    thread_local! {
        static FROZEN: std::cell::RefCell<Frozen> = std::cell::RefCell::new(Frozen::default());
    }

    fn run_plan(plan: &Plan<'_>, threads: usize) {
        let (m32, n32) = (plan.m.div_ceil(32), plan.n.div_ceil(32));
        // A fixed partition of the 32 x 32 blocks: by rows where there are enough of them (each
        // worker then packs only its own A panels), else by columns.
        if threads <= 1 || m32 * n32 < 2 || (plan.bands.is_some() && m32 < 2) {
            worker(plan, 0..m32, 0..n32);
        } else if plan.bands.is_some() || m32 >= 2 * threads || m32 >= n32 {
            // The parts claim runs of row blocks from a counter until none is left, rather than
            // a fixed half each: measured (BENCHMARKS.md, tuning constants:
            // `row claims from a counter`), the caller otherwise waited 5-7% of the paper iteration
            // for a helper that had been descheduled or was still waking. Which thread computes a
            // block does not change its bits (see the module docs). A claim is at least one group
            // of row blocks (a weight gradient with k = 8192 streams its 6 MB of packed B once per
            // group: claims of 3 blocks re-read it from memory 13 times) where that leaves two
            // claims a thread, and else an eighth of a thread's share (8 claims a thread).
            let t = threads.min(m32);
            let run = m32.div_ceil(8 * t).max(group_blocks(plan).min(m32.div_ceil(2 * t))).max(1);
            let next = AtomicUsize::new(0);
            crate::par::fork(t, &|_| loop {
                let start = next.fetch_add(run, Ordering::Relaxed);
                if start >= m32 {
                    break;
                }
                worker(plan, start..(start + run).min(m32), 0..n32);
            });
        } else {
            let t = threads.min(n32);
            crate::par::fork(t, &|i| worker(plan, 0..m32, i * n32 / t..(i + 1) * n32 / t));
        }
    }

    #[cfg(feature = "bench")]
    /// A product with both operands packed once, up front: the tile loops alone, for the benches'
    /// "without packing" rows.
    pub struct Prepacked {
        m: usize,
        n: usize,
        steps: usize,
        chunk_steps: usize,
        a_pack: Buf,
        b_pack: Buf,
        a_dummy: Vec<f32>,
        pub c: Vec<f32>,
    }

    #[cfg(feature = "bench")]
    impl Prepacked {
        /// Packs `a` and `b`; panics unless [`super::available`].
        pub fn new(a: MatRef<'_, f32>, b: MatRef<'_, f32>) -> Self {
            let kc = 32 * super::chunk_steps(a.cols().max(1), a.col_stride() == 1);
            Self::with_kc(a, b, kc)
        }

        /// As [`Prepacked::new`] with chunks of at most `kc` (a multiple of 32) along k instead of
        /// the default rule ([`super::KC`], [`super::KC_SINGLE`]), to compare chunk sizes in one sitting.
        pub fn with_kc(a: MatRef<'_, f32>, b: MatRef<'_, f32>, kc: usize) -> Self {
            super::status().expect("AMX");
            assert!(kc >= 32 && kc.is_multiple_of(32), "kc {kc}: a positive multiple of 32");
            let (m, n, k) = (a.rows(), b.cols(), a.cols());
            assert_eq!(k, b.rows());
            let steps = k.div_ceil(32);
            let chunk_steps = steps.div_ceil(steps.div_ceil(kc / 32));
            let n16 = n.div_ceil(32) * 2;
            let mut b_pack = Buf::zeros(n16 * steps * TILE);
            pack_b(b, 0..n16, steps, &mut b_pack[..n16 * steps * TILE]);
            let m32 = m.div_ceil(32);
            let mut a_pack = Buf::zeros(m32 * 2 * steps * TILE);
            for mb in 0..m32 {
                let mut s0 = 0;
                while s0 < steps {
                    let ns = chunk_steps.min(steps - s0);
                    pack_a(
                        ASrc::F32(a),
                        mb * 32,
                        s0 * 32,
                        ns,
                        ns,
                        &mut a_pack[(mb * 2 * steps + 2 * s0) * TILE..][..2 * ns * TILE],
                        None,
                    );
                    s0 += ns;
                }
            }
            Self { m, n, steps, chunk_steps, a_pack, b_pack, a_dummy: vec![0.0], c: vec![0.0; m * n] }
        }

        /// `c = a b` (row-major c) on `threads` threads.
        pub fn run(&mut self, threads: usize) {
            run_plan(&self.plan(), threads);
        }

        /// Probe (benches only): [`Prepacked::run`]'s row split on `threads` rayon jobs, timed
        /// per part: (CPU at its start, CPU at its end, start, end), seconds from the call.
        #[doc(hidden)]
        pub fn run_spans(&mut self, threads: usize) -> Vec<(u32, u32, f64, f64)> {
            let (m32, n32, t) = (self.m.div_ceil(32), self.n.div_ceil(32), threads.max(1));
            let plan = self.plan();
            let t0 = std::time::Instant::now();
            let one = |i: usize| {
                let (c0, s) = (cpu(), t0.elapsed().as_secs_f64());
                worker(&plan, i * m32 / t..(i + 1) * m32 / t, 0..n32);
                (c0, cpu(), s, t0.elapsed().as_secs_f64())
            };
            if t == 1 {
                vec![one(0)]
            } else {
                (0..t).into_par_iter().map(one).collect()
            }
        }

        /// Probe (benches only): `threads` OS threads each run their part of the row split
        /// `calls` times with no synchronisation between calls; (start, end) per thread.
        #[doc(hidden)]
        pub fn run_free(&mut self, threads: usize, calls: usize) -> Vec<(f64, f64)> {
            let (m32, n32, t) = (self.m.div_ceil(32), self.n.div_ceil(32), threads.max(1));
            let plan = self.plan();
            let plan = &plan;
            let t0 = std::time::Instant::now();
            std::thread::scope(|sc| {
                let hs: Vec<_> = (0..t)
                    .map(|i| {
                        sc.spawn(move || {
                            let s = t0.elapsed().as_secs_f64();
                            for _ in 0..calls {
                                worker(plan, i * m32 / t..(i + 1) * m32 / t, 0..n32);
                            }
                            (s, t0.elapsed().as_secs_f64())
                        })
                    })
                    .collect();
                hs.into_iter().map(|h| h.join().expect("probe thread")).collect()
            })
        }

        /// Probe (benches only): `calls` calls of the 2-part row split, part 0 on this thread and
        /// part 1 on one helper thread that spin-waits for the next call instead of sleeping (as
        /// OpenMP's workers do for a while); the time of each call.
        #[doc(hidden)]
        pub fn run_spin(&mut self, calls: usize) -> Vec<f64> {
            use std::sync::atomic::{AtomicUsize, Ordering};
            let (m32, n32) = (self.m.div_ceil(32), self.n.div_ceil(32));
            let plan = self.plan();
            let plan = &plan;
            let (go, done) = (AtomicUsize::new(0), AtomicUsize::new(0));
            let (go, done) = (&go, &done);
            std::thread::scope(|sc| {
                sc.spawn(move || {
                    for c in 1..=calls {
                        while go.load(Ordering::Acquire) != c {
                            std::hint::spin_loop();
                        }
                        worker(plan, m32 / 2..m32, 0..n32);
                        done.store(c, Ordering::Release);
                    }
                });
                (1..=calls)
                    .map(|c| {
                        let t = std::time::Instant::now();
                        go.store(c, Ordering::Release);
                        worker(plan, 0..m32 / 2, 0..n32);
                        while done.load(Ordering::Acquire) != c {
                            std::hint::spin_loop();
                        }
                        t.elapsed().as_secs_f64()
                    })
                    .collect()
            })
        }

        fn plan(&mut self) -> Plan<'_> {
            Plan {
                a: ASrc::F32(MatRef::row_major(&self.a_dummy, 1, 1)),
                c_ptr: OutPtr(self.c.as_mut_ptr()),
                c_rs: self.n,
                c_cs: 1,
                m: self.m,
                n: self.n,
                steps: self.steps,
                chunk_steps: self.chunk_steps,
                accumulate: false,
                b_pack: &self.b_pack,
                a_pre: Some(&self.a_pack),
                bias: None,
                a_sums: None,
                c_row0: 0,
                bands: None,
            }
        }
    }

    #[cfg(feature = "bench")]
    /// The CPU this thread runs on (Linux keeps it in TSC_AUX, which `rdtscp` reads).
    fn cpu() -> u32 {
        let mut aux = 0u32;
        // SAFETY: rdtscp exists on every CPU with AMX (checked by the callers' `Prepacked::new`).
        unsafe { std::arch::x86_64::__rdtscp(&mut aux) };
        aux & 0xfff
    }

    #[cfg(feature = "bench")]
    /// Probe (benches only): `iters` steps of 4 `tdpbf16ps`; with `bytes > 0` each step also loads
    /// 4 tiles (4 KiB) walking a buffer of `bytes` (a multiple of 4096), and with `store` stores
    /// the 4 C tiles every 13 steps into a second buffer of the same size; `random` fills the
    /// buffer with random bf16 instead of zeros (the tile unit is faster on zeros); seconds.
    #[doc(hidden)]
    pub fn amx_peak(iters: usize, bytes: usize, store: bool, random: bool) -> f64 {
        super::status().expect("AMX");
        let cfg = TileConfig::all_16x64();
        let mut buf = Buf::zeros(bytes.max(4096) / 2);
        if random {
            let mut x = 0x1234_5678u32;
            for v in buf.iter_mut() {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                *v = f32_to_bf16((x >> 8) as f32 / 16_777_216.0 - 0.5);
            }
        }
        let mut out = Buf::zeros(bytes.max(4096) / 2);
        let wraps = bytes / 4096;
        let t0 = std::time::Instant::now();
        // SAFETY: AMX available (checked); the config is valid; tiles zeroed before use; the
        // loads stay inside `buf`.
        unsafe {
            asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly));
            asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                "tilezero tmm4",
                "tilezero tmm5",
                "tilezero tmm6",
                "tilezero tmm7",
                options(nostack, nomem)
            );
            let mut i = 0;
            let mut w = 0;
            let mut o = 0;
            while i < iters {
                let p = buf.as_ptr().cast::<u8>().add(w * 4096);
                if wraps > 0 {
                    asm!(
                        "tileloadd tmm4, [{p} + {s}*1]",
                        "tileloadd tmm6, [{p} + {s}*1 + 1024]",
                        "tileloadd tmm5, [{p} + {s}*1 + 2048]",
                        "tileloadd tmm7, [{p} + {s}*1 + 3072]",
                        p = in(reg) p, s = in(reg) 64usize, options(nostack),
                    );
                    w += 1;
                    if w == wraps {
                        w = 0;
                    }
                }
                asm!(
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    options(nostack, nomem),
                );
                if store && i % 13 == 12 {
                    let d = out.as_mut_ptr().cast::<u8>().add(o * 4096);
                    asm!(
                        "tilestored [{d} + {s}*1], tmm0",
                        "tilestored [{d} + {s}*1 + 1024], tmm1",
                        "tilestored [{d} + {s}*1 + 2048], tmm2",
                        "tilestored [{d} + {s}*1 + 3072], tmm3",
                        d = in(reg) d, s = in(reg) 64usize, options(nostack),
                    );
                    o += 1;
                    if o == wraps.max(1) {
                        o = 0;
                    }
                }
                i += 1;
            }
            asm!("tilerelease", options(nostack, nomem));
        }
        t0.elapsed().as_secs_f64()
    }

    /// The bytes of A panels that step-by-step packing prepares at once (a quarter of L2).
    const A_STEP_BUDGET: usize = 512 * 1024;

    /// Row blocks whose output (blocks x n f32) stays in L2 next to one chunk of B (KC x n
    /// bf16), so that the C tiles reloaded and stored at every chunk of k hit L2; each group
    /// streams all of B once.
    fn group_blocks(plan: &Plan<'_>) -> usize {
        let b_chunk = 32 * plan.chunk_steps * plan.n.div_ceil(32) * 32 * 2;
        let c_band = 32 * plan.n.div_ceil(32) * 32 * 4;
        (L2_BUDGET.saturating_sub(b_chunk) / c_band).max(1)
    }

    fn worker(plan: &Plan<'_>, rows: std::ops::Range<usize>, cols: std::ops::Range<usize>) {
        if rows.is_empty() || cols.is_empty() {
            return;
        }
        let mut stage = Stage([0.0; 1024]);
        let cfg = TileConfig::all_16x64();
        // SAFETY: `available()` was checked by the caller (CPU support and the process's
        // permission); the config is 64 bytes, 64-byte aligned, palette 1.
        unsafe { asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly)) };
        // a = d^T with d row-major (the weight gradients d^T x): k runs down d's columns, so one
        // panel reads 64 bytes from each of 32 rows far apart. Packing the group's panels step
        // by step instead reads those rows across all the group's columns, a few lines each,
        // with the next step prefetched (BENCHMARKS.md, tuning constants: `STEPWISE_PACKING`:
        // 1.15-1.5x on those products).
        let by_steps = plan.a_pre.is_none()
            && plan.a.row_stride() == 1
            && plan.a.col_stride() != 1
            && super::STEPWISE_PACKING.load(Ordering::Relaxed);
        assert!(plan.a_sums.is_none() || plan.a_pre.is_none(), "a_sums needs the packing to read a");
        // Each row block is packed by one worker only when the partition is by rows (cols is
        // then all of them); with a partition by columns the first column part sums.
        let sums = plan.a_sums.as_ref().filter(|_| cols.start == 0).map(|p| p.get());
        let panel_len = 2 * plan.chunk_steps * TILE;
        // The group's panels packed at once stay within A_STEP_BUDGET (a narrow output would
        // otherwise make a group of hundreds of panels).
        let cap = |g: usize| if by_steps { g.min((A_STEP_BUDGET / (2 * panel_len)).max(1)) } else { g };
        let group = cap(group_blocks(plan)).min(rows.len());
        // Buffers sized for the largest group any claim of this product can have, not for this
        // claim: which thread wins which claim varies, and warm products must not allocate.
        let most = cap(group_blocks(plan)).min(plan.m.div_ceil(32));
        let mut a_pack = take(&A_PACK, if by_steps { most * panel_len } else { panel_len });
        let chunked = plan.steps > plan.chunk_steps;
        let width = cols.len() * 32;
        let mut scratch = take(&C_SCRATCH, if chunked { 2 * most * 32 * width } else { 0 });
        let scratch_ptr = scratch.as_mut_ptr().cast::<f32>();
        // Band mode: the group's rows go to this worker's band buffer (as pairs of u16).
        let mut band = take(&BAND, if plan.bands.is_some() { 2 * most * 32 * plan.n } else { 0 });
        let band_ptr = band.as_mut_ptr().cast::<f32>();
        let outer = plan;
        let mut local;
        let mut g0 = rows.start;
        while g0 < rows.end {
            let g1 = (g0 + group).min(rows.end);
            let plan = match outer.bands {
                Some(_) => {
                    local = Plan { c_ptr: OutPtr(band_ptr), c_rs: outer.n, c_cs: 1, c_row0: g0 * 32, ..*outer };
                    &local
                }
                None => outer,
            };
            let mut s0 = 0;
            while s0 < plan.steps {
                let ns = plan.chunk_steps.min(plan.steps - s0);
                let (first, last) = (s0 == 0, s0 + ns == plan.steps);
                if by_steps {
                    for s in 0..ns {
                        for mb in g0..g1 {
                            let panel = &mut a_pack[(mb - g0) * panel_len..][..2 * ns * TILE];
                            pack_a(plan.a, mb * 32, (s0 + s) * 32, 1, ns, &mut panel[s * TILE..], sums);
                        }
                    }
                }
                for mb in g0..g1 {
                    let panel = match plan.a_pre {
                        Some(pre) => &pre[(mb * 2 * plan.steps + 2 * s0) * TILE..][..2 * ns * TILE],
                        None if by_steps => &a_pack[(mb - g0) * panel_len..][..2 * ns * TILE],
                        None => {
                            pack_a(plan.a, mb * 32, s0 * 32, ns, ns, &mut a_pack[..2 * ns * TILE], sums);
                            &a_pack[..2 * ns * TILE]
                        }
                    };
                    for nb in cols.clone() {
                        // SAFETY: block (mb - g0, nb - cols.start) of the scratch, which holds
                        // group x cols.len() blocks of 32 x 32 f32 when chunked.
                        let part = chunked
                            .then(|| unsafe { scratch_ptr.add((mb - g0) * 32 * width + (nb - cols.start) * 32) });
                        block(plan, panel, mb, nb, s0, ns, (first, last), part, width * 4, &mut stage);
                    }
                }
                s0 += ns;
            }
            if let Some(f) = outer.bands {
                let (r0, r1) = (g0 * 32, (g1 * 32).min(outer.m));
                // SAFETY: the band buffer holds `most * 32 * n` f32 and the group's rows were
                // all written above (every column block, the last chunk of k).
                f(r0..r1, unsafe { std::slice::from_raw_parts(band_ptr, (r1 - r0) * outer.n) });
            }
            g0 = g1;
        }
        // SAFETY: tilerelease returns the tile state to its initial state (cheaper context
        // switches); no tile is used after it until the next ldtilecfg.
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
        give_back(&A_PACK, a_pack);
        give_back(&C_SCRATCH, scratch);
        give_back(&BAND, band);
    }

    #[repr(C, align(64))]
    struct Stage([f32; 1024]);

    /// One 32 x 32 output block over the k steps `s0..s0 + ns`. With several chunks of k the
    /// partial sums live in the thread's aligned scratch (`part`, `part_stride` bytes a row)
    /// between chunks; the output itself is read (when accumulating) only at the first chunk and
    /// written only at the last, each element once.
    #[inline(always)]
    fn block(
        plan: &Plan<'_>,
        a_pack: &[u16],
        mb: usize,
        nb: usize,
        s0: usize,
        ns: usize,
        (first, last): (bool, bool),
        part: Option<*mut f32>,
        part_stride: usize,
        stage: &mut Stage,
    ) {
        let (r0, c0) = (mb * 32, nb * 32);
        let full = r0 + 32 <= plan.m && c0 + 32 <= plan.n && plan.c_cs == 1;
        let a0 = a_pack.as_ptr();
        // SAFETY: the A panel holds 2 * ns tiles (checked slice above), the B buffer
        // n16 * steps tiles, and 2 * nb + 1 < n16, s0 + ns <= steps.
        let (a1, b0, b1) = unsafe {
            let per = plan.steps * TILE;
            (
                a0.add(ns * TILE),
                plan.b_pack.as_ptr().add(2 * nb * per + s0 * TILE),
                plan.b_pack.as_ptr().add((2 * nb + 1) * per + s0 * TILE),
            )
        };
        let rows = (plan.m - r0).min(32);
        let cols = (plan.n - c0).min(32);
        let stage_ptr = stage.0.as_mut_ptr();
        // SAFETY: the block lies inside c when `full` (unit column stride); the views were
        // checked against their slices, and this worker owns the block.
        let c_direct = unsafe { plan.c_ptr.0.add((r0 - plan.c_row0) * plan.c_rs + c0) };
        let bias = if first { plan.bias } else { None };
        let load = !first || plan.accumulate || bias.is_some();
        let (src, src_stride) = match (first, part) {
            (false, Some(p)) => (p as *const f32, part_stride),
            // Stride 0: every row of the C tiles loads the same 32 bias values.
            // SAFETY (of the add): c0 + 32 <= n = bias.len() when `full`.
            _ if full && bias.is_some() => (unsafe { bias.unwrap_or_default().as_ptr().add(c0) }, 0),
            _ if full => (c_direct as *const f32, plan.c_rs * 4),
            _ => {
                if let Some(bias) = bias {
                    for i in 0..rows {
                        stage.0[i * 32..i * 32 + cols].copy_from_slice(&bias[c0..c0 + cols]);
                    }
                } else if load {
                    for i in 0..rows {
                        for j in 0..cols {
                            // SAFETY: element (r0 + i, c0 + j), i < rows, j < cols, is inside c.
                            stage.0[i * 32 + j] =
                                unsafe { *plan.c_ptr.0.add((r0 - plan.c_row0 + i) * plan.c_rs + (c0 + j) * plan.c_cs) };
                        }
                    }
                }
                (stage_ptr as *const f32, 128)
            }
        };
        let (dst, dst_stride) = match (last, part) {
            (false, Some(p)) => (p, part_stride),
            _ if full => (c_direct, plan.c_rs * 4),
            _ => (stage_ptr, 128),
        };
        // SAFETY: source and destination are 32 x 32 f32 blocks with the strides given (c, the
        // scratch block or the staging block).
        unsafe { tile_loop(a0, a1, b0, b1, ns, src, src_stride, dst, dst_stride, load) };
        if dst == stage_ptr {
            for i in 0..rows {
                for j in 0..cols {
                    // SAFETY: as above.
                    unsafe {
                        *plan.c_ptr.0.add((r0 - plan.c_row0 + i) * plan.c_rs + (c0 + j) * plan.c_cs) =
                            stage.0[i * 32 + j]
                    };
                }
            }
        }
    }

    /// The 2 x 2-tile kernel: `dst` (32 x 32 f32, `dst_stride` bytes a row) = (`src`, likewise, if
    /// `load`, else 0) + A B, with A's two row tiles at `a0`, `a1` and B's two column tiles at `b0`, `b1`, each
    /// `steps` tiles of 1 KiB one after the other.
    ///
    /// # Safety
    /// The tile config of [`TileConfig::all_16x64`] is loaded on this thread; the pointers cover
    /// what is described above; `steps >= 1`.
    #[inline(always)]
    unsafe fn tile_loop(
        a0: *const u16,
        a1: *const u16,
        b0: *const u16,
        b1: *const u16,
        steps: usize,
        src: *const f32,
        src_stride: usize,
        dst: *mut f32,
        dst_stride: usize,
        load: bool,
    ) {
        // tmm0..3: the C tiles (00, 01, 10, 11); tmm4, tmm5: A; tmm6, tmm7: B. The tile registers
        // are not known to the compiler, which never uses them in this crate's code. B's tiles
        // load with the T1 hint (kept in L2, not L1): each B strip is read once per row block,
        // and in L1 it would evict the A panel, which every column block reads again (at k = 416
        // the two are 2 x 26 KB against a 48 KB L1; BENCHMARKS.md, tuning constants:
        // `B tiles with the T1 hint`).
        // SAFETY: as documented on the function.
        unsafe {
            let s16 = src.cast::<u8>().add(16 * src_stride);
            let d16 = dst.cast::<u8>().add(16 * dst_stride);
            asm!(
                "test {load:e}, {load:e}",
                "jz 3f",
                "tileloadd tmm0, [{s} + {ss}*1]",
                "tileloadd tmm1, [{s} + {ss}*1 + 64]",
                "tileloadd tmm2, [{s16} + {ss}*1]",
                "tileloadd tmm3, [{s16} + {ss}*1 + 64]",
                "jmp 4f",
                "3:",
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                "4:",
                "tileloadd tmm4, [{a0} + {s64}*1]",
                "tileloaddt1 tmm6, [{b0} + {s64}*1]",
                "tileloadd tmm5, [{a1} + {s64}*1]",
                "tileloaddt1 tmm7, [{b1} + {s64}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "add {a0}, 1024",
                "add {a1}, 1024",
                "add {b0}, 1024",
                "add {b1}, 1024",
                "dec {n}",
                "jnz 4b",
                "tilestored [{d} + {ds}*1], tmm0",
                "tilestored [{d} + {ds}*1 + 64], tmm1",
                "tilestored [{d16} + {ds}*1], tmm2",
                "tilestored [{d16} + {ds}*1 + 64], tmm3",
                load = in(reg) load as u32,
                s = in(reg) src,
                s16 = in(reg) s16,
                ss = in(reg) src_stride,
                d = in(reg) dst,
                d16 = in(reg) d16,
                ds = in(reg) dst_stride,
                s64 = in(reg) 64usize,
                a0 = inout(reg) a0 => _,
                a1 = inout(reg) a1 => _,
                b0 = inout(reg) b0 => _,
                b1 = inout(reg) b1 => _,
                n = inout(reg) steps => _,
                options(nostack),
            );
        }
    }

    /// Packs rows `r0..r0 + 32` of `a`, k from `k0` over `ns` steps, as two row tiles per step,
    /// the second row tile `ld` tiles after the first:
    /// `out[(rt * ld + s) * 512 + i * 32 + kk] = a[r0 + 16 rt + i][k0 + 32 s + kk]`, zero outside
    /// a. A whole panel is `ld = ns`; one step of a panel of `ld` steps is `ns = 1`.
    /// With `sums` (a pointer to a's m row sums; a with unit row stride), also adds the f32
    /// values of rows `r0..r0 + 32`, steps `k0 / 32..k0 / 32 + ns`, to their sums in k order.
    fn pack_a(a: ASrc<'_>, r0: usize, k0: usize, ns: usize, ld: usize, out: &mut [u16], sums: Option<*mut f32>) {
        assert!(ns <= ld && out.len() >= (ld + ns) * TILE);
        assert!(sums.is_none() || (a.row_stride() == 1 && a.col_stride() != 1), "row sums of a transposed a only");
        // SAFETY: AVX-512F/BW were detected in `available()`, which the caller checked; `out`
        // holds the tiles written (the last at (ld + ns - 1) * 512); `sums` holds a.rows()
        // values, and only the worker that packs these rows adds to them.
        match a {
            ASrc::F32(a) => unsafe { pack_a_avx512(a, r0, k0, ns, ld, out, sums) },
            ASrc::Bf16(a) => {
                assert!(sums.is_none(), "row sums of an f32 a only");
                // SAFETY: as above.
                unsafe { pack_a16_avx512(a, r0, k0, ns, ld, out) }
            }
        }
    }

    /// Packs the 16-column strips `js` of `b` (strip j: columns `16 j..16 j + 16`) over all
    /// `steps` steps of k in the pair layout, strip after strip: `out[((j - js.start) * steps +
    /// s) * 512 + r * 32 + 2 jj + p] = b[32 s + 2 r + p][16 j + jj]`, zero outside b.
    fn pack_b(b: MatRef<'_, f32>, js: std::ops::Range<usize>, steps: usize, out: &mut [u16]) {
        assert!(out.len() >= js.len() * steps * TILE);
        // SAFETY: as in `pack_a`.
        unsafe { pack_b_avx512(b, js, steps, out) }
    }

    /// [`pack_b`] for either source.
    fn pack_b_src(b: BSrc<'_>, js: std::ops::Range<usize>, steps: usize, out: &mut [u16]) {
        match b {
            BSrc::F32(b) => pack_b(b, js, steps, out),
            BSrc::Bf16(b) => {
                assert!(out.len() >= js.len() * steps * TILE && b.col_stride() == 1);
                // SAFETY: as in `pack_a`.
                unsafe { pack_b16_avx512(b, js, steps, out) }
            }
        }
    }

    use std::arch::x86_64::*;

    /// f32 lanes rounded to bf16 in their upper 16 bits (the lower 16 are garbage): round to
    /// nearest even, NaN quieted (truncating a NaN whose payload is only in the low bits would
    /// make it infinite). The same rule as [`crate::bf16::f32_to_bf16`].
    #[inline(always)]
    unsafe fn round_lanes(x: __m512i) -> __m512i {
        let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(x), _mm512_set1_epi32(1));
        let rounded = _mm512_add_epi32(x, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff)));
        let abs = _mm512_and_si512(x, _mm512_set1_epi32(0x7fff_ffff));
        let nan = _mm512_cmpgt_epu32_mask(abs, _mm512_set1_epi32(0x7f80_0000));
        _mm512_mask_or_epi32(rounded, nan, x, _mm512_set1_epi32(0x0040_0000))
    }

    /// `valid` (<= 16) f32 from `p`, the rest zero; nothing is read past them.
    #[inline(always)]
    unsafe fn load16(p: *const f32, valid: usize) -> __m512i {
        if valid >= 16 {
            _mm512_castps_si512(unsafe { _mm512_loadu_ps(p) })
        } else if valid == 0 {
            _mm512_setzero_si512()
        } else {
            _mm512_castps_si512(unsafe { _mm512_maskz_loadu_ps(((1u32 << valid) - 1) as u16, p) })
        }
    }

    /// Whether this process packs with `vcvtne2ps2bf16` ([`super::HW_CONVERSION`] and the CPU).
    fn hw_conversion() -> bool {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        super::HW_CONVERSION.load(Ordering::Relaxed) && *HAS.get_or_init(|| std::is_x86_feature_detected!("avx512bf16"))
    }

    /// `vcvtne2ps2bf16`: the 16 f32 of `lo` then the 16 of `hi` as 32 bf16 in order.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn convert_two(lo: __m512i, hi: __m512i) -> __m512i {
        let out: __m512i;
        // SAFETY: register-only; the caller checked AVX512-BF16 (`hw_conversion`). Intel syntax:
        // the destination's lower half comes from the last operand.
        unsafe {
            asm!("vcvtne2ps2bf16 {0}, {1}, {2}", lateout(zmm_reg) out, in(zmm_reg) hi, in(zmm_reg) lo,
                options(pure, nomem, nostack, preserves_flags))
        };
        out
    }

    /// 32 consecutive f32 (`valid` of them, zeros after) as 32 bf16 in order: one 64-byte row.
    #[inline(always)]
    unsafe fn row32(p: *const f32, valid: usize, hw: bool) -> __m512i {
        unsafe {
            if hw {
                let hi = if valid > 16 { load16(p.add(16), valid - 16) } else { _mm512_setzero_si512() };
                return convert_two(load16(p, valid.min(16)), hi);
            }
            let lo = round_lanes(load16(p, valid.min(16)));
            let hi = if valid > 16 { round_lanes(load16(p.add(16), valid - 16)) } else { _mm512_setzero_si512() };
            // The upper 16-bit halves of the 32 lanes, in order (word 2t + 1 of lo:hi).
            let idx = _mm512_set_epi16(
                63, 61, 59, 57, 55, 53, 51, 49, 47, 45, 43, 41, 39, 37, 35, 33, 31, 29, 27, 25, 23, 21, 19, 17, 15, 13,
                11, 9, 7, 5, 3, 1,
            );
            _mm512_permutex2var_epi16(lo, idx, hi)
        }
    }

    /// 16 pairs `(even[jj], odd[jj])` as bf16 pairs in 32-bit lanes: one row of a B tile.
    #[inline(always)]
    unsafe fn pairs16(even: __m512i, odd: __m512i, hw: bool) -> __m512i {
        unsafe {
            if hw {
                // Words 0..16 are even's, 16..32 odd's: interleave them.
                let idx = _mm512_set_epi16(
                    31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4, 19, 3,
                    18, 2, 17, 1, 16, 0,
                );
                return _mm512_permutexvar_epi16(idx, convert_two(even, odd));
            }
            let e = _mm512_srli_epi32::<16>(round_lanes(even));
            let o = _mm512_and_si512(round_lanes(odd), _mm512_set1_epi32(0xffff_0000u32 as i32));
            _mm512_or_si512(e, o)
        }
    }

    /// Asks for the cache line at `p` (a hint: never faults).
    #[inline(always)]
    unsafe fn prefetch_line(p: *const f32) {
        // SAFETY: a prefetch reads nothing architecturally; `p` is inside the operand.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(p.cast()) }
    }

    /// Transposes a 16 x 16 matrix of 32-bit lanes in place.
    #[inline(always)]
    unsafe fn transpose16(r: &mut [__m512i; 16]) {
        unsafe {
            let mut t = [_mm512_setzero_si512(); 16];
            for i in 0..8 {
                t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
                t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
            }
            for i in 0..4 {
                r[4 * i] = _mm512_unpacklo_epi64(t[4 * i], t[4 * i + 2]);
                r[4 * i + 1] = _mm512_unpackhi_epi64(t[4 * i], t[4 * i + 2]);
                r[4 * i + 2] = _mm512_unpacklo_epi64(t[4 * i + 1], t[4 * i + 3]);
                r[4 * i + 3] = _mm512_unpackhi_epi64(t[4 * i + 1], t[4 * i + 3]);
            }
            // Now r[4g + q] holds, for each 128-bit lane L (rows 4L..4L+3 of the source group
            // g), column 4L... : combine 128-bit lanes across the four groups.
            for q in 0..4 {
                let (a, b, c, d) = (r[q], r[4 + q], r[8 + q], r[12 + q]);
                let ab_lo = _mm512_shuffle_i32x4::<0x88>(a, b); // lanes a0 a2 b0 b2
                let ab_hi = _mm512_shuffle_i32x4::<0xdd>(a, b); // lanes a1 a3 b1 b3
                let cd_lo = _mm512_shuffle_i32x4::<0x88>(c, d);
                let cd_hi = _mm512_shuffle_i32x4::<0xdd>(c, d);
                t[q] = _mm512_shuffle_i32x4::<0x88>(ab_lo, cd_lo); // a0 b0 c0 d0
                t[8 + q] = _mm512_shuffle_i32x4::<0xdd>(ab_lo, cd_lo); // a2 b2 c2 d2
                t[4 + q] = _mm512_shuffle_i32x4::<0x88>(ab_hi, cd_hi); // a1 b1 c1 d1
                t[12 + q] = _mm512_shuffle_i32x4::<0xdd>(ab_hi, cd_hi); // a3 b3 c3 d3
            }
            *r = t;
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn pack_a_avx512(
        a: MatRef<'_, f32>,
        r0: usize,
        k0: usize,
        ns: usize,
        ld: usize,
        out: &mut [u16],
        sums: Option<*mut f32>,
    ) {
        let hw = hw_conversion();
        let (m, k, rs, cs, data) = (a.rows(), a.cols(), a.row_stride(), a.col_stride(), a.data());
        let dst = out.as_mut_ptr().cast::<__m512i>();
        // SAFETY (whole function): every load starts at an element inside `a` and reads at most
        // the elements that the row or column holds from there (masked loads read nothing past
        // `valid`); every store is one 64-byte row of the 2 * ns tiles of `out`.
        unsafe {
            if cs == 1 {
                // The same rows' values of the next panel (32 rows down) are prefetched while this
                // one is packed: a panel reads only a chunk of k (1 KB) of each row, too short a
                // stream for the hardware prefetchers to catch up.
                let prefetch = super::STEPWISE_PACKING.load(Ordering::Relaxed);
                for rt in 0..2 {
                    for i in 0..16 {
                        let r = r0 + 16 * rt + i;
                        for s in 0..ns {
                            let kx = k0 + 32 * s;
                            if prefetch && r + 32 < m && kx + 16 < k {
                                prefetch_line(data.as_ptr().add((r + 32) * rs + kx));
                                prefetch_line(data.as_ptr().add((r + 32) * rs + kx + 16));
                            }
                            let valid = if r < m { k.saturating_sub(kx).min(32) } else { 0 };
                            let v = if valid > 0 {
                                row32(data.as_ptr().add(r * rs + kx), valid, hw)
                            } else {
                                _mm512_setzero_si512()
                            };
                            _mm512_storeu_si512(dst.add((rt * ld + s) * 16 + i), v);
                        }
                    }
                }
            } else if rs == 1 {
                // a = d^T with d row-major: pair rows 2r, 2r + 1 of d as B-tile rows (k pairs over
                // 16 columns of a's rows), then transpose the 16 x 16 pairs into A-tile rows. The
                // rows are far apart (a page for wide d), which the hardware prefetchers do not
                // follow: the loads stalled on memory (85% of this loop's samples), so the rows of
                // the next step are prefetched.
                let prefetch = super::STEPWISE_PACKING.load(Ordering::Relaxed);
                for rt in 0..2 {
                    let c0 = r0 + 16 * rt;
                    let cols = m.saturating_sub(c0).min(16);
                    let lanes = if cols >= 16 { u16::MAX } else { ((1u32 << cols) - 1) as u16 };
                    let sum_ptr = sums.filter(|_| cols > 0).map(|p| p.add(c0));
                    let mut acc = match sum_ptr {
                        Some(p) => _mm512_maskz_loadu_ps(lanes, p),
                        None => _mm512_setzero_ps(),
                    };
                    for s in 0..ns {
                        let mut rows = [_mm512_setzero_si512(); 16];
                        if cols > 0 {
                            for (r, row) in rows.iter_mut().enumerate() {
                                let ke = k0 + 32 * s + 2 * r;
                                if prefetch && ke + 33 < k {
                                    prefetch_line(data.as_ptr().add((ke + 32) * cs + c0));
                                    prefetch_line(data.as_ptr().add((ke + 33) * cs + c0));
                                }
                                let even = if ke < k {
                                    load16(data.as_ptr().add(ke * cs + c0), cols)
                                } else {
                                    _mm512_setzero_si512()
                                };
                                let odd = if ke + 1 < k {
                                    load16(data.as_ptr().add((ke + 1) * cs + c0), cols)
                                } else {
                                    _mm512_setzero_si512()
                                };
                                if sum_ptr.is_some() {
                                    // Row by row, as `par::add_column_sums` adds them.
                                    if ke < k {
                                        acc = _mm512_add_ps(acc, _mm512_castsi512_ps(even));
                                    }
                                    if ke + 1 < k {
                                        acc = _mm512_add_ps(acc, _mm512_castsi512_ps(odd));
                                    }
                                }
                                *row = pairs16(even, odd, hw);
                            }
                            transpose16(&mut rows);
                        }
                        for (i, row) in rows.iter().enumerate() {
                            _mm512_storeu_si512(dst.add((rt * ld + s) * 16 + i), *row);
                        }
                    }
                    if let Some(p) = sum_ptr {
                        _mm512_mask_storeu_ps(p, lanes, acc);
                    }
                }
            } else {
                pack_a_strided(a, r0, k0, ns, ld, out, f32_to_bf16);
            }
        }
    }

    /// The packing of an A with neither stride 1 (no test or layer makes one; kept correct, not
    /// fast): element by element, `conv` giving each value's bf16 bits.
    fn pack_a_strided<E: Copy>(
        a: MatRef<'_, E>,
        r0: usize,
        k0: usize,
        ns: usize,
        ld: usize,
        out: &mut [u16],
        conv: impl Fn(E) -> u16,
    ) {
        let (m, k, rs, cs, data) = (a.rows(), a.cols(), a.row_stride(), a.col_stride(), a.data());
        for rt in 0..2 {
            for s in 0..ns {
                let tile = &mut out[(rt * ld + s) * TILE..][..TILE];
                for i in 0..16 {
                    let r = r0 + 16 * rt + i;
                    for kk in 0..32 {
                        let kx = k0 + 32 * s + kk;
                        tile[i * 32 + kk] = if r < m && kx < k { conv(data[r * rs + kx * cs]) } else { 0 };
                    }
                }
            }
        }
    }

    /// See [`super::store_bf16`]; `src` and `dst` have the same length.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn store_bf16_avx512(src: &[f32], dst: &mut [u16]) {
        let hw = hw_conversion();
        let n = src.len().min(dst.len());
        let mut i = 0;
        // SAFETY: row32 reads `valid` values from i (inside src); the masked store writes as many.
        unsafe {
            while i < n {
                let valid = (n - i).min(32);
                let v = row32(src.as_ptr().add(i), valid, hw);
                let mask = if valid >= 32 { u32::MAX } else { (1u32 << valid) - 1 };
                _mm512_mask_storeu_epi16(dst.as_mut_ptr().add(i).cast(), mask, v);
                i += 32;
            }
        }
    }

    /// [`pack_a_avx512`] for bf16 bits: the same tiles, without the conversion (row-major `a`:
    /// 64-byte rows copied; `a = d^T` with `d` row-major: rows 2r, 2r + 1 of `d` paired into
    /// 32-bit lanes, then the 16 x 16 transpose).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn pack_a16_avx512(a: MatRef<'_, u16>, r0: usize, k0: usize, ns: usize, ld: usize, out: &mut [u16]) {
        let (m, k, rs, cs, data) = (a.rows(), a.cols(), a.row_stride(), a.col_stride(), a.data());
        let dst = out.as_mut_ptr().cast::<__m512i>();
        let mask = |valid: usize| if valid >= 32 { u32::MAX } else { (1u32 << valid) - 1 };
        // SAFETY (whole function): as in `pack_a_avx512`: loads start inside `a` and are masked to
        // the elements the row or column holds; stores are 64-byte rows of `out`'s 2 * ns tiles.
        unsafe {
            if cs == 1 {
                for rt in 0..2 {
                    for i in 0..16 {
                        let r = r0 + 16 * rt + i;
                        for s in 0..ns {
                            let kx = k0 + 32 * s;
                            if r + 32 < m && kx < k {
                                _mm_prefetch::<_MM_HINT_T0>(data.as_ptr().add((r + 32) * rs + kx).cast());
                            }
                            let valid = if r < m { k.saturating_sub(kx).min(32) } else { 0 };
                            let v = if valid > 0 {
                                _mm512_maskz_loadu_epi16(mask(valid), data.as_ptr().add(r * rs + kx).cast())
                            } else {
                                _mm512_setzero_si512()
                            };
                            _mm512_storeu_si512(dst.add((rt * ld + s) * 16 + i), v);
                        }
                    }
                }
            } else if rs == 1 {
                for rt in 0..2 {
                    let c0 = r0 + 16 * rt;
                    let cols = m.saturating_sub(c0).min(16);
                    let lanes = if cols >= 16 { u16::MAX } else { ((1u32 << cols) - 1) as u16 };
                    for s in 0..ns {
                        let mut rows = [_mm512_setzero_si512(); 16];
                        if cols > 0 {
                            for (r, row) in rows.iter_mut().enumerate() {
                                let ke = k0 + 32 * s + 2 * r;
                                if ke + 33 < k {
                                    _mm_prefetch::<_MM_HINT_T0>(data.as_ptr().add((ke + 32) * cs + c0).cast());
                                    _mm_prefetch::<_MM_HINT_T0>(data.as_ptr().add((ke + 33) * cs + c0).cast());
                                }
                                let load = |kr: usize| {
                                    if kr < k {
                                        _mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(
                                            lanes,
                                            data.as_ptr().add(kr * cs + c0).cast(),
                                        ))
                                    } else {
                                        _mm512_setzero_si512()
                                    }
                                };
                                *row = _mm512_or_si512(load(ke), _mm512_slli_epi32::<16>(load(ke + 1)));
                            }
                            transpose16(&mut rows);
                        }
                        for (i, row) in rows.iter().enumerate() {
                            _mm512_storeu_si512(dst.add((rt * ld + s) * 16 + i), *row);
                        }
                    }
                }
            } else {
                pack_a_strided(a, r0, k0, ns, ld, out, |h| h);
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn pack_b_avx512(b: MatRef<'_, f32>, js: std::ops::Range<usize>, steps: usize, out: &mut [u16]) {
        let hw = hw_conversion();
        let (k, n, rs, data) = (b.rows(), b.cols(), b.row_stride(), b.data());
        if b.col_stride() != 1 || !super::STEPWISE_PACKING.load(Ordering::Relaxed) {
            for (i, j) in js.enumerate() {
                // SAFETY: strip i of `out` (the caller's bound covers js.len() strips).
                unsafe { pack_b_strip_avx512(b, j, steps, &mut out[i * steps * TILE..][..steps * TILE]) };
            }
            return;
        }
        // Row-major b (x in the weight gradients d^T x, whose k is the batch): the steps of k
        // outermost, so that the 32 rows of a step are read across all the strips while they are
        // in cache, instead of 64 bytes of every row per strip (a page apart for wide rows).
        let dst = out.as_mut_ptr().cast::<__m512i>();
        // SAFETY: as in `pack_a_avx512`; tile (i, s) is lines (i * steps + s) * 16.. of `out`.
        unsafe {
            for s in 0..steps {
                for (i, j) in js.clone().enumerate() {
                    let n0 = 16 * j;
                    let cols = n.saturating_sub(n0).min(16);
                    for r in 0..16 {
                        let ke = 32 * s + 2 * r;
                        if ke + 33 < k && cols > 0 {
                            prefetch_line(data.as_ptr().add((ke + 32) * rs + n0));
                            prefetch_line(data.as_ptr().add((ke + 33) * rs + n0));
                        }
                        let row = |kx: usize| {
                            if kx < k && cols > 0 {
                                load16(data.as_ptr().add(kx * rs + n0), cols)
                            } else {
                                _mm512_setzero_si512()
                            }
                        };
                        _mm512_storeu_si512(dst.add((i * steps + s) * 16 + r), pairs16(row(ke), row(ke + 1), hw));
                    }
                }
            }
        }
    }

    /// [`pack_b_avx512`]'s layout from row-major bf16 bits: rows 2r and 2r + 1 of a step paired
    /// into 32-bit lanes, the steps outermost (as for row-major f32 b).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn pack_b16_avx512(b: MatRef<'_, u16>, js: std::ops::Range<usize>, steps: usize, out: &mut [u16]) {
        let (k, n, rs, data) = (b.rows(), b.cols(), b.row_stride(), b.data());
        let dst = out.as_mut_ptr().cast::<__m512i>();
        // SAFETY (whole function): every load starts at an element inside `b` and reads at most
        // the `cols` elements its row holds from there (masked); every store is one 64-byte row
        // of the js.len() * steps tiles of `out`.
        unsafe {
            for s in 0..steps {
                for (i, j) in js.clone().enumerate() {
                    let n0 = 16 * j;
                    let cols = n.saturating_sub(n0).min(16);
                    let mask = if cols == 0 { 0 } else { (u32::MAX >> (32 - cols)) as u16 };
                    for r in 0..16 {
                        let ke = 32 * s + 2 * r;
                        if ke + 33 < k && cols > 0 {
                            _mm_prefetch::<_MM_HINT_T0>(data.as_ptr().add((ke + 32) * rs + n0).cast());
                            _mm_prefetch::<_MM_HINT_T0>(data.as_ptr().add((ke + 33) * rs + n0).cast());
                        }
                        let row = |kx: usize| {
                            if kx < k && cols > 0 {
                                _mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(
                                    mask,
                                    data.as_ptr().add(kx * rs + n0).cast(),
                                ))
                            } else {
                                _mm512_setzero_si512()
                            }
                        };
                        let pair = _mm512_or_si512(row(ke), _mm512_slli_epi32::<16>(row(ke + 1)));
                        _mm512_storeu_si512(dst.add((i * steps + s) * 16 + r), pair);
                    }
                }
            }
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn pack_b_strip_avx512(b: MatRef<'_, f32>, j: usize, steps: usize, out: &mut [u16]) {
        let hw = hw_conversion();
        let (k, n, rs, cs, data) = (b.rows(), b.cols(), b.row_stride(), b.col_stride(), b.data());
        let n0 = 16 * j;
        let cols = n.saturating_sub(n0).min(16);
        let dst = out.as_mut_ptr().cast::<__m512i>();
        // SAFETY (whole function): as in `pack_a_avx512`; `out` holds `steps` tiles.
        unsafe {
            if cols == 0 {
                for t in 0..steps * 16 {
                    _mm512_storeu_si512(dst.add(t), _mm512_setzero_si512());
                }
            } else if cs == 1 {
                // Row-major b: rows 2r and 2r + 1 interleaved, 16 columns at a time.
                for s in 0..steps {
                    for r in 0..16 {
                        let ke = 32 * s + 2 * r;
                        let even =
                            if ke < k { load16(data.as_ptr().add(ke * rs + n0), cols) } else { _mm512_setzero_si512() };
                        let odd = if ke + 1 < k {
                            load16(data.as_ptr().add((ke + 1) * rs + n0), cols)
                        } else {
                            _mm512_setzero_si512()
                        };
                        _mm512_storeu_si512(dst.add(s * 16 + r), pairs16(even, odd, hw));
                    }
                }
            } else if rs == 1 {
                // b = w^T with w row-major (x W^T): 32 consecutive k of a row of w are 16 pairs,
                // one column of the tile; transpose 16 of them into tile rows.
                for s in 0..steps {
                    let kx = 32 * s;
                    let valid = k.saturating_sub(kx).min(32);
                    let mut rows = [_mm512_setzero_si512(); 16];
                    for (jj, row) in rows.iter_mut().enumerate().take(cols) {
                        *row = row32(data.as_ptr().add((n0 + jj) * cs + kx), valid, hw);
                    }
                    transpose16(&mut rows);
                    for (r, row) in rows.iter().enumerate() {
                        _mm512_storeu_si512(dst.add(s * 16 + r), *row);
                    }
                }
            } else {
                for s in 0..steps {
                    let tile = &mut out[s * TILE..][..TILE];
                    for r in 0..16 {
                        for p in 0..2 {
                            let kx = 32 * s + 2 * r + p;
                            for jj in 0..16 {
                                let nx = n0 + jj;
                                tile[r * 32 + 2 * jj + p] =
                                    if kx < k && nx < n { f32_to_bf16(data[kx * rs + nx * cs]) } else { 0 };
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    pub(super) fn detect_and_request() -> Result<(), &'static str> {
        Err("AMX needs an x86_64 CPU")
    }
}

/// Never reached off x86_64 ([`available`] says no there); keeps the dispatch code target-free.
#[cfg(not(target_arch = "x86_64"))]
pub(crate) fn tile_product(p: TileProduct<'_>) {
    unreachable!("the AMX kernel exists only on x86_64 ({} threads asked)", p.threads)
}
