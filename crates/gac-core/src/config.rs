//! Every hyper-parameter in one place, CleanRL style: a field, its default, a one-line meaning.
//!
//! Three presets, each what its name says ([`Config::preset`]):
//! - `paper`: the paper's text (sections 4-5, Algorithm 2 and Tables 1 and 3 of appendix B), per
//!   task where Table 3 names per-task settings ([`Task`]), in f32 as the paper ran;
//! - `reference`: the authors' code (tesslerc/GAC) as its README runs it, quirks included;
//! - `fast`: `paper` with smaller networks, fewer samples and a smaller minibatch (what it drops
//!   is listed on [`Config::fast`]).
//!
//! `Config::default()` is `paper` for Hopper. Configs load from and save to TOML;
//! [`Config::validate`] refuses nonsense with a clear message.

use std::fmt;
use std::path::Path;

use serde::{Deserialize, Serialize};

pub use gac_nn::kernel::Precision;

/// Which algorithm a run trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    Gac,
    Td3,
    Sac,
}

/// The generative actor's architecture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActorKind {
    /// Autoregressive IQN: a GRU over action dimensions, one tau per dimension (the paper's GAC).
    Aiqn,
    /// Non-autoregressive IQN: one network, one tau per dimension, no conditioning between them.
    Iqn,
}

/// The target distribution over kept candidates (actions with positive estimated advantage);
/// paper Table 1 and appendix Table 3.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TargetDistribution {
    /// weight proportional to the advantage Q - v.
    Linear,
    /// softmax((Q - v) / temperature).
    Boltzmann { temperature: f64 },
    /// exp(Q - v), clipped at `clip` (the paper's Hopper choice, clip 20).
    ExpClipped { clip: f64 },
    /// every kept candidate weighs the same.
    Uniform,
}

/// How the target weights of the kept candidates are normalised, and so how the quantile loss
/// is reduced. The paper, appendix B: "we normalize the quantile loss weights in each batch -
/// this is to ensure that very small (high) advantage values do not incur a near-zero (huge)
/// gradients", after "we can only construct such a distribution on a per-batch instance"; Table
/// 1 writes each target as a distribution over one state's improving actions. `batch` is what
/// appendix B says was run; `state` is Table 1's per-state distribution, sampled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightNormalization {
    /// Each state's kept weights sum to one (Table 1's distribution per state); the loss is
    /// Algorithm 2's sum over candidates and dimensions divided by the N states of the batch.
    #[serde(alias = "per_state")]
    State,
    /// All kept weights of the batch sum to one (appendix B); the loss is their weighted sum
    /// over candidates and dimensions.
    Batch,
    /// Raw weights, the loss their plain mean over (kept candidate, dimension) pairs: the
    /// reference code (`exp(A).clamp(max=20)` and `.mean()`).
    None,
}

/// Which action GAC's policy acts in evaluation ([`crate::agent::Agent::predict`] with
/// `deterministic = true`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalPolicy {
    /// tau = 0.5 in every dimension: a chain of conditional medians, which can fall between
    /// the modes of a multimodal policy.
    Median,
    /// One sample, a fresh tau per dimension (the reference's evaluation).
    Sample,
    /// `eval_samples` samples scored by min(Q1, Q2); the best one is acted.
    BestOfN,
}

/// How the AIQN actor feeds the previous action coordinate to its cosine embedding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrevActionEmbedding {
    /// cos(pi i (a + 1) / 2): one-to-one on [-1, 1], so a coordinate can depend on the sign of
    /// the previous one.
    Signed,
    /// cos(pi i a), as the reference code: cos is even, so a and -a look the same.
    Reference,
}

