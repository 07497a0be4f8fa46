#!/usr/bin/env python3
"""One GAC training iteration (AIQN actor) in PyTorch f32 on the CPU, timed.

A PyTorch baseline for the Rust iteration bench, written from the paper's
Algorithm 2 (appendix B) and the authors' code's layer sizes, *without* the exact savings: like the authors'
code, every sampled row recomputes its own state embedding, its own prev-action embedding of
the constant first coordinate 0 and its own first GRU step, and the value target and the actor
candidates draw their own delayed-actor samples.

Sizes (--sizes paper, the Rust `paper` preset): obs 11, act 3, B 128, K 32, actor H 400,
64 cosine features, critics and value 400-300 leaky ReLU (0.01), twin critics.
--sizes fast (the Rust `fast` preset): H 128, 32 cosine features, critics 256-256, K 16.

One iteration, in this order (the brief's; Algorithm 2 fits the critics first, which changes
no cost):
  1. value step: K delayed-actor samples per state at s (B*K rows, autoregressive, one GRU step
     at a time); target critics Q1', Q2' on them; per critic the mean of the top ceil(0.7 K),
     min over the two -> y_v [B]; loss MSE(v(s), y_v); clip 5; Adam (lr 1e-3).
     (At s, as the paper says, not at s' as in the reference code.)
  2. critic step: y = r + gamma (1 - done) v'(s'); stored actions + U(-0.01, 0.01) (not
     clamped); loss MSE(Q1, y) + MSE(Q2, y); both critics are one module, one Adam
     (lr 1e-3), one joint clip at 5.
  3. actor step:
     a. candidates ("sampling + Q" in the breakdown): K delayed-actor samples per state
        + N(0, 0.01^2) noise (noise clamped at +-0.05, the Rust config's candidate_noise_clip,
        then the action clamped to [-1, 1]), and K uniform samples in [-1, 1]^3: 2K per state,
        B*2K rows; Q = min(Q1', Q2'); v' = v'(s); advantage A = Q - v'.
     b. keep rule: --keep-fraction F (default 0.5) keeps exactly round(F * 2K) candidates per
        state, those with the largest A (whatever their sign), so the number of rows the actor
        trains on, and hence the cost, is the same every iteration; --keep-fraction paper
        keeps A > 0 (Algorithm 2) and skips the update when nothing is kept.
        weights w = min(exp(A), 20), normalised to sum to 1 over each state's kept candidates.
     c. update ("actor update"): teacher-forced forward (one nn.GRU call over the 3 steps) on
        the kept candidates with fresh tau ~ U(0,1) per (candidate, dimension); Huber quantile
        loss, kappa 1: u = a_target - a_pred, rho = |tau - 1{u < 0}| * huber_kappa(u) / kappa;
        loss = (1/B) * sum_kept w * sum_dims rho  (Algorithm 2's 1/N, sum over kept, sum over
        dims; with per-state normalised weights this is the mean over the B states of each
        state's weighted per-candidate sum over dims); clip 1; Adam (lr 1e-4; fast 3e-4).
  4. Polyak 0.01 on the four target networks (actor, Q1, Q2 as one module, value), a loop
     over parameters as the authors wrote it.

The data are one fixed random batch (s, s' ~ N(0,1), a ~ U(-1,1), r ~ N(0,1), done ~
Bernoulli(0.05)): the cost depends only on the sizes and on the number of kept candidates.

FLOPs: only the matrix products, counted two ways. "analytic": 2 * rows * sum(in*out) for each
forward product, training passes counted as 3x forward (backward ~ 2x), all products as written
(including the first layer's unneeded input gradient). "counter": torch.utils.flop_counter
.FlopCounterMode over one extra, untimed iteration (it sees what autograd really runs: e.g. it
skips input gradients nobody needs and the h0 = 0 weight gradient of the GRU).

Usage:
    python benches/reference/gac_iteration.py [--sizes paper|fast]
        [--threads 2] [--warmup 3] [--iters 15] [--keep-fraction 0.5|paper] [--autocast]
        [--seed 0] [--no-flops] [--json out.json]
    python benches/reference/gac_iteration.py --check [--check-iters 40]

Run timings only on a quiet machine, never next to another timed job, and state the thread
count: PyTorch with 2 threads on 2 busy cores collapses.
"""

