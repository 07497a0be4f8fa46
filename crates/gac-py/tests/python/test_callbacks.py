"""learn(callback=...): plain callables and Stable-Baselines3 BaseCallbacks, their schedule, their
locals, stopping, calling back into the model, and that they change no number."""

import time

import numpy as np
import pytest

import gac

SMALL = dict(warmup_steps=100, eval_every=250, eval_episodes=1, threads=1)
OBS = np.random.default_rng(11).normal(size=(16, 4))


def test_calls_fall_every_n_steps_and_after_each_evaluation_and_change_no_number():
    calls = []
    model = gac.GAC("InvertedPendulum-v5", seed=4, **SMALL)
    model.learn(600, callback=lambda l: calls.append(dict(l, model=None, self=None)), callback_every=100)
    plain = gac.GAC("InvertedPendulum-v5", seed=4, **SMALL).learn(600)
    np.testing.assert_array_equal(model.predict(OBS, deterministic=True)[0], plain.predict(OBS, deterministic=True)[0])
    assert model.evaluations == plain.evaluations
    steps = [c["num_timesteps"] for c in calls]
    assert steps == [100, 200, 250, 300, 400, 500, 600], steps
    evals = {c["num_timesteps"]: c["eval_return"] for c in calls if c["eval_return"] is not None}
    assert evals == dict(plain.evaluations)
    assert all(c["total_timesteps"] == 600 for c in calls)
    # InvertedPendulum's random episodes end within a few dozen steps.
    assert calls[0]["episode_return"] is not None and calls[0]["episode_length"] >= 1


def test_false_stops_after_that_step_and_learn_goes_on_from_there():
    seen = []

    def stop_at_230(locals_):
        seen.append(locals_["num_timesteps"])
        return locals_["num_timesteps"] < 230

    model = gac.TD3("InvertedPendulum-v5", seed=1, **SMALL).learn(1000, callback=stop_at_230, callback_every=10)
    assert model.num_timesteps == 230 and seen[-1] == 230
    # None (a function without a return) goes on; stopping left a state a plain run also passes through.
    model.learn(170, callback=lambda l: None, callback_every=50)
    plain = gac.TD3("InvertedPendulum-v5", seed=1, **SMALL).learn(400)
    assert model.num_timesteps == 400
    np.testing.assert_array_equal(model.predict(OBS, deterministic=True)[0], plain.predict(OBS, deterministic=True)[0])


def test_a_callback_may_predict_evaluate_and_save_the_model(tmp_path):
    def use_model(locals_):
        m, step = locals_["model"], locals_["num_timesteps"]
        assert m.num_timesteps == step
        assert m.predict(OBS[0], deterministic=True)[0].shape == (1,)
        m.save(tmp_path / f"at_{step}.safetensors")

    model = gac.SAC("InvertedPendulum-v5", seed=2, **dict(SMALL, eval_every=0)).learn(300, callback=use_model, callback_every=150)
    for step in (150, 300):
        assert gac.SAC.load(tmp_path / f"at_{step}.safetensors").num_timesteps == step
    assert model.evaluate(1) > 0


def test_an_exception_in_the_callback_stops_learn_and_propagates():
    def fail(locals_):
        if locals_["num_timesteps"] == 120:
            raise ZeroDivisionError("raised by the test's callback")

    model = gac.GAC("Pendulum-v1", seed=3, **SMALL)
    with pytest.raises(ZeroDivisionError, match="test's callback"):
        model.learn(500, callback=fail, callback_every=40)
    assert model.num_timesteps == 120
    model.learn(10)
    assert model.num_timesteps == 130


def test_bad_callback_arguments_raise_value_error():
    model = gac.TD3("Pendulum-v1", **SMALL)
    with pytest.raises(ValueError, match="callback must be a callable"):
        model.learn(10, callback=42)
    with pytest.raises(ValueError, match="callback_every must be at least 1"):
        model.learn(10, callback=print, callback_every=0)
    assert model.num_timesteps == 0
    # SB3's reset_num_timesteps is accepted either way and trains the steps asked for.
    assert model.learn(20, reset_num_timesteps=True).learn(20, reset_num_timesteps=False).num_timesteps == 40


