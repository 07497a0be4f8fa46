//! A GRU cell in PyTorch's convention, unrolled over a sequence with backpropagation through time.
//!
//! Gates, for input x and previous hidden state h (rows of `weight_ih_l0` and `weight_hh_l0` in
//! the order r, z, n):
//!   r = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
//!   z = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
//!   n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
//!   h' = (1 - z) * n + z * h
//!
//! The input projection `x W_ih^T + b_ih` of a whole sequence does not depend on the recurrence,
//! so it is one product over `[steps * rows, input]`, and so are the weight gradients of both
//! projections in the backward pass; only `dh W_hh` runs step by step. Callers that can compute
//! the projection more cheaply themselves (the actor shares the state's part across samples)
//! write it into [`Gru::projection_mut`] and call [`Gru::forward_projected`].

use rand::Rng;

use crate::kernel::{matmul, MatMut, MatRef};
use crate::param::{prefixed, Module, Param};
use crate::scalar::Scalar;
use crate::{ensure_len, Mode};

/// `nn.GRU(input_size, hidden_size)` with one layer; sequences are laid out `[steps, rows, features]`.
#[derive(Clone, Debug)]
pub struct Gru<T> {
    pub input_size: usize,
    pub hidden: usize,
    pub weight_ih: Param<T>,
    pub weight_hh: Param<T>,
    pub bias_ih: Param<T>,
    pub bias_hh: Param<T>,
    input: Vec<T>,
    gi: Vec<T>,
    /// Hidden states `[steps + 1, rows, H]`, the first block being h0.
    h: Vec<T>,
    r: Vec<T>,
    z: Vec<T>,
    n: Vec<T>,
    ghn: Vec<T>,
    gh: Vec<T>,
    dgi: Vec<T>,
    dgh: Vec<T>,
    dh: Vec<T>,
    steps: usize,
    rows: usize,
    h0_zero: bool,
    cached: bool,
    input_cached: bool,
}

#[inline]
fn sigmoid<T: Scalar>(x: T) -> T {
    T::one() / (T::one() + (-x).exp())
}

impl<T: Scalar> Gru<T> {
    /// `name` prefixes the PyTorch names: `gru` gives `gru.weight_ih_l0`, ... Initialised
    /// U(-1/sqrt(H), 1/sqrt(H)) as PyTorch does.
    pub fn new<R: Rng + ?Sized>(name: &str, input_size: usize, hidden: usize, rng: &mut R) -> Self {
        assert!(input_size > 0 && hidden > 0, "GRU {name}: sizes must be positive");
        let bound = 1.0 / (hidden as f64).sqrt();
        let g = 3 * hidden;
        Self {
            input_size,
            hidden,
            weight_ih: Param::uniform(prefixed(name, "weight_ih_l0"), &[g, input_size], bound, rng),
            weight_hh: Param::uniform(prefixed(name, "weight_hh_l0"), &[g, hidden], bound, rng),
            bias_ih: Param::uniform(prefixed(name, "bias_ih_l0"), &[g], bound, rng),
            bias_hh: Param::uniform(prefixed(name, "bias_hh_l0"), &[g], bound, rng),
            input: Vec::new(),
            gi: Vec::new(),
            h: Vec::new(),
            r: Vec::new(),
            z: Vec::new(),
            n: Vec::new(),
            ghn: Vec::new(),
            gh: Vec::new(),
            dgi: Vec::new(),
            dgh: Vec::new(),
            dh: Vec::new(),
            steps: 0,
            rows: 0,
            h0_zero: true,
            cached: false,
            input_cached: false,
        }
    }

