//! Strided matrix views, the operands of every product ([`crate::kernel`]): a transpose is a swap
//! of strides and a column block of a weight is a narrower view of the same buffer.
//!
//! Also the one place where a generic `T` is seen as the concrete type it is (`same_type`,
//! `retype`), so that the kernel can pick the f32 or f64 path of a product without a dispatch
//! table in [`crate::Scalar`].

use std::any::TypeId;

/// Whether `T` and `U` are the same type (decided at compile time once monomorphised).
#[inline(always)]
pub(crate) fn same_type<T: 'static, U: 'static>() -> bool {
    TypeId::of::<T>() == TypeId::of::<U>()
}

/// `x` as a `Y`, where `Y` is `X` with a type parameter `T` replaced by `U` and `T` is `U`.
///
/// # Safety
/// `Y` must be `X` written with another name for the same type: `same_type::<T, U>()` holds for
/// the parameter that differs, and nothing else does.
#[inline(always)]
pub(crate) unsafe fn retype<X, Y>(x: X) -> Y {
    assert_eq!(std::mem::size_of::<X>(), std::mem::size_of::<Y>(), "retype: sizes differ");
    let x = std::mem::ManuallyDrop::new(x);
    // SAFETY: X and Y are the same type (the caller's contract), so its bits are a valid Y.
    unsafe { std::mem::transmute_copy::<X, Y>(&x) }
}

/// A read-only strided matrix view over a slice: element (i, j) is `data[i * rs + j * cs]`.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a, T> {
    pub(crate) data: &'a [T],
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
}

/// A mutable strided matrix view; element (i, j) is `data[i * rs + j * cs]`.
#[derive(Debug)]
pub struct MatMut<'a, T> {
    pub(crate) data: &'a mut [T],
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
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

/// A product's operand as its producer stored it: values, or the bf16 bits of values (a
/// producer stores bf16 when every product that reads the buffer rounds its operands to bf16
/// anyway, see [`crate::kernel::bf16_operands`]). The products take either
/// ([`crate::kernel::matmul`], [`crate::kernel::matmul_bands`]) and give the same bits for bf16
/// bits as for the values they were rounded from wherever the product runs on AMX.
#[derive(Clone, Copy, Debug)]
pub enum MatOperand<'a, T> {
    Values(MatRef<'a, T>),
    Bf16(MatRef<'a, u16>),
}

impl<'a, T: crate::Scalar> From<MatRef<'a, T>> for MatOperand<'a, T> {
    fn from(m: MatRef<'a, T>) -> Self {
        MatOperand::Values(m)
    }
}

impl<'a, T: crate::Scalar> From<MatRef<'a, u16>> for MatOperand<'a, T> {
    fn from(m: MatRef<'a, u16>) -> Self {
        MatOperand::Bf16(m)
    }
}

impl<T> MatOperand<'_, T> {
    /// Rows `start..start + len`, as [`MatRef::rows_range`].
    pub fn rows_range(self, start: usize, len: usize) -> Self {
        match self {
            MatOperand::Values(m) => MatOperand::Values(m.rows_range(start, len)),
            MatOperand::Bf16(m) => MatOperand::Bf16(m.rows_range(start, len)),
        }
    }
    /// The transpose, as [`MatRef::t`].
    pub fn t(self) -> Self {
        match self {
            MatOperand::Values(m) => MatOperand::Values(m.t()),
            MatOperand::Bf16(m) => MatOperand::Bf16(m.t()),
        }
    }
    pub fn rows(&self) -> usize {
        match self {
            MatOperand::Values(m) => m.rows,
            MatOperand::Bf16(m) => m.rows,
        }
    }
    pub fn cols(&self) -> usize {
        match self {
            MatOperand::Values(m) => m.cols,
            MatOperand::Bf16(m) => m.cols,
        }
    }
}
