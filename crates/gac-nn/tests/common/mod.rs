//! A network of the GAC AIQN actor's shape, built from gac-nn layers, for the gradient check
//! and the PyTorch fixture `composite.safetensors` (names as in `benches/reference/README.md`):
//! state MLP, cosine tau embedding, previous-value embedding, a GRU unrolled over the action
//! dimensions with teacher forcing, and a head shared across dimensions.
#![allow(dead_code)]

use gac_nn::param::{Module, Param};
use gac_nn::{Activation, CosineEmbedding, Gru, Linear, Mlp, Mode, Scalar};
use rand::SeedableRng;

pub struct Composite<T> {
    pub obs: usize,
    pub hidden: usize,
    pub n_cos: usize,
    pub state_emb: Linear<T>,
    pub tau_emb: Linear<T>,
    pub prev_emb: Linear<T>,
    pub gru: Gru<T>,
    pub head: Mlp<T>,
    cos: CosineEmbedding<T>,
    // caches, step-major: row d * B + b
    rows: usize,
    dims: usize,
    s: Vec<T>,
    cos_tau: Vec<T>,
    t: Vec<T>,
    tau_sm: Vec<T>,
    prev_sm: Vec<T>,
    cos_prev: Vec<T>,
    p: Vec<T>,
    x: Vec<T>,
    u: Vec<T>,
    pub out: Vec<T>,
}

impl<T: Scalar> Composite<T> {
    pub fn new(obs: usize, hidden: usize, n_cos: usize, seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        Self {
            obs,
            hidden,
            n_cos,
            state_emb: Linear::new("state_emb", obs, hidden, &mut rng),
            tau_emb: Linear::new("tau_emb", n_cos, hidden, &mut rng),
            prev_emb: Linear::new("prev_emb", n_cos, hidden, &mut rng),
            gru: Gru::new("gru", 2 * hidden, hidden, &mut rng),
            head: Mlp::new("head", &[hidden, hidden, 1], Activation::LEAKY, Activation::Tanh, &mut rng),
            cos: CosineEmbedding::new(n_cos),
            rows: 0,
            dims: 0,
            s: vec![],
            cos_tau: vec![],
            t: vec![],
            tau_sm: vec![],
            prev_sm: vec![],
            cos_prev: vec![],
            p: vec![],
            x: vec![],
            u: vec![],
            out: vec![],
        }
    }

    /// state `[B, obs]`, tau and target actions `[B, D]`; returns actions `[B, D]`.
    pub fn forward(&mut self, state: &[T], tau: &[T], target: &[T], rows: usize, dims: usize) -> &[T] {
        let (h, n) = (self.hidden, self.n_cos);
        let m = rows * dims;
        self.rows = rows;
        self.dims = dims;
        self.s = self.state_emb.forward(state, rows, Mode::Train).to_vec();
        Activation::LEAKY.apply(&mut self.s);
        self.tau_sm = (0..m).map(|r| tau[(r % rows) * dims + r / rows]).collect();
        self.prev_sm =
            (0..m).map(|r| if r < rows { T::zero() } else { target[(r % rows) * dims + r / rows - 1] }).collect();
        self.cos_tau = vec![T::zero(); m * n];
        self.cos.forward_into(&self.tau_sm, &mut self.cos_tau);
        self.t = self.tau_emb.forward(&self.cos_tau, m, Mode::Train).to_vec();
        self.cos_prev = vec![T::zero(); m * n];
        self.cos.forward_into(&self.prev_sm, &mut self.cos_prev);
        self.p = self.prev_emb.forward(&self.cos_prev, m, Mode::Train).to_vec();
        Activation::LEAKY.apply(&mut self.p);
        self.x = vec![T::zero(); m * 2 * h];
        for r in 0..m {
            let b = r % rows;
            self.x[r * 2 * h..r * 2 * h + h].copy_from_slice(&self.s[b * h..(b + 1) * h]);
            self.x[r * 2 * h + h..(r + 1) * 2 * h].copy_from_slice(&self.p[r * h..(r + 1) * h]);
        }
        let g = self.gru.forward(&self.x, dims, rows, None, Mode::Train).to_vec();
        self.u = g.iter().zip(&self.t).map(|(&g, &t)| g * t).collect();
        let a = self.head.forward(&self.u, m, Mode::Train).to_vec();
        self.out = vec![T::zero(); m];
        for r in 0..m {
            self.out[(r % rows) * dims + r / rows] = a[r];
        }
        &self.out
    }

    /// Backward for `d loss / d output = upstream`; returns (d state, d tau).
    pub fn backward(&mut self, upstream: &[T]) -> (Vec<T>, Vec<T>) {
        let (h, n, rows, dims) = (self.hidden, self.n_cos, self.rows, self.dims);
        let m = rows * dims;
        let da: Vec<T> = (0..m).map(|r| upstream[(r % rows) * dims + r / rows]).collect();
        let mut du = vec![T::zero(); m * h];
        self.head.backward(&da, Some(&mut du));
        let g = self.gru.outputs().to_vec();
        let dg: Vec<T> = du.iter().zip(&self.t).map(|(&d, &t)| d * t).collect();
        let dt: Vec<T> = du.iter().zip(&g).map(|(&d, &g)| d * g).collect();
        let mut dx = vec![T::zero(); m * 2 * h];
        self.gru.backward(&dg, Some(&mut dx), None);
        let mut ds = vec![T::zero(); rows * h];
        let mut dp = vec![T::zero(); m * h];
        for r in 0..m {
            let b = r % rows;
            for j in 0..h {
                ds[b * h + j] += dx[r * 2 * h + j];
                dp[r * h + j] = dx[r * 2 * h + h + j];
            }
        }
        Activation::LEAKY.backward_in_place(&self.p, &mut dp);
        self.prev_emb.backward(&dp, None);
        Activation::LEAKY.backward_in_place(&self.s, &mut ds);
        let mut dstate = vec![T::zero(); rows * self.obs];
        self.state_emb.backward(&ds, Some(&mut dstate));
        let mut dcos = vec![T::zero(); m * n];
        self.tau_emb.backward(&dt, Some(&mut dcos));
        let mut dtau_sm = vec![T::zero(); m];
        self.cos.backward_from(&self.tau_sm, &dcos, &mut dtau_sm);
        let mut dtau = vec![T::zero(); m];
        for r in 0..m {
            dtau[(r % rows) * dims + r / rows] = dtau_sm[r];
        }
        (dstate, dtau)
    }
}

impl<T: Scalar> Module<T> for Composite<T> {
    fn visit_params<'a>(&'a self, f: &mut dyn FnMut(&'a Param<T>)) {
        self.state_emb.visit_params(f);
        self.tau_emb.visit_params(f);
        self.prev_emb.visit_params(f);
        self.gru.visit_params(f);
        self.head.visit_params(f);
    }
    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param<T>)) {
        self.state_emb.visit_params_mut(f);
        self.tau_emb.visit_params_mut(f);
        self.prev_emb.visit_params_mut(f);
        self.gru.visit_params_mut(f);
        self.head.visit_params_mut(f);
    }
}

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
