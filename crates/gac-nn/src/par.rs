//! Element-wise loops over rows, split over the product threads.
//!
//! Measured in the paper-preset iteration (BENCHMARKS.md, "The paper iteration in bf16"): once
//! the products ran on both cores, the GRU gates, their backward, the cosine embeddings and the
//! actor's gathers still ran on one and took about a fifth of the time. The rows of such a loop
//! do not depend on one another, so a part computes exactly the bits the whole loop would: the
//! results are the same for every thread count (tested here and in tests/parallel.rs).
//!
//! Two parts go to the AMX helper thread when it is free (as the products' two parts do), so the
//! one thread that spins between products also takes the loops between them and stays warm.

use std::ops::Range;
use std::sync::Mutex;

use crate::kernel;

/// Elements (rows x row work) below which a loop stays on the calling thread: handing a part to
/// another thread costs some microseconds, about what 20-30k simple element updates take.
pub const MIN_PART_WORK: usize = 32 * 1024;

/// How many parts to cut `rows` rows of about `row_work` element updates each into: one below
/// 2 x [`MIN_PART_WORK`], else up to [`kernel::threads`].
pub fn parts(rows: usize, row_work: usize) -> usize {
    let work = rows.saturating_mul(row_work);
    let t = kernel::threads();
    if t <= 1 || work < 2 * MIN_PART_WORK {
        return 1;
    }
    t.min(rows).min(work / MIN_PART_WORK).max(1)
}

/// The rows of part `i` of `parts` over `rows` rows: contiguous, in order, sizes differing by at
/// most one.
pub fn part_rows(rows: usize, parts: usize, i: usize) -> Range<usize> {
    i * rows / parts..(i + 1) * rows / parts
}

/// `buf` (rows of `row_len`) cut into the row ranges of [`part_rows`], in order; `buf` may be
/// longer than `rows * row_len` (the rest is left out). Allocates nothing.
pub fn split_rows<T>(buf: &mut [T], row_len: usize, rows: usize, parts: usize) -> impl Iterator<Item = &mut [T]> {
    assert!(buf.len() >= rows * row_len, "split_rows: {} values for {rows} rows of {row_len}", buf.len());
    let mut rest = &mut buf[..rows * row_len];
    (0..parts).map(move |i| {
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(part_rows(rows, parts, i).len() * row_len);
        rest = tail;
        head
    })
}

/// Runs `f` on every state, in parallel where there are several: the states are the parts' own
/// data (their row range and the output rows they write), built by the caller with
/// [`part_rows`] and [`split_rows`]. Up to [`INLINE_PARTS`] states need no allocation.
///
/// A part may run on another thread, which does not see this thread's settings
/// ([`kernel::with_threads`], [`kernel::with_precision`], frozen scopes): parts are element-wise
/// loops and must not call products or `par` themselves.
pub fn run<S: Send>(states: impl IntoIterator<Item = S>, f: impl Fn(S) + Sync) {
    let mut states = states.into_iter();
    let Some(first) = states.next() else { return };
    let Some(second) = states.next() else { return f(first) };
    let inline: [Mutex<Option<S>>; INLINE_PARTS] = std::array::from_fn(|_| Mutex::new(None));
    let mut overflow = Vec::new();
    let mut n = 0;
    for s in [first, second].into_iter().chain(states) {
        match inline.get(n) {
            Some(cell) => *cell.lock().unwrap_or_else(|e| e.into_inner()) = Some(s),
            None => overflow.push(Mutex::new(Some(s))),
        }
        n += 1;
    }
    crate::amx::run_parts(n, &|i| {
        let cell = inline.get(i).unwrap_or_else(|| &overflow[i - INLINE_PARTS]);
        let state = cell.lock().unwrap_or_else(|e| e.into_inner()).take();
        f(state.expect("par::run: every part runs once"))
    });
}

/// A buffer of rows written from several threads at once, each thread its own rows: the outputs
/// of [`crate::kernel::matmul_bands`]'s callbacks, whose row ranges the kernel hands out
/// disjoint.
pub struct DisjointRows<'a, T> {
    ptr: *mut T,
    rows: usize,
    row_len: usize,
    _buf: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: the rows handed out by `rows` are disjoint (its contract), so sharing the wrapper
// shares no element between threads.
unsafe impl<T: Send> Send for DisjointRows<'_, T> {}
// SAFETY: as above.
unsafe impl<T: Send> Sync for DisjointRows<'_, T> {}

impl<'a, T> DisjointRows<'a, T> {
    /// The whole rows of `buf` (`row_len` values each; a shorter tail is left out).
    pub fn new(buf: &'a mut [T], row_len: usize) -> Self {
        let rows = buf.len().checked_div(row_len).unwrap_or(0);
        Self { ptr: buf.as_mut_ptr(), rows, row_len, _buf: std::marker::PhantomData }
    }

    /// Rows `r` of the buffer.
    ///
    /// # Safety
    /// No two slices alive at the same time may share a row.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn rows(&self, r: Range<usize>) -> &mut [T] {
        assert!(r.start <= r.end && r.end <= self.rows, "DisjointRows: rows {r:?} of {}", self.rows);
        // SAFETY: inside the buffer (checked); exclusive by the caller's contract.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(r.start * self.row_len), r.len() * self.row_len) }
    }
}

