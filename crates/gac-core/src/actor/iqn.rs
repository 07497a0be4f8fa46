//! The IQN actor: one tau per dimension, no recurrence.

use gac_nn::param::{Module, Param};
use gac_nn::{Activation, CosineEmbedding, Linear, Scalar};
use rand::Rng;

use super::SampleScratch;

use super::rows::*;

/// The non-autoregressive IQN actor:
/// `a_d = tanh(W_o leaky(W_h (leaky(W_s s) * leaky(W_t cos(tau_d)))))_d`, one tau per dimension.
///
/// Each coordinate sees only its own tau, so given the state the coordinates are independent:
/// the policy is a product of marginals (the reference draws one tau for all coordinates, which
/// puts each state's actions on a curve instead).
#[derive(Clone, Debug)]
pub struct IqnActor<T> {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: usize,
    pub n_cos: usize,
    pub state_emb: Linear<T>,
    pub tau_emb: Linear<T>,
    pub fc: Linear<T>,
    pub out: Linear<T>,
    cos: CosineEmbedding<T>,
    train: IqnTrain<T>,
}

#[derive(Clone, Debug, Default)]
struct IqnTrain<T> {
    n_states: usize,
    rows: usize,
    row_state: Vec<usize>,
    states: Vec<T>,
    s: Vec<T>,
    s_rows: Vec<T>,
    tau_sm: Vec<T>,
    cos_tau: Vec<T>,
    t: Vec<T>,
    u: Vec<T>,
    hid: Vec<T>,
    o: Vec<T>,
    pred: Vec<T>,
    d_o: Vec<T>,
    dhid: Vec<T>,
    du: Vec<T>,
    dt: Vec<T>,
    ds_rows: Vec<T>,
    ds: Vec<T>,
}

impl<T: Scalar> IqnActor<T> {
    pub fn new<R: Rng + ?Sized>(
        obs_dim: usize,
        act_dim: usize,
        hidden: usize,
        fc_hidden: usize,
        n_cos: usize,
        rng: &mut R,
    ) -> Self {
        assert!(
            obs_dim > 0 && act_dim > 0 && hidden > 0 && fc_hidden > 0 && n_cos > 0,
            "IQN actor: sizes must be positive"
        );
        Self {
            obs_dim,
            act_dim,
            hidden,
            n_cos,
            state_emb: Linear::new("state_emb", obs_dim, hidden, rng),
            tau_emb: Linear::new("tau_emb", n_cos, hidden, rng),
            fc: Linear::new("fc", hidden, fc_hidden, rng),
            out: Linear::new("out", fc_hidden, act_dim, rng),
            cos: CosineEmbedding::new(n_cos),
            train: IqnTrain::default(),
        }
    }

    /// Rows are step-major (`d * R + r`): dimension `d` of candidate `r` is one network
    /// evaluation with tau `[r, d]`, of which output `d` is kept.
    #[allow(clippy::too_many_arguments)]
    fn eval(
        &self,
        s_rows: &[T],
        tau_sm: &[T],
        m: usize,
        cos: &mut Vec<T>,
        t: &mut Vec<T>,
        u: &mut Vec<T>,
        hid: &mut Vec<T>,
        o: &mut Vec<T>,
    ) {
        let (h, nc) = (self.hidden, self.n_cos);
        let cos = buf(cos, m * nc);
        self.cos.forward_into(tau_sm, cos);
        let t = buf(t, m * h);
        self.tau_emb.forward_into(cos, m, t);
        LEAKY.apply(t);
        let u = buf(u, m * h);
        for ((u, &sv), &tv) in u.iter_mut().zip(s_rows).zip(t.iter()) {
            *u = sv * tv;
        }
        let hid = buf(hid, m * self.fc.out_features);
        self.fc.forward_into(u, m, hid);
        LEAKY.apply(hid);
        let o = buf(o, m * self.act_dim);
        self.out.forward_into(hid, m, o);
        Activation::Tanh.apply(o);
    }

    pub fn sample(
        &self,
        scratch: &mut SampleScratch<T>,
        states: &[T],
        n_states: usize,
        per_state: usize,
        taus: &[T],
        out: &mut [T],
    ) {
        let (h, dims) = (self.hidden, self.act_dim);
        let rows = n_states * per_state;
        let m = dims * rows;
        let sc = scratch;
        let s = buf(&mut sc.s, n_states * h);
        self.state_emb.forward_into(states, n_states, s);
        LEAKY.apply(s);
        let hrows = buf(&mut sc.h, m * h);
        gather_rows(s, h, (0..m).map(|i| (i % rows) / per_state), hrows);
        let tau_sm = buf(&mut sc.tau_col, m);
        to_step_major(taus, rows, dims, tau_sm);
        self.eval(
            &sc.h[..m * h],
            &sc.tau_col[..m],
            m,
            &mut sc.cos,
            &mut sc.t,
            &mut sc.u,
            &mut sc.iqn_hidden,
            &mut sc.iqn_out,
        );
        for d in 0..dims {
            for r in 0..rows {
                out[r * dims + d] = sc.iqn_out[(d * rows + r) * dims + d];
            }
        }
    }