/// GAC's hyper-parameters (Algorithm 2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GacConfig {
    /// AIQN (autoregressive, the paper's) or IQN (independent taus).
    pub actor: ActorKind,
    /// Actor hidden size H (embeddings, GRU state, head).
    pub actor_hidden: usize,
    /// Number of cosine features of a scalar, cos(pi i x) for i = 1..n.
    pub cosine_features: usize,
    /// AIQN: how the previous action coordinate enters its cosine embedding (`signed`:
    /// cos(pi i (a + 1) / 2), which keeps the sign, this project's choice; `reference`:
    /// cos(pi i a), even in a, as the authors' code; the paper does not say).
    pub prev_action_embedding: PrevActionEmbedding,
    /// Hidden width of the IQN actor's second layer.
    pub iqn_hidden: usize,
    /// Hidden sizes of each critic and of the value network.
    pub critic_hidden: Vec<usize>,
    /// K: delayed-actor samples per state, for the value target and as actor candidates.
    pub samples: usize,
    /// Uniform candidates per state over the action box (the paper uses K).
    pub uniform_samples: usize,
    /// Minibatch size N of states per iteration.
    pub batch_size: usize,
    /// Discount gamma.
    pub gamma: f64,
    /// Polyak rate of every target network, applied after each iteration.
    pub polyak: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub value_lr: f64,
    /// Gradient-norm clipping (`"none"` in TOML: no clipping).
    #[serde(with = "or_none")]
    pub actor_grad_clip: Option<f64>,
    #[serde(with = "or_none")]
    pub critic_grad_clip: Option<f64>,
    /// Clip the two critics by their joint gradient norm, as the reference's one optimiser over
    /// both does (false: each critic by its own norm).
    pub critic_clip_joint: bool,
    #[serde(with = "or_none")]
    pub value_grad_clip: Option<f64>,
    /// Target distribution over kept candidates.
    pub target: TargetDistribution,
    /// Normalisation of the target weights and reduction of the quantile loss.
    pub weight_normalization: WeightNormalization,
    /// Value target: per-critic mean of the top fraction of the K target-Q values (`"none"`:
    /// all K, Algorithm 2; the reference keeps the top 0.7).
    #[serde(with = "or_none")]
    pub value_top_fraction: Option<f64>,
    /// Which candidates train the actor: `"none"`, those with positive advantage (the paper's
    /// rule, Algorithm 2); a fraction f keeps each state's best `round(f * C)` by advantage
    /// instead, a fixed amount of actor work per iteration, as the benchmarks and the PyTorch
    /// reference bench time it.
    #[serde(with = "or_none")]
    pub keep_top_fraction: Option<f64>,
    /// Std of the Gaussian noise added to delayed-actor candidates.
    pub candidate_noise: f64,
    /// Clamp of that noise (candidates are then clamped to [-1, 1]).
    pub candidate_noise_clip: f64,
    /// Half-width of the uniform noise added to stored actions before the critic fit (0: none).
    pub critic_action_noise: f64,
    /// Huber threshold kappa of the quantile loss (the reference's 1). Actions live in [-1, 1],
    /// so with kappa = 1 nearly every error is in the quadratic branch and the actor learns
    /// expectiles rather than quantiles, which smooths a multi-modal target between its modes;
    /// a small kappa (0.01) gives quantiles (measured in tests/gac.rs, correlated bandit).
    pub huber_kappa: f64,
    /// Std of the Gaussian exploration noise added to the actor's sample when acting.
    pub exploration_noise: f64,
    /// The action evaluation acts: `median` (the default: ahead of `sample` and `best_of_n` at
    /// equal steps on Hopper, results/RESULTS.md, "GAC's evaluation policy"), `sample` or
    /// `best_of_n`.
    pub eval_policy: EvalPolicy,
    /// N of `best_of_n`: actor samples scored by the critics per evaluation step.
    pub eval_samples: usize,
    /// States per task in the threaded sampler (fixed, so results do not depend on threads).
    pub sampler_block: usize,
    /// The reference code's two bugs: the value target drawn at s' but regressed on v(s), and
    /// linear and Boltzmann weights normalised over a size-1 axis (so all 1). Off: the paper.
    /// The `reference` preset sets this and each of the reference's other choices.
    pub reference_quirks: bool,
}

impl Default for GacConfig {
    fn default() -> Self {
        Self {
            actor: ActorKind::Aiqn,
            actor_hidden: 400,
            cosine_features: 64,
            prev_action_embedding: PrevActionEmbedding::Signed,
            iqn_hidden: 200,
            critic_hidden: vec![400, 300],
            samples: 32,
            uniform_samples: 32,
            batch_size: 128,
            gamma: 0.99,
            polyak: 0.01,
            actor_lr: 1e-4,
            critic_lr: 1e-3,
            value_lr: 1e-3,
            actor_grad_clip: Some(1.0),
            critic_grad_clip: Some(5.0),
            critic_clip_joint: false,
            value_grad_clip: Some(5.0),
            target: TargetDistribution::ExpClipped { clip: 20.0 },
            weight_normalization: WeightNormalization::Batch,
            value_top_fraction: None,
            keep_top_fraction: None,
            candidate_noise: 0.01,
            candidate_noise_clip: 0.05,
            critic_action_noise: 0.01,
            huber_kappa: 1.0,
            exploration_noise: 0.2,
            eval_policy: EvalPolicy::Median,
            eval_samples: 16,
            sampler_block: 16,
            reference_quirks: false,
        }
    }
}

/// TD3's hyper-parameters (Fujimoto et al. 2018); DDPG is `policy_delay = 1, target_noise = 0,
/// twin = false`. The defaults are the TD3 paper's and Stable-Baselines3's (400-300, batch 256,
/// Polyak 0.005, target noise 0.2 clipped at 0.5, policy delay 2) with two choices: lr 3e-4, the
/// TD3 authors' current code and CleanRL's, where the paper and SB3 have 1e-3 (which saturated the
/// policy on InvertedPendulum-v5: results/RESULTS.md); and N(0, 0.1) exploration noise, the
/// paper's, which SB3 leaves to the user (its default adds none). The replay and the uniform
/// warm-up are the loop's, shared by every algorithm (`train.replay_capacity` 200k,
/// `train.warmup_steps` 10k; the TD3 paper's code used 10k at first, 25k now).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Td3Config {
    pub actor_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    pub batch_size: usize,
    pub gamma: f64,
    pub polyak: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    /// Std of the target policy smoothing noise (in [-1, 1] action units).
    pub target_noise: f64,
    pub target_noise_clip: f64,
    /// Actor and target updates every `policy_delay` critic updates.
    pub policy_delay: usize,
    /// Std of the Gaussian exploration noise when acting.
    pub exploration_noise: f64,
    /// Clipped double-Q (min of two critics); false gives DDPG's single critic.
    pub twin: bool,
}

impl Default for Td3Config {
    fn default() -> Self {
        Self {
            actor_hidden: vec![400, 300],
            critic_hidden: vec![400, 300],
            batch_size: 256,
            gamma: 0.99,
            polyak: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            target_noise: 0.2,
            target_noise_clip: 0.5,
            policy_delay: 2,
            exploration_noise: 0.1,
            twin: true,
        }
    }
}