    /// `gi = x W_ih^T + b_ih` for `n_rows` rows of `x` (`[n_rows, input]`) into `gi` (`[n_rows, 3H]`).
    pub fn input_projection_into(&self, x: &[T], n_rows: usize, gi: &mut [T]) {
        let (i, g) = (self.input_size, 3 * self.hidden);
        assert!(
            x.len() >= n_rows * i,
            "GRU {}: input holds {} values, need {n_rows}x{i}",
            self.weight_ih.name,
            x.len()
        );
        for row in gi[..n_rows * g].chunks_exact_mut(g) {
            row.copy_from_slice(&self.bias_ih.value);
        }
        matmul(
            MatMut::row_major(&mut gi[..n_rows * g], n_rows, g),
            MatRef::row_major(&x[..n_rows * i], n_rows, i),
            MatRef::row_major(&self.weight_ih.value, g, i).t(),
            true,
        );
    }

    /// Runs the GRU over `steps` steps of `rows` sequences; `x` is `[steps, rows, input]`, `h0`
    /// is `[rows, H]` or `None` for zeros. Returns the hidden states h_1..h_steps, `[steps, rows, H]`.
    pub fn forward(&mut self, x: &[T], steps: usize, rows: usize, h0: Option<&[T]>, mode: Mode) -> &[T] {
        let len = steps * rows;
        let mut gi = std::mem::take(&mut self.gi);
        ensure_len(&mut gi, len * 3 * self.hidden);
        self.input_projection_into(x, len, &mut gi);
        self.gi = gi;
        self.input_cached = mode == Mode::Train;
        if self.input_cached {
            ensure_len(&mut self.input, len * self.input_size);
            self.input[..len * self.input_size].copy_from_slice(&x[..len * self.input_size]);
        }
        self.run_recurrence(steps, rows, h0, mode);
        self.outputs()
    }

    /// The buffer for input projections `[steps, rows, 3H]` (bias `b_ih` included), for callers
    /// that compute the projection themselves before [`Gru::forward_projected`].
    pub fn projection_mut(&mut self, steps: usize, rows: usize) -> &mut [T] {
        let len = steps * rows * 3 * self.hidden;
        ensure_len(&mut self.gi, len);
        &mut self.gi[..len]
    }

    /// Runs the recurrence on the projections already in [`Gru::projection_mut`].
    pub fn forward_projected(&mut self, steps: usize, rows: usize, h0: Option<&[T]>, mode: Mode) -> &[T] {
        self.input_cached = false;
        self.run_recurrence(steps, rows, h0, mode);
        self.outputs()
    }

    /// Hidden states h_1..h_steps of the last forward, `[steps, rows, H]`.
    pub fn outputs(&self) -> &[T] {
        let bh = self.rows * self.hidden;
        &self.h[bh..bh * (self.steps + 1)]
    }

    fn run_recurrence(&mut self, steps: usize, rows: usize, h0: Option<&[T]>, mode: Mode) {
        let hd = self.hidden;
        let (bh, g) = (rows * hd, 3 * hd);
        assert!(self.gi.len() >= steps * rows * g, "GRU: projections for {steps}x{rows} rows missing");
        self.steps = steps;
        self.rows = rows;
        self.cached = mode == Mode::Train;
        self.h0_zero = h0.is_none();
        ensure_len(&mut self.h, (steps + 1) * bh);
        ensure_len(&mut self.gh, rows * g);
        // In inference only one step of gate values is kept; training keeps all of them.
        let gate_len = if self.cached { steps * bh } else { bh };
        for buf in [&mut self.r, &mut self.z, &mut self.n, &mut self.ghn] {
            ensure_len(buf, gate_len);
        }
        match h0 {
            Some(h0) => {
                assert!(h0.len() >= bh, "GRU: h0 holds {} values, need {rows}x{hd}", h0.len());
                self.h[..bh].copy_from_slice(&h0[..bh]);
            }
            None => self.h[..bh].fill(T::zero()),
        }
        for t in 0..steps {
            // gh = h W_hh^T + b_hh; with h = 0 the product is skipped: gh is the bias.
            for row in self.gh[..rows * g].chunks_exact_mut(g) {
                row.copy_from_slice(&self.bias_hh.value);
            }
            let (h_prev, h_next) = self.h.split_at_mut((t + 1) * bh);
            let h_prev = &h_prev[t * bh..];
            if !(t == 0 && self.h0_zero) {
                matmul(
                    MatMut::row_major(&mut self.gh[..rows * g], rows, g),
                    MatRef::row_major(h_prev, rows, hd),
                    MatRef::row_major(&self.weight_hh.value, g, hd).t(),
                    true,
                );
            }
            let gate_off = if self.cached { t * bh } else { 0 };
            let gi_t = &self.gi[t * rows * g..(t + 1) * rows * g];
            let h_next = &mut h_next[..bh];
            for b in 0..rows {
                let gi_row = &gi_t[b * g..(b + 1) * g];
                let gh_row = &self.gh[b * g..(b + 1) * g];
                let o = gate_off + b * hd;
                for j in 0..hd {
                    let r = sigmoid(gi_row[j] + gh_row[j]);
                    let z = sigmoid(gi_row[hd + j] + gh_row[hd + j]);
                    let ghn = gh_row[2 * hd + j];
                    let n = (gi_row[2 * hd + j] + r * ghn).tanh();
                    let hp = h_prev[b * hd + j];
                    h_next[b * hd + j] = (T::one() - z) * n + z * hp;
                    self.r[o + j] = r;
                    self.z[o + j] = z;
                    self.n[o + j] = n;
                    self.ghn[o + j] = ghn;
                }
            }
        }
    }

