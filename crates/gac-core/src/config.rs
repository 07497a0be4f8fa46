//! Every hyper-parameter in one place, CleanRL style: a field, its default, a one-line meaning.
//!
//! `Config::paper()` is the paper's Hopper set-up (appendix B and `../shared/REFERENCE.md`);
//! `Config::fast()` is smaller networks and fewer samples, chosen by measurement (BENCHMARKS.md).
//! Configs load from and save to TOML; [`Config::validate`] refuses nonsense with a clear message.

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

/// Over which candidates the target weights are normalised to sum to one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightNormalization {
    /// over one state's kept candidates: each state's target is a distribution (the paper).
    PerState,
    /// over all kept candidates of the batch (appendix B's "per-batch instance").
    Batch,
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
    /// AIQN: how the previous action coordinate enters its cosine embedding (`signed`: keeps
    /// the sign, this project's default; `reference`: cos(pi i a), even in a, as the authors').
    pub prev_action_embedding: crate::actor::PrevActionEmbedding,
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
    #[serde(with = "number_or_none")]
    pub actor_grad_clip: Option<f64>,
    #[serde(with = "number_or_none")]
    pub critic_grad_clip: Option<f64>,
    #[serde(with = "number_or_none")]
    pub value_grad_clip: Option<f64>,
    /// Target distribution over kept candidates.
    pub target: TargetDistribution,
    pub weight_normalization: WeightNormalization,
    /// Value target: per-critic mean of the top fraction of the K target-Q values (`"none"`: all K).
    #[serde(with = "number_or_none")]
    pub value_top_fraction: Option<f64>,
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
    /// States per task in the threaded sampler (fixed, so results do not depend on threads).
    pub sampler_block: usize,
    /// Reproduce the reference code's cheap quirks (value target at s' regressed on v(s);
    /// linear and Boltzmann weights collapsed to 1). Off: follow the paper.
    pub reference_quirks: bool,
}

impl Default for GacConfig {
    fn default() -> Self {
        Self {
            actor: ActorKind::Aiqn,
            actor_hidden: 400,
            cosine_features: 64,
            prev_action_embedding: crate::actor::PrevActionEmbedding::Signed,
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
            value_grad_clip: Some(5.0),
            target: TargetDistribution::ExpClipped { clip: 20.0 },
            weight_normalization: WeightNormalization::PerState,
            value_top_fraction: Some(0.7),
            candidate_noise: 0.01,
            candidate_noise_clip: 0.05,
            critic_action_noise: 0.01,
            huber_kappa: 1.0,
            exploration_noise: 0.2,
            sampler_block: 16,
            reference_quirks: false,
        }
    }
}

/// TD3's hyper-parameters (Fujimoto et al. 2018); DDPG is `policy_delay = 1, target_noise = 0,
/// twin = false`.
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

/// The environment loop around either algorithm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// One seed drives everything: networks, replay sampling, exploration, environment resets.
    pub seed: u64,
    /// Environment steps in total.
    pub total_steps: u64,
    /// Steps of uniform random actions before learning starts.
    pub warmup_steps: u64,
    /// Gradient iterations per environment step once learning has started.
    pub updates_per_step: usize,
    /// Replay capacity in transitions.
    pub replay_capacity: usize,
    /// Evaluate every this many environment steps (0: never).
    pub eval_every: u64,
    /// Evaluation episodes, with seeds distinct from training.
    pub eval_episodes: usize,
    /// Threads for products and the sampler (0: all cores).
    pub threads: usize,
    /// Operands of the matrix products: `"bf16"` (the default: rounded to bf16 and multiplied on
    /// AMX tiles with f32 accumulation; weights, gradients and Adam stay f32), or `"f32"`.
    /// Process-wide: the [`Trainer`](crate::trainer::Trainer) applies it through
    /// `gac_nn::kernel::set_precision`. Where AMX is unavailable bf16 runs f32, with a one-line
    /// notice. The default was chosen by measurement (results/RESULTS.md, "bf16 against f32").
    /// Checkpoints written before the field existed resume in f32 (`checkpoint::Checkpoint`).
    pub precision: Precision,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            total_steps: 1_000_000,
            warmup_steps: 10_000,
            updates_per_step: 1,
            replay_capacity: 200_000,
            eval_every: 5_000,
            eval_episodes: 10,
            threads: 0,
            precision: Precision::Bf16,
        }
    }
}

/// A whole run's configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub algorithm: Algorithm,
    pub train: TrainConfig,
    pub gac: GacConfig,
    pub td3: Td3Config,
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

impl Config {
    /// The paper's Hopper set-up with this project's K = 32 default (the paper used 64 on Hopper).
    pub fn paper() -> Self {
        Self {
            algorithm: Algorithm::Gac,
            train: TrainConfig::default(),
            gac: GacConfig::default(),
            td3: Td3Config::default(),
        }
    }

