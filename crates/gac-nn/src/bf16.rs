//! bf16 storage: rounding f32 values to bf16 bits (round to nearest even, the rule the AMX
//! packing uses) and back.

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

/// A layer's input or gradient buffer (rows of `width` values, row-major) as its producer stored
/// it: values, or their bf16 bits. The layers take either ([`crate::Linear::forward_bands`],
/// [`crate::Linear::backward_from_bands`], [`crate::Mlp::forward_train_borrowed`], ...) so that
/// their signatures do not depend on how a buffer is stored.
#[derive(Clone, Copy, Debug)]
pub enum Operand<'a, T> {
    Values(&'a [T]),
    /// bf16 bits. `block_sums` are the producer's column sums of the values before rounding, one
    /// row of them per block of rows (the producer's blocks): what a bias gradient adds up when
    /// this is a layer's output gradient; empty for an input.
    Bf16 {
        bits: &'a [u16],
        block_sums: &'a [T],
    },
}

impl<'a, T: crate::Scalar> From<&'a [T]> for Operand<'a, T> {
    fn from(values: &'a [T]) -> Self {
        Operand::Values(values)
    }
}

impl<'a, T: crate::Scalar> From<&'a Vec<T>> for Operand<'a, T> {
    fn from(values: &'a Vec<T>) -> Self {
        Operand::Values(values)
    }
}

impl<'a, T: crate::Scalar, const N: usize> From<&'a [T; N]> for Operand<'a, T> {
    fn from(values: &'a [T; N]) -> Self {
        Operand::Values(values)
    }
}

impl<'a, T: crate::Scalar> From<&'a mut [T]> for Operand<'a, T> {
    fn from(values: &'a mut [T]) -> Self {
        Operand::Values(values)
    }
}

impl<'a, T: crate::Scalar> From<&'a [u16]> for Operand<'a, T> {
    /// bf16 bits of an input (no column sums).
    fn from(bits: &'a [u16]) -> Self {
        Operand::Bf16 { bits, block_sums: &[] }
    }
}

impl<'a, T: crate::Scalar> Operand<'a, T> {
    /// The number of elements stored.
    pub fn len(&self) -> usize {
        match self {
            Operand::Values(v) => v.len(),
            Operand::Bf16 { bits, .. } => bits.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The first `rows` rows of `cols` as a row-major matrix operand.
    #[track_caller]
    pub fn mat(self, rows: usize, cols: usize) -> crate::mat::MatOperand<'a, T> {
        use crate::mat::{MatOperand, MatRef};
        match self {
            Operand::Values(v) => MatOperand::Values(MatRef::row_major(&v[..rows * cols], rows, cols)),
            Operand::Bf16 { bits, .. } => MatOperand::Bf16(MatRef::row_major(&bits[..rows * cols], rows, cols)),
        }
    }

    /// The values, widened from bf16 where they are bits (a copy only then).
    pub fn values(self) -> std::borrow::Cow<'a, [T]> {
        match self {
            Operand::Values(v) => std::borrow::Cow::Borrowed(v),
            Operand::Bf16 { bits, .. } => {
                std::borrow::Cow::Owned(bits.iter().map(|&h| T::of(bf16_to_f32(h) as f64)).collect())
            }
        }
    }
}
