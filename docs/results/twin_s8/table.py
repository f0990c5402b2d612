"""Prints the `--ridge twin` tables of docs/CALIBRATION.md from the JSON files beside it."""
from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def row(tag: str) -> str | None:
    c_path, d_path = HERE / f"{tag}.calibrate.json", HERE / f"{tag}.deploy.json"
    if not (c_path.exists() and d_path.exists()):
        return None
    c, d = json.loads(c_path.read_text()), json.loads(d_path.read_text())
    t = c["twin"]
    rows = {r["row"]: r for r in d["rows"]}
    return (f"| {c['task']} | {tag.rsplit('_s', 1)[1]} | {c['target_samples']:,} | {t['scale']:.4f} | "
            f"{t['twin_ridge']:g} → {t['ridge']:.3g} | {t['candidates'][t['chosen']]['smoothed_ratio']:.3f} | "
            f"{c['undo_error_max']:.3g} | {rows['lifted']['return_mean']:.0f} / {rows['source']['return_mean']:.0f} | "
            f"**{d['ratio_lifted_over_source']:.3f}** |")


def main(tags: list[str]) -> None:
    if not tags:
        tags = sorted({p.name.split(".")[0] for p in HERE.glob("*.calibrate.json")})
    print("| task | seed | target samples | scale | twin ridge → target ridge | twin smoothed ratio | "
          "‖Û−U*‖_max | lifted / source return | (b)/(a) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for tag in tags:
        r = row(tag)
        if r:
            print(r)


if __name__ == "__main__":
    main(sys.argv[1:])
