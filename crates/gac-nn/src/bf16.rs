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
