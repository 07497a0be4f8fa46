#!/usr/bin/env python3
"""PyTorch f32 CPU timings of the shapes the Rust criterion benches (benches/nn.rs) time.

Cases (names are a contract with the Rust benches and any comparison script):
  matmul_2048           C = A @ B, 2048 x 2048 x 2048.               FLOPs 2*M*N*K
  matmul_8192x400x300   [8192,400] @ [400,300].                      FLOPs 2*M*N*K
  critic_fwd_8192       MLP concat(s[11], a[3]) = 14 -> 400 -> 300 -> 1, leaky ReLU (0.01)
                        after the two hidden layers, 8192 rows, under torch.no_grad().
                        FLOPs (products only) = 2*rows*(14*400 + 400*300 + 300*1)
  critic_step_128       the same MLP at 128 rows: zero_grad, forward, MSE loss to a fixed
                        target, backward, Adam step (lr 1e-3).
                        FLOPs = 3 * forward products (forward + backward counted as ~2x
                        forward; the first layer's input gradient is in fact not needed, and
                        Adam's elementwise work is not counted)
  gru_step_fwd_8192     nn.GRUCell(input_size=800, hidden_size=400) forward, 8192 rows,
                        under torch.no_grad(). FLOPs = 2*rows*(800*1200 + 400*1200)
  gru_step_fwdbwd_8192  the same step with x and h requiring grad, loss = (h' * upstream).sum(),
                        backward (dx, dh, dW_ih, dW_hh, db). FLOPs = 3 * forward products
                        (backward = 2x forward: one product for the input grads, one for the
                        weight grads). Elementwise gate work is not counted.

Method: every case is warmed up, then its calls per round are calibrated so that one round
takes at least --min-time seconds (default 0.2). Then --rounds rounds (default 15) are run,
interleaved over the cases (round 1 of every case, then round 2, ...), so slow drift of a
shared machine hits all cases alike. The reported time is the median over rounds of the mean
time per call within a round.

Always state the thread count (--threads, default 2), and never run this next to another
timed job: PyTorch with 2 threads on 2 busy cores collapses.

Usage:
    python benches/reference/nn_bench.py [--threads 2] [--rounds 15]
        [--min-time 0.2] [--cases matmul_2048,critic_step_128] [--json out.json]
"""

import argparse
import json
import platform
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

SLOPE = 0.01
CASE_NAMES = [
    "matmul_2048",
    "matmul_8192x400x300",
    "critic_fwd_8192",
    "critic_step_128",
    "gru_step_fwd_8192",
    "gru_step_fwdbwd_8192",
]
OBS, ACT = 11, 3
CRITIC_SIZES = [(OBS + ACT, 400), (400, 300), (300, 1)]
GRU_IN, GRU_H = 800, 400


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def mlp_fwd_flops(rows, sizes):
    return 2 * rows * sum(i * o for i, o in sizes)


class Critic(nn.Module):
    def __init__(self):
        super().__init__()
        self.l1 = nn.Linear(*CRITIC_SIZES[0])
        self.l2 = nn.Linear(*CRITIC_SIZES[1])
        self.l3 = nn.Linear(*CRITIC_SIZES[2])

    def forward(self, s, a):
        x = torch.cat([s, a], dim=1)
        x = F.leaky_relu(self.l1(x), SLOPE)
        x = F.leaky_relu(self.l2(x), SLOPE)
        return self.l3(x)


