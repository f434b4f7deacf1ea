"""Compiled kernels for the per-tick numerics (numba).

The kinematics and the IK run several times per control tick, in the server's loop and in every
simulated run of a study. On arrays of 3 to 8×4×4 numbers, numpy spends most of each call in its
own dispatch, not in the arithmetic; a compiled loop over plain floats does the same arithmetic
without it.

Every kernel is compiled when its module is imported (an explicit signature), never at its first
call: a real-time loop must not stall for a compiler in its first tick. The machine code is
cached (numba's ``cache=True``: in ``__pycache__`` beside the source, or in ``NUMBA_CACHE_DIR``
when that is set, as the Docker image does), so only the first import on a machine pays for the
compile, about 5 s on the 2-core machine; a cached import takes about 0.1 s.

The kernels do the same arithmetic as the numpy expressions they replaced, in a different order
(a loop's sum rather than BLAS's), so their results differ from those in the last bits only.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

from numba import njit

F = TypeVar("F", bound=Callable[..., Any])


def kernel(signature: str) -> Callable[[F], F]:
    """Compile a function for one signature (numba's notation, e.g. ``"f8(f8[:])"``).

    ``error_model="numpy"``: a float division by zero gives inf or NaN as numpy does, rather
    than raising, so that the callers' finiteness checks see what they saw before.
    """

    def compile_(fn: F) -> F:
        # The dispatcher is called exactly as the function is: to its callers it is the function.
        return cast(F, njit(signature, cache=True, nogil=True, error_model="numpy")(fn))

    return compile_


def entry_point(dispatcher: F) -> F:
    """The compiled code of a kernel's one signature, called without numba's dispatcher.

    The dispatcher types every argument on every call to choose an overload: about 0.3–0.5 µs
    of a 1–4 µs call on the 2-core machine. The entry point runs the same machine code (the
    same results, bit for bit) but checks only that each array argument is an ndarray: a
    float32 or integer array, or one of other dimensions, is read as the signature's type, which
    gives wrong numbers or reads past the array. Use it only on arrays the caller made itself
    (never on what a device or a request delivered), where the signature's types are certain.
    """
    (compiled,) = cast(Any, dispatcher).overloads.values()
    return cast(F, compiled.entry_point)
