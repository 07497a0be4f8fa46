//! The bf16 AMX product (issue 6): conversion, products against f64 over odd shapes and layouts,
//! determinism across thread counts, the steady state without allocations, the fallback, and the
//! PyTorch fixtures run in bf16 against their f32 values.
//!
//! On a machine whose /proc/cpuinfo lists amx_bf16 and amx_tile (or with `GAC_EXPECT_AMX=1`) the
//! tests also assert that AMX really ran, so a silent fallback to f32 cannot pass there.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use gac_nn::gradcheck::test_values;
use gac_nn::io::TensorFile;
use gac_nn::kernel::{self, bf16_to_f32, f32_to_bf16, round_to_bf16, MatMut, MatRef, Precision};
use gac_nn::param::Module;
use gac_nn::{Gru, Mode};
use rand::SeedableRng;

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Per thread, since the other tests of this binary allocate concurrently.
    static LOCAL_ALLOCATIONS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

fn count() {
    ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
    let _ = LOCAL_ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Whether this machine must run the AMX path (not the fallback).
fn expect_amx() -> bool {
    static EXPECT: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *EXPECT.get_or_init(expect_amx_uncached)
}

fn expect_amx_uncached() -> bool {
    if std::env::var("GAC_NO_AMX").is_ok_and(|v| !v.is_empty() && v != "0") {
        return false;
    }
    match std::env::var("GAC_EXPECT_AMX").as_deref() {
        Ok("1") => return true,
        Ok("0") => return false,
        _ => {}
    }
    let flags = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let flags = flags.lines().find(|l| l.starts_with("flags")).unwrap_or("");
    flags.split_whitespace().any(|f| f == "amx_bf16") && flags.split_whitespace().any(|f| f == "amx_tile")
}

/// `f` under the emulated tile kernel when `on` (see `kernel::with_emulated_amx`).
fn emulated<R>(on: bool, f: impl FnOnce() -> R) -> R {
    if on {
        kernel::with_emulated_amx(f)
    } else {
        f()
    }
}

/// `matmul_bf16`, asserting AMX ran where it must.
#[track_caller]
fn bf16_product(c: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>, accumulate: bool) {
    let amx = kernel::matmul_bf16(c, a, b, accumulate);
    if expect_amx() {
        assert!(amx, "this machine has AMX but the bf16 product fell back to f32: {:?}", gac_nn::kernel::amx::status());
    }
}

fn values(n: usize, seed: u64) -> Vec<f32> {
    test_values(n, seed, -1.0, 1.0).into_iter().map(|v| v as f32).collect()
}

/// The reference rounding, written differently from the kernel's: the two bf16 neighbours of x
/// (truncation and the next one away from zero), the nearer one in f64, ties to the even one.
fn reference_bf16(x: f32) -> u16 {
    if x.is_nan() {
        return u16::MAX; // only is_nan() of the result is checked
    }
    let lo = (x.to_bits() >> 16) as u16;
    let hi = lo.wrapping_add(1);
    let (dl, dh) = ((x as f64 - bf16_to_f32(lo) as f64).abs(), (bf16_to_f32(hi) as f64 - x as f64).abs());
    if bf16_to_f32(lo).is_infinite() {
        return lo;
    }
    // Past the largest finite bf16 the upper neighbour is infinity: IEEE rounds to it when x is
    // at least halfway to 2^128, the value the next exponent would have.
    let dh = if bf16_to_f32(hi).is_infinite() { (2f64.powi(128) - (x as f64).abs()).abs() } else { dh };
    match dl.partial_cmp(&dh).unwrap() {
        std::cmp::Ordering::Less => lo,
        std::cmp::Ordering::Greater => hi,
        std::cmp::Ordering::Equal => {
            if lo & 1 == 0 {
                lo
            } else {
                hi
            }
        }
    }
}

#[test]
fn conversion_rounds_to_nearest_even_and_keeps_nan() {
    let cases: &[(f32, u16)] = &[
        (1.0, 0x3f80),
        (1.0 + 2f32.powi(-8), 0x3f80),                     // halfway, 0x3f80 is even: down
        (1.0 + 3.0 * 2f32.powi(-8), 0x3f82),               // halfway, 0x3f81 is odd: up
        (1.0 + 2f32.powi(-8) + 2f32.powi(-20), 0x3f81),    // just above halfway: up (truncation: 0x3f80)
        (-(1.0 + 2f32.powi(-8) + 2f32.powi(-20)), 0xbf81), // the same, negative
        (1.0 + 2f32.powi(-8) - 2f32.powi(-20), 0x3f80),    // just below halfway: down
        (f32::INFINITY, 0x7f80),
        (f32::NEG_INFINITY, 0xff80),
        (f32::MAX, 0x7f80), // past bf16's largest finite value: rounds to infinity
        (0.0, 0x0000),
        (-0.0, 0x8000),
        (f32::from_bits(0x0000_8000), 0x0000), // subnormal tie to even (0)
        (f32::from_bits(0x0001_8000), 0x0002), // subnormal tie to even (2)
    ];
    for &(x, want) in cases {
        assert_eq!(f32_to_bf16(x), want, "{x:e} ({:#010x})", x.to_bits());
    }
    // NaNs stay NaN, including those whose payload lies only in the bits truncation drops.
    for bits in [0x7fc0_0000u32, 0x7f80_0001, 0xff80_0001, 0x7f80_ffff, 0xffff_ffff] {
        let h = f32_to_bf16(f32::from_bits(bits));
        assert!(bf16_to_f32(h).is_nan(), "{bits:#010x} -> {h:#06x}");
        assert_eq!(h & 0x8000, ((bits >> 16) & 0x8000) as u16, "sign of {bits:#010x}");
    }
    // Many bit patterns against the independent reference.
    let mut s = 0x1234_5678_9abc_def0u64;
    for _ in 0..200_000 {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        let x = f32::from_bits(s as u32);
        if x.is_nan() {
            continue;
        }
        assert_eq!(f32_to_bf16(x), reference_bf16(x), "{x:e} ({:#010x})", x.to_bits());
    }
}

#[test]
fn packing_converts_like_the_scalar_rounding() {
    // The packing paths (row-major and transposed a, both b layouts, full tiles and edges) on
    // values around rounding ties, NaN and infinities. One operand is one-hot along k at `pick`,
    // so c[i][j] is the other operand's value at `pick`, rounded, times 1 plus exact zeros.
    let mut specials = vec![
        1.0 + 2f32.powi(-8),
        1.0 + 3.0 * 2f32.powi(-8),
        1.0 + 2f32.powi(-8) + 2f32.powi(-20),
        -(1.0 + 3.0 * 2f32.powi(-8)),
        f32::MAX,
        f32::from_bits(0x7f80_0001),
        f32::NEG_INFINITY,
        f32::from_bits(0x0001_8000),
    ];
    specials.extend(values(24, 5));
    let store = |rows: usize, cols: usize, t: bool, f: &dyn Fn(usize, usize) -> f32| -> Vec<f32> {
        if t {
            (0..rows * cols).map(|x| f(x % rows, x / rows)).collect()
        } else {
            (0..rows * cols).map(|x| f(x / cols, x % cols)).collect()
        }
    };
    for (m, n, k) in [(64, 32, 64), (33, 20, 50)] {
        for pick in [0, 17, k - 1] {
            for ta in [false, true] {
                for tb in [false, true] {
                    for special_in_a in [true, false] {
                        let fa = |i: usize, p: usize| {
                            if special_in_a {
                                if p == pick {
                                    specials[i % specials.len()]
                                } else {
                                    0.3 + p as f32
                                }
                            } else {
                                (p == pick) as u8 as f32
                            }
                        };
                        let fb = |p: usize, j: usize| {
                            if special_in_a {
                                (p == pick) as u8 as f32
                            } else if p == pick {
                                specials[j % specials.len()]
                            } else {
                                0.7 - p as f32
                            }
                        };
                        let a_store = store(m, k, ta, &fa);
                        let b_store = store(k, n, tb, &fb);
                        let a =
                            if ta { MatRef::row_major(&a_store, k, m).t() } else { MatRef::row_major(&a_store, m, k) };
                        let b =
                            if tb { MatRef::row_major(&b_store, n, k).t() } else { MatRef::row_major(&b_store, k, n) };
                        let mut c = vec![0.0f32; m * n];
                        bf16_product(MatMut::row_major(&mut c, m, n), a, b, false);
                        for i in 0..m {
                            for j in 0..n {
                                let x = if special_in_a { fa(i, pick) } else { fb(pick, j) };
                                let got = c[i * n + j];
                                let what =
                                    format!("{m}x{n}x{k} pick {pick} ta={ta} tb={tb} a={special_in_a} c[{i}][{j}]");
                                if !kernel::bf16_available() {
                                    assert!(
                                        got == x || (got.is_nan() && x.is_nan()),
                                        "{what}: f32 fallback {got} vs {x}"
                                    );
                                } else if x.is_nan() {
                                    assert!(got.is_nan(), "{what}: {got} should be NaN");
                                } else if round_to_bf16(x).is_subnormal() {
                                    // tdpbf16ps treats subnormal inputs as zero (Intel SDM); the
                                    // conversion itself keeps them (tested above).
                                    assert_eq!(got, 0.0, "{what}: subnormal {x:e} should be flushed");
                                } else {
                                    assert_eq!(got.to_bits(), round_to_bf16(x).to_bits(), "{what}: {x:e}");
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// `a` (m x k) and `b` (k x n) as the layouts under test, with strided storage around them.
struct Case {
    m: usize,
    n: usize,
    k: usize,
    ta: bool,
    tb: bool,
    /// Extra columns of storage per row: the views are column blocks of wider matrices.
    pad: usize,
    a_store: Vec<f32>,
    b_store: Vec<f32>,
}

impl Case {
    fn new(m: usize, n: usize, k: usize, ta: bool, tb: bool, pad: usize, seed: u64, round: bool) -> Self {
        let (ar, ac) = if ta { (k, m + pad) } else { (m, k + pad) };
        let (br, bc) = if tb { (n, k + pad) } else { (k, n + pad) };
        let mut a_store = values(ar * ac, seed);
        let mut b_store = values(br * bc, seed + 1);
        if round {
            a_store.iter_mut().chain(b_store.iter_mut()).for_each(|x| *x = round_to_bf16(*x));
        }
        Self { m, n, k, ta, tb, pad, a_store, b_store }
    }
    fn a(&self) -> MatRef<'_, f32> {
        let (m, k, p) = (self.m, self.k, self.pad);
        if self.ta {
            MatRef::strided(&self.a_store, k, m, m + p, 1).cols_range(0, m).t()
        } else {
            MatRef::strided(&self.a_store, m, k, k + p, 1)
        }
    }
    fn b(&self) -> MatRef<'_, f32> {
        let (n, k, p) = (self.n, self.k, self.pad);
        if self.tb {
            MatRef::strided(&self.b_store, n, k, k + p, 1).t()
        } else {
            MatRef::strided(&self.b_store, k, n, n + p, 1)
        }
    }
    /// Exact product (f64) and sum_k |a_ik| |b_kj| per element, row-major m x n.
    fn reference(&self) -> (Vec<f64>, Vec<f64>) {
        let (a, b) = (self.a(), self.b());
        let (m, n, k) = (self.m, self.n, self.k);
        let mut at = vec![0.0f64; m * k];
        for i in 0..m {
            for p in 0..k {
                at[i * k + p] = *a.at(i, p) as f64;
            }
        }
        let mut bt = vec![0.0f64; n * k];
        for p in 0..k {
            for j in 0..n {
                bt[j * k + p] = *b.at(p, j) as f64;
            }
        }
        let mut exact = vec![0.0; m * n];
        let mut mag = vec![0.0; m * n];
        for i in 0..m {
            let ar = &at[i * k..][..k];
            for j in 0..n {
                let br = &bt[j * k..][..k];
                let (mut s, mut t) = (0.0, 0.0);
                for p in 0..k {
                    s += ar[p] * br[p];
                    t += (ar[p] * br[p]).abs();
                }
                exact[i * n + j] = s;
                mag[i * n + j] = t;
            }
        }
        (exact, mag)
    }
}

/// Runs the case into an output that is itself strided (a column block, or transposed), with or
/// without accumulation, and checks every element against `exact + c0` within `rel * mag`.
fn check_case(case: &Case, rel: f64, what: &str) -> f64 {
    let (m, n) = (case.m, case.n);
    let (exact, mag) = case.reference();
    let mut worst: f64 = 0.0;
    for (layout, accumulate) in [(0, false), (1, true), (2, true)] {
        // 0: row-major c; 1: a column block of a wider c; 2: c^T stored row-major (unit row stride).
        let width = n + 3;
        let mut store = values(if layout == 2 { n * m } else { m * width }, 77);
        let before = store.clone();
        let (rs, cs) = match layout {
            0 => (n, 1),
            1 => (width, 1),
            _ => (1, m),
        };
        let len = store.len();
        bf16_product(MatMut::strided(&mut store[..len], m, n, rs, cs), case.a(), case.b(), accumulate);
        for i in 0..m {
            for j in 0..n {
                let at = i * rs + j * cs;
                let c0 = if accumulate { before[at] as f64 } else { 0.0 };
                let want = exact[i * n + j] + c0;
                let err = (store[at] as f64 - want).abs();
                let bound = rel * mag[i * n + j] + 2f64.powi(-23) * (c0.abs() + want.abs()) + 1e-30;
                worst = worst.max(err / (mag[i * n + j] + c0.abs()).max(1e-30));
                assert!(
                    err <= bound,
                    "{what} {m}x{n}x{} ta={} tb={} pad={} layout {layout} acc={accumulate}: c[{i}][{j}] = {} vs {want} (err {err:e} > {bound:e})",
                    case.k, case.ta, case.tb, case.pad, store[at]
                );
            }
        }
        // Storage outside the view is untouched.
        if layout == 1 {
            for i in 0..m {
                for j in n..width {
                    assert_eq!(
                        store[i * width + j].to_bits(),
                        before[i * width + j].to_bits(),
                        "{what}: wrote outside c"
                    );
                }
            }
        }
    }
    worst
}

const ROWS: [usize; 5] = [1, 7, 31, 128, 400];
const INNER: [usize; 6] = [1, 3, 14, 33, 400, 417];
const COLS: [usize; 5] = [1, 5, 17, 33, 301];

fn sweep(round: bool, rel: f64, what: &str) {
    let mut worst: f64 = 0.0;
    let mut seed = 10;
    for (ri, &m) in ROWS.iter().enumerate() {
        for (ki, &k) in INNER.iter().enumerate() {
            let n = COLS[(ri + ki) % COLS.len()];
            let (ta, tb) = [(false, false), (true, false), (false, true), (true, true)][(ri + 2 * ki) % 4];
            let pad = (ri * 3 + ki) % 3;
            seed += 2;
            worst = worst.max(check_case(&Case::new(m, n, k, ta, tb, pad, seed, round), rel, what));
        }
    }
    // Inner dimensions past KC_SINGLE run in chunks, the partial sums kept in a scratch between
    // them (and the output read once, written once): both a layouts, edges in every direction.
    worst = worst.max(check_case(&Case::new(45, 37, 1500, true, false, 1, 5, round), rel, what));
    worst = worst.max(check_case(&Case::new(70, 301, 2100, false, true, 2, 7, round), rel, what));
    // 8192 rows (the actor's batch) with modest n and k, both a layouts.
    for ta in [false, true] {
        worst = worst.max(check_case(&Case::new(8192, 33, 417, ta, !ta, 1, 3, round), rel, what));
    }
    // A weight gradient d^T x: a transposed (packed step by step across a group of row blocks),
    // b row-major with k the batch (packed steps outermost), several groups and chunks of k.
    worst = worst.max(check_case(&Case::new(300, 400, 2100, true, false, 1, 9, round), rel, what));
    eprintln!("{what}: worst |err| / (sum |a||b| + |c0|) = {worst:e}");
}

#[test]
fn general_strides_take_the_checked_path() {
    // Neither stride 1 (every other element of a wider matrix) for a, b and c: the packing's
    // scalar path and the staged output.
    let (m, n, k) = (37, 45, 70);
    let a_store = values(2 * m * 2 * k, 41);
    let b_store = values(3 * k * 2 * n, 42);
    let a = MatRef::strided(&a_store, m, k, 4 * k, 2);
    let b = MatRef::strided(&b_store, k, n, 6 * n, 2);
    let mut c_store = vec![0.0f32; 2 * m * 3 * n];
    let len = c_store.len();
    bf16_product(MatMut::strided(&mut c_store[..len], m, n, 3 * n, 2), a, b, false);
    for i in 0..m {
        for j in 0..n {
            let exact: f64 =
                (0..k).map(|p| round_to_bf16(*a.at(i, p)) as f64 * round_to_bf16(*b.at(p, j)) as f64).sum();
            let mag: f64 = (0..k).map(|p| (*a.at(i, p) as f64 * *b.at(p, j) as f64).abs()).sum();
            let got = c_store[i * 3 * n + 2 * j] as f64;
            let tol = if kernel::bf16_available() { 1e-5 } else { 2.01 * 2f64.powi(-8) };
            assert!((got - exact).abs() <= tol * mag, "c[{i}][{j}] = {got} vs {exact}");
        }
    }
    assert!(c_store.iter().enumerate().all(|(x, v)| (x % (3 * n)) % 2 == 0 || *v == 0.0), "wrote between elements");
}

#[test]
fn bf16_inputs_give_the_exact_product_within_f32_accumulation() {
    // With operands already bf16 the products are exact; only the f32 accumulation rounds.
    sweep(true, 1e-5, "bf16 inputs");
}

#[test]
fn f32_inputs_are_within_the_bf16_bound() {
    // Rounding both operands: |err| <= (2u + u^2) sum |a||b| with u = 2^-8, plus accumulation.
    sweep(false, 2.01 * 2f64.powi(-8) + 1e-5, "f32 inputs");
}

#[test]
fn rounding_is_unbiased_on_positive_data() {
    // Truncation (or any rounding toward zero) of positive operands shrinks every product by
    // about 2^-8 on average: the mean relative error of a 400-term sum would be about -2^-8.
    // Round to nearest even is unbiased, so the mean is orders of magnitude smaller.
    let (m, n, k) = (64, 64, 400);
    let a: Vec<f32> = test_values(m * k, 21, 0.5, 1.0).into_iter().map(|v| v as f32).collect();
    let b: Vec<f32> = test_values(k * n, 22, 0.5, 1.0).into_iter().map(|v| v as f32).collect();
    let mut c = vec![0.0f32; m * n];
    bf16_product(MatMut::row_major(&mut c, m, n), MatRef::row_major(&a, m, k), MatRef::row_major(&b, k, n), false);
    let mut mean = 0.0;
    for i in 0..m {
        for j in 0..n {
            let exact: f64 = (0..k).map(|p| a[i * k + p] as f64 * b[p * n + j] as f64).sum();
            mean += (c[i * n + j] as f64 - exact) / exact;
        }
    }
    mean /= (m * n) as f64;
    eprintln!("mean relative error on positive data: {mean:e} (truncation would give about -{:e})", 2f64.powi(-8));
    if kernel::bf16_available() {
        assert!(mean.abs() < 2f64.powi(-12), "mean relative error {mean:e}: biased rounding");
    }
}

#[test]
fn results_are_deterministic_and_independent_of_the_thread_count() {
    // 1024 x 300 x 400 splits by rows; 64 x 2048 x 512 by columns (few row blocks); 96 x 1200 x
    // 2100 has several chunks of k; 300 x 400 x 2100 is a weight gradient (a transposed). With the AMX parallel threshold at 0, 2 threads really split
    // them (no other test of this binary depends on that threshold).
    kernel::set_bf16_parallel_threshold(0);
    for (m, n, k, ta) in
        [(1024, 300, 400, false), (64, 2048, 512, false), (96, 1200, 2100, false), (300, 400, 2100, true)]
    {
        let case = Case::new(m, n, k, ta, !ta, 0, 9, false);
        let run = |threads: usize| {
            let mut c = vec![0.0f32; m * n];
            gac_nn::par::with_threads(threads, || {
                bf16_product(MatMut::row_major(&mut c, m, n), case.a(), case.b(), false)
            });
            c
        };
        let one = run(1);
        assert!(one.iter().all(|x| x.is_finite()));
        let again = run(1);
        let two = run(2);
        let two_again = run(2);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&one), bits(&again), "{m}x{n}x{k}: 1 thread, two runs");
        assert_eq!(bits(&two), bits(&two_again), "{m}x{n}x{k}: 2 threads, two runs");
        assert_eq!(bits(&one), bits(&two), "{m}x{n}x{k}: 1 against 2 threads");
    }
}

#[test]
fn bias_seeded_products_equal_the_product_accumulated_onto_bias_rows() {
    // `matmul_bias` starts the AMX tiles from the bias (stride-0 tile loads, or the staging block
    // at the edges) instead of copying it into c first; the sums are the same, in the same order,
    // so the bits must be too. Shapes: edges in both dimensions, several chunks of k, 2-thread
    // splits by rows and by columns.
    kernel::set_bf16_parallel_threshold(0);
    for (m, n, k, tb) in
        [(16, 17, 31, true), (31, 33, 65, false), (128, 300, 400, true), (70, 1200, 1100, true), (512, 64, 48, false)]
    {
        let case = Case::new(m, n, k, false, tb, 0, 31, false);
        let bias = values(n, 77);
        for threads in [1, 2] {
            let mut seeded = vec![f32::NAN; m * n];
            let mut by_rows: Vec<f32> = bias.iter().copied().cycle().take(m * n).collect();
            gac_nn::par::with_threads(threads, || {
                kernel::with_precision(Precision::Bf16, || {
                    kernel::matmul_bias(MatMut::row_major(&mut seeded, m, n), case.a(), case.b(), &bias)
                });
                bf16_product(MatMut::row_major(&mut by_rows, m, n), case.a(), case.b(), true);
            });
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&seeded), bits(&by_rows), "{m}x{n}x{k}, {threads} thread(s)");
            // And against the exact product: within bf16's bound.
            let (exact, abs) = case.reference();
            for i in 0..m * n {
                let err = (seeded[i] as f64 - exact[i] - bias[i % n] as f64).abs();
                assert!(
                    err <= 2.01 * 2f64.powi(-8) * abs[i] + 1e-5 * (1.0 + abs[i]),
                    "{m}x{n}x{k} at {i}: error {err}"
                );
            }
        }
    }
    // f32 and f64: the bias copied into the rows, then the product accumulated.
    let case = Case::new(33, 45, 29, false, true, 2, 5, false);
    let bias = values(45, 9);
    let mut via_bias = vec![0.0f32; 33 * 45];
    let mut by_hand: Vec<f32> = bias.iter().copied().cycle().take(33 * 45).collect();
    kernel::with_precision(Precision::F32, || {
        kernel::matmul_bias(MatMut::row_major(&mut via_bias, 33, 45), case.a(), case.b(), &bias);
        kernel::matmul(MatMut::row_major(&mut by_hand, 33, 45), case.a(), case.b(), true);
    });
    assert_eq!(via_bias, by_hand);
    let (a64, b64, bias64) = ([1.0f64, 2.0, 3.0, 4.0], [0.5f64, -1.0], [10.0f64]);
    let mut c64 = [0.0f64; 2];
    kernel::matmul_bias(
        MatMut::row_major(&mut c64, 2, 1),
        MatRef::row_major(&a64, 2, 2),
        MatRef::row_major(&b64, 2, 1),
        &bias64,
    );
    assert_eq!(c64, [10.0 + 0.5 - 2.0, 10.0 + 1.5 - 4.0]);
    // With an empty inner dimension c is the bias.
    let mut c0 = [f32::NAN; 6];
    kernel::matmul_bias(
        MatMut::row_major(&mut c0, 2, 3),
        MatRef::row_major(&[], 2, 0),
        MatRef::row_major(&[], 0, 3),
        &[1.0, 2.0, 3.0],
    );
    assert_eq!(c0, [1.0, 2.0, 3.0, 1.0, 2.0, 3.0]);
}

#[test]
#[should_panic(expected = "bias values for")]
fn bias_of_the_wrong_length_is_refused() {
    let mut c = [0.0f32; 4];
    kernel::matmul_bias(
        MatMut::row_major(&mut c, 2, 2),
        MatRef::row_major(&[1.0; 4], 2, 2),
        MatRef::row_major(&[1.0; 4], 2, 2),
        &[0.0; 3],
    );
}

#[test]
fn band_products_hand_over_every_row_once_with_the_bits_of_the_stored_product() {
    // matmul_bands never stores the product whole on AMX: each worker hands its bands of rows to
    // the callback. Every row must arrive exactly once, with the bits matmul_bias (or matmul)
    // gives: edges in m and n, chunked k, a transposed b, 1 and 2 threads, with and without a
    // bias, in bf16 and in f32 (the stored product, then parts). Bands are whole blocks of
    // BAND_ROWS rows on both paths.
    kernel::set_bf16_parallel_threshold(0);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for (m, n, k, tb) in
        [(1, 40, 33, true), (31, 33, 65, false), (100, 1200, 400, true), (70, 300, 1100, true), (512, 64, 48, false)]
    {
        let case = Case::new(m, n, k, false, tb, 0, 57, false);
        let bias = values(n, 58);
        for precision in [Precision::Bf16, Precision::F32] {
            for threads in [1, 2] {
                for with_bias in [true, false] {
                    let what = format!("{m}x{n}x{k} {precision:?} {threads}t bias {with_bias}");
                    let rows: Vec<std::sync::Mutex<Option<Vec<f32>>>> = (0..m).map(|_| Default::default()).collect();
                    let mut stored = vec![f32::NAN; m * n];
                    let calls_before = kernel::bf16_calls();
                    kernel::with_precision(precision, || {
                        gac_nn::par::with_threads(threads, || {
                            let mut scratch = Vec::new();
                            let bias = with_bias.then_some(&bias[..]);
                            kernel::matmul_bands(&mut scratch, case.a(), case.b(), bias, n, &|range, band| {
                                assert_eq!(band.len(), range.len() * n, "{what}: band of {range:?}");
                                let unit = kernel::BAND_ROWS;
                                assert!(
                                    range.start % unit == 0 && (range.end % unit == 0 || range.end == m),
                                    "{what}: band {range:?} splits a block of {unit} rows"
                                );
                                for (i, r) in range.enumerate() {
                                    let mut slot = rows[r].lock().unwrap();
                                    assert!(slot.is_none(), "{what}: row {r} handed over twice");
                                    *slot = Some(band[i * n..(i + 1) * n].to_vec());
                                }
                            });
                            let c = MatMut::row_major(&mut stored, m, n);
                            match bias {
                                Some(bias) => kernel::matmul_bias(c, case.a(), case.b(), bias),
                                None => kernel::matmul(c, case.a(), case.b(), false),
                            }
                        })
                    });
                    let on_amx = kernel::with_precision(precision, || kernel::uses_bf16(m, n, k));
                    if on_amx && expect_amx() {
                        assert!(kernel::bf16_calls() >= calls_before + 2, "{what}: AMX did not run");
                    }
                    for (r, slot) in rows.iter().enumerate() {
                        let row = slot.lock().unwrap().take().unwrap_or_else(|| panic!("{what}: row {r} missing"));
                        assert_eq!(bits(&row), bits(&stored[r * n..(r + 1) * n]), "{what}: row {r}");
                    }
                }
            }
        }
    }
}

#[test]
fn split_products_agree_on_the_helper_thread_on_rayon_and_when_called_at_once() {
    // A 2-part split runs its second part on the AMX helper thread, or on rayon when the helper is
    // switched off or taken by another product at that moment; the bits must not depend on which.
    kernel::set_bf16_parallel_threshold(0);
    let (m, n, k) = (512, 300, 400);
    let case = Case::new(m, n, k, false, true, 0, 11, false);
    let run = |threads: usize| {
        let mut c = vec![0.0f32; m * n];
        gac_nn::par::with_threads(threads, || bf16_product(MatMut::row_major(&mut c, m, n), case.a(), case.b(), false));
        c.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    };
    let one = run(1);
    let calls = gac_nn::par::HELPER_CALLS.load(Ordering::SeqCst);
    let helper = run(2);
    if kernel::bf16_available() && std::env::var("GAC_AMX_FORK").map_or(true, |v| v != "rayon") {
        // Another test's product may hold the helper at that moment: then try again.
        for _ in 0..50 {
            if gac_nn::par::HELPER_CALLS.load(Ordering::SeqCst) > calls {
                break;
            }
            assert_eq!(run(2), helper);
        }
        assert!(gac_nn::par::HELPER_CALLS.load(Ordering::SeqCst) > calls, "no split ran on the helper thread");
    }
    gac_nn::par::USE_HELPER.store(false, Ordering::SeqCst);
    let rayon = run(2);
    gac_nn::par::USE_HELPER.store(true, Ordering::SeqCst);
    assert_eq!(one, helper, "1 thread against the helper split");
    assert_eq!(one, rayon, "1 thread against the rayon split");
    // Four callers at once: at most one holds the helper, the others split on rayon.
    let all: Vec<Vec<u32>> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..4).map(|_| s.spawn(|| (0..5).map(|_| run(2)).collect::<Vec<_>>())).collect();
        hs.into_iter().flat_map(|h| h.join().expect("a caller")).collect()
    });
    assert!(all.iter().all(|c| *c == one), "concurrent 2-thread products differ from the 1-thread one");
}

#[test]
fn warm_bf16_products_do_not_allocate() {
    let case = Case::new(300, 301, 417, true, false, 1, 4, false);
    let mut c = vec![0.0f32; 300 * 301];
    for threads in [1, 2] {
        gac_nn::par::with_threads(threads, || {
            let mut run = || bf16_product(MatMut::row_major(&mut c, 300, 301), case.a(), case.b(), true);
            run();
            run();
            let local = LOCAL_ALLOCATIONS.with(|c| c.get());
            let before = ALLOCATIONS.load(Ordering::SeqCst);
            run();
            run();
            let after = ALLOCATIONS.load(Ordering::SeqCst);
            let local = LOCAL_ALLOCATIONS.with(|c| c.get()) - local;
            assert_eq!(local, 0, "{threads} thread(s): warm bf16 products allocated on the calling thread");
            // The whole process (rayon's workers included) only where this test runs alone.
            if std::env::var("RUST_TEST_THREADS").as_deref() == Ok("1") {
                assert_eq!(after - before, 0, "{threads} thread(s): warm bf16 products allocated");
            }
        });
    }
}

#[test]
fn precision_knob_parses_displays_and_routes() {
    assert_eq!("bf16".parse::<Precision>().unwrap(), Precision::Bf16);
    assert_eq!(" F32 ".parse::<Precision>().unwrap(), Precision::F32);
    assert!("f16".parse::<Precision>().is_err());
    assert_eq!(Precision::Bf16.to_string(), "bf16");
    assert_eq!(serde_json::to_string(&Precision::Bf16).unwrap(), "\"bf16\"");
    assert_eq!(serde_json::from_str::<Precision>("\"f32\"").unwrap(), Precision::F32);
    assert_eq!(kernel::precision(), Precision::F32, "the default");
    assert_eq!(kernel::with_precision(Precision::Bf16, kernel::precision), Precision::Bf16);
    let (m, n, k) = (256, 256, 256);
    let case = Case::new(m, n, k, false, false, 0, 31, false);
    let mut f32_out = vec![0.0f32; m * n];
    kernel::matmul(MatMut::row_major(&mut f32_out, m, n), case.a(), case.b(), false);
    let mut bf16_out = vec![0.0f32; m * n];
    kernel::with_precision(Precision::Bf16, || {
        kernel::matmul(MatMut::row_major(&mut bf16_out, m, n), case.a(), case.b(), false)
    });
    let mut direct = vec![0.0f32; m * n];
    bf16_product(MatMut::row_major(&mut direct, m, n), case.a(), case.b(), false);
    if expect_amx() {
        assert_eq!(kernel::with_precision(Precision::Bf16, kernel::effective_precision), Precision::Bf16);
        assert_ne!(f32_out, bf16_out, "Bf16 precision ran the f32 kernel");
        assert_eq!(bf16_out, direct, "the layers' path and the direct bf16 call differ");
    } else {
        assert_eq!(f32_out, bf16_out, "without AMX the Bf16 setting runs f32");
    }
}

/// The fallback: in a child process with `GAC_NO_AMX=1` the bf16 tests pass on the f32 path and
/// the notice is printed (once).
#[test]
fn fallback_without_amx_passes_and_says_so() {
    if std::env::var("GAC_NO_AMX").is_ok() {
        return;
    }
    let exe = std::env::current_exe().unwrap();
    let out = std::process::Command::new(exe)
        .args(["--exact", "precision_knob_parses_displays_and_routes", "--nocapture", "--test-threads", "1"])
        .env("GAC_NO_AMX", "1")
        .env_remove("GAC_EXPECT_AMX")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "fallback run failed:\n{stderr}");
    let notices = stderr.matches("gac-nn: bf16 products requested but unavailable").count();
    assert_eq!(notices, 1, "one fallback notice expected:\n{stderr}");
}

