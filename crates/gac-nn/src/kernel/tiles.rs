//! The bf16 products behind the entry points: AMX's tile kernel ([`super::amx`]), or, on a thread
//! inside [`super::with_emulated_amx`] on a CPU without AMX, an emulation of it.
//!
//! The emulation rounds both operands to bf16 as the packing does, then multiplies the rounded
//! values with the f32 kernels, so that bf16-stored operands give the bits of f32-stored ones, as
//! they do on AMX. It exists so that the code paths that store operands as bf16 (the layers', the
//! actor's) run, and are tested, on every machine; its bits are not AMX's (another accumulation
//! order), and nothing outside tests turns it on.

use super::amx::{self, TileOut, TileProduct};
use super::cpu::matmul_f32_kernels;
use super::policy::emulating_amx;
use super::{matmul_bands_by_parts, widen, BAND_ROWS};
use crate::bf16::round_to_bf16;
use crate::mat::{MatMut, MatOperand, MatRef};

/// The bf16 product behind every entry point, as [`amx::tile_product`]: on AMX, or emulated on
/// this thread inside [`super::with_emulated_amx`].
pub(super) fn tile_product(p: TileProduct<'_>) {
    if !emulating_amx() {
        return amx::tile_product(p);
    }
    let TileProduct { out, a, b, accumulate, bias, a_sums, .. } = p;
    if let Some(sums) = a_sums {
        let MatOperand::Values(a) = a else { panic!("tile_product: row sums need an f32 a") };
        // Row i of a is column i of d: added in the order of d's rows, as par::add_column_sums adds.
        for kk in 0..a.cols {
            for (i, s) in sums.iter_mut().enumerate().take(a.rows) {
                *s += a.data[i * a.rs + kk * a.cs];
            }
        }
    }
    let (ra, rb) = (rounded(a), rounded(b));
    let (a, b) = (view(&ra, a.rows(), a.cols()), view(&rb, b.rows(), b.cols()));
    match out {
        TileOut::Store(c) => product(c, a, b, accumulate, bias),
        TileOut::Bands(f) => {
            // The rounded operands would be rounded again, to the same values, by the products
            // that `matmul_bands_by_parts` calls: idempotent, so the bits are those of one rounding.
            let mut scratch = Vec::new();
            matmul_bands_by_parts(&mut scratch, a.into(), b, bias, BAND_ROWS * b.cols, f)
        }
    }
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

/// The bf16-rounded values of an operand, row-major (bf16 bits are widened: already rounded).
fn rounded(m: MatOperand<'_, f32>) -> Vec<f32> {
    match m {
        MatOperand::Values(m) => {
            (0..m.rows * m.cols).map(|i| round_to_bf16(m.data[(i / m.cols) * m.rs + (i % m.cols) * m.cs])).collect()
        }
        MatOperand::Bf16(m) => widen::<f32>(m),
    }
}
