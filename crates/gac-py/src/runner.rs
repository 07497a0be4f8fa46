//! The training program behind `examples/hopper.rs` and `gac.run` in Python (feature `runner`):
//! GAC, TD3 or SAC on a gymnasium environment through the bridge, or on a pure-Rust env, with a
//! progress bar, a CSV log, a learning-curve PNG, a checkpoint at every evaluation, interrupt
//! handling and bit-identical `--resume`.
//!
//! One program, two front ends ([`Frontend`]): the command line (feature `cli`: embeds and
//! provisions Python, Ctrl-C through the `ctrlc` crate) and the Python module (feature `python`:
//! Python is already running, KeyboardInterrupt through Python's own signal handling). Both write
//! the same files with the same meaning, so a run started by one can be resumed by the other.
//!
//! Files under `--out` (default `runs/<env>-<algo>-<seed>`):
//! - `config.toml`: the run's whole configuration;
//! - `progress.csv`: one row per training episode (its return and length, the mean of each
//!   update statistic over the episode's updates) and one per evaluation (`eval_return`), with
//!   `step`, `steps_per_s` (since the previous row) and `wall_clock_s` (across resumes);
//!   the statistic columns carry the agent's own `UpdateStats` names;
//! - `curve.png`: training-episode returns and evaluation returns against steps, redrawn after
//!   each evaluation;
//! - `checkpoint.safetensors`: everything needed to continue exactly (`gac_core::checkpoint`),
//!   written atomically after each evaluation, on Ctrl-C and at the end;
//! - `runtime.toml`: one `[[session]]` per start (the first and each resume) with what ran, which
//!   the config cannot say: the precision the products really ran in (`precision_effective`:
//!   bf16 falls back to f32 where AMX is unavailable, `amx` says why), the product threads, the
//!   gac version, the step it started from, and the CPU with the instruction set the kernels
//!   dispatched to (results are bit-identical only on the same one; a resume on another warns).
//!
//! - `DIVERGED`, only when the agent diverged: its action came out non-finite, or at an
//!   evaluation one of its tensors (`step`, the training step it was found at, and `message`,
//!   which says which); the checkpoint is the last sound evaluation's, and
//!   a resume on the same binary and CPU diverges again at the same step. The command line exits
//!   with status 3 ([`DIVERGED_STATUS`]), so that a grid can tell the agent's failure from the
//!   program's. A later start in the folder removes a stale one.
//!
//! Ctrl-C once: stop at the end of the current episode, save, exit with status 130. Twice: stop
//! after the current step (a mid-episode checkpoint, which resume replays exactly). Three times:
//! exit at once without saving. (The Python front end keeps the same three levels.)

use std::fmt;
use std::fs::File;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
#[cfg(feature = "cli")]
use std::process::ExitCode;
#[cfg(feature = "cli")]
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use clap::{Parser, ValueEnum};
use gac_core::agent::Agent;
use gac_core::checkpoint::{self, Checkpoint};
use gac_core::config::{Algorithm, Config, Precision};
use gac_core::env::Env;
use gac_core::gac::Gac;
use gac_core::replay::ReplayBuffer;
use gac_core::sac::Sac;
use gac_core::td3::Td3;
use gac_core::trainer::{EvalResult, Event, Trainer};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::overrides::{self, Override};

/// Train GAC (or TD3, or SAC) on a gymnasium MuJoCo task through the Python bridge, or on a pure-Rust
/// environment. Defaults: GAC, the `fast` preset, Hopper-v5, 1,000,000 steps (the paper's
/// budget), seed 0, evaluation every 5000 steps over 10 episodes.
#[derive(Parser, Debug, Clone, Default)]
#[command(name = "hopper", version)]
pub struct Args {
    /// Environment: a gymnasium id with Box spaces (Hopper-v5, Walker2d-v5, HalfCheetah-v5, Ant-v5,
    /// Humanoid-v5, Swimmer-v5, InvertedPendulum-v5, ...) or a pure-Rust one (Pendulum-v1, ...)
    /// [default: Hopper-v5; on --resume, the checkpoint's]
    #[arg(long)]
    pub env: Option<String>,
    /// The env's constructor arguments as a JSON object, `gymnasium.make(env, **kwargs)`:
    /// '{"ctrl_cost_weight": 0.1}'; stored in the config (train.env_kwargs), so --resume
    /// makes the same env [default: the config's, none]
    #[arg(long, value_name = "JSON")]
    pub env_kwargs: Option<String>,
    /// Algorithm [default: gac]
    #[arg(long, value_enum)]
    pub algo: Option<AlgoArg>,
    /// Configuration preset: `paper` (the paper's text, f32), `reference` (the authors' code as
    /// it runs), `fast` (the paper at a fraction of the cost); `paper` and `fast` take the
    /// env's per-task settings (Walker2d-v5: `paper-walker2d`), or name a task themselves
    /// (`paper-halfcheetah`) [default: fast]
    #[arg(long, conflicts_with = "config")]
    pub preset: Option<String>,
    /// A TOML configuration file (as written to <out>/config.toml), instead of a preset.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Environment steps in total [default: 1000000, or the config's train.total_steps]
    #[arg(long)]
    pub steps: Option<u64>,
    /// Seed of everything: networks, exploration, replay sampling, environment resets [default: 0]
    #[arg(long)]
    pub seed: Option<u64>,
    /// Threads for products and the sampler (0: all cores) [default: the config's, 0]
    #[arg(long)]
    pub threads: Option<usize>,
    /// Operands of the matrix products: f32, or bf16 on AMX tiles (f32 where the CPU has none,
    /// with a notice) [default: the config's train.precision, f32]
    #[arg(long)]
    pub precision: Option<Precision>,
    /// Output folder [default: runs/<env>-<algo>-<seed>]
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue bit-identically from <out>/checkpoint.safetensors (its config, env and seed).
    #[arg(long)]
    pub resume: bool,
    /// Evaluate (and checkpoint) every this many steps [default: 5000]
    #[arg(long)]
    pub eval_every: Option<u64>,
    /// Evaluation episodes, with seeds distinct from training [default: 10]
    #[arg(long)]
    pub eval_episodes: Option<usize>,
    /// Write no TensorBoard event files (by default they go to <out>/tensorboard, with CleanRL's
    /// names: charts/episodic_return, eval/mean_return, losses/critic_loss, ...)
    #[arg(long)]
    pub no_tensorboard: bool,
    /// Once training is done, record this many evaluation episodes (the evaluations' seeds) of
    /// the latest and of the best policy as MP4 under <out>/videos/{latest,best}/, with
    /// gymnasium's RecordVideo (offscreen: MUJOCO_GL=egl unless set; installs moviepy into the
    /// project's venv on first use); `--resume --video N` on a finished run records without
    /// training
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub video: usize,
    /// Uniform-random steps before the policy acts and, unless the config's
    /// train.learning_starts says otherwise, learning starts [default: the preset's, 10000]
    #[arg(long)]
    pub warmup: Option<u64>,
    /// A config field set by name, on top of the preset or the --config file and before the
    /// other flags: `--set gac.actor_lr=1e-4 --set batch_size=128` (a bare name is the
    /// algorithm's own field, then train's). The value is JSON (`null` for none, `true`), else a
    /// string (`--set target=uniform`); stored in config.toml, so --resume takes none. The Python
    /// front end's `config=dict(...)`.
    #[arg(long = "set", value_name = "NAME=VALUE", value_parser = overrides::parse_assignment)]
    pub overrides: Vec<Override>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum AlgoArg {
    Gac,
    Td3,
    Sac,
}

impl From<AlgoArg> for Algorithm {
    fn from(a: AlgoArg) -> Self {
        match a {
            AlgoArg::Gac => Algorithm::Gac,
            AlgoArg::Td3 => Algorithm::Td3,
            AlgoArg::Sac => Algorithm::Sac,
        }
    }
}

pub fn algo_name(a: Algorithm) -> &'static str {
    match a {
        Algorithm::Gac => "gac",
        Algorithm::Td3 => "td3",
        Algorithm::Sac => "sac",
    }
}

