//! The AIQN actor (autoregressive: the paper's GAC actor): sampling and the teacher-forced
//! training pass, forward and backward.

use gac_nn::bf16::Operand;
use gac_nn::kernel::{
    bf16_operands, bf16_to_f32, matmul, matmul_bands, matmul_bias, matmul_tn_column_sums, MatMut, MatRef,
};
use gac_nn::par::{self, add_column_sums};
use gac_nn::param::{Module, Param};
use gac_nn::{Activation, CosineEmbedding, Gru, GruCache, Linear, Mlp, Mode, Projection, RowStore, Scalar};
use rand::Rng;

pub use crate::config::PrevActionEmbedding;

use super::rows::*;
use super::SampleScratch;

/// The hidden states that feed the head in a training pass, by step-major row `d * R + r`:
/// step 1's (one per state, each candidate reading its state's) then the GRU's later steps, read
/// where they are rather than copied into one buffer (a pass over 20 MB at paper sizes).
struct HiddenRows<'a, T> {
    first: &'a [T],
    row_state: &'a [usize],
    later: &'a [T],
    rows: usize,
    hidden: usize,
}

impl<'a, T: Scalar> HiddenRows<'a, T> {
    /// Step 1's states `h1` (`[n_states, H]`), the candidates' states, and the later steps of
    /// `gru_rest` (`rest` of them).
    fn new(h1: &'a [T], row_state: &'a [usize], gru_rest: &'a GruCache<T>, hidden: usize, rest: usize) -> Self {
        let rows = row_state.len();
        let later = if rest > 0 { &gru_rest.outputs()[..rest * rows * hidden] } else { &[][..] };
        Self { first: h1, row_state, later, rows, hidden }
    }

    #[inline]
    fn row(&self, i: usize) -> &'a [T] {
        let h = self.hidden;
        if i < self.rows {
            let s = self.row_state[i];
            &self.first[s * h..(s + 1) * h]
        } else {
            &self.later[(i - self.rows) * h..(i - self.rows + 1) * h]
        }
    }
}

/// What sampling computes from an actor's weights alone ([`super::Actor::sample_constants`]): valid for
/// that actor while its weights stay unchanged.
#[derive(Clone, Debug, Default)]
pub struct SampleConstants<T> {
    /// AIQN: the previous-action term of the first recurrent step (empty for IQN).
    c0: Vec<T>,
    /// The address of the actor's GRU input weight, to catch constants of another actor.
    owner: usize,
}

/// The autoregressive implicit quantile network (Ostrovski et al. 2018) of the paper's "Method"
/// section: the action's dimensions drawn one after another, each from an implicit quantile
/// network conditioned on the state and the dimensions before it.
#[derive(Clone, Debug)]
pub struct AiqnActor<T> {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: usize,
    pub n_cos: usize,
    pub state_emb: Linear<T>,
    pub tau_emb: Linear<T>,
    pub prev_emb: Linear<T>,
    pub gru: Gru<T>,
    pub head: Mlp<T>,
    /// Embed the previous coordinate `a` as cos(pi i (a + 1) / 2), which tells a from -a; the
    /// reference embeds cos(pi i a), which is even in `a` (see [`PrevActionEmbedding`]).
    pub prev_embedding: PrevActionEmbedding,
    cos: CosineEmbedding<T>,
    train: AiqnTrain<T>,
}