fn fixture(name: &str) -> TensorFile {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name);
    TensorFile::open(&path).unwrap_or_else(|e| panic!("{e}"))
}

fn get(f: &TensorFile, name: &str) -> Vec<f32> {
    f.get::<f32>(name, None).unwrap_or_else(|e| panic!("{e}"))
}

/// max |got - want| / max(1, max |want|), the scale pytorch.rs uses.
fn scaled_diff(got: &[f32], want: &[f32]) -> f64 {
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1.0) as f64;
    got.iter().zip(want).map(|(g, w)| (*g as f64 - *w as f64).abs()).fold(0.0, f64::max) / scale
}

/// Tolerance of the bf16 fixture runs against PyTorch f32, relative to each tensor's scale (as in
/// pytorch.rs, where f32 holds 1e-5): a few bf16 roundings (2^-8 = 3.9e-3) through the network.
const FIXTURE_TOL: f64 = 1.5e-2;

#[test]
fn pytorch_fixtures_in_bf16_agree_with_f32() {
    // The size rule at its defaults first (this is the one test of the binary that changes it).
    if expect_amx() {
        kernel::with_precision(Precision::Bf16, || {
            assert!(kernel::uses_bf16(256, 256, 256));
            assert!(!kernel::uses_bf16(128, 300, 1), "k = 1 runs in f32 by the default rule");
            assert!(!kernel::uses_bf16(1, 300, 128), "m = 1 runs in f32 by the default rule");
        });
    }
    assert!(!kernel::uses_bf16(256, 256, 256), "f32 precision never uses bf16");
    // The fixtures' products are tiny (dimensions 3 to 24), below the default size rule: route every
    // product of this test through AMX. No other test of this binary goes through the rule.
    kernel::set_bf16_min_work(0, 0);
    let calls0 = kernel::bf16_calls();
    let mut report = Vec::new();
    kernel::with_precision(Precision::Bf16, || {
        let f = fixture("composite.safetensors");
        let mut net = common::Composite::<f32>::new(5, 8, 6, 0);
        f.load_module("", &mut net).unwrap_or_else(|e| panic!("{e}"));
        let out = net.forward(&get(&f, "state"), &get(&f, "tau"), &get(&f, "target_action"), 4, 3).to_vec();
        report.push(("composite output".to_string(), scaled_diff(&out, &get(&f, "output"))));
        let (dstate, dtau) = net.backward(&get(&f, "upstream"));
        net.visit_params(&mut |p| {
            report.push((
                format!("composite grad.{}", p.name),
                scaled_diff(&p.grad, &get(&f, &format!("grad.{}", p.name))),
            ));
        });
        report.push(("composite grad.state".into(), scaled_diff(&dstate, &get(&f, "grad.state"))));
        report.push(("composite grad.tau".into(), scaled_diff(&dtau, &get(&f, "grad.tau"))));

        let f = fixture("gru.safetensors");
        let mut gru = Gru::<f32>::new("", 6, 5, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0));
        f.load_module("", &mut gru).unwrap();
        let x = get(&f, "input");
        let h0 = get(&f, "h0");
        let out = gru.forward(&x, 4, 3, Some(&h0), Mode::Train).to_vec();
        report.push(("gru output".into(), scaled_diff(&out, &get(&f, "output"))));
        let mut dx = vec![0.0; x.len()];
        let mut dh0 = vec![0.0; 15];
        gru.backward(&get(&f, "upstream"), Some(&mut dx), Some(&mut dh0));
        report.push(("gru grad.input".into(), scaled_diff(&dx, &get(&f, "grad.input"))));
        report.push(("gru grad.h0".into(), scaled_diff(&dh0, &get(&f, "grad.h0"))));
    });
    kernel::set_bf16_min_work(kernel::DEFAULT_BF16_MIN_WORK, kernel::DEFAULT_BF16_MIN_DIM);
    let worst = report.iter().map(|r| r.1).fold(0.0, f64::max);
    for (name, d) in &report {
        eprintln!("bf16 vs PyTorch f32: {name}: {d:.2e}");
    }
    eprintln!("bf16 vs PyTorch f32: worst {worst:.2e} (tolerance {FIXTURE_TOL:e})");
    assert!(worst <= FIXTURE_TOL, "bf16 fixture difference {worst:e} above {FIXTURE_TOL:e}");
    if expect_amx() {
        assert!(kernel::bf16_calls() > calls0 + 20, "the fixtures' products did not run on AMX");
        // bf16 really changed the numbers (f32 agrees to 1e-5 in pytorch.rs).
        assert!(worst > 1e-4, "bf16 differences {worst:e} look like f32: was bf16 active?");
    }
}

