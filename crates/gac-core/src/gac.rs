//! The Generative Actor Critic: one call of [`Gac::update`] is one iteration of the paper's
//! Algorithm 2 (appendix B), and reads beside it step by step.

use gac_nn::io::{TensorFile, TensorWriter};
use gac_nn::param::{prefixed, Module};
use gac_nn::{
    clip_grad_norm, clip_grad_norm_joint, hard_copy, polyak_update, Activation, Adam, AdamConfig, Mlp, Mode, NnError,
};
use rand::RngExt;

use crate::actor::{Actor, SampleScratch};
use crate::agent::{Agent, UpdateStats};
use crate::config::{EvalPolicy, GacConfig};
use crate::replay::{Batch, ReplayBuffer};
use crate::rng::{normal, stream, Purpose};
use crate::sampler::{Evaluation, Sampler, TargetNets};
use crate::target::{candidate_weights, quantile_huber_loss};

/// A critic or value network: an MLP with leaky ReLU, as in the paper (400-300 for Hopper).
fn mlp(input: usize, hidden: &[usize], rng: &mut rand_chacha::ChaCha8Rng) -> Mlp<f32> {
    let sizes: Vec<usize> = std::iter::once(input).chain(hidden.iter().copied()).chain(std::iter::once(1)).collect();
    Mlp::new("", &sizes, Activation::LEAKY, Activation::Identity, rng)
}

/// Scratch buffers of one iteration, reused so that the steady state allocates little.
#[derive(Default)]
struct Buffers {
    batch: Batch,
    next_values: Vec<f32>,
    critic_in: Vec<f32>,
    targets: Vec<f32>,
    eval: Evaluation,
    actor: ActorBuffers,
}

/// Buffers of the actor step.
#[derive(Default)]
pub struct ActorBuffers {
    kept_rows: Vec<usize>,
    kept_actions: Vec<f32>,
    kept_adv: Vec<f64>,
    weights: Vec<f64>,
    taus: Vec<f32>,
    dpred: Vec<f32>,
}

/// GAC: actor pi (AIQN or IQN), delayed actor pi', twin critics Q1, Q2 and value v, each with a
/// target copy; all f32.
pub struct Gac {
    pub cfg: GacConfig,
    seed: u64,
    obs_dim: usize,
    act_dim: usize,
    pub actor: Actor<f32>,
    pub actor_target: Actor<f32>,
    pub q1: Mlp<f32>,
    pub q2: Mlp<f32>,
    pub q1_target: Mlp<f32>,
    pub q2_target: Mlp<f32>,
    pub value: Mlp<f32>,
    pub value_target: Mlp<f32>,
    actor_opt: Adam<f32>,
    q1_opt: Adam<f32>,
    q2_opt: Adam<f32>,
    value_opt: Adam<f32>,
    iteration: u64,
    predictions: u64,
    pool: rayon::ThreadPool,
    sampler: Sampler,
    buf: Buffers,
    act_scratch: SampleScratch<f32>,
}

