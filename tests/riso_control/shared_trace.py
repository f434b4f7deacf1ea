"""A scripted Shared-mode session through the controller and the simulator, for regression pins.

``trace(config)`` drives a fixed stick-and-bumper script (reach, let go, reach again, step the
pad pressure, lift) and returns every tick's α, a_R, a and joint command. The conservative
variant's pin (``data/conservative_shared_trace.json``) was recorded from the controller as it
was before the paper's Shared mode existed (commit 0ac08c4), so its test shows that the variant
still behaves as the system did. Regenerate only on purpose:
``python -m tests.riso_control.shared_trace --write``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from riso_control.catalog import load_catalog
from riso_control.controller import Controller, ControllerConfig
from riso_control.input_mapping import (
    BUTTON_LB,
    N_BUTTONS,
    GamepadSnapshot,
    InputMapping,
)
from riso_control.sim import Simulator, random_layout

PIN = Path(__file__).parent / "data" / "conservative_shared_trace.json"

#: (seconds, left stick x, left stick y, right stick y, bumper LB held)
SCRIPT: tuple[tuple[float, float, float, float, bool], ...] = (
    (1.0, 0.0, -0.8, 0.6, False),  # forward and down
    (0.5, 0.0, 0.0, 0.0, False),  # let go
    (1.0, 0.5, -0.3, 0.5, False),  # toward the right, down
    (0.5, 0.0, 0.0, 0.0, False),
    (0.1, 0.0, 0.0, 0.0, True),  # pad pressure down, three presses
    (0.2, 0.0, 0.0, 0.0, False),
    (0.1, 0.0, 0.0, 0.0, True),
    (0.2, 0.0, 0.0, 0.0, False),
    (0.1, 0.0, 0.0, 0.0, True),
    (0.4, 0.0, 0.0, 0.0, False),
    (0.8, 0.0, 0.0, -0.8, False),  # up
    (0.5, -0.4, 0.2, 0.0, False),
)


def trace(config: ControllerConfig) -> dict[str, Any]:
    specs = load_catalog()
    sim = Simulator(specs, random_layout(specs, 11))
    ctl = Controller(config)
    ctl.set_objects(sim.object_views())
    mapping = InputMapping()
    prev: GamepadSnapshot | None = None
    rows: dict[str, list[Any]] = {"alpha": [], "a_r": [], "a": [], "dq": []}
    for seconds, lx, ly, ry, lb in SCRIPT:
        buttons = [0.0] * N_BUTTONS
        buttons[BUTTON_LB] = 1.0 if lb else 0.0
        snap = GamepadSnapshot((lx, ly, 0.0, ry), tuple(buttons))
        for _ in range(round(seconds / sim.config.dt_s)):
            cmd, rec = ctl.tick(sim.state(), mapping.map(snap, prev, sim.config.dt_s))
            prev = snap
            sim.apply(cmd)
            sim.step()
            rows["alpha"].append(rec.alpha)
            rows["a_r"].append(rec.a_r.tolist())
            rows["a"].append(rec.a.tolist())
            rows["dq"].append(cmd.dq_radps.tolist())
    return rows


def main(argv: list[str]) -> int:
    if argv != ["--write"]:
        sys.stderr.write("usage: python -m tests.riso_control.shared_trace --write\n")
        return 2
    PIN.write_text(json.dumps(trace(ControllerConfig.conservative()), indent=None) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
