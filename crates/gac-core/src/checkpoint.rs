//! One safetensors file holds everything a run needs to continue bit-identically: the agent
//! (networks, targets, Adam moments, iteration counter), the replay buffer's contents in slot
//! order, the trainer's counters and the whole [`Config`] as TOML.
//!
//! Because every random number is keyed by counters ([`crate::rng`]), no generator state is
//! saved. The one thing counters cannot give back is the state of an env in the middle of an
//! episode, since [`Env`] has no snapshot. A checkpoint taken mid-episode is resumed by
//! *replaying* the episode so far: reset with the episode's seed, then step with the actions
//! stored in replay, checking every observation and reward against the stored ones. That is
//! exact for envs that are deterministic given their reset seed and actions (the pure-Rust envs,
//! MuJoCo); for any other env the check fails with a clear error, and checkpoints should then be
//! taken at episode boundaries ([`crate::trainer::Event::EpisodeEnd`], where a Ctrl-C handler can
//! break [`Trainer::run`]).
//!
//! Files are written atomically ([`gac_nn::io::atomic_write`]): a crash while saving leaves the
//! previous checkpoint intact, and the new file replaces it only once it has read back whole.
//! Each carries a checksum of its tensors and metadata ([`gac_nn::io::CHECKSUM_KEY`]), so a
//! damaged file (a flipped bit, a partial copy, an edit) is refused on load; a truncated or corrupt
//! file is an error naming the file, never a panic (`tests/checkpoint_fuzz.rs` mutates files
//! thousands of ways to hold that). Checkpoints from before checksums load without the check
//! ([`Checkpoint::has_checksum`]).

use std::fmt;
use std::path::Path;

use gac_nn::io::{TensorFile, TensorWriter};
use gac_nn::NnError;

use crate::agent::Agent;
use crate::config::{Config, ConfigError};
use crate::env::{Env, EnvError};
use crate::replay::ReplayBuffer;
use crate::trainer::{EpisodeState, TrainError, Trainer};

/// Written into every checkpoint; a file without it is not a gac checkpoint. Version 2 files
/// carry a checksum and are refused without one (a removed checksum is damage too).
pub const FORMAT: &str = "gac-checkpoint-v2";
/// The format before checksums: still loaded, unchecked ([`Checkpoint::has_checksum`]).
pub const FORMAT_V1: &str = "gac-checkpoint-v1";

/// Why a checkpoint could not be written or used.
#[derive(Debug)]
pub enum CheckpointError {
    /// Reading or writing the file, or a tensor in it (truncated, corrupt, wrong shape, ...).
    File(NnError),
    /// A readable safetensors file that is not a usable checkpoint, or one that does not fit the
    /// agent and envs it is being restored into.
    Invalid {
        path: String,
        message: String,
    },
    /// The stored config does not parse or validate.
    Config {
        path: String,
        source: ConfigError,
    },
    /// Rebuilding the trainer or replaying the episode in progress failed in the env.
    Env {
        path: String,
        source: EnvError,
    },
    Train {
        path: String,
        source: Box<TrainError>,
    },
}

impl fmt::Display for CheckpointError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CheckpointError::File(e) => write!(f, "checkpoint {e}"),
            CheckpointError::Invalid { path, message } => write!(f, "checkpoint {path}: {message}"),
            CheckpointError::Config { path, source } => write!(f, "checkpoint {path}: stored config: {source}"),
            CheckpointError::Env { path, source } => write!(f, "checkpoint {path}: replaying the episode: {source}"),
            CheckpointError::Train { path, source } => write!(f, "checkpoint {path}: {source}"),
        }
    }
}

impl std::error::Error for CheckpointError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            CheckpointError::File(e) => Some(e),
            CheckpointError::Config { source, .. } => Some(source),
            CheckpointError::Env { source, .. } => Some(source),
            CheckpointError::Train { source, .. } => Some(source.as_ref()),
            CheckpointError::Invalid { .. } => None,
        }
    }
}

impl From<NnError> for CheckpointError {
    fn from(e: NnError) -> Self {
        CheckpointError::File(e)
    }
}

