//! Element-wise activations. Their backward passes use the forward's *output*, which is all
//! LeakyReLU (slope > 0), ReLU and Tanh need, so a network caches one buffer per activation.

use crate::scalar::Scalar;
use crate::{ensure_len, Mode};

/// Evaluates `$body` with `$a` bound to the activation `$act` as a value of a variant fixed in
/// each arm, so that [`Activation::of`] and [`Activation::grad_of`] on it fold: the variant is
/// matched once, outside the loops in `$body`, so that they vectorise.
macro_rules! with_elementwise {
    ($act:expr, $a:ident => $body:expr) => {
        match $act {
            $crate::activation::Activation::Identity => {
                let $a = $crate::activation::Activation::Identity;
                $body
            }
            $crate::activation::Activation::Relu => {
                let $a = $crate::activation::Activation::Relu;
                $body
            }
            $crate::activation::Activation::LeakyRelu(slope) => {
                let $a = $crate::activation::Activation::LeakyRelu(slope);
                $body
            }
            $crate::activation::Activation::Tanh => {
                let $a = $crate::activation::Activation::Tanh;
                $body
            }
        }
    };
}
pub(crate) use with_elementwise;

/// The activation kinds gac uses.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Activation {
    Identity,
    Relu,
    /// `max(x, 0) + slope * min(x, 0)`; PyTorch's default slope is 0.01. The slope must be > 0
    /// (the backward pass reads the sign of the output).
    LeakyRelu(f64),
    Tanh,
}

impl Activation {
    /// LeakyReLU with PyTorch's default slope, 0.01.
    pub const LEAKY: Activation = Activation::LeakyRelu(0.01);

    /// Applies the activation in place (large buffers split over the product threads,
    /// [`crate::par`]: element by element, the same bits).
    pub fn apply<T: Scalar>(self, x: &mut [T]) {
        if self != Activation::Identity {
            let len = x.len();
            crate::par::for_rows(x, 1, len, 1, |_, part| self.apply_serial(part));
        }
    }

    /// The activation of one value: the one definition of each kind, which every loop here
    /// applies through `with_elementwise!`.
    #[inline(always)]
    pub fn of<T: Scalar>(self, v: T) -> T {
        match self {
            Activation::Identity => v,
            Activation::Relu => v.max(T::zero()),
            Activation::LeakyRelu(slope) => {
                if v < T::zero() {
                    v * T::of(slope)
                } else {
                    v
                }
            }
            Activation::Tanh => v.tanh_act(),
        }
    }

    /// The gradient with respect to the input from the output `y` and the gradient `g` with
    /// respect to the output (what [`Activation::backward_in_place`] does to each element).
    #[inline(always)]
    pub fn grad_of<T: Scalar>(self, y: T, g: T) -> T {
        match self {
            Activation::Identity => g,
            Activation::Relu => {
                if y <= T::zero() {
                    T::zero()
                } else {
                    g
                }
            }
            Activation::LeakyRelu(slope) => {
                if y < T::zero() {
                    g * T::of(slope)
                } else {
                    g
                }
            }
            Activation::Tanh => g * (T::one() - y * y),
        }
    }

    /// `dst = act(src)` on this thread alone, element by element as [`Activation::apply`] (the
    /// same bits): for the parts of [`crate::par`] and the bands of
    /// [`crate::kernel::matmul_bands`], which must not split again.
    pub fn apply_into<T: Scalar>(self, src: &[T], dst: &mut [T]) {
        assert_eq!(src.len(), dst.len(), "activation: {} values into {}", src.len(), dst.len());
        with_elementwise!(self, a => dst.iter_mut().zip(src).for_each(|(d, &v)| *d = a.of(v)))
    }

    /// [`Activation::apply`] on this thread alone (the same bits).
    pub(crate) fn apply_serial<T: Scalar>(self, x: &mut [T]) {
        with_elementwise!(self, a => x.iter_mut().for_each(|v| *v = a.of(*v)))
    }

    /// Turns `d loss / d y` into `d loss / d x` in place, given the forward output `y`.
    pub fn backward_in_place<T: Scalar>(self, y: &[T], grad: &mut [T]) {
        assert!(y.len() >= grad.len(), "activation backward: output cache shorter than gradient");
        if self != Activation::Identity {
            let len = grad.len();
            crate::par::for_rows(grad, 1, len, 1, |rows, part| self.backward_serial(&y[rows], part));
        }
    }

    fn backward_serial<T: Scalar>(self, y: &[T], grad: &mut [T]) {
        if self != Activation::Identity {
            with_elementwise!(self, a => grad.iter_mut().zip(y).for_each(|(g, &y)| *g = a.grad_of(y, *g)))
        }
    }
}

/// An activation as a stand-alone layer that owns its output cache.
#[derive(Clone, Debug)]
pub struct ActivationLayer<T> {
    pub kind: Activation,
    output: Vec<T>,
    len: usize,
    cached: bool,
}

impl<T: Scalar> ActivationLayer<T> {
    pub fn new(kind: Activation) -> Self {
        if let Activation::LeakyRelu(s) = kind {
            assert!(s > 0.0, "LeakyReLU slope must be positive, got {s}");
        }
        Self { kind, output: Vec::new(), len: 0, cached: false }
    }

    pub fn forward(&mut self, x: &[T], mode: Mode) -> &[T] {
        ensure_len(&mut self.output, x.len());
        self.len = x.len();
        self.output[..x.len()].copy_from_slice(x);
        self.kind.apply(&mut self.output[..x.len()]);
        self.cached = mode == Mode::Train;
        &self.output[..self.len]
    }

    /// Writes `d loss / d x` into `dx`, given `d loss / d y`.
    pub fn backward(&self, dy: &[T], dx: &mut [T]) {
        assert!(self.cached, "ActivationLayer::backward without a training-mode forward");
        assert_eq!(dy.len(), self.len, "activation backward: gradient length");
        dx[..self.len].copy_from_slice(dy);
        self.kind.backward_in_place(&self.output[..self.len], &mut dx[..self.len]);
    }
}