pub const DEFAULT_ENV: &str = "Hopper-v5";
pub const CHECKPOINT: &str = "checkpoint.safetensors";
pub const CSV: &str = "progress.csv";
pub const CURVE: &str = "curve.png";
/// The policy of the best evaluation so far, without the replay buffer (SB3's EvalCallback's
/// best model): `gac.GAC.load(<out>/best.safetensors)` for `predict`.
pub const BEST: &str = "best.safetensors";
/// TensorBoard's folder under `--out`: `tensorboard --logdir <out>/tensorboard`.
pub const TENSORBOARD: &str = "tensorboard";
/// What each session of the run really ran with (see the module docs).
pub const RUNTIME: &str = "runtime.toml";
/// The log's partial sums of the episode in progress at the last checkpoint, so that a resumed
/// run writes the same CSV rows as an uninterrupted one.
pub const LOG_STATE: &str = "progress.state";

/// Exit status after Ctrl-C (128 + SIGINT), checkpoint saved.
pub const INTERRUPTED: u8 = 130;

/// Written under `--out` when the agent diverged (see the module docs).
pub const DIVERGED: &str = "DIVERGED";

/// Exit status when the agent diverged ([`DIVERGED`] written); any other failure exits with 1.
pub const DIVERGED_STATUS: u8 = 3;

/// Parses the command line and runs; for `fn main`.
#[cfg(feature = "cli")]
pub fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(Outcome::Finished { .. }) => ExitCode::SUCCESS,
        Ok(Outcome::Interrupted { .. }) => ExitCode::from(INTERRUPTED),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(e.exit_status())
        }
    }
}

/// How far the user has asked a run to stop; the levels only go up during a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Interrupt {
    None,
    /// Stop at the end of the current episode (a checkpoint that needs no replay).
    AtEpisodeEnd,
    /// Stop after the current environment step.
    Now,
}

/// What differs between the command line and the Python module around the one training program.
pub trait Frontend {
    /// Makes Python ready before the first gymnasium env is made (the command line provisions
    /// and starts it; in the Python module it is running already).
    fn prepare_python(&mut self) -> Result<(), String>;
    /// An env by id with the config's constructor arguments (pure-Rust ids first, then
    /// gymnasium), wrapped in `Checked`.
    fn make_env(&mut self, id: &str, kwargs: &toml::Table) -> Result<Box<dyn Env>, String>;
    /// Polled after every update and at every episode end; must be cheap when nothing happened.
    fn interrupt(&mut self, at_episode_end: bool) -> Interrupt;
    /// After each evaluation (logged and plotted); a stop request is honoured like an interrupt,
    /// after the evaluation's checkpoint.
    fn on_eval(&mut self, _step: u64, _result: &EvalResult) -> Interrupt {
        Interrupt::None
    }
    /// Where the progress bar draws (hidden for none).
    fn progress_target(&mut self) -> ProgressDrawTarget;
    /// After the bar's last draw, before the run's closing lines.
    fn progress_finished(&mut self) {}
    /// A line for the user (evaluations, warnings, the summary), where the bar draws.
    fn say(&self, line: &str) {
        eprintln!("{line}");
    }
    /// Once the run's output folder exists, before training.
    fn on_start(&mut self, _out: &Path, _env_id: &str, _config: &Config) {}
}

/// Why a run did not start or did not finish.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum RunError {
    /// The request contradicts itself or the files under `--out` (nothing was trained).
    Usage(String),
    /// An env returned values that break its contract (a NaN, a wrong shape, a malformed
    /// result); Python raises it as `ValueError`.
    BadEnv(String),
    /// Making envs, training, or writing files failed.
    Failed(String),
    /// The agent diverged (a non-finite action or tensor) at training step `step`; [`DIVERGED`]
    /// is written.
    Diverged { step: u64, message: String },
}

impl RunError {
    /// The command line's exit status: [`DIVERGED_STATUS`] when the agent diverged, else 1.
    pub fn exit_status(&self) -> u8 {
        match self {
            RunError::Diverged { .. } => DIVERGED_STATUS,
            _ => 1,
        }
    }
}

impl fmt::Display for RunError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RunError::Usage(m) | RunError::BadEnv(m) | RunError::Failed(m) | RunError::Diverged { message: m, .. } => {
                f.write_str(m)
            }
        }
    }
}

impl From<String> for RunError {
    fn from(m: String) -> Self {
        RunError::Failed(m)
    }
}

/// How a run ended (errors aside).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// The step target was reached; the checkpoint holds the final state.
    Finished { step: u64 },
    /// Stopped by Ctrl-C; the checkpoint holds the state at `step`.
    Interrupted { step: u64 },
}

/// Everything a run needs, resolved from the flags or the checkpoint.
struct Plan {
    env_id: String,
    config: Config,
    out: PathBuf,
    until: u64,
    resume: Option<Checkpoint>,
    no_tensorboard: bool,
    video: usize,
    /// Lines for the user found while planning, said once the frontend is ready.
    notices: Vec<String>,
}