#[test]
fn frozen_weights_are_packed_once_per_scope_and_never_reused_after_it() {
    // x W^T with W row-major (the layers' forward): under a frozen scope the second product finds
    // W packed; the bits are those of the unfrozen product. A later scope sees W's new values.
    let (m, n, k) = (70, 300, 130);
    let x = values(m * k, 61);
    let mut w = values(n * k, 62);
    let product = |w: &[f32], scope: Option<&kernel::FrozenWeights>| {
        let mut c = vec![0.0f32; m * n];
        let mut run = || {
            kernel::matmul(
                MatMut::row_major(&mut c, m, n),
                MatRef::row_major(&x, m, k),
                MatRef::row_major(w, n, k).t(),
                false,
            )
        };
        kernel::with_precision(Precision::Bf16, || match scope {
            Some(s) => s.run(run),
            None => run(),
        });
        c.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    };
    let plain = product(&w, None);
    {
        let scope = kernel::FrozenWeights::new();
        let hits = || gac_nn::kernel::amx::FROZEN_HITS.load(Ordering::Relaxed);
        let before = hits();
        assert_eq!(product(&w, Some(&scope)), plain);
        assert_eq!(product(&w, Some(&scope)), plain);
        if kernel::bf16_available() {
            assert!(hits() > before, "the second product must find W packed");
        }
    }
    // Outside any scope nothing is looked up, and a new scope packs W anew.
    w[5] += 1.0;
    let changed = product(&w, None);
    assert_ne!(changed, plain);
    assert_eq!(product(&w, Some(&kernel::FrozenWeights::new())), changed);
}