/// Writes `trainer` and `config` to `path` atomically. The stored config's `train` section is
/// the trainer's own [`crate::config::TrainConfig`], since that is what its counters and
/// replay buffer mean; the other sections come from `config`.
pub fn save<A: Agent>(path: &Path, trainer: &Trainer<A>, config: &Config) -> Result<(), CheckpointError> {
    save_with(path, trainer, config, Contents::Everything)
}

/// What a checkpoint holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Contents {
    /// Everything, for a bit-identical continuation.
    Everything,
    /// The agent (networks, optimiser state, counters) and config without the replay buffer or
    /// the episode in progress: a file for sharing or keeping a policy (the best one, say); the
    /// replay is most of a long run's checkpoint (108 MB of Hopper's 1M transitions). It loads like one; training from it starts a
    /// new episode with an empty replay buffer, so it continues, but not bit-identically.
    WeightsOnly,
}

/// [`save`] with a choice of [`Contents`].
pub fn save_with<A: Agent>(
    path: &Path,
    trainer: &Trainer<A>,
    config: &Config,
    contents: Contents,
) -> Result<(), CheckpointError> {
    let mut w = TensorWriter::new();
    let mut config = config.clone();
    config.train = trainer.config().clone();
    w.meta("format", FORMAT);
    w.meta("config", &config.to_toml());
    w.meta("trainer.algorithm", trainer.agent.name());
    w.meta("trainer.env_id", trainer.env().id());
    w.meta("trainer.eval_env_id", trainer.eval_env().id());
    w.meta("trainer.step", &trainer.step().to_string());
    w.meta("trainer.episode", &trainer.episode().to_string());
    let (ret, length) = match contents {
        Contents::Everything => trainer.episode_progress(),
        Contents::WeightsOnly => (0.0, 0),
    };
    // `{}` prints the shortest decimal that parses back to the same f64, so this is exact.
    w.meta("trainer.episode_return", &ret.to_string());
    w.meta("trainer.episode_length", &length.to_string());
    w.meta("trainer.weights_only", &(contents == Contents::WeightsOnly).to_string());
    trainer.agent.write_checkpoint("agent", &mut w);
    match contents {
        Contents::Everything => write_replay(&trainer.replay, &mut w),
        Contents::WeightsOnly => {
            let r = &trainer.replay;
            write_replay_rows(&mut w, r.capacity(), (r.obs_dim(), r.act_dim()), 0, [&[][..]; 5]);
        }
    }
    w.write(path)?;
    Ok(())
}

/// A checkpoint read and validated, before the agent and envs it restores into exist: the
/// caller reads [`Checkpoint::config`] to build them, then calls [`Checkpoint::restore`].
#[derive(Debug)]
pub struct Checkpoint {
    file: TensorFile,
    config: Config,
}

impl Checkpoint {
    pub fn open(path: &Path) -> Result<Self, CheckpointError> {
        Self::from_file(TensorFile::open(path)?)
    }

    /// A checkpoint's bytes, read elsewhere; `origin` names them in errors.
    pub fn from_bytes(origin: &str, bytes: Vec<u8>) -> Result<Self, CheckpointError> {
        Self::from_file(TensorFile::from_bytes(origin.to_string(), bytes)?)
    }

    fn from_file(file: TensorFile) -> Result<Self, CheckpointError> {
        let invalid = |message: String| CheckpointError::Invalid { path: file.path().to_string(), message };
        match file.meta("format") {
            Some(FORMAT) if !file.has_checksum() => {
                return Err(invalid(format!(
                    "a `{FORMAT}` checkpoint without its checksum (`{}`): the file was damaged or edited",
                    gac_nn::io::CHECKSUM_KEY
                )))
            }
            Some(FORMAT | FORMAT_V1) => {}
            Some(other) => return Err(invalid(format!("format `{other}` is neither `{FORMAT}` nor `{FORMAT_V1}`"))),
            None => return Err(invalid("no `format` metadata: a safetensors file, but not a gac checkpoint".into())),
        }
        let text = file.meta("config").ok_or_else(|| invalid("no `config` metadata".into()))?;
        let config =
            stored_config(text).map_err(|source| CheckpointError::Config { path: file.path().to_string(), source })?;
        Ok(Self { file, config })
    }

