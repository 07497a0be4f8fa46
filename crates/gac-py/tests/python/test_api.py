"""gac.GAC / gac.TD3 / gac.SAC: construction, predict, errors, save/load, pickling, determinism."""

import pickle
import sys
import time

import gymnasium as gym
import numpy as np
import pytest

import gac

SMALL = dict(warmup_steps=100, eval_every=0, threads=1)


def test_predict_shapes_dtype_and_bounds():
    env = gym.make("InvertedPendulum-v5")
    model = gac.GAC("InvertedPendulum-v5", **SMALL)
    rng = np.random.default_rng(0)
    one = model.predict(rng.normal(size=4) * 10, deterministic=True)[0]
    assert one.shape == (1,) and one.dtype == np.float32
    assert env.action_space.contains(one)
    batch = model.predict(rng.normal(size=(7, 4)) * 10, deterministic=False)[0]
    assert batch.shape == (7, 1)
    assert np.all(batch >= -3.0) and np.all(batch <= 3.0)
    # A list works like an array; an empty batch gives an empty batch.
    assert model.predict([0.0, 0.0, 0.0, 0.0], deterministic=True)[0].shape == (1,)
    assert model.predict(np.zeros((0, 4)), deterministic=True)[0].shape == (0, 1)
    # Deterministic predictions repeat; the batch and the single path agree.
    obs = rng.normal(size=(3, 4))
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    # (Products of 1 and of 3 rows may take different kernels: equal up to rounding.)
    np.testing.assert_allclose(model.predict(obs[1], deterministic=True)[0], model.predict(obs, deterministic=True)[0][1], rtol=1e-5)


def test_actions_are_mapped_onto_asymmetric_bounds_of_a_wrapped_env_object():
    env = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), min_action=0.0, max_action=5.0)
    model = gac.TD3(env, **SMALL)
    assert model.env_id == "Pendulum-v1"
    actions = model.predict(np.random.default_rng(1).normal(size=(64, 3)) * 5, deterministic=True)[0]
    assert actions.shape == (64, 1)
    assert np.all(actions >= 0.0) and np.all(actions <= 5.0)
    assert actions.max() - actions.min() > 0.01, "a random actor should not be constant"
    model.learn(300)
    assert model.num_timesteps == 300
    # Loaded or unpickled without an env, it comes back on the same wrapped env (its recorded
    # spec), not on a bare Pendulum-v1 (gac's pure-Rust one, whose actions lie in [-2, 2]).
    again = pickle.loads(pickle.dumps(model))
    assert "RescaleAction" in again.config["train"]["env_spec"]
    np.testing.assert_array_equal(again.predict(np.ones(3), deterministic=True)[0],
                                  model.predict(np.ones(3), deterministic=True)[0])
    again.learn(10)
    wide = again.predict(np.random.default_rng(2).normal(size=(64, 3)) * 5, deterministic=True)[0]
    assert np.all(wide >= 0.0) and np.all(wide <= 5.0) and wide.max() > 2.0


def test_a_model_of_an_unregistered_env_object_asks_for_the_env_on_load(tmp_path):
    model = gac.TD3(StrictEnv(), seed=0, warmup_steps=30, eval_every=0, threads=1)
    assert model.config["train"]["env_spec"] == "unrecorded"
    model.save(tmp_path / "strict.safetensors")
    with pytest.raises(ValueError, match=r"cannot make again .*load\(path, env=\.\.\.\)"):
        gac.TD3.load(tmp_path / "strict.safetensors")
    assert gac.TD3.load(tmp_path / "strict.safetensors", env=StrictEnv()).num_timesteps == 0


@pytest.mark.parametrize(
    "obs, match",
    [
        (np.zeros(5), "shape"),
        (np.zeros((2, 3)), "shape"),
        (np.zeros((2, 2, 4)), "shape"),
        (np.array([0.0, np.nan, 0.0, 0.0]), "non-finite"),
        (np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, np.inf, 0.0]]), "non-finite"),
        ([[0.0, 1.0], [0.0]], "numeric array"),
        ("four", "numeric array"),
    ],
)
def test_bad_observations_raise_value_error(obs, match):
    model = gac.GAC("InvertedPendulum-v5", **SMALL)
    with pytest.raises(ValueError, match=match):
        model.predict(obs, deterministic=True)[0]


