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

use crate::bf16::Operand;
use crate::kernel::{matmul, matmul_bands, matmul_bias, matmul_tn_column_sums, MatMut, MatRef};
use crate::mat::MatOperand;
use crate::par;
use crate::param::{prefixed, Module, Param};
use crate::scalar::Scalar;
use crate::stored::RowStore;
use crate::{ensure_len, Mode};

/// `nn.GRU(input_size, hidden_size)` with one layer; sequences are laid out `[steps, rows, features]`.
///
/// The parameters live here; what a forward pass keeps for its backward pass lives in a
/// [`GruCache`]. The plain API uses the GRU's own cache; callers that run the same weights over
/// two sequences in one training step (the actor runs its first step once per state and the rest
/// once per sample) keep a cache per run and use the `*_with` methods.
#[derive(Clone, Debug)]
pub struct Gru<T> {
    pub input_size: usize,
    pub hidden: usize,
    pub weight_ih: Param<T>,
    pub weight_hh: Param<T>,
    pub bias_ih: Param<T>,
    pub bias_hh: Param<T>,
    cache: GruCache<T>,
}

/// The forward caches and backward scratch of one GRU run. Buffers only grow.
#[derive(Clone, Debug, Default)]
pub struct GruCache<T> {
    input: Vec<T>,
    gi: Vec<T>,
    /// Hidden states `[steps + 1, rows, H]`, the first block being h0 (unused when h0 is per group).
    h: Vec<T>,
    r: Vec<T>,
    z: Vec<T>,
    n: Vec<T>,
    ghn: Vec<T>,
    gh: Vec<T>,
    /// The gates' d loss / d pre-activation of the input and hidden projections, `[steps, rows,
    /// 3H]`. A grouped backward whose products all run on AMX ([`crate::kernel::bf16_operands`])
    /// stores them as bf16 bits (the products read nothing else of them: half the memory
    /// traffic), and takes b_hh's gradient from per-group sums of the f32 dgh rows (`dgh_sums`,
    /// every step but a grouped h0's, whose rows go to `dgh0_groups`).
    dgi: RowStore<T>,
    dgh: RowStore<T>,
    dh: Vec<T>,
    /// With bf16 storage: the f32 dgh rows summed per group, b_hh's gradient (see above).
    dgh_sums: Vec<T>,
    /// A grouped run ([`Gru::forward_projected_shared_with`]): each row's group, how many groups
    /// (one more than the largest), the initial states per group (when given), and the
    /// backward's sums per group: of the first step's dgh, of its direct dh, and of dgi over all
    /// steps (the gradient of the shared projection).
    row_state: Vec<usize>,
    groups: usize,
    grouped: bool,
    h0_groups: Vec<T>,
    dgh0_groups: Vec<T>,
    dh0_groups: Vec<T>,
    dshared: Vec<T>,
    steps: usize,
    rows: usize,
    hidden: usize,
    h0_zero: bool,
    cached: bool,
    input_cached: bool,
}

impl<T: Scalar> GruCache<T> {
    pub fn new() -> Self {
        Self { h0_zero: true, ..Default::default() }
    }

    /// The buffer for input projections `[steps, rows, 3H]` (bias `b_ih` included), to fill
    /// before [`Gru::forward_projected_with`].
    pub fn projection_mut(&mut self, steps: usize, rows: usize, hidden: usize) -> &mut [T] {
        let len = steps * rows * 3 * hidden;
        ensure_len(&mut self.gi, len);
        &mut self.gi[..len]
    }

    /// Hidden states h_1..h_steps of the last forward, `[steps, rows, H]`.
    pub fn outputs(&self) -> &[T] {
        let bh = self.rows * self.hidden;
        &self.h[bh..bh * (self.steps + 1)]
    }