    /// Whether the file carried a checksum (which matched: a mismatch fails to open). Files
    /// written before gac had checksums (`gac-checkpoint-v1`) do not; callers say they were
    /// loaded unchecked.
    pub fn has_checksum(&self) -> bool {
        self.file.has_checksum()
    }

    /// The id of the training env it was saved with.
    pub fn env_id(&self) -> Result<&str, CheckpointError> {
        self.file.meta("trainer.env_id").ok_or_else(|| CheckpointError::Invalid {
            path: self.file.path().to_string(),
            message: "no `trainer.env_id` metadata".into(),
        })
    }

    /// The run's configuration, with the `train` section the trainer was saved with.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// Environment steps done when it was saved.
    pub fn step(&self) -> Result<u64, CheckpointError> {
        Ok(parse_meta(&self.file, "trainer.step")?)
    }

    pub fn path(&self) -> &str {
        self.file.path()
    }

    /// Builds a trainer from `agent` (freshly constructed from [`Checkpoint::config`]) and the
    /// envs, then overwrites its state with the checkpoint's. Refuses an agent of another
    /// algorithm or size, envs with another id, and a replay capacity that differs from the
    /// one saved.
    pub fn restore<A: Agent>(
        &self,
        agent: A,
        env: Box<dyn Env>,
        eval_env: Box<dyn Env>,
    ) -> Result<Trainer<A>, CheckpointError> {
        let f = &self.file;
        let path = f.path().to_string();
        let invalid = |message: String| CheckpointError::Invalid { path: path.clone(), message };
        let meta = |key: &str| f.meta(key).ok_or_else(|| invalid(format!("no `{key}` metadata")));
        if meta("trainer.algorithm")? != agent.name() {
            return Err(invalid(format!(
                "it holds a `{}` agent; cannot restore it into a `{}` agent",
                meta("trainer.algorithm")?,
                agent.name()
            )));
        }
        for (key, e) in [("trainer.env_id", &env), ("trainer.eval_env_id", &eval_env)] {
            if meta(key)? != e.id() {
                return Err(invalid(format!("it was saved with env `{}`, not `{}`", meta(key)?, e.id())));
            }
        }
        let mut trainer = Trainer::new(agent, env, eval_env, self.config.train.clone())
            .map_err(|source| CheckpointError::Train { path: path.clone(), source: Box::new(source) })?;
        trainer.agent.read_checkpoint("agent", f)?;
        trainer.replay = read_replay(f, trainer.replay.capacity(), trainer.agent.obs_dim(), trainer.agent.act_dim())?;
        let step: u64 = parse_meta(f, "trainer.step")?;
        let episode: u64 = parse_meta(f, "trainer.episode")?;
        let ret: f64 = parse_meta(f, "trainer.episode_return")?;
        let length: u64 = parse_meta(f, "trainer.episode_length")?;
        let current = if length == 0 {
            EpisodeState::default()
        } else {
            replay_episode(&mut trainer, episode, ret, length).map_err(|e| match e {
                Replayed::Env(source) => CheckpointError::Env { path: path.clone(), source },
                Replayed::Differs(message) => invalid(message),
            })?
        };
        trainer.set_counters(step, episode, current);
        Ok(trainer)
    }
}

/// [`Checkpoint::open`] then [`Checkpoint::restore`], for callers that already have the agent
/// and envs.
pub fn load<A: Agent>(
    path: &Path,
    agent: A,
    env: Box<dyn Env>,
    eval_env: Box<dyn Env>,
) -> Result<(Trainer<A>, Config), CheckpointError> {
    let ckpt = Checkpoint::open(path)?;
    let trainer = ckpt.restore(agent, env, eval_env)?;
    Ok((trainer, ckpt.config))
}

