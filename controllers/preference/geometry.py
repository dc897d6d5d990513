"""Road and lot geometry of an observation's drivable area: its edges, a road's walls and local frame."""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

if TYPE_CHECKING:
    from controllers.preference.scene import Scene


@functools.lru_cache(maxsize=16)
def cached_edges(boundary: tuple) -> tuple[np.ndarray, np.ndarray, bool]:
    """:func:`boundary_edges` of an observation's boundary, cached: it is the same decision after decision."""
    a, b, convex = boundary_edges(np.asarray(boundary, dtype=float).reshape(-1, 2))
    a.flags.writeable = b.flags.writeable = False
    return a, b, convex


@functools.lru_cache(maxsize=16)
def cached_walls(boundary: tuple, goal: tuple, ends: tuple = ()) -> tuple[np.ndarray, ...] | None:
    """:func:`road_walls` of an exit's segment, cached like :func:`cached_edges`."""
    a, b, _ = cached_edges(boundary)
    walls = road_walls(a, b, np.asarray(goal, dtype=float), np.asarray(ends, dtype=float).reshape(-1, 3))
    if walls is not None:
        for w in walls:
            w.flags.writeable = False
    return walls


ON_LINE = 0.01
"""A boundary edge whose two ends are this close to an end's line lies on it [m] (above the segmenter's and
shapely's rounding of vertices, 1 mm, far below a road's width)."""


def end_edges(a: np.ndarray, b: np.ndarray, pose: np.ndarray) -> np.ndarray | None:
    """The edges (CCW edges ``a → b``) of a road lot's open end at ``pose = (x, y, h)``, in walk order.

    The end is the line through the pose across its heading; its edges are the run of consecutive edges
    lying on that line (both ends within :data:`ON_LINE`) nearest the pose's point (the run through it).
    ``None`` when no edge, or every edge, lies on the line.
    """
    m = len(a)
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    da = (a[:, 0] - pose[0]) * c + (a[:, 1] - pose[1]) * s  # along the heading: off the line
    db = (b[:, 0] - pose[0]) * c + (b[:, 1] - pose[1]) * s
    on = (np.abs(da) <= ON_LINE) & (np.abs(db) <= ON_LINE)
    if not on.any():
        return None
    if on.all():
        return None
    # runs of consecutive on-line edges, walked from an edge that is off the line
    start = (int(np.flatnonzero(~on)[0]) + 1) % m
    runs: list[list[int]] = []
    for k in (start + np.arange(m)) % m:
        if on[k]:
            if runs and runs[-1][-1] == (k - 1) % m:
                runs[-1].append(int(k))
            else:
                runs.append([int(k)])
    px, py = float(pose[0]), float(pose[1])

    def gap(run: list[int]) -> float:
        """Distance of the pose's point to the run's edges [m]."""
        e = b[run] - a[run]
        t = np.clip(((px - a[run, 0]) * e[:, 0] + (py - a[run, 1]) * e[:, 1])
                    / np.maximum(e[:, 0] ** 2 + e[:, 1] ** 2, 1e-12), 0, 1)
        return float(np.min(np.hypot(a[run, 0] + t * e[:, 0] - px, a[run, 1] + t * e[:, 1] - py)))

    return np.array(min(runs, key=gap))


