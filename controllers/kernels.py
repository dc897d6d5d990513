"""Compiled twins of the numpy calls the controllers' loops replace, and the glue that hands arrays to them.

Each twin makes numpy's operations in numpy's order (``tests/test_compiled.py`` compares them), so a compiled
loop computes what its numpy expression computes: the controllers' decisions do not depend on which runs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def interp(v, xp, fp):  # pragma: no cover
    """``np.interp(v, xp, fp)`` of one number, non-decreasing ``xp``: numpy's cases and operations."""
    m = xp.shape[0]
    if m == 1:
        return fp[0]
    if math.isnan(v):
        return v
    if v < xp[0]:
        return fp[0]
    if v > xp[m - 1]:
        return fp[m - 1]
    j = 0
    while j + 1 < m and xp[j + 1] <= v:
        j += 1
    if j == m - 1 or xp[j] == v:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    res = slope * (v - xp[j]) + fp[j]
    if math.isnan(res):
        res = slope * (v - xp[j + 1]) + fp[j + 1]
        if math.isnan(res) and fp[j] == fp[j + 1]:
            res = fp[j]
    return res


@njit(cache=True)
def unwrap(p):  # pragma: no cover
    """``np.unwrap`` of angles ``p`` ``[m]`` [rad], compiled: its operations in its order."""
    out = p.copy()
    corr = 0.0
    for i in range(1, len(p)):
        dd = p[i] - p[i - 1]
        ddmod = (dd - -math.pi) % (2 * math.pi) + -math.pi
        if ddmod == -math.pi and dd > 0:
            ddmod = math.pi
        fix = 0.0 if abs(dd) < math.pi else ddmod - dd
        corr = fix if i == 1 else corr + fix
        out[i] = p[i] + corr
    return out


def rollouts(states: np.ndarray) -> np.ndarray:
    """States ``[..., T, 5]`` as a C-contiguous ``[B, T, 5]`` float64 array (a view where they already are)."""
    return rows(states, states.shape).reshape(-1, *states.shape[-2:])


def rows(a: np.ndarray | float, shape: tuple[int, ...]) -> np.ndarray:
    """``a`` broadcast to ``shape`` ``[..., T]`` as a C-contiguous float64 ``[rows, T]`` array for a compiled loop.

    A view where ``a`` already is one; otherwise one copy.
    """
    a = np.asarray(a, dtype=float)
    if a.shape != shape:
        a = np.broadcast_to(a, shape)
    return np.ascontiguousarray(a).reshape(math.prod(shape[:-1]), shape[-1])


@njit(cache=True)
def row(a, i):  # pragma: no cover
    """Row ``i`` of a compiled loop's input ``a``, or its only row: one ``[1, D]`` stands for every row."""
    return i if a.shape[0] > 1 else 0


@njit(cache=True)
def numpy_sum(a, n):  # pragma: no cover
    """``a[:n].sum()`` in numpy's order (pairwise, 8 accumulators; ``tests/test_compiled.py``)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    if n > 128:
        m = n // 2
        m -= m % 8
        return numpy_sum(a, m) + numpy_sum(a[m:], n - m)
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    i = 8
    while i < n - n % 8:
        r0, r1, r2, r3 = r0 + a[i], r1 + a[i + 1], r2 + a[i + 2], r3 + a[i + 3]
        r4, r5, r6, r7 = r4 + a[i + 4], r5 + a[i + 5], r6 + a[i + 6], r7 + a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res