impl Gac {
    /// Builds the networks from `seed` (Algorithm 2, lines 2-3: random parameters, targets as
    /// exact copies). `threads` sizes the sampler's pool (0: all cores).
    pub fn new(obs_dim: usize, act_dim: usize, cfg: &GacConfig, seed: u64, threads: usize) -> Self {
        let mut rng = stream(seed, Purpose::Init, 0, 0);
        let actor = Actor::new(obs_dim, act_dim, cfg, &mut rng);
        let q1 = mlp(obs_dim + act_dim, &cfg.critic_hidden, &mut rng);
        let q2 = mlp(obs_dim + act_dim, &cfg.critic_hidden, &mut rng);
        let value = mlp(obs_dim, &cfg.critic_hidden, &mut rng);
        let (mut actor_target, mut q1_target, mut q2_target, mut value_target) =
            (actor.clone(), q1.clone(), q2.clone(), value.clone());
        hard_copy(&mut actor_target, &actor);
        hard_copy(&mut q1_target, &q1);
        hard_copy(&mut q2_target, &q2);
        hard_copy(&mut value_target, &value);
        let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("a thread pool");
        Self {
            actor_opt: Adam::for_module(AdamConfig::with_lr(cfg.actor_lr), &actor),
            q1_opt: Adam::for_module(AdamConfig::with_lr(cfg.critic_lr), &q1),
            q2_opt: Adam::for_module(AdamConfig::with_lr(cfg.critic_lr), &q2),
            value_opt: Adam::for_module(AdamConfig::with_lr(cfg.value_lr), &value),
            cfg: cfg.clone(),
            seed,
            obs_dim,
            act_dim,
            actor,
            actor_target,
            q1,
            q2,
            q1_target,
            q2_target,
            value,
            value_target,
            iteration: 0,
            predictions: 0,
            pool,
            sampler: Sampler::default(),
            buf: Buffers::default(),
            act_scratch: SampleScratch::default(),
        }
    }

    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    /// Sets every actor output to `action` for all states and taus (zero last-layer weights and
    /// `atanh(action)` bias), in both actor and delayed actor: the Proposition-1 start at a mode.
    pub fn init_actor_at(&mut self, action: &[f32]) {
        for net in [&mut self.actor, &mut self.actor_target] {
            match net {
                Actor::Aiqn(a) => {
                    assert_eq!(action.len(), a.act_dim);
                    assert!(action.windows(2).all(|w| w[0] == w[1]), "the AIQN head is shared: one value for all dims");
                    let last = a.head.layers.last_mut().expect("head layers");
                    last.weight.value.fill(0.0);
                    last.bias.value.fill(action[0].clamp(-0.999, 0.999).atanh());
                }
                Actor::Iqn(a) => {
                    a.out.weight.value.fill(0.0);
                    for (b, &x) in a.out.bias.value.iter_mut().zip(action) {
                        *b = x.clamp(-0.999, 0.999).atanh();
                    }
                }
            }
        }
    }

    /// The actor half of an iteration, given the candidates' evaluation: keep those with
    /// positive advantage, weight them, one quantile-loss step. Returns (kept fraction, loss);
    /// the loss is NaN when nothing was kept and the step skipped.
    pub fn actor_step(&mut self, states: &[f32], n: usize, eval: &Evaluation, ab: &mut ActorBuffers) -> (f64, f64) {
        let cfg = self.cfg.clone();
        let act = self.act_dim;
        let c = cfg.samples + cfg.uniform_samples;
        ab.kept_rows.clear();
        ab.kept_actions.clear();
        ab.kept_adv.clear();
        let mut order: Vec<(f64, usize)> = Vec::new();
        for i in 0..n {
            let threshold = match cfg.keep_top_fraction {
                None => 0.0,
                Some(f) => {
                    let keep = ((f * c as f64).round() as usize).min(c);
                    order.clear();
                    order.extend((0..c).map(|j| (eval.candidate_q[i * c + j] as f64 - eval.state_value[i] as f64, j)));
                    order.sort_by(|a, b| b.0.total_cmp(&a.0));
                    if keep == 0 {
                        f64::INFINITY
                    } else {
                        order[keep - 1].0 - f64::MIN_POSITIVE
                    }
                }
            };
            for j in 0..c {
                let adv = eval.candidate_q[i * c + j] as f64 - eval.state_value[i] as f64;
                if adv > threshold || (cfg.keep_top_fraction.is_some() && adv >= threshold) {
                    ab.kept_rows.push(i);
                    ab.kept_adv.push(adv);
                    ab.kept_actions.extend_from_slice(&eval.candidates[(i * c + j) * act..(i * c + j + 1) * act]);
                }
            }
        }
        let kept = ab.kept_rows.len();

        // Update the actor by the weighted quantile loss, one tau per (candidate, dimension);
        // skipped when no candidate has positive advantage.
        let mut actor_loss = f64::NAN;
        if kept > 0 {
            let normalizer = candidate_weights(
                cfg.target,
                cfg.weight_normalization,
                cfg.reference_quirks,
                &ab.kept_adv,
                &ab.kept_rows,
                n,
                act,
                &mut ab.weights,
            );
            // One tau per (candidate, dimension), from the stream of the candidate's state.
            ab.taus.clear();
            let mut start = 0;
            while start < kept {
                let state = ab.kept_rows[start];
                let end = start + ab.kept_rows[start..].iter().take_while(|&&r| r == state).count();
                let mut rng = stream(self.seed, Purpose::ActorTaus, self.iteration, state as u64);
                ab.taus.extend((0..(end - start) * act).map(|_| rng.random::<f32>()));
                start = end;
            }
            ab.dpred.resize(kept * act, 0.0);
            let (actor, states, rows, targets, taus) =
                (&mut self.actor, states, &ab.kept_rows, &ab.kept_actions, &ab.taus);
            let (weights, dpred) = (&ab.weights, &mut ab.dpred);
            let threads = self.pool.current_num_threads();
            actor_loss = self.pool.install(|| {
                gac_nn::par::with_threads(threads, || {
                    actor.zero_grad();
                    let pred = actor.train_forward(states, n, rows, targets, taus);
                    let loss =
                        quantile_huber_loss(pred, targets, taus, weights, act, cfg.huber_kappa, normalizer, dpred);
                    actor.train_backward(dpred);
                    loss
                })
            });
            if let Some(clip) = cfg.actor_grad_clip {
                clip_grad_norm(&mut self.actor, clip);
            }
            self.actor_opt.step(&mut self.actor);
        }
        (kept as f64 / (n * c) as f64, actor_loss)
    }

