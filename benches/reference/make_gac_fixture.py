#!/usr/bin/env python3
"""Write the PyTorch reference of two GAC iterations for crates/gac-core/tests/gac_reference.rs.

Algorithm 2 of the paper (appendix B) with the choices `GacConfig` documents, written here from
those, in float32 on the CPU. Its inputs are gac's: the starting networks, both minibatches and
every random number each iteration draws, which the Rust test `write_gac_inputs` writes to
`gac_<case>_inputs.safetensors` (so gac's update runs unchanged, on its own streams):

    cargo test --release -p gac-core --test gac_reference -- --ignored write_gac_inputs
    python benches/reference/make_gac_fixture.py

one pair of files per case (gac_<case>_inputs and gac_<case>_update: the `fast` presets of
Hopper, Walker2d and HalfCheetah, which differ in the target distribution and the clipping; the
`reference` preset, the authors' code with its quirks, and the same with linear weights, which
its quirk collapses to 1; and three cases of choices no preset makes: the IQN actor with
per-state weights and a binding exp clip, each state's top third of candidates with per-state
Boltzmann weights, and a first iteration that keeps no candidate).
One iteration, for N states with K delayed-actor samples and U uniform candidates each:
  1. (target networks, no gradient) K samples of the delayed actor at s with the value taus (at
     s' with the reference's quirks); y_v = min over the two target critics of the mean of their
     K values (of the largest ceil(f K) with value_top_fraction f). The candidates: K more
     delayed-actor samples (candidate taus) plus the drawn noise, clamped to [-1, 1], then the U
     uniform actions; each with min(Q1', Q2') and the advantage A = min(Q1', Q2') - v'(s).
     y_Q = r + gamma (1 - terminated) v'(s').
  2. Each critic: MSE towards y_Q at (s, clamp(a + critic noise, -1, 1)), its own gradient clip
     (or one over both critics' joint norm), Adam. The value network: MSE towards y_v at s, clip, Adam.
  3. The actor: the candidates with A > 0 (or each state's best round(f C) by A), weights
     min(exp(A), 20) normalised to sum to 1 over the batch (or, by the preset, exp(A / T) or A;
     normalised per state, the loss then divided by N; or left raw, the loss then divided by the
     kept candidates times D); nothing kept: no actor step; a teacher-forced pass at the kept candidates with the actor taus (per state, in
     candidate order); the Huber quantile loss (kappa 1) sum_r w_r sum_d rho_tau(a_rd - pred_rd)
     (divisor 1 with batch-normalised weights); clip; Adam.
  4. Polyak averaging of the four targets.

The AIQN actor: s = leaky(state_emb(state)); for each dimension d, t_d = tau_emb(cos(pi i tau_d))
and p_d = leaky(prev_emb(cos(pi i (a_{d-1} + 1) / 2))) with a_{-1} = 0 (the "signed" embedding;
the reference's is cos(pi i a_{d-1}));
a GRU over [s, p_d] from h = 0; a_d = tanh(head(g_d * t_d)), head = Linear, leaky, Linear. When
sampling, a_{d-1} is the sample's own previous coordinate; when training, the kept candidate's.
The IQN actor: a_d = tanh(out(leaky(fc(leaky(state_emb(s)) * leaky(tau_emb(cos(pi i tau_d)))))))_d.

Needs torch and numpy. Writes `gac_<case>_update.safetensors` (the inputs again, then after{k}.<net>.*
for actor, q1, q2, value and target.<the same>; Adam's moments as after{k}.opt.<net>_opt.<param>
.exp_avg and .exp_avg_sq; after{k}.critic_loss, .value_loss, .kept_fraction, .actor_loss) with a
sorted header, so a rerun is byte-identical.
"""

import argparse
import copy
import json
import math
import os
import struct
import sys
import tomllib

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from make_baseline_fixtures import polyak, save  # noqa: E402

SLOPE = 0.01