    /// Smaller networks, fewer samples and a smaller minibatch, so that an iteration at Hopper
    /// sizes costs about five TD3 updates (measured: 26 ms against 5.2 ms per TD3 update of the
    /// default `Td3Config`, one thread each; BENCHMARKS.md).
    pub fn fast() -> Self {
        let mut c = Self::paper();
        c.gac.actor_hidden = 128;
        c.gac.cosine_features = 32;
        c.gac.iqn_hidden = 128;
        c.gac.critic_hidden = vec![256, 256];
        c.gac.samples = 8;
        c.gac.uniform_samples = 8;
        c.gac.batch_size = 64;
        c.gac.actor_lr = 3e-4;
        c
    }

    /// A preset by name: `paper` or `fast`.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        match name {
            "paper" => Ok(Self::paper()),
            "fast" => Ok(Self::fast()),
            other => Err(ConfigError(format!("unknown preset `{other}` (known: paper, fast)"))),
        }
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
        let positive = |name: &str, v: usize| {
            if v == 0 {
                Err(ConfigError(format!("{name} must be at least 1, got 0")))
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
        positive("gac.actor_hidden", g.actor_hidden)?;
        positive("gac.cosine_features", g.cosine_features)?;
        positive("gac.iqn_hidden", g.iqn_hidden)?;
        if g.critic_hidden.is_empty() || g.critic_hidden.contains(&0) {
            return Err(ConfigError(format!(
                "gac.critic_hidden must be non-empty sizes >= 1, got {:?}",
                g.critic_hidden
            )));
        }
        positive("gac.samples (K)", g.samples)?;
        positive("gac.batch_size", g.batch_size)?;
        positive("gac.sampler_block", g.sampler_block)?;
        unit("gac.gamma", g.gamma, false)?;
        unit("gac.polyak", g.polyak, true)?;
        rate("gac.actor_lr", g.actor_lr)?;
        rate("gac.critic_lr", g.critic_lr)?;
        rate("gac.value_lr", g.value_lr)?;
        clip("gac.actor_grad_clip", g.actor_grad_clip)?;
        clip("gac.critic_grad_clip", g.critic_grad_clip)?;
        clip("gac.value_grad_clip", g.value_grad_clip)?;
        match g.target {
            TargetDistribution::Boltzmann { temperature } => rate("gac.target.temperature", temperature)?,
            TargetDistribution::ExpClipped { clip } => rate("gac.target.clip", clip)?,
            TargetDistribution::Linear | TargetDistribution::Uniform => {}
        }
        if let Some(f) = g.value_top_fraction {
            unit("gac.value_top_fraction", f, true)?;
        }
        non_negative("gac.candidate_noise", g.candidate_noise)?;
        non_negative("gac.candidate_noise_clip", g.candidate_noise_clip)?;
        non_negative("gac.critic_action_noise", g.critic_action_noise)?;
        rate("gac.huber_kappa", g.huber_kappa)?;
        non_negative("gac.exploration_noise", g.exploration_noise)?;
        if t.actor_hidden.is_empty()
            || t.actor_hidden.contains(&0)
            || t.critic_hidden.is_empty()
            || t.critic_hidden.contains(&0)
        {
            return Err(ConfigError("td3 hidden sizes must be non-empty sizes >= 1".into()));
        }
        positive("td3.batch_size", t.batch_size)?;
        positive("td3.policy_delay", t.policy_delay)?;
        unit("td3.gamma", t.gamma, false)?;
        unit("td3.polyak", t.polyak, true)?;
        rate("td3.actor_lr", t.actor_lr)?;
        rate("td3.critic_lr", t.critic_lr)?;
        non_negative("td3.target_noise", t.target_noise)?;
        non_negative("td3.target_noise_clip", t.target_noise_clip)?;
        non_negative("td3.exploration_noise", t.exploration_noise)?;
        positive("train.replay_capacity", tr.replay_capacity)?;
        positive("train.updates_per_step", tr.updates_per_step)?;
        if tr.eval_every > 0 && tr.eval_episodes == 0 {
            return Err(ConfigError("train.eval_episodes must be at least 1 when train.eval_every > 0".into()));
        }
        Ok(())
    }
}

/// `Option<f64>` fields whose default is `Some`: TOML has no null, and a field left out takes
/// its default, so `None` is written as the string `"none"` (and read back from it, from a JSON
/// null, or from a number); otherwise a saved `None` would come back as the default.
mod number_or_none {
    use serde::de::Error;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(x) => s.serialize_f64(*x),
            None => s.serialize_str("none"),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Value {
            Number(f64),
            Text(String),
        }
        match Option::<Value>::deserialize(d)? {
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
        for c in [Config::paper(), Config::fast()] {
            c.validate().unwrap();
            assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
        }
        assert_eq!(Config::preset("fast").unwrap(), Config::fast());
        assert!(Config::preset("slow").unwrap_err().0.contains("known: paper, fast"));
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
        ];
        for (text, needle) in cases {
            let err = Config::from_toml(text).unwrap_err();
            assert!(err.to_string().contains(needle), "{text:?}: {err}");
        }
    }
}
