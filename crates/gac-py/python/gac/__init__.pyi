"""Type stubs of the public API (the implementation is the Rust module ``gac._gac``)."""

import os
from typing import Any, Callable, ClassVar, Literal

import numpy as np
import numpy.typing as npt

from ._types import EvalReport as EvalReport, RunReport as RunReport

__version__: str

_Env = str | Any  # a gymnasium id, or a gymnasium.Env with Box observation and action spaces
_Path = str | os.PathLike[str]
# A learn() callback: a callable taking the dict of locals (False stops), or an SB3 BaseCallback.
_Callback = Callable[[dict[str, Any]], bool | None] | Any

class _Agent:
    algorithm: ClassVar[str]
    def __init__(
        self,
        env: _Env,
        preset: str = "fast",
        seed: int | None = 0,
        env_kwargs: dict[str, Any] | None = None,
        **overrides: Any,
    ) -> None:
        """Builds the agent and its training and evaluation envs.

        env: a gymnasium id ("Hopper-v5", ...), a pure-Rust id ("Pendulum-v1", ...), or a
        gymnasium environment object with Box spaces (a second copy, gymnasium.make(env.spec) or
        copy.deepcopy(env), is made for evaluation so that evaluating never disturbs training).
        preset: "fast", "paper" (both per task for the six tasks of the paper's table, from the env's
        id), "reference", or "paper-walker2d" and the like. seed: drives networks, exploration,
        replay and env resets; None draws one (from the clock), kept in config["train"]["seed"].
        env_kwargs: gymnasium.make(env, **env_kwargs) for an id (ctrl_cost_weight=0.1, ...), for
        the training and the evaluation env; stored in the config (train.env_kwargs) and in saved
        models, so load() makes the same env. An env object, a pure-Rust id or a None value with
        them raises ValueError; an argument the env does not take, gymnasium's TypeError.
        overrides: config fields by name, looked up in the algorithm's section then in "train"
        (batch_size=32, actor_lr=1e-4, warmup_steps=1000, eval_every=0, target="uniform",
        or "section.field" through **{...}); an unknown name or a bad value
        raises ValueError naming the valid fields.
        """
    def learn(
        self,
        total_timesteps: int | float,
        callback: "_Callback | list[_Callback] | None" = None,
        log_interval: int | None = None,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        callback_every: int = 1,
        tensorboard_log: _Path | None = None,
        best_model_path: _Path | None = None,
    ) -> "_Agent":
        """Trains for total_timesteps more environment steps (an int, or a whole float such as
        1e5) and returns self. The positional order is SB3's; log_interval is accepted and ignored
        (gac logs every episode), tb_log_name names a subfolder of tensorboard_log for this call.

        callback: called every callback_every steps (counted from this call's start) and after
        every evaluation (once when both fall on one step), never before a step (learn(0)
        calls none). A callable gets a dict: num_timesteps,
        total_timesteps, episode_return and episode_length of the latest finished training
        episode (None before one), eval_return (the mean return of an evaluation at this step,
        else None), SB3's dones, rewards, actions and infos for one env (dones: a bool array of
        shape (1,), whether a training episode ended since the previous call, at that step when
        callback_every is 1; rewards: the latest step's reward, float32 of shape (1,); actions:
        the latest action sent to the env, shape (1, action_dim), absent before the first step;
        new_obs: the observation after that step, float32 of shape (1, obs_dim), absent before
        the first step; infos: [{"TimeLimit.truncated": bool}], true when that episode hit its
        time limit without terminating, and with "episode": {"r", "l", "t"} (as SB3's Monitor
        writes it, t in seconds since the model was made or loaded) and "terminal_observation"
        at an episode's end) and model (also under "self", as in SB3's locals). A Stable-Baselines3
        BaseCallback gets init_callback(model) and on_training_start(locals, globals), then
        update_locals(dict) and on_step() at each call, and on_training_end() after a run that
        was not interrupted. For them the model has SB3's get_env() (a stand-in VecEnv with the
        training env's spaces, which cannot be stepped: the training env lives in Rust),
        get_vec_normalize_env() (None) and a logger that writes nowhere (stable_baselines3's
        Logger with no output formats); CheckpointCallback, EvalCallback and
        StopTrainingOnMaxEpisodes (exact at callback_every=1) work. Unlike a VecEnv's, new_obs
        after a step that ended its episode is the terminal observation, not the next episode's
        first (the env resets at the next step, not in the one that ended); a callback
        that steps self.training_env does not. A list is called in order. A False return (any false value but
        None) stops training after that step, and learn returns normally. The model is free
        during the call: it may predict, evaluate or save (a CheckpointCallback's pattern).
        An exception in the callback stops training and propagates, the model consistent.

        tensorboard_log: a folder for a TensorBoard event file with the scalars gac.run writes
        (charts/episodic_return, charts/episodic_length, charts/SPS, eval/mean_return, the update
        statistics averaged per episode: losses/critic_loss, ...); off by default, as in SB3.

        best_model_path: after each evaluation above every earlier one of this object's, the
        policy is saved there without the replay buffer (SB3's EvalCallback best model; load()
        it to predict).

        progress_bar: a bar of steps, steps/s, the last evaluation and the time left, on stderr.
        Where sys.stderr is not a terminal (Jupyter, IDE consoles, a redirected log) it is drawn
        through sys.stderr as carriage-return lines, once a second, as tqdm's text bar is.

        reset_num_timesteps: accepted for SB3's call sites and ignored. num_timesteps is the
        agent's own step count (it drives the warm-up, the evaluation schedule and checkpoints),
        so every call trains total_timesteps more steps from the model's state, which is what
        SB3's calls do with either value.

        Calls continue one another. The GIL is released while Rust updates the agent (only the
        env's steps take it). Ctrl-C: the first press stops at the end of the episode, the second
        after the current step; the model stays consistent and KeyboardInterrupt is raised (also
        when the call reached total_timesteps before the episode ended).

        Errors name the env, the step and the cause: ValueError when the env returns something
        that breaks its contract (NaN or inf, a wrong shape or dtype, a malformed result),
        RuntimeError when the env raises (its exception's type and message included); the model
        stays usable and the next call starts a new episode. RuntimeError too when the agent
        diverges (its action is NaN or inf, or at an evaluation one of its weights or optimiser
        moments): the model's weights are then no longer finite, so load a saved one. A Rust panic (a gac bug) is a
        RuntimeError, after which the model refuses work until a saved one is loaded.
        """
    def predict(
        self,
        observation: npt.ArrayLike,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], None]:
        """Stable-Baselines3's predict: (actions, None) for one observation (obs_dim,) ->
        (act_dim,) or a batch (n, obs_dim) -> (n, act_dim), float32 within the env's action
        bounds, so stable_baselines3's evaluate_policy(model, env) works on a gac model. state
        and episode_start are accepted and ignored (no recurrent policies). deterministic=False
        (SB3's default) samples the policy; True gives its evaluation action (GAC: the config's
        gac.eval_policy, by default the per-dimension median, random only with "sample" or
        "best_of_n"; SAC: tanh of the mean; TD3: the actor's output either way). Wrong shapes and
        non-finite values raise ValueError."""
    def record_video(
        self, video_folder: _Path, n_episodes: int = 1, name_prefix: str | None = None
    ) -> dict[str, list[Any]]:
        """Records n_episodes evaluation episodes (the evaluations' seeds, deterministic policy) as
        MP4 in video_folder, <name_prefix>-episode-<i>.mp4 (default prefix step<num_timesteps>),
        with gymnasium's RecordVideo on a new env of this model's id and env_kwargs, or, for a
        model built on an env object, of its recorded gymnasium spec (wrappers included; an
        object gymnasium cannot make again from a spec raises RuntimeError). Offscreen
        (MUJOCO_GL=egl unless set); needs moviepy (ValueError without it, or for a pure-Rust
        env). Returns {"returns", "lengths", "files"}; changes no training state."""
    def evaluate(self, n_episodes: int = 10) -> float:
        """Mean return of deterministic-policy episodes on the evaluation env (fixed seeds).
        Errors as in learn(); an episode longer than train.eval_max_episode_steps (an env
        without a time limit) is a RuntimeError."""
    def save(self, path: _Path, weights_only: bool = False) -> None:
        """Writes a gac checkpoint (networks, optimiser state, replay, counters, config)
        atomically, with a checksum; load() continues from it bit-identically and refuses a
        damaged file (ValueError naming it). weights_only=True leaves out the replay buffer and
        the episode in progress: a small file for sharing a policy, loaded the same way
        (training from it starts with an empty replay buffer)."""
    def get_parameters(self) -> dict[str, np.ndarray]:
        """Every tensor of the agent, SB3's get_parameters() made flat: float32 numpy copies
        under their PyTorch state_dict names, as save() writes them without the "agent." prefix:
        the networks (actor.*, q1.*, q2.*, and GAC's value.*), their targets (target.* for TD3
        and SAC, *_target.* for GAC) and the Adam moments (opt.*.exp_avg[_sq], or GAC's
        *_opt.*). Linear layers hold weight (out, in) and bias, as torch.nn.Linear."""
    def get_env(self) -> Any:
        """SB3's get_env(), for its callbacks: a one-env DummyVecEnv with the training env's
        spaces that stands in for it (the training env lives in Rust; stepping the stand-in
        raises); None without stable_baselines3."""
    def get_vec_normalize_env(self) -> None:
        """SB3's get_vec_normalize_env(): None."""
    @property
    def logger(self) -> Any:
        """A stable_baselines3 Logger with no output formats, for SB3's callbacks; None
        without stable_baselines3."""
    @property
    def observation_space(self) -> Any:
        """The training env's observation space: a gymnasium Box with its bounds and shape, in
        float32 (the agent's precision, as new_obs), where SB3 keeps the env's dtype (float64 for
        MuJoCo), so it compares unequal to a MuJoCo env's own space."""
    @property
    def action_space(self) -> Any:
        """The training env's action space (float32 Box in the env's units), as SB3's."""
    @property
    def num_timesteps(self) -> int: ...
    @property
    def env_id(self) -> str: ...
    @property
    def config(self) -> dict[str, Any]:
        """The whole configuration: {"algorithm": ..., "train": {...}, "gac": {...}, "td3": {...}, "sac": {...}}."""
    @property
    def evaluations(self) -> list[tuple[int, float]]:
        """(step, mean return) of the periodic evaluations of this object's learn() calls."""
    def __reduce__(self) -> tuple[Callable[..., Any], tuple[str, bytes]]: ...

