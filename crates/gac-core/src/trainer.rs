//! The environment loop shared by GAC, TD3 and SAC: act, store, learn, evaluate.
//!
//! Semantics follow gymnasium: only `terminated` is stored in replay (a time-limit cut still
//! bootstraps), and the env is reset on `terminated || truncated`. Agents work in `[-1, 1]`;
//! the loop maps actions onto the env's bounds with [`BoxSpace::from_unit`] and stores the
//! `[-1, 1]` action.
//!
//! Reproducibility: training episode `e` starts with `reset(stream_seed(seed, EnvReset, e, 0))`,
//! warm-up action `t` comes from `(seed, Explore, t, 1)`, and evaluation episode `i` (of every
//! evaluation) from `reset(stream_seed(seed, Eval, i, 0))`. With the agent's own counter-keyed
//! streams, the trainer's whole random state is its counters, which is what lets
//! [`crate::checkpoint`] resume bit-identically.
//!
//! Global thread settings ([`crate::config::TrainConfig::threads`]) are left to the caller:
//! they are process-wide, and a library loop should not change them behind a test's back.

use std::fmt;
use std::ops::ControlFlow;

use rand::RngExt;

use crate::agent::{Agent, UpdateStats};
use crate::config::TrainConfig;
use crate::env::{BoxSpace, Env, EnvError};
use crate::replay::{ReplayBuffer, ReplayError};
use crate::rng::{stream, stream_seed, Purpose};

/// What [`Trainer::run`] reports as it goes.
#[derive(Clone, Debug, PartialEq)]
pub enum Event<'a> {
    /// Training environment step `step` (the count of steps done, this one included) was taken:
    /// the action sent to the env (in its space's units) and what the env returned (`obs`: the
    /// observation after the step, the terminal one when the episode ends; the next episode's
    /// first comes from a reset at the next step). Comes before the step's updates, its
    /// [`Event::EpisodeEnd`] and its evaluation.
    Step { step: u64, action: &'a [f64], obs: &'a [f64], reward: f64, terminated: bool, truncated: bool },
    /// A training episode ended (terminated or truncated) at environment step `step` (the count
    /// of steps done, this one included). The trainer is at an episode boundary here, the place
    /// for a bit-identical checkpoint.
    EpisodeEnd { step: u64, episode: u64, ret: f64, length: u64 },
    /// One agent update, the `iteration`-th (counted from 1), during environment step `step`.
    Update { step: u64, iteration: u64, stats: &'a UpdateStats },
    /// An evaluation after `step` environment steps.
    Eval { step: u64, result: &'a EvalResult },
}

/// Returns of deterministic-policy episodes on the evaluation env.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalResult {
    pub mean_return: f64,
    pub returns: Vec<f64>,
    pub lengths: Vec<u64>,
}

/// Which of the trainer's two envs failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EnvRole {
    Training,
    /// With the evaluation's episode (0-based) and how many it runs.
    Evaluation {
        episode: usize,
        episodes: usize,
    },
}

/// Why the loop stopped with an error.
#[derive(Debug)]
pub enum TrainError {
    /// An env's `reset` or `step` failed, after `step` training steps; `env` is its id.
    Env {
        env: String,
        role: EnvRole,
        call: &'static str,
        step: u64,
        source: EnvError,
    },
    /// An evaluation episode ran `limit` steps without terminating or truncating.
    EndlessEpisode {
        env: String,
        limit: u64,
        step: u64,
    },
    Replay(ReplayError),
    /// A tensor of the agent (`tensor`, its checkpoint name) held a NaN or an infinity after
    /// `step` training steps (at an evaluation, or where [`Trainer::check_finite`] was asked):
    /// the agent diverged.
    Diverged {
        tensor: String,
        step: u64,
    },
    /// The agent and the envs disagree (dimensions, unbounded action space, ...).
    Setup(String),
}