/// SAC's hyper-parameters: Stable-Baselines3's defaults (`SAC("MlpPolicy", env)`, 2.x), which
/// are those of "Soft Actor-Critic Algorithms and Applications" (Haarnoja et al. 2018, Table 1:
/// lr 3e-4, batch 256, 256-256, Polyak 0.005, one step per environment step, target entropy
/// -dim(A)). SB3 adds the log-std clamp to [-20, 2] (as the authors' code), kept here. Two
/// choices are the loop's and shared by every algorithm, so that all start from the same data:
/// the replay (`train.replay_capacity`, 200k; SB3 and the paper 1M) and the uniform warm-up
/// (`train.warmup_steps`, 10k; SB3 100). The tanh's log-probability correction is exact (see
/// `sac.rs`), where SB3 uses log(1 - a^2 + 1e-6).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SacConfig {
    /// Hidden sizes of the actor (ReLU), whose output is the mean and log-std of each dimension.
    pub actor_hidden: Vec<usize>,
    /// Hidden sizes of each critic (ReLU).
    pub critic_hidden: Vec<usize>,
    pub batch_size: usize,
    pub gamma: f64,
    /// Polyak rate of the critics' targets, every iteration.
    pub polyak: f64,
    pub actor_lr: f64,
    pub critic_lr: f64,
    /// Learning rate of log(alpha).
    pub alpha_lr: f64,
    /// The entropy temperature at the start (SB3's `ent_coef="auto"` starts at 1).
    pub initial_alpha: f64,
    /// Learn the temperature (false: it stays `initial_alpha`).
    pub learn_alpha: bool,
    /// The entropy the temperature steers towards (`"none"`: minus the action dimension).
    #[serde(with = "or_none")]
    pub target_entropy: Option<f64>,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            batch_size: 256,
            gamma: 0.99,
            polyak: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            initial_alpha: 1.0,
            learn_alpha: true,
            target_entropy: None,
        }
    }
}

/// The environment loop around either algorithm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// One seed drives everything: networks, replay sampling, exploration, environment resets.
    pub seed: u64,
    /// Environment steps in total.
    pub total_steps: u64,
    /// Steps of uniform random actions before the policy acts.
    pub warmup_steps: u64,
    /// The first environment step (0-based) after which the agent trains (`"none"`: at
    /// `warmup_steps`, the usual schedule; the reference trains from step 2048, during warm-up).
    #[serde(with = "or_none")]
    pub learning_starts: Option<u64>,
    /// Train every this many environment steps, `update_every * updates_per_step` iterations
    /// each time (1: after every step; the reference's bursts: 2048).
    pub update_every: u64,
    /// Gradient iterations per environment step once learning has started, on average.
    pub updates_per_step: usize,
    /// Replay capacity in transitions.
    pub replay_capacity: usize,
    /// Evaluate every this many environment steps (0: never). Each evaluation first looks for a
    /// NaN or infinity in the agent's tensors (`TrainError::Diverged`); between evaluations, or
    /// with none, only a non-finite action shows that the agent diverged.
    pub eval_every: u64,
    /// Evaluation episodes, with seeds distinct from training.
    pub eval_episodes: usize,
    /// An evaluation episode longer than this is an error rather than a loop that never ends
    /// (an env without a time limit); gymnasium's MuJoCo tasks stop at 1000.
    pub eval_max_episode_steps: u64,
    /// Threads for products and the sampler (0: all cores).
    pub threads: usize,
    /// Operands of the matrix products: `"f32"` (the default, the paper's and the reference's
    /// arithmetic), or `"bf16"` (rounded to bf16 and multiplied on AMX tiles with f32
    /// accumulation; weights, gradients and Adam stay f32). Every algorithm defaults to f32
    /// until bf16 is shown to learn as well for it (results/RESULTS.md, "bf16 against f32").
    /// Process-wide: the [`Trainer`](crate::trainer::Trainer) applies it, with `threads`, at each
    /// of its entry points ([`TrainConfig::apply_compute`]). Where AMX is unavailable bf16 runs f32, with a one-line
    /// notice. Checkpoints written before the field existed resume in f32.
    pub precision: Precision,
    /// Keyword arguments for the environment's constructor, as a table (gymnasium:
    /// `gymnasium.make(id, **env_kwargs)`, e.g. `{ ctrl_cost_weight = 0.1 }`); both the training
    /// and the evaluation env get them. Empty: the env's defaults (the pure-Rust envs take none).
    #[serde(skip_serializing_if = "toml::Table::is_empty")]
    pub env_kwargs: toml::Table,
    /// How to make the env again where an id cannot: empty for an env made by id (with
    /// `env_kwargs`); for an env object, its gymnasium spec as JSON (`EnvSpec.to_json()`, wrappers
    /// included), or `"unrecorded"` where it has none that can be saved (then a load needs the env).
    #[serde(skip_serializing_if = "String::is_empty")]
    pub env_spec: String,
}

impl TrainConfig {
    /// Applies this run's compute settings to gac-nn's process-wide knobs: the product threads
    /// ([`gac_nn::par::set_threads`]) and the operand precision ([`gac_nn::kernel::set_precision`]).
    /// The one place they are applied: every [`Trainer`](crate::trainer::Trainer) entry point calls
    /// it, so that trainers side by side in one process (Python models) each run with their own.
    pub fn apply_compute(&self) {
        gac_nn::par::set_threads(self.threads);
        gac_nn::kernel::set_precision(self.precision);
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            total_steps: 1_000_000,
            warmup_steps: 10_000,
            learning_starts: None,
            update_every: 1,
            updates_per_step: 1,
            replay_capacity: 200_000,
            eval_every: 5_000,
            eval_episodes: 10,
            eval_max_episode_steps: 100_000,
            threads: 0,
            precision: Precision::F32,
            env_kwargs: toml::Table::new(),
            env_spec: String::new(),
        }
    }
}