class BaseCallbackLike:
    """The methods and attributes of stable_baselines3's BaseCallback that gac calls and sets."""

    def __init__(self, stop_after_calls=None):
        self.n_calls, self.num_timesteps, self.locals, self.globals = 0, 0, {}, {}
        self.events, self.stop_after_calls = [], stop_after_calls

    def init_callback(self, model):
        # What SB3's BaseCallback.init_callback reads of a model.
        self.model, self.training_env, self.logger = model, model.get_env(), model.logger
        self.events.append("init")

    def on_training_start(self, locals_, globals_):
        self.locals, self.globals = locals_, globals_
        self.num_timesteps = self.model.num_timesteps
        self.events.append("start")

    def update_locals(self, locals_):
        self.locals.update(locals_)

    def on_step(self):
        self.n_calls += 1
        self.num_timesteps = self.model.num_timesteps
        return self.stop_after_calls is None or self.n_calls < self.stop_after_calls

    def on_training_end(self):
        self.events.append("end")


def test_base_callback_protocol_is_followed():
    cb = BaseCallbackLike()
    model = gac.GAC("Pendulum-v1", seed=5, **dict(SMALL, eval_every=0)).learn(250, callback=[cb], callback_every=50)
    assert cb.events == ["init", "start", "end"] and cb.model is model
    assert cb.n_calls == 5 and cb.num_timesteps == 250 and cb.locals["num_timesteps"] == 250
    # on_step() returning False stops; a list goes on calling the others at that step.
    stopper, watcher = BaseCallbackLike(stop_after_calls=2), BaseCallbackLike()
    model.learn(1000, callback=[stopper, watcher], callback_every=30)
    assert model.num_timesteps == 310 and watcher.n_calls == 2 and watcher.events[-1] == "end"


def test_stable_baselines3s_own_callbacks_run(tmp_path):
    callbacks = pytest.importorskip("stable_baselines3.common.callbacks")

    class Count(callbacks.BaseCallback):
        def _on_step(self):
            return self.num_timesteps < 200

    count = Count()
    saver = callbacks.CheckpointCallback(save_freq=2, save_path=str(tmp_path), name_prefix="gac")
    model = gac.TD3("Pendulum-v1", seed=6, **dict(SMALL, eval_every=0)).learn(
        1000, callback=callbacks.CallbackList([count, saver]), callback_every=50
    )
    assert model.num_timesteps == 200 and count.n_calls == 4
    saved = sorted(p.name for p in tmp_path.iterdir())
    assert saved == ["gac_100_steps.zip", "gac_200_steps.zip"], saved
    assert gac.TD3.load(tmp_path / "gac_200_steps.zip").num_timesteps == 200
    # EvalCallback: SB3's evaluate_policy on its own env, its logger's records, the best model.
    import gymnasium as gym

    best = tmp_path / "best"
    evaluator = callbacks.EvalCallback(gym.make("Pendulum-v1"), eval_freq=2, n_eval_episodes=1,
                                       best_model_save_path=str(best), verbose=0)
    model.learn(200, callback=evaluator, callback_every=50)
    assert evaluator.n_calls == 4 and np.isfinite(evaluator.last_mean_reward)
    # SB3 saves it as model.save(best / "best_model"); gac writes the path as given.
    assert gac.TD3.load(best / "best_model").num_timesteps in (250, 300, 350, 400)
    # get_env() stands in for the training env: its spaces, and no steps.
    stand_in = model.get_env()
    assert model.get_env() is stand_in and model.logger is model.logger  # one each, as SB3's
    assert stand_in.num_envs == 1 and stand_in.observation_space.shape == (3,)
    assert np.allclose(stand_in.action_space.high, 2.0)
    assert stand_in.envs[0].observation_space is model.observation_space  # the model's own objects
    assert stand_in.envs[0].action_space is model.action_space
    with pytest.raises(RuntimeError, match="lives in Rust"):
        stand_in.reset()


