"""Where a pixelcartpole undo map errs, on the states a loop visits (verification only).

Runs the masked InvertedPendulum policy on the pixel target, driven either by the map's
lifted observation (`--drive lifted`, the deployment loop) or by the true source observation
(`--drive truth`, so every map is measured on the same nearly still, balanced states), and at
every step compares the lifted (angle, angular velocity) with the true ones from
`PixelCartPoleSimulator.last_source_obs`. The truth is read only to measure.

Reported per component: the true and lifted standard deviations, the mean error (bias), the
RMS error and the correlation of lifted with true. A map whose lifted spread far exceeds the
true spread on still states adds noise that its moment loss cannot see: eq. 9 compares only
means over rollouts.

    python sim_bridge/scripts/pixel_map_error.py --undo MAP.json.gz --drive truth
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "sim_bridge"))


@dataclasses.dataclass
class Args:
    undo: str = ""           # the map file (lumos calibrate --task pixelcartpole --out)
    drive: str = "truth"     # truth | lifted: what the policy acts on
    worlds: int = 5          # episodes, one per world (reset seeds (seed, w))
    steps: int = 300         # steps per episode at most
    seed: int = 200
    out: str = ""            # write JSON results here


def parse_args(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        kw = {"choices": ["truth", "lifted"]} if f.name == "drive" else {}
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                       required=f.name == "undo", **kw)
    return Args(**vars(p.parse_args(argv)))


def main(argv=None) -> dict:
    a = parse_args(argv)
    from lumos_bridge import map_file
    from lumos_bridge.pixel import PixelCartPoleSimulator
    from lumos_bridge.policy import SourcePolicy

    try:
        m = map_file.read(a.undo)
    except (OSError, ValueError) as e:
        sys.exit(f"error: {a.undo}: cannot read the map: {e}")
    if m.get("task") != "pixelcartpole":
        sys.exit(f"error: {a.undo}: a map for task '{m.get('task')}', expected pixelcartpole")
    try:
        m = map_file.prepare(m)
    except (KeyError, TypeError, ValueError) as e:
        sys.exit(f"error: {a.undo}: not a complete map file ({type(e).__name__}: {e})")
    sim = PixelCartPoleSimulator(1)
    policy = SourcePolicy("invertedpendulum-masked", sim.act_low, sim.act_high)
    obs = sim.reset([(a.seed, w) for w in range(a.worlds)])
    alive = np.ones(a.worlds, bool)
    lifted, true = [], []
    steps = np.zeros(a.worlds, int)
    for _ in range(a.steps):
        src = sim.last_source_obs
        lift = map_file.lift(m, obs)
        lifted.append(lift[alive])
        true.append(src[alive])
        steps += alive
        obs, _, te, tr = sim.step(policy.act(lift if a.drive == "lifted" else src))
        alive &= ~(te | tr)
        if not alive.any():
            break
    sim.close()
    lifted, true = np.concatenate(lifted), np.concatenate(true)
    rows = {}
    for j, name in enumerate(["angle", "angvel"]):
        e = lifted[:, j] - true[:, j]
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = float(np.corrcoef(lifted[:, j], true[:, j])[0, 1])
        rows[name] = {"true_std": float(true[:, j].std()), "lifted_std": float(lifted[:, j].std()),
                      "bias": float(e.mean()), "rms_error": float(np.sqrt((e ** 2).mean())),
                      "corr": corr}
        r = rows[name]
        print(f"{name}: true std {r['true_std']:.4g}, lifted std {r['lifted_std']:.4g}, bias "
              f"{r['bias']:+.4g}, RMS error {r['rms_error']:.4g}, corr {r['corr']:.3f}")
    res = {"args": dataclasses.asdict(a), "steps": steps.tolist(), "samples": len(true),
           "components": rows}
    print(f"drive {a.drive}: {len(true)} steps in {a.worlds} episodes (lengths {steps.tolist()})")
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return res


if __name__ == "__main__":
    main()