/// The largest layer width [`Config::validate`] accepts (a 16384 x 16384 f32 layer is 1 GiB).
pub const MAX_WIDTH: usize = 16_384;
/// The largest batch, sample count and the like [`Config::validate`] accepts.
pub const MAX_SIZE: usize = 65_536;
/// The largest replay capacity [`Config::validate`] accepts (its buffers are allocated
/// fallibly, so more memory than the machine has is an error either way).
pub const MAX_REPLAY: usize = 1 << 32;

/// A whole run's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub algorithm: Algorithm,
    pub train: TrainConfig,
    pub gac: GacConfig,
    pub td3: Td3Config,
    pub sac: SacConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self::paper()
    }
}

/// A config the validator refused, with the field and the reason.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigError(pub String);

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "invalid config: {}", self.0)
    }
}

impl std::error::Error for ConfigError {}

/// The six MuJoCo tasks of the paper's table, whose appendix Table 3 gives per-task settings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Task {
    Hopper,
    Walker2d,
    HalfCheetah,
    Ant,
    Humanoid,
    Swimmer,
}

impl Task {
    pub const ALL: [Task; 6] =
        [Task::Hopper, Task::Walker2d, Task::HalfCheetah, Task::Ant, Task::Humanoid, Task::Swimmer];

    /// The lower-case name used in preset names (`paper-walker2d`).
    pub fn name(self) -> &'static str {
        match self {
            Task::Hopper => "hopper",
            Task::Walker2d => "walker2d",
            Task::HalfCheetah => "halfcheetah",
            Task::Ant => "ant",
            Task::Humanoid => "humanoid",
            Task::Swimmer => "swimmer",
        }
    }

    /// The task of a gymnasium id, any version (`Walker2d-v5` -> Walker2d); `None` for others.
    pub fn of_env(env_id: &str) -> Option<Task> {
        let family = env_id.split("-v").next().unwrap_or(env_id).to_ascii_lowercase();
        Task::ALL.into_iter().find(|t| t.name() == family)
    }

    fn of_name(name: &str) -> Option<Task> {
        Task::ALL.into_iter().find(|t| t.name() == name.to_ascii_lowercase())
    }
}

/// The preset names [`Config::preset`] knows, for messages and `--help`.
pub const PRESETS: &str = "paper, reference, fast, and paper-<task> / fast-<task> for hopper, walker2d, halfcheetah, \
                           ant, humanoid, swimmer";

impl Config {
    /// The paper's GAC on Hopper (and on Humanoid, Ant and Swimmer, which share Table 3's
    /// column): [`Config::paper_for`]`(Task::Hopper)`.
    pub fn paper() -> Self {
        Self::paper_for(Task::Hopper)
    }

    /// The paper's text for `task`, in f32 (the paper and the reference ran f32):
    /// - Table 3 (appendix B): target `min(exp(Q - v), 20)`, actor lr 1e-4, critic and value lr
    ///   1e-3, gradient clips 1 (actor) and 5 (Q and v) for Humanoid, Hopper, Ant and Swimmer;
    ///   Walker2d `softmax(Q - v)` (Boltzmann, temperature 1) and HalfCheetah `Q - v` (linear),
    ///   both with actor lr 1e-3 and no clipping.
    /// - Samples: section 5 says "32 (256 for HalfCheetah and Walker) samples at each step. 32
    ///   (128) samples are taken uniformly over the action space and 32 (128) from the delayed
    ///   policy", which Table 3's "# of samples" 64 / 256 totals; appendix B's "we sample 128
    ///   actions uniformly ... 128 samples from the target policy" and "we decided to run with a
    ///   sample size of 128" describe the larger setting. So K = U = 32, and 128 on Walker2d and
    ///   HalfCheetah.
    /// - Algorithm 2: the value target is the mean over all K delayed-policy samples at s, one
    ///   iteration per environment step, Polyak on every target network; appendix B: weights
    ///   normalised "in each batch", critics and value 400-300 MLPs.
    /// - Section 5: batch 128, "uncorrelated Gaussian noise for exploration", evaluation every
    ///   5000 steps over 10 episodes, 1M steps.
    ///
    /// Not in the paper, taken from the reference: the exploration noise's sigma (0.2), the
    /// actor's sizes (H = 400, 64 cosine features), Polyak 0.01, the 10k warm-up, replay 200k,
    /// kappa 1, the candidate and critic action noise. This project's own choices, each a switch: the sign-keeping previous-action
    /// embedding and the median evaluation policy.
    pub fn paper_for(task: Task) -> Self {
        let mut c = Self {
            algorithm: Algorithm::Gac,
            train: TrainConfig::default(),
            gac: GacConfig::default(),
            td3: Td3Config::default(),
            sac: SacConfig::default(),
        };
        let g = &mut c.gac;
        match task {
            Task::Hopper | Task::Humanoid | Task::Ant | Task::Swimmer => {}
            Task::Walker2d | Task::HalfCheetah => {
                g.target = if task == Task::Walker2d {
                    TargetDistribution::Boltzmann { temperature: 1.0 }
                } else {
                    TargetDistribution::Linear
                };
                g.actor_lr = 1e-3;
                g.actor_grad_clip = None;
                g.critic_grad_clip = None;
                g.value_grad_clip = None;
                g.samples = 128;
                g.uniform_samples = 128;
            }
        }
        c
    }