import argparse
import contextlib
import json
import math
import platform
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

SLOPE = 0.01
OBS, ACT = 11, 3

SIZES = {
    # the Rust presets (crates/gac-core/src/config.rs)
    "paper": dict(hidden=400, cos=64, critic=(400, 300), K=32, B=128, actor_lr=1e-4),
    "fast": dict(hidden=128, cos=32, critic=(256, 256), K=16, B=128, actor_lr=3e-4),
}
GAMMA = 0.99
POLYAK = 0.01
CRITIC_LR = 1e-3
VALUE_LR = 1e-3
ACTOR_CLIP, CRITIC_CLIP, VALUE_CLIP = 1.0, 5.0, 5.0
VALUE_TOP = 0.7
CAND_NOISE, CAND_NOISE_CLIP = 0.01, 0.05
CRITIC_ACTION_NOISE = 0.01
KAPPA = 1.0
WEIGHT_CLIP = 20.0

PHASES = ["value_step", "critic_step", "candidates", "actor_update", "polyak"]


def cos_features(x, n):
    """cos(pi * i * x), i = 1..n, appended as a last axis."""
    i = torch.arange(1, n + 1, dtype=torch.float32, device=x.device)
    return torch.cos(math.pi * x.unsqueeze(-1) * i)


class Actor(nn.Module):
    """AIQN actor as in REFERENCE.md: GRU over the action dimensions."""

    def __init__(self, obs, act, hidden, n_cos):
        super().__init__()
        self.act, self.hidden, self.n_cos = act, hidden, n_cos
        self.state_emb = nn.Linear(obs, hidden)
        self.tau_emb = nn.Linear(n_cos, hidden)
        self.prev_emb = nn.Linear(n_cos, hidden)
        self.gru = nn.GRU(2 * hidden, hidden)
        self.head = nn.Sequential(nn.Linear(hidden, hidden), nn.LeakyReLU(SLOPE), nn.Linear(hidden, 1))

    def _out(self, g, t):
        return torch.tanh(self.head(g * t)).squeeze(-1)

    def teacher_forced(self, state, tau, target):
        """state [N, obs], tau [N, D], target [N, D] -> prediction [N, D]; one nn.GRU call."""
        n = state.shape[0]
        s = F.leaky_relu(self.state_emb(state), SLOPE)  # [N, H]
        prev = torch.cat([torch.zeros(n, 1, dtype=target.dtype), target[:, :-1]], dim=1)  # [N, D]
        p = F.leaky_relu(self.prev_emb(cos_features(prev, self.n_cos)), SLOPE)  # [N, D, H]
        x = torch.cat([s.unsqueeze(0).expand(self.act, n, self.hidden), p.transpose(0, 1)], dim=-1)
        g, _ = self.gru(x)  # [D, N, H], time major, h0 = 0
        t = self.tau_emb(cos_features(tau, self.n_cos)).transpose(0, 1)  # [D, N, H]
        return self._out(g, t).transpose(0, 1)  # [N, D]

    def sample(self, state, tau):
        """Autoregressive: state [N, obs], tau [N, D] -> action [N, D], feeding back its own
        outputs, one GRU step at a time (the first step sees previous action 0)."""
        n = state.shape[0]
        s = F.leaky_relu(self.state_emb(state), SLOPE)
        prev = torch.zeros(n, dtype=state.dtype)
        h = None
        outs = []
        for d in range(self.act):
            p = F.leaky_relu(self.prev_emb(cos_features(prev, self.n_cos)), SLOPE)
            x = torch.cat([s, p], dim=-1).unsqueeze(0)  # [1, N, 2H]
            g, h = self.gru(x, h)
            t = self.tau_emb(cos_features(tau[:, d], self.n_cos))
            a = self._out(g[0], t)  # [N]
            outs.append(a)
            prev = a
        return torch.stack(outs, dim=1)


