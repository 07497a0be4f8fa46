//! The K-sample evaluation of Algorithm 2 on a thread pool: for each state of the minibatch,
//! K delayed-actor samples give the value target, and K delayed-actor samples (plus small noise)
//! and U uniform actions are the actor's candidates, each with its target-critic value.
//!
//! States are cut into blocks of a fixed size (`sampler_block`), each block one task with its
//! own scratch and single-threaded products, and every random number comes from a stream keyed
//! by (seed, purpose, iteration, state). Which thread runs a block changes nothing, so the
//! results are bit-identical for any thread count.

use gac_nn::{kernel, Mlp, MlpScratch};
use rand::RngExt;
use rayon::prelude::*;

use crate::actor::{Actor, SampleConstants, SampleScratch};
use crate::config::GacConfig;
use crate::rng::{normal, stream, Purpose};

/// The delayed (target) networks the evaluation reads.
pub struct TargetNets<'a> {
    pub actor: &'a Actor<f32>,
    pub q1: &'a Mlp<f32>,
    pub q2: &'a Mlp<f32>,
    pub value: &'a Mlp<f32>,
}

/// The evaluation's results for a minibatch of `n` states, `C = K + U` candidates per state.
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    /// `y_v`: min over the two target critics of the (top-fraction) mean over K samples, `[n]`.
    pub value_target: Vec<f32>,
    /// `v'(s)`, `[n]`.
    pub state_value: Vec<f32>,
    /// Candidate actions `[n, C, D]`: K delayed-actor samples, then U uniform ones.
    pub candidates: Vec<f32>,
    /// `min(Q1', Q2')` of each candidate, `[n, C]`.
    pub candidate_q: Vec<f32>,
}

#[derive(Default)]
struct BlockScratch {
    actor: SampleScratch<f32>,
    critic: MlpScratch<f32>,
    taus: Vec<f32>,
    value_actions: Vec<f32>,
    delayed: Vec<f32>,
    critic_in: Vec<f32>,
    q1: Vec<f32>,
    sorted: Vec<f32>,
}

/// One block's scratch and its slices of the outputs (value target, v'(s), candidates, Q).
type BlockTask<'a> = (usize, ((((&'a mut BlockScratch, &'a mut [f32]), &'a mut [f32]), &'a mut [f32]), &'a mut [f32]));

/// Owns the per-block scratch, reused across iterations.
#[derive(Default)]
pub struct Sampler {
    blocks: Vec<BlockScratch>,
    /// The delayed actor's weight-only terms, made once per evaluation for all blocks.
    constants: SampleConstants<f32>,
}

fn grow(v: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if v.len() < len {
        v.resize(len, 0.0);
    }
    &mut v[..len]
}

/// One critic's value target from its K target-Q values: their mean (Algorithm 2) or, with
/// `fraction` (`GacConfig::value_top_fraction`), the mean of the largest `ceil(fraction * K)`.
pub fn value_target_of(values: &[f32], fraction: Option<f64>) -> f32 {
    top_mean(values, fraction, &mut Vec::new())
}

fn top_mean(values: &[f32], fraction: Option<f64>, sorted: &mut Vec<f32>) -> f32 {
    match fraction {
        None => values.iter().map(|&v| v as f64).sum::<f64>() as f32 / values.len() as f32,
        Some(f) => {
            let keep = ((f * values.len() as f64).ceil() as usize).clamp(1, values.len());
            sorted.clear();
            sorted.extend_from_slice(values);
            sorted.sort_unstable_by(|a, b| b.total_cmp(a));
            sorted[..keep].iter().map(|&v| v as f64).sum::<f64>() as f32 / keep as f32
        }
    }
}

impl Sampler {
    /// Evaluates `n` states (`[n, obs]`). `value_states` are where the value target's samples are
    /// drawn: the states themselves (the paper), or the next states (the reference's quirk).
    #[allow(clippy::too_many_arguments)]
    pub fn evaluate(
        &mut self,
        pool: &rayon::ThreadPool,
        nets: &TargetNets<'_>,
        cfg: &GacConfig,
        seed: u64,
        iteration: u64,
        states: &[f32],
        value_states: &[f32],
        n: usize,
        out: &mut Evaluation,
    ) {
        let obs = nets.actor.obs_dim();
        let dims = nets.actor.act_dim();
        let (k, u) = (cfg.samples, cfg.uniform_samples);
        let c = k + u;
        let block = cfg.sampler_block;
        let n_blocks = n.div_ceil(block);
        if self.blocks.len() < n_blocks {
            self.blocks.resize_with(n_blocks, BlockScratch::default);
        }
        out.value_target.resize(n, 0.0);
        out.state_value.resize(n, 0.0);
        out.candidates.resize(n * c * dims, 0.0);
        out.candidate_q.resize(n * c, 0.0);
        let tasks = self.blocks[..n_blocks]
            .iter_mut()
            .zip(out.value_target.chunks_mut(block))
            .zip(out.state_value.chunks_mut(block))
            .zip(out.candidates.chunks_mut(block * c * dims))
            .zip(out.candidate_q.chunks_mut(block * c))
            .enumerate();
        // The target networks are borrowed for the whole call: their packed weights may be kept
        // from one block to the next (each pool thread packs each weight once per call).
        let frozen = kernel::FrozenWeights::new();
        // One thread, as inside the blocks: the same bits as computing them there.
        gac_nn::par::with_threads(1, || nets.actor.sample_constants(&mut self.constants));
        let constants = &self.constants;
        let run = |(b, ((((scratch, value_target), state_value), candidates), candidate_q)): BlockTask<'_>| {
            let first = b * block;
            let m = value_target.len();
            let s = &states[first * obs..(first + m) * obs];
            let vs = &value_states[first * obs..(first + m) * obs];
            gac_nn::par::with_threads(1, || {
                frozen.run(|| {
                    evaluate_block(
                        scratch,
                        nets,
                        constants,
                        cfg,
                        seed,
                        iteration,
                        first,
                        s,
                        vs,
                        m,
                        value_target,
                        state_value,
                        candidates,
                        candidate_q,
                    )
                });
            });
        };
        pool.install(|| tasks.collect::<Vec<_>>().into_par_iter().for_each(run));
    }
}

