//! The floating-point types the layers are generic over: f32 for training, f64 for gradient checks.

use std::fmt::{Debug, Display};
use std::iter::Sum;
use std::ops::{AddAssign, DivAssign, MulAssign, SubAssign};

use num_traits::Float;

/// A real scalar: f32 or f64, and no other (sealed): the kernel picks a product's path by which
/// of the two `Self` is ([`crate::kernel`]), so this trait carries arithmetic only.
pub trait Scalar:
    Float
    + Default
    + Debug
    + Display
    + Send
    + Sync
    + 'static
    + AddAssign
    + SubAssign
    + MulAssign
    + DivAssign
    + Sum
    + sealed::Sealed
{
    /// The safetensors dtype of this scalar.
    const DTYPE: safetensors::Dtype;
    /// A short name for messages ("f32", "f64").
    const NAME: &'static str;

    fn of(x: f64) -> Self;
    fn as_f64(self) -> f64;
    /// tanh for the layers: vectorisable polynomial for f32 ([`crate::math`]), std for f64.
    fn tanh_act(self) -> Self;
    /// 1 / (1 + e^-x), likewise.
    fn sigmoid(self) -> Self;
    /// cos(pi x), likewise (see [`crate::math::cos_pi_f32`]).
    fn cos_pi(self) -> Self;
}

impl Scalar for f32 {
    const DTYPE: safetensors::Dtype = safetensors::Dtype::F32;
    const NAME: &'static str = "f32";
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
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for f64 {}
}
