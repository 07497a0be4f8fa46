#!/usr/bin/env python3
"""Write small PyTorch reference states for the gac-nn Rust tests (llm.c style).

Each fixture is a safetensors file holding parameters, inputs, outputs and gradients of a
tiny module, computed by PyTorch in float32 on the CPU with one thread. The Rust tests load
these files and compare tensor by tensor. The naming contract is documented in
benches/reference/README.md; the Rust tests rely on it, so do not rename tensors.

In every fixture the scalar loss is  loss = (output * upstream).sum()  with a fixed random
`upstream` tensor saved in the file, so d loss / d output = upstream, and the saved
gradients are exactly the vector-Jacobian products the Rust backward passes compute.

Usage:
    python benches/reference/make_nn_fixtures.py \
        [--out crates/gac-nn/tests/fixtures]

Requirements: torch, safetensors, numpy. The generated files are committed, so CI never
needs PyTorch.
"""

import argparse
import json
import math
import os
import struct

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import save_file

SLOPE = 0.01  # leaky ReLU slope used everywhere in GAC

# Fixed per-fixture seeds, so that adding or reordering fixtures never changes the others.
SEED_LINEAR = 1001
SEED_ACTIVATIONS = 1002
SEED_COSINE = 1003
SEED_GRU = 1004
SEED_COMPOSITE = 1005


def _t(x):
    """A detached, contiguous, float32 CPU copy (safetensors rejects shared storage)."""
    return x.detach().to(torch.float32).contiguous().clone()


def _meta(**kw):
    meta = {k: str(v) for k, v in kw.items()}
    meta["torch_version"] = torch.__version__
    meta["dtype"] = "float32"
    meta["loss"] = "(output * upstream).sum()"
    meta["generator"] = "benches/reference/make_nn_fixtures.py"
    return meta


def _save(tensors, meta, out_dir, name):
    tensors = {k: _t(v) for k, v in tensors.items()}
    for k, v in tensors.items():
        assert v.dtype == torch.float32, k
        assert torch.isfinite(v).all(), k
    path = os.path.join(out_dir, name)
    save_file(tensors, path, metadata=meta)
    _canonicalise_header(path)
    return path


def _canonicalise_header(path):
    """Rewrite the safetensors JSON header with sorted keys.

    save_file stores the metadata through a Rust HashMap, so its key order (and so the file's
    bytes) changes from run to run although every tensor is bit-identical. Sorting the header
    makes reruns byte-identical, so regenerating the committed fixtures shows no git diff.
    The tensor data and offsets are untouched; only the header text and its length change.
    """
    with open(path, "rb") as f:
        raw = f.read()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n].decode("utf-8"))
    data = raw[8 + n:]
    meta = header.pop("__metadata__", None)
    out = {}
    if meta is not None:
        out["__metadata__"] = dict(sorted(meta.items()))
    for k in sorted(header):
        out[k] = header[k]
    text = json.dumps(out, separators=(",", ":"), ensure_ascii=True).encode("utf-8")
    text += b" " * ((8 - len(text) % 8) % 8)  # keep the data 8-byte aligned, as save_file does
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text + data)


def cos_features(x, n):
    """cos(pi * i * x) for i = 1..n; x [...] -> [..., n]."""
    i = torch.arange(1, n + 1, dtype=torch.float32)
    return torch.cos(math.pi * i * x.unsqueeze(-1))