fn plan(args: &Args) -> Result<Plan, String> {
    let default_out =
        |env: &str, algo: Algorithm, seed: u64| PathBuf::from("runs").join(format!("{env}-{}-{seed}", algo_name(algo)));
    if args.resume {
        let given: Vec<&str> = [
            ("--preset", args.preset.is_some()),
            ("--config", args.config.is_some()),
            ("--eval-every", args.eval_every.is_some()),
            ("--eval-episodes", args.eval_episodes.is_some()),
            ("--warmup", args.warmup.is_some()),
            ("--env-kwargs", args.env_kwargs.is_some()),
            ("--set (config overrides)", !args.overrides.is_empty()),
        ]
        .into_iter()
        .filter_map(|(name, set)| set.then_some(name))
        .collect();
        if !given.is_empty() {
            return Err(format!(
                "--resume continues the checkpoint's run exactly, with its stored configuration, so {} cannot be \
                 given; --steps sets a new target",
                given.join(", ")
            ));
        }
        let env = args.env.clone().unwrap_or_else(|| DEFAULT_ENV.to_string());
        let algo = args.algo.map_or(Algorithm::Gac, Algorithm::from);
        let out = args.out.clone().unwrap_or_else(|| default_out(&env, algo, args.seed.unwrap_or(0)));
        let path = out.join(CHECKPOINT);
        if !path.exists() {
            return Err(format!("--resume: there is no checkpoint at {} (pass the run's --out)", path.display()));
        }
        // Resumed on the same binary and CPU it diverges again at the same step; elsewhere it may
        // not, which would make one trial two runs. Deleting the record is the user's choice.
        if let Ok(record) = std::fs::read_to_string(out.join(DIVERGED)) {
            let step = record.parse::<toml::Table>().ok().and_then(|t| t.get("step").and_then(|v| v.as_integer()));
            return Err(format!(
                "--resume: this run's agent diverged{} ({}); delete that file to resume from the last checkpoint \
                 anyway",
                step.map_or(String::new(), |s| format!(" at step {s}")),
                out.join(DIVERGED).display()
            ));
        }
        let ckpt = Checkpoint::open(&path).map_err(|e| e.to_string())?;
        let mut notices = Vec::new();
        if !ckpt.has_checksum() {
            notices.push(format!(
                "gac: notice: {} has no checksum (written before gac had them); loaded unchecked",
                path.display()
            ));
        }
        let saved_env = ckpt.env_id().map_err(|e| e.to_string())?.to_string();
        let mut config = ckpt.config().clone();
        let mismatch = |flag: &str, given: String, saved: String| {
            Err(format!("{flag} {given}: the checkpoint in {} has {saved}", out.display()))
        };
        if args.env.as_ref().is_some_and(|e| *e != saved_env) {
            return mismatch("--env", env, saved_env);
        }
        if args.algo.is_some_and(|a| Algorithm::from(a) != config.algorithm) {
            return mismatch("--algo", algo_name(algo).into(), algo_name(config.algorithm).into());
        }
        if args.seed.is_some_and(|s| s != config.train.seed) {
            return mismatch("--seed", args.seed.unwrap_or(0).to_string(), config.train.seed.to_string());
        }
        // Unlike threads, precision changes the numbers: a resumed run keeps the checkpoint's.
        if let Some(p) = args.precision.filter(|&p| p != config.train.precision) {
            return mismatch("--precision", p.to_string(), format!("precision {}", config.train.precision));
        }
        // Threads change how fast, not what: products and the sampler split into fixed blocks,
        // so the numbers do not depend on the count (the tests check 1 against 2 threads).
        if let Some(n) = args.threads {
            config.train.threads = n;
        }
        let until = args.steps.unwrap_or(config.train.total_steps);
        return Ok(Plan {
            env_id: saved_env,
            config,
            out,
            until,
            resume: Some(ckpt),
            no_tensorboard: args.no_tensorboard,
            video: args.video,
            notices,
        });
    }

    let env_id = args.env.clone().unwrap_or_else(|| DEFAULT_ENV.to_string());
    let mut config = match (&args.config, &args.preset) {
        (Some(path), _) => Config::load(path).map_err(|e| e.to_string())?,
        (None, preset) => {
            Config::preset_for(preset.as_deref().unwrap_or("fast"), Some(&env_id)).map_err(|e| e.to_string())?
        }
    };
    if let Some(a) = args.algo {
        config.algorithm = a.into();
    }
    overrides::apply(&mut config, &args.overrides)?;
    let t = &mut config.train;
    if let Some(s) = args.steps {
        t.total_steps = s;
    }
    if let Some(s) = args.seed {
        t.seed = s;
    }
    if let Some(n) = args.threads {
        t.threads = n;
    }
    if let Some(p) = args.precision {
        t.precision = p;
    }
    if let Some(n) = args.eval_every {
        t.eval_every = n;
    }
    if let Some(n) = args.eval_episodes {
        t.eval_episodes = n;
    }
    if let Some(n) = args.warmup {
        t.warmup_steps = n;
    }
    if let Some(json) = &args.env_kwargs {
        t.env_kwargs = parse_env_kwargs(json)?;
    }
    config.validate().map_err(|e| e.to_string())?;
    let out = args.out.clone().unwrap_or_else(|| default_out(&env_id, config.algorithm, config.train.seed));
    if out.join(CHECKPOINT).exists() {
        return Err(format!(
            "{} already holds a run's checkpoint: continue it with --resume --out {0}, or choose another --out",
            out.display()
        ));
    }
    let until = config.train.total_steps;
    Ok(Plan {
        env_id,
        config,
        out,
        until,
        resume: None,
        no_tensorboard: args.no_tensorboard,
        video: args.video,
        notices: Vec::new(),
    })
}

/// `--env-kwargs`: a JSON object, as a config table (JSON's null has no TOML counterpart).
pub fn parse_env_kwargs(json: &str) -> Result<toml::Table, String> {
    let value: serde_json::Value =
        serde_json::from_str(json).map_err(|e| format!("--env-kwargs {json:?} is not valid JSON: {e}"))?;
    if !value.is_object() {
        return Err(format!(
            "--env-kwargs {json:?}: expected a JSON object of keyword arguments, like '{{\"ctrl_cost_weight\": 0.1}}'"
        ));
    }
    serde_json::from_value(value)
        .map_err(|e| format!("--env-kwargs {json:?}: {e} (null is not allowed: leave the argument out)"))
}

/// Runs the whole program from the command line; `Err` is a message for the user.
#[cfg(feature = "cli")]
pub fn run(args: &Args) -> Result<Outcome, RunError> {
    run_with(args, &mut Cli { video: args.video > 0 })
}

/// The command line's front end: embedded Python, Ctrl-C through the `ctrlc` crate.
#[cfg(feature = "cli")]
struct Cli {
    /// `--video`: the venv needs the video packages too.
    video: bool,
}

#[cfg(feature = "cli")]
impl Frontend for Cli {
    fn prepare_python(&mut self) -> Result<(), String> {
        crate::embed::reexec_if_wrong_libpython().map_err(|e| e.to_string())?;
        let interp = crate::setup().map_err(|e| e.to_string())?;
        eprintln!("gac: Python {} at {}", interp.version, interp.executable);
        if self.video {
            let dir = crate::provision::default_venv_dir();
            crate::provision::ensure_extra(&dir, crate::provision::VIDEO_REQUIREMENTS).map_err(|e| e.to_string())?;
        }
        Ok(())
    }

    fn make_env(&mut self, id: &str, kwargs: &toml::Table) -> Result<Box<dyn Env>, String> {
        crate::bridge::make_env_with(id, kwargs).map_err(|e| e.to_string())
    }