    pub fn train_forward(&mut self, states: &[T], n_states: usize, row_state: &[usize], taus: &[T]) -> &[T] {
        let (h, dims) = (self.hidden, self.act_dim);
        let rows = row_state.len();
        let m = dims * rows;
        let mut tr = std::mem::take(&mut self.train);
        tr.n_states = n_states;
        tr.rows = rows;
        tr.row_state.clear();
        tr.row_state.extend_from_slice(row_state);
        buf(&mut tr.states, n_states * self.obs_dim).copy_from_slice(&states[..n_states * self.obs_dim]);
        let s = buf(&mut tr.s, n_states * h);
        self.state_emb.forward_into(states, n_states, s);
        LEAKY.apply(s);
        let s_rows = buf(&mut tr.s_rows, m * h);
        gather_rows(s, h, (0..m).map(|i| row_state[i % rows]), s_rows);
        let tau_sm = buf(&mut tr.tau_sm, m);
        to_step_major(taus, rows, dims, tau_sm);
        self.eval(
            &tr.s_rows[..m * h],
            &tr.tau_sm[..m],
            m,
            &mut tr.cos_tau,
            &mut tr.t,
            &mut tr.u,
            &mut tr.hid,
            &mut tr.o,
        );
        let pred = buf(&mut tr.pred, rows * dims);
        for d in 0..dims {
            for r in 0..rows {
                pred[r * dims + d] = tr.o[(d * rows + r) * dims + d];
            }
        }
        self.train = tr;
        &self.train.pred[..rows * dims]
    }

    pub fn train_backward(&mut self, dpred: &[T]) {
        let (h, dims, nc) = (self.hidden, self.act_dim, self.n_cos);
        let mut tr = std::mem::take(&mut self.train);
        let (rows, n_states) = (tr.rows, tr.n_states);
        let m = dims * rows;
        let fch = self.fc.out_features;
        let d_o = buf(&mut tr.d_o, m * dims);
        d_o.fill(T::zero());
        for d in 0..dims {
            for r in 0..rows {
                d_o[(d * rows + r) * dims + d] = dpred[r * dims + d];
            }
        }
        Activation::Tanh.backward_in_place(&tr.o[..m * dims], d_o);
        let dhid = buf(&mut tr.dhid, m * fch);
        self.out.backward_from(&tr.hid[..m * fch], d_o, m, Some(dhid), false);
        LEAKY.backward_in_place(&tr.hid[..m * fch], dhid);
        let du = buf(&mut tr.du, m * h);
        self.fc.backward_from(&tr.u[..m * h], dhid, m, Some(du), false);
        let dt = buf(&mut tr.dt, m * h);
        let ds_rows = buf(&mut tr.ds_rows, m * h);
        for i in 0..m * h {
            dt[i] = du[i] * tr.s_rows[i];
            ds_rows[i] = du[i] * tr.t[i];
        }
        LEAKY.backward_in_place(&tr.t[..m * h], dt);
        self.tau_emb.backward_from(&tr.cos_tau[..m * nc], dt, m, None, false);
        let ds = buf(&mut tr.ds, n_states * h);
        ds.fill(T::zero());
        let row_state = &tr.row_state;
        scatter_add_rows(ds_rows, h, (0..m).map(|i| row_state[i % rows]), ds);
        LEAKY.backward_in_place(&tr.s[..n_states * h], ds);
        self.state_emb.backward_from(&tr.states[..n_states * self.obs_dim], ds, n_states, None, false);
        self.train = tr;
    }
}

impl<T: Scalar> Module<T> for IqnActor<T> {
    fn visit_params<'a>(&'a self, f: &mut dyn FnMut(&'a Param<T>)) {
        self.state_emb.visit_params(f);
        self.tau_emb.visit_params(f);
        self.fc.visit_params(f);
        self.out.visit_params(f);
    }
    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param<T>)) {
        self.state_emb.visit_params_mut(f);
        self.tau_emb.visit_params_mut(f);
        self.fc.visit_params_mut(f);
        self.out.visit_params_mut(f);
    }
}