#[test]
fn stepwise_and_panel_packing_give_the_same_bits() {
    // The two packing orders (STEPWISE_PACKING, switched by the packing bench) write the same
    // packed tiles, so the products agree bit for bit: a weight gradient (a transposed, b
    // row-major), a chunked row-major product, both with edges.
    kernel::set_bf16_parallel_threshold(0);
    for (m, n, k, ta) in [(300, 401, 2100, true), (70, 301, 2100, false), (33, 45, 700, true)] {
        let case = Case::new(m, n, k, ta, false, 1, 21, false);
        let run = |stepwise: bool| {
            gac_nn::kernel::amx::STEPWISE_PACKING.store(stepwise, Ordering::Relaxed);
            let mut c = vec![0.0f32; m * n];
            gac_nn::par::with_threads(2, || bf16_product(MatMut::row_major(&mut c, m, n), case.a(), case.b(), false));
            gac_nn::kernel::amx::STEPWISE_PACKING.store(true, Ordering::Relaxed);
            c.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(run(true), run(false), "{m}x{n}x{k} a transposed: {ta}");
    }
}

#[test]
fn hardware_and_integer_conversion_give_the_same_bits() {
    // The packing converts with vcvtne2ps2bf16 where the CPU has AVX512-BF16, else with integer
    // arithmetic (HW_CONVERSION switches): both round to nearest even, so every packing path (a
    // row-major and transposed, b row-major and transposed, edges, chunked k) gives the same
    // products. A third of the values are exact ties, where a rounding mistake shows.
    kernel::set_bf16_parallel_threshold(0);
    let ties = |v: &mut Vec<f32>| {
        for x in v.iter_mut().step_by(3) {
            *x = f32::from_bits((x.to_bits() & 0xffff_0000) | 0x8000);
        }
    };
    for (m, n, k, ta, tb) in [
        (64, 48, 96, false, false),
        (33, 45, 700, false, true),
        (70, 301, 2100, false, false),
        (300, 401, 2100, true, false),
        (47, 31, 129, true, true),
    ] {
        let mut case = Case::new(m, n, k, ta, tb, 3, 31, false);
        ties(&mut case.a_store);
        ties(&mut case.b_store);
        let run = |hw: bool| {
            gac_nn::kernel::amx::HW_CONVERSION.store(hw, Ordering::Relaxed);
            let mut c = vec![0.0f32; m * n];
            gac_nn::par::with_threads(2, || bf16_product(MatMut::row_major(&mut c, m, n), case.a(), case.b(), false));
            gac_nn::kernel::amx::HW_CONVERSION.store(true, Ordering::Relaxed);
            c.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(run(true), run(false), "{m}x{n}x{k} ta={ta} tb={tb}");
    }
}

#[test]
fn weight_gradient_with_bias_sums_gives_the_bits_of_product_then_sums() {
    // matmul_tn_column_sums adds the column sums of d while AMX packs d^T: the product's bits
    // are those of the plain product and the sums' bits those of par::add_column_sums, for
    // chunked and unchunked k, edges in m and k, both packing orders, 1 and 2 threads (by rows
    // and, for a narrow m, by columns), in bf16 and in f32.
    kernel::set_bf16_parallel_threshold(0);
    for (rows, m, n) in [(2100, 300, 401), (700, 33, 45), (4096, 45, 800), (63, 400, 64), (50, 16, 20)] {
        let d = values(rows * m, 41);
        let x = values(rows * n, 42);
        let start_c = values(m * n, 43);
        let start_sums = values(m, 44);
        for precision in [Precision::Bf16, Precision::F32] {
            for threads in [1, 2] {
                for stepwise in [true, false] {
                    let what = format!("{rows}x{m}x{n} {precision:?} {threads}t stepwise {stepwise}");
                    gac_nn::kernel::amx::STEPWISE_PACKING.store(stepwise, Ordering::Relaxed);
                    let (fused_c, fused_sums, plain_c, plain_sums) = kernel::with_precision(precision, || {
                        gac_nn::par::with_threads(threads, || {
                            let (mut c, mut sums) = (start_c.clone(), start_sums.clone());
                            kernel::matmul_tn_column_sums(
                                MatMut::row_major(&mut c, m, n),
                                &d,
                                rows,
                                MatRef::row_major(&x, rows, n),
                                true,
                                &mut sums,
                            );
                            let (mut c2, mut sums2) = (start_c.clone(), start_sums.clone());
                            kernel::matmul(
                                MatMut::row_major(&mut c2, m, n),
                                MatRef::row_major(&d, rows, m).t(),
                                MatRef::row_major(&x, rows, n),
                                true,
                            );
                            gac_nn::par::add_column_sums(&mut sums2, &d);
                            (c, sums, c2, sums2)
                        })
                    });
                    gac_nn::kernel::amx::STEPWISE_PACKING.store(true, Ordering::Relaxed);
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&fused_c), bits(&plain_c), "{what}: product");
                    assert_eq!(bits(&fused_sums), bits(&plain_sums), "{what}: sums");
                    assert!(fused_sums.iter().zip(&start_sums).all(|(a, b)| a != b), "{what}: sums moved");
                }
            }
        }
    }
}

