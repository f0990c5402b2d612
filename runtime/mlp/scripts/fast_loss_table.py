#!/usr/bin/env python3
"""Medians of bench_fast_loss.sh's runs: epochs/s per shape, branch and variant, and each variant's
ratio to the per-rollout loss with glibc's default allocator (the code before session 17).
Usage: python3 runtime/mlp/scripts/fast_loss_table.py docs/results/mlp_fast_loss_cpu.jsonl"""
import json
import statistics
import sys
from collections import defaultdict

runs = defaultdict(list)
for line in open(sys.argv[1]):
    if line.startswith("{"):
        d = json.loads(line)
        runs[(d["shape"], str(d["branch_inputs"]), d["variant"])].append(d["epochs_per_s"])
base = "per-rollout,default-malloc"
print("| shape | branch inputs | variant | epochs/s (median) | runs | vs per-rollout, default malloc |")
print("|---|---|---|---|---|---|")
for (shape, branch, variant), v in sorted(runs.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2] != base, kv[0][2])):
    m = statistics.median(v)
    b = statistics.median(runs[(shape, branch, base)])
    print(f"| {shape} | {'all' if branch == 'None' else branch} | {variant} | {m:.3g} | {len(v)} | {m / b:.2f}x |")