# --------------------------------------------------------------------------------------
# a) Linear + Adam with gradient-norm clipping
# --------------------------------------------------------------------------------------
def make_linear(out_dir):
    torch.manual_seed(SEED_LINEAR)
    n_in, n_out, batch = 7, 5, 4
    lin = nn.Linear(n_in, n_out)  # PyTorch default init: U(+-1/sqrt(fan_in)) for both
    x = torch.randn(batch, n_in)
    upstream = torch.randn(batch, n_out)
    w0 = _t(lin.weight)
    b0 = _t(lin.bias)

    xg = x.clone().requires_grad_(True)
    y = lin(xg)
    (y * upstream).sum().backward()
    t = {
        "weight": w0,
        "bias": b0,
        "input": x,
        "output": y,
        "upstream": upstream,
        "grad.weight": lin.weight.grad,
        "grad.bias": lin.bias.grad,
        "grad.input": xg.grad,
    }

    # Adam: restart from the same initial weights, same loss, same input.
    lr, betas, eps, max_norm, steps = 1e-2, (0.9, 0.999), 1e-8, 0.5, 3
    lin2 = nn.Linear(n_in, n_out)
    with torch.no_grad():
        lin2.weight.copy_(w0)
        lin2.bias.copy_(b0)
    params = [lin2.weight, lin2.bias]
    # foreach=False: the plain single-tensor reference implementation (same maths).
    opt = torch.optim.Adam(params, lr=lr, betas=betas, eps=eps, foreach=False)
    norms = []
    for step in range(1, steps + 1):
        opt.zero_grad(set_to_none=True)
        (lin2(x) * upstream).sum().backward()
        total_norm = torch.nn.utils.clip_grad_norm_(params, max_norm=max_norm)
        norms.append(float(total_norm))
        if step == 1:
            assert float(total_norm) > max_norm, f"clip does not bind: {float(total_norm)}"
        opt.step()
        t[f"adam.step{step}.weight"] = _t(lin2.weight)
        t[f"adam.step{step}.bias"] = _t(lin2.bias)
        t[f"adam.step{step}.total_norm"] = total_norm.reshape(1)
    st_w = opt.state[lin2.weight]
    st_b = opt.state[lin2.bias]
    t["adam.exp_avg.weight"] = st_w["exp_avg"]
    t["adam.exp_avg_sq.weight"] = st_w["exp_avg_sq"]
    t["adam.exp_avg.bias"] = st_b["exp_avg"]
    t["adam.exp_avg_sq.bias"] = st_b["exp_avg_sq"]

    # The loss is linear in (weight, bias), so the gradient above is the same at every step
    # and Adam's update is about lr * sign(g) each time. A second run with a different input
    # and upstream per step makes the moments differ between steps; its last step is scaled
    # so that the clip does NOT bind (total norm < max_norm: clip coefficient clamped to 1).
    lin3 = nn.Linear(n_in, n_out)
    with torch.no_grad():
        lin3.weight.copy_(w0)
        lin3.bias.copy_(b0)
    params3 = [lin3.weight, lin3.bias]
    opt3 = torch.optim.Adam(params3, lr=lr, betas=betas, eps=eps, foreach=False)
    norms_v = []
    for step in range(1, steps + 1):
        xs = torch.randn(batch, n_in)
        us = torch.randn(batch, n_out)
        if step == steps:
            xs = xs * 0.02
            us = us * 0.1
        opt3.zero_grad(set_to_none=True)
        (lin3(xs) * us).sum().backward()
        total_norm = torch.nn.utils.clip_grad_norm_(params3, max_norm=max_norm)
        norms_v.append(float(total_norm))
        opt3.step()
        t[f"adam_varying.step{step}.input"] = xs
        t[f"adam_varying.step{step}.upstream"] = us
        t[f"adam_varying.step{step}.weight"] = _t(lin3.weight)
        t[f"adam_varying.step{step}.bias"] = _t(lin3.bias)
        t[f"adam_varying.step{step}.total_norm"] = total_norm.reshape(1)
    assert norms_v[0] > max_norm and norms_v[-1] < max_norm, norms_v
    st_w = opt3.state[lin3.weight]
    st_b = opt3.state[lin3.bias]
    t["adam_varying.exp_avg.weight"] = st_w["exp_avg"]
    t["adam_varying.exp_avg_sq.weight"] = st_w["exp_avg_sq"]
    t["adam_varying.exp_avg.bias"] = st_b["exp_avg"]
    t["adam_varying.exp_avg_sq.bias"] = st_b["exp_avg_sq"]

    meta = _meta(
        adam_varying_total_norms=",".join(f"{v:.9g}" for v in norms_v),
        seed=SEED_LINEAR, in_features=n_in, out_features=n_out, batch=batch,
        adam_lr=lr, adam_beta1=betas[0], adam_beta2=betas[1], adam_eps=eps,
        adam_weight_decay=0.0, adam_steps=steps, clip_max_norm=max_norm,
        clip_norm_type=2.0, clip_total_norms=",".join(f"{v:.9g}" for v in norms),
    )
    return _save(t, meta, out_dir, "linear.safetensors"), norms + norms_v


