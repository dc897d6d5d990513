"""Clearances of predicted states: to the other vehicles (separating-axis gaps) and to the boundary.

Numpy around compiled loops (numba) that make the numpy version's operations in its order
(``tests/test_compiled.py``); no shapely in the hot path.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controllers.kernels import rollouts, rows
from controllers.preference.geometry import _edge_d2, chain_table, nearest_d2
from controllers.preference.heading import Heading
from controllers.preference.scene import Scene
from cosim.core.dynamics import VehicleParams

# Sample points of a unit rectangle (corners, then centre) in (along, across) half-extent units.
_RECT_POINTS = np.array([(1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (0.0, 0.0)])


def vehicle_clearance(
    states: np.ndarray, scene: Scene, poses: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    heading: Heading | None = None,
) -> np.ndarray:
    """Separation [m] of the ego's rectangle from each other vehicle: ``[..., T, n]`` (< 0: overlap).

    ``states`` is ``[..., T, 5]``; step τ (1-based) is compared with the others at time ``τ dt``
    (:meth:`Scene.other_poses`: at constant velocity, along the road, or along their plans). The separation is the
    separating-axis gap: the largest gap between the two rectangles' projections on their four edge
    normals. It is exact for overlap (negative: the smallest push that separates them) and for
    side-by-side cars, and a lower bound of the Euclidean distance when the nearest features are two
    corners (conservative).
    """
    poses = scene.other_poses(states.shape[-2]) if poses is None else poses
    return clearances(states, scene.others, scene.params, poses, Heading.of(states) if heading is None else heading)


def clearances(states: np.ndarray, o: np.ndarray, p: VehicleParams, poses: tuple[np.ndarray, np.ndarray, np.ndarray],
                heading: Heading) -> np.ndarray:
    """:func:`vehicle_clearance` from the others ``o`` ``[n, 7]`` and their poses ``[T, n]`` each."""
    n = len(o)
    lead = states.shape[:-1]
    if n == 0:
        return np.full((*lead, 0), np.inf)
    ox, oy, oh = poses
    hl, hw = p.length / 2, p.width / 2
    ohl, ohw = o[:, 5] / 2, o[:, 6] / 2
    T = states.shape[-2]
    out = np.empty((*lead, n))
    _separating_gaps(rollouts(states), rows(heading.cos, lead), rows(heading.sin, lead),
                     *(rows(q, (T, n)) for q in (ox, oy, np.cos(oh), np.sin(oh))),
                     rows(ohl, (n,))[0], rows(ohw, (n,))[0], float(hl), float(hw), out.reshape(-1, T, n))
    return out


@njit(cache=True)
def _support_gaps(st, ec, es, ax, ay, nx, ny, hl, hw, out):  # pragma: no cover
    """:func:`boundary_clearance` in a convex boundary, compiled: states ``[B, T, 5]``, edges ``[m]``, out ``[B, T]``.

    Per state the smallest over the edges of the centre's distance to the edge line minus the rectangle's
    support along its inward normal; each operation in numpy's order (``tests/test_compiled.py``).
    """
    for b in range(st.shape[0]):
        for t in range(st.shape[1]):
            xb, yb, c_e, s_e = st[b, t, 0], st[b, t, 1], ec[b, t], es[b, t]
            best = np.inf
            for i in range(ax.shape[0]):
                centre = nx[i] * (xb - ax[i]) + ny[i] * (yb - ay[i])
                support = hl * abs(nx[i] * c_e + ny[i] * s_e) + hw * abs(ny[i] * c_e - nx[i] * s_e)
                best = min(best, centre - support)
            out[b, t] = best


@njit(cache=True)
def _separating_gaps(st, ec, es, ox, oy, oc, os_, ohl, ohw, hl, hw, out):  # pragma: no cover
    """:func:`vehicle_clearance`'s gaps, compiled: states ``[B, T, 5]``, others ``[T, n]``, ``out`` ``[B, T, n]``.

    Each operation in numpy's order, so the gaps are numpy's (``tests/test_compiled.py``).
    """
    for b in range(st.shape[0]):
        for t in range(st.shape[1]):
            xb, yb, c_e, s_e = st[b, t, 0], st[b, t, 1], ec[b, t], es[b, t]
            for j in range(ox.shape[1]):
                dx, dy = ox[t, j] - xb, oy[t, j] - yb  # other centre minus ego centre
                c_o, s_o = oc[t, j], os_[t, j]
                c = abs(c_e * c_o + s_e * s_o)  # |cos| and |sin| of the relative heading
                s = abs(s_e * c_o - c_e * s_o)
                g1 = abs(c_e * dx + s_e * dy) - hl - ohl[j] * c - ohw[j] * s  # on the ego's axes
                g2 = abs(c_e * dy - s_e * dx) - hw - ohl[j] * s - ohw[j] * c
                g3 = abs(c_o * dx + s_o * dy) - ohl[j] - hl * c - hw * s  # on the other's axes
                g4 = abs(c_o * dy - s_o * dx) - ohw[j] - hl * s - hw * c
                out[b, t, j] = max(max(g1, g2), max(g3, g4))


def within_reach(
    states: np.ndarray, scene: Scene, poses: tuple[np.ndarray, np.ndarray, np.ndarray], reach: float
) -> np.ndarray:
    """Indices of the others whose separation from some rollout state may be below ``reach`` [m].

    A lower bound of the separating-axis gap of :func:`vehicle_clearance`: with ``D`` the centre distance,
    one of the ego's axes carries at least ``D/√2`` of it, and each rectangle reaches at most its half
    diagonal (the ego's: its larger half extent) along any axis. ``D`` is bounded below by the distance
    from the other's centre to the box around all rollouts' centres at that step. The others left out
    have a gap ≥ ``reach`` at every step, so they add nothing to a penalty that is zero beyond it.
    """
    ox, oy, _ = poses
    p = scene.params
    o = scene.others
    bound = np.empty(len(o))
    _reach_bounds(rollouts(states), rows(ox, ox.shape), rows(oy, oy.shape), rows(o[:, 5], (len(o),))[0],
                  rows(o[:, 6], (len(o),))[0], max(p.length, p.width) / 2, bound)
    return np.flatnonzero(bound < reach)


@njit(cache=True)
def _reach_bounds(st, ox, oy, ol, ow, half_ext, out):  # pragma: no cover
    """:func:`within_reach`'s lower bounds ``[n]``, compiled: states ``[B, T, 5]``, others ``[T, n]``.

    Per step the box around all rollouts' centres, the others' distances to it, their smallest over the
    steps; in the numpy version's operations (``tests/test_compiled.py``).
    """
    n = ox.shape[1]
    for j in range(n):
        out[j] = np.inf
    for t in range(st.shape[1]):
        lox = hix = st[0, t, 0]
        loy = hiy = st[0, t, 1]
        for b in range(1, st.shape[0]):
            lox, hix = min(lox, st[b, t, 0]), max(hix, st[b, t, 0])
            loy, hiy = min(loy, st[b, t, 1]), max(hiy, st[b, t, 1])
        for j in range(n):
            ddx = max(max(lox - ox[t, j], ox[t, j] - hix), 0.0)
            ddy = max(max(loy - oy[t, j], oy[t, j] - hiy), 0.0)
            out[j] = min(out[j], np.hypot(ddx, ddy))
    for j in range(n):
        out[j] = out[j] / math.sqrt(2) - half_ext - np.hypot(ol[j], ow[j]) / 2


def boundary_clearance(states: np.ndarray, scene: Scene, heading: Heading | None = None) -> np.ndarray:
    """Signed distance [m] of the ego's rectangle to the boundary: ``[..., T]`` (< 0: partly outside).

    Convex boundary: the smallest distance of the rectangle's support to each edge line (exact).
    Otherwise the distance of the two shapes: the smallest of the corners' distances to the nearest edge,
    signed by an inside test, the boundary vertices' signed distances to the rectangle (negative inside
    it) and the separating-axis gap of an edge crossing the rectangle with both ends outside it, so a
    vertex or an edge poking into the rectangle's side counts as a contact. A segment (``scene.walls``):
    the same against its two side walls, the entry and the exit open.
    """
    lead = states.shape[:-1]
    if len(scene.edges_a) == 0:
        return np.full(lead, np.inf)
    p = scene.params
    hl, hw = float(p.length / 2), float(p.width / 2)
    heading = Heading.of(states) if heading is None else heading
    out = np.empty(lead)
    st, ec, es = rollouts(states), rows(heading.cos, lead), rows(heading.sin, lead)
    if scene.walls is not None:
        # a segment: the footprint's distance to the side walls (corners, the walls' vertices and edges);
        # the entry and exit are open
        _wall_gaps(st, ec, es, *(np.ascontiguousarray(w, dtype=float) for w in scene.walls), hl, hw,
                   out.reshape(-1, lead[-1]))
        return out
    a, b = scene.edges_a, scene.edges_b
    e = b - a
    elen = np.hypot(e[:, 0], e[:, 1])
    m = (len(a),)
    if scene.convex:
        nx, ny = -e[:, 1] / elen, e[:, 0] / elen  # inward normal of a counter-clockwise polygon
        _support_gaps(st, ec, es, *(rows(q, m)[0] for q in (a[:, 0], a[:, 1], nx, ny)), hl, hw,
                      out.reshape(-1, lead[-1]))
        return out
    _polygon_gaps(st, ec, es, *(rows(q, m)[0] for q in (a[:, 0], a[:, 1], b[:, 1], e[:, 0], e[:, 1], elen)),
                  hl, hw, out.reshape(-1, lead[-1]))
    return out


@njit(cache=True)
def _corner(xb, yb, c_e, s_e, k, hl, hw):  # pragma: no cover
    """Corner ``k`` of the rectangle at ``(xb, yb)`` heading ``(c_e, s_e)`` (:data:`_RECT_POINTS` order)."""
    ax = (1.0 if k < 2 else -1.0) * hl
    ay = (-1.0 if k == 0 or k == 3 else 1.0) * hw
    return xb + c_e * ax - s_e * ay, yb + s_e * ax + c_e * ay


@njit(cache=True, inline="always")
def _vertex_gap(vx, vy, xb, yb, c_e, s_e, hl, hw):  # pragma: no cover
    """Signed distance of point ``(vx, vy)`` to the rectangle at ``(xb, yb)`` heading ``(c_e, s_e)`` (< 0 inside)."""
    dx, dy = vx - xb, vy - yb
    du = abs(c_e * dx + s_e * dy) - hl
    dw = abs(c_e * dy - s_e * dx) - hw
    if du <= 0.0 and dw <= 0.0:
        return max(du, dw)
    return np.hypot(max(du, 0.0), max(dw, 0.0))


@njit(cache=True, inline="always")
def _edge_overlap(x0, y0, ex, ey, elen, xb, yb, c_e, s_e, hl, hw):  # pragma: no cover
    """Separating-axis gap of an edge crossing the rectangle with both ends outside it (< 0), else ``inf``.

    The edge is ``(x0, y0) + s (ex, ey)``, ``s`` in [0, 1]; the gap is the smallest push that separates the
    two. Where an end is inside, that vertex's depth (:func:`_vertex_gap`) is the contact's.
    """
    u0, w0 = c_e * (x0 - xb) + s_e * (y0 - yb), c_e * (y0 - yb) - s_e * (x0 - xb)
    u1, w1 = u0 + (c_e * ex + s_e * ey), w0 + (c_e * ey - s_e * ex)
    if not ((abs(u0) > hl or abs(w0) > hw) and (abs(u1) > hl or abs(w1) > hw)):
        return np.inf
    gu = max(min(u0, u1) - hl, -hl - max(u0, u1))
    gw = max(min(w0, w1) - hw, -hw - max(w0, w1))
    if not (gu < 0.0 and gw < 0.0):
        return np.inf
    g = max(gu, gw)
    if elen > 0.0:  # on the edge's normal: the corner's distance from the edge's line minus the support
        c = abs(ex * (y0 - yb) - ey * (x0 - xb))
        gn = (c - hl * abs(ex * s_e - ey * c_e) - hw * abs(ex * c_e + ey * s_e)) / elen
        g = max(g, gn)
    return g if g < 0.0 else np.inf


@njit(cache=True, inline="always")
def _apart(x_lo, x_hi, y_lo, y_hi, xb, yb, bx, by):  # pragma: no cover
    """Whether an edge's box misses the rectangle's box ``(xb ± bx, yb ± by)`` by more than rounding.

    Then the edge (its box ``[x_lo, x_hi] × [y_lo, y_hi]``) cannot cross the rectangle.
    """
    return x_lo > xb + bx + 1e-6 or x_hi < xb - bx - 1e-6 or y_lo > yb + by + 1e-6 or y_hi < yb - by - 1e-6


@njit(cache=True, inline="always")
def _near_box(vx, vy, xb, yb, bx, by, best):  # pragma: no cover
    """Whether ``(vx, vy)`` may be nearer the rectangle than ``best`` (a NaN point is kept).

    It is when within the rectangle's box ``(xb ± bx, yb ± by)`` grown by ``max(best, 0)`` and a margin far
    above rounding; a point outside it is farther than ``best``, and outside the rectangle.
    """
    r = max(best, 0.0) * (1.0 + 1e-6) + 1e-6
    return not (abs(vx - xb) > bx + r or abs(vy - yb) > by + r)


@njit(cache=True, inline="always")
def _wall_key(px, py, tab, guess):  # pragma: no cover
    """A corner's squared distance to a wall, negative outside, and its nearest edge.

    :func:`~controllers.preference.geometry.nearest_d2`; where the nearest point is a vertex between two
    edges, the point is inside when on the left of either edge at a right turn (a bump of the wall into the
    road) and of both at a left turn.
    """
    qx, qy, d2, side, j = nearest_d2(px, py, tab, guess)
    _, t = _edge_d2(px, py, tab, j)
    i1 = j if t == 1.0 and j + 1 < tab.shape[0] else (j - 1 if t == 0.0 and j > 0 else -1)
    if i1 >= 0:
        a0, a1, b0, b1 = tab[i1, 2], tab[i1, 3], tab[i1 + 1, 2], tab[i1 + 1, 3]
        s1 = a0 * (py - qy) - a1 * (px - qx)
        s2 = b0 * (py - qy) - b1 * (px - qx)
        inside = (s1 >= 0 or s2 >= 0) if a0 * b1 - a1 * b0 < 0 else (s1 >= 0 and s2 >= 0)
    else:
        inside = side >= 0
    return (d2 if inside else -d2), j


@njit(cache=True)
def _wall_gaps(st, ec, es, la, lb, ra, rb, hl, hw, out):  # pragma: no cover
    """:func:`boundary_clearance` in a segment, compiled: states ``[B, T, 5]``, ``out`` ``[B, T]``.

    Per state the smallest of the four corners' signed distances to the nearer wall (:func:`_wall_key`),
    the walls' vertices' signed distances to the rectangle (those near it) and the gaps of wall edges
    crossing it (:func:`_edge_overlap`, those whose box meets its box); numpy's operations
    (``tests/test_compiled.py``).
    """
    lt, rt = chain_table(la, lb), chain_table(ra, rb)
    jl, jr = np.zeros(4, np.int64), np.zeros(4, np.int64)  # each corner's nearest edges at the last step
    nl, nr = la.shape[0], ra.shape[0]
    for b in range(st.shape[0]):
        for t in range(st.shape[1]):
            xb, yb, c_e, s_e = st[b, t, 0], st[b, t, 1], ec[b, t], es[b, t]
            # the smallest of the eight signed distances ±sqrt(d2): sqrt is monotone, so the one of the
            # smallest key (d2 on the inside, -d2 outside) and a single sqrt give numpy's minimum
            key, nan = np.inf, False
            for k in range(4):
                px, py = _corner(xb, yb, c_e, s_e, k, hl, hw)
                kl, jl[k] = _wall_key(px, py, lt, jl[k])
                kr, jr[k] = _wall_key(px, py, rt, jr[k])
                nan = nan or kl != kl or kr != kr
                key = min(key, min(kl, kr))
            d = math.sqrt(abs(key))
            best = np.nan if nan else (d if key >= 0 else -d)
            if not nan:
                bx, by = hl * abs(c_e) + hw * abs(s_e), hl * abs(s_e) + hw * abs(c_e)
                for i in range(nl + 1 + nr + 1):
                    if i < nl:
                        vx, vy = la[i, 0], la[i, 1]
                    elif i == nl:
                        vx, vy = lb[nl - 1, 0], lb[nl - 1, 1]
                    elif i < nl + 1 + nr:
                        vx, vy = ra[i - nl - 1, 0], ra[i - nl - 1, 1]
                    else:
                        vx, vy = rb[nr - 1, 0], rb[nr - 1, 1]
                    if _near_box(vx, vy, xb, yb, bx, by, best):
                        g = _vertex_gap(vx, vy, xb, yb, c_e, s_e, hl, hw)
                        best = g if g < best or math.isnan(g) else best
                for tab in (lt, rt):
                    for i in range(tab.shape[0]):
                        if _apart(tab[i, 5], tab[i, 6], tab[i, 7], tab[i, 8], xb, yb, bx, by):
                            continue
                        e0, e1 = tab[i, 2], tab[i, 3]
                        g = _edge_overlap(tab[i, 0], tab[i, 1], e0, e1, np.hypot(e0, e1), xb, yb, c_e, s_e, hl, hw)
                        best = g if g < best else best
            out[b, t] = best


@njit(cache=True, error_model="numpy")
def _polygon_gaps(st, ec, es, ax, ay, by, ex, ey, elen, hl, hw, out):  # pragma: no cover
    """:func:`boundary_clearance` in a non-convex polygon, compiled: states ``[B, T, 5]``, ``out`` ``[B, T]``.

    Per corner the distance to the nearest edge, signed by a crossing-number inside test; the smallest
    over the corners, the vertices' signed distances to the rectangle (those near it) and the gaps of
    edges crossing it (:func:`_edge_overlap`). Each operation in numpy's order, a zero-length edge's
    0 / 0 its NaN (``tests/test_compiled.py``).
    """
    m = ax.shape[0]
    for b in range(st.shape[0]):
        for t in range(st.shape[1]):
            xb, yb, c_e, s_e = st[b, t, 0], st[b, t, 1], ec[b, t], es[b, t]
            best = np.inf
            for k in range(4):
                px, py = _corner(xb, yb, c_e, s_e, k, hl, hw)
                dist = np.inf
                crossings = 0
                for i in range(m):
                    q = ((px - ax[i]) * ex[i] + (py - ay[i]) * ey[i]) / elen[i] ** 2
                    if not math.isnan(q):
                        q = q if q > 0.0 else 0.0
                        q = q if q < 1.0 else 1.0
                    d = np.hypot(px - ax[i] - q * ex[i], py - ay[i] - q * ey[i])
                    dist = d if i == 0 or d < dist or math.isnan(d) else dist
                    if (ay[i] > py) != (by[i] > py):
                        xcross = ax[i] + (py - ay[i]) * ex[i] / (1e-12 if ey[i] == 0 else ey[i])
                        if px < xcross:
                            crossings += 1
                d = dist if crossings % 2 == 1 else -dist
                best = d if k == 0 or d < best or math.isnan(d) else best
            if not math.isnan(best):
                bx, bb = hl * abs(c_e) + hw * abs(s_e), hl * abs(s_e) + hw * abs(c_e)
                for i in range(m):
                    if _near_box(ax[i], ay[i], xb, yb, bx, bb, best):
                        g = _vertex_gap(ax[i], ay[i], xb, yb, c_e, s_e, hl, hw)
                        best = g if g < best or math.isnan(g) else best
                    x1, y1 = ax[i] + ex[i], ay[i] + ey[i]
                    if not _apart(min(ax[i], x1), max(ax[i], x1), min(ay[i], y1), max(ay[i], y1), xb, yb, bx, bb):
                        g = _edge_overlap(ax[i], ay[i], ex[i], ey[i], elen[i], xb, yb, c_e, s_e, hl, hw)
                        best = g if g < best else best
            out[b, t] = best
