"""Tables of run_design_seeds.sh: designed against random (and source-anchored) sequences over many calibration seeds.

usage: python3 docs/results/design/seeds_table.py OUT [--bar 0.95] [--boot 10000] [--json FILE]

Each map's ratio is mean(lifted) / mean(source) over the same deploy episodes (OUT/source.deploy.json
holds the source row, run once on the same initial states), with the paired delta-method standard
error that `lumos deploy` reports (the summary keeps it per map, `ratio_ses`). Per budget: the mean over calibration seeds and its standard
error, how many seeds reach the bar, and the paired difference design - random on the seeds both
have. Samples to the bar follow the sample-efficiency rule (the first budget whose mean over seeds
reaches bar x source); a bootstrap over calibration seeds (resampled jointly for every choice, so
the comparison stays paired) gives how often the design crosses with at least 2x fewer target
samples than the better of the paper's two choices (random, source-anchored: whichever of those
was run). A choice that never crosses on the grid counts as crossing beyond it.

Budgets are target samples. A name's horizon suffix (`-h53`, run_design_seeds.sh's SUFFIX) marks the
same choice calibrated at another horizon: RotatedAnt's 106 target samples are 2 rollouts of H = 53,
its 212 two of H = 106. Two maps of one choice and seed at the same target samples are refused.
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
import random
import re
import statistics
import sys

NAME = re.compile(r"^(?P<name>.+)-r(?P<r>\d+)-s(?P<seed>\d+)\.deploy\.json$")
HORIZON_SUFFIX = re.compile(r"-h\d+$")


def mean(xs):
    return sum(xs) / len(xs)


def mean_se(xs):
    """Mean and its standard error (NaN for one value)."""
    return mean(xs), (statistics.stdev(xs) / math.sqrt(len(xs)) if len(xs) > 1 else float("nan"))


def paired_ratio(lifted, source):
    """Ratio of means and its delta-method standard error on paired episodes."""
    n = len(source)
    if len(lifted) != n:
        raise SystemExit(f"error: {n} source episodes but {len(lifted)} lifted ones")
    r = mean(lifted) / mean(source)
    d = [l - r * s for l, s in zip(lifted, source)]
    se = statistics.stdev(d) / math.sqrt(n) / abs(mean(source)) if n > 1 else float("nan")
    return r, se


def returns(path: str, row: str) -> list[float]:
    """The episode returns of `row` in a `lumos deploy --json` file; a bad file is a one-line error."""
    try:
        d = json.load(open(path))
        return [r for r in d["rows"] if r["row"] == row][0]["returns"]
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"error: {path}: {e}")
    except (KeyError, IndexError, TypeError):
        raise SystemExit(f"error: {path}: no '{row}' row with per-episode 'returns' (a lumos deploy --json file?)")


def report(path: str) -> dict:
    """A `lumos calibrate --json` report with the fields the table reads; a bad one is a one-line error."""
    try:
        c = json.load(open(path))
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"error: {path}: {e}")
    missing = [k for k in ("target_samples", "undo_error_max", "actions", "weights", "horizon", "sequences",
                           "source_samples") if k not in c]
    if missing:
        raise SystemExit(f"error: {path}: missing {', '.join(missing)} (a lumos calibrate --json report?)")
    return c


def load(out):
    source = returns(os.path.join(out, "source.deploy.json"), "source")
    runs = {}
    for path in sorted(glob.glob(os.path.join(out, "*.deploy.json"))):
        m = NAME.match(os.path.basename(path))
        if not m:
            continue
        lifted = returns(path, "lifted")
        c = report(path.replace(".deploy.json", ".calibrate.json"))
        r, se = paired_ratio(lifted, source)
        key = (HORIZON_SUFFIX.sub("", m["name"]), c["target_samples"], int(m["seed"]))
        if key in runs:
            raise SystemExit(f"error: {out}: two {key[0]} maps of seed {key[2]} at {key[1]:,} target samples: "
                             f"{os.path.basename(runs[key]['path'])} and {os.path.basename(path)}")
        runs[key] = {
            "ratio": r, "se": se, "target_samples": c["target_samples"], "rollouts": int(m["r"]),
            "horizon": c["horizon"], "error": c["undo_error_max"], "episodes": len(lifted),
            "protocol": protocol(c, horizon="H"), "path": path}
    return source, runs


def protocol(c: dict, horizon: str | None = None) -> str:
    """How a map was calibrated, from its report: what must agree across a choice's budgets and seeds
    (with `horizon` in place of the report's, which may differ between budgets)."""
    src = c["source_samples"] // (c["horizon"] * c["sequences"])
    words = [f"--actions {c['actions']}", f"--weights {c['weights']}"]
    if c.get("twin"):
        words.append("--ridge twin")
    elif c.get("ridge"):
        words.append(f"--ridge {c['ridge']:g}")
    words += [f"--horizon {c['horizon'] if horizon is None else horizon}", f"--sequences {c['sequences']}", f"--source-rollouts {src}"]
    d = c.get("design")
    if d:
        words += [f"--design-criterion {d['criterion']}", f"--design-budget {d['budget_rollouts']}",
                  f"--design-search {d.get('search', 'cem')}"]
        if d.get("start", "random") != "random":
            words += [f"--design-start {d['start']}", f"--design-spread {d['spread']:g}"]
    return " ".join(words)


def crossing(curve, budgets, bar):
    """First budget whose mean reaches the bar, or None."""
    for b in budgets:
        if b in curve and curve[b] >= bar:
            return b
    return None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--bar", type=float, default=0.95)
    ap.add_argument("--boot", type=int, default=10000)
    ap.add_argument("--json")
    a = ap.parse_args()
    source, runs = load(a.out)
    names = sorted({k[0] for k in runs})
    design = [n for n in names if n.startswith("design")]
    paper = [n for n in names if n.startswith(("random", "source"))]
    if len(design) != 1 or not paper or len(names) != 1 + len(paper):
        raise SystemExit(f"error: {a.out}: expected one design and random and/or source names, got {names}")
    dn = design[0]
    order = [dn] + paper
    protocols = {}
    for (n, r, s), v in runs.items():
        protocols.setdefault(n, set()).add(v["protocol"])
    for n, ps in protocols.items():
        if len(ps) != 1:
            raise SystemExit(f"error: {a.out}: the {n} maps were calibrated in {len(ps)} ways: {sorted(ps)}")
    # A budget is its target samples; within one, every map of a choice has the same horizon and rollouts.
    budgets = sorted({r for (_, r, _) in runs})
    shape = {}
    for (n, r, s), v in runs.items():
        shape.setdefault((n, r), set()).add((v["horizon"], v["rollouts"]))
    for (n, r), hs in shape.items():
        if len(hs) != 1:
            raise SystemExit(f"error: {a.out}: the {n} maps at {r:,} target samples mix (horizon, rollouts) "
                             f"{sorted(hs)}")
    horizons = {n: sorted({h for (m, _), hs in shape.items() if m == n for h, _ in hs}) for n in names}
    seeds = sorted({k[2] for k in runs})
    print(f"{a.out}: {len(runs)} maps, {len(source)} deploy episodes each, source return "
          f"{mean(source):.1f}, calibration seeds {seeds[0]}-{seeds[-1]}\n")
    head = ["target samples"]
    for n in order:
        head += [f"{n}: mean ± se (seeds)", f"≥ {a.bar}", "median ‖Û−U*‖"]
    head += [f"design − {n} (paired seeds)" for n in paper]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    summary = {"out": a.out, "bar": a.bar, "episodes": len(source), "source_return": mean(source),
               "seeds": seeds, "budgets": [],
               "protocol": {n: protocols[n].pop().replace("--horizon H", "--horizon " + "|".join(map(str, horizons[n])))
                            for n in order}}
    curves = {n: {} for n in order}
    for r in budgets:
        cells = []
        row = {"target_samples": r}
        for n in order:
            vs = [runs[(n, r, s)] for s in seeds if (n, r, s) in runs]
            if not vs:
                cells += ["not run", "", ""]
                continue
            rs = [v["ratio"] for v in vs]
            m, se = mean_se(rs)
            curves[n][r] = m
            med = statistics.median(v["error"] for v in vs)
            cells += [f"{m:.3f} ± {se:.3f} ({len(rs)})", f"{sum(x >= a.bar for x in rs)} of {len(rs)}",
                      f"{med:.3g}"]
            (h, rr), = shape[(n, r)]
            row[n] = {"horizon": h, "rollouts": rr, "mean": m, "se": se, "seeds": len(rs), "at_bar": sum(x >= a.bar for x in rs),
                      "ratios": rs, "ratio_ses": [v["se"] for v in vs], "median_error": med}
        for n in paper:
            both = [s for s in seeds if (dn, r, s) in runs and (n, r, s) in runs]
            if len(both) > 1:
                dm, dse = mean_se([runs[(dn, r, s)]["ratio"] - runs[(n, r, s)]["ratio"] for s in both])
                cells.append(f"{dm:+.3f} ± {dse:.3f} ({len(both)})")
                row[f"difference_{n}"] = {"mean": dm, "se": dse, "seeds": len(both)}
            else:
                cells.append("")
        print(f"| {r:,} | " + " | ".join(cells) + " |")
        summary["budgets"].append(row)

    def fmt(b, n):
        ran = [r for r in budgets if r in curves[n]]
        return f"{b:,}" if b is not None else f">{ran[-1]:,}"

    cross = {n: crossing(curves[n], budgets, a.bar) for n in order}
    print(f"\nSamples to {a.bar:.0%} of the source return (mean over seeds): "
          + ", ".join(f"{n} {fmt(cross[n], n)}" for n in order))
    # Bootstrap over calibration seeds, paired: a resample draws seeds, and every curve uses the same
    # ones. The paper's best choice in a resample is the one of random / source that crosses first.
    # A choice run on fewer seeds (source-anchored, say) averages the picked seeds it has.
    rng = random.Random(0)
    cells_run = {(n, r) for (n, r, s) in runs}
    factors = []
    for _ in range(a.boot if len(seeds) > 1 else 0):
        pick = [rng.choice(seeds) for _ in seeds]
        cur = {n: {} for n in order}
        for (n, r) in cells_run:
            got = [runs[(n, r, s)]["ratio"] for s in pick if (n, r, s) in runs]
            if got:
                cur[n][r] = mean(got)
        bd = crossing(cur[dn], budgets, a.bar)
        bp = [b for b in (crossing(cur[n], budgets, a.bar) for n in paper) if b is not None]
        br = min(bp) if bp else None
        if bd is None:
            factors.append(0.0 if br is not None else float("nan"))
        elif br is None:
            factors.append(float("inf"))
        else:
            factors.append(br / bd)
    if factors:
        known = [f for f in factors if not math.isnan(f)]
        share2 = sum(f >= 2 for f in known) / len(factors)
        share1 = sum(f > 1 for f in known) / len(factors)
        neither = sum(math.isnan(f) for f in factors) / len(factors)
        med = statistics.median(known) if known else float("nan")
        print(f"Bootstrap over the {len(seeds)} calibration seeds ({len(factors)} resamples), the design "
              f"against the first of {' / '.join(paper)} to cross: ≥ 2x fewer target samples in "
              f"{share2:.0%}, fewer in {share1:.0%}, neither crosses in {neither:.0%}; median factor "
              f"{med:g} (inf: no paper choice crosses on the grid)")
        summary["bootstrap"] = {"seeds": seeds, "resamples": len(factors), "share_ge_2x": share2,
                                "share_fewer": share1, "share_neither": neither, "median_factor": med}
    summary["crossing"] = {n: cross[n] for n in order}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(summary, f, indent=1, allow_nan=True)


if __name__ == "__main__":
    sys.exit(main())