# --------------------------------------------------------------------------------------
# b) activations
# --------------------------------------------------------------------------------------
def make_activations(out_dir):
    torch.manual_seed(SEED_ACTIVATIONS)
    rows, cols = 6, 5
    x = torch.randn(rows, cols) * 2.0
    # keep every value at least 0.05 away from 0 (the derivative's kink), keep the sign
    sign = torch.where(x >= 0, torch.ones_like(x), -torch.ones_like(x))
    x = torch.where(x.abs() < 0.05, sign * (0.05 + x.abs()), x)
    assert (x > 0).any() and (x < 0).any()
    upstream = torch.randn(rows, cols)
    t = {"input": x, "upstream": upstream}
    fns = {
        "leaky_relu": lambda v: F.leaky_relu(v, negative_slope=SLOPE),
        "relu": F.relu,
        "tanh": torch.tanh,
    }
    for name, fn in fns.items():
        xg = x.clone().requires_grad_(True)
        y = fn(xg)
        (y * upstream).sum().backward()
        t[f"{name}.output"] = y
        t[f"grad.{name}.input"] = xg.grad
    meta = _meta(seed=SEED_ACTIVATIONS, rows=rows, cols=cols, leaky_relu_slope=SLOPE,
                 min_abs_input=0.05)
    return _save(t, meta, out_dir, "activations.safetensors")


# --------------------------------------------------------------------------------------
# c) cosine embedding
# --------------------------------------------------------------------------------------
def make_cosine(out_dir):
    torch.manual_seed(SEED_COSINE)
    n, m = 6, 5
    t = {}
    x = torch.rand(m)                      # [0, 1)
    xs = torch.rand(m) * 2.0 - 1.0         # [-1, 1)
    for suffix, xv in (("", x), ("_signed", xs)):
        upstream = torch.randn(m, n)
        xg = xv.clone().requires_grad_(True)
        y = cos_features(xg, n)
        (y * upstream).sum().backward()
        t[f"input{suffix}"] = xv
        t[f"output{suffix}"] = y
        t[f"upstream{suffix}"] = upstream
        t[f"grad.input{suffix}"] = xg.grad
    meta = _meta(seed=SEED_COSINE, n_cos=n, len=m, formula="cos(pi * i * x), i = 1..n_cos",
                 input_range="[0,1)", input_signed_range="[-1,1)")
    return _save(t, meta, out_dir, "cosine.safetensors")