#[test]
fn grouped_gru_backward_with_bf16_operands_gives_the_bits_of_the_f32_stored_one() {
    // With its products on AMX, a grouped GRU backward stores dgi and dgh as bf16 bits (only
    // those products read them) and sums b_hh's gradient per group from the f32 rows. The
    // rounding is the packing's, so every product gives the bits of the run that stores f32
    // (dh0, W_hh's gradient, the shared gradient); b_hh's gradient, summed in another order,
    // agrees to f32 rounding. Both a per-group h0 and h0 = 0, 1 and 2 threads.
    use gac_nn::GruCache;
    let (steps, rows, hidden, groups) = (3, 160, 64, 20);
    let g = 3 * hidden;
    let row_state: Vec<usize> = (0..rows).map(|i| i * groups / rows).collect();
    let own = values(steps * rows * g, 41);
    let shared = values(groups * g, 42);
    let h0 = values(groups * hidden, 43);
    let dout = values(steps * rows * hidden, 44);
    // Each case also under the emulated tile kernel, which runs the bf16 storage path on a CPU
    // without AMX too (on AMX it changes nothing).
    for (with_h0, threads, emulate) in
        [(true, 1, false), (true, 2, false), (false, 2, false), (true, 1, true), (true, 2, true), (false, 2, true)]
    {
        let run = |a16: bool| {
            emulated(emulate, || {
                kernel::with_precision(Precision::Bf16, || {
                    kernel::with_bf16_operands(a16, || {
                        gac_nn::par::with_threads(threads, || {
                            let mut gru =
                                Gru::<f32>::new("gru", 5, hidden, &mut rand_chacha::ChaCha8Rng::seed_from_u64(35));
                            let mut cache = GruCache::new();
                            cache.projection_mut(steps, rows, hidden).copy_from_slice(&own);
                            let h0 = with_h0.then_some(&h0[..]);
                            gru.forward_projected_shared_with(
                                &mut cache,
                                steps,
                                rows,
                                h0,
                                Mode::Train,
                                &shared,
                                &row_state,
                                None,
                            );
                            // (Per group with a per-group h0, else per row.)
                            let mut dh0 = vec![0.0f32; if with_h0 { groups } else { rows } * hidden];
                            gru.backward_projected_with(&mut cache, &dout, Some(&mut dh0));
                            let (dgi, stored) = match cache.projection_grad() {
                                gac_nn::bf16::Operand::Bf16 { bits, .. } => (bits.to_vec(), true),
                                gac_nn::bf16::Operand::Values(f) => {
                                    let mut d = vec![0u16; f.len()];
                                    kernel::store_bf16(f, &mut d);
                                    (d, false)
                                }
                            };
                            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                            let exact = vec![bits(&dh0), bits(cache.shared_grad()), bits(&gru.weight_hh.grad)];
                            (stored, dgi, exact, gru.bias_hh.grad.clone())
                        })
                    })
                })
            })
        };
        let (stored16, dgi16, exact16, bias16) = run(true);
        let (stored32, dgi32, exact32, bias32) = run(false);
        assert!(!stored32, "bf16 operands switched off");
        if expect_amx() || emulate {
            assert!(stored16, "with AMX or its emulation the grouped backward must store bf16 operands");
        }
        let differ = |a: &[u32], b: &[u32]| a.len() != b.len() || a.iter().zip(b).any(|(x, y)| x != y);
        assert!(
            dgi16 == dgi32,
            "dgi rounded as the packing rounds it: {} of {} differ (h0: {with_h0}, {threads} threads)",
            dgi16.iter().zip(&dgi32).filter(|(x, y)| x != y).count(),
            dgi32.len()
        );
        for (i, (a, b)) in exact16.iter().zip(&exact32).enumerate() {
            assert!(
                !differ(a, b),
                "tensor {i} (dh0, shared gradient, W_hh gradient), h0: {with_h0}, {threads} threads, emulated: {emulate}"
            );
        }
        let scale = bias32.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        assert!(scale > 1e-3, "b_hh's gradient flowed");
        for (a, b) in bias16.iter().zip(&bias32) {
            assert!((a - b).abs() <= 1e-5 * scale, "b_hh gradient {a} vs {b}");
        }
    }
}