#[allow(clippy::too_many_arguments)]
fn evaluate_block(
    sc: &mut BlockScratch,
    nets: &TargetNets<'_>,
    constants: &SampleConstants<f32>,
    cfg: &GacConfig,
    seed: u64,
    iteration: u64,
    first_state: usize,
    states: &[f32],
    value_states: &[f32],
    m: usize,
    value_target: &mut [f32],
    state_value: &mut [f32],
    candidates: &mut [f32],
    candidate_q: &mut [f32],
) {
    let obs = nets.actor.obs_dim();
    let dims = nets.actor.act_dim();
    let (k, u) = (cfg.samples, cfg.uniform_samples);
    let c = k + u;
    // Random numbers per state: value-sample taus, candidate taus and noise, uniform candidates.
    let taus = grow(&mut sc.taus, 2 * m * k * dims);
    let (value_taus, cand_taus) = taus.split_at_mut(m * k * dims);
    for i in 0..m {
        let gs = (first_state + i) as u64;
        let mut rng = stream(seed, Purpose::ValueSamples, iteration, gs);
        for t in &mut value_taus[i * k * dims..(i + 1) * k * dims] {
            *t = rng.random::<f32>();
        }
        let mut rng = stream(seed, Purpose::CandidateSamples, iteration, gs);
        for t in &mut cand_taus[i * k * dims..(i + 1) * k * dims] {
            *t = rng.random::<f32>();
        }
    }
    // K delayed-actor samples per state for the value target, and K delayed-actor candidates
    // per state (into the first K slots below, then U uniform ones). Drawn at the same states
    // (the paper), the two sets share the actor's per-state work.
    let value_actions = grow(&mut sc.value_actions, m * k * dims);
    let delayed = grow(&mut sc.delayed, m * k * dims);
    if value_states == states {
        let (value, candidates) = ((&*value_taus, &mut *value_actions), (&*cand_taus, &mut *delayed));
        nets.actor.sample_twice_with(Some(constants), &mut sc.actor, states, m, k, value, candidates);
    } else {
        nets.actor.sample(&mut sc.actor, value_states, m, k, value_taus, value_actions);
        nets.actor.sample(&mut sc.actor, states, m, k, cand_taus, delayed);
    }
    for i in 0..m {
        let gs = (first_state + i) as u64;
        let mut noise = stream(seed, Purpose::CandidateSamples, iteration, gs ^ (1 << 63));
        let mut uniform = stream(seed, Purpose::UniformCandidates, iteration, gs);
        let row = &mut candidates[i * c * dims..(i + 1) * c * dims];
        for (j, a) in row[..k * dims].iter_mut().enumerate() {
            let eps =
                (cfg.candidate_noise * normal(&mut noise)).clamp(-cfg.candidate_noise_clip, cfg.candidate_noise_clip);
            *a = (delayed[i * k * dims + j] + eps as f32).clamp(-1.0, 1.0);
        }
        for a in &mut row[k * dims..] {
            *a = uniform.random_range(-1.0f32..=1.0);
        }
    }
    // Target critics on [state, action] for the value samples and the candidates, in one batch.
    let rows = m * k + m * c;
    let width = obs + dims;
    let x = grow(&mut sc.critic_in, rows * width);
    for i in 0..m {
        for j in 0..k {
            let r = i * k + j;
            x[r * width..r * width + obs].copy_from_slice(&value_states[i * obs..(i + 1) * obs]);
            x[r * width + obs..(r + 1) * width].copy_from_slice(&value_actions[r * dims..(r + 1) * dims]);
        }
        for j in 0..c {
            let r = m * k + i * c + j;
            x[r * width..r * width + obs].copy_from_slice(&states[i * obs..(i + 1) * obs]);
            x[r * width + obs..(r + 1) * width]
                .copy_from_slice(&candidates[(i * c + j) * dims..(i * c + j + 1) * dims]);
        }
    }
    let q1 = grow(&mut sc.q1, rows);
    q1.copy_from_slice(nets.q1.infer(x, rows, &mut sc.critic));
    let q2 = nets.q2.infer(x, rows, &mut sc.critic);
    for i in 0..m {
        let a = top_mean(&q1[i * k..(i + 1) * k], cfg.value_top_fraction, &mut sc.sorted);
        let b = top_mean(&q2[i * k..(i + 1) * k], cfg.value_top_fraction, &mut sc.sorted);
        value_target[i] = a.min(b);
    }
    for (j, q) in candidate_q.iter_mut().enumerate() {
        let r = m * k + j;
        *q = q1[r].min(q2[r]);
    }
    state_value.copy_from_slice(&nets.value.infer(states, m, &mut sc.critic)[..m]);
}
