"""Float helpers for the compiled per-tick code (compiled with it, see ``_native``)."""

from __future__ import annotations

import math
import struct

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

# Native layout: each float's own eight bytes, in order, with no padding (struct's "d").
_PACK3 = struct.Struct("3d").pack
_PACK7 = struct.Struct("7d").pack

#: Zero vectors for what a tick hands out and nobody writes into (a resting command, no
#: assistance, a released stick): read-only, so that sharing one is safe.
ZERO3: FloatArray = np.zeros(3)
ZERO3.flags.writeable = False
ZERO7: FloatArray = np.zeros(7)
ZERO7.flags.writeable = False


def finite(x: float) -> bool:
    """``math.isfinite(x)`` for a float.

    Compiled, ``math.isfinite`` is looked up on the module and called through Python at every
    use (about ten times the cost of the check); ``math.isinf`` and ``math.isnan`` are mypyc
    primitives, which compile to the C library's checks.
    """
    return not (math.isinf(x) or math.isnan(x))


def frozen3(x: float, y: float, z: float) -> FloatArray:
    """``np.array((x, y, z))`` made read-only: the same float64 bits, shape (3,).

    For a tick's records, which nobody writes into: numpy's constructor from a tuple first
    discovers the tuple's type and shape, and a view of the packed bytes skips that (compiled,
    0.24–0.31 µs against numpy's 0.30–0.41 µs on the 2-core machine).
    """
    return np.frombuffer(_PACK3(x, y, z))


def joints7(values: list[float]) -> FloatArray:
    """``np.array(values)`` for seven floats (a joint vector): the same float64 bits, shape (7,),
    writable (a copy of the packed bytes; compiled, 0.33 µs against numpy's 0.37 µs)."""
    return np.frombuffer(bytearray(_PACK7(*values)))