    /// Backpropagation through time for the last training-mode forward.
    ///
    /// `dout` is `d loss / d h_t` for t = 1..steps (`[steps, rows, H]`). Accumulates all four
    /// parameter gradients; writes `d loss / d x` (`[steps, rows, input]`) and `d loss / d h0`
    /// (`[rows, H]`) when asked. After [`Gru::forward_projected`] the input part is the caller's:
    /// use [`Gru::backward_projected`] instead.
    pub fn backward(&mut self, dout: &[T], dx: Option<&mut [T]>, dh0: Option<&mut [T]>) {
        assert!(self.input_cached, "Gru::backward needs a training-mode Gru::forward");
        self.backward_projected(dout, dh0);
        let len = self.steps * self.rows;
        let (i, g) = (self.input_size, 3 * self.hidden);
        let dgi = &self.dgi[..len * g];
        let x = &self.input[..len * i];
        matmul(
            MatMut::row_major(&mut self.weight_ih.grad, g, i),
            MatRef::row_major(dgi, len, g).t(),
            MatRef::row_major(x, len, i),
            true,
        );
        add_column_sums(&mut self.bias_ih.grad, dgi);
        if let Some(dx) = dx {
            matmul(
                MatMut::row_major(&mut dx[..len * i], len, i),
                MatRef::row_major(dgi, len, g),
                MatRef::row_major(&self.weight_ih.value, g, i),
                false,
            );
        }
    }

