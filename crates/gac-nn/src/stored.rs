//! A buffer that one producer writes row by row and products then read, stored as its values or,
//! where every product that reads it runs in bf16, as their bf16 bits: half the bytes, the same
//! product bits. The owner decides once, when it readies the buffer for a pass
//! ([`RowStore::prepare`], which asks [`crate::kernel::bf16_operands`] with the buffer's readers),
//! writes rows through a [`RowWriter`] without knowing which form it writes, and hands the buffer
//! on as an [`Operand`].

use std::ops::Range;

use crate::bf16::{bf16_to_f32, Operand};
use crate::ensure_len;
use crate::kernel::{bf16_operands, store_bf16};
use crate::mat::{MatOperand, MatRef};
use crate::par::DisjointRows;
use crate::scalar::Scalar;

/// Rows of `width` values, stored as values or as bf16 bits (see the module). Stored as bits, it
/// can also keep the column sums of the values before rounding, per block of rows (what a bias
/// gradient adds up when the buffer is a layer's output gradient). Buffers only grow.
#[derive(Clone, Debug, Default)]
pub struct RowStore<T> {
    values: Vec<T>,
    bits: Vec<u16>,
    sums: Vec<T>,
    /// [`RowStore::writer_and_spare`]'s scratch while the values are in use.
    spare: Vec<T>,
    bf16: bool,
    rows: usize,
    width: usize,
    /// Rows per block of `sums`; 0 for none.
    sum_rows: usize,
}

impl<T: Scalar> RowStore<T> {
    pub fn new() -> Self {
        Self::default()
    }

    /// Readies `rows` rows of `width` for a pass: as bf16 bits where every one of `readers`
    /// (`(m, n, k)` of each product that will read the buffer) runs in bf16, else as values.
    pub fn prepare(&mut self, rows: usize, width: usize, readers: &[(usize, usize, usize)]) {
        self.prepare_as(rows, width, bf16_operands::<T>(readers), 0)
    }

    /// [`RowStore::prepare`], keeping, when stored as bits, the values' column sums per block of
    /// `sum_rows` rows. Writes must then cover whole blocks ([`RowWriter::write`]).
    pub fn prepare_summed(&mut self, rows: usize, width: usize, readers: &[(usize, usize, usize)], sum_rows: usize) {
        assert!(sum_rows > 0, "RowStore: blocks of no rows");
        self.prepare_as(rows, width, bf16_operands::<T>(readers), sum_rows)
    }

    /// Readies the buffer as bits when `bf16` (a decision its owner took with
    /// [`crate::kernel::bf16_operands`] and a condition of its own), else as values.
    pub fn prepare_as(&mut self, rows: usize, width: usize, bf16: bool, sum_rows: usize) {
        (self.rows, self.width, self.bf16, self.sum_rows) = (rows, width, bf16, sum_rows);
        if bf16 {
            ensure_len(&mut self.bits, rows * width);
            if sum_rows > 0 {
                ensure_len(&mut self.sums, rows.div_ceil(sum_rows) * width);
            }
        } else {
            ensure_len(&mut self.values, rows * width);
        }
    }

    /// Whether the last [`RowStore::prepare`] chose bf16 bits.
    pub fn is_bf16(&self) -> bool {
        self.bf16
    }

