"""pytest setup for sim_bridge: makes `import lumos_bridge` work from any cwd."""

from __future__ import annotations

import sys
from pathlib import Path

SIM_BRIDGE = Path(__file__).resolve().parents[1]
if str(SIM_BRIDGE) not in sys.path:
    sys.path.insert(0, str(SIM_BRIDGE))