    fn interrupt(&mut self, _at_episode_end: bool) -> Interrupt {
        match interrupt_counter().load(Ordering::SeqCst) {
            0 => Interrupt::None,
            1 => Interrupt::AtEpisodeEnd,
            _ => Interrupt::Now,
        }
    }

    fn progress_target(&mut self) -> ProgressDrawTarget {
        ProgressDrawTarget::stderr_with_hz(4)
    }
}

/// Writes [`DIVERGED`]: TOML with the step and the message, for people and for grid scripts.
fn write_diverged(path: &Path, step: u64, message: &str) -> Result<(), String> {
    let mut table = toml::Table::new();
    table.insert("step".into(), toml::Value::Integer(step as i64));
    table.insert("message".into(), toml::Value::String(message.into()));
    std::fs::write(path, table.to_string()).map_err(|e| format!("writing {}: {e}", path.display()))
}

/// Appends this session to `runtime.toml` (written atomically): the trainer has applied the
/// run's precision by now, so the kernel says what the products will run in.
/// A run started afresh begins a new file, as it does its CSV: sessions left by a run whose
/// checkpoint is gone are not its own. Returns a warning when the run resumes on an instruction
/// set other than its last session's: from there on its numbers part from an uninterrupted run's
/// in the last bits.
fn record_session(path: &Path, config: &Config, start_step: u64, resumed: bool) -> Result<Option<String>, String> {
    let mut file: toml::Table = match std::fs::read_to_string(path) {
        Ok(_) if !resumed => toml::Table::new(),
        Ok(t) => t.parse().map_err(|e| format!("reading {}: {e}", path.display()))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => toml::Table::new(),
        Err(e) => return Err(format!("reading {}: {e}", path.display())),
    };
    let amx = match gac_nn::kernel::amx::status() {
        Ok(()) => "available".to_string(),
        Err(why) => format!("unavailable: {why}"),
    };
    let unix_s = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let mut session = toml::Table::new();
    session.insert("start_step".into(), (start_step as i64).into());
    session.insert("started_unix_s".into(), (unix_s as i64).into());
    session.insert("precision_requested".into(), config.train.precision.to_string().into());
    session.insert("precision_effective".into(), gac_nn::kernel::effective_precision().to_string().into());
    session.insert("amx".into(), amx.into());
    session.insert("threads".into(), (gac_nn::par::threads() as i64).into());
    session.insert("gac_version".into(), env!("CARGO_PKG_VERSION").into());
    let instruction_set = gac_nn::kernel::instruction_set();
    session.insert("instruction_set".into(), instruction_set.into());
    session.insert("cpu".into(), cpu_model().into());
    let mut warning = None;
    match file.entry("session").or_insert_with(|| toml::Value::Array(Vec::new())) {
        toml::Value::Array(sessions) => {
            let last = sessions.last().and_then(|s| s.get("instruction_set")).and_then(|v| v.as_str());
            if let Some(before) = last.filter(|&before| before != instruction_set) {
                warning = Some(format!(
                    "this run's last session ran on {before} and this one runs on {instruction_set}: from step \
                     {start_step} on, its numbers differ in the last bits from an uninterrupted run's on either \
                     (the same seed gives the same numbers only on the same instruction set; {} records each \
                     session's)",
                    path.display()
                ));
            }
            sessions.push(session.into());
        }
        _ => return Err(format!("{}: `session` is not a list of sessions", path.display())),
    }
    let text = toml::to_string(&file).map_err(|e| format!("writing {}: {e}", path.display()))?;
    gac_nn::io::atomic_write(path, text.as_bytes()).map_err(|e| format!("writing {}: {e}", path.display()))?;
    Ok(warning)
}

/// The CPU's model name with its family and model numbers (a name such as "AMD EPYC" covers
/// several generations), from /proc/cpuinfo; "unknown" where there is none.
fn cpu_model() -> String {
    let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else { return "unknown".into() };
    let field = |key: &str| {
        info.lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    match (field("model name"), field("cpu family"), field("model")) {
        (Some(name), Some(family), Some(model)) => format!("{name} (family {family}, model {model})"),
        (Some(name), _, _) => name,
        _ => "unknown".into(),
    }
}

/// Runs the whole program with `frontend`'s Python, envs and interrupts.
pub fn run_with(args: &Args, frontend: &mut dyn Frontend) -> Result<Outcome, RunError> {
    let plan = plan(args).map_err(RunError::Usage)?;
    for line in &plan.notices {
        frontend.say(line);
    }
    let python = !gac_core::envs::KNOWN_IDS.contains(&plan.env_id.as_str());
    if plan.video > 0 && !python {
        return Err(RunError::Usage(format!(
            "--video: {} is one of gac's pure-Rust envs, which do not render; videos need a gymnasium env",
            plan.env_id
        )));
    }
    if python {
        frontend.prepare_python()?;
    }
    if plan.video > 0 {
        crate::bridge::check_video_support().map_err(RunError::Usage)?;
    }
    std::fs::create_dir_all(&plan.out).map_err(|e| format!("creating {}: {e}", plan.out.display()))?;
    // A divergence record is about the run that wrote it, and a fresh start replaces that run
    // (a resume of it was refused while planning).
    match std::fs::remove_file(plan.out.join(DIVERGED)) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            return Err(format!("removing {}: {e}", plan.out.join(DIVERGED).display()).into())
        }
        _ => {}
    }
    frontend.on_start(&plan.out, &plan.env_id, &plan.config);
    if plan.resume.is_none() {
        let path = plan.out.join("config.toml");
        plan.config.save(&path).map_err(|e| format!("writing {}: {e}", path.display()))?;
    }
    let mut make = |what: &str| {
        frontend
            .make_env(&plan.env_id, &plan.config.train.env_kwargs)
            .map_err(|e| format!("making the {what} environment {}: {e}", plan.env_id))
    };
    let (env, eval_env) = (make("training")?, make("evaluation")?);
    let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
    let c = &plan.config;
    // Before the agents are made, as their trainer applies it again at every entry point.
    c.train.apply_compute();
    match c.algorithm {
        Algorithm::Gac => {
            let new = || Gac::new(od, ad, &c.gac, c.train.seed, c.train.threads);
            let names = stat_names(new(), c.gac.batch_size, od, ad);
            Ok(train(&plan, new(), &new, env, eval_env, names, frontend)?)
        }
        Algorithm::Td3 => {
            let new = || Td3::new(od, ad, &c.td3, c.train.seed);
            let names = stat_names(new(), c.td3.batch_size, od, ad);
            Ok(train(&plan, new(), &new, env, eval_env, names, frontend)?)
        }
        Algorithm::Sac => {
            let new = || Sac::new(od, ad, &c.sac, c.train.seed);
            let names = stat_names(new(), c.sac.batch_size, od, ad);
            Ok(train(&plan, new(), &new, env, eval_env, names, frontend)?)
        }
    }
}

