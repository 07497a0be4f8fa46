"""gac: the Generative Actor Critic (Tessler, Tennenholtz & Mannor, "Distributional Policy
Optimization", NeurIPS 2019), TD3 and SAC, trained in Rust on gymnasium environments.

    import gac
    model = gac.GAC("InvertedPendulum-v5", preset="fast", seed=0, warmup_steps=1000)
    model.learn(10_000)
    action, _ = model.predict(obs, deterministic=True)  # SB3's signature; one observation or a batch
    model.save("pendulum.safetensors")       # the same checkpoint format as the example's runs

    gac.run(env="Hopper-v5", steps=100_000, out="runs/hopper")   # the example's whole program

The work happens in the Rust extension module ``gac._gac``; this package only re-exports it.
Environments come from gymnasium in this Python (``pip install "gac-py[mujoco]"``),
except the pure-Rust ones (``Pendulum-v1``, the bandits), which need no Python packages at all.
"""

from ._gac import GAC, SAC, TD3, __version__, run

__all__ = ["GAC", "TD3", "SAC", "run", "__version__"]