# --------------------------------------------------------------------------------------
# d) GRU
# --------------------------------------------------------------------------------------
def make_gru(out_dir):
    torch.manual_seed(SEED_GRU)
    n_in, hid, steps, batch = 6, 5, 4, 3
    gru = nn.GRU(input_size=n_in, hidden_size=hid, num_layers=1, batch_first=False)
    x = torch.randn(steps, batch, n_in)
    h0 = torch.randn(1, batch, hid)
    upstream = torch.randn(steps, batch, hid)
    upstream_zero = torch.randn(steps, batch, hid)
    pnames = ["weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"]
    t = {p: getattr(gru, p) for p in pnames}
    t["input"] = x
    t["h0"] = h0
    t["upstream"] = upstream

    # case 1: given h0
    gru.zero_grad(set_to_none=True)
    xg = x.clone().requires_grad_(True)
    hg = h0.clone().requires_grad_(True)
    y, _ = gru(xg, hg)
    (y * upstream).sum().backward()
    t["output"] = y
    for p in pnames:
        t[f"grad.{p}"] = _t(getattr(gru, p).grad)
    t["grad.input"] = xg.grad
    t["grad.h0"] = hg.grad

    # manual check of the gate convention (r, z, n), so the README's formulas are right
    with torch.no_grad():
        w_ih, w_hh, b_ih, b_hh = (getattr(gru, p) for p in pnames)
        h = h0[0]
        for s in range(steps):
            gi = x[s] @ w_ih.T + b_ih
            gh = h @ w_hh.T + b_hh
            i_r, i_z, i_n = gi.chunk(3, dim=1)
            h_r, h_z, h_n = gh.chunk(3, dim=1)
            r = torch.sigmoid(i_r + h_r)
            z = torch.sigmoid(i_z + h_z)
            nn_ = torch.tanh(i_n + r * h_n)
            h = (1 - z) * nn_ + z * h
            assert torch.allclose(h, y[s], atol=1e-6), "GRU convention check failed"

    # case 2: h0 = 0 (no h0 passed)
    gru.zero_grad(set_to_none=True)
    xg = x.clone().requires_grad_(True)
    y0, _ = gru(xg)
    (y0 * upstream_zero).sum().backward()
    t["zero_h0.output"] = y0
    t["zero_h0.upstream"] = upstream_zero
    for p in pnames:
        t[f"zero_h0.grad.{p}"] = _t(getattr(gru, p).grad)
    t["zero_h0.grad.input"] = xg.grad

    meta = _meta(seed=SEED_GRU, input_size=n_in, hidden_size=hid, seq_len=steps, batch=batch,
                 num_layers=1, batch_first="false", gate_order="r,z,n",
                 n_gate="tanh(W_in x + b_in + r * (W_hn h + b_hn))",
                 h_update="(1 - z) * n + z * h")
    return _save(t, meta, out_dir, "gru.safetensors")


# --------------------------------------------------------------------------------------
# e) composite: a tiny GAC AIQN actor (teacher-forced)
# --------------------------------------------------------------------------------------
class TinyAIQNActor(nn.Module):
    def __init__(self, obs_dim, hidden, n_cos):
        super().__init__()
        self.n_cos = n_cos
        self.state_emb = nn.Linear(obs_dim, hidden)
        self.tau_emb = nn.Linear(n_cos, hidden)
        self.prev_emb = nn.Linear(n_cos, hidden)
        self.gru = nn.GRU(input_size=2 * hidden, hidden_size=hidden)
        self.head = nn.Sequential(nn.Linear(hidden, hidden), nn.LeakyReLU(SLOPE),
                                  nn.Linear(hidden, 1))

    def forward(self, state, tau, target_action):
        # state [B, obs], tau [B, D], target_action [B, D] -> actions [B, D]
        b, d = tau.shape
        s = F.leaky_relu(self.state_emb(state), SLOPE)                       # [B, H]
        t = self.tau_emb(cos_features(tau, self.n_cos))                      # [B, D, H]
        prev = torch.cat([torch.zeros(b, 1), target_action[:, :-1]], dim=1)  # [B, D]
        p = F.leaky_relu(self.prev_emb(cos_features(prev, self.n_cos)), SLOPE)  # [B, D, H]
        x = torch.cat([s.unsqueeze(1).expand(-1, d, -1), p], dim=2)          # [B, D, 2H]
        g, _ = self.gru(x.transpose(0, 1))                                   # [D, B, H], h0 = 0
        g = g.transpose(0, 1)                                                # [B, D, H]
        a = torch.tanh(self.head(g * t))                                     # [B, D, 1]
        return a.squeeze(-1)


