//! bf16 products with f32 accumulation on Intel AMX tiles (issue 6), behind [`crate::kernel`].
//!
//! `c (+)= a * b` with `a`, `b` rounded to bf16 (round to nearest even) while they are packed, and
//! every product accumulated in f32 by `tdpbf16ps`. The packed layouts are the ones the instruction
//! reads: an A tile is 16 rows of 32 consecutive k (64 bytes a row), a B tile is 16 rows of k
//! pairs, each row holding `(b[2r][j], b[2r + 1][j])` for 16 columns j. Shapes are padded with zeros
//! to multiples of 32 in the packed buffers, so the tile loop never sees an edge; partial output
//! blocks (and outputs whose columns are not contiguous) go through a 32 x 32 staging block.
//!
//! Blocking for this CPU (48 KiB L1d, 2 MiB L2 per core): the inner dimension is cut into equal
//! chunks of at most [`KC`] so that one 32-row A panel of a chunk (32 x 512 bf16 = 32 KiB) stays in
//! L1 while the chunk's B (512 x n bf16, 1.2 MiB for n = 1200) streams from L2; each output block is
//! 2 x 2 tiles (32 x 32 f32), which with two A and two B tiles uses all eight tile registers.
//!
//! Determinism: the chunks of k depend only on k, and every output element is accumulated over
//! them in the same order whichever thread owns its block, so results do not depend on the thread
//! count or the partition (tests/bf16.rs checks 1 against 2 threads bit for bit).
//!
//! Linux hands out the tile state per process only on request (`arch_prctl(ARCH_REQ_XCOMP_PERM)`),
//! which [`available`] makes once, after checking CPUID and XCR0; where any of it fails the kernel
//! layer falls back to f32 and says so once on stderr.

use std::fmt;
use std::str::FromStr;

/// The operand precision of the products. Master weights, gradients and optimiser state stay f32
/// either way; `Bf16` only rounds the two operands of each (large enough) product to bf16.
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

/// f32 to bf16 bits, rounding to nearest even; NaN stays NaN (quieted, sign kept), infinities
/// stay infinite and finite values beyond bf16's range round to infinity as IEEE rounding says.
/// Subnormals are rounded like any other value here; the tile multiply then treats subnormal bf16
/// inputs as zero (Intel SDM on TDPBF16PS), a range (below 1.2e-38) no network value comes near.
#[inline(always)]
pub fn f32_to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if b & 0x7fff_ffff > 0x7f80_0000 {
        // Truncating a NaN could clear every mantissa bit left and make it an infinity.
        ((b >> 16) | 0x0040) as u16
    } else {
        // No overflow: the largest non-NaN pattern, 0xff80_0000, plus 0x8000 fits in 32 bits.
        ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
    }
}

