"""A user's own environment misbehaving, one failure mode at a time, through learn(), evaluate()
and gac.run, for GAC, TD3 and SAC: each is an exception of the fitting type (ValueError for values
and shapes that break the env's contract, RuntimeError for failures inside the env) whose message
names the env, the step and the cause. Never SystemError, never a panic across the boundary. Also
damaged checkpoints and a Rust panic inside a call."""

import json
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import gac

SMALL = dict(warmup_steps=100, eval_every=0, threads=1)
ALGOS = [gac.GAC, gac.TD3, gac.SAC]
FAIL_AFTER = 7  # the env misbehaves from its 8th step on


class Misbehaving(gym.Env):
    """A Box env that breaks gymnasium's contract in one way (`mode`) after FAIL_AFTER steps of
    each episode (or at reset)."""

    def __init__(self, mode: str = "none", action_bound: float = 1.0):
        self.mode = mode
        self.observation_space = spaces.Box(-10.0, 10.0, (3,), np.float64)
        self.action_space = spaces.Box(-action_bound, action_bound, (2,), np.float32)
        self.t = 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        obs = np.zeros(3)
        if self.mode == "reset raises":
            raise RuntimeError("the simulator failed to start")
        if self.mode == "reset returns the observation alone":
            return obs
        if self.mode == "reset NaN":
            obs[2] = np.nan
        return obs, {}

    def step(self, action):
        self.t += 1
        obs, reward, terminated = np.full(3, 0.1), 1.0, self.t >= 50 and self.mode != "never terminates"
        if self.t <= FAIL_AFTER:
            return obs, reward, terminated, False, {}
        m = self.mode
        if m == "observation NaN":
            obs[1] = np.nan
        elif m == "observation inf":
            obs[0] = -np.inf
        elif m == "reward NaN":
            reward = float("nan")
        elif m == "reward inf":
            reward = float("inf")
        elif m == "observation shape":
            obs = np.zeros(4)
        elif m == "observation dtype":
            obs = np.array(["a", "b", "c"])
        elif m == "reward not a number":
            reward = "one"
        elif m == "four values":
            return obs, reward, terminated, {}
        elif m == "step raises":
            raise RuntimeError("the simulator exploded")
        return obs, reward, terminated, False, {}


# (mode, exception type, what the message must say besides the env's name and the step)
STEP_FAILURES = [
    ("observation NaN", ValueError, r"non-finite observation at index 1: NaN"),
    ("observation inf", ValueError, r"non-finite observation at index 0: -inf"),
    ("reward NaN", ValueError, r"non-finite reward.*NaN"),
    ("reward inf", ValueError, r"non-finite reward.*inf"),
    ("observation shape", ValueError, r"the observation has length 4 but the observation space has 3 dimensions"),
    ("observation dtype", ValueError, r"observation that is not a numeric array"),
    ("reward not a number", ValueError, r"reward that is not a number"),
    ("four values", ValueError, r"step returned 4 values; gymnasium's API returns 5"),
    ("step raises", RuntimeError, r"RuntimeError: the simulator exploded"),
]
RESET_FAILURES = [
    ("reset raises", RuntimeError, r"RuntimeError: the simulator failed to start"),
    ("reset returns the observation alone", ValueError, r"reset returned array\(.*not a tuple"),
    ("reset NaN", ValueError, r"non-finite observation at index 2: NaN"),
]


def make(mode: str, how: str):
    """The env as a user would hand it over: the object itself, or through gymnasium.make (with
    its wrappers: order enforcing, the passive env checker)."""
    if how == "object":
        return Misbehaving(mode)
    return gym.make("gac-test/Misbehaving-v0", mode=mode)