/// The names of an agent's update statistics, from one update of a throwaway agent on a replay
/// of zeros (the `Agent` trait does not list them).
fn stat_names<A: Agent>(mut agent: A, batch: usize, od: usize, ad: usize) -> Vec<&'static str> {
    let Ok(mut rb) = ReplayBuffer::new(batch.max(1), od, ad) else { return Vec::new() };
    let (o, a) = (vec![0.0f32; od], vec![0.0f32; ad]);
    for _ in 0..batch.max(1) {
        rb.push(&o, &a, 0.0, &o, false);
    }
    agent.update(&rb).values.iter().map(|(n, _)| *n).collect()
}

/// Ctrl-C presses since the current run started; the handler is installed once per process.
#[cfg(feature = "cli")]
fn interrupt_counter() -> &'static AtomicUsize {
    static INTERRUPTS: AtomicUsize = AtomicUsize::new(0);
    static HANDLER: std::sync::Once = std::sync::Once::new();
    HANDLER.call_once(|| {
        let handler = ctrlc::set_handler(|| match INTERRUPTS.fetch_add(1, Ordering::SeqCst) {
            0 => eprintln!(
                "\ngac: Ctrl-C: stopping at the end of this episode and saving a checkpoint (again: stop after this step)"
            ),
            1 => eprintln!("\ngac: Ctrl-C: stopping after this step (again: exit without saving)"),
            _ => std::process::exit(i32::from(INTERRUPTED)),
        });
        if let Err(e) = handler {
            eprintln!("gac: warning: cannot handle Ctrl-C ({e}); interrupting will lose the work since the last checkpoint");
        }
    });
    &INTERRUPTS
}

/// Why a `Trainer::run` call returned early.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Stop {
    Evaluated,
    Interrupted,
}