    fn critic_input(states: &[f32], actions: &[f32], rows: usize, obs: usize, act: usize, out: &mut Vec<f32>) {
        out.clear();
        for r in 0..rows {
            out.extend_from_slice(&states[r * obs..(r + 1) * obs]);
            out.extend_from_slice(&actions[r * act..(r + 1) * act]);
        }
    }

    /// One MSE regression of `net` towards `targets` (`F.mse_loss`): its gradient and, with
    /// `step` (otherwise the caller clips and steps), clipping at `clip` and one Adam step.
    /// Returns the loss.
    fn regress(
        net: &mut Mlp<f32>,
        opt: &mut Adam<f32>,
        x: &[f32],
        targets: &[f32],
        clip: Option<f64>,
        step: bool,
        dq: &mut Vec<f32>,
    ) -> f64 {
        let n = targets.len();
        net.zero_grad();
        let q = net.forward(x, n, Mode::Train);
        dq.clear();
        let mut loss = 0.0;
        for (&q, &y) in q.iter().zip(targets) {
            let e = q - y;
            loss += (e as f64) * (e as f64);
            dq.push(2.0 * e / n as f32);
        }
        net.backward(dq, None);
        if step {
            if let Some(c) = clip {
                clip_grad_norm(net, c);
            }
            opt.step(net);
        }
        loss / n as f64
    }
}