    /// Writes rows of the buffer, as many threads at once as have rows of their own.
    pub fn writer(&mut self) -> RowWriter<'_, T> {
        self.writer_and_spare().0
    }

    /// [`RowStore::writer`], and a scratch buffer to use beside it (a band product's fallback
    /// room): the values' buffer where the store holds bits, else a spare one of its own (empty
    /// until used).
    pub fn writer_and_spare(&mut self) -> (RowWriter<'_, T>, &mut Vec<T>) {
        let (len, width) = (self.rows * self.width, self.width);
        let (values, bits, spare): (&mut [T], &mut [u16], &mut Vec<T>) = if self.bf16 {
            (&mut [], &mut self.bits[..len], &mut self.values)
        } else {
            (&mut self.values[..len], &mut [], &mut self.spare)
        };
        let sums_len = if self.bf16 && self.sum_rows > 0 { self.rows.div_ceil(self.sum_rows) * width } else { 0 };
        let writer = RowWriter {
            values: DisjointRows::new(values, width),
            bits: DisjointRows::new(bits, width),
            sums: DisjointRows::new(&mut self.sums[..sums_len], width),
            bf16: self.bf16,
            rows: self.rows,
            width,
            sum_rows: self.sum_rows,
        };
        (writer, spare)
    }

    /// The values to write in place, from one thread (a buffer that holds values).
    #[track_caller]
    pub fn values_mut(&mut self) -> &mut [T] {
        assert!(!self.bf16, "RowStore: the buffer is stored as bf16 bits");
        &mut self.values[..self.rows * self.width]
    }

    /// The whole buffer as a product's operand (bits with their block sums, if kept).
    pub fn operand(&self) -> Operand<'_, T> {
        let len = self.rows * self.width;
        if self.bf16 {
            let sums =
                if self.sum_rows > 0 { &self.sums[..self.rows.div_ceil(self.sum_rows) * self.width] } else { &[] };
            Operand::Bf16 { bits: &self.bits[..len], block_sums: sums }
        } else {
            Operand::Values(&self.values[..len])
        }
    }

    /// Rows `r` as a row-major matrix operand.
    #[track_caller]
    pub fn mat(&self, r: Range<usize>) -> MatOperand<'_, T> {
        assert!(r.end <= self.rows, "RowStore: rows {r:?} of {}", self.rows);
        let (w, n) = (self.width, r.len());
        if self.bf16 {
            MatOperand::Bf16(MatRef::row_major(&self.bits[r.start * w..r.end * w], n, w))
        } else {
            MatOperand::Values(MatRef::row_major(&self.values[r.start * w..r.end * w], n, w))
        }
    }

    /// The values: the buffer's own, or, where it holds bits, the bits widened into the values'
    /// buffer (grown once, then reused).
    pub fn widened(&mut self) -> &[T] {
        let len = self.rows * self.width;
        if self.bf16 {
            ensure_len(&mut self.values, len);
            for (v, &b) in self.values[..len].iter_mut().zip(&self.bits[..len]) {
                *v = T::of(bf16_to_f32(b) as f64);
            }
        }
        &self.values[..len]
    }

    /// The values' buffer as scratch, for a pass that neither writes nor reads this store in
    /// between (a band product's fallback, which needs room for a whole product): values it held
    /// are gone (bits and sums are not touched), and [`RowStore::prepare`] readies it again.
    pub fn scratch_buffer(&mut self) -> &mut Vec<T> {
        &mut self.values
    }

    /// The values, for a reader that needs them as such.
    #[track_caller]
    pub fn values(&self) -> &[T] {
        assert!(!self.bf16, "RowStore: the buffer is stored as bf16 bits");
        &self.values[..self.rows * self.width]
    }
}

/// Writes the rows of a [`RowStore`]: each row is computed in its final place when the buffer
/// holds values, or in a scratch row that is then rounded into the bits (and added into its
/// block's sums).
pub struct RowWriter<'a, T> {
    values: DisjointRows<'a, T>,
    bits: DisjointRows<'a, u16>,
    sums: DisjointRows<'a, T>,
    bf16: bool,
    rows: usize,
    width: usize,
    sum_rows: usize,
}