def make_composite(out_dir):
    torch.manual_seed(SEED_COMPOSITE)
    obs_dim, hidden, n_cos, dims, batch = 5, 8, 6, 3, 4
    net = TinyAIQNActor(obs_dim, hidden, n_cos)
    state = torch.randn(batch, obs_dim)
    tau = torch.rand(batch, dims)
    target_action = torch.rand(batch, dims) * 1.8 - 0.9
    upstream = torch.randn(batch, dims)

    sg = state.clone().requires_grad_(True)
    tg = tau.clone().requires_grad_(True)
    y = net(sg, tg, target_action)
    (y * upstream).sum().backward()

    # cross-check against a step-by-step loop over dimensions with an nn.GRUCell-style update
    with torch.no_grad():
        s = F.leaky_relu(net.state_emb(state), SLOPE)
        h = torch.zeros(batch, hidden)
        cols = []
        for dd in range(dims):
            pa = torch.zeros(batch) if dd == 0 else target_action[:, dd - 1]
            p = F.leaky_relu(net.prev_emb(cos_features(pa, n_cos)), SLOPE)
            td = net.tau_emb(cos_features(tau[:, dd], n_cos))
            xin = torch.cat([s, p], dim=1)
            gi = xin @ net.gru.weight_ih_l0.T + net.gru.bias_ih_l0
            gh = h @ net.gru.weight_hh_l0.T + net.gru.bias_hh_l0
            i_r, i_z, i_n = gi.chunk(3, 1)
            h_r, h_z, h_n = gh.chunk(3, 1)
            r = torch.sigmoid(i_r + h_r)
            z = torch.sigmoid(i_z + h_z)
            h = (1 - z) * torch.tanh(i_n + r * h_n) + z * h
            cols.append(torch.tanh(net.head(h * td)).squeeze(-1))
        assert torch.allclose(torch.stack(cols, 1), y, atol=1e-6), "composite loop check failed"

    sd = net.state_dict()
    expected = [
        "state_emb.weight", "state_emb.bias", "tau_emb.weight", "tau_emb.bias",
        "prev_emb.weight", "prev_emb.bias", "gru.weight_ih_l0", "gru.weight_hh_l0",
        "gru.bias_ih_l0", "gru.bias_hh_l0", "head.0.weight", "head.0.bias",
        "head.2.weight", "head.2.bias",
    ]
    assert list(sd.keys()) == expected, list(sd.keys())
    t = dict(sd)
    params = dict(net.named_parameters())
    for k in expected:
        t[f"grad.{k}"] = params[k].grad
    t.update({"state": state, "tau": tau, "target_action": target_action, "output": y,
              "upstream": upstream, "grad.state": sg.grad, "grad.tau": tg.grad})
    meta = _meta(seed=SEED_COMPOSITE, obs_dim=obs_dim, hidden=hidden, n_cos=n_cos,
                 action_dims=dims, batch=batch, leaky_relu_slope=SLOPE,
                 prev_action="0 for d = 0, target_action[:, d-1] for d > 0 (teacher forcing)",
                 gru_input="concat(state_emb, prev_emb) (state first)", gru_h0="0",
                 head="tanh(head.2(leaky_relu(head.0(g_d * tau_emb_d))))",
                 tau_range="U(0,1)", target_action_range="U(-0.9,0.9)")
    return _save(t, meta, out_dir, "composite.safetensors")


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    default_out = os.path.normpath(os.path.join(here, "..", "..", "crates", "gac-nn", "tests",
                                                "fixtures"))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=default_out, help="output folder (default: %(default)s)")
    args = ap.parse_args()

    torch.manual_seed(0)
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float32)
    os.makedirs(args.out, exist_ok=True)

    paths = []
    p, norms = make_linear(args.out)
    paths.append(p)
    paths.append(make_activations(args.out))
    paths.append(make_cosine(args.out))
    paths.append(make_gru(args.out))
    paths.append(make_composite(args.out))

    total = 0
    for p in paths:
        size = os.path.getsize(p)
        total += size
        print(f"wrote {p} ({size} bytes)")
    print(f"total {total} bytes; Adam clip total norms: {', '.join(f'{v:.6g}' for v in norms)}")


if __name__ == "__main__":
    main()
