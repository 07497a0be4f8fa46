#!/usr/bin/env python3
"""PyTorch bf16 (and f32) matmul timings on the shapes of benches/amx.rs (issue 6).

Shapes are M x N x K (c is M x N, inner K) in the same layouts as the Rust bench: "a b^T" passes
b as the transposed view of an [N, K] tensor, "a^T b" a as the transposed view of [K, M].

Cases per shape:
  f32        torch.matmul on f32 tensors (MKL/oneDNN);
  bf16       torch.matmul on tensors already bf16 (oneDNN's AMX path; the result is bf16, its
             accumulation f32): PyTorch's own packing is inside, the f32->bf16 conversion is not;
  bf16+conv  (a.bfloat16() @ b.bfloat16()).float(): from f32 operands to an f32 result, as the Rust
             bf16 row (which converts and packs inside each call) does.

Method as nn_bench.py: warm up, calibrate calls per round to --min-time, --rounds interleaved
rounds, median of the per-round mean time per call; GFLOP/s = 2MNK / time.

Usage:
    python benches/reference/amx_bench.py [--threads 2] [--rounds 9] [--min-time 0.1]
        [--shapes large|small|all]
"""

import argparse
import statistics
import time

import torch

LARGE = [
    (2048, 2048, 2048, False, False),
    (8192, 300, 400, False, False),
    (8192, 300, 400, False, True),
    (8192, 1200, 800, False, True),
    (8192, 1200, 400, False, True),
    (1200, 800, 8192, True, False),
    (8192, 800, 1200, False, False),
    (300, 400, 8192, True, False),
]
SMALL = [
    (128, 300, 400, False, True),
    (128, 400, 300, False, False),
    (300, 400, 128, True, False),
    (128, 400, 14, False, True),
    (400, 14, 128, True, False),
    (64, 256, 14, False, True),
    (64, 256, 32, False, True),
    (64, 256, 64, False, True),
    (128, 1200, 400, False, True),
    (128, 64, 64, False, True),
    (32, 32, 32, False, False),
    (128, 300, 1, False, False),
    (1, 300, 128, True, False),
    (128, 1, 300, False, True),
    (1024, 300, 400, False, True),
]


def time_calls(f, n):
    t0 = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t0) / n


def interleaved(cases, rounds, min_time):
    calls = []
    for f in cases:
        f()
        n = 1
        while True:
            per = time_calls(f, n)
            if per * n >= min_time:
                break
            n = int(min_time / max(per, 1e-9) * 1.1) + 1
        calls.append(n)
    per_round = [[] for _ in cases]
    for _ in range(rounds):
        for i, f in enumerate(cases):
            per_round[i].append(time_calls(f, calls[i]))
    return [statistics.median(r) for r in per_round]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--min-time", type=float, default=0.1)
    p.add_argument("--shapes", default="all", choices=["all", "large", "small"])
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    shapes = {"large": LARGE, "small": SMALL, "all": LARGE + SMALL}[args.shapes]
    print(f"PyTorch {torch.__version__}, {args.threads} thread(s), {args.rounds} rounds, {args.min_time} s per round")
    print("| M x N x K | layout | f32 | bf16 | bf16+conv | bf16 time |")
    print("|---|---|---|---|---|---|")
    with torch.no_grad():
        for m, n, k, ta, tb in shapes:
            a = torch.rand(k, m).t() * 2 - 1 if ta else torch.rand(m, k) * 2 - 1
            b = torch.rand(n, k).t() * 2 - 1 if tb else torch.rand(k, n) * 2 - 1
            a16 = a.t().contiguous().bfloat16().t() if ta else a.bfloat16()
            b16 = b.t().contiguous().bfloat16().t() if tb else b.bfloat16()
            cases = [
                lambda: torch.matmul(a, b),
                lambda: torch.matmul(a16, b16),
                lambda: torch.matmul(a.bfloat16(), b.bfloat16()).float(),
            ]
            t = interleaved(cases, args.rounds, args.min_time)
            g = [2 * m * n * k / x / 1e9 for x in t]
            layout = {(False, False): "a b", (False, True): "a b^T", (True, False): "a^T b", (True, True): "a^T b^T"}[
                (ta, tb)
            ]
            print(f"| {m}x{n}x{k} | {layout} | {g[0]:.0f} | {g[1]:.0f} | {g[2]:.0f} | {t[1] * 1e6:.1f} us |", flush=True)


if __name__ == "__main__":
    main()
