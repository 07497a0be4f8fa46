"""Evaluates one GAC checkpoint of the grid's Hopper seed 0 under several action rules, to tell
whether its low evaluations are the policy's or the evaluation rule's."""
import sys

import gymnasium as gym
import numpy as np

import gac

path = sys.argv[1]
episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 10
model = gac.GAC.load(path)
print(path, "step", model.num_timesteps, "eval_policy", model.config["gac"].get("eval_policy"), flush=True)
print("model.evaluate (the trial's own evaluation):", round(model.evaluate(episodes), 1), flush=True)
env = gym.make("Hopper-v5")


def rule_median(obs):
    return model.predict(obs, deterministic=True)[0]


def rule_sample(obs):
    return model.predict(obs, deterministic=False)[0]


def rule_mean32(obs):
    return model.predict(np.repeat(obs[None], 32, 0), deterministic=False)[0].mean(0)


for name, rule in [("median", rule_median), ("one sample", rule_sample), ("mean of 32 samples", rule_mean32)]:
    returns, lengths = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=10_000 + i)
        total, n, done = 0.0, 0, False
        while not done:
            obs, r, term, trunc, _ = env.step(rule(obs))
            total += r
            n += 1
            done = term or trunc
        returns.append(total)
        lengths.append(n)
    print(f"{name:>20}: mean {np.mean(returns):7.1f}  returns {[round(x) for x in returns]}  lengths {lengths}", flush=True)
