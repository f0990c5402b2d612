"""Markdown table of calibration reports (the JSON that `lumos calibrate --json` prints).

    python sim_bridge/scripts/results_table.py docs/results/paper_budget/*.json
"""

from __future__ import annotations

import json
import sys


def fmt(x) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, str):
        return x
    return f"{x:.3g}"


def main(paths: list[str]) -> None:
    print("| task | d_T | H | target samples | ‖Û−U*‖_max (identified) | ‖Û−U*‖_max (all) "
          "| λ_min(Σ) | cond(Σ) | rank/unknowns | residual rms | env steps/s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for p in paths:
        try:
            r = json.load(open(p))
        except (OSError, json.JSONDecodeError):
            continue
        print(f"| {r['task']} | {r['d_t']} | {r['horizon']} | {r['target_samples']} "
              f"| {fmt(r['undo_error_max'])} | {fmt(r['undo_error_max_raw'])} "
              f"| {fmt(r['lambda_min'])} | {fmt(r['condition_number'])} "
              f"| {r['rank']}/{r['unknowns']} | {fmt(r['residual'])} | {r['env_steps_per_s']:.0f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
