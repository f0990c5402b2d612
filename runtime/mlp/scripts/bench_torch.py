"""Baseline for the trainer benchmark: the same eq. 9 full-batch Adam step in PyTorch
(Python), on synthetic data of the same shape, same threads. Prints one JSON line.

    .venv/bin/python runtime/mlp/scripts/bench_torch.py --shape 500,10,17,17,17,128 --epochs 20 --threads 1
"""
from __future__ import annotations

import argparse
import json
import time

import torch


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--shape", default="500,10,17,17,17,128")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    a = p.parse_args()
    s, k, h, d_t, d_s, hidden = map(int, a.shape.split(","))
    torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    g = torch.Generator().manual_seed(1)
    x = (torch.rand(s, k, h, d_t, generator=g) * 2 - 1).to(dev)
    psi = (torch.rand(s, h, d_s, generator=g) * 2 - 1).cumsum(1).to(dev)
    mask = torch.ones(s, k, device=dev)
    net = torch.nn.Sequential(torch.nn.Linear(d_t, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, d_s)).to(dev)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
    in_m, in_s = x.reshape(-1, d_t).mean(0), x.reshape(-1, d_t).std(0)

    def step() -> float:
        u = net(((x - in_m) / in_s).reshape(-1, d_t)).reshape(s, k, h, d_s)
        w = (mask / mask.sum(1, keepdim=True)).reshape(s, k, 1, 1)
        loss = ((psi - (u * w).sum(1).cumsum(1)) ** 2).sum((1, 2)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss.item()

    step()
    t0 = time.perf_counter()
    for _ in range(a.epochs):
        last = step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    secs = time.perf_counter() - t0
    print(json.dumps({"impl": "pytorch", "shape": a.shape, "device": a.device, "threads": a.threads, "epochs": a.epochs,
                      "seconds": secs, "epochs_per_s": a.epochs / secs, "rollouts_per_s": s * k * a.epochs / secs,
                      "last_loss": last}))


if __name__ == "__main__":
    main()