gym.register("gac-test/Misbehaving-v0", entry_point=Misbehaving)


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
@pytest.mark.parametrize("how", ["object", "gymnasium.make"])
@pytest.mark.parametrize("mode, kind, cause", STEP_FAILURES, ids=[f[0] for f in STEP_FAILURES])
def test_learn_raises_the_fitting_exception_naming_env_step_and_cause(algo, how, mode, kind, cause):
    # A temporary model, dropped while its exception is raised: the case that used to turn into
    # SystemError (closing the env swallowed the exception).
    with pytest.raises(kind) as info:
        algo(make(mode, how), seed=0, **SMALL).learn(200)
    message = str(info.value)
    name = "Misbehaving" if how == "object" else "gac-test/Misbehaving-v0"  # the class, or the spec's id
    assert f"training env `{name}` failed in `step` after {FAIL_AFTER} steps" in message, message
    assert info.match(cause)


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
@pytest.mark.parametrize("mode, kind, cause", RESET_FAILURES, ids=[f[0] for f in RESET_FAILURES])
def test_reset_failures_are_reported_before_any_step(algo, mode, kind, cause):
    # The env object itself: gymnasium.make's passive checker would raise its own AssertionError
    # for a malformed reset before gac sees it.
    with pytest.raises(kind) as info:
        algo(make(mode, "object"), seed=0, **SMALL).learn(200)
    assert "training env `Misbehaving` failed in `reset` after 0 steps" in str(info.value), str(info.value)
    assert info.match(cause)


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_evaluate_names_the_evaluation_env_and_episode(algo):
    model = algo(Misbehaving("observation NaN"), seed=0, **SMALL)
    with pytest.raises(ValueError, match=r"evaluation env `Misbehaving` failed in `step` \(episode 1 of 3"):
        model.evaluate(3)
    with pytest.raises(RuntimeError, match=r"evaluation env `Misbehaving` failed in `step`.*the simulator exploded"):
        algo(Misbehaving("step raises"), seed=0, **SMALL).evaluate(1)


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_an_env_that_never_ends_its_episodes_trains_and_fails_to_evaluate(algo):
    model = algo(Misbehaving("never terminates"), seed=0, eval_max_episode_steps=300, **SMALL)
    model.learn(150)  # training needs no episode end
    assert model.num_timesteps == 150
    with pytest.raises(RuntimeError, match=r"an episode ran 300 steps without terminating or truncating.*TimeLimit"):
        model.evaluate(1)
    # With a time limit it evaluates.
    limited = algo(gym.wrappers.TimeLimit(Misbehaving("never terminates"), 60), seed=0, **SMALL)
    assert np.isfinite(limited.evaluate(1))


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_infinite_action_bounds_are_refused_at_construction(algo):
    with pytest.raises(ValueError, match=r"action space .* is unbounded"):
        algo(Misbehaving(action_bound=np.inf), seed=0, **SMALL)


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_the_model_stays_usable_after_an_env_error(algo):
    class FailsOnce(Misbehaving):
        failed = False

        def step(self, action):
            if self.t == FAIL_AFTER and not FailsOnce.failed:
                FailsOnce.failed = True
                raise RuntimeError("a one-off failure")
            return super().step(action)

    model = algo(FailsOnce(), seed=0, **SMALL)
    with pytest.raises(RuntimeError, match="a one-off failure"):
        model.learn(200)
    assert model.num_timesteps == FAIL_AFTER
    model.learn(150)  # the episode starts again; training goes on
    assert model.num_timesteps == FAIL_AFTER + 150


def test_gac_run_raises_value_error_for_bad_values_and_runtime_error_for_failures(tmp):
    with pytest.raises(ValueError, match=r"training stopped: training env `gac-test/MisbehavingNaN-v0` failed in `step` after 7 steps.*NaN"):
        gac.run(env="gac-test/MisbehavingNaN-v0", algo="td3", steps=200, out=str(tmp / "nan"), threads=1)
    with pytest.raises(RuntimeError, match=r"training env `gac-test/MisbehavingRaises-v0`.*the simulator exploded"):
        gac.run(env="gac-test/MisbehavingRaises-v0", algo="sac", steps=200, out=str(tmp / "raises"), threads=1)


def test_a_failed_runs_bar_line_is_ended_before_the_error(tmp, monkeypatch):
    import io

    captured = io.StringIO()
    monkeypatch.setattr(sys, "stderr", captured)
    with pytest.raises(RuntimeError, match="the simulator exploded"):
        gac.run(env="gac-test/MisbehavingRaises-v0", algo="sac", steps=200, out=str(tmp / "raises"), threads=1,
                progress_bar=True)
    text = captured.getvalue()
    assert "/200 steps" in text and text.endswith("\n"), repr(text[-200:])