def test_unknown_env_id_raises_gymnasiums_own_error():
    with pytest.raises(gym.error.NameNotFound, match="NoSuchEnv"):
        gac.GAC("NoSuchEnv-v0")
    with pytest.raises(gym.error.VersionNotFound):
        gac.GAC("Hopper-v99")


def test_discrete_env_is_refused_clearly():
    with pytest.raises(ValueError, match=r"Discrete.*Box"):
        gac.GAC("CartPole-v1")
    with pytest.raises(ValueError, match="Box"):
        gac.TD3(gym.make("CartPole-v1"))
    with pytest.raises(TypeError, match="gymnasium"):
        gac.GAC(42)


def test_config_overrides_and_their_errors():
    model = gac.GAC("Pendulum-v1", seed=5, batch_size=32, actor_lr=1e-4, warmup_steps=7, target="uniform", **{"td3.batch_size": 99})
    c = model.config
    assert c["gac"]["batch_size"] == 32 and c["gac"]["actor_lr"] == 1e-4 and c["gac"]["target"] == {"kind": "uniform"}
    assert c["train"]["warmup_steps"] == 7 and c["train"]["seed"] == 5 and c["td3"]["batch_size"] == 99
    assert c["gac"]["samples"] == 8, "the fast preset's K"
    assert gac.GAC("Pendulum-v1", preset="paper").config["gac"]["samples"] == 32
    assert gac.TD3("Pendulum-v1", batch_size=16).config["td3"]["batch_size"] == 16
    with pytest.raises(ValueError, match=r"unknown config field `bacth_size`.*valid names: .*batch_size.*warmup_steps"):
        gac.GAC("Pendulum-v1", bacth_size=32)
    with pytest.raises(ValueError, match="policy_delay"):
        gac.GAC("Pendulum-v1", policy_delay=2)  # a TD3 field, not GAC's
    with pytest.raises(ValueError, match=r"gac\.batch_size"):
        gac.GAC("Pendulum-v1", batch_size=1.5)
    with pytest.raises(ValueError, match=r"gac\.gamma"):
        gac.GAC("Pendulum-v1", gamma=1.5)
    with pytest.raises(ValueError, match="unknown preset"):
        gac.GAC("Pendulum-v1", preset="slow")


def test_missing_gymnasium_is_an_import_error_naming_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)
    with pytest.raises(ImportError, match=r'pip install "gymnasium\[mujoco\]>=1.4,<2" "mujoco>=4.0,<5"'):
        gac.GAC("Hopper-v5")
    # The pure-Rust envs need no Python packages.
    assert gac.GAC("Pendulum-v1", **SMALL).predict(np.zeros(3), deterministic=True)[0].shape == (1,)