def mlp(sizes):
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.LeakyReLU(SLOPE))
    return nn.Sequential(*layers)


class TwinCritic(nn.Module):
    def __init__(self, obs, act, hidden):
        super().__init__()
        self.q1 = mlp([obs + act, *hidden, 1])
        self.q2 = mlp([obs + act, *hidden, 1])

    def forward(self, s, a):
        x = torch.cat([s, a], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class Value(nn.Module):
    def __init__(self, obs, hidden):
        super().__init__()
        self.v = mlp([obs, *hidden, 1])

    def forward(self, s):
        return self.v(s).squeeze(-1)


def huber_quantile(pred, target, tau, kappa=KAPPA):
    """Per-element rho = |tau - 1{u<0}| * huber_kappa(u) / kappa, u = target - pred."""
    u = target - pred
    au = u.abs()
    huber = torch.where(au <= kappa, 0.5 * u * u, kappa * (au - 0.5 * kappa))
    return (tau - (u < 0).to(u.dtype)).abs() * huber / kappa


def clone_frozen(m):
    import copy

    t = copy.deepcopy(m)
    for p in t.parameters():
        p.requires_grad_(False)
    return t


class GAC:
    def __init__(self, sizes, keep_fraction, autocast, seed):
        self.z = sizes
        self.keep_fraction = keep_fraction  # float, or None for the paper's A > 0 rule
        self.autocast = autocast
        torch.manual_seed(seed)
        H, C, hid = sizes["hidden"], sizes["cos"], sizes["critic"]
        self.actor = Actor(OBS, ACT, H, C)
        self.critic = TwinCritic(OBS, ACT, hid)
        self.value = Value(OBS, hid)
        self.actor_t = clone_frozen(self.actor)
        self.critic_t = clone_frozen(self.critic)
        self.value_t = clone_frozen(self.value)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=sizes["actor_lr"])
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=CRITIC_LR)
        self.opt_value = torch.optim.Adam(self.value.parameters(), lr=VALUE_LR)
        self.last = {}

    def ac(self):
        if self.autocast:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def n_keep(self):
        two_k = 2 * self.z["K"]
        return min(two_k, max(1, round(self.keep_fraction * two_k)))

    # ---- phases -------------------------------------------------------------------------
    def value_step(self, s):
        B, K = s.shape[0], self.z["K"]
        with torch.no_grad(), self.ac():
            s_rep = s.repeat_interleave(K, dim=0)  # [B*K, obs], state-major
            a = self.actor_t.sample(s_rep, torch.rand(B * K, ACT))
            q1, q2 = self.critic_t(s_rep, a)
            top = math.ceil(VALUE_TOP * K)
            m1 = q1.float().view(B, K).topk(top, dim=1).values.mean(1)
            m2 = q2.float().view(B, K).topk(top, dim=1).values.mean(1)
            y_v = torch.minimum(m1, m2)
        with self.ac():
            loss = F.mse_loss(self.value(s).float(), y_v)
        self.opt_value.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.value.parameters(), VALUE_CLIP)
        self.opt_value.step()
        self.last["value_loss"] = loss.item()

    def critic_step(self, s, a, r, s2, done):
        with torch.no_grad(), self.ac():
            y = r + GAMMA * (1.0 - done) * self.value_t(s2).float()
        a_noisy = a + (torch.rand_like(a) * 2.0 - 1.0) * CRITIC_ACTION_NOISE
        with self.ac():
            q1, q2 = self.critic(s, a_noisy)
            loss = F.mse_loss(q1.float(), y) + F.mse_loss(q2.float(), y)
        self.opt_critic.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), CRITIC_CLIP)
        self.opt_critic.step()
        self.last["critic_loss"] = loss.item()

    def candidates(self, s):
        """-> (kept states [M, obs], kept actions [M, D], weights [M]) or None."""
        B, K = s.shape[0], self.z["K"]
        with torch.no_grad(), self.ac():
            s_rep = s.repeat_interleave(K, dim=0)
            pol = self.actor_t.sample(s_rep, torch.rand(B * K, ACT)).float()
            noise = (torch.randn_like(pol) * CAND_NOISE).clamp(-CAND_NOISE_CLIP, CAND_NOISE_CLIP)
            pol = (pol + noise).clamp(-1.0, 1.0).view(B, K, ACT)
            uni = (torch.rand(B, K, ACT) * 2.0 - 1.0)
            cand = torch.cat([pol, uni], dim=1)  # [B, 2K, D]
            s_rep2 = s.repeat_interleave(2 * K, dim=0)  # [B*2K, obs]
            q1, q2 = self.critic_t(s_rep2, cand.view(B * 2 * K, ACT))
            q = torch.minimum(q1, q2).float().view(B, 2 * K)
            v = self.value_t(s).float()  # [B]
            adv = q - v.unsqueeze(1)  # [B, 2K]
            # exp(A) clipped at 20, written so that no inf appears
            w = torch.exp(adv.clamp(max=math.log(WEIGHT_CLIP)))
            if self.keep_fraction is not None:
                nk = self.n_keep()
                idx = adv.topk(nk, dim=1).indices  # [B, nk]
                wk = w.gather(1, idx)
                wk = wk / wk.sum(1, keepdim=True)
                acts = cand.gather(1, idx.unsqueeze(-1).expand(B, nk, ACT)).reshape(B * nk, ACT)
                states = s.repeat_interleave(nk, dim=0)
                weights = wk.reshape(B * nk)
            else:
                mask = adv > 0
                if not bool(mask.any()):
                    return None
                wm = torch.where(mask, w, torch.zeros_like(w))
                wm = wm / wm.sum(1, keepdim=True).clamp_min(1e-30)
                acts = cand[mask]  # [M, D]
                states = s.unsqueeze(1).expand(B, 2 * K, OBS)[mask]
                weights = wm[mask]
        self.last["kept"] = acts.shape[0]
        return states, acts, weights

    def actor_loss(self, states, acts, weights, tau, B):
        with self.ac():
            pred = self.actor.teacher_forced(states, tau, acts).float()
        rho = huber_quantile(pred, acts, tau)  # [M, D]
        return (weights * rho.sum(1)).sum() / B

    def actor_update(self, kept, B):
        if kept is None:
            self.last["actor_loss"] = float("nan")
            self.last["kept"] = 0
            return
        states, acts, weights = kept
        tau = torch.rand(acts.shape[0], ACT)
        loss = self.actor_loss(states, acts, weights, tau, B)
        self.opt_actor.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), ACTOR_CLIP)
        self.opt_actor.step()
        self.last["actor_loss"] = loss.item()

    def polyak(self):
        with torch.no_grad():
            for net, tgt in ((self.actor, self.actor_t), (self.critic, self.critic_t), (self.value, self.value_t)):
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.mul_(1.0 - POLYAK).add_(p, alpha=POLYAK)

    def iteration(self, batch):
        """One iteration; returns seconds per phase."""
        s, a, r, s2, done = batch
        B = s.shape[0]
        t = [time.perf_counter()]
        self.value_step(s)
        t.append(time.perf_counter())
        self.critic_step(s, a, r, s2, done)
        t.append(time.perf_counter())
        kept = self.candidates(s)
        t.append(time.perf_counter())
        self.actor_update(kept, B)
        t.append(time.perf_counter())
        self.polyak()
        t.append(time.perf_counter())
        return {name: t[i + 1] - t[i] for i, name in enumerate(PHASES)}


