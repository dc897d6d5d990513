"""Road and lot geometry of an observation's drivable area: its edges, a road's walls and local frame."""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from controllers.preference.scene import Scene


@functools.lru_cache(maxsize=16)
def cached_edges(boundary: tuple) -> tuple[np.ndarray, np.ndarray, bool]:
    """:func:`boundary_edges` of an observation's boundary, cached: it is the same decision after decision."""
    a, b, convex = boundary_edges(np.asarray(boundary, dtype=float).reshape(-1, 2))
    a.flags.writeable = b.flags.writeable = False
    return a, b, convex


@functools.lru_cache(maxsize=16)
def cached_walls(boundary: tuple, goal: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`road_walls` of an exit's segment, cached like :func:`cached_edges`."""
    a, b, _ = cached_edges(boundary)
    walls = road_walls(a, b, np.asarray(goal, dtype=float))
    if walls is not None:
        for w in walls:
            w.flags.writeable = False
    return walls


def road_walls(
    a: np.ndarray, b: np.ndarray, goal: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Split a road's lot (CCW edges ``a → b``) into its left and right walls, both ends left open.

    The lot is a band along the road: the current segment, or the segment joined with the next one
    (then the goal's exit line crosses it inside). The line through the goal across its heading meets
    the right wall and the left wall (the nearest crossings on either side; when the goal lies on an
    edge, that edge is the far end). Walking counter-clockwise from the right crossing to the left one
    passes the far end, from the left to the right one the near end (the entry); each end is the edge
    half-way along its walk (exact when both walls are equally long, right while they differ by less
    than the end's width). Counter-clockwise, the edges after the far end are the left wall (traversed
    backwards), those after the entry the right wall. ``None`` when the polygon is not such a band.
    """
    m = len(a)
    if m < 4:
        return None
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
    lw = (far + 1 + np.arange((near - far - 1) % m)) % m
    rw = (near + 1 + np.arange((far - near - 1) % m)) % m
    if len(lw) == 0 or len(rw) == 0:
        return None
    return a[lw], b[lw], a[rw], b[rw]


def chain_nearest(
    px: np.ndarray, py: np.ndarray, ca: np.ndarray, cb: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest point ``(qx, qy)`` on a polyline (edges ``ca → cb``) to points ``[...]``, and the signed distance.

    The distance is positive on the left of the nearest edge (inside a counter-clockwise polygon).
    """
    e = cb - ca
    el2 = np.maximum(e[:, 0] ** 2 + e[:, 1] ** 2, 1e-12)
    dx, dy = px[..., None] - ca[:, 0], py[..., None] - ca[:, 1]
    t = np.clip((dx * e[:, 0] + dy * e[:, 1]) / el2, 0.0, 1.0)
    rx, ry = dx - t * e[:, 0], dy - t * e[:, 1]
    d2 = rx * rx + ry * ry
    j = np.argmin(d2, -1)[..., None]
    qx = np.take_along_axis(ca[:, 0] + t * e[:, 0], j, -1)[..., 0]
    qy = np.take_along_axis(ca[:, 1] + t * e[:, 1], j, -1)[..., 0]
    ex, ey = e[j[..., 0], 0], e[j[..., 0], 1]
    side = ex * (py - qy) - ey * (px - qx)  # > 0: left of the edge (inside of a CCW polygon)
    dist = np.sqrt(np.take_along_axis(d2, j, -1)[..., 0])
    return qx, qy, np.where(side >= 0, dist, -dist)


def road_frame(
    px: np.ndarray, py: np.ndarray, scene: Scene
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Local road frame at points ``[...]`` from the walls (requires ``scene.walls``).

    Returns the centre ``(cx, cy)``, the unit left normal ``(nx, ny)`` (the road's heading is
    ``atan2(-nx, ny)``), the lateral offset from the centre [m] and the half width [m].
    """
    la, lb, ra, rb = scene.walls
    lx, ly, _ = chain_nearest(px, py, la, lb)
    rx, ry, _ = chain_nearest(px, py, ra, rb)
    wx, wy = lx - rx, ly - ry
    w = np.maximum(np.hypot(wx, wy), 1e-9)
    nx, ny = wx / w, wy / w
    cx, cy = 0.5 * (lx + rx), 0.5 * (ly + ry)
    lat = (px - cx) * nx + (py - cy) * ny
    return cx, cy, nx, ny, lat, 0.5 * w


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