/// Refuses a checkpoint whose `<prefix>.algorithm` metadata is not `want` (`"td3"`), naming
/// what it holds, so that another agent's file fails by name rather than by a missing tensor.
pub fn expect_algorithm(f: &TensorFile, prefix: &str, want: &str) -> Result<(), NnError> {
    let have = f.meta(&gac_nn::param::prefixed(prefix, "algorithm"));
    if have == Some(want) {
        return Ok(());
    }
    Err(NnError::Invalid(format!(
        "{}: `{}` holds {} agent, not a {} agent",
        f.path(),
        prefix,
        have.map_or("no".to_string(), |a| format!("a `{a}`")),
        want.to_uppercase()
    )))
}

/// A metadata value parsed as `T`, with an error naming the file and the key; agents use it
/// for the counters they keep in checkpoint metadata.
pub fn parse_meta<T: std::str::FromStr>(f: &TensorFile, key: &str) -> Result<T, NnError>
where
    T::Err: std::fmt::Display,
{
    let text = f.meta(key).ok_or_else(|| NnError::MissingTensor { path: f.path().to_string(), name: key.into() })?;
    text.parse::<T>()
        .map_err(|e| NnError::Format { path: f.path().to_string(), message: format!("{key} = {text:?}: {e}") })
}

enum Replayed {
    Env(EnvError),
    Differs(String),
}

/// Brings the training env back to the middle of episode `episode` by resetting it with the
/// episode's seed and re-taking the episode's actions, which are the last `length` transitions
/// in replay; every observation and reward must match what was stored, bit for bit.
fn replay_episode<A: Agent>(
    trainer: &mut Trainer<A>,
    episode: u64,
    ret: f64,
    length: u64,
) -> Result<EpisodeState, Replayed> {
    let n = trainer.replay.len();
    let length_usize = usize::try_from(length).unwrap_or(usize::MAX);
    if length_usize > n {
        return Err(Replayed::Differs(format!(
            "the episode in progress has {length} steps but replay holds only {n} transitions, \
             so it cannot be replayed; checkpoint at an episode boundary instead"
        )));
    }
    let seed = trainer.train_reset_seed(episode);
    let space = trainer.env().action_space().clone();
    let id = trainer.env().id().to_string();
    let not_deterministic = |what: &str, i: usize| {
        Replayed::Differs(format!(
            "replaying the episode in progress on `{id}` gave a different {what} at step {i}: the env is not \
             deterministic given its reset seed and actions, so resume from a checkpoint taken at an episode \
             boundary instead"
        ))
    };
    let first = n - length_usize;
    let mut obs: Vec<f32> =
        trainer.env_mut().reset(Some(seed)).map_err(Replayed::Env)?.iter().map(|&v| v as f32).collect();
    let mut action = vec![0.0f64; space.dim()];
    let mut replayed_return = 0.0f64;
    for i in 0..length_usize {
        let t = trainer.replay.get(first + i);
        if obs != t.obs {
            return Err(not_deterministic("observation", i));
        }
        space.from_unit(t.action, &mut action);
        let (stored_reward, stored_next, stored_terminated) = (t.reward, t.next_obs.to_vec(), t.terminated);
        let s = trainer.env_mut().step(&action).map_err(Replayed::Env)?;
        obs = s.obs.iter().map(|&v| v as f32).collect();
        if s.reward as f32 != stored_reward || obs != stored_next {
            return Err(not_deterministic("transition", i));
        }
        if s.terminated || s.truncated || stored_terminated {
            return Err(not_deterministic("episode end", i));
        }
        replayed_return += s.reward;
    }
    if replayed_return.to_bits() != ret.to_bits() {
        return Err(not_deterministic("return", length_usize));
    }
    Ok(EpisodeState { obs: Some(obs), ret, length })
}