class GAC(_Agent):
    """The Generative Actor Critic: an autoregressive implicit-quantile actor trained towards the
    critic's better actions, with twin critics and a value network."""
    @staticmethod
    def load(path: _Path, env: _Env | None = None) -> "GAC":
        """Loads save()'s file or an example run's checkpoint.safetensors; env None makes the
        checkpoint's env again: by its id and env_kwargs, or, for a model built on an env object,
        from the gymnasium spec recorded then (config["train"]["env_spec"], wrappers included);
        an object gymnasium cannot make again (an unregistered class) needs env= (ValueError)."""

class TD3(_Agent):
    """TD3 (Fujimoto et al. 2018), the paper's baseline, with the same API as GAC."""
    @staticmethod
    def load(path: _Path, env: _Env | None = None) -> "TD3": ...

class SAC(_Agent):
    """SAC (Haarnoja et al. 2018) with the learned entropy temperature, SB3's defaults, the same API."""
    @staticmethod
    def load(path: _Path, env: _Env | None = None) -> "SAC": ...

def run(
    env: str | None = None,
    algo: Literal["gac", "td3", "sac"] | None = None,
    preset: str | None = None,
    steps: int | None = None,
    seed: int | None = None,
    threads: int | None = None,
    out: _Path | None = None,
    resume: bool = False,
    eval_every: int | None = None,
    eval_episodes: int | None = None,
    warmup: int | None = None,
    config: _Path | dict[str, Any] | None = None,
    progress_bar: bool = False,
    callback: Callable[[EvalReport], Any] | None = None,
    on_interrupt: Literal["raise", "return"] = "raise",
    precision: Literal["f32", "bf16"] | None = None,
    tensorboard: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    video: int = 0,
) -> RunReport:
    """Runs exactly the program of `cargo run --release --example hopper`, once.

    The arguments are its flags; None means "not given", so the example's defaults apply
    (Hopper-v5, gac, the fast preset, the config's 1M steps, seed 0, runs/<env>-<algo>-<seed>) and,
    with resume=True, the checkpoint's own values (giving a different env, algo or seed is an
    error, as are preset/config/eval_every/eval_episodes/warmup). config: a TOML file (as
    written to <out>/config.toml) or a dict of config fields as in GAC(**overrides).
    Writes config.toml, progress.csv, curve.png and checkpoint.safetensors under out, exactly
    as the example does, so either can resume the other's runs bit-identically, and
    runtime.toml: per start (and resume) the precision the products really ran in, the threads,
    the gac version, and the CPU with its instruction set (bit-identical resumes need the same
    set: AVX-512 and AVX2 part in the last bits; a resume on another set warns).

    precision: the products' operands, "f32" (the config's default) or "bf16" (AMX tiles; f32 with
    a notice where the CPU has none, which runtime.toml records); with resume=True it must match
    the checkpoint's.

    progress_bar: the example's bar. Its lines (evaluations, warnings, the summary) and, where
    sys.stderr is not a terminal (Jupyter), the bar too are written through sys.stderr.

    tensorboard: also write TensorBoard event files to <out>/tensorboard (on by default, as the
    example does; `tensorboard --logdir <out>/tensorboard`), with CleanRL's names:
    charts/episodic_return, charts/episodic_length, charts/SPS, eval/mean_return, and each
    update statistic averaged over the episode (losses/critic_loss, losses/actor_loss,
    losses/value_loss, charts/kept_fraction, ...). A resumed run's file starts where it resumed,
    and TensorBoard drops the earlier file's points past it.

    env_kwargs: the example's --env-kwargs, as a dict: gymnasium.make(env, **env_kwargs), stored
    in config.toml (train.env_kwargs) so that resume makes the same env (giving them with
    resume=True is an error).

    video: the example's --video N. Once training has finished, N evaluation episodes (the
    evaluations' seeds) of the latest and of the best policy are recorded as MP4 under
    <out>/videos/latest/ and <out>/videos/best/ (step<step>-episode-<i>.mp4) with gymnasium's
    RecordVideo, which needs moviepy in this Python (checked before training: ValueError).
    Rendering is offscreen, MUJOCO_GL=egl unless it is set; a pure-Rust env is a ValueError.
    resume=True with video on a finished run records without training.

    callback is called after every evaluation (and its checkpoint) with an EvalReport; an
    exception from it stops the run, which is saved, and is raised. Ctrl-C: once, stop at the end
    of the episode; twice, after this step; the checkpoint is saved and KeyboardInterrupt raised,
    or with on_interrupt="return" the report has outcome "interrupted".

    An agent that diverges (its action comes out NaN or inf, or at an evaluation one of its
    weights or optimiser moments) stops the run with a RuntimeError that says so, and
    <out>/DIVERGED records the step (TOML: step, message), as the example does before it exits
    with status 3; the checkpoint is the last sound evaluation's. A later run in the same out
    removes a stale DIVERGED.
    """