    /// The authors' code (tesslerc/GAC) as its README runs it on every task (`--training_actor_samples
    /// 32 --batch_size 128 --noise_scale 0.2 --target_policy exponential --train_frequency 2048
    /// --replay_size 200000`, the other flags at their defaults), quirks included:
    /// unnormalised `exp(A).clamp(max=20)` weights with a plain mean over (candidate, dimension);
    /// the value target as the mean of the top ceil(0.7 K) target-Q values, drawn at s' but
    /// regressed on v(s); the even cos(pi i a) previous-action embedding; one gradient clip over
    /// both critics' joint norm; training in bursts of 2048 iterations every 2048 steps from step
    /// 2048, during the 10k warm-up; evaluation of a random-tau sample over 100 episodes; f32.
    /// Left out: its one tau for all dimensions in the IQN actor (this project's IQN draws one per
    /// dimension), its unclipped candidate noise (clipped here at 5 sigma), and its evaluation
    /// at step 0.
    pub fn reference() -> Self {
        let mut c = Self::paper();
        let g = &mut c.gac;
        g.prev_action_embedding = PrevActionEmbedding::Reference;
        g.weight_normalization = WeightNormalization::None;
        g.value_top_fraction = Some(0.7);
        g.critic_clip_joint = true;
        g.eval_policy = EvalPolicy::Sample;
        g.reference_quirks = true;
        let t = &mut c.train;
        t.learning_starts = Some(2048);
        t.update_every = 2048;
        t.eval_episodes = 100;
        c
    }

    /// [`Config::fast_for`]`(Task::Hopper)`.
    pub fn fast() -> Self {
        Self::fast_for(Task::Hopper)
    }

    /// The paper's settings for `task` at a fraction of the cost, so that an iteration at Hopper
    /// sizes costs about five TD3 updates (BENCHMARKS.md, tuning constants: `Config::fast`). It
    /// keeps the task's target distribution, clipping and learning rates, and drops: the actor's
    /// width (H 128 against 400, 32 cosine features against 64), the critics' and value's (256-256
    /// against 400-300), the samples (K = U = 8 on every task against 32, or 128 on Walker2d and
    /// HalfCheetah), and half the minibatch (64 against 128). The actor's learning rate is 3e-4
    /// where the paper's is 1e-4 (the smaller actor learned faster with it on Hopper). f32, as
    /// `paper`, until bf16 is shown to learn as well (results/RESULTS.md, "bf16 against f32").
    pub fn fast_for(task: Task) -> Self {
        let mut c = Self::paper_for(task);
        let g = &mut c.gac;
        g.actor_hidden = 128;
        g.cosine_features = 32;
        g.iqn_hidden = 128;
        g.critic_hidden = vec![256, 256];
        g.samples = 8;
        g.uniform_samples = 8;
        g.batch_size = 64;
        g.actor_lr = g.actor_lr.max(3e-4);
        c
    }

    /// A preset by name: `paper`, `reference`, `fast`, or a per-task `paper-<task>` /
    /// `fast-<task>` (`paper-walker2d`). A plain `paper` or `fast` takes `env_id`'s task where it
    /// is one of the six of the paper's table (`paper` with `Walker2d-v5` is `paper-walker2d`),
    /// and Hopper's settings (Table 3's first column) for any other env.
    pub fn preset_for(name: &str, env_id: Option<&str>) -> Result<Self, ConfigError> {
        let unknown = || ConfigError(format!("unknown preset `{name}` (known: {PRESETS})"));
        let (base, task) = match name.split_once('-') {
            Some((base, task)) => (base, Some(Task::of_name(task).ok_or_else(unknown)?)),
            None => (name, None),
        };
        let task = task.or_else(|| env_id.and_then(Task::of_env)).unwrap_or(Task::Hopper);
        match base {
            "paper" => Ok(Self::paper_for(task)),
            "fast" => Ok(Self::fast_for(task)),
            "reference" if name == "reference" => Ok(Self::reference()),
            _ => Err(unknown()),
        }
    }

