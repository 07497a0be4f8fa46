//! The generative actors: AIQN (autoregressive, the paper's GAC actor) and IQN.
//!
//! Both map a state and a vector of quantile levels tau ~ U(\[0,1\]^D) to an action in [-1, 1]^D.
//! Two passes matter:
//! * **sampling** (inference, the delayed actor): feeds back its own outputs dimension by
//!   dimension; it only reads the weights, so threads share one actor and bring their own
//!   [`SampleScratch`];
//! * **training** (teacher forcing): the previous coordinates are the *target* action's, and the
//!   backward pass gives the gradient of a loss on the predicted coordinates.
//!
//! Exact savings that change no number: the state's share of the GRU input projection
//! (`s W_ih[:, :H]^T + b_ih`) and the whole first GRU step (h0 = 0 and previous action 0, so it
//! depends on the state alone) are computed once per state and broadcast to that state's rows,
//! instead of once per sample. `tests/actor.rs` (`per_state_savings_change_no_number`) shows
//! equality with the plain computation.

mod aiqn;
mod iqn;
mod rows;

pub use aiqn::{AiqnActor, PrevActionEmbedding, SampleConstants};
pub use iqn::IqnActor;

use gac_nn::param::{Module, Param};
use gac_nn::{GruCache, MlpScratch, Scalar, StepScratch};
use rand::Rng;

use crate::config::{ActorKind, GacConfig};

/// Per-thread buffers of a sampling pass; they grow to the largest batch seen.
#[derive(Clone, Debug, Default)]
pub struct SampleScratch<T> {
    s: Vec<T>,
    state_proj: Vec<T>,
    cos0: Vec<T>,
    c0: Vec<T>,
    p0: Vec<T>,
    gru_first: GruCache<T>,
    step: StepScratch<T>,
    h: Vec<T>,
    h_next: Vec<T>,
    tau_col: Vec<T>,
    cos: Vec<T>,
    t: Vec<T>,
    p: Vec<T>,
    u: Vec<T>,
    head: MlpScratch<T>,
    iqn_hidden: Vec<T>,
    iqn_out: Vec<T>,
}

/// Either generative actor, behind one interface (few and long-lived, so not boxed).
#[derive(Clone, Debug)]
#[allow(clippy::large_enum_variant)]
pub enum Actor<T> {
    Aiqn(AiqnActor<T>),
    Iqn(IqnActor<T>),
}

impl<T: Scalar> Actor<T> {
    pub fn new<R: Rng + ?Sized>(obs_dim: usize, act_dim: usize, cfg: &GacConfig, rng: &mut R) -> Self {
        match cfg.actor {
            ActorKind::Aiqn => {
                let mut a = AiqnActor::new(obs_dim, act_dim, cfg.actor_hidden, cfg.cosine_features, rng);
                a.prev_embedding = cfg.prev_action_embedding;
                Actor::Aiqn(a)
            }
            ActorKind::Iqn => {
                Actor::Iqn(IqnActor::new(obs_dim, act_dim, cfg.actor_hidden, cfg.iqn_hidden, cfg.cosine_features, rng))
            }
        }
    }

    pub fn act_dim(&self) -> usize {
        match self {
            Actor::Aiqn(a) => a.act_dim,
            Actor::Iqn(a) => a.act_dim,
        }
    }

    pub fn obs_dim(&self) -> usize {
        match self {
            Actor::Aiqn(a) => a.obs_dim,
            Actor::Iqn(a) => a.obs_dim,
        }
    }

    /// `per_state` samples for each state; see [`AiqnActor::sample`].
    pub fn sample(
        &self,
        scratch: &mut SampleScratch<T>,
        states: &[T],
        n_states: usize,
        per_state: usize,
        taus: &[T],
        out: &mut [T],
    ) {
        match self {
            Actor::Aiqn(a) => a.sample(scratch, states, n_states, per_state, taus, out),
            Actor::Iqn(a) => a.sample(scratch, states, n_states, per_state, taus, out),
        }
    }

    /// What sampling computes from the weights alone, once for many calls of
    /// [`Actor::sample_twice_with`] while the weights stay unchanged (AIQN only; IQN has none).
    pub fn sample_constants(&self, out: &mut SampleConstants<T>) {
        if let Actor::Aiqn(actor) = self {
            actor.sample_constants(out);
        }
    }

    /// Two independent sets of samples at the same states; see [`AiqnActor::sample_twice`].
    #[allow(clippy::too_many_arguments)]
    pub fn sample_twice(
        &self,
        scratch: &mut SampleScratch<T>,
        states: &[T],
        n_states: usize,
        per_state: usize,
        a: (&[T], &mut [T]),
        b: (&[T], &mut [T]),
    ) {
        self.sample_twice_with(None, scratch, states, n_states, per_state, a, b)
    }

    /// [`Actor::sample_twice`] with [`Actor::sample_constants`] of this actor made beforehand;
    /// the same bits.
    #[allow(clippy::too_many_arguments)]
    pub fn sample_twice_with(
        &self,
        constants: Option<&SampleConstants<T>>,
        scratch: &mut SampleScratch<T>,
        states: &[T],
        n_states: usize,
        per_state: usize,
        a: (&[T], &mut [T]),
        b: (&[T], &mut [T]),
    ) {
        match self {
            Actor::Aiqn(actor) => actor.sample_twice_with(constants, scratch, states, n_states, per_state, a, b),
            Actor::Iqn(actor) => {
                actor.sample(scratch, states, n_states, per_state, a.0, a.1);
                actor.sample(scratch, states, n_states, per_state, b.0, b.1);
            }
        }
    }

    /// Teacher-forced predictions of `targets` (IQN ignores them: it has no conditioning).
    pub fn train_forward(
        &mut self,
        states: &[T],
        n_states: usize,
        row_state: &[usize],
        targets: &[T],
        taus: &[T],
    ) -> &[T] {
        match self {
            Actor::Aiqn(a) => a.train_forward(states, n_states, row_state, targets, taus),
            Actor::Iqn(a) => a.train_forward(states, n_states, row_state, taus),
        }
    }

    pub fn train_backward(&mut self, dpred: &[T]) {
        match self {
            Actor::Aiqn(a) => a.train_backward(dpred),
            Actor::Iqn(a) => a.train_backward(dpred),
        }
    }
}

impl<T: Scalar> Module<T> for Actor<T> {
    fn visit_params<'a>(&'a self, f: &mut dyn FnMut(&'a Param<T>)) {
        match self {
            Actor::Aiqn(a) => a.visit_params(f),
            Actor::Iqn(a) => a.visit_params(f),
        }
    }
    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param<T>)) {
        match self {
            Actor::Aiqn(a) => a.visit_params_mut(f),
            Actor::Iqn(a) => a.visit_params_mut(f),
        }
    }
}