/// Tensors `replay.{obs,action,reward,next_obs,terminated}` hold the `len` stored slots in slot
/// order (not insertion order: sampling draws slot indices, so the layout must come back
/// exactly); metadata `replay.{capacity,len,next}`.
fn write_replay(replay: &ReplayBuffer, w: &mut TensorWriter) {
    let (len, cap) = (replay.len(), replay.capacity());
    let (od, ad) = (replay.obs_dim(), replay.act_dim());
    let next = replay_next_slot(replay);
    let (mut obs, mut action, mut next_obs) =
        (Vec::with_capacity(len * od), Vec::with_capacity(len * ad), Vec::with_capacity(len * od));
    let (mut reward, mut terminated) = (Vec::with_capacity(len), Vec::with_capacity(len));
    for slot in 0..len {
        let t = replay.get(if replay.is_full() { (slot + cap - next) % cap } else { slot });
        obs.extend_from_slice(t.obs);
        action.extend_from_slice(t.action);
        reward.push(t.reward);
        next_obs.extend_from_slice(t.next_obs);
        terminated.push(if t.terminated { 1.0f32 } else { 0.0 });
    }
    write_replay_rows(w, cap, (od, ad), next, [&obs, &action, &reward, &next_obs, &terminated]);
}

/// The replay's tensors (rows in slot order: obs, action, reward, next_obs, terminated) and sizes.
fn write_replay_rows(w: &mut TensorWriter, cap: usize, (od, ad): (usize, usize), next: usize, rows: [&[f32]; 5]) {
    let [obs, action, reward, next_obs, terminated] = rows;
    let len = reward.len();
    w.add("replay.obs", &[len, od], obs);
    w.add("replay.action", &[len, ad], action);
    w.add("replay.reward", &[len], reward);
    w.add("replay.next_obs", &[len, od], next_obs);
    w.add("replay.terminated", &[len], terminated);
    w.meta("replay.capacity", &cap.to_string());
    w.meta("replay.len", &len.to_string());
    w.meta("replay.next", &next.to_string());
}

fn read_replay(f: &TensorFile, capacity: usize, od: usize, ad: usize) -> Result<ReplayBuffer, CheckpointError> {
    let invalid = |message: String| CheckpointError::Invalid { path: f.path().to_string(), message };
    let cap: usize = parse_meta(f, "replay.capacity")?;
    let len: usize = parse_meta(f, "replay.len")?;
    let next: usize = parse_meta(f, "replay.next")?;
    if cap != capacity {
        return Err(invalid(format!("replay capacity is {cap}, the config asks for {capacity}")));
    }
    if len > cap || next >= cap || (len < cap && next != len) {
        return Err(invalid(format!("replay len {len} / next {next} are inconsistent with capacity {cap}")));
    }
    let obs = f.get::<f32>("replay.obs", Some(&[len, od]))?;
    let action = f.get::<f32>("replay.action", Some(&[len, ad]))?;
    let reward = f.get::<f32>("replay.reward", Some(&[len]))?;
    let next_obs = f.get::<f32>("replay.next_obs", Some(&[len, od]))?;
    let terminated = f.get::<f32>("replay.terminated", Some(&[len]))?;
    let mut rb = ReplayBuffer::new(cap, od, ad).map_err(|e| invalid(e.to_string()))?;
    let push = |rb: &mut ReplayBuffer, s: usize| {
        rb.push(
            &obs[s * od..(s + 1) * od],
            &action[s * ad..(s + 1) * ad],
            reward[s],
            &next_obs[s * od..(s + 1) * od],
            terminated[s] != 0.0,
        )
    };
    // Pushing slots in order fills slots 0..len; a full ring then has its write position at 0,
    // and pushing slots 0..next once more (the same data) moves it to `next` without changing
    // any slot.
    for s in 0..len {
        push(&mut rb, s);
    }
    if len == cap {
        for s in 0..next {
            push(&mut rb, s);
        }
    }
    Ok(rb)
}

/// The ring's write position, which [`ReplayBuffer`]'s public API does not expose. It is read
/// from the buffer's serde form, whose fields `capacity, obs_dim, act_dim, len, next` come
/// before the data: serialisation is cut off as soon as `next` has been written, so this costs
/// a few dozen bytes whatever the buffer's size. A `next_slot()` accessor on the buffer would
/// replace this.
fn replay_next_slot(replay: &ReplayBuffer) -> usize {
    replay.next_slot()
}