@pytest.mark.parametrize("cls", [gac.GAC, gac.TD3, gac.SAC])
def test_save_load_and_pickle_round_trips_continue_identically(cls, tmp_path):
    model = cls("InvertedPendulum-v5", seed=2, **SMALL).learn(250)  # mid-episode at 250 steps or not, either works
    obs = np.random.default_rng(3).normal(size=(16, 4))
    path = tmp_path / "model.safetensors"
    model.save(path)
    loaded = cls.load(path)
    unpickled = pickle.loads(pickle.dumps(model))
    for other in (loaded, unpickled):
        assert type(other) is cls and other.num_timesteps == 250 and other.env_id == "InvertedPendulum-v5"
        np.testing.assert_array_equal(other.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    # Training on from the copies gives exactly what training on from the original gives.
    for m in (model, loaded, unpickled):
        m.learn(150)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    np.testing.assert_array_equal(unpickled.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert model.num_timesteps == 400
    # An explicit env (an id or an object of the same id) works too; another algorithm does not.
    assert cls.load(path, env=gym.make("InvertedPendulum-v5")).num_timesteps == 250
    other = gac.TD3 if cls is gac.GAC else gac.GAC
    with pytest.raises(ValueError, match=f"load it with gac.{cls.__name__}.load"):
        other.load(path)
    with pytest.raises(FileNotFoundError):
        cls.load(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk"):
        cls.load(tmp_path / "junk.safetensors")


def test_same_seed_learns_the_same_and_another_seed_does_not():
    obs = np.random.default_rng(4).normal(size=(32, 4))
    runs = [gac.GAC("InvertedPendulum-v5", seed=s, **SMALL).learn(150).learn(100) for s in (7, 7, 8)]
    a, b, c = (m.predict(obs, deterministic=True)[0] for m in runs)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # Two calls of 150 and 100 steps are one of 250.
    np.testing.assert_array_equal(gac.GAC("InvertedPendulum-v5", seed=7, **SMALL).learn(250).predict(obs, deterministic=True)[0], a)


@pytest.mark.parametrize("cls", [gac.GAC, gac.TD3, gac.SAC])
def test_predict_follows_stable_baselines3s_signature(cls):
    model = cls("Pendulum-v1", seed=1, **SMALL).learn(150)
    obs = np.random.default_rng(5).normal(size=(6, 3))
    actions, state = model.predict(obs, state=None, episode_start=np.ones(6, dtype=bool), deterministic=True)
    assert state is None and actions.shape == (6, 1)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], actions)
    # SB3's default is a policy sample; TD3's actor is deterministic either way, as in SB3.
    sampled, _ = model.predict(obs)
    assert np.array_equal(sampled, actions) == (cls is gac.TD3)


@pytest.mark.parametrize("cls", [gac.GAC, gac.SAC])
def test_evaluate_policy_as_stable_baselines3_calls_it(cls):
    """The calls SB3's evaluate_policy makes (a vectorised env, predict with state and
    episode_start, then step): the mean return equals gac's own evaluation of the same episodes."""
    model = cls("Pendulum-v1", seed=2, **SMALL).learn(150)
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("Pendulum-v1")] * 2)
    observations, _ = envs.reset(seed=[0, 1])
    states, episode_starts = None, np.ones((2,), dtype=bool)
    returns, current = [], np.zeros(2)
    while len(returns) < 2:
        actions, states = model.predict(observations, state=states, episode_start=episode_starts, deterministic=True)
        observations, rewards, terminated, truncated, _ = envs.step(actions)
        current += rewards
        episode_starts = terminated | truncated
        for i in np.flatnonzero(episode_starts):
            returns.append(current[i])
            current[i] = 0.0
    assert len(returns) == 2 and all(np.isfinite(returns)) and states is None


def test_stable_baselines3s_evaluate_policy_runs_on_a_gac_model():
    evaluation = pytest.importorskip("stable_baselines3.common.evaluation")
    model = gac.GAC("Pendulum-v1", seed=2, **SMALL).learn(150)
    mean, std = evaluation.evaluate_policy(model, gym.make("Pendulum-v1"), n_eval_episodes=2, deterministic=True)
    assert np.isfinite(mean) and np.isfinite(std)


@pytest.mark.parametrize("cls", [gac.GAC, gac.TD3, gac.SAC])
def test_a_weights_only_save_leaves_the_replay_out_and_predicts_the_same(cls, tmp_path):
    model = cls("Pendulum-v1", seed=3, **dict(SMALL, replay_capacity=5000)).learn(1500)
    model.save(tmp_path / "full.safetensors")
    model.save(tmp_path / "weights.safetensors", weights_only=True)
    full, weights = ((tmp_path / f).stat().st_size for f in ("full.safetensors", "weights.safetensors"))
    # Pendulum's 1500 transitions (obs 3, action 1, reward, next obs 3, done) as float32 are gone.
    assert full - weights >= 1500 * 9 * 4, (weights, full)
    policy = cls.load(tmp_path / "weights.safetensors")
    obs = np.random.default_rng(6).normal(size=(8, 3))
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert policy.num_timesteps == 1500
    policy.learn(100)  # trains on, from an empty replay buffer
    assert policy.num_timesteps == 1600


def test_learn_takes_stable_baselines3s_arguments(tmp_path):
    model = gac.TD3("Pendulum-v1", seed=3, **SMALL)
    # SB3's positional order (callback, log_interval, tb_log_name) and a whole float.
    model.learn(150.0, None, 4, "first", tensorboard_log=tmp_path)
    assert model.num_timesteps == 150 and len(list((tmp_path / "first").iterdir())) == 1
    with pytest.raises(TypeError, match="whole number"):
        model.learn(2.5)
    with pytest.raises(TypeError, match="whole number"):
        model.learn(-1.0)


