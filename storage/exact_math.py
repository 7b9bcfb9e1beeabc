"""``atan2`` and ``exp`` that round the same on every x86 CPU.

NumPy dispatches ``np.arctan2``, ``np.exp``, ``np.log`` and ``**`` to AVX-512 loops where the CPU
has them, and those round differently from the C library's scalar functions (by an ulp, for some
inputs); ``np.sin``, ``np.cos``, ``np.hypot`` and ``np.sqrt`` agree. That made a synthetic corpus
generated on an AVX-512 machine differ from the same seed's corpus generated on an AVX2 one (by
~1e-11 m, which float32 features turn into ~1e-4 of a model's test minADE). These go through the C
library's ``atan2`` / ``exp`` / ``pow`` (Python's ``math``), which is what NumPy itself calls without AVX-512:
the same bits everywhere, and the bits the corpora were first generated with.
"""

from __future__ import annotations

import math

import numpy as np


def _elementwise(fn, *args) -> np.ndarray:
    arrays = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in args))
    out = np.fromiter(map(fn, *(a.ravel() for a in arrays)), dtype=np.float64, count=arrays[0].size)
    return out.reshape(arrays[0].shape)[()]  # 0-d in, NumPy scalar out (as np.arctan2 does)


def atan2(y, x) -> np.ndarray:
    """``np.arctan2(y, x)`` (float64, broadcast), rounded by the C library."""
    return _elementwise(math.atan2, y, x)


def exp(x) -> np.ndarray:
    """``np.exp(x)`` (float64), rounded by the C library (overflow gives inf, as NumPy's does)."""
    return _elementwise(_exp, x)


def cube(x) -> np.ndarray:
    """``x ** 3`` (float64) as NumPy computes it without AVX-512: the C library's ``pow``."""
    return _elementwise(lambda v: math.pow(v, 3.0), x)


def _exp(v: float) -> float:
    try:
        return math.exp(v)
    except OverflowError:
        return math.inf


__all__ = ["atan2", "cube", "exp"]
