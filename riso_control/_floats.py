"""Float checks for the compiled per-tick code (compiled with it, see ``_native``)."""

from __future__ import annotations

import math


def finite(x: float) -> bool:
    """``math.isfinite(x)`` for a float.

    Compiled, ``math.isfinite`` is looked up on the module and called through Python at every
    use (about ten times the cost of the check); ``math.isinf`` and ``math.isnan`` are mypyc
    primitives, which compile to the C library's checks.
    """
    return not (math.isinf(x) or math.isnan(x))