impl TrainError {
    /// The env's own error, if an env call failed.
    pub fn env_error(&self) -> Option<&EnvError> {
        match self {
            TrainError::Env { source, .. } => Some(source),
            _ => None,
        }
    }

    /// The training step at which the agent was found diverged, when that is why the loop
    /// stopped: its own action came out non-finite (not the env's doing; the step counts training
    /// steps, also when an evaluation episode drew the action), or a tensor of it at an
    /// evaluation ([`TrainError::Diverged`]).
    pub fn diverged_at(&self) -> Option<u64> {
        match self {
            TrainError::Env { step, source: EnvError::NonFinite { what: "action", .. }, .. } => Some(*step),
            TrainError::Diverged { step, .. } => Some(*step),
            _ => None,
        }
    }

    /// Whether the cause is a value the env returned or was given that breaks its contract (a
    /// NaN, a wrong shape, a malformed result) or a setup that cannot work, rather than a
    /// failure inside the env (an exception) or the loop: Python raises the first as
    /// `ValueError`, the second as `RuntimeError`.
    pub fn is_bad_value(&self) -> bool {
        match self {
            // A non-finite action is the agent's (it diverged), not the env's.
            _ if self.diverged_at().is_some() => false,
            TrainError::Env { source: EnvError::NonFinite { .. }, .. } => true,
            TrainError::Env { source, .. } => {
                matches!(source, EnvError::Malformed(_) | EnvError::ActionShape { .. } | EnvError::InvalidConfig(_))
            }
            TrainError::Setup(_) => true,
            TrainError::EndlessEpisode { .. } | TrainError::Replay(_) | TrainError::Diverged { .. } => false,
        }
    }
}

impl fmt::Display for TrainError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TrainError::Env { env, role: EnvRole::Training, call, step, source } => {
                write!(f, "training env `{env}` failed in `{call}` after {step} steps: {source}")
            }
            TrainError::Env { env, role: EnvRole::Evaluation { episode, episodes }, call, step, source } => write!(
                f,
                "evaluation env `{env}` failed in `{call}` (episode {} of {episodes}, evaluating after {step} training \
                 steps): {source}",
                episode + 1
            ),
            TrainError::EndlessEpisode { env, limit, step } => write!(
                f,
                "evaluation env `{env}`: an episode ran {limit} steps without terminating or truncating (evaluating \
                 after {step} training steps); give the env a time limit (gymnasium.wrappers.TimeLimit) or raise \
                 train.eval_max_episode_steps"
            ),
            TrainError::Replay(e) => write!(f, "replay buffer: {e}"),
            TrainError::Setup(msg) => write!(f, "trainer setup: {msg}"),
            TrainError::Diverged { tensor, step } => {
                write!(f, "the agent's tensor `{tensor}` holds a NaN or an infinity after {step} training steps")
            }
        }
    }
}

impl std::error::Error for TrainError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            TrainError::Env { source, .. } => Some(source),
            TrainError::Replay(e) => Some(e),
            TrainError::EndlessEpisode { .. } | TrainError::Setup(_) | TrainError::Diverged { .. } => None,
        }
    }
}

impl From<ReplayError> for TrainError {
    fn from(e: ReplayError) -> Self {
        TrainError::Replay(e)
    }
}

/// The training episode in progress.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct EpisodeState {
    /// The current observation; `None` at an episode boundary (the next step resets first).
    pub obs: Option<Vec<f32>>,
    pub ret: f64,
    pub length: u64,
}

/// The loop's whole state: agent, envs, replay and the counters that key every random stream.
/// `agent` and `replay` are public for inspection and experiments; pushing into `replay` by hand
/// breaks the bit-identical resume of a mid-episode checkpoint (it replays the last transitions).
pub struct Trainer<A: Agent> {
    pub agent: A,
    env: Box<dyn Env>,
    eval_env: Box<dyn Env>,
    pub replay: ReplayBuffer,
    cfg: TrainConfig,
    step: u64,
    episode: u64,
    pub(crate) current: EpisodeState,
    action_space: BoxSpace,
    // Scratch, so that a step does not allocate for the action.
    unit_action: Vec<f32>,
    env_action: Vec<f64>,
}

