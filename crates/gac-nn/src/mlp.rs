//! A multi-layer perceptron built from [`Linear`] layers and one hidden activation.

use rand::Rng;

use crate::activation::{with_elementwise, Activation};
use crate::kernel::BandFn;
use crate::linear::Linear;
use crate::par;
use crate::par::DisjointRows;
use crate::param::{prefixed, Module, Param};
use crate::scalar::Scalar;
use crate::{ensure_len, Mode};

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
    /// (BENCHMARKS.md, session 6: the activation pass and the 1-column product were passes over
    /// the whole hidden layer). `layers.len()` when nothing is fused.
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
        self.forward_impl(x, rows, mode, true)
    }

    /// A training forward that keeps no copy of its input: the caller keeps `x` unchanged and
    /// hands it to [`Mlp::backward_with_input`] (the AIQN actor's head, whose 12288-row input
    /// the actor keeps anyway: the copy was a pass over 20 MB).
    #[track_caller]
    pub fn forward_train_borrowed(&mut self, x: &[T], rows: usize) -> &[T] {
        self.forward_impl(x, rows, Mode::Train, false)
    }

    #[track_caller]
    fn forward_impl(&mut self, x: &[T], rows: usize, mode: Mode, copy_input: bool) -> &[T] {
        let n_in = self.in_features();
        assert!(x.len() >= rows * n_in, "Mlp: input holds {} values, need {rows}x{n_in}", x.len());
        self.rows = rows;
        self.cached = mode == Mode::Train;
        self.input_cached = self.cached && copy_input;
        if self.input_cached {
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
            let input = if l == 0 { x } else { &before[l - 1][..] };
            self.layers[l].forward_into(input, rows, &mut out[..out_len]);
            act.apply(&mut out[..out_len]);
        }
        if fused < self.layers.len() {
            // The last hidden layer's activation is kept: the backward reads it.
            let l = fused;
            let width = self.layers[l].out_features;
            let (before, rest) = self.acts.split_at_mut(l);
            let (hidden, y) = rest.split_at_mut(1);
            ensure_len(&mut hidden[0], rows * width);
            ensure_len(&mut y[0], rows);
            let input = if l == 0 { x } else { &before[l - 1][..] };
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
        self.backward_impl(&input, dy, dx, None);
        self.input = input;
    }

    /// The backward of [`Mlp::forward_train_borrowed`], given the input `x` it saw.
    #[track_caller]
    pub fn backward_with_input(&mut self, x: &[T], dy: &[T], dx: Option<&mut [T]>) {
        assert!(self.cached, "Mlp::backward_with_input without a training-mode forward");
        let n_in = self.in_features();
        assert!(x.len() >= self.rows * n_in, "Mlp backward: input holds {} values, need {}x{n_in}", x.len(), self.rows);
        self.backward_impl(x, dy, dx, None);
    }

    /// [`Mlp::backward_with_input`] with `d loss / d x` handed to `f` band by band instead of
    /// stored (see [`crate::kernel::matmul_bands`]: the same bits, in bands of rows that may
    /// arrive on two threads at once, in any order).
    #[track_caller]
    pub fn backward_with_input_bands(&mut self, x: &[T], dy: &[T], f: BandFn<'_, T>) {
        assert!(self.cached, "Mlp::backward_with_input_bands without a training-mode forward");
        let n_in = self.in_features();
        assert!(x.len() >= self.rows * n_in, "Mlp backward: input holds {} values, need {}x{n_in}", x.len(), self.rows);
        self.backward_impl(x, dy, None, Some(f));
    }

    fn backward_impl(&mut self, x: &[T], dy: &[T], dx: Option<&mut [T]>, dx_bands: Option<BandFn<'_, T>>) {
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
        if fused {
            let last = plain;
            let i = self.layers[last].in_features;
            self.activation(last).backward_in_place(&self.acts[last][..rows], &mut self.grad_a[..rows]);
            self.layers[last].backward_from(&self.acts[last - 1][..rows * i], &self.grad_a[..rows], rows, None, false);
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
                scalar_head(layers, (self.hidden, self.output), input, rows, dst, None, &mut scratch.out[..rows]);
                return &scratch.out[..rows];
            }
            layer.forward_into(input, rows, &mut dst[..out_len]);
            self.activation(l).apply(&mut dst[..out_len]);
        }
        let out = rows * self.out_features();
        if self.layers.len() % 2 == 1 {
            &scratch.a[..out]
        } else {
            &scratch.b[..out]
        }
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
    input: &[T],
    rows: usize,
    scratch: &mut Vec<T>,
    kept: Option<&mut [T]>,
    ys: &mut [T],
) {
    let width = hidden.out_features;
    let (w, b) = (&last.weight.value[..width], last.bias.value[0]);
    let kept = kept.map(|k| DisjointRows::new(k, width));
    let ys = DisjointRows::new(ys, 1);
    hidden.forward_bands(input, rows, scratch, &|range, band| {
        // SAFETY: every band or part comes with rows of its own.
        let ys = unsafe { ys.rows(range.clone()) };
        let pres = band.chunks_exact(width);
        match &kept {
            Some(kept) => {
                // SAFETY: as above.
                let kept = unsafe { kept.rows(range) };
                for ((y, pre), kept) in ys.iter_mut().zip(pres).zip(kept.chunks_exact_mut(width)) {
                    *y = out_act.of(hidden_dot::<T, true>(act, pre, w, kept) + b);
                }
            }
            None => {
                for (y, pre) in ys.iter_mut().zip(pres) {
                    *y = out_act.of(hidden_dot::<T, false>(act, pre, w, &mut []) + b);
                }
            }
        }
    });
}