/// The config stored in a checkpoint. A field the checkpoint lacks was added after it was
/// written: it takes the value that continues the run as it started, not today's default, where
/// the two can differ: `train.precision` f32 (every product ran in f32 then) and
/// `gac.eval_policy` median (the only evaluation then). The other fields added since
/// (`learning_starts`, `update_every`, `critic_clip_joint`) default to the old behaviour.
fn stored_config(text: &str) -> Result<Config, ConfigError> {
    let mut config = Config::from_toml(text)?;
    let table = text.parse::<toml::Table>().ok();
    let has = |section: &str, field: &str| {
        table.as_ref().is_some_and(|t| t.get(section).and_then(|s| s.get(field)).is_some())
    };
    if !has("train", "precision") {
        config.train.precision = crate::config::Precision::F32;
    }
    if !has("gac", "eval_policy") {
        config.gac.eval_policy = crate::config::EvalPolicy::Median;
    }
    Ok(config)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoints_written_before_the_precision_field_resume_in_f32() {
        use crate::config::{Precision, TrainConfig};
        let mut c = Config::fast();
        c.train.precision = Precision::Bf16;
        let with = c.to_toml();
        assert_eq!(stored_config(&with).unwrap().train.precision, Precision::Bf16);
        c.train.precision = Precision::F32;
        assert_eq!(stored_config(&c.to_toml()).unwrap().train.precision, Precision::F32);
        let without: String = with.lines().filter(|l| !l.starts_with("precision")).map(|l| format!("{l}\n")).collect();
        assert_ne!(without, with, "the test removed the field");
        // Today's default is f32 too, so this holds with or without the rule; it is the rule's
        // contract for when the default changes again.
        assert_eq!(TrainConfig::default().precision, Precision::F32);
        assert_eq!(stored_config(&without).unwrap().train.precision, Precision::F32);
    }

    #[test]
    fn checkpoints_written_before_the_eval_policy_field_evaluate_the_median() {
        use crate::config::EvalPolicy;
        let mut c = Config::reference();
        assert_eq!(c.gac.eval_policy, EvalPolicy::Sample);
        let with = c.to_toml();
        assert_eq!(stored_config(&with).unwrap().gac.eval_policy, EvalPolicy::Sample);
        let without: String =
            with.lines().filter(|l| !l.starts_with("eval_policy")).map(|l| format!("{l}\n")).collect();
        assert_ne!(without, with, "the test removed the field");
        assert_eq!(stored_config(&without).unwrap().gac.eval_policy, EvalPolicy::Median);
        c.gac.eval_policy = EvalPolicy::BestOfN;
        assert_eq!(stored_config(&c.to_toml()).unwrap().gac.eval_policy, EvalPolicy::BestOfN);
    }

    #[test]
    fn next_slot_and_slots_round_trip() {
        for (cap, pushes) in [(5usize, 0usize), (5, 3), (5, 5), (5, 7), (5, 13), (1000, 12345)] {
            let mut rb = ReplayBuffer::new(cap, 2, 1).unwrap();
            for k in 0..pushes {
                let x = k as f32;
                rb.push(&[x, -x], &[x * 0.5], x, &[x + 1.0, 0.0], k % 4 == 0);
            }
            let next = replay_next_slot(&rb);
            assert_eq!(next, pushes % cap);
            let mut w = TensorWriter::new();
            write_replay(&rb, &mut w);
            let f = TensorFile::from_bytes("mem".into(), w.to_bytes().unwrap()).unwrap();
            let back = read_replay(&f, cap, 2, 1).unwrap();
            assert_eq!(replay_next_slot(&back), next);
            assert_eq!(back.len(), rb.len());
            for i in 0..rb.len() {
                assert_eq!(back.get(i), rb.get(i));
            }
            // Same slots: a seeded draw gives the same batch.
            if !rb.is_empty() {
                let (mut a, mut b) = (crate::replay::Batch::default(), crate::replay::Batch::default());
                rb.sample(&mut crate::rng::stream(1, crate::rng::Purpose::Replay, 0, 0), 64, &mut a);
                back.sample(&mut crate::rng::stream(1, crate::rng::Purpose::Replay, 0, 0), 64, &mut b);
                assert_eq!(a.obs, b.obs);
                assert_eq!(a.reward, b.reward);
            }
        }
    }
}