    /// A preset by name, without an env (the per-task ones by their full name).
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        Self::preset_for(name, None)
    }

    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let c: Config = toml::from_str(text).map_err(|e| ConfigError(format!("TOML: {e}")))?;
        c.validate()?;
        Ok(c)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a config always serialises")
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError(format!("{}: {e}", path.display())))?;
        Self::from_toml(&text).map_err(|e| ConfigError(format!("{}: {}", path.display(), e.0)))
    }

    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        gac_nn::io::atomic_write(path, self.to_toml().as_bytes())
    }

    /// Refuses values that cannot train: zero sizes, non-positive rates, probabilities outside
    /// [0, 1], and so on. The message names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let g = &self.gac;
        let t = &self.td3;
        let tr = &self.train;
        // Sizes have upper bounds too, far above any use, so that a typo (or a damaged
        // checkpoint's config) is an error rather than an allocation that aborts the process.
        let positive = |name: &str, v: usize| {
            if v == 0 {
                Err(ConfigError(format!("{name} must be at least 1, got 0")))
            } else if v > MAX_SIZE {
                Err(ConfigError(format!("{name} must be at most {MAX_SIZE}, got {v}")))
            } else {
                Ok(())
            }
        };
        let rate = |name: &str, v: f64| {
            if !(v.is_finite() && v > 0.0) {
                Err(ConfigError(format!("{name} must be a positive finite number, got {v}")))
            } else {
                Ok(())
            }
        };
        let unit = |name: &str, v: f64, open_zero: bool| {
            if !(v.is_finite() && v <= 1.0 && (v > 0.0 || (!open_zero && v == 0.0))) {
                Err(ConfigError(format!("{name} must lie in {}0, 1], got {v}", if open_zero { "(" } else { "[" })))
            } else {
                Ok(())
            }
        };
        let non_negative = |name: &str, v: f64| {
            if !(v.is_finite() && v >= 0.0) {
                Err(ConfigError(format!("{name} must be finite and >= 0, got {v}")))
            } else {
                Ok(())
            }
        };
        let clip = |name: &str, v: Option<f64>| v.map_or(Ok(()), |v| rate(name, v));
        let hidden = |section: &str, nets: [&[usize]; 2]| {
            if nets.iter().any(|h| h.is_empty() || h.iter().any(|&w| w == 0 || w > MAX_WIDTH)) {
                Err(ConfigError(format!("{section} hidden sizes must be non-empty sizes from 1 to {MAX_WIDTH}")))
            } else {
                Ok(())
            }
        };
        let width = |name: &str, v: usize| {
            if v == 0 || v > MAX_WIDTH {
                Err(ConfigError(format!("{name} must lie in 1..={MAX_WIDTH}, got {v}")))
            } else {
                Ok(())
            }
        };
        width("gac.actor_hidden", g.actor_hidden)?;
        width("gac.cosine_features", g.cosine_features)?;
        width("gac.iqn_hidden", g.iqn_hidden)?;
        if g.critic_hidden.is_empty() || g.critic_hidden.iter().any(|&w| w == 0 || w > MAX_WIDTH) {
            return Err(ConfigError(format!(
                "gac.critic_hidden must be non-empty sizes from 1 to {MAX_WIDTH}, got {:?}",
                g.critic_hidden
            )));
        }
        positive("gac.samples (K)", g.samples)?;
        positive("gac.batch_size", g.batch_size)?;
        positive("gac.sampler_block", g.sampler_block)?;
        positive("gac.eval_samples", g.eval_samples)?;
        if g.uniform_samples > MAX_SIZE {
            return Err(ConfigError(format!(
                "gac.uniform_samples must be at most {MAX_SIZE}, got {}",
                g.uniform_samples
            )));
        }
        unit("gac.gamma", g.gamma, false)?;
        unit("gac.polyak", g.polyak, true)?;
        rate("gac.actor_lr", g.actor_lr)?;
        rate("gac.critic_lr", g.critic_lr)?;
        rate("gac.value_lr", g.value_lr)?;
        clip("gac.actor_grad_clip", g.actor_grad_clip)?;
        clip("gac.critic_grad_clip", g.critic_grad_clip)?;
        clip("gac.value_grad_clip", g.value_grad_clip)?;
        if matches!(g.target, TargetDistribution::Boltzmann { .. })
            && g.weight_normalization == WeightNormalization::None
            && !g.reference_quirks
        {
            return Err(ConfigError(
                "gac.target boltzmann needs gac.weight_normalization state or batch: unnormalised, \
                 exp(A / T) is exp_clipped without the clip (and overflows)"
                    .into(),
            ));
        }
        match g.target {
            TargetDistribution::Boltzmann { temperature } => rate("gac.target.temperature", temperature)?,
            TargetDistribution::ExpClipped { clip } => rate("gac.target.clip", clip)?,
            TargetDistribution::Linear | TargetDistribution::Uniform => {}
        }
        if let Some(f) = g.keep_top_fraction {
            unit("gac.keep_top_fraction", f, false)?;
        }
        if let Some(f) = g.value_top_fraction {
            unit("gac.value_top_fraction", f, true)?;
        }
        non_negative("gac.candidate_noise", g.candidate_noise)?;
        non_negative("gac.candidate_noise_clip", g.candidate_noise_clip)?;
        non_negative("gac.critic_action_noise", g.critic_action_noise)?;
        rate("gac.huber_kappa", g.huber_kappa)?;
        non_negative("gac.exploration_noise", g.exploration_noise)?;
        hidden("td3", [&t.actor_hidden, &t.critic_hidden])?;
        positive("td3.batch_size", t.batch_size)?;
        positive("td3.policy_delay", t.policy_delay)?;
        unit("td3.gamma", t.gamma, false)?;
        unit("td3.polyak", t.polyak, true)?;
        rate("td3.actor_lr", t.actor_lr)?;
        rate("td3.critic_lr", t.critic_lr)?;
        non_negative("td3.target_noise", t.target_noise)?;
        non_negative("td3.target_noise_clip", t.target_noise_clip)?;
        non_negative("td3.exploration_noise", t.exploration_noise)?;
        let s = &self.sac;
        hidden("sac", [&s.actor_hidden, &s.critic_hidden])?;
        positive("sac.batch_size", s.batch_size)?;
        unit("sac.gamma", s.gamma, false)?;
        unit("sac.polyak", s.polyak, true)?;
        rate("sac.actor_lr", s.actor_lr)?;
        rate("sac.critic_lr", s.critic_lr)?;
        rate("sac.alpha_lr", s.alpha_lr)?;
        rate("sac.initial_alpha", s.initial_alpha)?;
        if let Some(h) = s.target_entropy {
            if !h.is_finite() {
                return Err(ConfigError(format!("sac.target_entropy must be finite, got {h}")));
            }
        }
        if tr.replay_capacity == 0 || tr.replay_capacity > MAX_REPLAY {
            return Err(ConfigError(format!(
                "train.replay_capacity must lie in 1..={MAX_REPLAY}, got {}",
                tr.replay_capacity
            )));
        }
        positive("train.updates_per_step", tr.updates_per_step)?;
        if tr.update_every == 0 {
            return Err(ConfigError("train.update_every must be at least 1, got 0".into()));
        }
        if tr.eval_max_episode_steps == 0 {
            return Err(ConfigError("train.eval_max_episode_steps must be at least 1, got 0".into()));
        }
        if tr.threads > 1024 {
            return Err(ConfigError(format!("train.threads must be at most 1024 (0: all cores), got {}", tr.threads)));
        }
        if tr.eval_episodes > MAX_SIZE {
            return Err(ConfigError(format!(
                "train.eval_episodes must be at most {MAX_SIZE}, got {}",
                tr.eval_episodes
            )));
        }
        if tr.eval_every > 0 && tr.eval_episodes == 0 {
            return Err(ConfigError("train.eval_episodes must be at least 1 when train.eval_every > 0".into()));
        }
        for (key, value) in &tr.env_kwargs {
            env_kwarg(key, value)?;
        }
        Ok(())
    }
}

