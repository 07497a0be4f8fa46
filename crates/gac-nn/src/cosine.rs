//! The cosine embedding of a scalar, as IQN embeds its quantile level: `cos(pi * i * x)`, i = 1..n.

use crate::scalar::Scalar;
use crate::{ensure_len, Mode};

/// Maps each of `rows` scalars to `n` features `cos(pi * i * x)`, i = 1..n. No parameters.
#[derive(Clone, Debug)]
pub struct CosineEmbedding<T> {
    pub n: usize,
    /// 1, 2, ..., n.
    freq: Vec<T>,
    input: Vec<T>,
    output: Vec<T>,
    rows: usize,
    cached: bool,
}

impl<T: Scalar> CosineEmbedding<T> {
    pub fn new(n: usize) -> Self {
        assert!(n > 0, "CosineEmbedding needs at least one feature");
        Self {
            n,
            freq: (1..=n).map(|i| T::of(i as f64)).collect(),
            input: Vec::new(),
            output: Vec::new(),
            rows: 0,
            cached: false,
        }
    }

    /// Writes `[x.len(), n]` features into `out`, caching nothing.
    /// Large batches are split over the product threads ([`crate::par`]; the same bits).
    pub fn forward_into(&self, x: &[T], out: &mut [T]) {
        let n = self.n;
        assert_eq!(self.freq.len(), n, "CosineEmbedding: n changed after new(); make a new embedding");
        crate::par::for_rows(out, n, x.len(), 2 * n, |rows, out| {
            for (row, &x) in out.chunks_exact_mut(n).zip(&x[rows]) {
                for (o, &f) in row.iter_mut().zip(&self.freq) {
                    *o = (f * x).cos_pi();
                }
            }
        });
    }

    pub fn forward(&mut self, x: &[T], mode: Mode) -> &[T] {
        self.rows = x.len();
        ensure_len(&mut self.output, x.len() * self.n);
        let mut out = std::mem::take(&mut self.output);
        self.forward_into(x, &mut out);
        self.output = out;
        self.cached = mode == Mode::Train;
        if self.cached {
            ensure_len(&mut self.input, x.len());
            self.input[..x.len()].copy_from_slice(x);
        }
        &self.output[..self.rows * self.n]
    }

    /// `d loss / d x` given `d loss / d features` (`[rows, n]`), for the given inputs.
    pub fn backward_from(&self, x: &[T], dy: &[T], dx: &mut [T]) {
        let n = self.n;
        let pi = T::of(std::f64::consts::PI);
        for ((row, &x), d) in dy[..x.len() * n].chunks_exact(n).zip(x).zip(dx.iter_mut()) {
            let mut acc = T::zero();
            for (i, &g) in row.iter().enumerate() {
                let w = pi * T::of((i + 1) as f64);
                acc -= g * w * (w * x).sin();
            }
            *d = acc;
        }
    }

    /// Backward of the last training-mode forward.
    pub fn backward(&self, dy: &[T], dx: &mut [T]) {
        assert!(self.cached, "CosineEmbedding::backward without a training-mode forward");
        self.backward_from(&self.input[..self.rows], dy, dx);
    }
}
