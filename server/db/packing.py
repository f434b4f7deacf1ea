"""Compact vector columns: numpy arrays stored as little-endian float32 bytes."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

F32_LE = np.dtype("<f4")


def pack_f32(arr: npt.ArrayLike) -> bytes:
    """Packs an array as little-endian float32 bytes, row-major (C order).

    Args:
        arr: Any array-like of numbers, e.g. joint angles of shape (7,) or a belief (N, G).

    Returns:
        ``4 * arr.size`` bytes.
    """
    return np.ascontiguousarray(arr, dtype=F32_LE).tobytes()


def unpack_f32(data: bytes, shape: int | tuple[int, ...] | None = None) -> npt.NDArray[np.float32]:
    """Unpacks bytes made by :func:`pack_f32`.

    Args:
        data: The packed bytes.
        shape: Shape to reshape to, e.g. ``(belief_n, belief_g)``; ``None`` gives a flat array.

    Returns:
        A new writable float32 array (native byte order).

    Raises:
        ValueError: If the byte count is not a multiple of 4 or does not match ``shape``.
    """
    flat: npt.NDArray[Any] = np.frombuffer(data, dtype=F32_LE)
    out = flat.astype(np.float32)  # a copy in native order, not a read-only view of `data`
    return out if shape is None else out.reshape(shape)