    /// The recurrent part of the backward pass: accumulates the gradients of `weight_hh` and
    /// `bias_hh` and returns `d loss / d gi` (`[steps, rows, 3H]`), the gradient with respect to
    /// the input projections, from which the caller forms the `weight_ih`/`bias_ih` gradients.
    pub fn backward_projected(&mut self, dout: &[T], dh0: Option<&mut [T]>) -> &[T] {
        assert!(self.cached, "Gru backward without a training-mode forward");
        let (steps, rows, hd) = (self.steps, self.rows, self.hidden);
        let (bh, g) = (rows * hd, 3 * hd);
        assert!(dout.len() >= steps * bh, "GRU backward: dout holds {} values, need {}", dout.len(), steps * bh);
        ensure_len(&mut self.dgi, steps * rows * g);
        ensure_len(&mut self.dgh, steps * rows * g);
        ensure_len(&mut self.dh, bh);
        self.dh[..bh].fill(T::zero());
        for t in (0..steps).rev() {
            let h_prev = &self.h[t * bh..(t + 1) * bh];
            let dout_t = &dout[t * bh..(t + 1) * bh];
            let (o, go) = (t * bh, t * rows * g);
            for b in 0..rows {
                for j in 0..hd {
                    let k = b * hd + j;
                    let dh = self.dh[k] + dout_t[k];
                    let (r, z, n, ghn) = (self.r[o + k], self.z[o + k], self.n[o + k], self.ghn[o + k]);
                    let dn_pre = dh * (T::one() - z) * (T::one() - n * n);
                    let dz_pre = dh * (h_prev[k] - n) * z * (T::one() - z);
                    let dr_pre = dn_pre * ghn * r * (T::one() - r);
                    let row = go + b * g;
                    self.dgi[row + j] = dr_pre;
                    self.dgi[row + hd + j] = dz_pre;
                    self.dgi[row + 2 * hd + j] = dn_pre;
                    self.dgh[row + j] = dr_pre;
                    self.dgh[row + hd + j] = dz_pre;
                    self.dgh[row + 2 * hd + j] = dn_pre * r;
                    // The direct path through h' = ... + z * h; the path through W_hh is added below.
                    self.dh[k] = dh * z;
                }
            }
            let needs_carry = t > 0 || (dh0.is_some() && !self.h0_zero);
            if needs_carry {
                matmul(
                    MatMut::row_major(&mut self.dh[..bh], rows, hd),
                    MatRef::row_major(&self.dgh[go..go + rows * g], rows, g),
                    MatRef::row_major(&self.weight_hh.value, g, hd),
                    true,
                );
            }
        }
        if let Some(dh0) = dh0 {
            if self.h0_zero {
                // h0 = 0 is not an input then, but its gradient is still well defined.
                matmul(
                    MatMut::row_major(&mut self.dh[..bh], rows, hd),
                    MatRef::row_major(&self.dgh[..rows * g], rows, g),
                    MatRef::row_major(&self.weight_hh.value, g, hd),
                    true,
                );
            }
            dh0[..bh].copy_from_slice(&self.dh[..bh]);
        }
        // dW_hh += sum_t dgh_t^T h_{t-1}, one product; the h0 = 0 block contributes nothing.
        let first = if self.h0_zero { 1 } else { 0 };
        if steps > first {
            let n_rows = (steps - first) * rows;
            matmul(
                MatMut::row_major(&mut self.weight_hh.grad, g, hd),
                MatRef::row_major(&self.dgh[first * rows * g..steps * rows * g], n_rows, g).t(),
                MatRef::row_major(&self.h[first * bh..steps * bh], n_rows, hd),
                true,
            );
        }
        add_column_sums(&mut self.bias_hh.grad, &self.dgh[..steps * rows * g]);
        &self.dgi[..steps * rows * g]
    }

    /// `d loss / d gi` of the last backward pass, `[steps, rows, 3H]`.
    pub fn projection_grad(&self) -> &[T] {
        &self.dgi[..self.steps * self.rows * 3 * self.hidden]
    }

    /// The pieces a caller needs to finish the input part of the backward pass after
    /// [`Gru::backward_projected`]: `d loss / d gi` and the `weight_ih`, `bias_ih` parameters.
    pub fn input_grad_parts(&mut self) -> (&[T], &mut Param<T>, &mut Param<T>) {
        let len = self.steps * self.rows * 3 * self.hidden;
        (&self.dgi[..len], &mut self.weight_ih, &mut self.bias_ih)
    }
}

/// `acc[j] += sum_rows m[row, j]` for a row-major `m` whose width is `acc.len()`.
pub(crate) fn add_column_sums<T: Scalar>(acc: &mut [T], m: &[T]) {
    for row in m.chunks_exact(acc.len()) {
        for (a, &v) in acc.iter_mut().zip(row) {
            *a += v;
        }
    }
}

impl<T: Scalar> Module<T> for Gru<T> {
    fn visit_params<'a>(&'a self, f: &mut dyn FnMut(&'a Param<T>)) {
        f(&self.weight_ih);
        f(&self.weight_hh);
        f(&self.bias_ih);
        f(&self.bias_hh);
    }
    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param<T>)) {
        f(&mut self.weight_ih);
        f(&mut self.weight_hh);
        f(&mut self.bias_ih);
        f(&mut self.bias_hh);
    }
}