impl Agent for Gac {
    fn name(&self) -> &'static str {
        "gac"
    }

    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// `deterministic` acts `cfg.eval_policy`; otherwise one sample (a fresh tau per dimension).
    /// The random taus of `sample` and `best_of_n` come from the stream of this call's count, so
    /// that predictions never touch a training stream.
    fn predict(&mut self, obs: &[f32], rows: usize, deterministic: bool, out: &mut [f32]) {
        let policy = if deterministic { self.cfg.eval_policy } else { EvalPolicy::Sample };
        let per_state = if policy == EvalPolicy::BestOfN { self.cfg.eval_samples } else { 1 };
        let taus: Vec<f32> = if policy == EvalPolicy::Median {
            vec![0.5; rows * self.act_dim]
        } else {
            self.predictions += 1;
            let mut rng = stream(self.seed, Purpose::Eval, self.predictions, 1);
            (0..rows * per_state * self.act_dim).map(|_| rng.random::<f32>()).collect()
        };
        if per_state == 1 {
            self.actor.sample(&mut self.act_scratch, obs, rows, 1, &taus, out);
            return;
        }
        // best_of_n: score each state's samples by min(Q1, Q2) and act the best.
        let (od, ad) = (self.obs_dim, self.act_dim);
        let mut samples = vec![0.0f32; rows * per_state * ad];
        self.actor.sample(&mut self.act_scratch, obs, rows, per_state, &taus, &mut samples);
        let mut x = Vec::with_capacity(rows * per_state * (od + ad));
        for (r, sample) in samples.chunks_exact(ad).enumerate() {
            x.extend_from_slice(&obs[(r / per_state) * od..(r / per_state + 1) * od]);
            x.extend_from_slice(sample);
        }
        let mut scratch = gac_nn::MlpScratch::default();
        let q1 = self.q1.infer(&x, rows * per_state, &mut scratch).to_vec();
        let q2 = self.q2.infer(&x, rows * per_state, &mut scratch);
        for i in 0..rows {
            let score = |j: usize| q1[i * per_state + j].min(q2[i * per_state + j]);
            let best = (1..per_state).fold(0, |b, j| if score(j) > score(b) { j } else { b });
            let at = (i * per_state + best) * ad;
            out[i * ad..(i + 1) * ad].copy_from_slice(&samples[at..at + ad]);
        }
    }

    fn explore(&mut self, obs: &[f32], step: u64, out: &mut [f32]) {
        // Algorithm 2 line 6: a ~ pi(s) + eps, eps ~ N(0, sigma).
        let mut rng = stream(self.seed, Purpose::Explore, step, 0);
        let taus: Vec<f32> = (0..self.act_dim).map(|_| rng.random::<f32>()).collect();
        self.actor.sample(&mut self.act_scratch, obs, 1, 1, &taus, out);
        for a in out.iter_mut().take(self.act_dim) {
            *a = (*a + (self.cfg.exploration_noise * normal(&mut rng)) as f32).clamp(-1.0, 1.0);
        }
    }

    fn update(&mut self, replay: &ReplayBuffer) -> UpdateStats {
        let it = self.iteration;
        let (obs, act, n) = (self.obs_dim, self.act_dim, self.cfg.batch_size);
        let cfg = self.cfg.clone();
        let mut buf = std::mem::take(&mut self.buf);
        let mut stats = UpdateStats::default();

        // Sample a minibatch of N transitions (s, a, r, s') from the replay buffer.
        replay.sample(&mut stream(self.seed, Purpose::Replay, it, 0), n, &mut buf.batch);
        let b = &buf.batch;

        // K delayed-actor samples per state -> the value target y_v; the actor's candidates
        // (K delayed-actor samples plus noise, U uniform) with min(Q1', Q2') and v'(s).
        // The paper draws the value samples at s; the reference code at s' (a known bug).
        let value_states = if cfg.reference_quirks { &b.next_obs } else { &b.obs };
        let nets = TargetNets {
            actor: &self.actor_target,
            q1: &self.q1_target,
            q2: &self.q2_target,
            value: &self.value_target,
        };
        self.sampler.evaluate(&self.pool, &nets, &cfg, self.seed, it, &b.obs, value_states, n, &mut buf.eval);

        // Critic target y_Q = r + gamma (1 - terminated) v'(s').
        let mut scratch = gac_nn::MlpScratch::default();
        buf.next_values.clear();
        buf.next_values.extend_from_slice(self.value_target.infer(&b.next_obs, n, &mut scratch));
        buf.targets.clear();
        for i in 0..n {
            let y = b.reward[i] as f64 + cfg.gamma * (1.0 - b.terminated[i] as f64) * buf.next_values[i] as f64;
            buf.targets.push(y as f32);
        }

        // Update both critics on (s, a + small uniform noise) towards y_Q, and the value network
        // on s towards y_v: three independent regressions, run side by side.
        let mut noise = stream(self.seed, Purpose::CriticNoise, it, 0);
        let noisy: Vec<f32> = b
            .action
            .iter()
            .map(|&a| {
                let e = if cfg.critic_action_noise > 0.0 {
                    noise.random_range(-cfg.critic_action_noise..cfg.critic_action_noise) as f32
                } else {
                    0.0
                };
                (a + e).clamp(-1.0, 1.0)
            })
            .collect();
        Self::critic_input(&b.obs, &noisy, n, obs, act, &mut buf.critic_in);
        let (x, y_q, y_v, s) = (&buf.critic_in, &buf.targets, &buf.eval.value_target, &b.obs);
        let (q1, q2, value) = (&mut self.q1, &mut self.q2, &mut self.value);
        let (q1_opt, q2_opt, value_opt) = (&mut self.q1_opt, &mut self.q2_opt, &mut self.value_opt);
        // With a joint clip the critics' steps wait for both gradients (the reference's one
        // optimiser over both critics); otherwise each critic clips and steps on its own.
        let (joint, clip) = (cfg.critic_clip_joint, cfg.critic_grad_clip);
        let ((l1, l2), lv) = self.pool.install(|| {
            rayon::join(
                || {
                    rayon::join(
                        || {
                            gac_nn::par::with_threads(1, || {
                                Self::regress(q1, q1_opt, x, y_q, clip, !joint, &mut Vec::new())
                            })
                        },
                        || {
                            gac_nn::par::with_threads(1, || {
                                Self::regress(q2, q2_opt, x, y_q, clip, !joint, &mut Vec::new())
                            })
                        },
                    )
                },
                || {
                    gac_nn::par::with_threads(1, || {
                        Self::regress(value, value_opt, s, y_v, cfg.value_grad_clip, true, &mut Vec::new())
                    })
                },
            )
        });
        if joint {
            if let Some(c) = clip {
                clip_grad_norm_joint(&mut [&mut self.q1, &mut self.q2], c);
            }
            self.q1_opt.step(&mut self.q1);
            self.q2_opt.step(&mut self.q2);
        }
        stats.push("critic_loss", l1 + l2);
        stats.push("value_loss", lv);

        // Keep the candidates with positive advantage, min(Q1', Q2') > v'(s), weight them by the
        // target distribution, and update the actor by the weighted quantile loss.
        let (kept_fraction, actor_loss) = self.actor_step(&b.obs, n, &buf.eval, &mut buf.actor);
        stats.push("kept_fraction", kept_fraction);
        stats.push("value_mean", buf.eval.state_value.iter().map(|&v| v as f64).sum::<f64>() / n as f64);
        stats.push("actor_loss", actor_loss);

        // Update the target networks: theta' <- tau theta + (1 - tau) theta'.
        polyak_update(&mut self.q1_target, &self.q1, cfg.polyak);
        polyak_update(&mut self.q2_target, &self.q2, cfg.polyak);
        polyak_update(&mut self.value_target, &self.value, cfg.polyak);
        polyak_update(&mut self.actor_target, &self.actor, cfg.polyak);

        self.iteration += 1;
        self.buf = buf;
        stats
    }

    fn iterations(&self) -> u64 {
        self.iteration
    }

    fn write_checkpoint(&self, prefix: &str, w: &mut TensorWriter) {
        let p = |name: &str| prefixed(prefix, name);
        w.add_module(&p("actor"), &self.actor).add_adam(&p("actor_opt"), &self.actor_opt, &self.actor);
        w.add_module(&p("actor_target"), &self.actor_target);
        for (name, net, target, opt) in [
            ("q1", &self.q1, &self.q1_target, &self.q1_opt),
            ("q2", &self.q2, &self.q2_target, &self.q2_opt),
            ("value", &self.value, &self.value_target, &self.value_opt),
        ] {
            w.add_module(&p(name), net).add_module(&p(&format!("{name}_target")), target);
            w.add_adam(&p(&format!("{name}_opt")), opt, net);
        }
        w.meta(&p("iteration"), &self.iteration.to_string());
        w.meta(&p("predictions"), &self.predictions.to_string());
        w.meta(&p("seed"), &self.seed.to_string());
    }

    fn read_checkpoint(&mut self, prefix: &str, f: &TensorFile) -> Result<(), NnError> {
        let p = |name: &str| prefixed(prefix, name);
        f.load_module(&p("actor"), &mut self.actor)?;
        f.load_adam(&p("actor_opt"), &mut self.actor_opt, &self.actor)?;
        f.load_module(&p("actor_target"), &mut self.actor_target)?;
        for (name, net, target, opt) in [
            ("q1", &mut self.q1, &mut self.q1_target, &mut self.q1_opt),
            ("q2", &mut self.q2, &mut self.q2_target, &mut self.q2_opt),
            ("value", &mut self.value, &mut self.value_target, &mut self.value_opt),
        ] {
            f.load_module(&p(name), net)?;
            f.load_module(&p(&format!("{name}_target")), target)?;
            f.load_adam(&p(&format!("{name}_opt")), opt, net)?;
        }
        let counter = |key: &str| -> Result<u64, NnError> {
            f.meta(&p(key)).and_then(|v| v.parse().ok()).ok_or_else(|| NnError::Format {
                path: f.path().to_string(),
                message: format!("missing or bad counter {}", p(key)),
            })
        };
        self.iteration = counter("iteration")?;
        self.predictions = counter("predictions")?;
        Ok(())
    }
}
