//! A fully connected layer, `y = x W^T + b`, in PyTorch's layout and initialisation.

use rand::Rng;

use crate::bf16::Operand;
use crate::kernel::{matmul, matmul_bands, matmul_bias, matmul_tn_column_sums, BandFn, MatMut, MatRef};
use crate::param::{prefixed, Module, Param};
use crate::scalar::Scalar;
use crate::{ensure_len, Mode};

/// `nn.Linear(in_features, out_features)`: weight `[out, in]`, bias `[out]`, both initialised
/// U(-1/sqrt(in), 1/sqrt(in)) as PyTorch does by default.
///
/// Two ways to use it: [`Linear::forward`]/[`Linear::backward`] keep a copy of the input as
/// their cache; networks that already hold the input (an [`crate::Mlp`] holds every activation)
/// call [`Linear::forward_into`]/[`Linear::backward_from`] and pass it back in, saving the copy.
#[derive(Clone, Debug)]
pub struct Linear<T> {
    pub in_features: usize,
    pub out_features: usize,
    pub weight: Param<T>,
    pub bias: Param<T>,
    input: Vec<T>,
    output: Vec<T>,
    rows: usize,
    cached: bool,
}

impl<T: Scalar> Linear<T> {
    /// `name` is the state_dict prefix (`"fc1"` gives `fc1.weight`, `fc1.bias`).
    pub fn new<R: Rng + ?Sized>(name: &str, in_features: usize, out_features: usize, rng: &mut R) -> Self {
        assert!(in_features > 0 && out_features > 0, "Linear {name}: sizes must be positive");
        let bound = 1.0 / (in_features as f64).sqrt();
        let weight = Param::uniform(prefixed(name, "weight"), &[out_features, in_features], bound, rng);
        let bias = Param::uniform(prefixed(name, "bias"), &[out_features], bound, rng);
        Self { in_features, out_features, weight, bias, input: Vec::new(), output: Vec::new(), rows: 0, cached: false }
    }

    /// `y = x W^T + b` for `rows` rows of `x` (`[rows, in]`); in `Mode::Train` the input is copied
    /// into the layer's cache for [`Linear::backward`].
    #[track_caller]
    pub fn forward(&mut self, x: &[T], rows: usize, mode: Mode) -> &[T] {
        ensure_len(&mut self.output, rows * self.out_features);
        let mut out = std::mem::take(&mut self.output);
        self.forward_into(x, rows, &mut out[..rows * self.out_features]);
        self.output = out;
        self.rows = rows;
        self.cached = mode == Mode::Train;
        if self.cached {
            ensure_len(&mut self.input, rows * self.in_features);
            self.input[..rows * self.in_features].copy_from_slice(&x[..rows * self.in_features]);
        }
        &self.output[..rows * self.out_features]
    }

    /// Backward of the last training-mode [`Linear::forward`]: accumulates the parameter
    /// gradients and, when `dx` is given, writes `d loss / d x` into it (`[rows, in]`).
    #[track_caller]
    pub fn backward(&mut self, dy: &[T], dx: Option<&mut [T]>) {
        assert!(self.cached, "Linear::backward without a training-mode forward");
        let input = std::mem::take(&mut self.input);
        self.backward_from(&input[..self.rows * self.in_features], dy, self.rows, dx, false);
        self.input = input;
    }

    /// `y = x W^T + b` into a caller's buffer, caching nothing.
    #[track_caller]
    pub fn forward_into(&self, x: &[T], rows: usize, y: &mut [T]) {
        let (i, o) = (self.in_features, self.out_features);
        assert!(x.len() >= rows * i, "Linear {}: input holds {} values, need {rows}x{i}", self.weight.name, x.len());
        assert!(y.len() >= rows * o, "Linear {}: output buffer too small", self.weight.name);
        matmul_bias(
            MatMut::row_major(&mut y[..rows * o], rows, o),
            MatRef::row_major(&x[..rows * i], rows, i),
            MatRef::row_major(&self.weight.value, o, i).t(),
            &self.bias.value,
        );
    }