#[test]
fn bf16_operands_give_the_bits_of_the_product_of_the_values_they_were_rounded_from() {
    // kernel::matmul takes a as bf16 bits (a producer's store_bf16): on AMX the bits of the
    // bf16 product of the f32 values, for row-major and transposed a (padded rows: column
    // blocks of wider matrices), edges in every dimension, chunked k, accumulating, 1 and 2
    // threads; elsewhere those of the f32 product of the widened values.
    kernel::set_bf16_parallel_threshold(0);
    for (m, n, k, ta) in
        [(1, 7, 31, false), (33, 45, 700, true), (70, 301, 2100, false), (300, 41, 2100, true), (47, 31, 129, true)]
    {
        let case = Case::new(m, n, k, ta, false, 3, 51, false);
        let mut a16 = vec![0u16; case.a_store.len()];
        kernel::store_bf16(&case.a_store, &mut a16);
        let wide: Vec<f32> = a16.iter().map(|&h| bf16_to_f32(h)).collect();
        assert!(wide.iter().zip(&case.a_store).all(|(w, x)| w.to_bits() == round_to_bf16(*x).to_bits()));
        let (ac, view16) = if ta {
            (m + 3, MatRef::strided(&a16, k, m, m + 3, 1).t())
        } else {
            (k + 3, MatRef::strided(&a16, m, k, k + 3, 1))
        };
        let view_wide = if ta { MatRef::strided(&wide, k, m, ac, 1).t() } else { MatRef::strided(&wide, m, k, ac, 1) };
        for threads in [1, 2] {
            let start = values(m * n, 52);
            let (mut want, mut got) = (start.clone(), start);
            gac_nn::par::with_threads(threads, || {
                if expect_amx() {
                    bf16_product(MatMut::row_major(&mut want, m, n), case.a(), case.b(), true);
                } else {
                    kernel::with_precision(Precision::F32, || {
                        kernel::matmul(MatMut::row_major(&mut want, m, n), view_wide, case.b(), true)
                    });
                }
                kernel::matmul(MatMut::row_major(&mut got, m, n), view16, case.b(), true);
            });
            let differ = want.iter().zip(&got).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
            assert_eq!(differ, 0, "{m}x{n}x{k}, a transposed: {ta}, {threads} threads");
        }
    }
}

