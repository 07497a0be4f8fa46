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
    /// pre-activation as bf16 bits, and its column sums per [`SUM_ROWS`] rows in f32.
    grad16: Vec<u16>,
    grad_sums: Vec<T>,
    /// With them, the scalar output layer's gradients summed per [`SUM_ROWS`] rows.
    out_sums: Vec<T>,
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
            grad16: Vec::new(),
            grad_sums: Vec::new(),
            out_sums: Vec::new(),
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
        self.forward_impl(Input::F32(x), rows, mode, true)
    }

    /// A training forward that keeps no copy of its input: the caller keeps `x` unchanged and
    /// hands it to [`Mlp::backward_with_input`] (the AIQN actor's head, whose 12288-row input
    /// the actor keeps anyway: the copy was a pass over 20 MB).
    #[track_caller]
    pub fn forward_train_borrowed(&mut self, x: &[T], rows: usize) -> &[T] {
        self.forward_impl(Input::F32(x), rows, Mode::Train, false)
    }

    /// [`Mlp::forward_train_borrowed`] of a scalar head of one hidden layer
    /// ([`Mlp::scalar_head_from`] is 0: the AIQN actor's head) on an input given as bf16 bits,
    /// which only its products read: the bits of the f32 input's run where those products run on
    /// AMX (elsewhere, of the widened values). Its backward is
    /// [`Mlp::backward_with_bf16_input_bands`].
    #[track_caller]
    pub fn forward_train_borrowed_bf16(&mut self, x: &[u16], rows: usize) -> &[T] {
        assert_eq!(self.scalar_head_from(), 0, "Mlp: a bf16 input needs a scalar head of one hidden layer");
        self.forward_impl(Input::Bf16(x), rows, Mode::Train, false)
    }

    /// The backward of [`Mlp::forward_train_borrowed_bf16`] given the bf16 input it saw, with
    /// `d loss / d x` handed to `f` band by band as in [`Mlp::backward_with_input_bands`].
    #[track_caller]
    pub fn backward_with_bf16_input_bands(&mut self, x: &[u16], dy: &[T], f: BandFn<'_, T>) {
        assert!(self.cached, "Mlp::backward_with_bf16_input_bands without a training-mode forward");
        assert_eq!(self.scalar_head_from(), 0, "Mlp: a bf16 input needs a scalar head of one hidden layer");
        let n_in = self.in_features();
        assert!(x.len() >= self.rows * n_in, "Mlp backward: input holds {} values, need {}x{n_in}", x.len(), self.rows);
        self.backward_impl(Input::Bf16(x), dy, None, Some(f));
    }

    #[track_caller]
    fn forward_impl(&mut self, x: Input<'_, T>, rows: usize, mode: Mode, copy_input: bool) -> &[T] {
        let n_in = self.in_features();
        assert!(x.len() >= rows * n_in, "Mlp: input holds {} values, need {rows}x{n_in}", x.len());
        self.rows = rows;
        self.cached = mode == Mode::Train;
        self.input_cached = self.cached && copy_input;
        if self.input_cached {
            let Input::F32(x) = x else { unreachable!("only f32 inputs are copied") };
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
                (0, Input::F32(x)) => x,
                (0, Input::Bf16(_)) => unreachable!("a bf16 input goes straight into a scalar head"),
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
            let input = if l == 0 { x } else { Input::F32(&before[l - 1][..]) };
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
        self.backward_impl(Input::F32(&input), dy, dx, None);
        self.input = input;
    }

    /// The backward of [`Mlp::forward_train_borrowed`], given the input `x` it saw.
    #[track_caller]
    pub fn backward_with_input(&mut self, x: &[T], dy: &[T], dx: Option<&mut [T]>) {
        assert!(self.cached, "Mlp::backward_with_input without a training-mode forward");
        let n_in = self.in_features();
        assert!(x.len() >= self.rows * n_in, "Mlp backward: input holds {} values, need {}x{n_in}", x.len(), self.rows);
        self.backward_impl(Input::F32(x), dy, dx, None);
    }

    /// [`Mlp::backward_with_input`] with `d loss / d x` handed to `f` band by band instead of
    /// stored (see [`crate::kernel::matmul_bands`]: the same bits, in bands of rows that may
    /// arrive on two threads at once, in any order).
    #[track_caller]
    pub fn backward_with_input_bands(&mut self, x: &[T], dy: &[T], f: BandFn<'_, T>) {
        assert!(self.cached, "Mlp::backward_with_input_bands without a training-mode forward");
        let n_in = self.in_features();
        assert!(x.len() >= self.rows * n_in, "Mlp backward: input holds {} values, need {}x{n_in}", x.len(), self.rows);
        self.backward_impl(Input::F32(x), dy, None, Some(f));
    }

    /// The scalar head's backward pass (`grad_a` holds d loss / d y) through its last layer and
    /// the hidden activation, written as bf16 bits to `grad16`, with the f32 column sums of
    /// each [`SUM_ROWS`] rows in `grad_sums` (the parts own whole blocks of rows, so the sums
    /// do not depend on the thread count). The last layer's own gradients as in the f32 pass.
    ///
    /// The last layer's weight gradient (`sum_r g[r] y[r]`, g its d loss / d pre-activation, y
    /// the hidden activations) is summed in the same pass, per block of rows and then over the
    /// blocks in order: one read of the 20 MB of activations instead of two.
    fn scalar_head_grad_bf16(&mut self, rows: usize) {
        let (last, i) = (1, self.layers[1].in_features);
        let blocks = rows.div_ceil(SUM_ROWS);
        ensure_len(&mut self.grad16, rows * i);
        ensure_len(&mut self.grad_sums, blocks * i);
        // Per block: the last layer's weight gradient (i values) and its bias gradient (1).
        ensure_len(&mut self.out_sums, blocks * (i + 1));
        self.activation(last).backward_in_place(&self.acts[last][..rows], &mut self.grad_a[..rows]);
        let (w, y, g) = (&self.layers[last].weight.value[..i], &self.acts[0][..rows * i], &self.grad_a[..rows]);
        let act = self.activation(0);
        let out = DisjointRows::new(&mut self.grad16[..rows * i], i);
        let sums = DisjointRows::new(&mut self.grad_sums[..blocks * i], i);
        let out_sums = DisjointRows::new(&mut self.out_sums[..blocks * (i + 1)], i + 1);
        let parts = par::parts(blocks, SUM_ROWS * i);
        par::run((0..parts).map(|p| par::part_rows(blocks, parts, p)), |bs| {
            let rs = bs.start * SUM_ROWS..(bs.end * SUM_ROWS).min(rows);
            // SAFETY: the parts' blocks, and so their rows, are disjoint.
            let (out, sums, out_sums) =
                unsafe { (out.rows(rs.clone()), sums.rows(bs.clone()), out_sums.rows(bs.clone())) };
            sums.fill(T::zero());
            out_sums.fill(T::zero());
            let mut row = vec![T::zero(); i];
            with_elementwise!(act, a => {
                for (r, out) in rs.clone().zip(out.chunks_exact_mut(i)) {
                    let (y, s) = (&y[r * i..(r + 1) * i], g[r]);
                    let block = r / SUM_ROWS - bs.start;
                    let sum = &mut sums[block * i..][..i];
                    let (w_sum, b_sum) = out_sums[block * (i + 1)..][..i + 1].split_at_mut(i);
                    for ((((o, &y), &w), acc), w_acc) in
                        row.iter_mut().zip(y).zip(w).zip(sum.iter_mut()).zip(w_sum.iter_mut())
                    {
                        *o = a.grad_of(y, s * w);
                        *acc += *o;
                        *w_acc = crate::math::mul_add(s, y, *w_acc);
                    }
                    b_sum[0] += s;
                    crate::kernel::store_bf16(&row, out);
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

    fn backward_impl(&mut self, x: Input<'_, T>, dy: &[T], dx: Option<&mut [T]>, dx_bands: Option<BandFn<'_, T>>) {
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
        // The one hidden layer of a scalar head whose input gradient goes to bands (the actor's
        // head): its d loss / d pre-activation feeds only its two products, so with both on
        // AMX it is stored in bf16 (half the memory traffic of the f32 rows, which are not kept).
        if let (true, 1, Some(f)) = (fused, plain, dx_bands) {
            let (i, n_in) = (self.layers[0].out_features, self.layers[0].in_features);
            if crate::kernel::bf16_operands::<T>(&[(i, n_in, rows), (rows, n_in, i)]) {
                self.scalar_head_grad_bf16(rows);
                let (grad16, sums) = (&self.grad16[..rows * i], &self.grad_sums[..rows.div_ceil(SUM_ROWS) * i]);
                let (layer, scratch) = (&mut self.layers[0], &mut self.grad_b);
                match x {
                    Input::F32(x) => layer.backward_from_bands_a16(&x[..rows * n_in], grad16, sums, rows, scratch, f),
                    Input::Bf16(x) => layer.backward_from_bands_ab16(&x[..rows * n_in], grad16, sums, rows, scratch, f),
                }
                return;
            }
        }
        // The f32 passes below read the input as values: a bf16 input (off AMX) is widened.
        let wide: Vec<T>;
        let x = match x {
            Input::F32(x) => x,
            Input::Bf16(x) => {
                wide = x.iter().map(|&h| T::of(crate::amx::bf16_to_f32(h) as f64)).collect();
                &wide
            }
        };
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
                let input = Input::F32(input);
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
    input: Input<'_, T>,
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
            Some(kept) => T::head_rows_dispatch::<true>((act, out_act), band, w, b, unsafe { kept.rows(range) }, ys),
            None => T::head_rows_dispatch::<false>((act, out_act), band, w, b, &mut [], ys),
        }
    };
    match input {
        Input::F32(x) => hidden.forward_bands(x, rows, scratch, &f),
        Input::Bf16(x) => hidden.forward_bands_a16(x, rows, scratch, &f),
    }
}

/// A layer's input: values, or bf16 bits of them.
#[derive(Clone, Copy)]
enum Input<'a, T> {
    F32(&'a [T]),
    Bf16(&'a [u16]),
}

impl<T> Input<'_, T> {
    fn len(&self) -> usize {
        match self {
            Input::F32(x) => x.len(),
            Input::Bf16(x) => x.len(),
        }
    }
}

/// Per row of `pres` (rows of `w.len()` pre-activations): `ys[r] = out_act(act(pre) . w + b)`,
/// `act(pre)` written into `kept`'s rows when `KEEP`, for f32 (`Scalar::head_rows_dispatch`):
/// [`head_rows_body`], or on a CPU with AVX-512 its 16-lane form [`head_rows_f32_avx512`] (the
/// same bits).
pub(crate) fn head_rows_f32<const KEEP: bool>(
    acts: (Activation, Activation),
    pres: &[f32],
    w: &[f32],
    b: f32,
    kept: &mut [f32],
    ys: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if crate::avx512() {
        // SAFETY: the CPU has AVX-512F (checked at run time).
        return unsafe { head_rows_f32_avx512::<KEEP>(acts, pres, w, b, kept, ys) };
    }
    head_rows_body::<f32, KEEP>(acts, pres, w, b, kept, ys)
}

/// [`head_rows_body`] on AVX-512 registers, written out: the compiler split the generic body's
/// 16 lanes into pieces of 1 and 2 (BENCHMARKS.md, session 8). Each lane does what the body does
/// to it (the tail's lanes are zeros, as the body pads them), so the bits are the same.
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn head_rows_f32_avx512<const KEEP: bool>(
    (act, out_act): (Activation, Activation),
    pres: &[f32],
    w: &[f32],
    b: f32,
    kept: &mut [f32],
    ys: &mut [f32],
) {
    use std::arch::x86_64::*;
    let width = w.len();
    assert!(pres.len() >= ys.len() * width && (!KEEP || kept.len() >= ys.len() * width));
    let zero = _mm512_setzero_ps();
    let slope = match act {
        Activation::LeakyRelu(s) => _mm512_set1_ps(s as f32),
        _ => zero,
    };
    let apply = |x: __m512| -> __m512 {
        match act {
            Activation::Identity => x,
            Activation::Relu => _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, zero), x),
            Activation::LeakyRelu(_) => _mm512_mask_mul_ps(x, _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, zero), x, slope),
            Activation::Tanh => {
                let mut v = [0.0f32; 16];
                // SAFETY: 16 f32 to and from a local array.
                unsafe { _mm512_storeu_ps(v.as_mut_ptr(), x) };
                for v in &mut v {
                    *v = crate::math::tanh_f32(*v);
                }
                // SAFETY: as above.
                unsafe { _mm512_loadu_ps(v.as_ptr()) }
            }
        }
    };
    for (r, y) in ys.iter_mut().enumerate() {
        let mut acc = zero;
        let mut j = 0;
        while j < width {
            let valid = (width - j).min(16);
            let mask = (u32::MAX >> (32 - valid)) as u16;
            // SAFETY: lanes j..j + valid of row r of pres, of w and of kept's row r (checked
            // above); masked lanes are neither read nor written.
            unsafe {
                let x = _mm512_maskz_loadu_ps(mask, pres.as_ptr().add(r * width + j));
                let wv = _mm512_maskz_loadu_ps(mask, w.as_ptr().add(j));
                let v = apply(x);
                if KEEP {
                    _mm512_mask_storeu_ps(kept.as_mut_ptr().add(r * width + j), mask, v);
                }
                acc = if cfg!(target_feature = "fma") {
                    _mm512_fmadd_ps(v, wv, acc)
                } else {
                    _mm512_add_ps(_mm512_mul_ps(v, wv), acc)
                };
            }
            j += 16;
        }
        let mut lanes = [0.0f32; 16];
        // SAFETY: 16 f32 into a local array.
        unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), acc) };
        *y = out_act.of(reduce_lanes(&mut lanes) + b);
    }
}