/// An env keyword argument must mean the same to every constructor it may reach (Python's
/// JSON-like values): TOML's dates and times have no such counterpart.
fn env_kwarg(key: &str, value: &toml::Value) -> Result<(), ConfigError> {
    match value {
        toml::Value::Datetime(_) => {
            Err(ConfigError(format!("train.env_kwargs.{key}: a date or time is not a valid env argument")))
        }
        toml::Value::Array(items) => items.iter().try_for_each(|v| env_kwarg(key, v)),
        toml::Value::Table(t) => t.iter().try_for_each(|(k, v)| env_kwarg(&format!("{key}.{k}"), v)),
        _ => Ok(()),
    }
}

/// `Option<f64>` and `Option<u64>` fields: TOML has no null, and a field left out takes its
/// default, so `None` is written as the string `"none"` (and read back from it, from a JSON null,
/// or from a number); otherwise a saved `None` would come back as a `Some` default.
mod or_none {
    use serde::de::Error;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<T: Serialize, S: Serializer>(v: &Option<T>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(x) => x.serialize(s),
            None => s.serialize_str("none"),
        }
    }

    pub fn deserialize<'de, T: Deserialize<'de>, D: Deserializer<'de>>(d: D) -> Result<Option<T>, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Value<T> {
            Number(T),
            Text(String),
        }
        match Option::<Value<T>>::deserialize(d)? {
            None => Ok(None),
            Some(Value::Number(x)) => Ok(Some(x)),
            Some(Value::Text(t)) if t.eq_ignore_ascii_case("none") => Ok(None),
            Some(Value::Text(t)) => Err(D::Error::custom(format!("expected a number or \"none\", got {t:?}"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_kwargs_round_trip_and_refuse_dates() {
        let mut c = Config::fast();
        assert!(!c.to_toml().contains("env_kwargs"), "an empty table is left out of the file");
        c.train.env_kwargs =
            "ctrl_cost_weight = 0.1\nterminate_when_unhealthy = false\nrange = [0.5, 1.5]\n".parse().unwrap();
        c.validate().unwrap();
        let text = c.to_toml();
        assert_eq!(Config::from_toml(&text).unwrap(), c, "{text}");
        assert_eq!(serde_json::from_str::<Config>(&serde_json::to_string(&c).unwrap()).unwrap(), c);
        c.train.env_kwargs.insert("when".into(), toml::Value::Datetime("1979-05-27T07:32:00Z".parse().unwrap()));
        let err = c.validate().unwrap_err();
        assert!(err.0.contains("train.env_kwargs.when") && err.0.contains("date"), "{}", err.0);
    }

    #[test]
    fn none_survives_toml_and_json_round_trips() {
        let mut c = Config::paper();
        c.gac.actor_grad_clip = None;
        c.gac.value_top_fraction = None;
        let toml = c.to_toml();
        assert!(toml.contains("actor_grad_clip = \"none\""), "{toml}");
        assert_eq!(Config::from_toml(&toml).unwrap(), c);
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<Config>(&json).unwrap(), c);
        let c = Config::from_toml("[gac]\ncritic_grad_clip = 2\nvalue_grad_clip = \"None\"\n").unwrap();
        assert_eq!((c.gac.critic_grad_clip, c.gac.value_grad_clip), (Some(2.0), None));
        let err = Config::from_toml("[gac]\nactor_grad_clip = \"off\"\n").unwrap_err();
        assert!(err.0.contains("number or \"none\""), "{}", err.0);
    }

    #[test]
    fn presets_validate_and_round_trip_through_toml() {
        let mut all = vec![Config::paper(), Config::fast(), Config::reference()];
        all.extend(Task::ALL.iter().flat_map(|&t| [Config::paper_for(t), Config::fast_for(t)]));
        for c in all {
            c.validate().unwrap();
            assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
        }
        assert_eq!(Config::preset("fast").unwrap(), Config::fast());
        assert_eq!(Config::preset("reference").unwrap(), Config::reference());
        for bad in ["slow", "paper-pong", "reference-hopper", "fast-"] {
            let err = Config::preset(bad).unwrap_err().0;
            assert!(err.contains("known: paper, reference, fast"), "{bad}: {err}");
        }
    }

    #[test]
    fn per_task_presets_follow_table_3_and_the_env_picks_them() {
        let walker = Config::preset_for("paper", Some("Walker2d-v5")).unwrap();
        assert_eq!(walker, Config::preset("paper-walker2d").unwrap());
        assert_eq!(walker.gac.target, TargetDistribution::Boltzmann { temperature: 1.0 });
        assert_eq!((walker.gac.samples, walker.gac.uniform_samples, walker.gac.actor_lr), (128, 128, 1e-3));
        assert_eq!(
            (walker.gac.actor_grad_clip, walker.gac.critic_grad_clip, walker.gac.value_grad_clip),
            (None, None, None)
        );
        let cheetah = Config::preset_for("paper", Some("HalfCheetah-v4")).unwrap();
        assert_eq!(cheetah.gac.target, TargetDistribution::Linear);
        assert_eq!(cheetah.gac.samples, 128);
        for env in ["Hopper-v5", "Humanoid-v5", "Ant-v5", "Swimmer-v5", "InvertedPendulum-v5", "Pendulum-v1"] {
            let c = Config::preset_for("paper", Some(env)).unwrap();
            assert_eq!(c, Config::paper(), "{env}");
            assert_eq!(c.gac.target, TargetDistribution::ExpClipped { clip: 20.0 });
            assert_eq!((c.gac.samples, c.gac.uniform_samples, c.gac.actor_lr), (32, 32, 1e-4));
            assert_eq!((c.gac.actor_grad_clip, c.gac.critic_grad_clip), (Some(1.0), Some(5.0)));
        }
        // A task in the name wins over the env's.
        assert_eq!(Config::preset_for("paper-hopper", Some("Walker2d-v5")).unwrap(), Config::paper());
        let fast_walker = Config::preset_for("fast", Some("Walker2d-v5")).unwrap();
        assert_eq!(fast_walker.gac.target, walker.gac.target);
        assert_eq!(
            (fast_walker.gac.samples, fast_walker.gac.actor_lr, fast_walker.gac.actor_grad_clip),
            (8, 1e-3, None)
        );
        assert_eq!(Config::fast().gac.actor_lr, 3e-4);
        // The reference is one configuration for every task.
        assert_eq!(Config::preset_for("reference", Some("Walker2d-v5")).unwrap(), Config::reference());
    }

    #[test]
    fn paper_and_reference_differ_where_the_docs_say() {
        let (p, r) = (Config::paper(), Config::reference());
        assert_eq!((p.train.precision, r.train.precision), (Precision::F32, Precision::F32));
        assert_eq!(p.gac.value_top_fraction, None);
        assert_eq!(r.gac.value_top_fraction, Some(0.7));
        assert_eq!(
            (p.gac.weight_normalization, r.gac.weight_normalization),
            (WeightNormalization::Batch, WeightNormalization::None)
        );
        assert!(
            r.gac.reference_quirks && r.gac.critic_clip_joint && !p.gac.reference_quirks && !p.gac.critic_clip_joint
        );
        assert_eq!((r.train.learning_starts, r.train.update_every, r.train.eval_episodes), (Some(2048), 2048, 100));
        assert_eq!((p.train.learning_starts, p.train.update_every, p.train.eval_episodes), (None, 1, 10));
        assert_eq!(r.gac.prev_action_embedding, PrevActionEmbedding::Reference);
        assert_eq!(r.gac.eval_policy, EvalPolicy::Sample);
        // Everything else is the same run.
        let mut r2 = r.clone();
        r2.gac = GacConfig {
            prev_action_embedding: p.gac.prev_action_embedding,
            weight_normalization: p.gac.weight_normalization,
            value_top_fraction: p.gac.value_top_fraction,
            critic_clip_joint: false,
            eval_policy: p.gac.eval_policy,
            reference_quirks: false,
            ..r.gac.clone()
        };
        r2.train = TrainConfig { learning_starts: None, update_every: 1, eval_episodes: 10, ..r.train.clone() };
        assert_eq!(r2, p);
    }

    #[test]
    fn the_old_spelling_of_per_state_normalisation_still_loads() {
        let c = Config::from_toml("[gac]\nweight_normalization = \"per_state\"\n").unwrap();
        assert_eq!(c.gac.weight_normalization, WeightNormalization::State);
        let c = Config::from_toml("[train]\nlearning_starts = 2048\n").unwrap();
        assert_eq!(c.train.learning_starts, Some(2048));
        let mut c = Config::paper();
        c.train.learning_starts = Some(7);
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
        c.train.learning_starts = None;
        assert!(c.to_toml().contains("learning_starts = \"none\""));
        assert!(Config::from_toml("[train]\nupdate_every = 0\n").unwrap_err().0.contains("update_every"));
        assert!(Config::from_toml("[gac]\neval_policy = \"mode\"\n").unwrap_err().0.contains("unknown variant"));
    }

    #[test]
    fn partial_toml_fills_defaults() {
        let c = Config::from_toml("[gac]\nsamples = 8\n[train]\nseed = 3\n").unwrap();
        assert_eq!(c.gac.samples, 8);
        assert_eq!(c.train.seed, 3);
        assert_eq!(c.gac.batch_size, Config::paper().gac.batch_size);
        let c = Config::from_toml("[gac.target]\nkind = \"boltzmann\"\ntemperature = 0.5\n").unwrap();
        assert_eq!(c.gac.target, TargetDistribution::Boltzmann { temperature: 0.5 });
    }

    #[test]
    fn bad_configs_are_refused_with_the_field_named() {
        let cases = [
            ("[gac]\nsamples = 0\n", "gac.samples"),
            ("[gac]\nactor_lr = -1e-4\n", "gac.actor_lr"),
            ("[gac]\nactor_hidden = 0\n", "gac.actor_hidden"),
            ("[gac.target]\nkind = \"softest\"\n", "unknown variant"),
            ("[gac.target]\nkind = \"boltzmann\"\ntemperature = 0.0\n", "temperature"),
            ("[gac]\nvalue_top_fraction = 1.5\n", "value_top_fraction"),
            ("[gac]\ngamma = 1.2\n", "gac.gamma"),
            ("[gac]\nsampels = 3\n", "unknown field"),
            ("[gac]\ncritic_hidden = []\n", "critic_hidden"),
            ("algorithm = \"ppo\"\n", "unknown variant"),
            (
                "[gac]\nweight_normalization = \"none\"\n[gac.target]\nkind = \"boltzmann\"\ntemperature = 1.0\n",
                "needs",
            ),
            ("[gac]\neval_samples = 0\n", "gac.eval_samples"),
        ];
        for (text, needle) in cases {
            let err = Config::from_toml(text).unwrap_err();
            assert!(err.to_string().contains(needle), "{text:?}: {err}");
        }
    }
}