/// Observations cross into the learner as f32, the networks' precision.
fn to_f32(x: &[f64]) -> Vec<f32> {
    x.iter().map(|&v| v as f32).collect()
}

impl<A: Agent> Trainer<A> {
    /// Checks that the agent and both envs agree on dimensions and that the action space is
    /// bounded (the `[-1, 1]` map needs finite bounds), and allocates the replay buffer.
    /// Also applies `cfg.precision` to the products, process-wide (`gac_nn::kernel::set_precision`).
    pub fn new(agent: A, env: Box<dyn Env>, eval_env: Box<dyn Env>, cfg: TrainConfig) -> Result<Self, TrainError> {
        let (od, ad) = (agent.obs_dim(), agent.act_dim());
        for (what, e) in [("training", &env), ("evaluation", &eval_env)] {
            let (eo, ea) = (e.observation_space().dim(), e.action_space().dim());
            if (eo, ea) != (od, ad) {
                return Err(TrainError::Setup(format!(
                    "{what} env {} has obs/action dims {eo}/{ea}, the {} agent {od}/{ad}",
                    e.id(),
                    agent.name()
                )));
            }
            if !e.action_space().is_bounded() {
                return Err(TrainError::Setup(format!(
                    "{what} env {} has an unbounded action space {:?}; agents act in [-1, 1] and need finite bounds",
                    e.id(),
                    e.action_space()
                )));
            }
        }
        if env.action_space() != eval_env.action_space() {
            return Err(TrainError::Setup(format!(
                "training and evaluation envs have different action spaces: {:?} vs {:?}",
                env.action_space(),
                eval_env.action_space()
            )));
        }
        let replay = ReplayBuffer::new(cfg.replay_capacity, od, ad)?;
        let action_space = env.action_space().clone();
        cfg.apply_compute();
        Ok(Self {
            agent,
            env,
            eval_env,
            replay,
            cfg,
            step: 0,
            episode: 0,
            current: EpisodeState::default(),
            action_space,
            unit_action: vec![0.0; ad],
            env_action: vec![0.0; ad],
        })
    }

    /// `TrainError::Diverged` if a tensor of the agent holds a NaN or an infinity now: what the
    /// loop asks at each evaluation, and what a caller about to save a checkpoint between them
    /// can ask too.
    pub fn check_finite(&self) -> Result<(), TrainError> {
        match self.agent.non_finite_tensor() {
            Some(tensor) => Err(TrainError::Diverged { tensor, step: self.step }),
            None => Ok(()),
        }
    }

    /// Environment steps done.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// Training episodes finished (also the index of the episode in progress or next).
    pub fn episode(&self) -> u64 {
        self.episode
    }

    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    pub fn env(&self) -> &dyn Env {
        &*self.env
    }

    pub fn eval_env(&self) -> &dyn Env {
        &*self.eval_env
    }

    /// True between episodes: a checkpoint taken now needs no env state to resume exactly.
    pub fn at_episode_boundary(&self) -> bool {
        self.current.obs.is_none()
    }

    /// Return and length so far of the training episode in progress (0 and 0 at a boundary).
    pub fn episode_progress(&self) -> (f64, u64) {
        (self.current.ret, self.current.length)
    }

    /// The reset seed of training episode `e`; checkpoint resume replays with it.
    pub fn train_reset_seed(&self, e: u64) -> u64 {
        stream_seed(self.cfg.seed, Purpose::EnvReset, e, 0)
    }

    /// The reset seed of the `i`-th episode of every evaluation: a different purpose from
    /// training, so evaluation never replays a training start, and independent of when the
    /// evaluation happens, so every evaluation sees the same episodes.
    pub fn eval_reset_seed(&self, i: u64) -> u64 {
        eval_reset_seed(self.cfg.seed, i)
    }