    /// `y = act(x W^T + b)`: [`Linear::forward_into`] and the activation, fused where the kernel
    /// can ([`crate::kernel::matmul_bias_act`]).
    #[track_caller]
    pub fn forward_act_into(&self, x: &[T], rows: usize, y: &mut [T], act: crate::Activation) {
        let (i, o) = (self.in_features, self.out_features);
        assert!(x.len() >= rows * i, "Linear {}: input holds {} values, need {rows}x{i}", self.weight.name, x.len());
        assert!(y.len() >= rows * o, "Linear {}: output buffer too small", self.weight.name);
        crate::kernel::matmul_bias_act(
            MatMut::row_major(&mut y[..rows * o], rows, o),
            MatRef::row_major(&x[..rows * i], rows, i),
            MatRef::row_major(&self.weight.value, o, i).t(),
            &self.bias.value,
            act,
        );
    }

    /// `y = x W^T + b` handed to `f` band by band ([`matmul_bands`], `scratch` its fallback
    /// buffer) instead of stored: for a caller that turns each band into something else at once
    /// (an activation, a product with another row) while it is in cache. `x` as values or as
    /// bf16 bits ([`Operand`]).
    #[track_caller]
    pub fn forward_bands<'x>(&self, x: impl Into<Operand<'x, T>>, rows: usize, scratch: &mut Vec<T>, f: BandFn<'_, T>) {
        let (x, i, o) = (x.into(), self.in_features, self.out_features);
        assert!(x.len() >= rows * i, "Linear {}: input holds {} values, need {rows}x{i}", self.weight.name, x.len());
        let w_t = MatRef::row_major(&self.weight.value, o, i).t();
        matmul_bands(scratch, x.mat(rows, i), w_t, Some(&self.bias.value), 4 * o, f);
    }

    /// Backward given the input the forward saw: `dW += dy^T x`, `db += sum_rows dy`, and
    /// `dx (+)= dy W` when asked (`accumulate_dx` adds into `dx` instead of overwriting it).
    #[track_caller]
    pub fn backward_from(&mut self, x: &[T], dy: &[T], rows: usize, dx: Option<&mut [T]>, accumulate_dx: bool) {
        let (i, o) = (self.in_features, self.out_features);
        assert!(dy.len() >= rows * o && x.len() >= rows * i, "Linear {}: backward buffers too small", self.weight.name);
        let dy = &dy[..rows * o];
        // dW += dy^T x and db += the column sums of dy, from one read of dy.
        matmul_tn_column_sums(
            MatMut::row_major(&mut self.weight.grad, o, i),
            dy,
            rows,
            MatRef::row_major(&x[..rows * i], rows, i),
            true,
            &mut self.bias.grad,
        );
        if let Some(dx) = dx {
            assert!(dx.len() >= rows * i, "Linear {}: dx buffer too small", self.weight.name);
            matmul(
                MatMut::row_major(&mut dx[..rows * i], rows, i),
                MatRef::row_major(dy, rows, o),
                MatRef::row_major(&self.weight.value, o, i),
                accumulate_dx,
            );
        }
    }

    /// [`Linear::backward_from`] with `d loss / d x` handed to `f` band by band
    /// ([`matmul_bands`], `scratch` its fallback buffer) instead of stored: for a caller that
    /// reads it once, right away (the AIQN actor's head input, `[12288, 400]` at paper sizes).
    /// `x` and `dy` as values or as bf16 bits ([`Operand`]; see [`Linear::backward_weights`]).
    #[track_caller]
    pub fn backward_from_bands<'x, 'd>(
        &mut self,
        x: impl Into<Operand<'x, T>>,
        dy: impl Into<Operand<'d, T>>,
        rows: usize,
        scratch: &mut Vec<T>,
        f: BandFn<'_, T>,
    ) {
        let (i, o) = (self.in_features, self.out_features);
        let dy = dy.into();
        self.backward_weights(x, dy, rows);
        matmul_bands(scratch, dy.mat(rows, o), MatRef::row_major(&self.weight.value, o, i), None, 4 * i, f);
    }

    /// The weight and bias gradients of [`Linear::backward_from`] alone: `dW += dy^T x` and
    /// `db += sum_rows dy`. A `dy` stored as bf16 bits brings its producer's column sums
    /// (`Operand::Bf16::block_sums`, blocks of `out` values), which the bias gradient adds up
    /// block by block.
    #[track_caller]
    pub fn backward_weights<'x, 'd>(
        &mut self,
        x: impl Into<Operand<'x, T>>,
        dy: impl Into<Operand<'d, T>>,
        rows: usize,
    ) {
        let (i, o) = (self.in_features, self.out_features);
        let (x, dy) = (x.into(), dy.into());
        assert!(dy.len() >= rows * o && x.len() >= rows * i, "Linear {}: backward buffers too small", self.weight.name);
        let w_grad = MatMut::row_major(&mut self.weight.grad, o, i);
        match (x, dy) {
            // dW and db from one read of dy.
            (Operand::Values(x), Operand::Values(dy)) => matmul_tn_column_sums(
                w_grad,
                &dy[..rows * o],
                rows,
                MatRef::row_major(&x[..rows * i], rows, i),
                true,
                &mut self.bias.grad,
            ),
            (x, Operand::Values(dy)) => {
                matmul(w_grad, MatRef::row_major(&dy[..rows * o], rows, o).t(), x.mat(rows, i), true);
                crate::par::add_column_sums(&mut self.bias.grad, &dy[..rows * o]);
            }
            (x, Operand::Bf16 { bits, block_sums }) => {
                assert!(
                    !block_sums.is_empty(),
                    "Linear {}: a bf16 dy needs its producer's column sums",
                    self.weight.name
                );
                matmul(w_grad, MatRef::row_major(&bits[..rows * o], rows, o).t(), x.mat(rows, i), true);
                crate::par::add_column_sums(&mut self.bias.grad, block_sums);
            }
        }
    }

    /// The products that read this layer's input in a training pass, as `(m, n, k)`: the forward
    /// `x W^T` and the weight gradient `dy^T x`. For the input buffer's owner, deciding whether
    /// to store it as bf16 ([`crate::kernel::bf16_operands`]): the readers are listed here, beside
    /// the products, so that a new reader cannot be forgotten by the owner.
    pub fn input_readers(&self, rows: usize) -> [(usize, usize, usize); 2] {
        let (i, o) = (self.in_features, self.out_features);
        [(rows, o, i), (o, i, rows)]
    }

    /// The products that read `d loss / d output` in [`Linear::backward_from_bands`]: the weight
    /// gradient `dy^T x` and `dy W`, as [`Linear::input_readers`] lists them.
    pub fn output_grad_readers(&self, rows: usize) -> [(usize, usize, usize); 2] {
        let (i, o) = (self.in_features, self.out_features);
        [(o, i, rows), (rows, i, o)]
    }

    /// The product that reads `d loss / d output` in [`Linear::backward_weights`]: `dy^T x`.
    pub fn weight_grad_readers(&self, rows: usize) -> [(usize, usize, usize); 1] {
        let (i, o) = (self.in_features, self.out_features);
        [(o, i, rows)]
    }

    /// The output of the last [`Linear::forward`].
    pub fn output(&self) -> &[T] {
        &self.output[..self.rows * self.out_features]
    }
}

impl<T: Scalar> Module<T> for Linear<T> {
    fn visit_params<'a>(&'a self, f: &mut dyn FnMut(&'a Param<T>)) {
        f(&self.weight);
        f(&self.bias);
    }
    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param<T>)) {
        f(&mut self.weight);
        f(&mut self.bias);
    }
}