gym.register("gac-test/MisbehavingNaN-v0", entry_point=lambda **k: Misbehaving("observation NaN"))
gym.register("gac-test/MisbehavingRaises-v0", entry_point=lambda **k: Misbehaving("step raises"))


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_a_rust_panic_becomes_runtime_error_and_the_model_refuses_further_work(algo, tmp):
    model = algo("Pendulum-v1", seed=0, **SMALL)
    model.learn(120)
    model.save(tmp / "good.safetensors")
    with pytest.raises(RuntimeError, match=r"internal error in gac \(a bug.*a panic raised on purpose"):
        model._panic_for_tests()
    for call in (lambda: model.learn(10), lambda: model.predict(np.zeros(3), deterministic=True)[0], lambda: model.evaluate(1),
                 lambda: model.save(tmp / "bad.safetensors")):
        with pytest.raises(RuntimeError, match=r"this model is unusable.*Load a saved model"):
            call()
    assert not (tmp / "bad.safetensors").exists()
    assert model.num_timesteps == 120  # reading the counters still works
    again = algo.load(tmp / "good.safetensors")
    again.learn(10)
    assert again.num_timesteps == 130


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_a_checkpoint_with_a_flipped_bit_is_refused_with_its_path(algo, tmp):
    model = algo("Pendulum-v1", seed=0, **SMALL)
    model.learn(120)
    path = tmp / "model.safetensors"
    model.save(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x04
    damaged = tmp / "damaged.safetensors"
    damaged.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"damaged\.safetensors.*checksum mismatch"):
        algo.load(damaged)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        algo.load(path)  # a good file loads without a notice


def rewrite_header(data: bytes, edit) -> bytes:
    """A safetensors file with its JSON header changed by `edit` (the data left as it is)."""
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    edit(header)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + data[8 + n:]


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_a_checkpoint_from_before_checksums_loads_with_a_notice(algo, tmp):
    model = algo("Pendulum-v1", seed=0, **SMALL)
    model.learn(120)
    model.save(tmp / "new.safetensors")
    new = (tmp / "new.safetensors").read_bytes()

    def as_v1(header):  # what gac wrote before checksums
        del header["__metadata__"]["gac.checksum"]
        header["__metadata__"]["format"] = "gac-checkpoint-v1"

    (tmp / "old.safetensors").write_bytes(rewrite_header(new, as_v1))
    with pytest.warns(UserWarning, match=r"old\.safetensors has no checksum.*loaded unchecked"):
        old = algo.load(tmp / "old.safetensors")
    np.testing.assert_array_equal(old.predict(np.ones(3), deterministic=True)[0], model.predict(np.ones(3), deterministic=True)[0])
    # A current file whose checksum was removed is damage, not an old file.
    (tmp / "stripped.safetensors").write_bytes(
        rewrite_header(new, lambda h: h["__metadata__"].pop("gac.checksum")))
    with pytest.raises(ValueError, match="without its checksum"):
        algo.load(tmp / "stripped.safetensors")


def test_gac_run_resumes_a_checkpoint_from_before_checksums_with_its_notice_on_sys_stderr(tmp_path, capsys):
    out = tmp_path / "run"
    gac.run(env="Pendulum-v1", algo="td3", seed=2, steps=250, warmup=100, eval_every=0, threads=1, out=out)
    path = out / "checkpoint.safetensors"

    def as_v1(header):
        del header["__metadata__"]["gac.checksum"]
        header["__metadata__"]["format"] = "gac-checkpoint-v1"

    path.write_bytes(rewrite_header(path.read_bytes(), as_v1))
    capsys.readouterr()
    assert gac.run(resume=True, steps=300, out=out)["step"] == 300
    # Through sys.stderr (where a notebook shows it), not the process's file descriptor 2.
    assert "checkpoint.safetensors has no checksum (written before gac had them); loaded unchecked" in capsys.readouterr().err


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_a_diverging_agent_is_a_runtime_error_that_says_so(algo, tmp_path):
    # A critic learning rate of 1e30: Adam's first steps overflow the critic. Its NaN gradient
    # reaches TD3's and SAC's actors, whose actions come out NaN (they used to come out -1: the
    # output tanh clamped NaN to a bound, so the divergence went unseen); GAC's actor keeps no
    # candidate and stays finite, and its NaN critic is found at the next evaluation.
    model = algo("Pendulum-v1", seed=0, critic_lr=1e30, **{**SMALL, "eval_every": 200, "eval_episodes": 1})
    with pytest.raises(RuntimeError, match=r"learn: the agent diverged: .*(non-finite action|tensor `.*` holds a NaN)"):
        model.learn(600)
    if algo is gac.TD3:
        # gac.run's record of it: the step, for a grid script to read.
        with pytest.raises(RuntimeError, match=r"the agent diverged"):
            gac.run(env="Pendulum-v1", algo="td3", steps=600, warmup=100, eval_every=0, threads=1, out=tmp_path,
                    config={"critic_lr": 1e30}, progress_bar=False)
        import tomllib

        record = tomllib.loads((tmp_path / "DIVERGED").read_text())
        assert 100 < record["step"] <= 600 and "diverged" in record["message"]