    pub(crate) fn set_counters(&mut self, step: u64, episode: u64, current: EpisodeState) {
        self.step = step;
        self.episode = episode;
        self.current = current;
    }

    pub(crate) fn env_mut(&mut self) -> &mut dyn Env {
        &mut *self.env
    }

    /// Runs environment steps until `until_step` are done in total or `on_event` returns
    /// `Break`. A `Break` takes effect at the end of the current environment step (after its
    /// updates, episode bookkeeping and evaluation), so the trainer always stops in a state it
    /// could have reached without the break: a checkpoint then resumes exactly. Breaking on
    /// [`Event::EpisodeEnd`] stops at an episode boundary.
    pub fn run(
        &mut self,
        until_step: u64,
        on_event: &mut dyn FnMut(&Event<'_>) -> ControlFlow<()>,
    ) -> Result<(), TrainError> {
        self.cfg.apply_compute();
        while self.step < until_step {
            let stop = self.env_step(on_event)?;
            if stop {
                break;
            }
        }
        Ok(())
    }

    /// Whether the agent trains after environment step `t` (0-based): from `learning_starts`
    /// (by default `warmup_steps`) on, every `update_every` steps.
    fn trains_after(&self, t: u64) -> bool {
        let start = self.cfg.learning_starts.unwrap_or(self.cfg.warmup_steps);
        t >= start && (t - start).is_multiple_of(self.cfg.update_every)
    }

    /// One environment step with its updates; returns whether a callback asked to stop.
    fn env_step(&mut self, on_event: &mut dyn FnMut(&Event<'_>) -> ControlFlow<()>) -> Result<bool, TrainError> {
        let mut stop = false;
        let obs = match self.current.obs.take() {
            Some(obs) => obs,
            None => {
                let seed = self.train_reset_seed(self.episode);
                self.current = EpisodeState::default();
                to_f32(&self.env.reset(Some(seed)).map_err(|e| self.training_error("reset", e))?)
            }
        };
        let t = self.step;
        if t < self.cfg.warmup_steps {
            let mut rng = stream(self.cfg.seed, Purpose::Explore, t, 1);
            for a in &mut self.unit_action {
                *a = rng.random_range(-1.0f32..=1.0);
            }
        } else {
            self.agent.explore(&obs, t, &mut self.unit_action);
        }
        self.action_space.from_unit(&self.unit_action, &mut self.env_action);
        let s = self.env.step(&self.env_action).map_err(|e| self.training_error("step", e))?;
        let next_obs = to_f32(&s.obs);
        self.replay.push(&obs, &self.unit_action, s.reward as f32, &next_obs, s.terminated);
        self.step += 1;
        self.current.ret += s.reward;
        self.current.length += 1;
        let ev = Event::Step {
            step: self.step,
            action: &self.env_action,
            obs: &s.obs,
            reward: s.reward,
            terminated: s.terminated,
            truncated: s.truncated,
        };
        stop |= on_event(&ev).is_break();

        if self.trains_after(t) {
            let iterations = self.cfg.updates_per_step as u64 * self.cfg.update_every;
            for _ in 0..iterations {
                let stats = self.agent.update(&self.replay);
                let ev = Event::Update { step: self.step, iteration: self.agent.iterations(), stats: &stats };
                stop |= on_event(&ev).is_break();
            }
        }

        if s.terminated || s.truncated {
            let ev = Event::EpisodeEnd {
                step: self.step,
                episode: self.episode,
                ret: self.current.ret,
                length: self.current.length,
            };
            self.episode += 1;
            self.current = EpisodeState::default();
            stop |= on_event(&ev).is_break();
        } else {
            self.current.obs = Some(next_obs);
        }

        if self.cfg.eval_every > 0 && self.step.is_multiple_of(self.cfg.eval_every) {
            // A critic gone NaN can leave the actor finite (GAC's keeps no candidate and stops
            // learning), so the actions alone would not say it; the evaluations are where to look.
            self.check_finite()?;
            let result = self.evaluate(self.cfg.eval_episodes)?;
            stop |= on_event(&Event::Eval { step: self.step, result: &result }).is_break();
        }
        Ok(stop)
    }

    fn training_error(&self, call: &'static str, source: EnvError) -> TrainError {
        TrainError::Env { env: self.env.id().to_string(), role: EnvRole::Training, call, step: self.step, source }
    }

    /// `episodes` episodes of the deterministic policy on the evaluation env, episode `i` reset
    /// with [`Trainer::eval_reset_seed`]`(i)`. Touches neither the training env nor any
    /// counter, so evaluating does not change the training run. An episode that passes
    /// `eval_max_episode_steps` without ending is an error ([`TrainError::EndlessEpisode`]), not
    /// a loop that never returns.
    pub fn evaluate(&mut self, episodes: usize) -> Result<EvalResult, TrainError> {
        self.cfg.apply_compute();
        let Self { agent, action_space, cfg, step, eval_env, .. } = self;
        evaluate_policy(agent, action_space, cfg, *step, &mut **eval_env, episodes)
    }

    /// [`Trainer::evaluate`] on another env of the same task (a recording one, say): the same
    /// reset seeds, so the same episodes as the evaluations during training.
    pub fn evaluate_on(&mut self, env: &mut dyn Env, episodes: usize) -> Result<EvalResult, TrainError> {
        self.cfg.apply_compute();
        evaluate_policy(&mut self.agent, &self.action_space, &self.cfg, self.step, env, episodes)
    }
}

fn eval_reset_seed(seed: u64, i: u64) -> u64 {
    stream_seed(seed, Purpose::Eval, i, 0)
}

/// The body of [`Trainer::evaluate`]: `episodes` deterministic-policy episodes on `env`, episode
/// `i` reset with the evaluation seed `i` of `cfg.seed`; `step` is the training step, for errors.
fn evaluate_policy<A: Agent>(
    agent: &mut A,
    action_space: &BoxSpace,
    cfg: &TrainConfig,
    step: u64,
    env: &mut dyn Env,
    episodes: usize,
) -> Result<EvalResult, TrainError> {
    let ad = agent.act_dim();
    let mut unit = vec![0.0f32; ad];
    let mut action = vec![0.0f64; ad];
    let mut returns = Vec::with_capacity(episodes);
    let mut lengths = Vec::with_capacity(episodes);
    let limit = cfg.eval_max_episode_steps;
    for i in 0..episodes {
        let failed = |env: &dyn Env, call: &'static str, source: EnvError| TrainError::Env {
            env: env.id().to_string(),
            role: EnvRole::Evaluation { episode: i, episodes },
            call,
            step,
            source,
        };
        let seed = eval_reset_seed(cfg.seed, i as u64);
        let first = env.reset(Some(seed)).map_err(|e| failed(&*env, "reset", e))?;
        let mut obs = to_f32(&first);
        let (mut ret, mut len) = (0.0, 0u64);
        loop {
            if len >= limit {
                return Err(TrainError::EndlessEpisode { env: env.id().to_string(), limit, step });
            }
            agent.predict(&obs, 1, true, &mut unit);
            action_space.from_unit(&unit, &mut action);
            let s = env.step(&action).map_err(|e| failed(&*env, "step", e))?;
            ret += s.reward;
            len += 1;
            if s.terminated || s.truncated {
                break;
            }
            obs = to_f32(&s.obs);
        }
        returns.push(ret);
        lengths.push(len);
    }
    let mean_return = if episodes == 0 { f64::NAN } else { returns.iter().sum::<f64>() / episodes as f64 };
    Ok(EvalResult { mean_return, returns, lengths })
}