    /// `d loss / d gi` of the last backward pass, `[steps, rows, 3H]`: values, or bf16 bits where
    /// that backward stored it so (a grouped run whose products run in bf16; the sum of its rows
    /// is then that of [`GruCache::shared_grad`]'s, and the operand carries no sums of its own).
    pub fn projection_grad(&self) -> Operand<'_, T> {
        self.dgi.operand()
    }

    /// [`GruCache::projection_grad`] of a run that stores it as values (every ungrouped one).
    fn projection_grad_values(&self) -> &[T] {
        self.dgi.values()
    }

    /// `dh += dgh_t W_hh` for step `t` of the backward, from dgh's bf16 bits where it stored them.
    fn add_dgh_w_hh(&mut self, t: usize, w_hh: MatRef<'_, T>) {
        let (rows, hd) = (self.rows, self.hidden);
        let dh = MatMut::row_major(&mut self.dh[..rows * hd], rows, hd);
        matmul(dh, self.dgh.mat(t * rows..(t + 1) * rows), w_hh, true);
    }

    /// The number of groups of the last grouped run: one more than its largest row group.
    pub fn groups(&self) -> usize {
        self.groups
    }

    /// After the backward pass of a grouped run: `d loss / d shared`, `[groups, 3H]`, i.e. for
    /// each group the sum of [`GruCache::projection_grad`]'s rows of that group over all steps.
    pub fn shared_grad(&self) -> &[T] {
        assert!(self.grouped, "GRU: shared_grad after a run without groups");
        &self.dshared[..self.groups * 3 * self.hidden]
    }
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
            cache: GruCache::new(),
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
        matmul_bias(
            MatMut::row_major(&mut gi[..n_rows * g], n_rows, g),
            MatRef::row_major(&x[..n_rows * i], n_rows, i),
            MatRef::row_major(&self.weight_ih.value, g, i).t(),
            &self.bias_ih.value,
        );
    }

    /// Runs the GRU over `steps` steps of `rows` sequences; `x` is `[steps, rows, input]`, `h0`
    /// is `[rows, H]` or `None` for zeros. Returns the hidden states h_1..h_steps, `[steps, rows, H]`.
    pub fn forward(&mut self, x: &[T], steps: usize, rows: usize, h0: Option<&[T]>, mode: Mode) -> &[T] {
        let mut cache = std::mem::take(&mut self.cache);
        let len = steps * rows;
        let gi = cache.projection_mut(steps, rows, self.hidden);
        self.input_projection_into(x, len, gi);
        self.forward_projected_with(&mut cache, steps, rows, h0, mode);
        cache.input_cached = mode == Mode::Train;
        if cache.input_cached {
            ensure_len(&mut cache.input, len * self.input_size);
            cache.input[..len * self.input_size].copy_from_slice(&x[..len * self.input_size]);
        }
        self.cache = cache;
        self.cache.outputs()
    }

    /// The GRU's own projection buffer (see [`GruCache::projection_mut`]), for
    /// [`Gru::forward_projected`].
    pub fn projection_mut(&mut self, steps: usize, rows: usize) -> &mut [T] {
        self.cache.projection_mut(steps, rows, self.hidden)
    }

    /// Runs the recurrence on the projections already in [`Gru::projection_mut`].
    pub fn forward_projected(&mut self, steps: usize, rows: usize, h0: Option<&[T]>, mode: Mode) -> &[T] {
        let mut cache = std::mem::take(&mut self.cache);
        self.forward_projected_with(&mut cache, steps, rows, h0, mode);
        self.cache = cache;
        self.cache.outputs()
    }

    /// Hidden states h_1..h_steps of the last forward on the GRU's own cache, `[steps, rows, H]`.
    pub fn outputs(&self) -> &[T] {
        self.cache.outputs()
    }

    /// The recurrence on the projections in `cache` (filled through
    /// [`GruCache::projection_mut`]); the weights are only read, so several threads may run it
    /// on their own caches at once.
    pub fn forward_projected_with(
        &self,
        cache: &mut GruCache<T>,
        steps: usize,
        rows: usize,
        h0: Option<&[T]>,
        mode: Mode,
    ) {
        cache.grouped = false;
        self.forward_projected_impl(cache, steps, rows, h0, mode, None, None)
    }

    /// [`Gru::forward_projected_with`] where row `b` belongs to group `row_state[b]`: its input
    /// projection at every step is the cache's plus `shared[row_state[b]]` (`shared`
    /// `[groups, 3H]`) and its initial state is `h0[row_state[b]]` (`h0` `[groups, H]`, or zeros):
    /// the state's share of the autoregressive actor's projection, added in the gates instead
    /// of gathered into every row and step, and the state's first hidden state, whose recurrent
    /// product `h0 W_hh^T` is then one row per group instead of one per row. The backward pass
    /// gives `d loss / d h0` per group and, in [`GruCache::shared_grad`], `d loss / d shared`;
    /// its sums per group are thread-count independent when `row_state` is sorted (rows come
    /// group by group) and run on one thread otherwise. With `first = Some((x, w))` the first
    /// step's own projection is the product `x w` (`[rows, 3H]`) instead of the cache's step 0,
    /// which then need not be filled; with h0 per group it runs band by band into the gates and
    /// is never stored.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_projected_shared_with(
        &self,
        cache: &mut GruCache<T>,
        steps: usize,
        rows: usize,
        h0: Option<&[T]>,
        mode: Mode,
        shared: &[T],
        row_state: &[usize],
        first: Option<Projection<'_, T>>,
    ) {
        let g = 3 * self.hidden;
        if let Some(p) = first {
            assert!(p.shape() == Some((rows, g)), "GRU: the first step's product is not {rows}x{g}");
        }
        assert!(row_state.len() >= rows, "GRU: {} row groups for {rows} rows", row_state.len());
        let groups = row_state[..rows].iter().max().map_or(0, |&s| s + 1);
        assert!(groups * g <= shared.len(), "GRU: a row's group lies past the shared projections");
        if let Some(h0) = h0 {
            assert!(h0.len() >= groups * self.hidden, "GRU: h0 holds {} values, need {groups} groups", h0.len());
        }
        cache.grouped = true;
        cache.groups = groups;
        cache.row_state.clear();
        cache.row_state.extend_from_slice(&row_state[..rows]);
        self.forward_projected_impl(cache, steps, rows, h0, mode, Some((shared, Group::Of(&row_state[..rows]))), first)
    }

    fn forward_projected_impl(
        &self,
        cache: &mut GruCache<T>,
        steps: usize,
        rows: usize,
        h0: Option<&[T]>,
        mode: Mode,
        shared: Option<(&[T], Group<'_>)>,
        first: Option<Projection<'_, T>>,
    ) {
        let hd = self.hidden;
        let (bh, g) = (rows * hd, 3 * hd);
        let c = cache;
        assert!(c.gi.len() >= steps * rows * g, "GRU: projections for {steps}x{rows} rows missing");
        c.steps = steps;
        c.rows = rows;
        c.hidden = hd;
        c.cached = mode == Mode::Train;
        c.input_cached = false;
        c.h0_zero = h0.is_none();
        ensure_len(&mut c.h, (steps + 1) * bh);
        // In inference only one step of gate values is kept; training keeps all of them.
        let gate_len = if c.cached { steps * bh } else { bh };
        for buf in [&mut c.r, &mut c.z, &mut c.n, &mut c.ghn] {
            ensure_len(buf, gate_len);
        }
        // A grouped run keeps h0 per group (block 0 of c.h is then unused).
        let h0_groups = c.grouped && h0.is_some();
        match h0 {
            Some(h0) if h0_groups => {
                ensure_len(&mut c.h0_groups, c.groups * hd);
                c.h0_groups[..c.groups * hd].copy_from_slice(&h0[..c.groups * hd]);
            }
            Some(h0) => {
                assert!(h0.len() >= bh, "GRU: h0 holds {} values, need {rows}x{hd}", h0.len());
                c.h[..bh].copy_from_slice(&h0[..bh]);
            }
            None => c.h[..bh].fill(T::zero()),
        }
        // The first step's own projection as a product: band by band into the gates when h0 is
        // per group (never stored), else stored as step 0 of the projections.
        let first = first.filter(|_| steps > 0);
        if let (Some(p), false) = (first, h0_groups) {
            p.product_rows(0, rows, &mut c.gi[..rows * g]);
        }
        let keep = c.cached;
        for t in 0..steps {
            let (h_prev, h_next) = c.h.split_at_mut((t + 1) * bh);
            let h_prev = &h_prev[t * bh..];
            let gate_off = if keep { t * bh } else { 0 };
            let gi_t = &c.gi[t * rows * g..(t + 1) * rows * g];
            let gates_len = if keep { bh } else { 0 };
            let [r, z, n, ghn] = [&mut c.r, &mut c.z, &mut c.n, &mut c.ghn]
                .map(|buf| par::DisjointRows::new(&mut buf[gate_off..gate_off + gates_len], hd));
            let hn = par::DisjointRows::new(&mut h_next[..bh], hd);
            let gates = |range: std::ops::Range<usize>, gi: (&[T], usize), prev: Prev<'_, T>| {
                // SAFETY: every band or part is called with rows of its own.
                let out = [&r, &z, &n, &ghn].map(|d| if keep { unsafe { d.rows(range.clone()) } } else { &mut [][..] });
                // SAFETY: as above.
                let hn = unsafe { hn.rows(range.clone()) };
                gate_rows(hd, range, gi, shared, prev, out, hn, keep)
            };
            if t == 0 && h0_groups {
                // gh = h0 W_hh^T + b_hh once per group; each row's gates read its group's.
                let gq = c.groups;
                ensure_len(&mut c.gh, gq * g);
                matmul_bias(
                    MatMut::row_major(&mut c.gh[..gq * g], gq, g),
                    MatRef::row_major(&c.h0_groups[..gq * hd], gq, hd),
                    MatRef::row_major(&self.weight_hh.value, g, hd).t(),
                    &self.bias_hh.value,
                );
                let (gh, h) = (&c.gh[..gq * g], &c.h0_groups[..gq * hd]);
                let prev = Prev::Groups { gh, h, group: Group::Of(&c.row_state[..rows]) };
                match first {
                    // (The backward's dgi buffer is the fallback's scratch.)
                    Some(p) => p.product_bands(c.dgi.scratch_buffer(), 12 * hd, &|range, gi| {
                        let row0 = range.start;
                        gates(range, (gi, row0), prev)
                    }),
                    None => {
                        let parts = par::parts(rows, 12 * hd);
                        par::run((0..parts).map(|i| par::part_rows(rows, parts, i)), |range| {
                            gates(range, (gi_t, 0), prev)
                        });
                    }
                }
            } else if t == 0 && c.h0_zero {
                // h = 0: the product is skipped, gh is the bias.
                ensure_len(&mut c.gh, rows * g);
                for row in c.gh[..rows * g].chunks_exact_mut(g) {
                    row.copy_from_slice(&self.bias_hh.value);
                }
                let gh = &c.gh[..rows * g];
                let parts = par::parts(rows, 12 * hd);
                par::run((0..parts).map(|i| par::part_rows(rows, parts, i)), |range| {
                    let ghr = &gh[range.start * g..range.end * g];
                    gates(range, (gi_t, 0), Prev::Rows { gh: ghr, h: h_prev })
                });
            } else {
                // gh = h W_hh^T + b_hh, band by band into the gates: gh is not stored whole.
                matmul_bands(
                    &mut c.gh,
                    MatRef::row_major(h_prev, rows, hd),
                    MatRef::row_major(&self.weight_hh.value, g, hd).t(),
                    Some(&self.bias_hh.value),
                    12 * hd,
                    &|range, gh| gates(range, (gi_t, 0), Prev::Rows { gh, h: h_prev }),
                );
            }
        }
    }

    /// One inference step of `rows` sequences whose input projection has a part shared by
    /// groups of `per` consecutive rows: `gi[b] = gi_own[b] + gi_shared[b / per]` (`gi_own`
    /// `[rows, 3H]`, see [`Projection`]; `gi_shared` `[rows / per, 3H]`; `b_ih` already in one of
    /// them). Writes h' (`[rows, H]`) into `h_next` from `h_prev`, which holds one row per
    /// sequence (`[rows, H]`) or, with `h_prev_grouped`, one per group (`[rows / per, H]`: the
    /// groups' sequences start from the same state, so `h W_hh^T` is one row per group, and a
    /// [`Projection::Product`] then runs band by band into the gates); nothing is cached. The
    /// autoregressive sampler's steps: the shared part is the state's projection, which a
    /// gather into every row would write and read once more (BENCHMARKS.md, tuning constants:
    /// `step_shared_infer`).
    #[allow(clippy::too_many_arguments)]
    pub fn step_shared_infer(
        &self,
        gi_own: Projection<'_, T>,
        gi_shared: &[T],
        per: usize,
        rows: usize,
        h_prev: &[T],
        h_prev_grouped: bool,
        scratch: &mut StepScratch<T>,
        h_next: &mut [T],
    ) {
        let hd = self.hidden;
        let (bh, g) = (rows * hd, 3 * hd);
        assert!(per > 0 && rows.is_multiple_of(per), "GRU shared step: {rows} rows in groups of {per}");
        let gq = rows / per;
        let own_rows = match gi_own {
            Projection::Rows(gi) => gi.len() >= rows * g,
            _ => gi_own.shape() == Some((rows, g)),
        };
        assert!(own_rows && gi_shared.len() >= gq * g, "GRU shared step: projections for {rows} rows missing");
        let h_len = if h_prev_grouped { gq * hd } else { bh };
        assert!(h_prev.len() >= h_len && h_next.len() >= bh, "GRU shared step: h holds too few values");
        let hn = par::DisjointRows::new(&mut h_next[..bh], hd);
        let shared = Some((gi_shared, Group::Every(per)));
        let gates = |range: std::ops::Range<usize>, gi: (&[T], usize), prev: Prev<'_, T>| {
            // SAFETY: every band or part is called with rows of its own.
            let hn = unsafe { hn.rows(range.clone()) };
            let no_keep = [&mut [][..], &mut [][..], &mut [][..], &mut [][..]];
            gate_rows(hd, range, gi, shared, prev, no_keep, hn, false)
        };
        let w_hh = MatRef::row_major(&self.weight_hh.value, g, hd).t();
        let StepScratch { gh: gh_buf, gi: gi_buf } = scratch;
        if h_prev_grouped {
            ensure_len(gh_buf, gq * g);
            let (gh, h) = (&mut gh_buf[..gq * g], &h_prev[..gq * hd]);
            matmul_bias(MatMut::row_major(gh, gq, g), MatRef::row_major(h, gq, hd), w_hh, &self.bias_hh.value);
            let gh = &gh_buf[..gq * g];
            let prev = Prev::Groups { gh, h, group: Group::Every(per) };
            match gi_own {
                Projection::Rows(gi) => {
                    let parts = par::parts(rows, 12 * hd);
                    par::run((0..parts).map(|i| par::part_rows(rows, parts, i)), |range| gates(range, (gi, 0), prev));
                }
                // gi_own band by band into the gates: it is not stored whole.
                _ => gi_own.product_bands(gi_buf, 12 * hd, &|range, gi| {
                    let first = range.start;
                    gates(range, (gi, first), prev)
                }),
            }
        } else {
            // gh = h W_hh^T + b_hh, band by band into the gates: gh is not stored whole. A
            // product gi_own goes first, a chunk of rows at a time, so that its chunk is still in
            // L2 when the gates read it (the whole of it, 2.4 MB for 512 rows, was not).
            let h = &h_prev[..bh];
            let chunk = match gi_own {
                Projection::Rows(_) => rows,
                _ => STEP_CHUNK_ROWS.min(rows),
            };
            let mut c0 = 0;
            while c0 < rows {
                let n = chunk.min(rows - c0);
                let gi = match gi_own {
                    Projection::Rows(gi) => (&gi[..rows * g], 0),
                    _ => {
                        ensure_len(gi_buf, n * g);
                        gi_own.product_rows(c0, n, &mut gi_buf[..n * g]);
                        (&gi_buf[..n * g], c0)
                    }
                };
                matmul_bands(
                    gh_buf,
                    MatRef::row_major(&h[c0 * hd..(c0 + n) * hd], n, hd),
                    w_hh,
                    Some(&self.bias_hh.value),
                    12 * hd,
                    &|range, gh| gates(range.start + c0..range.end + c0, gi, Prev::Rows { gh, h }),
                );
                c0 += n;
            }
        }
    }

    /// Backpropagation through time for the last training-mode [`Gru::forward`].
    ///
    /// `dout` is `d loss / d h_t` for t = 1..steps (`[steps, rows, H]`). Accumulates all four
    /// parameter gradients; writes `d loss / d x` (`[steps, rows, input]`) and `d loss / d h0`
    /// (`[rows, H]`) when asked. After [`Gru::forward_projected`] the input part is the caller's:
    /// use [`Gru::backward_projected`] instead.
    pub fn backward(&mut self, dout: &[T], dx: Option<&mut [T]>, dh0: Option<&mut [T]>) {
        assert!(self.cache.input_cached, "Gru::backward needs a training-mode Gru::forward");
        let mut cache = std::mem::take(&mut self.cache);
        self.backward_projected_with(&mut cache, dout, dh0);
        let len = cache.steps * cache.rows;
        let (i, g) = (self.input_size, 3 * self.hidden);
        let dgi = cache.dgi.values();
        let x = &cache.input[..len * i];
        matmul_tn_column_sums(
            MatMut::row_major(&mut self.weight_ih.grad, g, i),
            dgi,
            len,
            MatRef::row_major(x, len, i),
            true,
            &mut self.bias_ih.grad,
        );
        if let Some(dx) = dx {
            matmul(
                MatMut::row_major(&mut dx[..len * i], len, i),
                MatRef::row_major(dgi, len, g),
                MatRef::row_major(&self.weight_ih.value, g, i),
                false,
            );
        }
        self.cache = cache;
    }

    /// The recurrent part of the backward pass on the GRU's own cache; see
    /// [`Gru::backward_projected_with`].
    pub fn backward_projected(&mut self, dout: &[T], dh0: Option<&mut [T]>) -> &[T] {
        let mut cache = std::mem::take(&mut self.cache);
        self.backward_projected_with(&mut cache, dout, dh0);
        self.cache = cache;
        self.cache.projection_grad_values()
    }

    /// `d loss / d gi` of the last backward pass on the GRU's own cache, `[steps, rows, 3H]`.
    pub fn projection_grad(&self) -> &[T] {
        self.cache.projection_grad_values()
    }

    /// The products that read the gates' `d loss / d pre-activation` of a backward over `steps`
    /// steps of `rows` rows, as `(m, n, k)`: `dh += dgh W_hh` a step, and `W_hh`'s gradient
    /// `dgh^T h` over all steps. A grouped backward stores dgh, and dgi beside it, as bf16 bits
    /// when these run in bf16 ([`crate::kernel::bf16_operands`]); dgi's readers, the input
    /// weight's gradient and the input's, are the caller's products of the same shapes
    /// (`[steps * rows, 3H]` against the input width), which it checks for itself.
    fn gate_grad_readers(&self, steps: usize, rows: usize) -> [(usize, usize, usize); 2] {
        let (hd, g) = (self.hidden, 3 * self.hidden);
        [(rows, hd, g), (g, hd, steps * rows)]
    }

    /// The recurrent part of the backward pass of the run in `cache`: accumulates the gradients
    /// of `weight_hh` and `bias_hh` and leaves `d loss / d gi` (`[steps, rows, 3H]`, the
    /// gradient with respect to the input projections) in [`GruCache::projection_grad`], from
    /// which the caller forms the `weight_ih`/`bias_ih` gradients. After a grouped run with an
    /// initial state, `dh0` is per group (`[groups, H]`), and [`GruCache::shared_grad`] holds
    /// the shared projection's gradient.
    pub fn backward_projected_with(&mut self, cache: &mut GruCache<T>, dout: &[T], dh0: Option<&mut [T]>) {
        let c = cache;
        assert!(c.cached, "Gru backward without a training-mode forward");
        let (steps, rows, hd) = (c.steps, c.rows, self.hidden);
        let (bh, g) = (rows * hd, 3 * hd);
        assert!(dout.len() >= steps * bh, "GRU backward: dout holds {} values, need {}", dout.len(), steps * bh);
        let (grouped, gq) = (c.grouped, c.groups);
        // The first step of a grouped run with h0 sums its dgh and direct dh per group: the
        // products with W_hh then take one row per group.
        let h0_groups = grouped && !c.h0_zero;
        let a16 = grouped && crate::kernel::bf16_operands::<T>(&self.gate_grad_readers(steps, rows));
        c.dgi.prepare_as(steps * rows, g, a16, 0);
        c.dgh.prepare_as(steps * rows, g, a16, 0);
        ensure_len(&mut c.dh, bh);
        let group_sums = [(&mut c.dshared, gq * g), (&mut c.dgh0_groups, gq * g), (&mut c.dh0_groups, gq * hd)];
        for (buf, len) in group_sums.into_iter().chain(a16.then_some((&mut c.dgh_sums, gq * g))) {
            if grouped {
                ensure_len(buf, len);
                buf[..len].fill(T::zero());
            }
        }
        if steps == 0 {
            c.dh[..bh].fill(T::zero());
        }
        let parts = par::parts(rows, 16 * hd);
        for t in (0..steps).rev() {
            let first_grouped = t == 0 && h0_groups;
            let h_prev = if first_grouped { &c.h0_groups[..gq * hd] } else { &c.h[t * bh..(t + 1) * bh] };
            let dout_t = &dout[t * bh..(t + 1) * bh];
            let o = t * bh;
            let gates = [&c.r[o..o + bh], &c.z[o..o + bh], &c.n[o..o + bh], &c.ghn[o..o + bh]];
            // Row b of this step is row t * rows + b of dgi and dgh. The first grouped step's dgh
            // rows go to their group's sum, not to c.dgh.
            let (dgi, dgh) = (c.dgi.writer(), c.dgh.writer());
            let o_rows = t * rows;
            let dh = par::DisjointRows::new(&mut c.dh[..bh], hd);
            let sums = [&mut c.dshared, &mut c.dgh0_groups].map(|v| par::DisjointRows::new(&mut v[..], g));
            let dgh_sums = par::DisjointRows::new(&mut c.dgh_sums[..if a16 { gq * g } else { 0 }], g);
            let dh_sums = par::DisjointRows::new(&mut c.dh0_groups[..], hd);
            let row_state = &c.row_state[..if grouped { rows } else { 0 }];
            let carry = t + 1 < steps;
            let part = |range: std::ops::Range<usize>| {
                if range.is_empty() {
                    return;
                }
                let k = range.start * hd..range.end * hd;
                let [r, z, n, ghn] = gates.map(|v| &v[k.clone()]);
                let dout = &dout_t[k];
                // SAFETY: the parts' row ranges are disjoint, and so are their groups (the
                // ranges are cut at group boundaries, or there is one part).
                let dh = unsafe { dh.rows(range.clone()) };
                // A part of several is cut at group boundaries (row_state sorted): its groups
                // are those of its first to its last row; a single part owns them all.
                let groups = match (grouped, range.len() == rows) {
                    (false, _) => 0..0,
                    (true, true) => 0..gq,
                    (true, false) => row_state[range.start]..row_state[range.end - 1] + 1,
                };
                if !grouped {
                    // SAFETY: as above (an ungrouped backward stores values).
                    let rs = o_rows + range.start..o_rows + range.end;
                    let (dgi, dgh) = unsafe { (dgi.value_rows(rs.clone()), dgh.value_rows(rs)) };
                    let h_prev = &h_prev[range.start * hd..range.end * hd];
                    return gate_grad_rows(hd, carry, [r, z, n, ghn], h_prev, dout, dgi, dgh, dh);
                }
                // SAFETY: as above.
                let [dshared, dgh0] = sums.each_ref().map(|v| unsafe { v.rows(groups.clone()) });
                // SAFETY: as above.
                let dgh_sums = if a16 { unsafe { dgh_sums.rows(groups.clone()) } } else { &mut [][..] };
                // SAFETY: as above.
                let dh0 = unsafe { dh_sums.rows(groups.clone()) };
                // The f32 rows where they are not stored: the first grouped step's dgh, and with
                // bf16 storage dgi and dgh (each row rounded into its bf16 row once computed).
                let mut dgh_row = if first_grouped { vec![T::zero(); g] } else { dgh.scratch() };
                let mut dgi_row = dgi.scratch();
                for (i, b) in range.clone().enumerate() {
                    let s = row_state[b] - groups.start;
                    let ri = i * hd..(i + 1) * hd;
                    let hp = if first_grouped {
                        &h_prev[row_state[b] * hd..(row_state[b] + 1) * hd]
                    } else {
                        &h_prev[b * hd..(b + 1) * hd]
                    };
                    // SAFETY: as above.
                    let dgh_b =
                        if first_grouped { &mut dgh_row[..] } else { unsafe { dgh.row(o_rows + b, &mut dgh_row) } };
                    // SAFETY: as above.
                    let dgi_b = unsafe { dgi.row(o_rows + b, &mut dgi_row) };
                    let gates = [&r[ri.clone()], &z[ri.clone()], &n[ri.clone()], &ghn[ri.clone()]];
                    let dh_b = &mut dh[ri.clone()];
                    gate_grad_rows(hd, carry, gates, hp, &dout[ri], dgi_b, dgh_b, dh_b);
                    add_into(&mut dshared[s * g..(s + 1) * g], dgi_b);
                    if first_grouped {
                        add_into(&mut dgh0[s * g..(s + 1) * g], dgh_b);
                        add_into(&mut dh0[s * hd..(s + 1) * hd], dh_b);
                    }
                    if a16 && !first_grouped {
                        add_into(&mut dgh_sums[s * g..(s + 1) * g], dgh_b);
                    }
                    // SAFETY: as above.
                    unsafe { dgi.commit(o_rows + b, dgi_b) };
                    if !first_grouped {
                        // SAFETY: as above.
                        unsafe { dgh.commit(o_rows + b, dgh_b) };
                    }
                }
            };
            if grouped {
                par::run(group_parts(row_state, rows, parts), part);
            } else {
                par::run((0..parts).map(|i| par::part_rows(rows, parts, i)), part);
            }
            let needs_carry = t > 0 || (dh0.is_some() && !c.h0_zero && !h0_groups);
            if needs_carry {
                c.add_dgh_w_hh(t, MatRef::row_major(&self.weight_hh.value, g, hd));
            }
        }
        let w_hh = MatRef::row_major(&self.weight_hh.value, g, hd);
        if let Some(dh0) = dh0 {
            if h0_groups {
                // d loss / d h0 per group: the summed direct part plus (summed dgh) W_hh.
                let dh0 = &mut dh0[..gq * hd];
                dh0.copy_from_slice(&c.dh0_groups[..gq * hd]);
                if steps > 0 {
                    let dgh0 = MatRef::row_major(&c.dgh0_groups[..gq * g], gq, g);
                    matmul(MatMut::row_major(dh0, gq, hd), dgh0, w_hh, true);
                }
            } else {
                if c.h0_zero && steps > 0 {
                    // h0 = 0 is not an input then, but its gradient is still well defined.
                    c.add_dgh_w_hh(0, w_hh);
                }
                dh0[..bh].copy_from_slice(&c.dh[..bh]);
            }
        }
        // dW_hh += sum_t dgh_t^T h_{t-1}, one product, and b_hh's gradient (all steps, row
        // by row) summed with it; the h0 = 0 block adds nothing to dW_hh, only to b_hh, first;
        // a grouped h0 block adds its per-group sums, first.
        let first = if c.h0_zero || h0_groups { 1 } else { 0 };
        if steps > 0 && c.h0_zero && !a16 {
            par::add_column_sums(&mut self.bias_hh.grad, &c.dgh.values()[..rows * g]);
        }
        if steps > 0 && h0_groups {
            matmul_tn_column_sums(
                MatMut::row_major(&mut self.weight_hh.grad, g, hd),
                &c.dgh0_groups[..gq * g],
                gq,
                MatRef::row_major(&c.h0_groups[..gq * hd], gq, hd),
                true,
                &mut self.bias_hh.grad,
            );
        }
        if steps > first && a16 {
            // b_hh's share of every step but a grouped h0's, from the per-group sums.
            let n_rows = (steps - first) * rows;
            matmul(
                MatMut::row_major(&mut self.weight_hh.grad, g, hd),
                c.dgh.mat(first * rows..steps * rows).t(),
                MatRef::row_major(&c.h[first * bh..steps * bh], n_rows, hd),
                true,
            );
        }
        if a16 && steps > 0 {
            par::add_column_sums(&mut self.bias_hh.grad, &c.dgh_sums[..gq * g]);
        }
        if steps > first && !a16 {
            let n_rows = (steps - first) * rows;
            matmul_tn_column_sums(
                MatMut::row_major(&mut self.weight_hh.grad, g, hd),
                &c.dgh.values()[first * rows * g..steps * rows * g],
                n_rows,
                MatRef::row_major(&c.h[first * bh..steps * bh], n_rows, hd),
                true,
                &mut self.bias_hh.grad,
            );
        }
    }
}