/// What a training forward keeps for its backward pass. Rows of per-sample tensors are
/// step-major: row `d * R + r` is dimension `d` of candidate `r`.
#[derive(Clone, Debug, Default)]
struct AiqnTrain<T> {
    n_states: usize,
    rows: usize,
    row_state: Vec<usize>,
    states: Vec<T>,
    s: Vec<T>,
    state_proj: Vec<T>,
    /// Cosine features of the first coordinate's previous action (0).
    ones: Vec<T>,
    p0: Vec<T>,
    c0: Vec<T>,
    gru_first: GruCache<T>,
    gru_rest: GruCache<T>,
    prev: Vec<T>,
    cos_prev: Vec<T>,
    /// The previous-action embedding's output, read by the GRU's input products, W_prev's
    /// gradient and, for its sign, its activation's backward: bf16 bits where those all run on
    /// AMX.
    p: RowStore<T>,
    tau_sm: Vec<T>,
    cos_tau: Vec<T>,
    t: Vec<T>,
    /// u = g * t, the head's input: bf16 bits where the head's products (its forward and its
    /// weight gradient), u's only readers, run on AMX.
    u: RowStore<T>,
    pred: Vec<T>,
    // backward scratch
    da: Vec<T>,
    dg: Vec<T>,
    /// d loss / d t: bf16 bits, with their column sums per [`BLOCK_SUM_ROWS`] rows (the head's
    /// bands are whole blocks), where the tau embedding's weight gradient, its one reader, runs on
    /// AMX. Its values' buffer is the tau embedding's band scratch in the forward.
    dt: RowStore<T>,
    /// Likewise d loss / d p, through the embedding's activation; the previous-action
    /// embedding's band scratch in the forward.
    dp: RowStore<T>,
    dh0: Vec<T>,
    dh1: Vec<T>,
    dstate_proj: Vec<T>,
    ds: Vec<T>,
    dgi0_sum: Vec<T>,
    dp0: Vec<T>,
}

impl<T: Scalar> AiqnActor<T> {
    pub fn new<R: Rng + ?Sized>(obs_dim: usize, act_dim: usize, hidden: usize, n_cos: usize, rng: &mut R) -> Self {
        assert!(obs_dim > 0 && act_dim > 0 && hidden > 0 && n_cos > 0, "AIQN actor: sizes must be positive");
        Self {
            obs_dim,
            act_dim,
            hidden,
            n_cos,
            state_emb: Linear::new("state_emb", obs_dim, hidden, rng),
            tau_emb: Linear::new("tau_emb", n_cos, hidden, rng),
            prev_emb: Linear::new("prev_emb", n_cos, hidden, rng),
            gru: Gru::new("gru", 2 * hidden, hidden, rng),
            head: Mlp::new("head", &[hidden, hidden, 1], LEAKY, Activation::Tanh, rng),
            prev_embedding: PrevActionEmbedding::Signed,
            cos: CosineEmbedding::new(n_cos),
            train: AiqnTrain::default(),
        }
    }

    /// The scalar the cosine embedding sees for a previous coordinate `a`.
    #[inline]
    fn prev_input(&self, a: T) -> T {
        match self.prev_embedding {
            PrevActionEmbedding::Signed => (a + T::one()) * T::of(0.5),
            PrevActionEmbedding::Reference => a,
        }
    }

