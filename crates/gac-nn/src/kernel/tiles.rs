//! The bf16 products behind the entry points: AMX's tile kernel ([`super::amx`]), or, on a thread
//! inside [`super::with_emulated_amx`] on a CPU without AMX, an emulation of it.
//!
//! The emulation rounds both operands to bf16 as the packing does, then multiplies the rounded
//! values with the f32 kernels, so that bf16-stored operands give the bits of f32-stored ones, as
//! they do on AMX. It exists so that the code paths that store operands as bf16 (the layers', the
//! actor's) run, and are tested, on every machine; its bits are not AMX's (another accumulation
//! order), and nothing outside tests turns it on.

use super::cpu::matmul_f32_kernels;
use super::policy::emulating_amx;
use super::{amx, matmul_bands_by_parts, widen, BandFn, BAND_ROWS};
use crate::bf16::round_to_bf16;
use crate::mat::{MatMut, MatOperand, MatRef};

/// `c (+)= a b`, or `c = a b + bias`; `a_sums[i] +=` the sum of row i of `a` (k in order), the
/// bias gradient of a weight gradient `d^T x`.
#[allow(clippy::too_many_arguments)]
pub(super) fn matmul(
    c: MatMut<'_, f32>,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    accumulate: bool,
    bias: Option<&[f32]>,
    a_sums: Option<&mut [f32]>,
    threads: usize,
) {
    if !emulating_amx() {
        return amx::matmul(c, a, b, accumulate, bias, a_sums, threads);
    }
    if let Some(sums) = a_sums {
        // Row i of a is column i of d: added in the order of d's rows, as par::add_column_sums adds.
        for kk in 0..a.cols {
            for (i, s) in sums.iter_mut().enumerate().take(a.rows) {
                *s += a.data[i * a.rs + kk * a.cs];
            }
        }
    }
    let (ra, rb) = (rounded(a), rounded(b));
    product(c, view(&ra, a.rows, a.cols), view(&rb, b.rows, b.cols), accumulate, bias)
}

/// [`matmul`] with `a` as bf16 bits.
pub(super) fn matmul_a16(c: MatMut<'_, f32>, a: MatRef<'_, u16>, b: MatRef<'_, f32>, accumulate: bool, threads: usize) {
    if !emulating_amx() {
        return amx::matmul_a16(c, a, b, accumulate, threads);
    }
    let (wa, rb) = (widen::<f32>(a), rounded(b));
    product(c, view(&wa, a.rows, a.cols), view(&rb, b.rows, b.cols), accumulate, None)
}

/// [`matmul`] with both operands as bf16 bits.
pub(super) fn matmul_ab16(
    c: MatMut<'_, f32>,
    a: MatRef<'_, u16>,
    b: MatRef<'_, u16>,
    accumulate: bool,
    threads: usize,
) {
    if !emulating_amx() {
        return amx::matmul_ab16(c, a, b, accumulate, threads);
    }
    let (wa, wb) = (widen::<f32>(a), widen::<f32>(b));
    product(c, view(&wa, a.rows, a.cols), view(&wb, b.rows, b.cols), accumulate, None)
}

/// `f` on the bands of `a b (+ bias)`, `a` as values or bf16 bits.
pub(super) fn matmul_bands(
    a: MatOperand<'_, f32>,
    b: MatRef<'_, f32>,
    bias: Option<&[f32]>,
    f: BandFn<'_, f32>,
    threads: usize,
) {
    if !emulating_amx() {
        return match a {
            MatOperand::Values(a) => amx::matmul_bands(a, b, bias, f, threads),
            MatOperand::Bf16(a) => amx::matmul_bands_a16(a, b, bias, f, threads),
        };
    }
    let wa = match a {
        MatOperand::Values(a) => rounded(a),
        MatOperand::Bf16(a) => widen::<f32>(a),
    };
    let rb = rounded(b);
    // The rounded operands would be rounded again, to the same values, by the products that
    // `matmul_bands_by_parts` calls: idempotent, so the bits are those of one rounding.
    let mut scratch = Vec::new();
    let (a, b) = (view(&wa, a.rows(), a.cols()), view(&rb, b.rows, b.cols));
    matmul_bands_by_parts(&mut scratch, a, b, bias, BAND_ROWS * b.cols, f)
}

fn product(c: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>, accumulate: bool, bias: Option<&[f32]>) {
    let mut c = c;
    match bias {
        Some(bias) => {
            super::fill_rows(&mut c, bias);
            matmul_f32_kernels(c, a, b, true)
        }
        None => matmul_f32_kernels(c, a, b, accumulate),
    }
}

fn view(data: &[f32], rows: usize, cols: usize) -> MatRef<'_, f32> {
    MatRef::row_major(data, rows, cols)
}

/// The bf16-rounded values of a view, row-major.
fn rounded(m: MatRef<'_, f32>) -> Vec<f32> {
    (0..m.rows * m.cols).map(|i| round_to_bf16(m.data[(i / m.cols) * m.rs + (i % m.cols) * m.cs])).collect()
}