/// `acc += v`, element by element.
#[inline]
fn add_into<T: Scalar>(acc: &mut [T], v: &[T]) {
    for (a, &x) in acc.iter_mut().zip(v) {
        *a += x;
    }
}

/// The row ranges of `parts` parts over `rows` rows of groups `row_state`, cut at group
/// boundaries so that each group's rows lie in one part (`row_state` sorted); one part
/// otherwise. A group's sums are then added in row order by one thread, whatever the thread
/// count.
fn group_parts(row_state: &[usize], rows: usize, parts: usize) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
    let rs = &row_state[..rows];
    let parts = if rs.is_sorted() { parts } else { 1 };
    let start =
        move |r: usize| if r == 0 || r >= rs.len() { r.min(rs.len()) } else { rs.partition_point(|&s| s < rs[r]) };
    (0..parts).map(move |i| {
        let r = par::part_rows(rs.len(), parts, i);
        start(r.start)..start(r.end)
    })
}

/// The gradients of some rows of one step's gates: given the cached gates and `d loss / d h'`
/// (`dh`, the carry from the later step, read only with `carry`, plus `dout`), writes `dgi`,
/// `dgh` (`3H` a row) and the direct part of `d loss / d h` (`dh`, overwritten; the path through
/// `W_hh` is the caller's).
#[allow(clippy::too_many_arguments)]
#[inline]
fn gate_grad_rows<T: Scalar>(
    hd: usize,
    carry: bool,
    gates: [&[T]; 4],
    h_prev: &[T],
    dout: &[T],
    dgi: &mut [T],
    dgh: &mut [T],
    dh: &mut [T],
) {
    if carry {
        gate_grad_rows_impl::<T, true>(hd, gates, h_prev, dout, dgi, dgh, dh)
    } else {
        gate_grad_rows_impl::<T, false>(hd, gates, h_prev, dout, dgi, dgh, dh)
    }
}

