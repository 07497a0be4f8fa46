//! Row bookkeeping shared by the actors: step-major layouts, per-state gathers and scatters, and
//! the buffers and blocks of the passes.

use gac_nn::par;
use gac_nn::{Activation, Scalar};

pub(super) const LEAKY: Activation = Activation::LEAKY;

/// Rows per partial column sum of a gradient stored in bf16 from a band product's callback
/// (d loss / d t, dp): the band products hand out whole blocks of `BAND_ROWS`, so no band shares a
/// block's sums with another (`RowWriter::write` checks it).
pub(super) const BLOCK_SUM_ROWS: usize = gac_nn::kernel::BAND_ROWS;

/// Grows `v` to at least `len` (never shrinks), then returns its first `len` elements.
pub(super) fn buf<T: Copy + Default>(v: &mut Vec<T>, len: usize) -> &mut [T] {
    if v.len() < len {
        v.resize(len, T::default());
    }
    &mut v[..len]
}

/// `dst[r] = src[row_state[r]]` for rows of width `w`.
pub(super) fn gather_rows<T: Copy>(src: &[T], w: usize, row_state: impl Iterator<Item = usize>, dst: &mut [T]) {
    for (d, s) in dst.chunks_exact_mut(w).zip(row_state) {
        d.copy_from_slice(&src[s * w..(s + 1) * w]);
    }
}

/// `dst[row_state[r]] += src[r]` for rows of width `w`.
pub(super) fn scatter_add_rows<T: Scalar>(src: &[T], w: usize, row_state: impl Iterator<Item = usize>, dst: &mut [T]) {
    for (s_row, st) in src.chunks_exact(w).zip(row_state) {
        for (d, &v) in dst[st * w..(st + 1) * w].iter_mut().zip(s_row) {
            *d += v;
        }
    }
}

/// [`scatter_add_rows`] split over the product threads by destination rows when `row_state` is
/// sorted (the kept candidates come state by state): each destination row then adds its source
/// rows in the same order as on one thread.
pub(super) fn scatter_add_rows_par<T: Scalar>(src: &[T], w: usize, row_state: &[usize], dst: &mut [T]) {
    let n_states = dst.len() / w;
    let parts = par::parts(n_states, (row_state.len() / n_states.max(1)).max(1) * w);
    if parts <= 1 || !row_state.is_sorted() {
        return scatter_add_rows(src, w, row_state.iter().copied(), dst);
    }
    let states = par::split_rows(dst, w, n_states, parts).enumerate().map(|(i, d)| {
        let s = par::part_rows(n_states, parts, i);
        let rows = row_state.partition_point(|&r| r < s.start)..row_state.partition_point(|&r| r < s.end);
        (s.start, rows, d)
    });
    par::run(states, |(first, rows, d)| {
        scatter_add_rows(&src[rows.start * w..rows.end * w], w, row_state[rows].iter().map(|&r| r - first), d)
    });
}

/// `acc += v`, element by element.
pub(super) fn add_into<T: Scalar>(acc: &mut [T], v: &[T]) {
    for (a, &x) in acc.iter_mut().zip(v) {
        *a += x;
    }
}

/// `[rows, dims]` (candidate-major) into `[dims, rows]` (step-major, row `d * rows + r`).
pub(super) fn to_step_major<T: Copy>(src: &[T], rows: usize, dims: usize, dst: &mut [T]) {
    for d in 0..dims {
        for r in 0..rows {
            dst[d * rows + r] = src[r * dims + d];
        }
    }
}

/// The inverse of [`to_step_major`].
pub(super) fn from_step_major<T: Copy>(src: &[T], rows: usize, dims: usize, dst: &mut [T]) {
    for d in 0..dims {
        for r in 0..rows {
            dst[r * dims + d] = src[d * rows + r];
        }
    }
}