def road_walls(
    a: np.ndarray, b: np.ndarray, goal: np.ndarray, ends: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Split a road's lot (CCW edges ``a → b``) into its left and right walls, both ends left open.

    The lot is a band along the road: the current segment, or the segment joined with the next one
    (through a junction, with the edge after it; then the goal's exit line crosses it inside). With the
    lot's ``ends`` ``[2, 3]`` (``Place.ends``: the entry's and the far end's poses) each end is the run of
    edges on the line across that pose (:func:`end_edges`): exact however unequal the walls are (a
    junction's walls run past other approaches' mouths and round corners of different lengths).
    Counter-clockwise, the edges after the far end are the left wall (traversed backwards), those after the
    entry the right wall.

    Without ends (a hand-made observation) they are guessed from the goal: the line through the goal
    across its heading meets the right wall and the left wall (the nearest crossings on either side; when
    the goal lies on an edge, that edge is the far end). Walking counter-clockwise from the right crossing
    to the left one passes the far end, from the left to the right one the near end; each end is the edge
    half-way along its walk (right while the walls differ by less than the end's width). ``None`` when
    the polygon is not such a band.
    """
    m = len(a)
    if m < 4:
        return None
    if ends is not None and len(ends) == 2:
        near_run, far_run = end_edges(a, b, ends[0]), end_edges(a, b, ends[1])
        if near_run is not None and far_run is not None and not set(near_run.tolist()) & set(far_run.tolist()):
            return _split(a, b, int(near_run[0]), int(near_run[-1]), int(far_run[0]), int(far_run[-1]))
    e = b - a
    elen = np.hypot(e[:, 0], e[:, 1])
    gx, gy, gh = float(goal[0]), float(goal[1]), float(goal[2])
    nx, ny = -math.sin(gh), math.cos(gh)  # the goal's left
    # crossings goal + s n = a + t e: s along the normal, t along the edge
    den = e[:, 0] * ny - e[:, 1] * nx
    ok = np.abs(den) > 1e-12
    safe = np.where(ok, den, 1.0)
    qx, qy = a[:, 0] - gx, a[:, 1] - gy
    t = (qy * nx - qx * ny) / safe
    sn = (e[:, 0] * qy - e[:, 1] * qx) / safe
    hit = ok & (t >= -1e-9) & (t <= 1 + 1e-9)
    tt = np.clip(((gx - a[:, 0]) * e[:, 0] + (gy - a[:, 1]) * e[:, 1]) / np.maximum(elen**2, 1e-12), 0, 1)
    on = np.hypot(a[:, 0] + tt * e[:, 0] - gx, a[:, 1] + tt * e[:, 1] - gy)
    pos = np.concatenate([[0.0], np.cumsum(elen)])  # perimeter position of each edge's start
    total = float(pos[-1])

    def mid_edge(p0: float, p1: float) -> int:
        """The edge at the middle of the counter-clockwise walk from perimeter position p0 to p1."""
        span = (p1 - p0) % total
        mid = (p0 + 0.5 * span) % total
        return int(min(np.searchsorted(pos, mid, side="right") - 1, m - 1))

    if on.min() < 1e-6:  # the goal on an edge: the lot is the segment alone, that edge is its exit
        far = int(np.argmin(on))
        p_far = pos[far] + 0.5 * elen[far]
        near = mid_edge(p_far, p_far + total - 1e-9)
    else:
        left, right = hit & (sn > 0), hit & (sn < 0)
        if not left.any() or not right.any():
            return None
        il = int(np.flatnonzero(left)[np.argmin(sn[left])])
        ir = int(np.flatnonzero(right)[np.argmax(sn[right])])
        p_l, p_r = pos[il] + t[il] * elen[il], pos[ir] + t[ir] * elen[ir]
        far, near = mid_edge(p_r, p_l), mid_edge(p_l, p_r)
    if far == near:
        return None
    return _split(a, b, near, near, far, far)


def _split(a: np.ndarray, b: np.ndarray, n0: int, n1: int, f0: int, f1: int) -> tuple[np.ndarray, ...] | None:
    """The walls between the near end (edges ``n0..n1``, CCW) and the far end (``f0..f1``); ``None`` if one is empty."""
    m = len(a)
    lw = (f1 + 1 + np.arange((n0 - f1 - 1) % m)) % m
    rw = (n1 + 1 + np.arange((f0 - n1 - 1) % m)) % m
    if len(lw) == 0 or len(rw) == 0:
        return None
    return a[lw], b[lw], a[rw], b[rw]


def chain_nearest(
    px: np.ndarray, py: np.ndarray, ca: np.ndarray, cb: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest point ``(qx, qy)`` on a polyline (edges ``ca → cb``) to points ``[...]``, and the signed distance.

    The distance is positive on the left of the nearest edge (inside a counter-clockwise polygon).
    """
    px, py = np.broadcast_arrays(np.asarray(px, dtype=float), np.asarray(py, dtype=float))
    out = np.empty((3, px.size))
    _chain_nearest(np.ascontiguousarray(px).ravel(), np.ascontiguousarray(py).ravel(), _chain(ca), _chain(cb),
                   out)
    return out[0].reshape(px.shape), out[1].reshape(px.shape), out[2].reshape(px.shape)


def _chain(c: np.ndarray) -> np.ndarray:
    """Edge points ``[m, 2]`` as a C-contiguous float64 array for a compiled loop (a view where they are one)."""
    return np.ascontiguousarray(c, dtype=float)


@njit(cache=True)
def chain_table(ca, cb):  # pragma: no cover
    """A polyline's edges ``ca → cb`` ``[m, 2]`` as ``[m, 9]`` rows for :func:`nearest_in`, compiled.

    Per edge its start ``(ax, ay)``, its vector ``(ex, ey) = b - a``, ``max(|e|², 1e-12)`` (numpy's
    operations) and its bounding box ``(x_lo, x_hi, y_lo, y_hi)``.
    """
    tab = np.empty((ca.shape[0], 9))
    for i in range(ca.shape[0]):
        e0, e1 = cb[i, 0] - ca[i, 0], cb[i, 1] - ca[i, 1]
        el2 = e0 ** 2 + e1 ** 2
        tab[i, 0], tab[i, 1], tab[i, 2], tab[i, 3] = ca[i, 0], ca[i, 1], e0, e1
        tab[i, 4] = el2 if el2 >= 1e-12 or math.isnan(el2) else 1e-12
        tab[i, 5], tab[i, 6] = min(ca[i, 0], cb[i, 0]), max(ca[i, 0], cb[i, 0])
        tab[i, 7], tab[i, 8] = min(ca[i, 1], cb[i, 1]), max(ca[i, 1], cb[i, 1])
    return tab


@njit(cache=True, inline="always")
def _edge_d2(px, py, tab, i):  # pragma: no cover
    """Squared distance of ``(px, py)`` to edge ``i`` of a :func:`chain_table`, and its ``t``.

    As numpy computes them: ``t = clip((d·e) / el², 0, 1)`` (the division only where it is not clipped),
    ``d2 = |d - t e|²``.
    """
    dx, dy = px - tab[i, 0], py - tab[i, 1]
    e0, e1, el2 = tab[i, 2], tab[i, 3], tab[i, 4]
    dot = dx * e0 + dy * e1
    if dot <= 0.0:
        t = 0.0
    elif dot >= el2:
        t = 1.0
    elif dot == dot:
        t = dot / el2
    else:
        t = dot  # NaN, kept as numpy's clip keeps it
    rx, ry = dx - t * e0, dy - t * e1
    return rx * rx + ry * ry, t


_PRUNE_EDGES = 4
"""Polylines of more edges skip the edges whose bounding box is farther than the best one so far."""


@njit(cache=True)
def nearest_in(px, py, tab, guess):  # pragma: no cover
    """:func:`chain_nearest` of one point on :func:`chain_table` rows: ``(qx, qy, signed distance, edge)``.

    The distance is ``sqrt`` of :func:`nearest_d2`'s, negative where its side is not ``>= 0``.
    """
    qx, qy, d2, side, j = nearest_d2(px, py, tab, guess)
    dist = math.sqrt(d2)
    return qx, qy, (dist if side >= 0 else -dist), j


@njit(cache=True, inline="always")
def nearest_d2(px, py, tab, guess):  # pragma: no cover
    """The nearest point of a polyline (:func:`chain_table` rows) to one point: ``(qx, qy, d2, side, edge)``.

    numpy's result (:func:`chain_nearest`): the first edge of the smallest squared distance ``d2`` (the first
    NaN if any), its point, and the side ``e × (p - q)`` (``>= 0``: on the left). Edge ``guess`` is tried
    first; on longer polylines an edge whose bounding box is farther (with a margin far above rounding)
    cannot be the nearest and is skipped. ``tests/test_compiled.py``.
    """
    m = tab.shape[0]
    if m <= _PRUNE_EDGES:  # every edge in order: the first smallest
        j, best, tj, nan = 0, np.inf, 0.0, False
        for i in range(m):
            d2, t = _edge_d2(px, py, tab, i)
            if d2 < best:
                j, best, tj = i, d2, t
            nan = nan or d2 != d2
    else:
        j = guess if 0 <= guess < m else 0
        best, tj = _edge_d2(px, py, tab, j)
        nan = best != best
        for i in range(m):
            if i == j or nan:
                continue
            bx = max(max(tab[i, 5] - px, px - tab[i, 6]), 0.0)
            by = max(max(tab[i, 7] - py, py - tab[i, 8]), 0.0)
            if bx * bx + by * by > best * (1.0 + 1e-6) + 1e-6:
                continue
            d2, t = _edge_d2(px, py, tab, i)
            if d2 < best or (d2 == best and i < j):
                j, best, tj = i, d2, t
            elif d2 != d2:
                nan = True
    if nan:  # numpy's argmin: the first NaN
        for i in range(m):
            d2, t = _edge_d2(px, py, tab, i)
            if d2 != d2:
                j, best, tj = i, d2, t
                break
    e0, e1 = tab[j, 2], tab[j, 3]
    qx, qy = tab[j, 0] + tj * e0, tab[j, 1] + tj * e1
    side = e0 * (py - qy) - e1 * (px - qx)  # > 0: left of the edge (inside of a CCW polygon)
    return qx, qy, best, side, j


@njit(cache=True)
def _chain_nearest(px, py, ca, cb, out):  # pragma: no cover
    """:func:`chain_nearest` of points ``[N]`` into ``out`` ``[3, N]``, compiled (:func:`nearest_in`)."""
    tab, j = chain_table(ca, cb), 0
    for k in range(px.shape[0]):
        out[0, k], out[1, k], out[2, k], j = nearest_in(px[k], py[k], tab, j)


@njit(cache=True)
def frame_one(px, py, lt, rt):  # pragma: no cover
    """:func:`road_frame` of one point on the walls' :func:`chain_table` rows, compiled.

    ``(cx, cy, nx, ny, lat, half)`` in numpy's operations.
    """
    lx, ly, _, _ = nearest_in(px, py, lt, 0)
    rx, ry, _, _ = nearest_in(px, py, rt, 0)
    wx, wy = lx - rx, ly - ry
    w = np.hypot(wx, wy)
    w = w if w >= 1e-9 or math.isnan(w) else 1e-9
    nx, ny = wx / w, wy / w
    cx, cy = 0.5 * (lx + rx), 0.5 * (ly + ry)
    return cx, cy, nx, ny, (px - cx) * nx + (py - cy) * ny, 0.5 * w


@njit(cache=True)
def _road_frame(px, py, la, lb, ra, rb, out):  # pragma: no cover
    """:func:`road_frame` of points ``[N]`` into ``out`` ``[6, N]``, compiled (:func:`frame_one`)."""
    lt, rt = chain_table(la, lb), chain_table(ra, rb)
    for k in range(px.shape[0]):
        out[0, k], out[1, k], out[2, k], out[3, k], out[4, k], out[5, k] = frame_one(px[k], py[k], lt, rt)


def road_frame(
    px: np.ndarray, py: np.ndarray, scene: Scene
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Local road frame at points ``[...]`` from the walls (requires ``scene.walls``).

    Returns the centre ``(cx, cy)``, the unit left normal ``(nx, ny)`` (the road's heading is
    ``atan2(-nx, ny)``), the lateral offset from the centre [m] and the half width [m]: from the nearest
    points on the left and the right wall (:func:`chain_nearest`), the centre half-way, the normal along
    the right-to-left chord.
    """
    px, py = np.broadcast_arrays(np.asarray(px, dtype=float), np.asarray(py, dtype=float))
    out = np.empty((6, px.size))
    _road_frame(np.ascontiguousarray(px).ravel(), np.ascontiguousarray(py).ravel(),
                *(_chain(w) for w in scene.walls), out)
    return tuple(q.reshape(px.shape) for q in out)


def boundary_edges(verts: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """Edges of a polygon, oriented counter-clockwise, and whether it is convex."""
    if len(verts) < 3:
        return np.zeros((0, 2)), np.zeros((0, 2)), True
    if len(verts) > 3 and np.allclose(verts[0], verts[-1]):
        verts = verts[:-1]
    x, y = verts[:, 0], verts[:, 1]
    area2 = float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    if area2 < 0:
        verts = verts[::-1]
    a, b = verts, np.roll(verts, -1, axis=0)
    e = b - a
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    return a, b, bool(np.all(cross >= -1e-9))