#[test]
fn both_operands_in_bf16_give_the_bits_of_the_product_of_the_values_they_were_rounded_from() {
    // kernel::matmul takes a and b as bf16 bits (a weight gradient d^T x whose x a producer
    // stored in bf16): the bits of the bf16 product of the f32 values on AMX, for row-major and
    // transposed a, b row-major with padded rows, edges in every dimension (n not a multiple of
    // 16, k not of 32), chunked k, accumulating, 1 and 2 threads; elsewhere those of the f32
    // product of the widened values.
    kernel::set_bf16_parallel_threshold(0);
    for (m, n, k, ta) in
        [(17, 7, 31, false), (33, 45, 700, true), (70, 301, 2100, true), (300, 41, 2100, false), (47, 31, 129, true)]
    {
        let case = Case::new(m, n, k, ta, false, 3, 71, false);
        let mut a16 = vec![0u16; case.a_store.len()];
        let mut b16 = vec![0u16; case.b_store.len()];
        kernel::store_bf16(&case.a_store, &mut a16);
        kernel::store_bf16(&case.b_store, &mut b16);
        let (wa, wb): (Vec<f32>, Vec<f32>) =
            (a16.iter().map(|&h| bf16_to_f32(h)).collect(), b16.iter().map(|&h| bf16_to_f32(h)).collect());
        let a_view = |s| if ta { MatRef::strided(s, k, m, m + 3, 1).t() } else { MatRef::strided(s, m, k, k + 3, 1) };
        let a_view16 =
            if ta { MatRef::strided(&a16, k, m, m + 3, 1).t() } else { MatRef::strided(&a16, m, k, k + 3, 1) };
        let (b_wide, b_view16) = (MatRef::strided(&wb, k, n, n + 3, 1), MatRef::strided(&b16, k, n, n + 3, 1));
        for threads in [1, 2] {
            let start = values(m * n, 72);
            let (mut want, mut got) = (start.clone(), start);
            gac_nn::par::with_threads(threads, || {
                if expect_amx() {
                    bf16_product(MatMut::row_major(&mut want, m, n), case.a(), case.b(), true);
                } else {
                    kernel::with_precision(Precision::F32, || {
                        kernel::matmul(MatMut::row_major(&mut want, m, n), a_view(&wa), b_wide, true)
                    });
                }
                kernel::matmul(MatMut::row_major(&mut got, m, n), a_view16, b_view16, true);
            });
            let differ = want.iter().zip(&got).filter(|(x, y)| x.to_bits() != y.to_bits()).count();
            assert_eq!(differ, 0, "{m}x{n}x{k}, a transposed: {ta}, {threads} threads");
        }
    }
}

