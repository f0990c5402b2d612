"""Helpers shared by the end-to-end tests: where the binary is, running it, and the checks
every test file makes of its output (one-line errors, balanced sample accounting).

The test files import these by name (`from _helpers import lumos, ...`); pytest puts this
directory on `sys.path` (rootdir-relative `prepend` import mode, no `__init__.py`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(os.environ.get("LUMOS_BIN", ROOT / "target/release/lumos"))
PYTHON = ROOT / ".venv/bin/python" if (ROOT / ".venv/bin/python").exists() else Path(sys.executable)
# `lumos_bridge` (the simulator side) for the tests that evaluate maps or rollouts in-process.
if str(ROOT / "sim_bridge") not in sys.path:
    sys.path.insert(0, str(ROOT / "sim_bridge"))


def lumos(*args: str, env: dict | None = None, cwd: Path = ROOT, timeout: float = 600) -> subprocess.CompletedProcess:
    """Runs the `lumos` binary with `args` (extra `env` on top of ours) and captures its output."""
    if not BIN.exists():
        pytest.fail(f"{BIN} not built (run `make build`)")
    return subprocess.run([str(BIN), *args], capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, **(env or {})), cwd=cwd)


def ok_json(res: subprocess.CompletedProcess) -> dict:
    """The JSON report of a run that must have succeeded."""
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def calibrate_json(*args: str, env: dict | None = None, timeout: float = 600) -> dict:
    """`lumos calibrate ARGS --json`, which must succeed."""
    return ok_json(lumos("calibrate", *args, "--json", env=env, timeout=timeout))


def one_line_error(res: subprocess.CompletedProcess, skip_notes: bool = False) -> str:
    """The single `lumos: error: ` line of a run that failed with status 2 (no panic, no
    traceback); with `skip_notes`, `lumos: note:` lines around it are allowed."""
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    lines = [l for l in res.stderr.splitlines() if l.strip() and not (skip_notes and l.startswith("lumos: note:"))]
    assert len(lines) == 1, res.stderr
    assert "panicked" not in res.stderr and "Traceback" not in res.stderr
    assert lines[0].startswith("lumos: error: ")
    return lines[0]


def assert_balanced(report: dict) -> None:
    """Every sample that arrived was accumulated, rejected, or discarded with a dead
    simulator's chunk (which was then re-issued); completed chunks lost nothing."""
    for role in ("target", "source_accounting"):
        acc = report[role]
        rejected = sum(acc["rejected"].values())
        assert acc["received"] == acc["accumulated"] + rejected + acc["discarded"], (role, acc)
        assert acc["sent"] == acc["accumulated"] + acc["rejected"]["nonfinite"], (role, acc)