/// The fixed tree that adds up the 16 running sums of [`act_dot`].
#[inline(always)]
fn reduce_lanes<T: Scalar>(acc: &mut [T; 16]) -> T {
    let mut width = 16;
    while width > 1 {
        width /= 2;
        for l in 0..width {
            acc[l] += acc[l + width];
        }
    }
    acc[0]
}

#[inline(always)]
pub(crate) fn head_rows_body<T: Scalar, const KEEP: bool>(
    (act, out_act): (Activation, Activation),
    pres: &[T],
    w: &[T],
    b: T,
    kept: &mut [T],
    ys: &mut [T],
) {
    let width = w.len();
    crate::activation::with_elementwise!(act, a => {
        let f = |v| a.of(v);
        if KEEP {
            for ((y, pre), kept) in ys.iter_mut().zip(pres.chunks_exact(width)).zip(kept.chunks_exact_mut(width)) {
                *y = out_act.of(act_dot::<T, true>(f, pre, w, kept) + b);
            }
        } else {
            for (y, pre) in ys.iter_mut().zip(pres.chunks_exact(width)) {
                *y = out_act.of(act_dot::<T, false>(f, pre, w, &mut []) + b);
            }
        }
    })
}

/// `sum_j act(pre[j]) w[j]` in a fixed order (16 running sums of fused multiply-adds, the tail
/// zero-padded to 16, then a fixed tree), writing `act(pre[j])` into `kept` when `KEEP`: the
/// fused scalar head's dot product, the same bits in the training forward and in inference.
#[inline(always)]
fn act_dot<T: Scalar, const KEEP: bool>(f: impl Fn(T) -> T, pre: &[T], w: &[T], kept: &mut [T]) -> T {
    const LANES: usize = 16;
    let n = pre.len();
    let w = &w[..n];
    let full = n / LANES * LANES;
    let mut acc = [T::zero(); LANES];
    #[inline(always)]
    fn lanes<T: Scalar>(f: &impl Fn(T) -> T, p: &[T; LANES], wv: &[T; LANES], acc: &mut [T; LANES]) -> [T; LANES] {
        let mut v = [T::zero(); LANES];
        for l in 0..LANES {
            v[l] = f(p[l]);
        }
        for l in 0..LANES {
            acc[l] = crate::math::mul_add(v[l], wv[l], acc[l]);
        }
        v
    }
    let chunks = pre[..full].chunks_exact(LANES).zip(w[..full].chunks_exact(LANES));
    if KEEP {
        for ((p, wv), k) in chunks.zip(kept[..full].chunks_exact_mut(LANES)) {
            let k: &mut [T; LANES] = k.try_into().unwrap();
            *k = lanes(&f, p.try_into().unwrap(), wv.try_into().unwrap(), &mut acc);
        }
    } else {
        for (p, wv) in chunks {
            lanes(&f, p.try_into().unwrap(), wv.try_into().unwrap(), &mut acc);
        }
    }
    if full < n {
        let (mut p, mut wv) = ([T::zero(); LANES], [T::zero(); LANES]);
        p[..n - full].copy_from_slice(&pre[full..]);
        wv[..n - full].copy_from_slice(&w[full..]);
        let v = lanes(&f, &p, &wv, &mut acc);
        if KEEP {
            kept[full..n].copy_from_slice(&v[..n - full]);
        }
    }
    reduce_lanes(&mut acc)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_head_rows_are_right_and_the_same_bits_on_avx512_as_on_the_baseline() {
        // Widths with and without a tail past the 16 lanes; every activation kind.
        for width in [300, 403, 16, 5] {
            let rows = 7;
            let v = |n: usize, seed: u64| -> Vec<f32> {
                crate::gradcheck::test_values(n, seed, -3.0, 3.0).into_iter().map(|x| x as f32).collect()
            };
            let (pres, w) = (v(rows * width, 1), v(width, 2));
            for act in [Activation::Identity, Activation::Relu, Activation::LEAKY, Activation::Tanh] {
                let acts = (act, Activation::Tanh);
                let run = |wide: bool, keep: bool| {
                    let (mut kept, mut ys) = (vec![0.0f32; rows * width], vec![0.0f32; rows]);
                    let kept_out: &mut [f32] = if keep { &mut kept } else { &mut [] };
                    #[cfg(target_arch = "x86_64")]
                    if wide {
                        // SAFETY: the caller checked avx512().
                        unsafe {
                            if keep {
                                head_rows_f32_avx512::<true>(acts, &pres, &w, 0.25, kept_out, &mut ys)
                            } else {
                                head_rows_f32_avx512::<false>(acts, &pres, &w, 0.25, kept_out, &mut ys)
                            }
                        }
                        return (kept, ys);
                    }
                    assert!(!wide);
                    if keep {
                        head_rows_body::<f32, true>(acts, &pres, &w, 0.25, kept_out, &mut ys)
                    } else {
                        head_rows_body::<f32, false>(acts, &pres, &w, 0.25, kept_out, &mut ys)
                    }
                    (kept, ys)
                };
                let (kept, ys) = run(false, true);
                assert_eq!(run(false, false).1, ys, "{act:?}, width {width}: inference and training differ");
                for r in 0..rows {
                    let pre = &pres[r * width..(r + 1) * width];
                    let dot: f64 = pre.iter().zip(&w).map(|(&p, &w)| act.of(p as f64) * w as f64).sum();
                    let want = (dot + 0.25).tanh();
                    assert!((ys[r] as f64 - want).abs() < 1e-5, "{act:?}, width {width}, row {r}: {} vs {want}", ys[r]);
                    for (k, &p) in kept[r * width..(r + 1) * width].iter().zip(pre) {
                        assert!((*k as f64 - act.of(p as f64)).abs() < 1e-6, "{act:?}: kept activation");
                    }
                }
                #[cfg(target_arch = "x86_64")]
                if crate::avx512() {
                    for keep in [true, false] {
                        let (a, b) = (run(true, keep), run(false, keep));
                        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        assert_eq!(bits(&a.0), bits(&b.0), "{act:?}, width {width}: kept bits");
                        assert_eq!(bits(&a.1), bits(&b.1), "{act:?}, width {width}: output bits");
                    }
                }
            }
        }
    }
}