/// [`gate_grad_rows`] with the carry known at compile time: the last step has no carry from a
/// later one, so dh is not read (nor zeroed first).
fn gate_grad_rows_impl<T: Scalar, const CARRY: bool>(
    hd: usize,
    gates: [&[T]; 4],
    h_prev: &[T],
    dout: &[T],
    dgi: &mut [T],
    dgh: &mut [T],
    dh: &mut [T],
) {
    let g = 3 * hd;
    let [r, z, n, ghn] = gates;
    for (b, (dgi, dgh)) in dgi.chunks_exact_mut(g).zip(dgh.chunks_exact_mut(g)).enumerate() {
        let k = b * hd..(b + 1) * hd;
        let (r, z, n, ghn, hp, dout, dh) = (
            &r[k.clone()],
            &z[k.clone()],
            &n[k.clone()],
            &ghn[k.clone()],
            &h_prev[k.clone()],
            &dout[k.clone()],
            &mut dh[k],
        );
        let (dgi_r, rest) = dgi.split_at_mut(hd);
        let (dgi_z, dgi_n) = rest.split_at_mut(hd);
        let (dgh_r, rest) = dgh.split_at_mut(hd);
        let (dgh_z, dgh_n) = rest.split_at_mut(hd);
        for j in 0..hd {
            let d = if CARRY { dh[j] + dout[j] } else { dout[j] };
            let (r, z, n) = (r[j], z[j], n[j]);
            let dn_pre = d * (T::one() - z) * (T::one() - n * n);
            let dz_pre = d * (hp[j] - n) * z * (T::one() - z);
            let dr_pre = dn_pre * ghn[j] * r * (T::one() - r);
            dgi_r[j] = dr_pre;
            dgi_z[j] = dz_pre;
            dgi_n[j] = dn_pre;
            dgh_r[j] = dr_pre;
            dgh_z[j] = dz_pre;
            dgh_n[j] = dn_pre * r;
            // The direct path through h' = ... + z * h; the path through W_hh is added later.
            dh[j] = d * z;
        }
    }
}

