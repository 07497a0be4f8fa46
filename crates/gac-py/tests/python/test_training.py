"""learn(): the GIL is released, Ctrl-C stops cleanly, and GAC learns a small task."""

import os
import signal
import threading
import time

import pytest

import gac


def test_learn_releases_the_gil():
    # Pendulum-v1 is a pure-Rust env: with the GIL held, nothing else in Python could run at all.
    model = gac.GAC("Pendulum-v1", warmup_steps=50, eval_every=0, threads=1)
    model.learn(60)  # the first updates allocate; time the steady state
    count = 0
    done = threading.Event()

    def spin():
        nonlocal count
        while not done.is_set():
            count += 1

    t = threading.Thread(target=spin)
    start = time.perf_counter()
    t.start()
    model.learn(150)
    elapsed = time.perf_counter() - start
    done.set()
    t.join()
    assert elapsed > 0.2, f"learn(150) took {elapsed:.3f}s, too short to tell"
    # A free Python thread counts millions per second; a thread starved by a held GIL barely moves.
    assert count / elapsed > 100_000, f"the other thread counted only {count} in {elapsed:.2f}s"


def _interrupt_after(seconds: float, presses: int = 1):
    def fire():
        for _ in range(presses):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)

    timer = threading.Timer(seconds, fire)
    timer.start()
    return timer


@pytest.mark.parametrize("presses", [1, 2])
def test_ctrl_c_stops_learn_cleanly_and_learn_continues(presses):
    # Pendulum episodes are 200 steps long: one press stops at an episode end, two mid-episode.
    model = gac.GAC("Pendulum-v1", warmup_steps=100, eval_every=0, threads=1)
    timer = _interrupt_after(0.5, presses)
    with pytest.raises(KeyboardInterrupt, match="learn stopped at step"):
        model.learn(20_000)  # bounded, so that a missed interrupt fails instead of hanging
    timer.join()
    step = model.num_timesteps
    assert 0 < step < 20_000
    if presses == 1:
        assert step % 200 == 0, f"one press stops at an episode end, stopped at {step}"
    # Python's own handler is back, and the model trains on.
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    model.learn(10)
    assert model.num_timesteps == step + 10


def test_a_press_that_learn_runs_past_still_raises():
    # One press asks for a stop at the episode's end (step 200); the call ends at 180 first.
    def press_at_150(locals_):
        if locals_["num_timesteps"] == 150:
            os.kill(os.getpid(), signal.SIGINT)

    model = gac.TD3("Pendulum-v1", warmup_steps=100, eval_every=0, threads=1)
    with pytest.raises(KeyboardInterrupt, match="learn stopped at step 180"):
        model.learn(180, callback=press_at_150, callback_every=150)
    assert model.num_timesteps == 180
    model.learn(20)  # and nothing is left pending
    assert model.num_timesteps == 200


def test_gac_fast_balances_inverted_pendulum():
    # The bridge test's set-up (tests/bridge.rs): GAC fast reaches 1000 at about 10k steps.
    model = gac.GAC("InvertedPendulum-v5", seed=1, warmup_steps=1000, eval_every=0, replay_capacity=100_000)
    curve = []
    start = time.perf_counter()
    while model.num_timesteps < 15_000:
        model.learn(1000)
        curve.append((model.num_timesteps, model.evaluate(10)))
        if curve[-1][1] >= 900:
            break
    print(f"GAC on InvertedPendulum-v5: {curve} in {time.perf_counter() - start:.1f}s")
    assert curve[-1][1] >= 900, f"GAC did not reach 900 within 15k steps: {curve}"
    assert curve[0][1] < 900, "an untrained policy should not already balance"