def load(path):
    with open(path, "rb") as f:
        raw = f.read()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    meta = header.pop("__metadata__", {})
    body = raw[8 + n:]
    tensors = {}
    for name, h in header.items():
        assert h["dtype"] == "F32", (name, h["dtype"])
        lo, hi = h["data_offsets"]
        tensors[name] = torch.from_numpy(np.frombuffer(body[lo:hi], dtype="<f4").reshape(h["shape"]).copy())
    return tensors, meta


def cos_features(x, n):
    """cos(pi i x), i = 1..n, computed in f64: the first coordinate's previous action embeds
    (0 + 1) / 2, whose odd features are 0, and f32's cos(f32(pi i / 2)) leaves ~1e-7 there, a
    gradient that Adam's first step (lr g / (|g| + eps)) would turn into a visible move."""
    i = torch.arange(1, n + 1, dtype=torch.float64)
    return torch.cos(math.pi * x.double().unsqueeze(-1) * i).float()


class Actor(nn.Module):
    def __init__(self, obs, hidden, n_cos, signed):
        super().__init__()
        self.n_cos, self.signed = n_cos, signed
        self.state_emb = nn.Linear(obs, hidden)
        self.tau_emb = nn.Linear(n_cos, hidden)
        self.prev_emb = nn.Linear(n_cos, hidden)
        self.gru = nn.GRU(input_size=2 * hidden, hidden_size=hidden)
        self.head = nn.Sequential(nn.Linear(hidden, hidden), nn.LeakyReLU(SLOPE), nn.Linear(hidden, 1))

    def _step(self, s, prev, tau, h):
        p = F.leaky_relu(self.prev_emb(cos_features((prev + 1) / 2 if self.signed else prev, self.n_cos)), SLOPE)
        g, h = self.gru(torch.cat([s, p], dim=1).unsqueeze(0), h)
        t = self.tau_emb(cos_features(tau, self.n_cos))
        return torch.tanh(self.head(g[0] * t)).squeeze(-1), h

    def sample(self, state, tau):
        """state [R, obs], tau [R, D] -> actions [R, D], each coordinate fed the previous one."""
        s = F.leaky_relu(self.state_emb(state), SLOPE)
        prev, h, out = torch.zeros(state.shape[0]), None, []
        for d in range(tau.shape[1]):
            prev, h = self._step(s, prev, tau[:, d], h)
            out.append(prev)
        return torch.stack(out, 1)

    def teacher_forced(self, state, tau, target):
        s = F.leaky_relu(self.state_emb(state), SLOPE)
        prev, h, out = torch.zeros(state.shape[0]), None, []
        for d in range(tau.shape[1]):
            a, h = self._step(s, prev, tau[:, d], h)
            out.append(a)
            prev = target[:, d]
        return torch.stack(out, 1)


class IqnActor(nn.Module):
    """a_d = tanh(out(leaky(fc(leaky(state_emb(s)) * leaky(tau_emb(cos(pi i tau_d)))))))_d: one
    network evaluation per dimension, each with its own tau, of which output d is kept."""

    def __init__(self, obs, act, hidden, fc_hidden, n_cos):
        super().__init__()
        self.n_cos = n_cos
        self.state_emb = nn.Linear(obs, hidden)
        self.tau_emb = nn.Linear(n_cos, hidden)
        self.fc = nn.Linear(hidden, fc_hidden)
        self.out = nn.Linear(fc_hidden, act)

    def sample(self, state, tau):
        s = F.leaky_relu(self.state_emb(state), SLOPE)
        out = []
        for d in range(tau.shape[1]):
            t = F.leaky_relu(self.tau_emb(cos_features(tau[:, d], self.n_cos)), SLOPE)
            out.append(torch.tanh(self.out(F.leaky_relu(self.fc(s * t), SLOPE)))[:, d])
        return torch.stack(out, 1)

    def teacher_forced(self, state, tau, target):
        return self.sample(state, tau)  # no conditioning between dimensions


def critic(inputs, hidden):
    layers, sizes = [], [inputs] + hidden
    for a, b in zip(sizes, sizes[1:]):
        layers += [nn.Linear(a, b), nn.LeakyReLU(SLOPE)]
    return nn.Sequential(*layers, nn.Linear(sizes[-1], 1))