#[test]
fn scalar_head_backward_with_bf16_operands_gives_the_bits_of_the_f32_stored_one() {
    // The actor's head (one hidden layer, a scalar output, the input gradient in bands): with its
    // products on AMX the hidden layer's d loss / d pre-activation is stored as bf16 bits and
    // its column sums come from the f32 rows per block of rows. The products give the bits of
    // the f32-stored run (the hidden weight's gradient, every band of d loss / d input); the
    // hidden bias's gradient and the output layer's, summed per block in the same pass, agree to
    // f32 rounding; 1 and 2 threads, a row count with a partial block.
    use gac_nn::{Activation, Mlp};
    // The input is given as bf16 values, so that its bf16 bits (forward_train_borrowed of bits,
    // the actor's u) must give every bit of the f32 run too, with or without AMX.
    let (rows, n_in, hidden) = (333, 72, 96);
    let x: Vec<f32> = values(rows * n_in, 61).into_iter().map(round_to_bf16).collect();
    let mut x16 = vec![0u16; x.len()];
    kernel::store_bf16(&x, &mut x16);
    let dy = values(rows, 62);
    // Also under the emulated tile kernel, which runs the bf16 storage path on a CPU without AMX
    // too (on AMX it changes nothing).
    for (threads, emulate) in [(1, false), (2, false), (1, true), (2, true)] {
        let run = |a16: bool, input16: bool| {
            emulated(emulate, || {
                kernel::with_precision(Precision::Bf16, || {
                    kernel::with_bf16_operands(a16, || {
                        gac_nn::par::with_threads(threads, || {
                            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(63);
                            let mut head = Mlp::<f32>::new(
                                "head",
                                &[n_in, hidden, 1],
                                Activation::LeakyRelu(0.01),
                                Activation::Tanh,
                                &mut rng,
                            );
                            let ys: Vec<u32> = if input16 {
                                head.forward_train_borrowed(&x16[..], rows).iter().map(|v| v.to_bits()).collect()
                            } else {
                                head.forward_train_borrowed(&x, rows).iter().map(|v| v.to_bits()).collect()
                            };
                            let dx: Vec<std::sync::atomic::AtomicU32> =
                                (0..rows * n_in).map(|_| std::sync::atomic::AtomicU32::new(u32::MAX)).collect();
                            let take = |range: std::ops::Range<usize>, band: &[f32]| {
                                for (r, row) in range.zip(band.chunks_exact(n_in)) {
                                    for (j, v) in row.iter().enumerate() {
                                        dx[r * n_in + j].store(v.to_bits(), Ordering::Relaxed);
                                    }
                                }
                            };
                            if input16 {
                                head.backward_with_input_bands(&x16[..], &dy, &take);
                            } else {
                                head.backward_with_input_bands(&x, &dy, &take);
                            }
                            let mut grads = Vec::new();
                            head.visit_params(&mut |p| grads.push(p.grad.clone()));
                            let stored = head.hidden_gradient_in_bits();
                            (dx.iter().map(|v| v.load(Ordering::Relaxed)).collect::<Vec<u32>>(), grads, ys, stored)
                        })
                    })
                })
            })
        };
        let ((dx16, g16, ys16, stored16), (dx32, g32, ys32, stored32)) = (run(true, false), run(false, false));
        let (dx_in16, g_in16, ys_in16, _) = run(true, true);
        assert!(!stored32, "bf16 operands switched off");
        if expect_amx() || emulate {
            assert!(stored16, "with AMX or its emulation the head must store its gradient as bf16");
        }
        assert!(ys16 == ys32 && ys_in16 == ys16, "outputs");
        assert!(dx_in16 == dx16, "d loss / d input from the bf16 input");
        let same = |a: &[Vec<f32>], b: &[Vec<f32>]| {
            a.iter().zip(b).all(|(u, v)| u.iter().zip(v).all(|(x, y)| x.to_bits() == y.to_bits()))
        };
        assert!(same(&g_in16, &g16), "gradients from the bf16 input, {threads} threads");
        assert!(dx32.iter().all(|&v| v != u32::MAX), "every row of d loss / d input handed over");
        assert!(
            dx16 == dx32,
            "d loss / d input: {} of {} differ",
            dx16.iter().zip(&dx32).filter(|(a, b)| a != b).count(),
            dx32.len()
        );
        // Parameters in order: 0.weight, 0.bias, 2.weight, 2.bias.
        for (p, (a, b)) in g16.iter().zip(&g32).enumerate() {
            if p >= 1 {
                let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                assert!(scale > 1e-3, "parameter {p}: the gradient flowed");
                assert!(a.iter().zip(b).all(|(u, v)| (u - v).abs() <= 1e-5 * scale), "parameter {p}: to f32 rounding");
            } else {
                assert!(
                    a.iter().zip(b).all(|(u, v)| u.to_bits() == v.to_bits()),
                    "parameter {p}: bits, {threads} threads"
                );
            }
        }
    }
}