impl<T: Scalar> RowWriter<'_, T> {
    /// A scratch row for [`RowWriter::row`]: `width` values when the buffer holds bits, else
    /// nothing (no allocation).
    pub fn scratch(&self) -> Vec<T> {
        if self.bf16 {
            vec![T::zero(); self.width]
        } else {
            Vec::new()
        }
    }

    /// The place to compute row `i` in: the row itself, or `scratch` (from
    /// [`RowWriter::scratch`]) when the buffer holds bits, which [`RowWriter::commit`] then
    /// stores.
    ///
    /// # Safety
    /// No two rows or row ranges alive at the same time, from this writer's methods, may share a
    /// row.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn row<'s>(&'s self, i: usize, scratch: &'s mut [T]) -> &'s mut [T] {
        if self.bf16 {
            &mut scratch[..self.width]
        } else {
            // SAFETY: the caller's contract.
            unsafe { self.values.rows(i..i + 1) }
        }
    }

    /// Stores row `i`'s values, computed in [`RowWriter::row`]'s place: rounded into the bits
    /// when the buffer holds them (nothing to do otherwise). No block sums: use
    /// [`RowWriter::write`] for a buffer that keeps them.
    ///
    /// # Safety
    /// As [`RowWriter::row`].
    pub unsafe fn commit(&self, i: usize, row: &[T]) {
        if self.bf16 {
            assert_eq!(self.sum_rows, 0, "RowWriter::commit on a buffer with block sums: use write");
            // SAFETY: the caller's contract.
            store_bf16(&row[..self.width], unsafe { self.bits.rows(i..i + 1) });
        }
    }

    /// Rows `range` as values in place (a buffer that holds values).
    ///
    /// # Safety
    /// As [`RowWriter::row`].
    #[allow(clippy::mut_from_ref)]
    #[track_caller]
    pub unsafe fn value_rows(&self, range: Range<usize>) -> &mut [T] {
        assert!(!self.bf16, "RowWriter: the buffer is stored as bf16 bits");
        // SAFETY: the caller's contract.
        unsafe { self.values.rows(range) }
    }

    /// Writes rows `range`, `f(i, row)` computing row i's values, then stores them: in place, or
    /// rounded into the bits with their column sums added into the block's (zeroed first). With
    /// block sums, `range` must start at a block boundary and end at one or at the last row.
    ///
    /// # Safety
    /// As [`RowWriter::row`].
    #[track_caller]
    pub unsafe fn write(&self, range: Range<usize>, mut f: impl FnMut(usize, &mut [T])) {
        let w = self.width;
        if !self.bf16 {
            // SAFETY: the caller's contract.
            let out = unsafe { self.values.rows(range.clone()) };
            for (i, row) in range.zip(out.chunks_exact_mut(w)) {
                f(i, row);
            }
            return;
        }
        // SAFETY: the caller's contract.
        let bits = unsafe { self.bits.rows(range.clone()) };
        let mut row = vec![T::zero(); w];
        if self.sum_rows == 0 {
            for (i, bits) in range.zip(bits.chunks_exact_mut(w)) {
                f(i, &mut row);
                store_bf16(&row, bits);
            }
            return;
        }
        let s = self.sum_rows;
        assert!(
            range.start.is_multiple_of(s) && (range.end.is_multiple_of(s) || range.end == self.rows),
            "RowWriter: rows {range:?} are not whole blocks of {s}"
        );
        let blocks = range.start / s..range.end.div_ceil(s);
        // SAFETY: the blocks are the range's own (whole blocks, checked above).
        let sums = unsafe { self.sums.rows(blocks.clone()) };
        sums.fill(T::zero());
        for (i, bits) in range.zip(bits.chunks_exact_mut(w)) {
            f(i, &mut row);
            let sum = &mut sums[(i / s - blocks.start) * w..][..w];
            for (acc, &v) in sum.iter_mut().zip(&row) {
                *acc += v;
            }
            store_bf16(&row, bits);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bf16::{bf16_to_f32, f32_to_bf16};

    fn value(i: usize, j: usize) -> f32 {
        ((i * 31 + j * 7) % 97) as f32 / 13.0 - 3.5
    }

    /// Writes `rows` x `width` in bands of `band` rows (several threads' worth, in any order).
    fn fill(store: &mut RowStore<f32>, rows: usize, band: usize) {
        let w = store.writer();
        let bands: Vec<_> = (0..rows).step_by(band).map(|s| s..(s + band).min(rows)).collect();
        for r in bands.into_iter().rev() {
            // SAFETY: the bands are disjoint.
            unsafe { w.write(r, |i, row| row.iter_mut().enumerate().for_each(|(j, v)| *v = value(i, j))) }
        }
    }

    #[test]
    fn bits_with_block_sums_of_the_values_and_a_short_last_block() {
        let (rows, width, block) = (70, 5, 32);
        let mut store = RowStore::<f32>::new();
        store.prepare_as(rows, width, true, block);
        fill(&mut store, rows, block);
        let Operand::Bf16 { bits, block_sums } = store.operand() else { panic!("stored as values") };
        assert_eq!(bits.len(), rows * width);
        for i in 0..rows {
            for j in 0..width {
                assert_eq!(bits[i * width + j], f32_to_bf16(value(i, j)), "row {i} col {j}");
            }
        }
        // Three blocks: 32, 32 and the last 6 rows; the sums are of the values before rounding,
        // added in row order.
        assert_eq!(block_sums.len(), 3 * width);
        for b in 0..3 {
            for j in 0..width {
                let sum = (b * block..((b + 1) * block).min(rows)).fold(0.0f32, |acc, i| acc + value(i, j));
                assert_eq!(block_sums[b * width + j].to_bits(), sum.to_bits(), "block {b} col {j}");
            }
        }
        // The values, widened from the bits.
        let bits = bits.to_vec();
        assert!(store.widened().iter().zip(&bits).all(|(&v, &b)| v == bf16_to_f32(b)));
    }

    #[test]
    fn values_in_place_and_the_form_follows_each_prepare() {
        let (rows, width) = (9, 4);
        let mut store = RowStore::<f32>::new();
        store.prepare_as(rows, width, false, 32);
        fill(&mut store, rows, 4);
        assert!(!store.is_bf16());
        let expected: Vec<f32> = (0..rows * width).map(|k| value(k / width, k % width)).collect();
        assert_eq!(store.values(), &expected[..]);
        assert_eq!(store.widened(), &expected[..]);
        assert!(matches!(store.mat(2..5), MatOperand::Values(m) if m.rows == 3 && m.data[0] == value(2, 0)));
        // Row by row, bits: `row` hands out the scratch, `commit` rounds it in.
        store.prepare_as(rows, width, true, 0);
        let w = store.writer();
        let mut scratch = w.scratch();
        for i in 0..rows {
            // SAFETY: one row at a time.
            unsafe {
                let row = w.row(i, &mut scratch);
                row.iter_mut().enumerate().for_each(|(j, v)| *v = -value(i, j));
                w.commit(i, row);
            }
        }
        assert!(store.is_bf16());
        let MatOperand::Bf16(m) = store.mat(1..2) else { panic!("stored as values") };
        assert_eq!(m.data[..width], (0..width).map(|j| f32_to_bf16(-value(1, j))).collect::<Vec<_>>()[..]);
        // And back to values: nothing of the bits shows.
        store.prepare_as(rows, width, false, 0);
        fill(&mut store, rows, rows);
        assert_eq!(store.values(), &expected[..]);
    }

    #[test]
    #[should_panic(expected = "not whole blocks")]
    fn a_write_that_splits_a_block_of_sums_panics() {
        let mut store = RowStore::<f32>::new();
        store.prepare_as(64, 2, true, 32);
        let w = store.writer();
        // SAFETY: one range.
        unsafe { w.write(16..48, |_, _| {}) }
    }

    #[test]
    #[should_panic(expected = "use write")]
    fn commit_on_a_store_with_sums_panics() {
        let mut store = RowStore::<f32>::new();
        store.prepare_as(4, 2, true, 2);
        let w = store.writer();
        let mut scratch = w.scratch();
        // SAFETY: one row.
        unsafe {
            let row = w.row(0, &mut scratch);
            w.commit(0, row);
        }
    }
}
