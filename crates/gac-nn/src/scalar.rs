//! The floating-point types the layers are generic over: f32 for training, f64 for gradient checks.

use std::fmt::{Debug, Display};
use std::iter::Sum;
use std::ops::{AddAssign, DivAssign, MulAssign, SubAssign};

use num_traits::Float;

use crate::kernel::{MatMut, MatRef};

/// A real scalar: f32 or f64. The product dispatch lives here so that the kernel can call the
/// concrete faer or gemm instantiation without the layers knowing which.
pub trait Scalar:
    Float + Default + Debug + Display + Send + Sync + 'static + AddAssign + SubAssign + MulAssign + DivAssign + Sum
{
    /// The safetensors dtype of this scalar.
    const DTYPE: safetensors::Dtype;
    /// A short name for messages ("f32", "f64").
    const NAME: &'static str;
    /// Whether producers may store bf16 operands for this type's products (f32 only; see
    /// [`crate::kernel::bf16_operands`]).
    const BF16_OPERANDS: bool = false;

    fn of(x: f64) -> Self;
    fn as_f64(self) -> f64;
    /// tanh for the layers: vectorisable polynomial for f32 ([`crate::math`]), std for f64.
    fn tanh_act(self) -> Self;
    /// 1 / (1 + e^-x), likewise.
    fn sigmoid(self) -> Self;
    /// cos(pi x), likewise (see [`crate::math::cos_pi_f32`]).
    fn cos_pi(self) -> Self;

    /// `c (+)= a * b` through the kernel selected for this type; see [`crate::kernel::matmul`].
    fn matmul_dispatch(c: MatMut<'_, Self>, a: MatRef<'_, Self>, b: MatRef<'_, Self>, accumulate: bool);
    /// `c = a * b + bias` per row, likewise; see [`crate::kernel::matmul_bias`].
    fn matmul_bias_dispatch(c: MatMut<'_, Self>, a: MatRef<'_, Self>, b: MatRef<'_, Self>, bias: &[Self]) {
        crate::kernel::matmul_bias_by_rows(c, a, b, bias)
    }
    /// `c (+)= d^T x` and `sums += column sums of d`; see
    /// [`crate::kernel::matmul_tn_column_sums`].
    fn tn_column_sums_dispatch(
        c: MatMut<'_, Self>,
        d: &[Self],
        x: MatRef<'_, Self>,
        accumulate: bool,
        sums: &mut [Self],
    ) {
        crate::kernel::matmul_tn_column_sums_by_pass(c, d, x, accumulate, sums)
    }
    /// `f` on the bands of `a * b + bias`; see [`crate::kernel::matmul_bands`].
    fn matmul_bands_dispatch(
        scratch: &mut Vec<Self>,
        a: MatRef<'_, Self>,
        b: MatRef<'_, Self>,
        bias: Option<&[Self]>,
        row_work: usize,
        f: crate::kernel::BandFn<'_, Self>,
    ) {
        crate::kernel::matmul_bands_by_parts(scratch, a, b, bias, row_work, f)
    }
    /// `c = act(a b + bias)`, likewise; see [`crate::kernel::matmul_bias_act`].
    fn matmul_bias_act_dispatch(
        c: MatMut<'_, Self>,
        a: MatRef<'_, Self>,
        b: MatRef<'_, Self>,
        bias: &[Self],
        act: crate::Activation,
    ) {
        crate::kernel::matmul_bias_then_act(c, a, b, bias, act)
    }
    /// `c (+)= a b` with `a` as bf16 bits; see [`crate::kernel::matmul_a16`].
    fn matmul_a16_dispatch(c: MatMut<'_, Self>, a: MatRef<'_, u16>, b: MatRef<'_, Self>, accumulate: bool) {
        crate::kernel::matmul_a16_widened(c, a, b, accumulate)
    }
    /// `c (+)= a b` with both as bf16 bits; see [`crate::kernel::matmul_ab16`].
    fn matmul_ab16_dispatch(c: MatMut<'_, Self>, a: MatRef<'_, u16>, b: MatRef<'_, u16>, accumulate: bool) {
        crate::kernel::matmul_ab16_widened(c, a, b, accumulate)
    }
    /// `f` on the bands of `a b + bias` with `a` as bf16 bits; see
    /// [`crate::kernel::matmul_bands_a16`].
    fn matmul_bands_a16_dispatch(
        scratch: &mut Vec<Self>,
        a: MatRef<'_, u16>,
        b: MatRef<'_, Self>,
        bias: Option<&[Self]>,
        row_work: usize,
        f: crate::kernel::BandFn<'_, Self>,
    ) {
        crate::kernel::matmul_bands_a16_widened(scratch, a, b, bias, row_work, f)
    }
    /// Rounds to bf16 bits; see [`crate::kernel::store_bf16`].
    fn store_bf16_dispatch(src: &[Self], dst: &mut [u16]) {
        for (d, &x) in dst.iter_mut().zip(src) {
            *d = crate::amx::f32_to_bf16(x.as_f64() as f32);
        }
    }
    /// The rows of a fused scalar head, likewise (see `mlp::head_rows_f32`).
    fn head_rows_dispatch<const KEEP: bool>(
        acts: (crate::Activation, crate::Activation),
        pres: &[Self],
        w: &[Self],
        b: Self,
        kept: &mut [Self],
        ys: &mut [Self],
    ) {
        crate::mlp::head_rows_body::<Self, KEEP>(acts, pres, w, b, kept, ys)
    }
}

impl Scalar for f32 {
    const DTYPE: safetensors::Dtype = safetensors::Dtype::F32;
    const NAME: &'static str = "f32";
    const BF16_OPERANDS: bool = true;
    #[inline]
    fn of(x: f64) -> Self {
        x as f32
    }
    #[inline]
    fn as_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn tanh_act(self) -> Self {
        crate::math::tanh_f32(self)
    }
    #[inline(always)]
    fn sigmoid(self) -> Self {
        crate::math::sigmoid_f32(self)
    }
    #[inline(always)]
    fn cos_pi(self) -> Self {
        crate::math::cos_pi_f32(self)
    }
    fn matmul_dispatch(c: MatMut<'_, Self>, a: MatRef<'_, Self>, b: MatRef<'_, Self>, accumulate: bool) {
        crate::kernel::matmul_f32(c, a, b, accumulate)
    }
    fn matmul_bias_dispatch(c: MatMut<'_, Self>, a: MatRef<'_, Self>, b: MatRef<'_, Self>, bias: &[Self]) {
        crate::kernel::matmul_bias_f32(c, a, b, bias)
    }
    fn tn_column_sums_dispatch(
        c: MatMut<'_, Self>,
        d: &[Self],
        x: MatRef<'_, Self>,
        accumulate: bool,
        sums: &mut [Self],
    ) {
        crate::kernel::matmul_tn_column_sums_f32(c, d, x, accumulate, sums)
    }
    fn matmul_ab16_dispatch(c: MatMut<'_, Self>, a: MatRef<'_, u16>, b: MatRef<'_, u16>, accumulate: bool) {
        crate::kernel::matmul_ab16_f32(c, a, b, accumulate)
    }
    fn matmul_a16_dispatch(c: MatMut<'_, Self>, a: MatRef<'_, u16>, b: MatRef<'_, Self>, accumulate: bool) {
        crate::kernel::matmul_a16_f32(c, a, b, accumulate)
    }
    fn store_bf16_dispatch(src: &[Self], dst: &mut [u16]) {
        crate::amx::store_bf16(src, dst)
    }
    fn matmul_bands_a16_dispatch(
        scratch: &mut Vec<Self>,
        a: MatRef<'_, u16>,
        b: MatRef<'_, Self>,
        bias: Option<&[Self]>,
        row_work: usize,
        f: crate::kernel::BandFn<'_, Self>,
    ) {
        crate::kernel::matmul_bands_a16_f32(scratch, a, b, bias, row_work, f)
    }
    fn matmul_bands_dispatch(
        scratch: &mut Vec<Self>,
        a: MatRef<'_, Self>,
        b: MatRef<'_, Self>,
        bias: Option<&[Self]>,
        row_work: usize,
        f: crate::kernel::BandFn<'_, Self>,
    ) {
        crate::kernel::matmul_bands_f32(scratch, a, b, bias, row_work, f)
    }
    fn head_rows_dispatch<const KEEP: bool>(
        acts: (crate::Activation, crate::Activation),
        pres: &[Self],
        w: &[Self],
        b: Self,
        kept: &mut [Self],
        ys: &mut [Self],
    ) {
        crate::mlp::head_rows_f32::<KEEP>(acts, pres, w, b, kept, ys)
    }
    fn matmul_bias_act_dispatch(
        c: MatMut<'_, Self>,
        a: MatRef<'_, Self>,
        b: MatRef<'_, Self>,
        bias: &[Self],
        act: crate::Activation,
    ) {
        crate::kernel::matmul_bias_act_f32(c, a, b, bias, act)
    }
}

impl Scalar for f64 {
    const DTYPE: safetensors::Dtype = safetensors::Dtype::F64;
    const NAME: &'static str = "f64";
    #[inline]
    fn of(x: f64) -> Self {
        x
    }
    #[inline]
    fn as_f64(self) -> f64 {
        self
    }
    #[inline]
    fn tanh_act(self) -> Self {
        self.tanh()
    }
    #[inline]
    fn sigmoid(self) -> Self {
        1.0 / (1.0 + (-self).exp())
    }
    #[inline]
    fn cos_pi(self) -> Self {
        (std::f64::consts::PI * self).cos()
    }
    fn matmul_dispatch(c: MatMut<'_, Self>, a: MatRef<'_, Self>, b: MatRef<'_, Self>, accumulate: bool) {
        crate::kernel::matmul_generic(c, a, b, accumulate)
    }
}
