"""How much of the source observation do pixelcartpole's frame differences carry?

A diagnostic of the TASK, not a method: it cheats on purpose (supervised, with the true
source observation of every rendered state, which LUMOS never sees), so what it reaches
is roughly the best (in mean squared error) an undo map of the same size can do from these
pixels; not a strict bound on the return.

1. Roll out the shipped masked-InvertedPendulum policy with Gaussian action noise on the
   pixel target (closed loop, auto-reset): target observations and, from
   `PixelCartPoleSimulator.last_source_obs`, the true (pole angle, pole ang. vel.).
2. Per training seed: fit the paper's map size, an MLP 2400 -> hidden -> 2 (Adam, lr 1e-3,
   weight decay 1e-4), by supervised regression on those pairs.
3. Report the held-out R^2 per source coordinate and the return of pi_S(U(obs_T)) on the
   pixel target over `episodes` episodes, beside pi_S on the true observations.

    python sim_bridge/scripts/pixel_upper_bound.py --seeds 0,1,2 [--supersample 2]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim_bridge"))


@dataclasses.dataclass
class Args:
    worlds: int = 64          # closed-loop worlds while collecting
    steps: int = 200          # collection steps (samples = worlds * steps)
    noise: float = 0.5        # std of the Gaussian noise added to the policy's actions
    hidden: int = 16          # the paper's PixelCartPole map size
    epochs: int = 200
    seeds: str = "0,1,2"      # training seeds (one map each)
    episodes: int = 10        # evaluation episodes per map
    max_steps: int = 1000     # evaluation episode cap (the task's TimeLimit)
    supersample: int = 0      # 0: the task file's value
    out: str = ""             # write JSON results here


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default)
    return Args(**vars(p.parse_args(argv)))


def collect(sim, policy, rng, seed0, n, steps, noise):
    xs, ys = [], []
    obs = sim.reset([(seed0, i) for i in range(n)])
    src = sim.last_source_obs
    for _ in range(steps):
        xs.append(obs)
        ys.append(src)
        a = np.clip(policy.act(src) + rng.normal(0.0, noise, (n, 1)), sim.act_low, sim.act_high)
        obs, _, _, _ = sim.step(a)
        src = sim.last_source_obs
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32)


def evaluate(sim, policy, undo, a: Args, seed0: int) -> np.ndarray:
    n = a.episodes
    obs = sim.reset([(seed0, i) for i in range(n)])
    ret, alive = np.zeros(n), np.ones(n, bool)
    for _ in range(a.max_steps):
        x = sim.last_source_obs if undo is None else undo(obs)
        obs, r, te, tr = sim.step(policy.act(x))
        ret += r * alive
        alive &= ~(te | tr)
        if not alive.any():
            break
    return ret


def main(argv=None) -> dict:
    a = parse_args(argv)
    import torch

    from lumos_bridge.pixel import PixelCartPoleSimulator
    from lumos_bridge.policy import SourcePolicy
    from lumos_bridge.tasks import task_info

    torch.set_num_threads(1)
    render = copy.deepcopy(task_info("pixelcartpole")["params"]["render"])
    if a.supersample:
        render["supersample"] = a.supersample
    sim = PixelCartPoleSimulator(1, render=render)
    policy = SourcePolicy("invertedpendulum-masked", sim.act_low, sim.act_high)
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    x, y = collect(sim, policy, rng, 100, a.worlds, a.steps, a.noise)
    xv, yv = collect(sim, policy, rng, 300, max(1, a.worlds // 4), max(1, a.steps // 2), a.noise)
    dt = time.perf_counter() - t
    print(f"collected {len(x) + len(xv)} samples at {(len(x) + len(xv)) / dt:.0f} steps/s",
          file=sys.stderr, flush=True)
    ym, ys = y.mean(0), y.std(0) + 1e-12
    xt, yt = torch.tensor(x), torch.tensor((y - ym) / ys)
    base = evaluate(sim, policy, None, a, 200)
    rows = []
    for seed in [int(s) for s in a.seeds.split(",") if s.strip()]:
        torch.manual_seed(seed)
        net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], a.hidden), torch.nn.ReLU(),
                                  torch.nn.Linear(a.hidden, y.shape[1]))
        opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
        t = time.perf_counter()
        for _ in range(a.epochs):
            perm = torch.randperm(len(x))
            for b in range(0, len(x), 256):
                j = perm[b:b + 256]
                loss = ((net(xt[j]) - yt[j]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
        print(f"seed {seed}: {a.epochs / (time.perf_counter() - t):.1f} epochs/s",
              file=sys.stderr, flush=True)

        def undo(o, net=net):
            with torch.no_grad():
                return net(torch.as_tensor(o, dtype=torch.float32)).numpy() * ys + ym

        r2 = 1.0 - ((undo(xv) - yv) ** 2).mean(0) / yv.var(0)
        ret = evaluate(sim, policy, undo, a, 200)
        rows.append({"seed": seed, "r2_angle": float(r2[0]), "r2_angvel": float(r2[1]),
                     "return_mean": float(ret.mean()), "return_std": float(ret.std())})
        print(f"seed {seed}: held-out R2 angle {r2[0]:.3f} ang. vel. {r2[1]:.3f}, return "
              f"{ret.mean():.0f} +- {ret.std():.0f} (true obs {base.mean():.0f})", flush=True)
    sim.close()
    res = {"args": dataclasses.asdict(a), "supersample": render["supersample"],
           "samples": len(x), "true_obs_return": float(base.mean()), "maps": rows}
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return res


if __name__ == "__main__":
    main()
