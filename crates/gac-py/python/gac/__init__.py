"""gac: the Generative Actor Critic (Tessler, Tennenholtz & Mannor, "Distributional Policy
Optimization", NeurIPS 2019), TD3 and SAC, trained in Rust on gymnasium environments.

    import gac
    model = gac.GAC("InvertedPendulum-v5", preset="fast", seed=0, warmup_steps=1000)
    model.learn(10_000)
    action, _ = model.predict(obs, deterministic=True)  # SB3's signature; one observation or a batch
    model.save("pendulum.safetensors")       # the same checkpoint format as the example's runs

    gac.run(env="Hopper-v5", steps=100_000, out="runs/hopper")   # the example's whole program

The work happens in the Rust extension module ``gac._gac``; this package only re-exports it.
Environments come from gymnasium in this Python (``pip install "gymnasium[mujoco]>=1.4,<2"``, the wheel's
``mujoco`` extra),
except the pure-Rust ones (``Pendulum-v1``, the bandits), which need no Python packages at all.
"""

from ._gac import GAC, SAC, TD3, __version__, run
from ._types import EvalReport, RunReport


def _box(low, high):
    """A model's ``observation_space`` or ``action_space``: a float32 gymnasium Box."""
    try:
        import gymnasium
    except ImportError as e:
        raise ImportError("a gac model's observation_space and action_space are gymnasium spaces: "
                          "pip install gymnasium") from e
    import numpy as np

    return gymnasium.spaces.Box(np.array(low, np.float32), np.array(high, np.float32))


def _sb3_env(observation_space, action_space, env_id):
    """What a gac model's ``get_env()`` gives Stable-Baselines3's callbacks: a one-env
    ``DummyVecEnv`` with the model's own ``observation_space`` and ``action_space``. The training
    env itself lives in Rust, so this one only stands in for it: reading its spaces works,
    stepping it raises."""
    import gymnasium
    from stable_baselines3.common.vec_env import DummyVecEnv

    spaces = (observation_space, action_space)

    class TrainingEnvStandIn(gymnasium.Env):
        observation_space, action_space = spaces

        def _refuse(self, *args, **kwargs):
            raise RuntimeError(
                f"this env stands in for the training env of a gac model on {env_id}, which lives in Rust: "
                "it has the spaces but cannot be reset or stepped"
            )

        reset = step = _refuse

    return DummyVecEnv([TrainingEnvStandIn])


__all__ = ["GAC", "TD3", "SAC", "run", "EvalReport", "RunReport", "__version__"]