def random_batch(B, seed):
    g = torch.Generator().manual_seed(seed + 12345)
    s = torch.randn(B, OBS, generator=g)
    a = torch.rand(B, ACT, generator=g) * 2 - 1
    r = torch.randn(B, generator=g)
    s2 = torch.randn(B, OBS, generator=g)
    done = (torch.rand(B, generator=g) < 0.05).float()
    return s, a, r, s2, done


# ---- FLOPs ---------------------------------------------------------------------------------
def analytic_flops(z, kept_rows):
    """Matrix products only; 2 * rows * sum(in * out) per forward, training = 3x forward."""
    H, C, (h1, h2), K, B = z["hidden"], z["cos"], z["critic"], z["K"], z["B"]
    actor_row = 2 * (OBS * H + ACT * (C * H + C * H + 2 * H * 3 * H + H * 3 * H + H * H + H))
    q_row = 2 * ((OBS + ACT) * h1 + h1 * h2 + h2)  # one critic
    v_row = 2 * (OBS * h1 + h1 * h2 + h2)
    BK = B * K
    parts = {
        "value_step": actor_row * BK + 2 * q_row * BK + 3 * v_row * B,
        "critic_step": v_row * B + 3 * 2 * q_row * B,
        "candidates": actor_row * BK + 2 * q_row * 2 * BK + v_row * B,
        "actor_update": 3 * actor_row * kept_rows,
        "polyak": 0,
    }
    parts["total"] = sum(parts.values())
    return parts