def build_cases():
    """name -> (callable, flops per call)."""
    g = torch.Generator().manual_seed(0)
    cases = {}

    a = torch.randn(2048, 2048, generator=g)
    b = torch.randn(2048, 2048, generator=g)
    cases["matmul_2048"] = (lambda: torch.mm(a, b), 2 * 2048 ** 3)

    a2 = torch.randn(8192, 400, generator=g)
    b2 = torch.randn(400, 300, generator=g)
    cases["matmul_8192x400x300"] = (lambda: torch.mm(a2, b2), 2 * 8192 * 400 * 300)

    torch.manual_seed(0)
    critic = Critic()
    s8 = torch.randn(8192, OBS, generator=g)
    a8 = torch.rand(8192, ACT, generator=g) * 2 - 1

    def critic_fwd():
        with torch.no_grad():
            return critic(s8, a8)

    cases["critic_fwd_8192"] = (critic_fwd, mlp_fwd_flops(8192, CRITIC_SIZES))

    critic_t = Critic()
    opt = torch.optim.Adam(critic_t.parameters(), lr=1e-3, betas=(0.9, 0.999), eps=1e-8)
    s128 = torch.randn(128, OBS, generator=g)
    a128 = torch.rand(128, ACT, generator=g) * 2 - 1
    target = torch.randn(128, 1, generator=g)

    def critic_step():
        opt.zero_grad(set_to_none=True)
        loss = F.mse_loss(critic_t(s128, a128), target)
        loss.backward()
        opt.step()
        return loss

    cases["critic_step_128"] = (critic_step, 3 * mlp_fwd_flops(128, CRITIC_SIZES))

    cell = nn.GRUCell(input_size=GRU_IN, hidden_size=GRU_H)
    x = torch.randn(8192, GRU_IN, generator=g)
    h = torch.randn(8192, GRU_H, generator=g)
    gru_fwd_flops = 2 * 8192 * (GRU_IN * 3 * GRU_H + GRU_H * 3 * GRU_H)

    def gru_fwd():
        with torch.no_grad():
            return cell(x, h)

    cases["gru_step_fwd_8192"] = (gru_fwd, gru_fwd_flops)

    xg = x.clone().requires_grad_(True)
    hg = h.clone().requires_grad_(True)
    upstream = torch.randn(8192, GRU_H, generator=g)

    def gru_fwdbwd():
        cell.zero_grad(set_to_none=True)
        xg.grad = None
        hg.grad = None
        loss = (cell(xg, hg) * upstream).sum()
        loss.backward()
        return loss

    cases["gru_step_fwdbwd_8192"] = (gru_fwdbwd, 3 * gru_fwd_flops)
    return cases


def time_calls(fn, n):
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def calibrate(fn, min_time):
    n = 1
    while True:
        per = time_calls(fn, n)
        if per * n >= min_time:
            return n
        n = max(n + 1, int(n * min_time / max(per * n, 1e-9) * 1.2) + 1)


def main():
    ap = argparse.ArgumentParser(description="PyTorch f32 CPU reference timings")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--min-time", type=float, default=0.2,
                    help="seconds each round must at least take (default 0.2)")
    ap.add_argument("--warmup", type=float, default=0.5, help="warm-up seconds per case")
    ap.add_argument("--cases", default=",".join(CASE_NAMES),
                    help="comma-separated subset of: " + ", ".join(CASE_NAMES))
    ap.add_argument("--json", default=None, help="write results as JSON to this path")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.set_default_dtype(torch.float32)
    selected = [c.strip() for c in args.cases.split(",") if c.strip()]
    for c in selected:
        if c not in CASE_NAMES:
            ap.error(f"unknown case {c!r}")

    all_cases = build_cases()
    cases = {k: all_cases[k] for k in selected}

    calls = {}
    for name, (fn, _) in cases.items():
        t_end = time.perf_counter() + args.warmup
        fn()
        while time.perf_counter() < t_end:
            fn()
        calls[name] = calibrate(fn, args.min_time)

    per_round = {name: [] for name in cases}
    for _ in range(args.rounds):
        for name, (fn, _) in cases.items():
            per_round[name].append(time_calls(fn, calls[name]))

    info = {
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu_model": cpu_model(),
        "rounds": args.rounds,
        "min_time_s": args.min_time,
        "dtype": "float32",
    }
    results = []
    for name, (_, flops) in cases.items():
        med = statistics.median(per_round[name])
        results.append({
            "case": name,
            "median_s": med,
            "min_s": min(per_round[name]),
            "flops": flops,
            "gflops": flops / med / 1e9,
            "calls_per_round": calls[name],
            "rounds_s": per_round[name],
            "threads": info["threads"],
            "torch_version": info["torch_version"],
            "cpu_model": info["cpu_model"],
        })

    print(f"PyTorch {info['torch_version']} f32, {info['threads']} thread(s), "
          f"{info['cpu_model']}, {args.rounds} rounds (median)")
    print()
    print("| case | median ms/call | min ms/call | GFLOP/call | GFLOP/s | calls/round |")
    print("|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['case']} | {r['median_s'] * 1e3:.3f} | {r['min_s'] * 1e3:.3f} | "
              f"{r['flops'] / 1e9:.4f} | {r['gflops']:.1f} | {r['calls_per_round']} |")

    if args.json:
        with open(args.json, "w") as f:
            json.dump({"info": info, "results": results}, f, indent=2)
            f.write("\n")


if __name__ == "__main__":
    main()