/// The f32 a bf16 stands for (exact).
#[inline(always)]
pub fn bf16_to_f32(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// `x` rounded to the nearest bf16, as an f32.
#[inline(always)]
pub fn round_to_bf16(x: f32) -> f32 {
    bf16_to_f32(f32_to_bf16(x))
}

/// Inner-dimension chunk (a multiple of 32): see the module notes on blocking.
pub const KC: usize = 512;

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
pub(crate) use imp::matmul;

#[cfg(target_arch = "x86_64")]
mod imp {
    use std::arch::asm;
    use std::cell::Cell;

    use rayon::prelude::*;

    use super::{f32_to_bf16, KC};
    use crate::kernel::{MatMut, MatRef};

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

    thread_local! {
        // Taken out for the duration of a call (not borrowed), so that a product started by a
        // rayon job that this thread picks up while waiting gets a fresh buffer instead of a
        // RefCell panic; in the steady state nothing allocates.
        static B_PACK: Cell<Vec<u16>> = const { Cell::new(Vec::new()) };
        static A_PACK: Cell<Vec<u16>> = const { Cell::new(Vec::new()) };
    }

    fn take(key: &'static std::thread::LocalKey<Cell<Vec<u16>>>, len: usize) -> Vec<u16> {
        let mut v = key.with(|c| c.take());
        if v.len() < len {
            v.resize(len, 0);
        }
        v
    }

    fn give_back(key: &'static std::thread::LocalKey<Cell<Vec<u16>>>, v: Vec<u16>) {
        key.with(|c| {
            let other = c.take();
            c.set(if other.len() > v.len() { other } else { v });
        });
    }

    /// The geometry of one product, shared by the workers.
    struct Plan<'a> {
        a: MatRef<'a, f32>,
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
    }

    /// `c (+)= a * b` on AMX; the caller checked shapes, [`super::available`] and that nothing is
    /// empty. `threads` is the thread count the kernel layer chose for this shape.
    pub(crate) fn matmul(
        mut c: MatMut<'_, f32>,
        a: MatRef<'_, f32>,
        b: MatRef<'_, f32>,
        accumulate: bool,
        threads: usize,
    ) {
        let (m, n, k) = (c.rows(), c.cols(), a.cols());
        let steps = k.div_ceil(32);
        let chunks = steps.div_ceil(KC / 32);
        let chunk_steps = steps.div_ceil(chunks);
        let n16 = n.div_ceil(32) * 2;
        let m32 = m.div_ceil(32);
        let n32 = n16 / 2;

        let mut b_pack = take(&B_PACK, n16 * steps * TILE);
        {
            let per_block = steps * TILE;
            let buf = &mut b_pack[..n16 * per_block];
            if threads > 1 && n16 >= 2 {
                let per_task = n16.div_ceil(threads);
                buf.par_chunks_mut(per_task * per_block).enumerate().for_each(|(t, out)| {
                    for (i, block) in out.chunks_mut(per_block).enumerate() {
                        pack_b(b, t * per_task + i, steps, block);
                    }
                });
            } else {
                for (j, block) in buf.chunks_mut(per_block).enumerate() {
                    pack_b(b, j, steps, block);
                }
            }
        }

        let (c_rs, c_cs) = (c.row_stride(), c.col_stride());
        let plan = Plan {
            a,
            c_ptr: OutPtr(c.as_mut_ptr()),
            c_rs,
            c_cs,
            m,
            n,
            steps,
            chunk_steps,
            accumulate,
            b_pack: &b_pack,
        };
        // A fixed partition of the 32 x 32 blocks: by rows where there are enough of them (each
        // worker then packs only its own A panels), else by columns.
        if threads <= 1 || m32 * n32 < 2 {
            worker(&plan, 0..m32, 0..n32);
        } else if m32 >= 2 * threads || m32 >= n32 {
            let t = threads.min(m32);
            (0..t).into_par_iter().for_each(|i| worker(&plan, i * m32 / t..(i + 1) * m32 / t, 0..n32));
        } else {
            let t = threads.min(n32);
            (0..t).into_par_iter().for_each(|i| worker(&plan, 0..m32, i * n32 / t..(i + 1) * n32 / t));
        }
        give_back(&B_PACK, b_pack);
    }

    fn worker(plan: &Plan<'_>, rows: std::ops::Range<usize>, cols: std::ops::Range<usize>) {
        if rows.is_empty() || cols.is_empty() {
            return;
        }
        let mut a_pack = take(&A_PACK, 2 * plan.chunk_steps * TILE);
        let mut stage = Stage([0.0; 1024]);
        let cfg = TileConfig::all_16x64();
        // SAFETY: `available()` was checked by the caller (CPU support and the process's
        // permission); the config is 64 bytes, 64-byte aligned, palette 1.
        unsafe { asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly)) };
        let mut s0 = 0;
        while s0 < plan.steps {
            let ns = plan.chunk_steps.min(plan.steps - s0);
            let load = s0 > 0 || plan.accumulate;
            for mb in rows.clone() {
                pack_a(plan.a, mb * 32, s0 * 32, ns, &mut a_pack[..2 * ns * TILE]);
                for nb in cols.clone() {
                    block(plan, &a_pack, mb, nb, s0, ns, load, &mut stage);
                }
            }
            s0 += ns;
        }
        // SAFETY: tilerelease returns the tile state to its initial state (cheaper context
        // switches); no tile is used after it until the next ldtilecfg.
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
        give_back(&A_PACK, a_pack);
    }

    #[repr(C, align(64))]
    struct Stage([f32; 1024]);

    /// One 32 x 32 output block over the k steps `s0..s0 + ns`.
    #[inline(always)]
    fn block(
        plan: &Plan<'_>,
        a_pack: &[u16],
        mb: usize,
        nb: usize,
        s0: usize,
        ns: usize,
        load: bool,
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
        if full {
            // SAFETY: the block lies inside c (full block, unit column stride), the views were
            // checked against their slices, and this worker owns the block.
            unsafe {
                let c = plan.c_ptr.0.add(r0 * plan.c_rs + c0);
                tile_loop(a0, a1, b0, b1, ns, c, plan.c_rs * 4, load);
            }
            return;
        }
        let rows = (plan.m - r0).min(32);
        let cols = (plan.n - c0).min(32);
        // SAFETY (both loops): element (r0 + i, c0 + j) with i < rows, j < cols lies inside c.
        if load {
            for i in 0..rows {
                for j in 0..cols {
                    stage.0[i * 32 + j] = unsafe { *plan.c_ptr.0.add((r0 + i) * plan.c_rs + (c0 + j) * plan.c_cs) };
                }
            }
        }
        // SAFETY: the staging block is 32 x 32 f32 with a 128-byte row stride.
        unsafe { tile_loop(a0, a1, b0, b1, ns, stage.0.as_mut_ptr(), 128, load) };
        for i in 0..rows {
            for j in 0..cols {
                unsafe { *plan.c_ptr.0.add((r0 + i) * plan.c_rs + (c0 + j) * plan.c_cs) = stage.0[i * 32 + j] };
            }
        }
    }

    /// The 2 x 2-tile kernel: C (32 x 32 f32 at `c`, `c_stride` bytes a row) = (C if `load`, else
    /// 0) + A B, with A's two row tiles at `a0`, `a1` and B's two column tiles at `b0`, `b1`, each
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
        c: *mut f32,
        c_stride: usize,
        load: bool,
    ) {
        // tmm0..3: the C tiles (00, 01, 10, 11); tmm4, tmm5: A; tmm6, tmm7: B. The tile registers
        // are not known to the compiler, which never uses them in this crate's code.
        // SAFETY: as documented on the function.
        unsafe {
            let c16 = c.cast::<u8>().add(16 * c_stride);
            asm!(
                "test {load:e}, {load:e}",
                "jz 3f",
                "tileloadd tmm0, [{c} + {cs}*1]",
                "tileloadd tmm1, [{c} + {cs}*1 + 64]",
                "tileloadd tmm2, [{c16} + {cs}*1]",
                "tileloadd tmm3, [{c16} + {cs}*1 + 64]",
                "jmp 4f",
                "3:",
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                "4:",
                "tileloadd tmm4, [{a0} + {s64}*1]",
                "tileloadd tmm6, [{b0} + {s64}*1]",
                "tileloadd tmm5, [{a1} + {s64}*1]",
                "tileloadd tmm7, [{b1} + {s64}*1]",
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
                "tilestored [{c} + {cs}*1], tmm0",
                "tilestored [{c} + {cs}*1 + 64], tmm1",
                "tilestored [{c16} + {cs}*1], tmm2",
                "tilestored [{c16} + {cs}*1 + 64], tmm3",
                load = in(reg) load as u32,
                c = in(reg) c,
                c16 = in(reg) c16,
                cs = in(reg) c_stride,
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

    /// Packs rows `r0..r0 + 32` of `a`, k from `k0` over `ns` steps, as two row tiles per step:
    /// `out[(rt * ns + s) * 512 + i * 32 + kk] = a[r0 + 16 rt + i][k0 + 32 s + kk]`, zero outside a.
    fn pack_a(a: MatRef<'_, f32>, r0: usize, k0: usize, ns: usize, out: &mut [u16]) {
        // SAFETY: AVX-512F/BW were detected in `available()`, which the caller checked.
        unsafe { pack_a_avx512(a, r0, k0, ns, out) }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn pack_a_avx512(a: MatRef<'_, f32>, r0: usize, k0: usize, ns: usize, out: &mut [u16]) {
        let (m, k, rs, cs, data) = (a.rows(), a.cols(), a.row_stride(), a.col_stride(), a.data());
        assert!(out.len() >= 2 * ns * TILE);
        // Steps whose 32 k lie inside a; the rest (the padded tail of k) take the checked path.
        let full = if r0 + 32 <= m { ns.min(k.saturating_sub(k0) / 32) } else { 0 };
        if full > 0 && cs == 1 {
            for rt in 0..2 {
                for i in 0..16 {
                    let row = &data[(r0 + 16 * rt + i) * rs + k0..][..32 * full];
                    for s in 0..full {
                        let dst = &mut out[(rt * ns + s) * TILE + i * 32..][..32];
                        for (d, &x) in dst.iter_mut().zip(&row[32 * s..32 * s + 32]) {
                            *d = f32_to_bf16(x);
                        }
                    }
                }
            }
        } else if full > 0 && rs == 1 {
            // a = d^T with d row-major: k runs along d's rows; read 16 consecutive rows of a per
            // k (one 64-byte line of d) and scatter them into the tile's column kk.
            for s in 0..full {
                for kk in 0..32 {
                    let line = (k0 + 32 * s + kk) * cs + r0;
                    for rt in 0..2 {
                        let src = &data[line + 16 * rt..][..16];
                        let dst = &mut out[(rt * ns + s) * TILE + kk..];
                        for (i, &x) in src.iter().enumerate() {
                            dst[i * 32] = f32_to_bf16(x);
                        }
                    }
                }
            }
        }
        let from = if cs == 1 || rs == 1 { full } else { 0 };
        for rt in 0..2 {
            for s in from..ns {
                let dst = &mut out[(rt * ns + s) * TILE..][..TILE];
                for i in 0..16 {
                    let r = r0 + 16 * rt + i;
                    for kk in 0..32 {
                        let kx = k0 + 32 * s + kk;
                        dst[i * 32 + kk] = if r < m && kx < k { f32_to_bf16(data[r * rs + kx * cs]) } else { 0 };
                    }
                }
            }
        }
    }

    /// Packs the 16 columns `16 j..16 j + 16` of `b` over all `steps` steps of k in the pair
    /// layout: `out[s * 512 + r * 32 + 2 jj + p] = b[32 s + 2 r + p][16 j + jj]`, zero outside b.
    fn pack_b(b: MatRef<'_, f32>, j: usize, steps: usize, out: &mut [u16]) {
        // SAFETY: AVX-512F/BW were detected in `available()`, which the caller checked.
        unsafe { pack_b_avx512(b, j, steps, out) }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn pack_b_avx512(b: MatRef<'_, f32>, j: usize, steps: usize, out: &mut [u16]) {
        let (k, n, rs, cs, data) = (b.rows(), b.cols(), b.row_stride(), b.col_stride(), b.data());
        let n0 = 16 * j;
        assert!(out.len() >= steps * TILE);
        let full_k = k / 32;
        if n0 + 16 <= n && cs == 1 {
            // Row-major b: interleave pairs of rows, 16 columns at a time.
            for s in 0..full_k {
                for r in 0..16 {
                    let even = &data[(32 * s + 2 * r) * rs + n0..][..16];
                    let odd = &data[(32 * s + 2 * r + 1) * rs + n0..][..16];
                    let dst = &mut out[s * TILE + r * 32..][..32];
                    for jj in 0..16 {
                        dst[2 * jj] = f32_to_bf16(even[jj]);
                        dst[2 * jj + 1] = f32_to_bf16(odd[jj]);
                    }
                }
            }
            pack_b_generic(b, n0, full_k, steps, out);
        } else if n0 + 16 <= n && rs == 1 {
            // b = w^T with w row-major (x W^T): the pairs along k are already adjacent in w.
            for jj in 0..16 {
                let col = &data[(n0 + jj) * cs..][..32 * full_k];
                for s in 0..full_k {
                    let dst = &mut out[s * TILE + 2 * jj..];
                    for r in 0..16 {
                        dst[r * 32] = f32_to_bf16(col[32 * s + 2 * r]);
                        dst[r * 32 + 1] = f32_to_bf16(col[32 * s + 2 * r + 1]);
                    }
                }
            }
            pack_b_generic(b, n0, full_k, steps, out);
        } else {
            pack_b_generic(b, n0, 0, steps, out);
        }
    }

    /// The bounds-checked path of [`pack_b_avx512`] for steps `from..steps`.
    #[inline(always)]
    fn pack_b_generic(b: MatRef<'_, f32>, n0: usize, from: usize, steps: usize, out: &mut [u16]) {
        let (k, n, rs, cs, data) = (b.rows(), b.cols(), b.row_stride(), b.col_stride(), b.data());
        for s in from..steps {
            let dst = &mut out[s * TILE..][..TILE];
            for r in 0..16 {
                for p in 0..2 {
                    let kx = 32 * s + 2 * r + p;
                    for jj in 0..16 {
                        let nx = n0 + jj;
                        dst[r * 32 + 2 * jj + p] =
                            if kx < k && nx < n { f32_to_bf16(data[kx * rs + nx * cs]) } else { 0 };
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
pub(crate) fn matmul(
    _c: crate::kernel::MatMut<'_, f32>,
    _a: crate::kernel::MatRef<'_, f32>,
    _b: crate::kernel::MatRef<'_, f32>,
    _accumulate: bool,
    _threads: usize,
) {
    unreachable!("the AMX kernel exists only on x86_64")
}
