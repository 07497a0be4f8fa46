//! A multi-layer perceptron built from [`Linear`] layers and one hidden activation.

use rand::Rng;

use crate::activation::{with_elementwise, Activation};
use crate::bf16::Operand;
use crate::kernel::{self, BandFn};
use crate::linear::Linear;
use crate::par;
use crate::par::DisjointRows;
use crate::param::{prefixed, Module, Param};
use crate::scalar::Scalar;
use crate::stored::RowStore;
use crate::{ensure_len, Mode};

/// Rows per partial column sum of [`Mlp::scalar_head_grad_bf16`].
const SUM_ROWS: usize = 64;

/// `sizes = [in, h1, ..., out]`: Linear layers with `hidden` after each but the last and `output`
/// after the last. Parameter names follow `nn.Sequential`, where activations take indices too:
/// `[14, 400, 300, 1]` with LeakyReLU gives `0.weight`, `2.weight`, `4.weight`.
///
/// The MLP owns every layer's output; they are the next layer's cached input, so nothing is
/// copied twice.
#[derive(Clone, Debug)]
pub struct Mlp<T> {
    pub layers: Vec<Linear<T>>,
    pub hidden: Activation,
    pub output: Activation,
    input: Vec<T>,
    acts: Vec<Vec<T>>,
    grad_a: Vec<T>,
    grad_b: Vec<T>,
    /// With bf16 operands (`backward_with_input_bands` on AMX): the first layer's d loss / d
    /// pre-activation as bf16 bits, with its column sums per [`SUM_ROWS`] rows in f32.
    grad_hidden: RowStore<T>,
    /// With them, the scalar output layer's gradients summed per [`SUM_ROWS`] rows.
    out_sums: Vec<T>,
    /// Whether the last backward stored `grad_hidden` (else the hidden gradient's f32 rows; the
    /// store is readied only for bf16, so its own form does not say).
    grad_in_bf16: bool,
    rows: usize,
    cached: bool,
    /// The last training forward copied its input (else the caller keeps it for the backward).
    input_cached: bool,
}

impl<T: Scalar> Mlp<T> {
    pub fn new<R: Rng + ?Sized>(
        name: &str,
        sizes: &[usize],
        hidden: Activation,
        output: Activation,
        rng: &mut R,
    ) -> Self {
        assert!(sizes.len() >= 2, "Mlp {name}: needs at least input and output sizes, got {sizes:?}");
        assert!(sizes.iter().all(|&s| s > 0), "Mlp {name}: sizes must be positive, got {sizes:?}");
        let layers: Vec<Linear<T>> = sizes
            .windows(2)
            .enumerate()
            .map(|(l, w)| Linear::new(&prefixed(name, &(2 * l).to_string()), w[0], w[1], rng))
            .collect();
        let acts = vec![Vec::new(); layers.len()];
        Self {
            layers,
            hidden,
            output,
            input: Vec::new(),
            acts,
            grad_a: Vec::new(),
            grad_b: Vec::new(),
            grad_hidden: RowStore::new(),
            out_sums: Vec::new(),
            grad_in_bf16: false,
            rows: 0,
            cached: false,
            input_cached: false,
        }
    }

    pub fn in_features(&self) -> usize {
        self.layers[0].in_features
    }

    pub fn out_features(&self) -> usize {
        self.layers.last().expect("an Mlp has layers").out_features
    }

    /// The layer from which the forward runs fused: with a single output (the critics, the
    /// value network, the actor's head) the last hidden layer's product goes in bands, each
    /// band's activation and its dot products with the output row taken while it is in cache
    /// (BENCHMARKS.md, tuning constants: `matmul_bands`: the activation pass and the 1-column
    /// product were passes over the whole hidden layer). `layers.len()` when nothing is fused.
    fn scalar_head_from(&self) -> usize {
        let n = self.layers.len();
        if n >= 2 && self.layers[n - 1].out_features == 1 {
            n - 2
        } else {
            n
        }
    }

    fn activation(&self, l: usize) -> Activation {
        if l + 1 == self.layers.len() {
            self.output
        } else {
            self.hidden
        }
    }

    /// Forward over `rows` rows of `x` (`[rows, in]`); returns `[rows, out]`.
    #[track_caller]
    pub fn forward(&mut self, x: &[T], rows: usize, mode: Mode) -> &[T] {
        self.forward_impl(Operand::Values(x), rows, mode, true)
    }