fn train<A: Agent>(
    plan: &Plan,
    agent: A,
    fresh_agent: &dyn Fn() -> A,
    env: Box<dyn Env>,
    eval_env: Box<dyn Env>,
    stat_names: Vec<&'static str>,
    frontend: &mut dyn Frontend,
) -> Result<Outcome, RunError> {
    let ckpt_path = plan.out.join(CHECKPOINT);
    let csv_path = plan.out.join(CSV);
    let curve_path = plan.out.join(CURVE);
    let config = &plan.config;
    let mut trainer = match &plan.resume {
        Some(ckpt) => ckpt.restore(agent, env, eval_env).map_err(|e| e.to_string())?,
        None => Trainer::new(agent, env, eval_env, config.train.clone()).map_err(|e| e.to_string())?,
    };
    let start_step = trainer.step();
    let instruction_set_changed = record_session(&plan.out.join(RUNTIME), config, start_step, plan.resume.is_some())?;
    let mut log = Log::open(&csv_path, stat_names, start_step, plan.resume.is_some())?;
    if plan.resume.is_some() {
        log.load_state(&plan.out.join(LOG_STATE), start_step);
    }
    if !plan.no_tensorboard {
        log.tensorboard(&plan.out.join(TENSORBOARD), plan.resume.as_ref().map(|_| start_step))?;
    }
    let title =
        format!("{} on {} (seed {})", algo_name(config.algorithm).to_uppercase(), plan.env_id, config.train.seed);

    #[cfg(feature = "cli")]
    interrupt_counter().store(0, Ordering::SeqCst);
    // The highest level seen: the Python front end reports a key press once.
    let mut interrupt = Interrupt::None;

    let bar = ProgressBar::with_draw_target(Some(plan.until), frontend.progress_target());
    bar.set_style(progress_style());
    bar.set_position(start_step);
    bar.reset_eta();
    bar.set_message(log.last_eval.map_or("-".to_string(), |r| format!("{r:.1}")));
    if start_step > 0 {
        bar.suspend(|| frontend.say(&format!("gac: resumed {} at step {start_step}", ckpt_path.display())));
    }
    if let Some(warning) = instruction_set_changed {
        bar.suspend(|| frontend.say(&format!("gac: warning: {warning}")));
    }

    let state_path = plan.out.join(LOG_STATE);
    let diverged_path = plan.out.join(DIVERGED);
    let diverged = |step: u64, message: String| -> RunError {
        let message = format!("the agent diverged: {message}");
        match write_diverged(&diverged_path, step, &message) {
            Ok(()) => RunError::Diverged { step, message },
            Err(e) => RunError::Failed(format!("{message}; {e}")),
        }
    };
    let stopped = |e: &dyn std::fmt::Display| {
        format!("training stopped: {e} (the last checkpoint, if any, is in {})", ckpt_path.display())
    };
    // The trainer looks at the agent's tensors at each evaluation; a checkpoint written between
    // them (Ctrl-C, the end) is looked at here, so that none holds a diverged agent unsaid.
    let check_sound = |trainer: &Trainer<A>| -> Result<(), RunError> {
        trainer.check_finite().map_err(|e| diverged(trainer.step(), stopped(&e)))
    };
    let save = |trainer: &Trainer<A>, log: &Log| -> Result<(), String> {
        checkpoint::save(&ckpt_path, trainer, config).map_err(|e| format!("saving the checkpoint: {e}"))?;
        log.save_state(&state_path, trainer.step())
    };
    let mut error: Option<String> = None;
    // Whether the evaluation just done is the best so far, for best.safetensors.
    let mut best = false;
    let best_path = plan.out.join(BEST);
    let save_best = |trainer: &Trainer<A>, best: &mut bool| -> Result<(), String> {
        if std::mem::take(best) {
            checkpoint::save_with(&best_path, trainer, config, checkpoint::Contents::WeightsOnly)
                .map_err(|e| format!("saving the best model: {e}"))?;
        }
        Ok(())
    };
    let status = loop {
        if trainer.step() >= plan.until {
            break None;
        }
        let mut stop = None;
        let result = trainer.run(plan.until, &mut |ev| {
            match ev {
                Event::Step { .. } => {}
                Event::Update { step, stats, .. } => {
                    log.add_stats(stats);
                    bar.set_position(*step);
                    interrupt = interrupt.max(frontend.interrupt(false));
                    if interrupt >= Interrupt::Now {
                        stop = Some(Stop::Interrupted);
                    }
                }
                Event::EpisodeEnd { step, episode, ret, length } => {
                    bar.set_position(*step);
                    if let Err(e) = log.episode(*step, *episode, *ret, *length) {
                        error.get_or_insert(e);
                    }
                    interrupt = interrupt.max(frontend.interrupt(true));
                    if interrupt >= Interrupt::AtEpisodeEnd {
                        stop = Some(Stop::Interrupted);
                    }
                }
                Event::Eval { step, result } => {
                    bar.set_position(*step);
                    bar.set_message(format!("{:.1}", result.mean_return));
                    // The first evaluation, or one above every earlier one (those before a resume too).
                    best |= log.evals.iter().all(|&(_, r)| result.mean_return > r);
                    if let Err(e) = log.eval(*step, result.mean_return) {
                        error.get_or_insert(e);
                    }
                    bar.suspend(|| {
                        frontend.say(&format!(
                            "step {step:>9}: evaluation return {:9.2} (min {:.1}, max {:.1}, {} episodes)",
                            result.mean_return,
                            result.returns.iter().copied().fold(f64::INFINITY, f64::min),
                            result.returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                            result.returns.len()
                        ))
                    });
                    if let Err(e) = log.plot(&curve_path, &title) {
                        bar.suspend(|| frontend.say(&format!("gac: warning: drawing {}: {e}", curve_path.display())));
                    }
                    interrupt = interrupt.max(frontend.on_eval(*step, result));
                    stop.get_or_insert(Stop::Evaluated);
                }
            }
            if stop.is_some() || error.is_some() {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        });
        if let Err(e) = result {
            bar.abandon();
            frontend.progress_finished();
            // An env's error names the step it happened at.
            let message = stopped(&e);
            if let Some(step) = e.diverged_at() {
                return Err(diverged(step, message));
            }
            return Err(if e.is_bad_value() { RunError::BadEnv(message) } else { RunError::Failed(message) });
        }
        if let Some(e) = error.take() {
            bar.abandon();
            frontend.progress_finished();
            return Err(e.into());
        }
        match stop {
            // A checkpoint at every evaluation; an interrupt that arrived during one stops here.
            Some(Stop::Evaluated) => {
                save(&trainer, &log)?;
                save_best(&trainer, &mut best)?;
                interrupt = interrupt.max(frontend.interrupt(false));
                if interrupt >= Interrupt::AtEpisodeEnd {
                    break Some(Stop::Interrupted);
                }
            }
            Some(Stop::Interrupted) => {
                check_sound(&trainer)?;
                save(&trainer, &log)?;
                save_best(&trainer, &mut best)?;
                break Some(Stop::Interrupted);
            }
            None => {}
        }
    };
    log.flush()?;
    if status.is_none() {
        check_sound(&trainer)?;
        save(&trainer, &log)?;
    }
    bar.abandon();
    frontend.progress_finished();
    if plan.video > 0 {
        match status {
            None => record_videos(plan, &mut trainer, fresh_agent, frontend)?,
            Some(_) => {
                frontend.say("gac: no videos recorded (interrupted); `--resume --video N` records them once done")
            }
        }
    }
    let summary = format!(
        "{} steps (episode {}), last evaluation return {}; {} / {} / {}",
        trainer.step(),
        trainer.episode(),
        log.last_eval.map_or("-".into(), |r| format!("{r:.2}")),
        csv_path.display(),
        curve_path.display(),
        ckpt_path.display()
    );
    match status {
        Some(_) => {
            frontend
                .say(&format!("gac: interrupted at {summary}\ncontinue with: --resume --out {}", plan.out.display()));
            Ok(Outcome::Interrupted { step: trainer.step() })
        }
        None => {
            frontend.say(&format!("gac: done: {summary}"));
            Ok(Outcome::Finished { step: trainer.step() })
        }
    }
}

/// `--video`'s folder under `--out`: `latest/` and `best/`, one MP4 per episode.
pub const VIDEOS: &str = "videos";

/// `episodes` evaluation episodes of `trainer`'s policy (the evaluations' seeds) on a
/// [`RecordingEnv`](crate::bridge::RecordingEnv) of `env_id`, as `<folder>/<prefix>-episode-<i>.mp4`;
/// `--video` and the classes' `record_video`.
pub(crate) fn record_evaluation<A: Agent>(
    trainer: &mut Trainer<A>,
    env_id: &str,
    kwargs: &toml::Table,
    spec: &str,
    folder: &Path,
    prefix: &str,
    episodes: usize,
) -> Result<EvalResult, String> {
    let mut env = crate::bridge::RecordingEnv::make(env_id, kwargs, spec, folder, prefix).map_err(|e| e.to_string())?;
    let result = trainer.evaluate_on(&mut env, episodes).map_err(|e| e.to_string());
    // Closing writes the last episode's file, so it comes before any error is returned.
    let closed = env.close().map_err(|e| e.to_string());
    let result = result?;
    closed?;
    Ok(result)
}

/// Records `plan.video` evaluation episodes of the trainer's policy and of best.safetensors'.
fn record_videos<A: Agent>(
    plan: &Plan,
    trainer: &mut Trainer<A>,
    fresh_agent: &dyn Fn() -> A,
    frontend: &dyn Frontend,
) -> Result<(), String> {
    let kwargs = &plan.config.train.env_kwargs;
    let record = |trainer: &mut Trainer<A>, which: &str| -> Result<(), String> {
        let folder = plan.out.join(VIDEOS).join(which);
        let prefix = format!("step{}", trainer.step());
        let result = record_evaluation(trainer, &plan.env_id, kwargs, "", &folder, &prefix, plan.video)
            .map_err(|e| format!("--video: {e}"))?;
        let returns: Vec<String> = result.returns.iter().map(|r| format!("{r:.1}")).collect();
        frontend.say(&format!(
            "gac: recorded {} episodes of the {which} policy (step {}, returns {}) to {}/{prefix}-episode-*.mp4",
            plan.video,
            trainer.step(),
            returns.join(", "),
            folder.display()
        ));
        Ok(())
    };
    record(trainer, "latest")?;
    let best = plan.out.join(BEST);
    if best.exists() {
        let ckpt = Checkpoint::open(&best).map_err(|e| format!("--video: {e}"))?;
        let env = |what: &str| {
            crate::bridge::make_env_with(&plan.env_id, kwargs)
                .map_err(|e| format!("--video: making the {what} env: {e}"))
        };
        let mut best = ckpt.restore(fresh_agent(), env("training")?, env("evaluation")?).map_err(|e| e.to_string())?;
        record(&mut best, "best")?;
    }
    Ok(())
}

/// The progress bar's look (steps, rate, last evaluation return, ETA).
pub fn progress_style() -> ProgressStyle {
    ProgressStyle::with_template(
        "{elapsed_precise} [{wide_bar:.cyan/blue}] {human_pos}/{human_len} steps  {rate}  eval {msg}  ETA {eta}",
    )
    .expect("a valid template")
    .with_key("rate", |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
        let _ = write!(w, "{:.0} steps/s", s.per_sec());
    })
    .progress_chars("=> ")
}

/// The CSV log and the curve's data.
struct Log {
    writer: csv::Writer<File>,
    /// The same rows for TensorBoard (`--no-tensorboard`: none).
    tensorboard: Option<crate::tensorboard::EventWriter>,
    /// Statistic columns, in the file's order.
    stat_names: Vec<String>,
    sums: Vec<(f64, u64)>,
    /// Training returns and evaluation returns so far, for the curve.
    episodes: Vec<(u64, f64)>,
    evals: Vec<(u64, f64)>,
    last_eval: Option<f64>,
    wall_offset: f64,
    started: Instant,
    last_row: (u64, Instant),
}

const FIXED: [&str; 7] =
    ["step", "wall_clock_s", "steps_per_s", "episode", "episode_return", "episode_length", "eval_return"];