/// A step's own input projection `[rows, 3H]`: rows already computed, or the product `x w` of
/// the step's input and the transposed input weights.
#[derive(Clone, Copy)]
pub enum Projection<'a, T> {
    Rows(&'a [T]),
    /// The product; the input as values or as bf16 bits (its producer stored it so: only bf16
    /// products read it; the bits of the values' product they were rounded from).
    Product(MatOperand<'a, T>, MatRef<'a, T>),
}

impl<T: Scalar> Projection<'_, T> {
    /// Rows and columns of the projection.
    fn shape(&self) -> Option<(usize, usize)> {
        match self {
            Projection::Rows(_) => None,
            Projection::Product(x, w) => Some((x.rows(), w.cols())),
        }
    }

    /// Rows `r0..r0 + n` of the product into `out` (`[n, 3H]`); not for `Rows`.
    fn product_rows(&self, r0: usize, n: usize, out: &mut [T]) {
        match *self {
            Projection::Rows(_) => unreachable!("Projection::Rows is no product"),
            Projection::Product(x, w) => matmul(MatMut::row_major(out, n, w.cols()), x.rows_range(r0, n), w, false),
        }
    }

    /// The product band by band into `f` ([`matmul_bands`]); not for `Rows`.
    fn product_bands(&self, scratch: &mut Vec<T>, row_work: usize, f: crate::kernel::BandFn<'_, T>) {
        match *self {
            Projection::Rows(_) => unreachable!("Projection::Rows is no product"),
            Projection::Product(x, w) => matmul_bands(scratch, x, w, None, row_work, f),
        }
    }
}

