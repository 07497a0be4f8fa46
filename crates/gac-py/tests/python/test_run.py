"""gac.run: the example's training program, its files, resume, and both front ends' checkpoints."""

import csv
import pathlib
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import gac
from conftest import example_binary

PENDULUM = dict(env="InvertedPendulum-v5", seed=3, warmup=200, eval_every=250, eval_episodes=2, threads=1)


def rows(out: pathlib.Path):
    """progress.csv without its timing columns (wall_clock_s, steps_per_s)."""
    with open(out / "progress.csv") as f:
        return [[c for i, c in enumerate(r) if i not in (1, 2)] for r in csv.reader(f)]


def same_state(a: pathlib.Path, b: pathlib.Path, obs_dim: int):
    """The two runs' checkpoints hold the same agent, and their logs the same rows."""
    ma, mb = gac.GAC.load(a / "checkpoint.safetensors"), gac.GAC.load(b / "checkpoint.safetensors")
    assert ma.num_timesteps == mb.num_timesteps
    obs = np.random.default_rng(0).normal(size=(64, obs_dim))
    np.testing.assert_array_equal(ma.predict(obs, deterministic=True)[0], mb.predict(obs, deterministic=True)[0])
    np.testing.assert_array_equal(ma.predict(obs, deterministic=False)[0], mb.predict(obs, deterministic=False)[0])
    assert rows(a) == rows(b)


def test_run_writes_the_examples_files_and_resumes_bit_identically(tmp_path):
    evals = []
    report = gac.run(steps=600, out=tmp_path / "straight", callback=evals.append, **PENDULUM)
    assert report["outcome"] == "finished" and report["step"] == 600
    assert pathlib.Path(report["out"]) == tmp_path / "straight"
    assert [e["step"] for e in evals] == [250, 500] and [s for s, _ in report["evaluations"]] == [250, 500]
    assert report["eval_return"] == evals[-1]["eval_return"] and len(evals[0]["returns"]) == 2
    for name in ("config.toml", "progress.csv", "curve.png", "checkpoint.safetensors", "runtime.toml"):
        assert (tmp_path / "straight" / name).stat().st_size > 0, name
    header = rows(tmp_path / "straight")[0]
    assert header[:5] == ["step", "episode", "episode_return", "episode_length", "eval_return"]

    # Stopped part-way (410 falls inside an episode, so resume replays it through gymnasium).
    assert gac.run(steps=410, out=tmp_path / "split", **PENDULUM)["step"] == 410
    with pytest.raises(ValueError, match="resume"):
        gac.run(steps=600, out=tmp_path / "split", **PENDULUM)
    with pytest.raises(ValueError, match="warmup"):
        gac.run(resume=True, out=tmp_path / "split", warmup=5)
    with pytest.raises(ValueError, match="--seed"):
        gac.run(resume=True, out=tmp_path / "split", seed=4)
    report = gac.run(resume=True, steps=600, out=tmp_path / "split")
    assert report["outcome"] == "finished" and report["step"] == 600
    same_state(tmp_path / "straight", tmp_path / "split", 4)


def test_run_config_dict_file_and_errors(tmp_path):
    report = gac.run(env="Pendulum-v1", algo="td3", steps=300, warmup=100, eval_every=0, out=tmp_path / "a",
                     config={"batch_size": 32, "gac.samples": 4})
    assert report["step"] == 300 and report["eval_return"] is None
    text = (tmp_path / "a" / "config.toml").read_text()
    assert 'algorithm = "td3"' in text and "batch_size = 32" in text and "samples = 4" in text
    # The written config.toml runs again as a config file.
    assert gac.run(env="Pendulum-v1", steps=300, out=tmp_path / "b", config=tmp_path / "a" / "config.toml")["step"] == 300
    with pytest.raises(ValueError, match="unknown config field"):
        gac.run(env="Pendulum-v1", steps=10, out=tmp_path / "c", config={"nope": 1})
    with pytest.raises(ValueError, match="not both"):
        gac.run(env="Pendulum-v1", preset="fast", config=tmp_path / "a" / "config.toml", out=tmp_path / "d")
    with pytest.raises(ValueError, match="algo"):
        gac.run(env="Pendulum-v1", algo="ppo", out=tmp_path / "e")
    with pytest.raises(ValueError, match="no checkpoint"):
        gac.run(resume=True, out=tmp_path / "missing")
    import gymnasium as gym

    with pytest.raises(gym.error.NameNotFound):
        gac.run(env="NoSuchEnv-v0", steps=10, out=tmp_path / "f")