impl Log {
    /// A new log, or on resume the existing one cut back to the rows up to `start_step` (rows
    /// written after the checkpoint belong to work that is being redone).
    fn open(path: &Path, stat_names: Vec<&'static str>, start_step: u64, resume: bool) -> Result<Self, String> {
        let io = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
        let mut names: Vec<String> = stat_names.iter().map(|s| s.to_string()).collect();
        let mut kept: Vec<csv::StringRecord> = Vec::new();
        if resume && path.exists() {
            let mut reader = csv::Reader::from_path(path).map_err(|e| io(&e))?;
            let header = reader.headers().map_err(|e| io(&e))?.clone();
            if header.iter().take(FIXED.len()).ne(FIXED.iter().copied()) {
                return Err(format!("{}: not a progress log of this program (header {header:?})", path.display()));
            }
            names = header.iter().skip(FIXED.len()).map(str::to_string).collect();
            for rec in reader.records() {
                let rec = rec.map_err(|e| io(&e))?;
                if rec.get(0).and_then(|s| s.parse::<u64>().ok()).is_some_and(|s| s <= start_step) {
                    kept.push(rec);
                }
            }
        }
        let file = File::create(path).map_err(|e| io(&e))?;
        let mut writer = csv::Writer::from_writer(file);
        let header: Vec<&str> = FIXED.iter().copied().chain(names.iter().map(String::as_str)).collect();
        writer.write_record(&header).map_err(|e| io(&e))?;
        let mut log = Self {
            writer,
            tensorboard: None,
            sums: vec![(0.0, 0); names.len()],
            stat_names: names,
            episodes: Vec::new(),
            evals: Vec::new(),
            last_eval: None,
            wall_offset: 0.0,
            started: Instant::now(),
            last_row: (start_step, Instant::now()),
        };
        for rec in &kept {
            log.writer.write_record(rec).map_err(|e| io(&e))?;
            let num = |i: usize| rec.get(i).and_then(|s| s.parse::<f64>().ok());
            let step = rec.get(0).and_then(|s| s.parse::<u64>().ok()).unwrap_or(0);
            if let Some(w) = num(1) {
                log.wall_offset = w;
            }
            if let Some(r) = num(4) {
                log.episodes.push((step, r));
            }
            if let Some(r) = num(6) {
                log.evals.push((step, r));
                log.last_eval = Some(r);
            }
        }
        log.writer.flush().map_err(|e| io(&e))?;
        Ok(log)
    }