def loaded(net, tensors, prefix):
    state = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
    net.load_state_dict(state, strict=True)
    return net


def clip(cfg, key):
    """A gradient clip of the config, None where it has none (TOML's "none")."""
    return None if cfg[key] == "none" else cfg[key]


def regress(net, opt, x, y, clip):
    opt.zero_grad()
    loss = F.mse_loss(net(x).squeeze(-1), y)
    loss.backward()
    if clip is not None:
        torch.nn.utils.clip_grad_norm_(net.parameters(), clip)
    opt.step()
    return loss.item()


def top_mean(q, cfg):
    """Per row, the mean of the K values, or of the largest ceil(f K) with value_top_fraction f."""
    f = cfg["value_top_fraction"]
    if f == "none":
        return q.mean(1)
    keep = max(1, math.ceil(f * q.shape[1]))
    return q.sort(1, descending=True).values[:, :keep].mean(1)


def quantile_huber(pred, target, tau, kappa):
    u = target - pred
    huber = torch.where(u.abs() <= kappa, 0.5 * u * u, kappa * (u.abs() - 0.5 * kappa))
    return (tau - (u < 0).float()).abs() * huber / kappa


def iteration(cfg, nets, opts, b):
    actor, q1, q2, value = nets["actor"], nets["q1"], nets["q2"], nets["value"]
    t_actor, t_q1, t_q2, t_value = nets["target.actor"], nets["target.q1"], nets["target.q2"], nets["target.value"]
    s, a, r, s2, term = b["obs"], b["action"], b["reward"], b["next_obs"], b["terminated"]
    n, k, d = b["value_taus"].shape
    u = b["uniform_candidates"].shape[1]
    c = k + u
    # The exporter hands over the noise scaled and clipped: check it against the config's widths,
    # so that a misreading shared by the exporter and gac's sampler does not pass unseen.
    noise, critic_noise = b["candidate_noise"], b["critic_noise"]
    assert noise.abs().max() <= cfg["candidate_noise_clip"] and 0.5 < noise.std() / cfg["candidate_noise"] < 2
    assert critic_noise.abs().max() <= cfg["critic_action_noise"] and critic_noise.abs().max() > 0.5 * cfg["critic_action_noise"]
    assert b["uniform_candidates"].abs().max() <= 1 and b["uniform_candidates"].std() > 0.3
    with torch.no_grad():
        # The value target's samples: at s (the paper), at s' with the reference's quirks (its
        # known bug), regressed on v(s) either way.
        vs = (s2 if cfg["reference_quirks"] else s).repeat_interleave(k, 0)
        value_actions = t_actor.sample(vs, b["value_taus"].reshape(n * k, d))
        qv = lambda net: top_mean(net(torch.cat([vs, value_actions], 1)).reshape(n, k), cfg)  # noqa: E731
        y_v = torch.minimum(qv(t_q1), qv(t_q2))
        rep = s.repeat_interleave(k, 0)
        delayed = t_actor.sample(rep, b["candidate_taus"].reshape(n * k, d)).reshape(n, k, d)
        candidates = torch.cat([(delayed + b["candidate_noise"]).clamp(-1, 1), b["uniform_candidates"]], 1)
        rep_c = s.repeat_interleave(c, 0)
        x_c = torch.cat([rep_c, candidates.reshape(n * c, d)], 1)
        cand_q = torch.minimum(t_q1(x_c), t_q2(x_c)).reshape(n, c)
        v_s = t_value(s).squeeze(-1)
        y_q = r + cfg["gamma"] * (1 - term) * t_value(s2).squeeze(-1)
    x = torch.cat([s, (a + b["critic_noise"]).clamp(-1, 1)], 1)
    if cfg["critic_clip_joint"]:
        # One clip over both critics' gradients, as one optimiser over both would; then both step.
        losses = []
        for net, opt in ((q1, opts["q1"]), (q2, opts["q2"])):
            opt.zero_grad()
            losses.append(F.mse_loss(net(x).squeeze(-1), y_q))
            losses[-1].backward()
        if clip(cfg, "critic_grad_clip") is not None:
            torch.nn.utils.clip_grad_norm_(list(q1.parameters()) + list(q2.parameters()), clip(cfg, "critic_grad_clip"))
        opts["q1"].step()
        opts["q2"].step()
        l1, l2 = (loss.item() for loss in losses)
    else:
        l1 = regress(q1, opts["q1"], x, y_q, clip(cfg, "critic_grad_clip"))
        l2 = regress(q2, opts["q2"], x, y_q, clip(cfg, "critic_grad_clip"))
    lv = regress(value, opts["value"], s, y_v, clip(cfg, "value_grad_clip"))

    adv = (cand_q - v_s[:, None]).double()
    if cfg["keep_top_fraction"] == "none":
        assert adv.abs().min() > 1e-4, "an advantage this close to 0 would make the keep rule fragile: change the data"
        keep = adv > 0
    else:
        # Each state's best round(f C) candidates by advantage, whatever their sign (round half
        # away from zero).
        top = min(c, math.floor(cfg["keep_top_fraction"] * c + 0.5))
        ranked = adv.sort(1, descending=True).values
        if top == 0:
            keep = torch.zeros_like(adv, dtype=torch.bool)
        else:
            if top < c:
                assert (ranked[:, top - 1] - ranked[:, top]).min() > 1e-4, "a near tie at the cut: change the data"
            keep = adv >= ranked[:, top - 1:top]
    stats = {"critic_loss": l1 + l2, "value_loss": lv, "kept_fraction": keep.sum().item() / (n * c),
             "actor_loss": float("nan")}
    if keep.any():  # nothing kept: no actor step (Algorithm 2's update over an empty set)
        stats["actor_loss"] = actor_step(cfg, actor, opts["actor"], s, candidates, adv, keep, b["actor_taus"])
    for name in ["q1", "q2", "value", "actor"]:
        polyak(nets[f"target.{name}"], nets[name], cfg["polyak"])
    return stats