def test_a_callback_error_stops_the_run_with_a_checkpoint(tmp_path):
    class Stop(Exception):
        pass

    def stop(report):
        raise Stop(report["step"])

    with pytest.raises(Stop):
        gac.run(env="Pendulum-v1", steps=2000, warmup=100, eval_every=300, eval_episodes=1, out=tmp_path, callback=stop)
    assert gac.GAC.load(tmp_path / "checkpoint.safetensors").num_timesteps == 300
    assert gac.run(resume=True, steps=600, out=tmp_path)["step"] == 600


def test_ctrl_c_saves_and_resume_finishes(tmp_path):
    import os
    import signal
    import threading

    timer = threading.Timer(1.0, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    report = gac.run(env="Pendulum-v1", steps=20_000, warmup=100, eval_every=0, out=tmp_path, on_interrupt="return")
    timer.join()
    assert report["outcome"] == "interrupted" and 0 < report["step"] < 20_000
    assert report["step"] % 200 == 0, "one press stops at an episode end"
    assert gac.GAC.load(tmp_path / "checkpoint.safetensors").num_timesteps == report["step"]
    target = report["step"] + 300
    assert gac.run(resume=True, steps=target, out=tmp_path) == {
        "outcome": "finished", "step": target, "out": str(tmp_path), "eval_return": None, "evaluations": []}


def test_checkpoints_cross_between_the_example_binary_and_gac_run(tmp_path):
    binary = example_binary()
    if binary is None:
        pytest.skip("GAC_EXAMPLE_BIN is not set (.ci/run sets it to target/release/examples/hopper)")
    # Pendulum-v1 is pure Rust, so the embedding binary needs no Python environment here.
    flags = dict(env="Pendulum-v1", seed=1, warmup=100, eval_every=150, eval_episodes=1, threads=1)
    cli = [str(binary)] + [f"--{k.replace('_', '-')}={v}" for k, v in flags.items()]
    gac.run(steps=500, out=tmp_path / "straight", **flags)
    # binary 230 steps (mid-episode) -> gac.run resume to 500
    subprocess.run(cli + ["--steps=230", f"--out={tmp_path / 'a'}"], check=True)
    assert gac.run(resume=True, steps=500, out=tmp_path / "a")["step"] == 500
    same_state(tmp_path / "straight", tmp_path / "a", 3)
    # gac.run 230 steps -> binary resume to 500
    gac.run(steps=230, out=tmp_path / "b", **flags)
    subprocess.run([str(binary), "--resume", "--steps=500", f"--out={tmp_path / 'b'}"], check=True)
    same_state(tmp_path / "straight", tmp_path / "b", 3)


def test_tensorboard_event_files_hold_the_progress_logs_values(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = dict(env="Pendulum-v1", algo="td3", seed=1, warmup=100, eval_every=200, eval_episodes=1, threads=1)
    out = tmp_path / "tb"
    gac.run(steps=400, out=out, **run)
    gac.run(steps=800, out=out, resume=True, threads=1)  # a second event file, from step 400
    assert len(list((out / "tensorboard").glob("events.out.tfevents.*"))) == 2
    acc = EventAccumulator(str(out / "tensorboard"), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "eval/mean_return",
            "losses/critic_loss", "losses/actor_loss"} <= tags, tags

    with open(out / "progress.csv") as f:
        log = list(csv.DictReader(f))
    evals = [(int(r["step"]), float(r["eval_return"])) for r in log if r["eval_return"]]
    episodes = [(int(r["step"]), float(r["episode_return"]), int(r["episode_length"])) for r in log if r["episode"]]
    critic = [(int(r["step"]), float(r["critic_loss"])) for r in log if r["episode"] and r["critic_loss"]]

    def scalars(tag):
        return [(e.step, e.value) for e in acc.Scalars(tag)]

    assert [s for s, _ in scalars("eval/mean_return")] == [s for s, _ in evals] == [200, 400, 600, 800]
    np.testing.assert_allclose([v for _, v in scalars("eval/mean_return")], [v for _, v in evals], rtol=1e-6)
    assert [s for s, _ in scalars("charts/episodic_return")] == [s for s, _, _ in episodes]
    np.testing.assert_allclose([v for _, v in scalars("charts/episodic_return")], [r for _, r, _ in episodes], rtol=1e-6)
    assert [v for _, v in scalars("charts/episodic_length")] == [n for _, _, n in episodes]
    assert [s for s, _ in scalars("losses/critic_loss")] == [s for s, _ in critic] and critic
    np.testing.assert_allclose([v for _, v in scalars("losses/critic_loss")], [v for _, v in critic], rtol=1e-6)

    # Off when asked.
    gac.run(steps=200, out=tmp_path / "off", tensorboard=False, **run)
    assert not (tmp_path / "off" / "tensorboard").exists()


def test_best_model_is_the_best_evaluations_policy(tmp_path):
    out = tmp_path / "best"
    run = dict(env="Pendulum-v1", algo="td3", seed=4, warmup=200, eval_every=200, eval_episodes=2, threads=1)
    report = gac.run(steps=600, out=out, **run)
    gac.run(steps=1200, out=out, resume=True, threads=1)  # the best so far survives a resume
    with open(out / "progress.csv") as f:
        evals = [float(r["eval_return"]) for r in csv.DictReader(f) if r["eval_return"]]
    assert len(evals) == 6 and report["evaluations"]
    best = gac.TD3.load(out / "best.safetensors")
    # The same policy on the same evaluation episodes gives the best evaluation's return exactly.
    assert best.evaluate(2) == max(evals)
    assert (out / "best.safetensors").stat().st_size < (out / "checkpoint.safetensors").stat().st_size


def test_env_kwargs_reach_gymnasium_and_survive_resume_and_load(tmp_path):
    """Hopper-v5 without its unhealthy-state termination: an untrained policy's evaluation
    episodes run to the 1000-step time limit, where by default they end within a few hundred."""
    lengths = []
    common = dict(env="Hopper-v5", algo="td3", warmup=100, eval_every=100, eval_episodes=1, threads=1)
    kwargs = {"terminate_when_unhealthy": False}
    gac.run(steps=100, out=tmp_path / "default", callback=lambda e: lengths.append(e["lengths"][0]), **common)
    assert lengths[-1] < 1000
    out = tmp_path / "kwargs"
    gac.run(steps=100, out=out, env_kwargs=kwargs, callback=lambda e: lengths.append(e["lengths"][0]), **common)
    assert lengths[-1] == 1000
    assert "terminate_when_unhealthy = false" in (out / "config.toml").read_text()
    # --resume makes the same env from the checkpoint's config, and refuses new arguments.
    gac.run(resume=True, steps=200, out=out, callback=lambda e: lengths.append(e["lengths"][0]))
    assert lengths[-1] == 1000
    with pytest.raises(ValueError, match="--env-kwargs"):
        gac.run(resume=True, steps=300, out=out, env_kwargs=kwargs)
    model = gac.TD3.load(out / "checkpoint.safetensors")
    assert model.config["train"]["env_kwargs"] == kwargs


def test_env_kwargs_of_the_classes_and_their_errors(tmp_path):
    # All three reward weights at zero: every step's reward is exactly 0.
    zero = {"forward_reward_weight": 0.0, "ctrl_cost_weight": 0.0, "healthy_reward": 0.0}
    model = gac.SAC("Hopper-v5", env_kwargs=zero, warmup_steps=50, threads=1)
    assert model.evaluate(1) == 0.0 != gac.SAC("Hopper-v5", warmup_steps=50, threads=1).evaluate(1)
    model.save(tmp_path / "m.safetensors")
    loaded = gac.SAC.load(tmp_path / "m.safetensors")
    assert loaded.config["train"]["env_kwargs"] == zero and loaded.evaluate(1) == 0.0
    with pytest.raises(TypeError, match="no_such_argument"):
        gac.TD3("Hopper-v5", env_kwargs={"no_such_argument": 1})
    with pytest.raises(ValueError, match="pure-Rust envs, which take no env_kwargs"):
        gac.TD3("Pendulum-v1", env_kwargs={"g": 9.81})
    with pytest.raises(ValueError, match="env object is already made"):
        gac.TD3(gym.make("Hopper-v5"), env_kwargs={"ctrl_cost_weight": 0.0})
    with pytest.raises(ValueError, match="null"):
        gac.TD3("Hopper-v5", env_kwargs={"ctrl_cost_weight": None})


def test_video_records_evaluation_episodes_that_decode_with_their_frame_counts(tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")  # moviepy's dependency, which CI installs
    lengths = []
    out = tmp_path / "video"
    gac.run(env="InvertedPendulum-v5", algo="td3", steps=300, warmup=200, eval_every=300, eval_episodes=2, threads=1,
            out=out, video=2, callback=lambda e: lengths.append(e["lengths"]))
    # The videos replay the evaluation's episodes (same seeds, same policy): one frame per step
    # and the reset's.
    for which in ("latest", "best"):
        for i, length in enumerate(lengths[-1]):
            frames, _ = imageio_ffmpeg.count_frames_and_secs(str(out / "videos" / which / f"step300-episode-{i}.mp4"))
            assert frames == length + 1, (which, i, frames, length)
    # A finished run records again on resume without training.
    report = gac.run(resume=True, out=out, video=1)
    assert report["step"] == 300 and (out / "videos" / "latest" / "step300-episode-0.mp4").stat().st_size > 0


def test_video_refuses_pure_rust_envs_and_a_python_without_moviepy(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="do not render"):
        gac.run(env="Pendulum-v1", steps=10, out=tmp_path / "p", video=1)
    monkeypatch.setitem(sys.modules, "moviepy", None)
    with pytest.raises(ValueError, match="needs MoviePy"):
        gac.run(env="InvertedPendulum-v5", steps=10, out=tmp_path / "m", video=1)
    assert not (tmp_path / "m" / "checkpoint.safetensors").exists()


def test_record_video_of_a_model_replays_its_evaluation(tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    model = gac.SAC("InvertedPendulum-v5", seed=2, warmup_steps=100, eval_every=0, threads=1).learn(150)
    report = model.record_video(tmp_path / "v", n_episodes=2)
    # The same seeds and policy as evaluate(): the same returns.
    assert np.mean(report["returns"]) == pytest.approx(model.evaluate(2), rel=1e-12)
    for path, length in zip(report["files"], report["lengths"]):
        assert path.name.startswith("step150-episode-")
        assert imageio_ffmpeg.count_frames_and_secs(str(path))[0] == length + 1
    assert model.num_timesteps == 150
    with pytest.raises(ValueError, match="do not render"):
        gac.TD3("Pendulum-v1", threads=1).record_video(tmp_path / "p")
    # A model of an env object films its recorded spec, wrappers included: the same returns as
    # evaluate() on the object's copies.
    import gymnasium as gym

    wrapped = gym.wrappers.RescaleAction(gym.make("InvertedPendulum-v5"), min_action=-0.5, max_action=0.5)
    model = gac.TD3(wrapped, seed=3, warmup_steps=100, eval_every=0, threads=1).learn(150)
    report = model.record_video(tmp_path / "w", n_episodes=2)
    assert np.mean(report["returns"]) == pytest.approx(model.evaluate(2), rel=1e-12)
    assert [imageio_ffmpeg.count_frames_and_secs(str(p))[0] for p in report["files"]] == [n + 1 for n in report["lengths"]]
    # One gymnasium cannot make again asks for the user's own RecordVideo.
    from test_api import StrictEnv

    with pytest.raises(RuntimeError, match="cannot make again"):
        gac.TD3(StrictEnv(), threads=1).record_video(tmp_path / "s")