/// Rows per chunk of [`Gru::step_shared_infer`]'s own projection: 600 KB of gi in f32 at the
/// paper preset. Sampler phase probe (BENCHMARKS.md, tuning constants: `STEP_CHUNK_ROWS`), the
/// GRU steps a thread: 21.8-23.9 ms unchunked (512 rows), 20.5-21.2 at 128, 21.1-21.5 at 256,
/// 21.4-22.5 at 64.
const STEP_CHUNK_ROWS: usize = 128;

/// The scratch of [`Gru::step_shared_infer`]: gh, and gi where it is computed. Buffers only grow.
#[derive(Clone, Debug, Default)]
pub struct StepScratch<T> {
    gh: Vec<T>,
    gi: Vec<T>,
}

/// Which group a row belongs to: a table (`row_state`), or `b / per` for rows that come in
/// groups of `per`.
#[derive(Clone, Copy)]
enum Group<'a> {
    Of(&'a [usize]),
    Every(usize),
}

impl Group<'_> {
    #[inline]
    fn of(self, b: usize) -> usize {
        match self {
            Group::Of(rs) => rs[b],
            Group::Every(per) => b / per,
        }
    }
}

/// The previous step's side of the gates: gh of the rows being computed (a band) and h of every
/// row, or gh and h once per group.
#[derive(Clone, Copy)]
enum Prev<'a, T> {
    Rows { gh: &'a [T], h: &'a [T] },
    Groups { gh: &'a [T], h: &'a [T], group: Group<'a> },
}