def counter_flops(agent, batch):
    from torch.utils.flop_counter import FlopCounterMode

    s, a, r, s2, done = batch
    out = {}
    fc = FlopCounterMode(display=False)
    with fc:
        agent.value_step(s)
    out["value_step"] = fc.get_total_flops()
    fc = FlopCounterMode(display=False)
    with fc:
        agent.critic_step(s, a, r, s2, done)
    out["critic_step"] = fc.get_total_flops()
    fc = FlopCounterMode(display=False)
    with fc:
        kept = agent.candidates(s)
    out["candidates"] = fc.get_total_flops()
    fc = FlopCounterMode(display=False)
    with fc:
        agent.actor_update(kept, s.shape[0])
    out["actor_update"] = fc.get_total_flops()
    agent.polyak()
    out["polyak"] = 0
    out["total"] = sum(out.values())
    out["kept_rows"] = agent.last.get("kept", 0)
    return out


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


# ---- checks --------------------------------------------------------------------------------
def run_checks(z, keep_fraction, autocast, seed, iters):
    torch.manual_seed(seed)
    ok = True

    def check(cond, msg):
        nonlocal ok
        print(("ok   " if cond else "FAIL ") + msg)
        ok = ok and bool(cond)

    agent = GAC(z, keep_fraction, autocast, seed)
    B, K = z["B"], z["K"]
    batch = random_batch(B, seed)
    s = batch[0]
    n_act = sum(p.numel() for p in agent.actor.parameters())
    n_gru = sum(p.numel() for p in agent.actor.gru.parameters())
    print(f"actor parameters {n_act} (GRU {n_gru}, {100 * n_gru / n_act:.1f}%)")

    # shapes and ranges of sampling
    with torch.no_grad():
        st = s.repeat_interleave(K, 0)
        tau = torch.rand(B * K, ACT)
        a = agent.actor.sample(st, tau)
        check(a.shape == (B * K, ACT), f"sample shape {tuple(a.shape)} == ({B * K}, {ACT})")
        check(bool((a.abs() <= 1).all()), "samples in [-1, 1]")
        # teacher forcing on the actor's own samples with the same taus reproduces them
        tf = agent.actor.teacher_forced(st, tau, a)
        err = (tf - a).abs().max().item()
        check(err < 1e-5, f"teacher_forced(own samples) == sample, max err {err:.2e}")
        # a hand-written step loop reproduces nn.GRU's teacher-forced pass
        act = agent.actor
        tgt = torch.rand(64, ACT) * 2 - 1
        ta = torch.rand(64, ACT)
        sv = s[:64]
        se = F.leaky_relu(act.state_emb(sv), SLOPE)
        Wih, Whh, bih, bhh = act.gru.weight_ih_l0, act.gru.weight_hh_l0, act.gru.bias_ih_l0, act.gru.bias_hh_l0
        h = torch.zeros(64, act.hidden)
        outs = []
        for d in range(ACT):
            prev = torch.zeros(64) if d == 0 else tgt[:, d - 1]
            p = F.leaky_relu(act.prev_emb(cos_features(prev, act.n_cos)), SLOPE)
            x = torch.cat([se, p], 1)
            gi, gh = x @ Wih.T + bih, h @ Whh.T + bhh
            ir, iz, inn = gi.chunk(3, 1)
            hr, hz, hn = gh.chunk(3, 1)
            rg, zg = torch.sigmoid(ir + hr), torch.sigmoid(iz + hz)
            ng = torch.tanh(inn + rg * hn)
            h = (1 - zg) * ng + zg * h
            t = act.tau_emb(cos_features(ta[:, d], act.n_cos))
            outs.append(torch.tanh(act.head(h * t)).squeeze(-1))
        manual = torch.stack(outs, 1)
        err = (manual - act.teacher_forced(sv, ta, tgt)).abs().max().item()
        check(err < 1e-5, f"hand-written GRU loop == teacher_forced, max err {err:.2e}")

    # the Huber quantile loss on known values
    u_pred = torch.tensor([0.0, 0.0, 0.0, 0.0])
    u_tgt = torch.tensor([0.5, -0.5, 2.0, -2.0])
    u_tau = torch.tensor([0.25, 0.25, 0.25, 0.25])
    want = torch.tensor([0.25 * 0.125, 0.75 * 0.125, 0.25 * 1.5, 0.75 * 1.5])
    err = (huber_quantile(u_pred, u_tgt, u_tau) - want).abs().max().item()
    check(err < 1e-7, f"huber quantile loss on known values, max err {err:.2e}")

    # candidate set
    kept = agent.candidates(s)
    if keep_fraction is not None:
        nk = agent.n_keep()
        check(kept[1].shape == (B * nk, ACT), f"kept actions shape {tuple(kept[1].shape)} == ({B * nk}, {ACT})")
        wsum = kept[2].view(B, nk).sum(1)
        check(bool(torch.allclose(wsum, torch.ones(B), atol=1e-5)), "weights sum to 1 per state")
    else:
        print(f"     paper rule: kept {0 if kept is None else kept[1].shape[0]} of {B * 2 * K}")
    check(kept is None or bool((kept[1].abs() <= 1).all()), "candidates in [-1, 1]")

    # learning on a fixed batch: a probe actor loss with frozen candidates, weights and taus,
    # re-evaluated after each iteration; the iteration's own critic and value losses
    probe = agent.candidates(s)
    if probe is None:  # the paper rule can keep nothing at initialisation: probe with a fraction
        agent.keep_fraction = 0.5
        probe = agent.candidates(s)
        agent.keep_fraction = keep_fraction
    probe_tau = torch.rand(probe[1].shape[0], ACT)
    hist = []
    for it in range(iters):
        agent.iteration(batch)
        with torch.no_grad():
            pl = agent.actor_loss(*probe, probe_tau, B).item()
        hist.append((pl, agent.last["actor_loss"], agent.last["critic_loss"], agent.last["value_loss"], agent.last["kept"]))
        if it % 5 == 0 or it == iters - 1:
            print(f"  iter {it:3d}: probe actor loss {pl:.5f}  actor loss {hist[-1][1]:.5f}  "
                  f"critic loss {hist[-1][2]:.4f}  value loss {hist[-1][3]:.4f}  kept {hist[-1][4]}")
    first, last = hist[0], hist[-1]
    check(last[0] < first[0], f"probe actor loss decreases: {first[0]:.5f} -> {last[0]:.5f}")
    check(last[2] < first[2], f"critic loss decreases on the fixed batch: {first[2]:.4f} -> {last[2]:.4f}")
    print("all checks passed" if ok else "SOME CHECKS FAILED")
    return ok


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", choices=sorted(SIZES), default="paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--keep-fraction", default="0.5",
                    help="fraction of each state's 2K candidates kept (top by Q - v), or 'paper' for the A > 0 rule")
    ap.add_argument("--autocast", action="store_true", help='run under torch.autocast("cpu", dtype=torch.bfloat16)')
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-flops", action="store_true", help="skip the FlopCounterMode iteration")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--check", action="store_true", help="run the sanity checks instead of timing")
    ap.add_argument("--check-iters", type=int, default=40)
    args = ap.parse_args()

    if args.keep_fraction.lower() == "paper":
        keep = None
    else:
        keep = float(args.keep_fraction)
        if not 0.0 < keep <= 1.0:
            ap.error("--keep-fraction must lie in (0, 1] or be 'paper'")
    torch.set_num_threads(args.threads)
    z = SIZES[args.sizes]

    if args.check:
        sys.exit(0 if run_checks(z, keep, args.autocast, args.seed, args.check_iters) else 1)

    agent = GAC(z, keep, args.autocast, args.seed)
    batch = random_batch(z["B"], args.seed)
    for _ in range(args.warmup):
        agent.iteration(batch)
    totals, phases, kept = [], {p: [] for p in PHASES}, []
    for _ in range(args.iters):
        t0 = time.perf_counter()
        ph = agent.iteration(batch)
        totals.append(time.perf_counter() - t0)
        for p in PHASES:
            phases[p].append(ph[p])
        kept.append(agent.last["kept"])

    med = statistics.median(totals)
    breakdown = {p: statistics.median(v) for p, v in phases.items()}
    kept_med = statistics.median(kept)
    fl = analytic_flops(z, kept_med)
    res = {
        "bench": "gac_iteration",
        "sizes": args.sizes,
        "size_params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in z.items()},
        "median_s": med,
        "min_s": min(totals),
        "iters_s": totals,
        "breakdown_median_s": breakdown,
        "kept_rows_median": kept_med,
        "candidate_rows": z["B"] * 2 * z["K"],
        "keep_fraction": "paper" if keep is None else keep,
        "autocast": args.autocast,
        "threads": args.threads,
        "warmup": args.warmup,
        "iters": args.iters,
        "torch_version": torch.__version__,
        "cpu_model": cpu_model(),
        "loss_normalisation": "sum over kept of w * sum over dims of rho, divided by B; w normalised per state",
        "flops_analytic": fl,
        "gflops_per_s_analytic": fl["total"] / med / 1e9,
    }
    if not args.no_flops:
        res["flops_counter"] = counter_flops(agent, batch)

    print(f"GAC iteration, sizes {args.sizes}, threads {args.threads}, autocast {args.autocast}, "
          f"keep {res['keep_fraction']}, torch {torch.__version__}, {res['cpu_model']}")
    print(f"kept rows (median) {kept_med:g} of {res['candidate_rows']}")
    print(f"median {med * 1e3:.1f} ms per iteration (min {min(totals) * 1e3:.1f} ms, {args.iters} iters after {args.warmup} warm-up)")
    print("| phase | median ms | analytic GFLOP |")
    print("|---|---|---|")
    for p in PHASES:
        print(f"| {p} | {breakdown[p] * 1e3:.2f} | {fl[p] / 1e9:.2f} |")
    print(f"| total (sum of medians) | {sum(breakdown.values()) * 1e3:.2f} | {fl['total'] / 1e9:.2f} |")
    print(f"analytic {fl['total'] / 1e9:.1f} GFLOP -> {res['gflops_per_s_analytic']:.0f} GFLOP/s")
    if "flops_counter" in res:
        fc = res["flops_counter"]
        print("FlopCounterMode (one extra iteration, kept {}): ".format(fc["kept_rows"])
              + ", ".join(f"{p} {fc[p] / 1e9:.2f}" for p in PHASES) + f", total {fc['total'] / 1e9:.1f} GFLOP")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