    /// `W_ih[:, :H]`, the state's block of the GRU input weight, as a `[3H, H]` view.
    fn w_state(&self) -> MatRef<'_, T> {
        MatRef::row_major(&self.gru.weight_ih.value, 3 * self.hidden, 2 * self.hidden).cols_range(0, self.hidden)
    }

    /// `W_ih[:, H:]`, the previous action's block.
    fn w_prev(&self) -> MatRef<'_, T> {
        MatRef::row_major(&self.gru.weight_ih.value, 3 * self.hidden, 2 * self.hidden)
            .cols_range(self.hidden, self.hidden)
    }

    /// Per-state work shared by all of a state's samples: the state embedding `s` and its share
    /// of the GRU input projection plus `b_ih`.
    fn per_state(&self, states: &[T], n: usize, s: &mut Vec<T>, proj: &mut Vec<T>) {
        let (h, g) = (self.hidden, 3 * self.hidden);
        let s = buf(s, n * h);
        self.state_emb.forward_into(states, n, s);
        LEAKY.apply(s);
        let proj = buf(proj, n * g);
        matmul_bias(
            MatMut::row_major(proj, n, g),
            MatRef::row_major(s, n, h),
            self.w_state().t(),
            &self.gru.bias_ih.value,
        );
    }

    /// The previous-action term of step 0, which depends on the weights alone: the first
    /// coordinate's previous action is 0, so `c0 = W_prev p0` with `p0 = leaky(prev_emb(cos0))`.
    fn step0_term(&self, cos0: &mut Vec<T>, p0: &mut Vec<T>, c0: &mut Vec<T>) {
        let (h, g) = (self.hidden, 3 * self.hidden);
        let cos0 = buf(cos0, self.n_cos);
        self.cos.forward_into(&[self.prev_input(T::zero())], cos0);
        let p0 = buf(p0, h);
        self.prev_emb.forward_into(cos0, 1, p0);
        LEAKY.apply(p0);
        // c0 = W_prev p0 as a column: one dot product per contiguous row of W_ih (as the row
        // p0 W_prev^T the product walks W_ih down its columns, 800 values apart).
        let c0 = buf(c0, g);
        matmul(MatMut::row_major(c0, g, 1), self.w_prev(), MatRef::row_major(p0, h, 1), false);
    }

    /// What sampling computes from the weights alone, for many calls on these weights while they
    /// stay unchanged (the sampler makes it once per evaluation, not once per block: it reads
    /// the f32 W_ih, 1.9 MB, from memory).
    pub fn sample_constants(&self, out: &mut SampleConstants<T>) {
        let (mut cos0, mut p0) = (Vec::new(), Vec::new());
        self.step0_term(&mut cos0, &mut p0, &mut out.c0);
        out.owner = self.gru.weight_ih.value.as_ptr() as usize;
    }

    /// Samples `per_state` actions for each of `n_states` states (`[n_states, obs]`), with taus
    /// `[n_states * per_state, D]` (row `b * per_state + j`), into `out` (same shape).
    pub fn sample(
        &self,
        scratch: &mut SampleScratch<T>,
        states: &[T],
        n_states: usize,
        per_state: usize,
        taus: &[T],
        out: &mut [T],
    ) {
        self.prepare_states(scratch, states, n_states, None);
        self.sample_prepared(scratch, n_states, per_state, taus, out);
    }

    /// Two independent sets of samples at the same states (`taus` and `out` one pair per set,
    /// shaped as in [`AiqnActor::sample`]): the per-state work (the state's projection and the
    /// first recurrent step) is done once. The same bits as two calls of `sample`.
    #[allow(clippy::too_many_arguments)]
    pub fn sample_twice(
        &self,
        scratch: &mut SampleScratch<T>,
        states: &[T],
        n_states: usize,
        per_state: usize,
        (taus_a, out_a): (&[T], &mut [T]),
        (taus_b, out_b): (&[T], &mut [T]),
    ) {
        self.sample_twice_with(None, scratch, states, n_states, per_state, (taus_a, out_a), (taus_b, out_b))
    }

    /// [`AiqnActor::sample_twice`] with the weights' part made beforehand
    /// ([`AiqnActor::sample_constants`] of this actor, its weights unchanged since); the same bits.
    #[allow(clippy::too_many_arguments)]
    pub fn sample_twice_with(
        &self,
        constants: Option<&SampleConstants<T>>,
        scratch: &mut SampleScratch<T>,
        states: &[T],
        n_states: usize,
        per_state: usize,
        (taus_a, out_a): (&[T], &mut [T]),
        (taus_b, out_b): (&[T], &mut [T]),
    ) {
        self.prepare_states(scratch, states, n_states, constants);
        self.sample_prepared(scratch, n_states, per_state, taus_a, out_a);
        self.sample_prepared(scratch, n_states, per_state, taus_b, out_b);
    }

    /// The per-state part of sampling, into the scratch: the state's projection and h1, the
    /// output of the first recurrent step (its previous action is the constant 0).
    fn prepare_states(
        &self,
        sc: &mut SampleScratch<T>,
        states: &[T],
        n_states: usize,
        constants: Option<&SampleConstants<T>>,
    ) {
        let (h, g) = (self.hidden, 3 * self.hidden);
        self.per_state(states, n_states, &mut sc.s, &mut sc.state_proj);
        let c0 = match constants {
            Some(k) => {
                assert!(
                    k.owner == self.gru.weight_ih.value.as_ptr() as usize && k.c0.len() == g,
                    "AIQN sample: constants made by another actor"
                );
                &k.c0[..g]
            }
            None => {
                self.step0_term(&mut sc.cos0, &mut sc.p0, &mut sc.c0);
                &sc.c0[..g]
            }
        };
        let first = sc.gru_first.projection_mut(1, n_states, h);
        for (row, proj) in first.chunks_exact_mut(g).zip(sc.state_proj.chunks_exact(g)) {
            for ((x, &p), &c) in row.iter_mut().zip(proj).zip(c0) {
                *x = p + c;
            }
        }
        self.gru.forward_projected_with(&mut sc.gru_first, 1, n_states, None, Mode::Infer);
    }

    /// The samples from the states of the last [`AiqnActor::prepare_states`].
    fn sample_prepared(&self, sc: &mut SampleScratch<T>, n_states: usize, per_state: usize, taus: &[T], out: &mut [T]) {
        let (h, dims, nc) = (self.hidden, self.act_dim, self.n_cos);
        let rows = n_states * per_state;
        assert!(taus.len() >= rows * dims && out.len() >= rows * dims, "AIQN sample: buffers too small");
        // Every sample of a state starts from the state's h1: the first step's rows read it there
        // (and its recurrent product is one row per state) instead of a copy per sample.
        for d in 0..dims {
            let (hs, h_per) = if d == 0 { (sc.gru_first.outputs(), per_state) } else { (&sc.h[..rows * h], 1) };
            let tau_col = buf(&mut sc.tau_col, rows);
            for (t, r) in tau_col.iter_mut().zip(0..rows) {
                *t = taus[r * dims + d];
            }
            let cos = buf(&mut sc.cos, rows * nc);
            self.cos.forward_into(tau_col, cos);
            // u = h * t, from each band of the tau embedding t while it is in cache.
            let u = par::DisjointRows::new(buf(&mut sc.u, rows * h), h);
            self.tau_emb.forward_bands(cos, rows, &mut sc.t, &|range, t| {
                // SAFETY: every band or part comes with rows of its own.
                let u = unsafe { u.rows(range.clone()) };
                for ((r, u), t) in range.zip(u.chunks_exact_mut(h)).zip(t.chunks_exact(h)) {
                    let hr = &hs[r / h_per * h..(r / h_per + 1) * h];
                    for ((u, &hv), &tv) in u.iter_mut().zip(hr).zip(t) {
                        *u = hv * tv;
                    }
                }
            });
            let a = self.head.infer(&sc.u[..rows * h], rows, &mut sc.head);
            for (r, &v) in a.iter().enumerate() {
                out[r * dims + d] = v;
            }
            if d + 1 == dims {
                break;
            }
            // Feed the sampled coordinate back: its embedding and the state's projection.
            let prev = buf(&mut sc.tau_col, rows);
            for (p, r) in prev.iter_mut().zip(0..rows) {
                *p = self.prev_input(out[r * dims + d]);
            }
            let cos = buf(&mut sc.cos, rows * nc);
            self.cos.forward_into(prev, cos);
            let p = par::DisjointRows::new(buf(&mut sc.p, rows * h), h);
            self.prev_emb.forward_bands(cos, rows, &mut sc.t, &|range, band| {
                // SAFETY: as above.
                LEAKY.apply_into(band, unsafe { p.rows(range) })
            });
            // gi = state's projection (per state, not gathered into the rows) + p W_prev^T; on
            // the first step (h per state) the product runs band by band into the gates.
            let gi = Projection::Product(MatRef::row_major(&sc.p[..rows * h], rows, h).into(), self.w_prev().t());
            let h_next = buf(&mut sc.h_next, rows * h);
            let hs = if d == 0 { &sc.gru_first.outputs()[..n_states * h] } else { &sc.h[..rows * h] };
            self.gru.step_shared_infer(gi, &sc.state_proj, per_state, rows, hs, d == 0, &mut sc.step, h_next);
            std::mem::swap(&mut sc.h, &mut sc.h_next);
        }
    }

    /// Teacher-forced training forward: for candidate `r` (state `row_state[r]`), predicts each
    /// coordinate `d` from tau `[r, d]` and the target's previous coordinates. `states` is
    /// `[n_states, obs]`, `targets` and `taus` `[R, D]`. Returns predictions `[R, D]`.
    pub fn train_forward(
        &mut self,
        states: &[T],
        n_states: usize,
        row_state: &[usize],
        targets: &[T],
        taus: &[T],
    ) -> &[T] {
        let mut tr = std::mem::take(&mut self.train);
        self.train_forward_into(&mut tr, states, n_states, row_state, targets, taus);
        self.train = tr;
        &self.train.pred[..self.train.rows * self.act_dim]
    }

    fn train_forward_into(
        &mut self,
        tr: &mut AiqnTrain<T>,
        states: &[T],
        n_states: usize,
        row_state: &[usize],
        targets: &[T],
        taus: &[T],
    ) {
        let (h, g, dims, nc) = (self.hidden, 3 * self.hidden, self.act_dim, self.n_cos);
        let rows = row_state.len();
        assert!(targets.len() >= rows * dims && taus.len() >= rows * dims, "AIQN train: buffers too small");
        assert!(row_state.iter().all(|&s| s < n_states), "AIQN train: row_state out of range");
        tr.n_states = n_states;
        tr.rows = rows;
        tr.row_state.clear();
        tr.row_state.extend_from_slice(row_state);
        buf(&mut tr.states, n_states * self.obs_dim).copy_from_slice(&states[..n_states * self.obs_dim]);
        self.per_state(states, n_states, &mut tr.s, &mut tr.state_proj);
        self.step0_term(&mut tr.ones, &mut tr.p0, &mut tr.c0);
        // Step 0 once per state.
        let first = tr.gru_first.projection_mut(1, n_states, h);
        for (row, proj) in first.chunks_exact_mut(g).zip(tr.state_proj.chunks_exact(g)) {
            for ((x, &p), &c) in row.iter_mut().zip(proj).zip(&tr.c0[..g]) {
                *x = p + c;
            }
        }
        self.gru.forward_projected_with(&mut tr.gru_first, 1, n_states, None, Mode::Train);
        // Steps 1..D on every candidate, teacher-forced on the target's previous coordinate.
        let rest = dims - 1;
        if rest > 0 {
            let prev = buf(&mut tr.prev, rest * rows);
            for d in 1..dims {
                for r in 0..rows {
                    prev[(d - 1) * rows + r] = self.prev_input(targets[r * dims + d - 1]);
                }
            }
            let cos_prev = buf(&mut tr.cos_prev, rest * rows * nc);
            self.cos.forward_into(prev, cos_prev);
            let (n, later) = (rest * rows, (rest - 1) * rows);
            // p in bf16 where every product that reads it runs on AMX.
            let mut readers = vec![(rows, g, h), (g, h, n)];
            if later > 0 {
                readers.push((later, g, h));
            }
            tr.p.prepare(n, h, &readers);
            let p = tr.p.writer();
            // (`tr.dp`'s buffer, the backward's of the same shape, is the fallback's scratch.)
            self.prev_emb.forward_bands(cos_prev, n, tr.dp.scratch_buffer(), &|range, band| {
                let start = range.start;
                // SAFETY: every band or part comes with rows of its own.
                unsafe { p.write(range, |i, row| LEAKY.apply_into(&band[(i - start) * h..][..h], row)) }
            });
            // gi = p W_prev^T here; the state's projection is added in the gates. The first of
            // these steps (h per state) takes its product band by band into the gates.
            let gi = tr.gru_rest.projection_mut(rest, rows, h);
            if later > 0 {
                matmul(MatMut::row_major(&mut gi[rows * g..], later, g), tr.p.mat(rows..n), self.w_prev().t(), false);
            }
            let first = Projection::Product(tr.p.mat(0..rows), self.w_prev().t());
            self.gru.forward_projected_shared_with(
                &mut tr.gru_rest,
                rest,
                rows,
                Some(tr.gru_first.outputs()),
                Mode::Train,
                &tr.state_proj,
                row_state,
                Some(first),
            );
        }
        // Hidden state of every (dimension, candidate), its tau embedding, and the head.
        let tau_sm = buf(&mut tr.tau_sm, dims * rows);
        to_step_major(taus, rows, dims, tau_sm);
        let cos_tau = buf(&mut tr.cos_tau, dims * rows * nc);
        self.cos.forward_into(tau_sm, cos_tau);
        // The tau embedding t (kept for the backward) and u = g * t, from each band of t while
        // it is in cache; u in bf16 where only bf16 products read it.
        let m = dims * rows;
        tr.u.prepare(m, h, &self.head.input_readers(m));
        let t = par::DisjointRows::new(buf(&mut tr.t, m * h), h);
        let u = tr.u.writer();
        let hidden = HiddenRows::new(tr.gru_first.outputs(), &tr.row_state, &tr.gru_rest, h, rest);
        // (`tr.dt`'s buffer, the backward's of the same shape, is the fallback's scratch.)
        self.tau_emb.forward_bands(cos_tau, m, tr.dt.scratch_buffer(), &|range, band| {
            // SAFETY: every band or part comes with rows of its own.
            let t = unsafe { t.rows(range.clone()) };
            t.copy_from_slice(band);
            let start = range.start;
            // SAFETY: as above.
            unsafe {
                u.write(range, |i, u| {
                    for ((u, &gv), &tv) in u.iter_mut().zip(hidden.row(i)).zip(&t[(i - start) * h..][..h]) {
                        *u = gv * tv;
                    }
                })
            }
        });
        // The head caches its own activations (it is the one sub-network run in Train mode);
        // its input u stays here, in `tr.u`, for the backward.
        let a = self.head.forward_train_borrowed(tr.u.operand(), m);
        let pred = buf(&mut tr.pred, rows * dims);
        from_step_major(a, rows, dims, pred);
    }

    /// Backward of the last [`AiqnActor::train_forward`] for `d loss / d prediction` (`[R, D]`):
    /// accumulates every parameter's gradient.
    pub fn train_backward(&mut self, dpred: &[T]) {
        let mut tr = std::mem::take(&mut self.train);
        self.train_backward_from(&mut tr, dpred);
        self.train = tr;
    }

    /// The backward of [`AiqnActor::train_forward_into`], stage by stage in the reverse order of
    /// the forward: the head and the tau embedding, the recurrent steps 1..D with the
    /// previous-action embedding, the per-state first step, the state embedding.
    fn train_backward_from(&mut self, tr: &mut AiqnTrain<T>, dpred: &[T]) {
        assert!(dpred.len() >= tr.rows * self.act_dim, "AIQN backward: dpred too small");
        self.backward_head(tr, dpred);
        self.backward_later_steps(tr);
        self.backward_first_step(tr);
        self.backward_state(tr);
    }

    /// The head's backward and, from each band of d loss / d u (u = g * t), dg and the tau
    /// embedding's gradient dt (bf16 with its block sums when the embedding's weight gradient,
    /// its one reader, runs in bf16); then the tau embedding's own gradients.
    fn backward_head(&mut self, tr: &mut AiqnTrain<T>, dpred: &[T]) {
        let (h, dims, nc) = (self.hidden, self.act_dim, self.n_cos);
        let rows = tr.rows;
        let m = dims * rows;
        // Head.
        let da = buf(&mut tr.da, m);
        to_step_major(dpred, rows, dims, da);
        // u = g * t: d loss / d u comes from the head band by band, each band turned into dg
        // and dt while it is in cache (du itself is never stored).
        // dt in bf16 when the tau embedding's weight gradient, its one reader, runs on AMX.
        tr.dt.prepare_summed(m, h, &self.tau_emb.weight_grad_readers(m), BLOCK_SUM_ROWS);
        let dg = par::DisjointRows::new(buf(&mut tr.dg, m * h), h);
        let dt = tr.dt.writer();
        let t = &tr.t[..m * h];
        let hidden = HiddenRows::new(tr.gru_first.outputs(), &tr.row_state, &tr.gru_rest, h, dims - 1);
        let du_bands = |range: std::ops::Range<usize>, du: &[T]| {
            // SAFETY: every band or part comes with rows of its own.
            let dg = unsafe { dg.rows(range.clone()) };
            let start = range.start;
            // SAFETY: as above; the head's bands are whole blocks of the sums' rows.
            unsafe {
                dt.write(range, |i, dt| {
                    let (dg, du) = (&mut dg[(i - start) * h..][..h], &du[(i - start) * h..][..h]);
                    for (((dg, dt), &du), (&t, &gv)) in
                        dg.iter_mut().zip(dt.iter_mut()).zip(du).zip(t[i * h..(i + 1) * h].iter().zip(hidden.row(i)))
                    {
                        *dg = du * t;
                        *dt = du * gv;
                    }
                })
            }
        };
        self.head.backward_with_input_bands(tr.u.operand(), da, &du_bands);
        match tr.dt.operand() {
            dt @ Operand::Bf16 { .. } => self.tau_emb.backward_weights(&tr.cos_tau[..m * nc], dt, m),
            Operand::Values(dt) => self.tau_emb.backward_from(&tr.cos_tau[..m * nc], dt, m, None, false),
        }
    }

    /// Steps 1..D: the GRU's backward over the later steps (their gradients summed per state into
    /// dh1 and the shared projection's), then the previous-action embedding's share.
    fn backward_later_steps(&mut self, tr: &mut AiqnTrain<T>) {
        let (h, g, dims) = (self.hidden, 3 * self.hidden, self.act_dim);
        let (rows, n_states) = (tr.rows, tr.n_states);
        let m = dims * rows;
        let dg = &tr.dg[..m * h];
        // dh1, the gradient of each state's h1: from step 1's rows here, the later steps' below.
        let rest = dims - 1;
        let dh1 = buf(&mut tr.dh1, n_states * h);
        dh1.fill(T::zero());
        scatter_add_rows_par(&dg[..rows * h], h, &tr.row_state, dh1);
        let dstate_proj = buf(&mut tr.dstate_proj, n_states * g);
        dstate_proj.fill(T::zero());
        if rest > 0 {
            // The later steps start from each state's h1: the GRU sums their gradients per state.
            let dh0 = buf(&mut tr.dh0, n_states * h);
            self.gru.backward_projected_with(&mut tr.gru_rest, &dg[rows * h..m * h], Some(dh0));
            let groups = tr.gru_rest.groups();
            add_into(&mut dh1[..groups * h], &dh0[..groups * h]);
            add_into(&mut dstate_proj[..groups * g], tr.gru_rest.shared_grad());
            self.backward_prev_action(tr);
        }
    }

    /// The previous-action block of W_ih, b_ih's share of steps 1..D, and the previous-action
    /// embedding, from the GRU's d loss / d gi of the later steps (values or bf16 bits) and the
    /// embedding's output p (likewise).
    fn backward_prev_action(&mut self, tr: &mut AiqnTrain<T>) {
        let (h, g, nc) = (self.hidden, 3 * self.hidden, self.n_cos);
        let rest = self.act_dim - 1;
        let rows = tr.rows;
        // Previous-action block of W_ih, b_ih, and the previous-action embedding.
        let w_prev_grad = MatMut::strided(&mut self.gru.weight_ih.grad[h..], g, h, 2 * h, 1);
        let n = rest * rows;
        let dgi_in_bf16 = matches!(tr.gru_rest.projection_grad(), Operand::Bf16 { .. });
        // dp in bf16 (with its column sums per block) where dgi is and the embedding's weight
        // gradient, dp's one reader, runs on AMX.
        let dp16_on = dgi_in_bf16 && bf16_operands::<T>(&self.prev_emb.weight_grad_readers(n));
        tr.dp.prepare_as(n, h, dp16_on, BLOCK_SUM_ROWS);
        let w_prev = MatRef::row_major(&self.gru.weight_ih.value, g, 2 * h).cols_range(h, h);
        let cos_prev = &tr.cos_prev[..n * nc];
        if let Operand::Bf16 { bits: dgi, .. } = tr.gru_rest.projection_grad() {
            // dgi in bf16 (only bf16 products read it); its column sums, b_ih's share, are
            // those of the shared projection's gradient, summed per state from f32 rows.
            let dgi = MatRef::row_major(dgi, n, g);
            matmul(w_prev_grad, dgi.t(), tr.p.mat(0..n), true);
            add_column_sums(&mut self.gru.bias_ih.grad, tr.gru_rest.shared_grad());
            if dp16_on {
                // dp band by band, through the activation's backward: p's values, or for its
                // sign (all that LeakyReLU's backward reads) its bits.
                let p = tr.p.operand();
                let (dp, scratch) = tr.dp.writer_and_spare();
                matmul_bands(scratch, dgi, w_prev, None, 4 * h, &|range, band| {
                    let start = range.start;
                    // SAFETY: every band comes with rows of its own, and whole blocks of them.
                    unsafe {
                        dp.write(range, |i, row| {
                            let band = &band[(i - start) * h..][..h];
                            match p {
                                Operand::Values(p) => {
                                    for ((d, &y), &g) in row.iter_mut().zip(&p[i * h..][..h]).zip(band) {
                                        *d = LEAKY.grad_of(y, g);
                                    }
                                }
                                Operand::Bf16 { bits, .. } => {
                                    for ((d, &y), &g) in row.iter_mut().zip(&bits[i * h..][..h]).zip(band) {
                                        *d = LEAKY.grad_of(T::of(bf16_to_f32(y) as f64), g);
                                    }
                                }
                            }
                        })
                    }
                });
                self.prev_emb.backward_weights(cos_prev, tr.dp.operand(), n);
            } else {
                let dp = tr.dp.values_mut();
                matmul(MatMut::row_major(dp, n, h), dgi, w_prev, false);
                LEAKY.backward_in_place(tr.p.widened(), dp);
                self.prev_emb.backward_from(cos_prev, dp, n, None, false);
            }
        } else {
            let dgi = tr.gru_rest.projection_grad().values();
            let dgi = &dgi[..];
            let p = tr.p.widened();
            matmul_tn_column_sums(w_prev_grad, dgi, n, MatRef::row_major(p, n, h), true, &mut self.gru.bias_ih.grad);
            let dp = tr.dp.values_mut();
            matmul(MatMut::row_major(dp, n, h), MatRef::row_major(dgi, n, g), w_prev, false);
            LEAKY.backward_in_place(p, dp);
            self.prev_emb.backward_from(cos_prev, dp, n, None, false);
        }
    }

    /// The per-state first step: the GRU's backward from dh1, step 0's constant previous-action
    /// term and b_ih's share of it.
    fn backward_first_step(&mut self, tr: &mut AiqnTrain<T>) {
        let (h, g, nc) = (self.hidden, 3 * self.hidden, self.n_cos);
        let n_states = tr.n_states;
        let dh1 = &tr.dh1[..n_states * h];
        let dstate_proj = &mut tr.dstate_proj[..n_states * g];
        self.gru.backward_projected_with(&mut tr.gru_first, dh1, None);
        let dgi0 = tr.gru_first.projection_grad().values();
        for (acc, row) in dstate_proj.chunks_exact_mut(g).zip(dgi0.chunks_exact(g)) {
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += v;
            }
        }
        // Step 0's constant previous-action term c0 = p0 W_prev^T: its gradient is the sum of dgi0.
        let dgi0_sum = buf(&mut tr.dgi0_sum, g);
        dgi0_sum.fill(T::zero());
        add_column_sums(dgi0_sum, &dgi0);
        // b_ih's share of step 0 is the same sum.
        self.gru.bias_ih.grad.iter_mut().zip(dgi0_sum.iter()).for_each(|(b, &s)| *b += s);
        {
            let w_prev_grad = MatMut::strided(&mut self.gru.weight_ih.grad[h..], g, h, 2 * h, 1);
            matmul(w_prev_grad, MatRef::row_major(dgi0_sum, 1, g).t(), MatRef::row_major(&tr.p0[..h], 1, h), true);
        }
        let dp0 = buf(&mut tr.dp0, h);
        let w_prev = MatRef::row_major(&self.gru.weight_ih.value, g, 2 * h).cols_range(h, h);
        matmul(MatMut::row_major(dp0, 1, h), MatRef::row_major(dgi0_sum, 1, g), w_prev, false);
        LEAKY.backward_in_place(&tr.p0[..h], dp0);
        self.prev_emb.backward_from(&tr.ones[..nc], dp0, 1, None, false);
    }

    /// The state's block of W_ih (b_ih is already counted) and the state embedding.
    fn backward_state(&mut self, tr: &mut AiqnTrain<T>) {
        let (h, g) = (self.hidden, 3 * self.hidden);
        let n_states = tr.n_states;
        let dstate_proj = &tr.dstate_proj[..n_states * g];
        {
            let w_state_grad = MatMut::strided(&mut self.gru.weight_ih.grad, g, h, 2 * h, 1);
            matmul(
                w_state_grad,
                MatRef::row_major(dstate_proj, n_states, g).t(),
                MatRef::row_major(&tr.s[..n_states * h], n_states, h),
                true,
            );
        }
        let ds = buf(&mut tr.ds, n_states * h);
        let w_state = MatRef::row_major(&self.gru.weight_ih.value, g, 2 * h).cols_range(0, h);
        matmul(MatMut::row_major(ds, n_states, h), MatRef::row_major(dstate_proj, n_states, g), w_state, false);
        LEAKY.backward_in_place(&tr.s[..n_states * h], ds);
        self.state_emb.backward_from(&tr.states[..n_states * self.obs_dim], ds, n_states, None, false);
    }
}

impl<T: Scalar> Module<T> for AiqnActor<T> {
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