def actor_step(cfg, actor, opt, s, candidates, adv, keep, actor_taus):
    n = s.shape[0]
    states = keep.nonzero()[:, 0]
    kept_actions = candidates[keep]  # state-major, candidates in order
    counts = keep.sum(1)
    taus = torch.cat([actor_taus[i, :counts[i]] for i in range(n)], 0)
    a = adv[keep]
    kind = cfg["target"]["kind"]
    norm = cfg["weight_normalization"]
    if cfg["reference_quirks"] and kind in ("linear", "boltzmann"):
        # The reference normalises these over a size-1 axis: every weight is 1.
        w = torch.ones_like(a)
    elif kind == "exp_clipped":
        w = a.exp().clamp(max=cfg["target"]["clip"])
    elif kind == "boltzmann":
        # softmax(A / T) over the group the weights are normalised in (the state or the batch).
        t = cfg["target"]["temperature"]
        w = torch.cat([torch.softmax(adv[i][keep[i]] / t, 0) for i in range(n)]) if norm == "state" \
            else torch.softmax(a / t, 0)
    elif kind == "uniform":
        w = torch.ones_like(a)
    else:
        assert kind == "linear", kind
        w = a
    if norm == "batch":
        w, divisor = w / w.sum(), 1.0
    elif norm == "state":
        # Each state's kept weights sum to one; Algorithm 2's sum divided by the batch's N states.
        sums = torch.zeros(n, dtype=w.dtype).index_add_(0, states, w)
        w, divisor = w / sums[states], float(n)
    else:  # "none": raw weights and the reference's plain mean over (candidate, dimension)
        assert norm == "none", norm
        divisor = float(w.numel() * actor_taus.shape[2])
    w = w.float()
    opt.zero_grad()
    pred = actor.teacher_forced(s[states], taus, kept_actions)
    loss = (w[:, None] * quantile_huber(pred, kept_actions, taus, cfg["huber_kappa"])).sum() / divisor
    beyond = int(((kept_actions - pred).abs() > cfg["huber_kappa"]).sum())
    print(f"  {beyond} of {pred.numel()} quantile residuals beyond kappa (Huber's linear part)")
    loss.backward()
    if clip(cfg, "actor_grad_clip") is not None:
        torch.nn.utils.clip_grad_norm_(actor.parameters(), clip(cfg, "actor_grad_clip"))
    opt.step()
    return loss.item()