    /// A training forward that keeps no copy of its input: the caller keeps `x` unchanged and
    /// hands it to [`Mlp::backward_with_input`] or [`Mlp::backward_with_input_bands`] (the AIQN
    /// actor's head, whose 12288-row input the actor keeps anyway: the copy was a pass over 20
    /// MB). `x` as values, or as bf16 bits ([`Operand`]) for a scalar head of one hidden layer
    /// (`Mlp::scalar_head_from` is 0: the actor's head) whose products alone read it: the bits
    /// of the f32 input's run where those products run on AMX (elsewhere, of the widened values).
    #[track_caller]
    pub fn forward_train_borrowed<'x>(&mut self, x: impl Into<Operand<'x, T>>, rows: usize) -> &[T] {
        let x = x.into();
        if matches!(x, Operand::Bf16 { .. }) {
            assert_eq!(self.scalar_head_from(), 0, "Mlp: a bf16 input needs a scalar head of one hidden layer");
        }
        self.forward_impl(x, rows, Mode::Train, false)
    }

    #[track_caller]
    fn forward_impl(&mut self, x: Operand<'_, T>, rows: usize, mode: Mode, copy_input: bool) -> &[T] {
        let n_in = self.in_features();
        assert!(x.len() >= rows * n_in, "Mlp: input holds {} values, need {rows}x{n_in}", x.len());
        self.rows = rows;
        self.cached = mode == Mode::Train;
        self.input_cached = self.cached && copy_input;
        if self.input_cached {
            let Operand::Values(x) = x else { unreachable!("only f32 inputs are copied") };
            ensure_len(&mut self.input, rows * n_in);
            crate::par::copy(&mut self.input[..rows * n_in], &x[..rows * n_in]);
        }
        let fused = self.scalar_head_from();
        for l in 0..fused {
            let out_len = rows * self.layers[l].out_features;
            let act = self.activation(l);
            let (before, rest) = self.acts.split_at_mut(l);
            let out = &mut rest[0];
            ensure_len(out, out_len);
            let input = match (l, x) {
                (0, Operand::Values(x)) => x,
                (0, Operand::Bf16 { .. }) => unreachable!("a bf16 input goes straight into a scalar head"),
                _ => &before[l - 1][..],
            };
            self.layers[l].forward_act_into(input, rows, &mut out[..out_len], act);
        }
        if fused < self.layers.len() {
            // The last hidden layer's activation is kept: the backward reads it.
            let l = fused;
            let width = self.layers[l].out_features;
            let (before, rest) = self.acts.split_at_mut(l);
            let (hidden, y) = rest.split_at_mut(1);
            ensure_len(&mut hidden[0], rows * width);
            ensure_len(&mut y[0], rows);
            let input = if l == 0 { x } else { Operand::Values(&before[l - 1][..]) };
            let (kept, ys) = (&mut hidden[0][..rows * width], &mut y[0][..rows]);
            let layers = (&self.layers[l], &self.layers[l + 1]);
            scalar_head(layers, (self.hidden, self.output), input, rows, &mut self.grad_a, Some(kept), ys);
        }
        let last = self.acts.last().expect("an Mlp has layers");
        &last[..rows * self.out_features()]
    }

    /// Backward of the last training-mode forward: accumulates gradients and writes
    /// `d loss / d x` into `dx` when given.
    #[track_caller]
    pub fn backward(&mut self, dy: &[T], dx: Option<&mut [T]>) {
        assert!(self.cached, "Mlp::backward without a training-mode forward");
        assert!(self.input_cached, "Mlp::backward after forward_train_borrowed: use backward_with_input");
        let input = std::mem::take(&mut self.input);
        self.backward_impl(Operand::Values(&input), dy, dx, None);
        self.input = input;
    }

    /// The backward of [`Mlp::forward_train_borrowed`], given the input `x` it saw.
    #[track_caller]
    pub fn backward_with_input(&mut self, x: &[T], dy: &[T], dx: Option<&mut [T]>) {
        assert!(self.cached, "Mlp::backward_with_input without a training-mode forward");
        let n_in = self.in_features();
        assert!(x.len() >= self.rows * n_in, "Mlp backward: input holds {} values, need {}x{n_in}", x.len(), self.rows);
        self.backward_impl(Operand::Values(x), dy, dx, None);
    }

    /// [`Mlp::backward_with_input`] with `d loss / d x` handed to `f` band by band instead of
    /// stored (see [`crate::kernel::matmul_bands`]: the same bits, in bands of rows that may
    /// arrive on two threads at once, in any order); `x` as [`Mlp::forward_train_borrowed`] saw it.
    #[track_caller]
    pub fn backward_with_input_bands<'x>(&mut self, x: impl Into<Operand<'x, T>>, dy: &[T], f: BandFn<'_, T>) {
        assert!(self.cached, "Mlp::backward_with_input_bands without a training-mode forward");
        let (x, n_in) = (x.into(), self.in_features());
        assert!(x.len() >= self.rows * n_in, "Mlp backward: input holds {} values, need {}x{n_in}", x.len(), self.rows);
        if matches!(x, Operand::Bf16 { .. }) {
            assert_eq!(self.scalar_head_from(), 0, "Mlp: a bf16 input needs a scalar head of one hidden layer");
        }
        self.backward_impl(x, dy, None, Some(f));
    }

    /// The scalar head's backward pass (`grad_a` holds d loss / d y) through its last layer and
    /// the hidden activation, written as bf16 bits to `grad_hidden` with the f32 column sums of
    /// each [`SUM_ROWS`] rows (the parts own whole blocks of rows, so the sums do not depend on
    /// the thread count). The last layer's own gradients as in the f32 pass.
    ///
    /// The last layer's weight gradient (`sum_r g[r] y[r]`, g its d loss / d pre-activation, y
    /// the hidden activations) is summed in the same pass, per block of rows and then over the
    /// blocks in order: one read of the 20 MB of activations instead of two.
    fn scalar_head_grad_bf16(&mut self, rows: usize) {
        let (last, i) = (1, self.layers[1].in_features);
        let blocks = rows.div_ceil(SUM_ROWS);
        self.grad_hidden.prepare_as(rows, i, true, SUM_ROWS);
        // Per block: the last layer's weight gradient (i values) and its bias gradient (1).
        ensure_len(&mut self.out_sums, blocks * (i + 1));
        self.activation(last).backward_in_place(&self.acts[last][..rows], &mut self.grad_a[..rows]);
        let (w, y, g) = (&self.layers[last].weight.value[..i], &self.acts[0][..rows * i], &self.grad_a[..rows]);
        let act = self.activation(0);
        let out = self.grad_hidden.writer();
        let out_sums = DisjointRows::new(&mut self.out_sums[..blocks * (i + 1)], i + 1);
        let parts = par::parts(blocks, SUM_ROWS * i);
        par::run((0..parts).map(|p| par::part_rows(blocks, parts, p)), |bs| {
            let rs = bs.start * SUM_ROWS..(bs.end * SUM_ROWS).min(rows);
            // SAFETY: the parts' blocks, and so their rows, are disjoint.
            let out_sums = unsafe { out_sums.rows(bs.clone()) };
            out_sums.fill(T::zero());
            with_elementwise!(act, a => {
                // SAFETY: as above; whole blocks of rows.
                unsafe {
                    out.write(rs, |r, row| {
                        let (y, s) = (&y[r * i..(r + 1) * i], g[r]);
                        let block = r / SUM_ROWS - bs.start;
                        let (w_sum, b_sum) = out_sums[block * (i + 1)..][..i + 1].split_at_mut(i);
                        for (((o, &y), &w), w_acc) in row.iter_mut().zip(y).zip(w).zip(w_sum.iter_mut()) {
                            *o = a.grad_of(y, s * w);
                            *w_acc = crate::math::mul_add(s, y, *w_acc);
                        }
                        b_sum[0] += s;
                    })
                }
            })
        });
        let layer = &mut self.layers[last];
        for block in self.out_sums[..blocks * (i + 1)].chunks_exact(i + 1) {
            for (g, &v) in layer.weight.grad[..i].iter_mut().zip(&block[..i]) {
                *g += v;
            }
            layer.bias.grad[0] += block[i];
        }
    }

    /// The scalar head's output layer (`last`, `grad_a` holding d loss / d y): its activation's
    /// backward in place and its own gradients.
    fn scalar_output_backward(&mut self, last: usize, rows: usize) {
        let i = self.layers[last].in_features;
        self.activation(last).backward_in_place(&self.acts[last][..rows], &mut self.grad_a[..rows]);
        self.layers[last].backward_from(&self.acts[last - 1][..rows * i], &self.grad_a[..rows], rows, None, false);
    }

    fn backward_impl(&mut self, x: Operand<'_, T>, dy: &[T], dx: Option<&mut [T]>, dx_bands: Option<BandFn<'_, T>>) {
        let rows = self.rows;
        let n_out = self.out_features();
        assert!(dy.len() >= rows * n_out, "Mlp backward: dy holds {} values, need {rows}x{n_out}", dy.len());
        let widest = self.layers.iter().map(|l| l.in_features.max(l.out_features)).max().unwrap_or(0);
        ensure_len(&mut self.grad_a, rows * widest);
        ensure_len(&mut self.grad_b, rows * widest);
        self.grad_a[..rows * n_out].copy_from_slice(&dy[..rows * n_out]);
        let mut dx = dx;
        let n = self.layers.len();
        // A single-output last layer: its d loss / d input is the outer product of a column and
        // its weight row, so that and the hidden activation's backward are one pass (which reads
        // the hidden activations once and writes the hidden gradient once). The plain loop below
        // runs the other layers.
        let fused = self.scalar_head_from() < n;
        let plain = if fused { n - 1 } else { n };
        self.grad_in_bf16 = false;
        // The one hidden layer of a scalar head whose input gradient goes to bands (the actor's
        // head): its d loss / d pre-activation feeds only its two products, so with both on
        // AMX it is stored in bf16 (half the memory traffic of the f32 rows, which are not kept).
        if let (true, 1, Some(f)) = (fused, plain, dx_bands) {
            if crate::kernel::bf16_operands::<T>(&self.layers[0].output_grad_readers(rows)) {
                self.scalar_head_grad_bf16(rows);
                self.grad_in_bf16 = true;
                self.layers[0].backward_from_bands(x, self.grad_hidden.operand(), rows, &mut self.grad_b, f);
                return;
            }
        }
        // The f32 passes below read the input as values: a bf16 input (off AMX) is widened.
        let x = x.values();
        let x = &x[..];
        if fused {
            let last = plain;
            let i = self.layers[last].in_features;
            self.scalar_output_backward(last, rows);
            let (w, y, g) =
                (&self.layers[last].weight.value[..i], &self.acts[last - 1][..rows * i], &self.grad_a[..rows]);
            let act = self.activation(last - 1);
            par::for_rows(&mut self.grad_b[..rows * i], i, rows, i, |range, out| {
                with_elementwise!(act, a => {
                    for (r, out) in range.zip(out.chunks_exact_mut(i)) {
                        let (y, s) = (&y[r * i..(r + 1) * i], g[r]);
                        for ((o, &y), &w) in out.iter_mut().zip(y).zip(w) {
                            *o = a.grad_of(y, s * w);
                        }
                    }
                })
            });
            std::mem::swap(&mut self.grad_a, &mut self.grad_b);
        }
        for l in (0..plain).rev() {
            let (o, i) = (self.layers[l].out_features, self.layers[l].in_features);
            let act = self.activation(l);
            // (The fused pass applied the last hidden activation's backward already.)
            if !(fused && l + 1 == plain) {
                act.backward_in_place(&self.acts[l][..rows * o], &mut self.grad_a[..rows * o]);
            }
            let input = if l == 0 { &x[..rows * i] } else { &self.acts[l - 1][..rows * i] };
            if let (0, Some(f)) = (l, dx_bands) {
                self.layers[0].backward_from_bands(input, &self.grad_a[..rows * o], rows, &mut self.grad_b, f);
                continue;
            }
            let target = if l == 0 { dx.as_deref_mut() } else { Some(&mut self.grad_b[..rows * i]) };
            self.layers[l].backward_from(input, &self.grad_a[..rows * o], rows, target, false);
            if l > 0 {
                std::mem::swap(&mut self.grad_a, &mut self.grad_b);
            }
        }
    }

    /// An inference forward that only reads the weights, with buffers from `scratch`: several
    /// threads may evaluate one network at once, each with its own scratch.
    pub fn infer<'s>(&self, x: &[T], rows: usize, scratch: &'s mut MlpScratch<T>) -> &'s [T] {
        let n_in = self.in_features();
        assert!(x.len() >= rows * n_in, "Mlp: input holds {} values, need {rows}x{n_in}", x.len());
        let widest = self.layers.iter().map(|l| l.out_features).max().unwrap_or(0);
        ensure_len(&mut scratch.a, rows * widest);
        ensure_len(&mut scratch.b, rows * widest);
        let fused = self.scalar_head_from();
        for (l, layer) in self.layers.iter().enumerate() {
            let out_len = rows * layer.out_features;
            let (src, dst) = if l % 2 == 0 { (&scratch.b, &mut scratch.a) } else { (&scratch.a, &mut scratch.b) };
            let input = if l == 0 { x } else { &src[..rows * layer.in_features] };
            if l == fused {
                // As in the training forward (the same bits), the activation not stored; the
                // output goes to a buffer of its own.
                ensure_len(&mut scratch.out, rows);
                let layers = (layer, &self.layers[l + 1]);
                let input = Operand::Values(input);
                scalar_head(layers, (self.hidden, self.output), input, rows, dst, None, &mut scratch.out[..rows]);
                return &scratch.out[..rows];
            }
            layer.forward_act_into(input, rows, &mut dst[..out_len], self.activation(l));
        }
        let out = rows * self.out_features();
        if self.layers.len() % 2 == 1 {
            &scratch.a[..out]
        } else {
            &scratch.b[..out]
        }
    }

    /// The products that read the input of a training pass ([`Linear::input_readers`] of the first
    /// layer): for the owner of an input buffer that only this network reads.
    pub fn input_readers(&self, rows: usize) -> [(usize, usize, usize); 2] {
        self.layers[0].input_readers(rows)
    }

    /// Whether the last backward stored the hidden layer's d loss / d pre-activation as bf16
    /// bits (a scalar head whose products all run in bf16), for tests of that path.
    #[doc(hidden)]
    pub fn hidden_gradient_in_bits(&self) -> bool {
        self.grad_in_bf16
    }

    /// The output of the last forward.
    pub fn output_values(&self) -> &[T] {
        &self.acts.last().expect("an Mlp has layers")[..self.rows * self.out_features()]
    }
}