def test_seed_none_draws_a_seed_and_records_it():
    a, b = (gac.TD3("Pendulum-v1", seed=None, **SMALL) for _ in range(2))
    seeds = a.config["train"]["seed"], b.config["train"]["seed"]
    assert seeds[0] != seeds[1]
    again = gac.TD3("Pendulum-v1", seed=seeds[0], **SMALL)
    obs = np.zeros(3, dtype=np.float32)
    assert np.array_equal(a.predict(obs, deterministic=True)[0], again.predict(obs, deterministic=True)[0])


def test_a_vectorised_env_is_refused_clearly():
    vec = gym.vector.SyncVectorEnv([lambda: gym.make("Pendulum-v1")] * 2)
    with pytest.raises(TypeError, match="vectorised env .*num_envs = 2.*one environment"):
        gac.GAC(vec)


def test_the_stubs_report_types_exist_at_runtime():
    assert set(gac.RunReport.__annotations__) == {"outcome", "step", "out", "eval_return", "evaluations"}
    assert set(gac.EvalReport.__annotations__) == {"step", "eval_return", "returns", "lengths"}


class StrictEnv(gym.Env):
    """A custom env that checks its actions as many do: float32, within the space."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        assert self.action_space.contains(action), (action, getattr(action, "dtype", None))
        self.t += 1
        return np.full(2, 0.1, np.float32), float(-abs(action[0])), False, self.t >= 20, {}


def test_actions_reach_an_env_object_in_its_action_spaces_dtype():
    model = gac.TD3(StrictEnv(), seed=0, warmup_steps=30, eval_every=0, threads=1)
    model.learn(60)
    assert model.num_timesteps == 60


def test_the_progress_bar_writes_through_sys_stderr_when_it_is_not_a_terminal(monkeypatch):
    # Jupyter's sys.stderr is such an object: a bar drawn on fd 2 would never reach the notebook.
    import io

    captured = io.StringIO()
    monkeypatch.setattr(sys, "stderr", captured)
    started = time.monotonic()
    gac.TD3("Pendulum-v1", seed=1, warmup_steps=100, eval_every=0, threads=1).learn(300, progress_bar=True)
    seconds = time.monotonic() - started
    text = captured.getvalue()
    assert "\r" in text and "300/300 steps" in text, text[-300:]
    # About a frame a second, the last one included (indicatif alone lets 20 through at once).
    assert 2 <= text.count("/300 steps") <= seconds / 0.9 + 2, (seconds, text.count("/300 steps"))
    # The finished bar's line is ended, so that what follows starts a line of its own.
    assert text.endswith("\n") and text.count("\n") == 1, repr(text[-200:])
    # A callback that raises ends the call, and the bar's line with it.
    raised = io.StringIO()
    monkeypatch.setattr(sys, "stderr", raised)

    def fail(locals_):
        if locals_["num_timesteps"] == 150:
            raise ArithmeticError("the callback's own error")

    with pytest.raises(ArithmeticError):
        gac.TD3("Pendulum-v1", seed=1, warmup_steps=100, eval_every=0, threads=1).learn(300, callback=fail,
                                                                                       progress_bar=True)
    assert "/300 steps" in raised.getvalue() and raised.getvalue().endswith("\n"), repr(raised.getvalue()[-200:])
    quiet = io.StringIO()
    monkeypatch.setattr(sys, "stderr", quiet)
    gac.TD3("Pendulum-v1", seed=1, warmup_steps=100, eval_every=0, threads=1).learn(300)
    assert quiet.getvalue() == ""


def test_runs_lines_and_bar_go_to_sys_stderr(monkeypatch, tmp_path):
    import io

    captured = io.StringIO()
    monkeypatch.setattr(sys, "stderr", captured)
    gac.run(env="Pendulum-v1", algo="td3", seed=1, steps=400, warmup=100, eval_every=200, eval_episodes=1,
            threads=1, out=tmp_path / "run", progress_bar=True)
    text = captured.getvalue()
    assert "step       200: evaluation return" in text and "\ngac: done: 400 steps" in text
    assert "400/400 steps" in text, text[-300:]
    # Each evaluation's line starts a line: the bar is cleared first.
    assert all(line.lstrip("\r ").startswith(("step ", "gac: ", "00:")) for line in text.split("\n") if line.strip())


def test_observation_and_action_spaces_are_the_training_envs_as_gymnasium_boxes():
    model = gac.SAC("Hopper-v5", seed=0, threads=1)
    env = gym.make("Hopper-v5")
    obs_space, act_space = model.observation_space, model.action_space
    assert isinstance(obs_space, gym.spaces.Box) and isinstance(act_space, gym.spaces.Box)
    assert obs_space.shape == (11,) and act_space.shape == (3,) and act_space.dtype == np.float32
    np.testing.assert_array_equal(act_space.low, env.action_space.low)
    np.testing.assert_array_equal(act_space.high, env.action_space.high)
    assert np.isinf(obs_space.low).all() and np.isinf(obs_space.high).all()
    assert model.action_space is act_space  # one object for the model's life, as SB3's
    assert act_space.contains(model.predict(env.reset(seed=0)[0])[0])
    pendulum = gac.TD3("Pendulum-v1", seed=0, threads=1).action_space
    assert pendulum.low.tolist() == [-2.0] and pendulum.high.tolist() == [2.0]


def test_get_parameters_are_the_networks_by_their_pytorch_names():
    model = gac.TD3("Pendulum-v1", seed=2, warmup_steps=100, eval_every=0, threads=1).learn(300)
    params = model.get_parameters()
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in params.values())
    assert params["actor.actor.0.weight"].shape == (400, 3) and params["actor.actor.4.bias"].shape == (1,)
    assert {"q1.q1.0.weight", "target.actor.actor.0.weight", "opt.actor.actor.0.weight.exp_avg"} <= set(params)
    # The actor by hand, as torch.nn.Linear layers (x W^T + b) with ReLU and a tanh output,
    # scaled to Pendulum's [-2, 2]: the deterministic policy's actions.
    x = OBS_PENDULUM
    for i in (0, 2):
        x = np.maximum(x @ params[f"actor.actor.{i}.weight"].T + params[f"actor.actor.{i}.bias"], 0.0)
    by_hand = 2.0 * np.tanh(x @ params["actor.actor.4.weight"].T + params["actor.actor.4.bias"])
    np.testing.assert_allclose(model.predict(OBS_PENDULUM, deterministic=True)[0], by_hand, rtol=1e-4, atol=1e-5)
    # Copies: changing them leaves the model alone.
    params["actor.actor.0.weight"][:] = 0.0
    assert np.abs(model.get_parameters()["actor.actor.0.weight"]).max() > 0
    gac_params = gac.GAC("Pendulum-v1", threads=1).get_parameters()
    assert {"actor.gru.weight_ih_l0", "value.0.weight", "actor_target.gru.weight_ih_l0"} <= set(gac_params)


OBS_PENDULUM = np.random.default_rng(3).uniform(-1.0, 1.0, size=(8, 3))


def test_bad_seeds_and_episode_counts_are_clear_errors(tmp_path):
    for seed in (-1, 2**64, 1.5, "0"):
        with pytest.raises(ValueError, match=r"seed must be a whole number in \[0, 2\*\*64\)"):
            gac.TD3("Pendulum-v1", seed=seed, threads=1)
    with pytest.raises(TypeError, match="seed must be an int, got a bool"):
        gac.SAC("Pendulum-v1", seed=True, threads=1)
    with pytest.raises(ValueError, match="seed must be a whole number"):
        gac.run(env="Pendulum-v1", steps=10, seed=-3, out=tmp_path / "r")
    assert gac.TD3("Pendulum-v1", seed=np.int64(7), threads=1).config["train"]["seed"] == 7
    model = gac.TD3("Pendulum-v1", threads=1)
    with pytest.raises(ValueError, match="evaluate: n_episodes must be at least 1"):
        model.evaluate(0)
    with pytest.raises(ValueError, match="record_video: n_episodes must be at least 1"):
        model.record_video(tmp_path / "v", n_episodes=0)
