"""The documented evaluation of an undo map file in numpy (runtime/stats/src/map_file.rs),
for verification scripts and tests: one implementation, read from the format's
documentation alone, independent of the Rust runtime that it checks.

    m = map_file.load("map.json")      # the JSON with its matrices as float64 arrays
                                       # (gzip-compressed files, e.g. map.json.gz, too)
    y = map_file.lift(m, x)            # x (..., d_t) -> U(x) (..., d_s)
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np


def read(path: str | Path) -> dict:
    """The map file's JSON as written, decompressed first when it is gzip. As in the
    Rust reader, gzip is told by its magic bytes, not by the name."""
    data = Path(path).read_bytes()
    if data[:2] == b"\x1f\x8b":
        data = gzip.decompress(data)
    return json.loads(data)


def load(path: str | Path) -> dict:
    """The map file with its matrices as arrays, so `lift` converts nothing per call."""
    return prepare(read(path))


def prepare(m: dict) -> dict:
    """A parsed map file (JSON dict) with its matrices as arrays; idempotent."""
    f = lambda v: np.asarray(v, dtype=np.float64)  # noqa: E731
    m = dict(m)
    if m["kind"] == "linear":
        m["a"], m["b"] = f(m["a"]), (f(m["b"]) if m.get("b") is not None else None)
        return m
    m["layers"] = [{**l, "w": f(l["w"]), "b": f(l["b"])} for l in m["layers"]]
    for k in ("input_norm", "output_norm"):
        if m.get(k):
            m[k] = {"mean": f(m[k]["mean"]), "std": f(m[k]["std"])}
    if m.get("skip"):
        m["skip"] = {**m["skip"], "w": f(m["skip"]["w"])}
    if m.get("extrapolation"):
        e = m["extrapolation"]
        m["extrapolation"] = {**e, "lo": f(e["lo"]), "hi": f(e["hi"]), "slope": f(e["slope"])}
    return m


def lift(m: dict, x: np.ndarray) -> np.ndarray:
    """U(x) of a map file (`kind` linear or mlp; `m` from `load`, `prepare` or plain JSON)."""
    x = np.asarray(x, dtype=np.float64)
    a = np.asarray
    if m["kind"] == "linear":
        y = x @ a(m["a"]).T
        return y + a(m["b"]) if m["affine"] else y
    ex = m.get("extrapolation")
    c = np.clip(x, a(ex["lo"]), a(ex["hi"])) if ex else x
    h = c
    if m["input_norm"]:
        h = (h - a(m["input_norm"]["mean"])) / a(m["input_norm"]["std"])
    h0 = h
    layers = m["layers"]
    for i, layer in enumerate(layers):
        h = h @ a(layer["w"]).T + a(layer["b"])
        if i + 1 < len(layers):
            h = np.maximum(h, 0) if m["activation"] == "relu" else np.tanh(h)
    if m.get("skip"):
        h = h + h0 @ a(m["skip"]["w"]).T
    if m["output_norm"]:
        h = a(m["output_norm"]["mean"]) + a(m["output_norm"]["std"]) * h
    if ex:
        h = h + (x - c) @ a(ex["slope"]).T
    return h


def outside_box(m: dict, x: np.ndarray) -> np.ndarray:
    """Whether each observation (..., d_t) lies outside an MLP map's training box (where its
    linear tail takes over); all False for maps without one."""
    x = np.asarray(x, dtype=np.float64)
    ex = m.get("extrapolation")
    if not ex:
        return np.zeros(x.shape[:-1], dtype=bool)
    return np.any((x < np.asarray(ex["lo"])) | (x > np.asarray(ex["hi"])), axis=-1)
