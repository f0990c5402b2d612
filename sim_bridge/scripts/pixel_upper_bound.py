"""How much of the source observation do pixelcartpole's frame differences carry?

A diagnostic of the TASK, not a method: it cheats on purpose (supervised, with the true
source observation of every rendered state, which LUMOS never sees), so what it reaches
is roughly the best (in mean squared error) an undo map of the same size can do from these
pixels; not a strict bound on the return.

1. Roll out the shipped masked-InvertedPendulum policy with Gaussian action noise on the
   pixel target (closed loop, auto-reset): target observations and, from
   `PixelCartPoleSimulator.last_source_obs`, the true (pole angle, pole ang. vel.).
2. Per map size (`--hidden`, e.g. "16" for the paper's 2400 -> 16 -> 2, or "256,256" for
   two hidden layers), per number of training pairs (`--sizes`, the first N collected) and
   per training seed: fit an MLP (Adam, lr 1e-3, weight decay 1e-4) by supervised
   regression on those pairs.
3. Optionally (`--dagger K`) K rounds of dataset aggregation: run pi_S(U(obs_T)) itself
   (with the same action noise), add the pairs it visits, train on. This gives the map the
   states its own closed loop reaches, which noisy source-policy rollouts may not.
4. Report the held-out R^2 per source coordinate, also on the nearly still states
   (|pole ang. vel.| < `still`, where a frame difference is nearly zero), and the return of
   pi_S(U(obs_T)) on the pixel target over `episodes` episodes, beside pi_S on the true
   observations.

    python sim_bridge/scripts/pixel_upper_bound.py --seeds 0,1,2 [--supersample 2]
    python sim_bridge/scripts/pixel_upper_bound.py --hidden 16,256 --sizes 12800,204800 \
        --worlds 1024 --device cuda --dagger 2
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
    hidden: str = "16"        # map sizes, ";"-separated; each a ","-list of hidden widths
    sizes: str = ""           # numbers of training pairs, ","-separated (default: all)
    epochs: int = 200         # epochs at the smallest size; larger sizes keep the same
    #                           number of gradient steps (at least `min_epochs` epochs)
    min_epochs: int = 5
    batch: int = 256
    seeds: str = "0,1,2"      # training seeds (one map each)
    dagger: int = 0           # rounds of dataset aggregation after the first fit
    dagger_steps: int = 200   # closed-loop steps per round, in `worlds` worlds
    episodes: int = 10        # evaluation episodes per map
    max_steps: int = 1000     # evaluation episode cap (the task's TimeLimit)
    still: float = 0.05       # |ang. vel.| (rad/s) under which a state counts as still
    supersample: int = 0      # 0: the task file's value
    device: str = "cpu"       # torch device for the fits (cpu or cuda)
    threads: int = 1          # torch CPU threads
    out: str = ""             # write JSON results here


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default)
    return Args(**vars(p.parse_args(argv)))


def ints(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v.strip()]


def collect(sim, act, rng, seed0, n, steps, noise):
    """(obs_T, obs_S) pairs of `steps` closed-loop steps in `n` worlds; `act` maps the pixel
    observation and the true source observation to the action before noise."""
    xs, ys = [], []
    obs = sim.reset([(seed0, i) for i in range(n)])
    src = sim.last_source_obs
    for _ in range(steps):
        xs.append(obs)
        ys.append(src)
        a = np.clip(act(obs, src) + rng.normal(0.0, noise, (n, 1)), sim.act_low, sim.act_high)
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

    torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    render = copy.deepcopy(task_info("pixelcartpole")["params"]["render"])
    if a.supersample:
        render["supersample"] = a.supersample
    sim = PixelCartPoleSimulator(1, render=render)
    policy = SourcePolicy("invertedpendulum-masked", sim.act_low, sim.act_high)
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    x, y = collect(sim, lambda o, s: policy.act(s), rng, 100, a.worlds, a.steps, a.noise)
    xv, yv = collect(sim, lambda o, s: policy.act(s), rng, 300, max(1, a.worlds // 4),
                     max(1, a.steps // 2), a.noise)
    dt = time.perf_counter() - t
    print(f"collected {len(x) + len(xv)} samples at {(len(x) + len(xv)) / dt:.0f} steps/s",
          file=sys.stderr, flush=True)
    ym, ys = y.mean(0), y.std(0) + 1e-12
    still = np.abs(yv[:, 1]) < a.still
    base = evaluate(sim, policy, None, a, 200)
    sizes = ints(a.sizes) or [len(x)]
    if max(sizes) > len(x):
        sys.exit(f"error: --sizes asks for {max(sizes)} training pairs, but --worlds x --steps "
                 f"collects {len(x)}")
    steps_per_fit = a.epochs * -(-min(sizes) // a.batch)

    def epochs_for(pairs: int) -> int:
        """Epochs that give `pairs` training pairs the smallest size's number of gradient steps."""
        return max(a.min_epochs, -(-steps_per_fit // -(-pairs // a.batch)))

    rows = []

    def fit(net, opt, xt, yt, epochs):
        for _ in range(epochs):
            perm = torch.randperm(len(xt), device=dev)
            for b in range(0, len(xt), a.batch):
                j = perm[b:b + a.batch]
                loss = ((net(xt[j]) - yt[j]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()

    for spec in [h for h in a.hidden.split(";") if h.strip()]:
        widths = ints(spec)
        for n in sizes:
            epochs = epochs_for(n)
            # Uploaded once per size: the seeds share the pairs (DAgger concatenates copies).
            xn = torch.tensor(x[:n], device=dev)
            yn = torch.tensor((y[:n] - ym) / ys, device=dev)
            for seed in ints(a.seeds):
                torch.manual_seed(seed)
                layers, d = [], x.shape[1]
                for w in widths:
                    layers += [torch.nn.Linear(d, w), torch.nn.ReLU()]
                    d = w
                net = torch.nn.Sequential(*layers, torch.nn.Linear(d, y.shape[1])).to(dev)
                opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
                xt, yt = xn, yn
                t = time.perf_counter()
                fit(net, opt, xt, yt, epochs)
                fit_s = time.perf_counter() - t

                def undo(o, net=net):
                    with torch.no_grad():
                        o = torch.as_tensor(np.asarray(o, np.float32), device=dev)
                        return net(o).cpu().numpy() * ys + ym  # float32, as the committed runs

                rounds = []
                for r in range(a.dagger + 1):
                    if r:
                        xd, yd = collect(sim, lambda o, s: policy.act(undo(o)), rng,
                                         1000 + 100 * r + seed, a.worlds, a.dagger_steps,
                                         a.noise)
                        xt = torch.cat([xt, torch.tensor(xd, device=dev)])
                        yt = torch.cat([yt, torch.tensor((yd - ym) / ys, device=dev)])
                        fit(net, opt, xt, yt, epochs_for(len(xt)))
                    err = (undo(xv) - yv) ** 2
                    r2 = 1.0 - err.mean(0) / yv.var(0)
                    r2s = (1.0 - err[still].mean(0) / yv[still].var(0)) if still.sum() > 1 \
                        else np.full(2, np.nan)
                    ret = evaluate(sim, policy, undo, a, 200)
                    rounds.append({"round": r, "pairs": len(xt), "r2_angle": float(r2[0]),
                                   "r2_angvel": float(r2[1]), "r2_angle_still": float(r2s[0]),
                                   "rms_angle_still": float(np.sqrt(err[still, 0].mean()))
                                   if still.any() else None,
                                   "return_mean": float(ret.mean()),
                                   "return_std": float(ret.std()),
                                   "return_min": float(ret.min())})
                    print(f"hidden {spec} pairs {len(xt)} seed {seed} round {r}: held-out R2 "
                          f"angle {r2[0]:.3f} ang. vel. {r2[1]:.3f} (still: angle "
                          f"{r2s[0]:.3f}), return {ret.mean():.0f} +- {ret.std():.0f} (true obs "
                          f"{base.mean():.0f})", flush=True)
                row = {"hidden": widths, "pairs": n, "epochs": epochs, "seed": seed,
                       "fit_s": round(fit_s, 2), **{k: v for k, v in rounds[0].items()
                                                    if k not in ("round", "pairs")}}
                if a.dagger:
                    row["dagger"] = rounds[1:]
                rows.append(row)
    sim.close()
    res = {"args": dataclasses.asdict(a), "supersample": render["supersample"],
           "samples": len(x), "still_heldout": int(still.sum()), "heldout": len(xv),
           "true_obs_return": float(base.mean()), "maps": rows}
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return res


if __name__ == "__main__":
    main()