def fixture(inputs_path, out_path):
    inputs, meta = load(inputs_path)
    cfg = tomllib.loads(meta["config"])
    obs, act = int(meta["obs_dim"]), int(meta["act_dim"])
    if cfg["actor"] == "iqn":
        actor = IqnActor(obs, act, cfg["actor_hidden"], cfg["iqn_hidden"], cfg["cosine_features"])
    else:
        assert cfg["actor"] == "aiqn", cfg["actor"]
        actor = Actor(obs, cfg["actor_hidden"], cfg["cosine_features"], cfg["prev_action_embedding"] == "signed")
    nets = {
        "actor": loaded(actor, inputs, "init.actor"),
        "q1": loaded(critic(obs + act, cfg["critic_hidden"]), inputs, "init.q1"),
        "q2": loaded(critic(obs + act, cfg["critic_hidden"]), inputs, "init.q2"),
        "value": loaded(critic(obs, cfg["critic_hidden"]), inputs, "init.value"),
    }
    for name in list(nets):
        nets[f"target.{name}"] = copy.deepcopy(nets[name])
    lrs = {"actor": cfg["actor_lr"], "q1": cfg["critic_lr"], "q2": cfg["critic_lr"], "value": cfg["value_lr"]}
    opts = {name: torch.optim.Adam(nets[name].parameters(), lr=lr) for name, lr in lrs.items()}
    out = dict(inputs)
    k = 1
    while f"batch{k}.obs" in inputs:
        batch = {key.split(".", 1)[1]: v for key, v in inputs.items() if key.startswith(f"batch{k}.")}
        stats = iteration(cfg, nets, opts, batch)
        for name, net in nets.items():
            for p, v in net.state_dict().items():
                out[f"after{k}.{name}.{p}"] = v.clone()
        for name, v in stats.items():
            if not math.isnan(v):  # no actor loss where nothing was kept (safetensors readers refuse NaN)
                out[f"after{k}.{name}"] = torch.tensor([v], dtype=torch.float32)
        # Adam's moments under gac's checkpoint names: its first step moves a parameter by
        # lr sign(g) whatever |g| is, so the parameters alone test the gradients' signs.
        for name, opt in opts.items():
            for p, param in nets[name].named_parameters():
                for key in ("exp_avg", "exp_avg_sq"):
                    # An optimiser that never stepped (nothing kept) holds no state: zero moments.
                    state = opt.state.get(param, {})
                    out[f"after{k}.opt.{name}_opt.{p}.{key}"] = state[key].clone() if key in state \
                        else torch.zeros_like(param.detach())
        print(f"{meta['case']}, iteration {k}: " + ", ".join(f"{name} {v:.6g}" for name, v in stats.items()))
        k += 1
    # gac's checksum covers the inputs file only.
    meta = {key: v for key, v in meta.items() if key != "gac.checksum"}
    save(out_path, out, {**meta, "made_by": "benches/reference/make_gac_fixture.py"})
    print(f"wrote {out_path}")


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    fixtures = os.path.normpath(os.path.join(here, "..", "..", "crates", "gac-core", "tests", "fixtures"))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fixtures", default=fixtures, help="reads gac_<case>_inputs.safetensors, writes gac_<case>_update")
    args = ap.parse_args()
    torch.set_num_threads(1)
    names = sorted(n for n in os.listdir(args.fixtures) if n.startswith("gac_") and n.endswith("_inputs.safetensors"))
    assert names, f"no gac_<case>_inputs.safetensors in {args.fixtures}: run write_gac_inputs first"
    for name in names:
        fixture(os.path.join(args.fixtures, name), os.path.join(args.fixtures, name.replace("_inputs", "_update")))


if __name__ == "__main__":
    main()