    /// Writes the statistic sums of the episode in progress (exact: `{}` round-trips an f64).
    fn save_state(&self, path: &Path, step: u64) -> Result<(), String> {
        let mut text = format!("{step}\n");
        for (name, (sum, n)) in self.stat_names.iter().zip(&self.sums) {
            text.push_str(&format!("{name} {sum} {n}\n"));
        }
        gac_nn::io::atomic_write(path, text.as_bytes()).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Restores the sums saved with the checkpoint at `step` (anything else is ignored: the
    /// episode's row then averages over the updates after the resume only).
    fn load_state(&mut self, path: &Path, step: u64) {
        let Ok(text) = std::fs::read_to_string(path) else { return };
        let mut lines = text.lines();
        if lines.next().and_then(|l| l.parse::<u64>().ok()) != Some(step) {
            return;
        }
        for line in lines {
            let mut parts = line.split(' ');
            let (Some(name), Some(sum), Some(n)) = (parts.next(), parts.next(), parts.next()) else { continue };
            if let (Some(i), Ok(sum), Ok(n)) =
                (self.stat_names.iter().position(|s| s == name), sum.parse::<f64>(), n.parse::<u64>())
            {
                self.sums[i] = (sum, n);
            }
        }
    }

    fn add_stats(&mut self, stats: &gac_core::agent::UpdateStats) {
        for (i, name) in self.stat_names.iter().enumerate() {
            if let Some(v) = stats.get(name).filter(|v| v.is_finite()) {
                self.sums[i].0 += v;
                self.sums[i].1 += 1;
            }
        }
    }

    /// `step, wall_clock_s, steps_per_s`, and the interval restarted.
    fn timing(&mut self, step: u64) -> [String; 3] {
        let now = Instant::now();
        let dt = now.duration_since(self.last_row.1).max(Duration::from_micros(1)).as_secs_f64();
        let rate = step.saturating_sub(self.last_row.0) as f64 / dt;
        self.last_row = (step, now);
        let wall = self.wall_offset + self.started.elapsed().as_secs_f64();
        [step.to_string(), format!("{wall:.3}"), format!("{rate:.1}")]
    }

    fn write(&mut self, row: Vec<String>) -> Result<(), String> {
        self.writer.write_record(&row).map_err(|e| format!("writing the progress log: {e}"))?;
        self.writer.flush().map_err(|e| format!("writing the progress log: {e}"))
    }

    /// Writes every row to TensorBoard event files in `dir` too, from a new file (a resumed run
    /// marks where it continues, so TensorBoard drops the redone steps of the earlier file).
    fn tensorboard(&mut self, dir: &Path, resumed_at: Option<u64>) -> Result<(), String> {
        let w = crate::tensorboard::EventWriter::create(dir, resumed_at)
            .map_err(|e| format!("creating a TensorBoard event file in {}: {e}", dir.display()))?;
        self.tensorboard = Some(w);
        Ok(())
    }

    fn log_tensorboard(&mut self, step: u64, values: &[(&str, f64)]) -> Result<(), String> {
        match &mut self.tensorboard {
            Some(w) => w.scalars(step, values).map_err(|e| format!("writing {}: {e}", w.path().display())),
            None => Ok(()),
        }
    }

    fn episode(&mut self, step: u64, episode: u64, ret: f64, length: u64) -> Result<(), String> {
        let timing = self.timing(step);
        let rate: f64 = timing[2].parse().unwrap_or(f64::NAN);
        let mut row: Vec<String> = timing.into();
        row.extend([episode.to_string(), format!("{ret}"), length.to_string(), String::new()]);
        let mut means = Vec::new();
        for (name, s) in self.stat_names.iter().zip(&mut self.sums) {
            if s.1 > 0 {
                let mean = s.0 / s.1 as f64;
                row.push(format!("{mean}"));
                means.push((name.as_str(), mean));
            } else {
                row.push(String::new());
            }
            *s = (0.0, 0);
        }
        self.episodes.push((step, ret));
        let scalars = crate::tensorboard::episode_scalars(ret, length, rate, means);
        let scalars: Vec<(&str, f64)> = scalars.iter().map(|(t, v)| (t.as_str(), *v)).collect();
        self.log_tensorboard(step, &scalars)?;
        self.write(row)
    }

    fn eval(&mut self, step: u64, mean_return: f64) -> Result<(), String> {
        let mut row: Vec<String> = self.timing(step).into();
        row.extend([String::new(), String::new(), String::new(), format!("{mean_return}")]);
        row.extend(std::iter::repeat_n(String::new(), self.stat_names.len()));
        self.evals.push((step, mean_return));
        self.last_eval = Some(mean_return);
        self.log_tensorboard(step, &[("eval/mean_return", mean_return)])?;
        self.flush()?;
        self.write(row)
    }

    fn flush(&mut self) -> Result<(), String> {
        if let Some(w) = &mut self.tensorboard {
            w.flush().map_err(|e| format!("writing {}: {e}", w.path().display()))?;
        }
        self.writer.flush().map_err(|e| format!("writing the progress log: {e}"))
    }

    /// Redraws the learning curve into a temporary file and renames it over `path`.
    fn plot(&self, path: &Path, title: &str) -> Result<(), Box<dyn std::error::Error>> {
        use plotters::prelude::*;
        crate::plot_font::register();
        let tmp = path.with_extension("tmp.png");
        {
            let root = BitMapBackend::new(&tmp, (1000, 600)).into_drawing_area();
            root.fill(&WHITE)?;
            let x_max = self.episodes.iter().chain(&self.evals).map(|p| p.0).max().unwrap_or(1).max(1) as f64;
            let ys = self.episodes.iter().chain(&self.evals).map(|p| p.1).filter(|y| y.is_finite());
            let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| (lo.min(y), hi.max(y)));
            let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 1.0) };
            let pad = ((hi - lo) * 0.05).max(1e-6);
            let mut chart = ChartBuilder::on(&root)
                .caption(title, (crate::plot_font::FAMILY, 22))
                .margin(15)
                .x_label_area_size(45)
                .y_label_area_size(70)
                .build_cartesian_2d(0.0..x_max * 1.02, (lo - pad)..(hi + pad))?;
            chart
                .configure_mesh()
                .light_line_style(BLACK.mix(0.04))
                .x_label_formatter(&|x| format!("{x:.0}"))
                .x_desc("environment steps")
                .y_desc("return")
                .draw()?;
            let episodes = self.episodes.iter().map(|&(s, r)| (s as f64, r));
            chart
                .draw_series(episodes.map(|p| Circle::new(p, 2, RGBColor(120, 150, 200).mix(0.5).filled())))?
                .label("training episode")
                .legend(|(x, y)| Circle::new((x + 10, y), 3, RGBColor(120, 150, 200).filled()));
            let evals: Vec<(f64, f64)> = self.evals.iter().map(|&(s, r)| (s as f64, r)).collect();
            chart
                .draw_series(LineSeries::new(evals.iter().copied(), RGBColor(200, 60, 30).stroke_width(3)))?
                .label("evaluation (mean)")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(200, 60, 30).stroke_width(3)));
            chart.draw_series(evals.iter().map(|&p| Circle::new(p, 4, RGBColor(200, 60, 30).filled())))?;
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK.mix(0.3))
                .draw()?;
            root.present()?;
        }
        std::fs::rename(&tmp, path)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sessions_record_the_machine_and_a_resume_on_another_instruction_set_warns() {
        let dir = std::env::temp_dir().join(format!("gac-runtime-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(RUNTIME);
        let config = Config::default();
        assert_eq!(record_session(&path, &config, 0, false), Ok(None), "a first session");
        assert_eq!(record_session(&path, &config, 300, true), Ok(None), "a resume on the same machine");
        let here = gac_nn::kernel::instruction_set();
        let text = std::fs::read_to_string(&path).unwrap();
        let table: toml::Table = text.parse().unwrap();
        let sessions = table["session"].as_array().unwrap();
        assert_eq!(sessions.len(), 2);
        for s in sessions {
            assert_eq!(s["instruction_set"].as_str(), Some(here));
            assert!(!s["cpu"].as_str().unwrap().is_empty());
        }
        // The last session on another machine: the resume says so, and still records itself.
        let moved = text.replace(&format!("instruction_set = \"{here}\""), "instruction_set = \"elsewhere\"");
        std::fs::write(&path, &moved).unwrap();
        let warning = record_session(&path, &config, 600, true).unwrap().expect("a warning");
        assert!(warning.contains("ran on elsewhere") && warning.contains(&format!("runs on {here}")), "{warning}");
        assert!(warning.contains("from step 600"), "{warning}");
        let sessions_in = |path: &Path| {
            let table: toml::Table = std::fs::read_to_string(path).unwrap().parse().unwrap();
            table["session"].as_array().unwrap().len()
        };
        assert_eq!(sessions_in(&path), 3);
        // A fresh start where a lost run left its sessions (its checkpoint gone): a file of its
        // own, and no warning, since nothing is resumed.
        std::fs::write(&path, &moved).unwrap();
        assert_eq!(record_session(&path, &config, 0, false), Ok(None));
        assert_eq!(sessions_in(&path), 1);
        // Sessions written before the field existed say nothing either way.
        std::fs::write(&path, "[[session]]\nstart_step = 0\n").unwrap();
        assert_eq!(record_session(&path, &config, 100, true), Ok(None));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn set_flags_are_the_config_overrides_in_order() {
        let args = Args::try_parse_from(["hopper", "--set", "gac.actor_lr=1e-4", "--set", "batch_size=32"]).unwrap();
        assert_eq!(
            args.overrides,
            vec![
                ("gac.actor_lr".to_string(), serde_json::json!(1e-4)),
                ("batch_size".to_string(), serde_json::json!(32))
            ]
        );
        let err = Args::try_parse_from(["hopper", "--set", "actor_lr"]).unwrap_err().to_string();
        assert!(err.contains("NAME=VALUE"), "{err}");
    }

    #[test]
    fn env_kwargs_flag_parses_objects_and_explains_the_rest() {
        let t = parse_env_kwargs(r#"{"ctrl_cost_weight": 0.1, "terminate_when_unhealthy": false, "n": 3}"#).unwrap();
        assert_eq!(t["ctrl_cost_weight"].as_float(), Some(0.1));
        assert_eq!(t["terminate_when_unhealthy"].as_bool(), Some(false));
        assert_eq!(t["n"].as_integer(), Some(3));
        for (bad, says) in [
            ("{ctrl_cost_weight: 1}", "not valid JSON"),
            ("[1, 2]", "expected a JSON object"),
            (r#"{"x": null}"#, "null"),
        ] {
            let err = parse_env_kwargs(bad).unwrap_err();
            assert!(err.contains(says), "{bad}: {err}");
        }
    }

    #[test]
    fn pure_rust_envs_refuse_env_kwargs() {
        let t = parse_env_kwargs(r#"{"g": 9.81}"#).unwrap();
        let err = crate::make_env_with("Pendulum-v1", &t).err().expect("kwargs refused");
        assert!(err.to_string().contains("take no env_kwargs (got `g`)"), "{err}");
        assert!(crate::make_env_with("Pendulum-v1", &toml::Table::new()).is_ok());
    }

    #[test]
    fn resume_refuses_env_kwargs() {
        let args = Args { resume: true, env_kwargs: Some("{}".into()), ..Args::default() };
        let err = plan(&args).err().expect("refused");
        assert!(err.contains("--env-kwargs"), "{err}");
    }
}