/// Parts whose states [`run`] keeps on the stack.
pub const INLINE_PARTS: usize = 8;

/// `f(rows, out_rows)` over the parts of `rows` rows, `out` holding `row_len` values per row:
/// the common case of a loop with one output.
pub fn for_rows<T: Send>(
    out: &mut [T],
    row_len: usize,
    rows: usize,
    row_work: usize,
    f: impl Fn(Range<usize>, &mut [T]) + Sync,
) {
    let n = parts(rows, row_work);
    run(split_rows(out, row_len, rows, n).enumerate(), |(i, o)| f(part_rows(rows, n, i), o));
}

/// `acc[j] += sum over rows of m[row][j]`, `m` row-major with rows of `acc.len()`: the bias
/// gradients. Split by columns, each part summing all rows for its columns in order, so every
/// sum is added up in the same order whatever the thread count.
pub fn add_column_sums<T: crate::Scalar>(acc: &mut [T], m: &[T]) {
    let width = acc.len();
    if width == 0 {
        return;
    }
    let rows = m.len() / width;
    let n = parts(width, rows);
    let mut start = 0;
    let states = split_rows(acc, 1, width, n).map(|part| {
        let cols = start..start + part.len();
        start = cols.end;
        (cols, part)
    });
    run(states, |(cols, part)| {
        for row in m.chunks_exact(width) {
            for (a, &v) in part.iter_mut().zip(&row[cols.clone()]) {
                *a += v;
            }
        }
    });
}

/// `dst.copy_from_slice(src)`, large copies split over the product threads.
pub fn copy<T: Copy + Send + Sync>(dst: &mut [T], src: &[T]) {
    assert_eq!(dst.len(), src.len(), "par::copy: lengths differ");
    let len = dst.len();
    for_rows(dst, 1, len, 1, |rows, part| part.copy_from_slice(&src[rows]));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_parts_cover_every_row_once_in_order() {
        for rows in [1, 2, 3, 7, 100, 8193] {
            for n in 1..=5usize.min(rows) {
                let mut next = 0;
                for i in 0..n {
                    let r = part_rows(rows, n, i);
                    assert_eq!(r.start, next);
                    assert!(r.len() == rows / n || r.len() == rows / n + 1);
                    next = r.end;
                }
                assert_eq!(next, rows);
            }
        }
    }

    #[test]
    fn small_loops_stay_on_one_thread_and_large_ones_split() {
        kernel::with_threads(2, || {
            assert_eq!(parts(10, 10), 1);
            assert_eq!(parts(1, 1 << 20), 1, "one row cannot be split");
            assert_eq!(parts(8192, 400), 2);
        });
        kernel::with_threads(1, || assert_eq!(parts(8192, 400), 1));
    }

    #[test]
    fn every_part_writes_its_own_rows() {
        let (rows, w) = (1001, 97);
        let mut out = vec![0.0f64; rows * w + 5];
        kernel::with_threads(3, || {
            for_rows(&mut out, w, rows, 1 << 10, |range, o| {
                for (r, row) in range.zip(o.chunks_exact_mut(w)) {
                    for (j, v) in row.iter_mut().enumerate() {
                        *v += (r * w + j) as f64;
                    }
                }
            })
        });
        for (i, v) in out[..rows * w].iter().enumerate() {
            assert_eq!(*v, i as f64);
        }
        assert!(out[rows * w..].iter().all(|&v| v == 0.0), "past the rows nothing is written");
    }

    #[test]
    fn a_panic_in_a_part_reaches_the_caller() {
        let result = std::panic::catch_unwind(|| {
            kernel::with_threads(2, || {
                run(vec![0usize, 1], |i| {
                    if i == 1 {
                        panic!("part 1 failed");
                    }
                })
            })
        });
        assert!(result.is_err());
        // The helper is free again afterwards.
        let mut out = vec![0u8; 2 * MIN_PART_WORK];
        kernel::with_threads(2, || for_rows(&mut out, 1, 2 * MIN_PART_WORK, 1, |_, o| o.fill(1)));
        assert!(out.iter().all(|&v| v == 1));
    }

    #[test]
    fn column_sums_are_the_same_bits_on_any_thread_count() {
        let (rows, width) = (3000, 1200);
        let m: Vec<f32> = (0..rows * width).map(|i| ((i * 7919) % 2001) as f32 * 1e-3 - 1.0).collect();
        let sums = |threads| {
            let mut acc: Vec<f32> = (0..width).map(|j| j as f32 * 0.5).collect();
            kernel::with_threads(threads, || add_column_sums(&mut acc, &m));
            acc
        };
        let one = sums(1);
        assert_eq!(one, sums(2));
        assert_eq!(one, sums(3));
        let by_rows: Vec<f32> =
            (0..width).map(|j| (0..rows).fold(j as f32 * 0.5, |acc, r| acc + m[r * width + j])).collect();
        assert_eq!(one, by_rows, "row by row, in order");
    }
}
