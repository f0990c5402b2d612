"""lumos_bridge.machine: the machine description every result JSON carries."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lumos_bridge.machine import cpu_model, machine_info, machine_line  # noqa: E402


def test_machine_info_is_json_and_names_the_cores():
    m = machine_info()
    json.dumps(m)
    assert m["cores"] >= 1 and 1 <= m["affinity"] <= m["cores"]
    assert m["load_avg_1m"] >= 0.0
    assert m["cpu"] == cpu_model()


def test_machine_line_has_cores_and_load():
    line = machine_line()
    assert f"{machine_info()['cores']} cores" in line and "load" in line