def test_learn_writes_the_runners_tensorboard_scalars_and_keeps_the_best_model(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def scalars(folder):
        acc = EventAccumulator(str(folder), size_guidance={"scalars": 0})
        acc.Reload()
        return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"] if t != "charts/SPS"}

    setup = dict(seed=1, warmup_steps=100, eval_every=200, eval_episodes=1, threads=1)
    model = gac.TD3("Pendulum-v1", **setup)
    model.learn(400, tensorboard_log=tmp_path / "learn", best_model_path=tmp_path / "best.safetensors")
    gac.run(env="Pendulum-v1", algo="td3", seed=1, warmup=100, eval_every=200, eval_episodes=1, threads=1,
            steps=400, out=tmp_path / "run")
    # The same loop, the same seeds: the same scalars, tag for tag, as the runner's file.
    learned, ran = scalars(tmp_path / "learn"), scalars(tmp_path / "run" / "tensorboard")
    assert {"charts/episodic_return", "eval/mean_return", "losses/critic_loss"} <= set(learned)
    assert learned == ran
    assert learned["eval/mean_return"] == [(s, pytest.approx(r, rel=1e-6)) for s, r in model.evaluations]
    # The best evaluation's policy, as the runner's best.safetensors holds it.
    best_step = max(model.evaluations, key=lambda e: e[1])[0]
    best = gac.TD3.load(tmp_path / "best.safetensors")
    runner_best = gac.TD3.load(tmp_path / "run" / "best.safetensors")
    assert best.num_timesteps == runner_best.num_timesteps == best_step
    np.testing.assert_array_equal(best.predict(OBS[:, :3], deterministic=True)[0],
                                  runner_best.predict(OBS[:, :3], deterministic=True)[0])


def test_dones_rewards_actions_and_infos_are_sb3s_for_one_env():
    seen = []
    keys = ("num_timesteps", "dones", "rewards", "actions", "new_obs", "infos")
    gac.TD3("InvertedPendulum-v5", seed=7, **dict(SMALL, eval_every=0)).learn(
        400, callback=lambda l: seen.append({k: l[k] for k in keys}), callback_every=1
    )
    assert [c["num_timesteps"] for c in seen] == list(range(1, 401))
    assert all(c["dones"].shape == (1,) and c["dones"].dtype == np.bool_ for c in seen)
    assert all(c["rewards"].shape == (1,) and c["rewards"].dtype == np.float32 for c in seen)
    # InvertedPendulum's one action dimension, in the env's units (its space is [-3, 3]).
    actions = np.concatenate([c["actions"] for c in seen])
    assert actions.shape == (400, 1) and np.abs(actions).max() <= 3.0 and np.abs(actions).max() > 1.0
    assert all("episode" not in c["infos"][0] and "terminal_observation" not in c["infos"][0]
               and c["infos"][0]["TimeLimit.truncated"] is False for c in seen if not c["dones"][0])
    # The observation after each step (float32, as the model's get_env() space): the pole's angle
    # (its second entry) is within InvertedPendulum's 0.2 while the episode goes on and past it
    # at the step that ends it, which is also the episode's terminal_observation.
    assert all(c["new_obs"].shape == (1, 4) and c["new_obs"].dtype == np.float32 for c in seen)
    assert all(abs(c["new_obs"][0, 1]) <= 0.2 for c in seen if not c["dones"][0])
    for c in (c for c in seen if c["dones"][0]):
        assert abs(c["new_obs"][0, 1]) > 0.2
        terminal = c["infos"][0]["terminal_observation"]
        assert terminal.shape == (4,) and terminal.dtype == np.float32
        np.testing.assert_array_equal(terminal, c["new_obs"][0])
    # InvertedPendulum's random episodes are short: several end in 400 steps. Each episode's
    # length is the steps since the previous end, its return the sum of their rewards, and they
    # end by falling (terminated), not by the time limit.
    ends = [c for c in seen if c["dones"][0]]
    assert len(ends) >= 3
    previous = 0
    for c in ends:
        episode, step = c["infos"][0]["episode"], c["num_timesteps"]
        assert episode["l"] == step - previous and episode["t"] >= 0
        rewards = [float(s["rewards"][0]) for s in seen[previous:step]]
        assert episode["r"] == pytest.approx(sum(rewards), rel=1e-6)
        assert c["infos"][0]["TimeLimit.truncated"] is False
        previous = step


def test_terminal_observation_is_the_episodes_own_when_calls_are_sparse():
    # At callback_every=7 an episode mostly ends between two calls: its terminal observation
    # (pole past 0.2) is then not new_obs, the latest step's (the next episode's, pole upright).
    seen = []
    gac.TD3("InvertedPendulum-v5", seed=7, **dict(SMALL, eval_every=0)).learn(
        400, callback=lambda l: seen.append((l["dones"][0], l["new_obs"][0].copy(), l["infos"][0])), callback_every=7
    )
    ends = [(obs, info) for done, obs, info in seen if done]
    assert len(ends) >= 3 and all(abs(info["terminal_observation"][1]) > 0.2 for _, info in ends)
    mid_stretch = [(obs, info) for obs, info in ends if abs(obs[1]) <= 0.2]
    assert mid_stretch and all(not np.array_equal(obs, info["terminal_observation"]) for obs, info in mid_stretch)
    assert all("terminal_observation" not in info for done, _, info in seen if not done)


def test_learn_of_no_steps_calls_no_callback():
    calls = []
    model = gac.TD3("Pendulum-v1", seed=0, **SMALL)
    model.learn(0, callback=calls.append)
    assert calls == [] and model.num_timesteps == 0
    model.learn(3, callback=calls.append)
    assert [c["num_timesteps"] for c in calls] == [1, 2, 3]


def test_an_episodes_t_counts_from_the_models_creation_across_learn_calls():
    # SB3's Monitor times episodes from its env's creation; here the clock is the model's.
    times = []
    model = gac.TD3("InvertedPendulum-v5", seed=7, **dict(SMALL, eval_every=0))
    time.sleep(0.25)
    for _ in range(2):
        model.learn(200, callback=lambda l: times.append(l["infos"][0]["episode"]["t"]) if l["dones"][0] else None,
                    callback_every=1)
    assert len(times) >= 4 and times[0] >= 0.25
    assert times == sorted(times)


def test_stable_baselines3s_stop_on_max_episodes_stops_at_that_episodes_end():
    callbacks = pytest.importorskip("stable_baselines3.common.callbacks")
    lengths = []
    gac.SAC("InvertedPendulum-v5", seed=8, **dict(SMALL, eval_every=0)).learn(
        500, callback=lambda l: lengths.append(l["infos"][0]["episode"]["l"]) if l["dones"][0] else None
    )
    assert len(lengths) >= 4
    model = gac.SAC("InvertedPendulum-v5", seed=8, **dict(SMALL, eval_every=0))
    model.learn(500, callback=callbacks.StopTrainingOnMaxEpisodes(max_episodes=3))
    assert model.num_timesteps == sum(lengths[:3])


def test_a_time_limits_end_is_marked_truncated():
    ends = []
    gac.SAC("Pendulum-v1", seed=1, **dict(SMALL, eval_every=0)).learn(
        400, callback=lambda l: ends.append((l["num_timesteps"], l["infos"][0])) if l["dones"][0] else None
    )
    # Pendulum never terminates: its 200-step limit truncates every episode.
    assert [(s, i["TimeLimit.truncated"], i["episode"]["l"]) for s, i in ends] == [(200, True, 200), (400, True, 200)]
    # Calls every 150 steps: the episode that ended in the stretch is reported, truncated, though
    # the stretch's last step was not.
    ends.clear()
    gac.SAC("Pendulum-v1", seed=1, **dict(SMALL, eval_every=0)).learn(
        450, callback=lambda l: ends.append((l["num_timesteps"], l["infos"][0])) if l["dones"][0] else None,
        callback_every=150,
    )
    assert [(s, i["TimeLimit.truncated"], i["episode"]["l"]) for s, i in ends] == [(300, True, 200), (450, True, 200)]