/// The fused last two layers of a single-output Mlp (see [`Mlp::scalar_head_from`]): the hidden
/// layer's product on `input` in bands ([`Linear::forward_bands`], `scratch` its fallback
/// buffer), and per row `out_act(act(h) . w + b)` into `ys`, `act(h)` kept in `kept` when given.
fn scalar_head<T: Scalar>(
    (hidden, last): (&Linear<T>, &Linear<T>),
    (act, out_act): (Activation, Activation),
    input: Operand<'_, T>,
    rows: usize,
    scratch: &mut Vec<T>,
    kept: Option<&mut [T]>,
    ys: &mut [T],
) {
    let width = hidden.out_features;
    let (w, b) = (&last.weight.value[..width], last.bias.value[0]);
    let kept = kept.map(|k| DisjointRows::new(k, width));
    let ys = DisjointRows::new(ys, 1);
    let f = |range: std::ops::Range<usize>, band: &[T]| {
        // SAFETY: every band or part comes with rows of its own.
        let ys = unsafe { ys.rows(range.clone()) };
        match &kept {
            // SAFETY: as above.
            Some(kept) => kernel::head_rows::<T, true>((act, out_act), band, w, b, unsafe { kept.rows(range) }, ys),
            None => kernel::head_rows::<T, false>((act, out_act), band, w, b, &mut [], ys),
        }
    };
    hidden.forward_bands(input, rows, scratch, &f)
}

/// Buffers for [`Mlp::infer`]; they grow to the largest batch seen.
#[derive(Clone, Debug, Default)]
pub struct MlpScratch<T> {
    a: Vec<T>,
    b: Vec<T>,
    /// The output of a scalar head (see [`Mlp::scalar_head_from`]).
    out: Vec<T>,
}

impl<T: Scalar> Module<T> for Mlp<T> {
    fn visit_params<'a>(&'a self, f: &mut dyn FnMut(&'a Param<T>)) {
        self.layers.iter().for_each(|l| l.visit_params(f));
    }
    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param<T>)) {
        self.layers.iter_mut().for_each(|l| l.visit_params_mut(f));
    }
}
