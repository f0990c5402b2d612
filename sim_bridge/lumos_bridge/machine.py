"""Which machine a benchmark or experiment ran on, for the JSON it writes.

One reader of /proc/cpuinfo for every script, so results made by different scripts name
their machine the same way.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any


def cpu_model() -> str:
    """The CPU's model name ("" when /proc/cpuinfo is absent or has none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or ""


def machine_info() -> dict[str, Any]:
    """Host, CPU model, core count, the cores this process may use, 1-minute load."""
    return {"host": platform.node(), "cpu": cpu_model(), "cores": os.cpu_count(),
            "affinity": len(os.sched_getaffinity(0)), "load_avg_1m": os.getloadavg()[0],
            "python": platform.python_version()}


def machine_line() -> str:
    """The same in one line, for a table's caption."""
    m = machine_info()
    return f"{platform.machine()} {m['cpu']} {m['cores']} cores, load {m['load_avg_1m']:.1f}"