/// `sum_j act(pre[j]) w[j]` in a fixed order (16 running sums, then a fixed tree), writing
/// `act(pre[j])` into `kept` when `KEEP`: the fused scalar head's dot product, the same bits in
/// the training forward and in inference.
#[inline]
fn hidden_dot<T: Scalar, const KEEP: bool>(act: Activation, pre: &[T], w: &[T], kept: &mut [T]) -> T {
    crate::activation::with_elementwise!(act, a => act_dot::<T, KEEP>(|v| a.of(v), pre, w, kept))
}

#[inline(always)]
fn act_dot<T: Scalar, const KEEP: bool>(f: impl Fn(T) -> T, pre: &[T], w: &[T], kept: &mut [T]) -> T {
    const LANES: usize = 16;
    let n = pre.len();
    let w = &w[..n];
    let full = n / LANES * LANES;
    let mut acc = [T::zero(); LANES];
    // Fixed-size chunks, so that the lane loop has no bounds checks and vectorises.
    let chunks = pre[..full].chunks_exact(LANES).zip(w[..full].chunks_exact(LANES));
    if KEEP {
        for ((p, wv), k) in chunks.zip(kept[..full].chunks_exact_mut(LANES)) {
            let (p, wv, k): (&[T; LANES], &[T; LANES], &mut [T; LANES]) =
                (p.try_into().unwrap(), wv.try_into().unwrap(), k.try_into().unwrap());
            for l in 0..LANES {
                let v = f(p[l]);
                k[l] = v;
                acc[l] += v * wv[l];
            }
        }
    } else {
        for (p, wv) in chunks {
            let (p, wv): (&[T; LANES], &[T; LANES]) = (p.try_into().unwrap(), wv.try_into().unwrap());
            for l in 0..LANES {
                acc[l] += f(p[l]) * wv[l];
            }
        }
    }
    for j in full..n {
        let v = f(pre[j]);
        if KEEP {
            kept[j] = v;
        }
        acc[j - full] += v * w[j];
    }
    let mut width = LANES;
    while width > 1 {
        width /= 2;
        for l in 0..width {
            acc[l] += acc[l + width];
        }
    }
    acc[0]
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
