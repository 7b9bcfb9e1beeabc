"""``atan2`` and ``exp`` that round the same on every x86 CPU.

NumPy dispatches ``np.arctan2``, ``np.exp``, ``np.log`` and ``**`` to AVX-512 loops where the CPU
has them, and those round differently from the C library's scalar functions (by an ulp, for some
inputs); ``np.sin``, ``np.cos``, ``np.hypot`` and ``np.sqrt`` agree. That made a synthetic corpus
generated on an AVX-512 machine differ from the same seed's corpus generated on an AVX2 one (by
~1e-11 m, which float32 features turn into ~1e-4 of a model's test minADE). These go through the C
library's ``atan2`` / ``exp`` / ``pow`` (Python's ``math``), which is what NumPy itself calls without AVX-512:
the same bits everywhere, and the bits the corpora were first generated with.

``np.linalg.solve`` has the same problem one level down: OpenBLAS picks its kernels by CPU, and its
AVX-512 (SkylakeX) triangular solves use fused multiply-adds where the Haswell/Zen ones do not, so a
2x2 system's answer differed by an ulp between machines. ``solve_2x2`` is the elimination those
kernels do without FMA, written out.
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


def solve_2x2(m, b) -> tuple[np.ndarray, float]:
    """``(np.linalg.solve(m, b), determinant)`` for a 2x2 ``m``, with the bits of OpenBLAS's
    Haswell/Zen kernels on every CPU: LU with partial pivoting (the multiplier is ``a21 * (1 / a11)``,
    as LAPACK's getf2 scales a column), then forward and back substitution, no fused multiply-add.
    The determinant is the product of the pivots (sign included); singular ``m`` gives ``det == 0``
    and a non-finite solution rather than an error, so the caller tests ``det`` first."""
    (a11, a12), (a21, a22) = (map(float, row) for row in np.asarray(m, dtype=np.float64))
    b1, b2 = map(float, np.asarray(b, dtype=np.float64))
    sign = 1.0
    if abs(a21) > abs(a11):  # the first row of largest magnitude is the pivot (idamax)
        a11, a12, a21, a22, b1, b2, sign = a21, a22, a11, a12, b2, b1, -1.0
    if a11 == 0.0:
        return np.full(2, math.nan), 0.0
    lower = a21 * (1.0 / a11)
    u22 = a22 - lower * a12
    det = sign * a11 * u22
    if u22 == 0.0:
        return np.full(2, math.nan), 0.0
    x2 = (b2 - lower * b1) / u22
    x1 = (b1 - a12 * x2) / a11
    return np.array([x1, x2]), det


def _exp(v: float) -> float:
    try:
        return math.exp(v)
    except OverflowError:
        return math.inf


__all__ = ["atan2", "cube", "exp", "solve_2x2"]
