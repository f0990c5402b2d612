"""lumos_bridge.map_file: the numpy evaluation of map files that the verification scripts
and tests share. Raw JSON and prepared arrays give the same values; the box test matches
the clamp the evaluation applies."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lumos_bridge import map_file

ROOT = Path(__file__).resolve().parents[2]


def tiny_mlp() -> dict:
    rng = np.random.default_rng(0)
    w0, w1 = rng.normal(size=(5, 3)), rng.normal(size=(2, 5))
    return {"kind": "mlp", "d_t": 3, "d_s": 2, "activation": "relu",
            "input_norm": {"mean": [0.1, 0.2, 0.3], "std": [1.0, 2.0, 0.5]}, "output_norm": None,
            "layers": [{"w": w0.tolist(), "b": [0.0] * 5}, {"w": w1.tolist(), "b": [0.5, -0.5]}],
            "skip": {"w": rng.normal(size=(2, 3)).tolist()},
            "extrapolation": {"lo": [-1.0] * 3, "hi": [1.0] * 3, "slope": rng.normal(size=(2, 3)).tolist()}}


def test_raw_and_prepared_agree_and_the_tail_is_linear():
    m = tiny_mlp()
    p = map_file.prepare(m)
    assert map_file.prepare(p)["layers"][0]["w"] is not None  # idempotent
    x = np.random.default_rng(1).normal(scale=2.0, size=(50, 3))
    np.testing.assert_array_equal(map_file.lift(m, x), map_file.lift(p, x))
    out = map_file.outside_box(p, x)
    assert out.any() and not out.all()
    np.testing.assert_array_equal(out, np.any(np.abs(x) > 1.0, axis=1))
    # beyond the box the output moves along the slope only
    e = np.array([3.0, 0.0, 0.0])
    d = map_file.lift(p, 2 * e) - map_file.lift(p, e)
    np.testing.assert_allclose(d, np.array(m["extrapolation"]["slope"]) @ e, atol=1e-12)


def test_a_linear_map_file():
    path = ROOT / "models/maps/matched-budget/rotated-swimmer.json"
    m = json.loads(path.read_text())
    x = np.random.default_rng(2).normal(size=(4, m["d_t"]))
    want = x @ np.array(m["a"]).T + (np.array(m["b"]) if m["affine"] else 0.0)
    np.testing.assert_allclose(map_file.lift(map_file.load(path), x), want, atol=1e-12)
    assert not map_file.outside_box(m, x).any()


def test_a_gzip_map_reads_as_its_json_whatever_its_name(tmp_path):
    import gzip
    m = tiny_mlp()
    text = json.dumps(m).encode()
    (tmp_path / "m.json").write_bytes(text)
    (tmp_path / "m.json.gz").write_bytes(gzip.compress(text))
    (tmp_path / "renamed.json").write_bytes(gzip.compress(text))
    assert map_file.read(tmp_path / "m.json.gz") == map_file.read(tmp_path / "m.json") == m
    x = np.random.default_rng(3).normal(size=(7, 3))
    want = map_file.lift(map_file.load(tmp_path / "m.json"), x)
    for name in ("m.json.gz", "renamed.json"):
        np.testing.assert_array_equal(map_file.lift(map_file.load(tmp_path / name), x), want)