/// The gates of rows `range` of one step (`prev`: see [`Prev`]); `gi.0` holds the projections
/// of rows `gi.1..`, `out` those rows of r, z, n and gh_n (written only if `keep_gates`), `hn`
/// those of h'. With `shared`, row `b`'s projection is `gi[b] + shared.0[group of b]`.
#[allow(clippy::too_many_arguments)]
fn gate_rows<T: Scalar>(
    hd: usize,
    range: std::ops::Range<usize>,
    (gi, gi_first): (&[T], usize),
    shared: Option<(&[T], Group<'_>)>,
    prev: Prev<'_, T>,
    out: [&mut [T]; 4],
    hn: &mut [T],
    keep_gates: bool,
) {
    let g = 3 * hd;
    let [rs, zs, ns, ghns] = out;
    for (i, b) in range.enumerate() {
        let o = i * hd..(i + 1) * hd;
        let (gh, hp) = match prev {
            Prev::Rows { gh, h } => (&gh[i * g..(i + 1) * g], &h[b * hd..(b + 1) * hd]),
            Prev::Groups { gh, h, group } => {
                let s = group.of(b);
                (&gh[s * g..(s + 1) * g], &h[s * hd..(s + 1) * hd])
            }
        };
        let gi = &gi[(b - gi_first) * g..(b - gi_first + 1) * g];
        let hn = &mut hn[o.clone()];
        let keep = if keep_gates {
            [&mut rs[o.clone()], &mut zs[o.clone()], &mut ns[o.clone()], &mut ghns[o]]
        } else {
            [&mut [][..], &mut [][..], &mut [][..], &mut [][..]]
        };
        match (shared, keep_gates) {
            (Some((sh, group)), keep_gates) => {
                let s = group.of(b);
                let sh = &sh[s * g..(s + 1) * g];
                if keep_gates {
                    gate_row::<T, true, true>(gi, sh, gh, hp, keep, hn)
                } else {
                    gate_row::<T, true, false>(gi, sh, gh, hp, keep, hn)
                }
            }
            (None, true) => gate_row::<T, false, true>(gi, &[], gh, hp, keep, hn),
            (None, false) => gate_row::<T, false, false>(gi, &[], gh, hp, keep, hn),
        }
    }
}

/// The r, z and n parts (H values each) of a row of 3H.
#[inline(always)]
fn gate_parts<T>(v: &[T], hd: usize) -> (&[T], &[T], &[T]) {
    let (r, rest) = v[..3 * hd].split_at(hd);
    let (z, n) = rest.split_at(hd);
    (r, z, n)
}

/// The gates of one row: h' from the input projection `gi` (plus `shared`, the row's group's
/// share of it, when `SHARED`), `gh` and h (`hp`); `gi`, `shared` and `gh` hold r, z, n parts of H
/// values each. With `KEEP` it also writes r, z, n and gh_n (`keep`), which only a backward
/// pass reads: inference skips those stores (the sampler's GRU steps are bound by memory).
///
/// A function of its own, one per variant, so that its slice arguments are known not to alias
/// (they come from different buffers of one struct, which the compiler cannot see inside the
/// caller): the loop is straight-line arithmetic and vectorises.
#[inline(never)]
fn gate_row<T: Scalar, const SHARED: bool, const KEEP: bool>(
    gi: &[T],
    shared: &[T],
    gh: &[T],
    hp: &[T],
    keep: [&mut [T]; 4],
    hn: &mut [T],
) {
    #[cfg(target_arch = "x86_64")]
    if crate::avx512() {
        // SAFETY: the CPU has AVX-512F (checked at run time).
        return unsafe { gate_row_avx512::<T, SHARED, KEEP>(gi, shared, gh, hp, keep, hn) };
    }
    gate_row_body::<T, SHARED, KEEP>(gi, shared, gh, hp, keep, hn)
}

/// [`gate_row`] compiled for AVX-512: the same operations in the same order on each element,
/// so the same bits.
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gate_row_avx512<T: Scalar, const SHARED: bool, const KEEP: bool>(
    gi: &[T],
    shared: &[T],
    gh: &[T],
    hp: &[T],
    keep: [&mut [T]; 4],
    hn: &mut [T],
) {
    gate_row_body::<T, SHARED, KEEP>(gi, shared, gh, hp, keep, hn)
}

#[inline(always)]
fn gate_row_body<T: Scalar, const SHARED: bool, const KEEP: bool>(
    gi: &[T],
    shared: &[T],
    gh: &[T],
    hp: &[T],
    keep: [&mut [T]; 4],
    hn: &mut [T],
) {
    let hd = hp.len();
    let (gi_r, gi_z, gi_n) = gate_parts(gi, hd);
    let (gh_r, gh_z, gh_n) = gate_parts(gh, hd);
    let (sh_r, sh_z, sh_n) = if SHARED { gate_parts(shared, hd) } else { (&[][..], &[][..], &[][..]) };
    let [rs, zs, ns, ghns] = keep;
    let len = if KEEP { hd } else { 0 };
    let (rs, zs, ns, ghns, hn) = (&mut rs[..len], &mut zs[..len], &mut ns[..len], &mut ghns[..len], &mut hn[..hd]);
    for j in 0..hd {
        let (xr, xz, xn) = if SHARED {
            (gi_r[j] + sh_r[j], gi_z[j] + sh_z[j], gi_n[j] + sh_n[j])
        } else {
            (gi_r[j], gi_z[j], gi_n[j])
        };
        let r = (xr + gh_r[j]).sigmoid();
        let z = (xz + gh_z[j]).sigmoid();
        let n = (xn + r * gh_n[j]).tanh_act();
        hn[j] = (T::one() - z) * n + z * hp[j];
        if KEEP {
            rs[j] = r;
            zs[j] = z;
            ns[j] = n;
            ghns[j] = gh_n[j];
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn group_parts_cut_only_at_group_boundaries() {
        // Each group's rows must lie in one part (the parts add into their groups' sums at
        // once); the parts cover the rows in order. Unsorted groups give one part.
        let sorted: Vec<usize> = (0..1000).map(|r| r * r / 7000).collect();
        for parts in 1..=7 {
            let ranges: Vec<_> = group_parts(&sorted, 1000, parts).collect();
            assert_eq!(ranges.len(), parts);
            assert_eq!((ranges[0].start, ranges[parts - 1].end), (0, 1000));
            for w in ranges.windows(2) {
                assert_eq!(w[0].end, w[1].start);
                let b = w[1].start;
                assert!(b == 0 || b == 1000 || sorted[b - 1] != sorted[b], "{parts} parts cut group {}", sorted[b]);
            }
            assert!(parts == 1 || ranges.iter().filter(|r| !r.is_empty()).count() > 1, "{parts} parts: one did all");
        }
        let mut shuffled = sorted.clone();
        shuffled.swap(10, 900);
        assert_eq!(group_parts(&shuffled, 1000, 4).collect::<Vec<_>>(), vec![0..1000]);
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn gates_give_the_same_bits_on_avx512_as_on_the_avx2_baseline() {
        // The AVX-512 gate loop runs where the CPU has it; every other machine runs the
        // baseline's: both must compute the same bits, or results would depend on the machine.
        if !crate::avx512() {
            return;
        }
        let hd = 403; // not a multiple of 16: the loops' tails too
        let v = |n: usize, seed: u64| -> Vec<f32> {
            crate::gradcheck::test_values(n, seed, -4.0, 4.0).into_iter().map(|x| x as f32).collect()
        };
        let (gi, shared, gh, hp) = (v(3 * hd, 1), v(3 * hd, 2), v(3 * hd, 3), v(hd, 4));
        let run = |wide: bool| {
            let mut out: [Vec<f32>; 5] = std::array::from_fn(|_| vec![0.0f32; hd]);
            let [r, z, n, ghn, hn] = out.each_mut().map(|v| &mut v[..]);
            if wide {
                // SAFETY: avx512() said yes.
                unsafe { gate_row_avx512::<f32, true, true>(&gi, &shared, &gh, &hp, [r, z, n, ghn], hn) }
            } else {
                gate_row_body::<f32, true, true>(&gi, &shared, &gh, &hp, [r, z, n, ghn], hn)
            }
            out.concat().iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(run(true), run(false));
    }
}
