"""Gap acceptance on a road: wait before the path of a crossing vehicle until its gap is long enough.

The AV's path is a curve from its centre along its heading to the goal (a segment's exit) along the
goal's heading (:func:`path_of`), continued along the goal's heading by its stopping distance plus the
farthest its centre keeps from a band it stops short of (:func:`reach`): a segment's exit lies before the
conflicts it leads into, and a conflict the AV could not stop short of after the exit is one to wait for
before it. Each other vehicle moves along a
:class:`Track`: along its velocity (a ray: at constant velocity, or holding its deceleration while it
brakes harder than :data:`SLOWING_DECEL`) and, for an AV that sends its intended path, along that path
too. It crosses where its track meets a
piece of the AV's path at an angle between :data:`CROSSING`'s bounds (the angle to the path's piece, not
to the AV's heading: an oncoming car crosses the path of a left turn). There both occupy the conflict
during an interval: the other's along its track, the AV's as if it sped up at full throttle from its
speed now (the soonest it could be there and gone); a ray's starts no later than if its vehicle did the
same (:func:`soonest`), unless it brakes. Each interval runs from where the footprint enters the
other's swept band to where it leaves it (:func:`clear_of`): the AV's half width plus :data:`MARGIN` for
the other, the other's half width plus :data:`MARGIN` plus the track's spread by the time it gets there
for the AV. When the two intervals, each widened by :data:`SAFETY_GAP`, overlap, the other gets there
within :data:`LOOK_AHEAD` and the AV can still stop before the conflict, it yields: it brakes once
stopping short of the nearest such conflict takes :data:`COMFORT_DECEL` after one more step at full
throttle (:func:`brake_for`), at the deceleration that stops it there; until then the plan drives on, at
speed (the gap may open before the AV gets there). Once it has braked for a conflict and still gives way,
the plan rolls on at no more than :data:`CREEP_SPEED` (:func:`creep_for`): the stop moves on as the other's
band narrows, and at full throttle each step the AV would spurt toward it and brake again.

Between AVs the smaller id (string order) goes first: an AV waits for a smaller id's tracks as for a
human's, and for a larger id's only once that one can no longer stop before the conflict. Both AVs know
both ids, so they agree without talking; the one that waits stops short of the conflict, out of the
other's way.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from controllers.preference.scene import plan_track
from cosim.core.bus import Observation
from cosim.core.dynamics import VehicleParams

CROSSING = (math.radians(30.0), math.radians(150.0))
"""A track crosses a piece of the AV's path when their directions differ by more than the first, less than
the second [rad]: not following, not oncoming."""
MOVING = 0.5
"""Slower than this [m/s] a vehicle without a plan is stopped (giving way): it does not cross."""
SAFETY_GAP = 1.0
"""Time [s] the AV keeps between the other leaving the conflict and itself entering it (and back)."""
MARGIN = 0.5
"""Clearance [m] added on each side of both footprints in the conflict."""
LOOK_AHEAD = 8.0
"""Crossing vehicles reaching the conflict later than this [s] are not considered."""
SLOWING_DECEL = 0.5
"""Deceleration [m/s²] above which a vehicle brakes: a car that only lifts off the throttle slows by engine
drag, rolling resistance (0.012 g ≈ 0.12 m/s²) and air drag (≈ 0.1 m/s² at 14 m/s), together about this;
a larger loss of speed over :data:`SLOWING_WINDOW` is braking (to give way, to stop or to turn)."""
SLOWING_WINDOW = 0.5
"""Time [s] over which a vehicle's loss of speed is measured (:class:`Slowing`): a driver's speed wavers by
about a tenth of a metre per second from one moment to the next (SUMO's dawdling: a car's acceleration
times its imperfection, 2.6 · 0.5 m/s², over a 0.1 s step), which over this window reads as about half
of :data:`SLOWING_DECEL` at most, while a braking car's loss of speed is sustained."""
COMFORT_DECEL = 3.4
"""Deceleration [m/s²] the AV brakes at to stop short of a conflict it yields to, when it brakes in time:
the rate most drivers brake at for a hazard seen ahead (AASHTO's stopping sight distance, 3.4 m/s²)."""
CREEP_SPEED = math.sqrt(2.0 * COMFORT_DECEL * MARGIN)
"""Speed [m/s] the AV rolls on at most while it gives way and need not brake yet (:func:`creep_for`): from it
:data:`COMFORT_DECEL` stops it within :data:`MARGIN`, the clearance it keeps to the other's band (1.8 m/s)."""
PATH_PIECES = 6
"""Pieces of the AV's curve to its goal (:func:`path_of`): a quarter circle's lie within 1 % of its radius
of the arc."""


@dataclass(frozen=True)
class Track:
    """Where another vehicle's centre is predicted to be: ``xy`` ``[m, 2]`` [m] at ``t`` ``[m]`` [s] from now.

    ``t[0]`` is 0 (the vehicle now); before it the first piece runs on backwards (the vehicle's tail may
    still be in a conflict its centre has passed). Past the last point a ray runs on at its last speed, a
    plan holds its last point (:meth:`Scene.other_poses`).
    """

    t: np.ndarray
    """Times [s] from now, increasing, the first 0."""
    xy: np.ndarray
    """Centre positions [m] at ``t``."""
    length: float
    """The vehicle's length [m]."""
    width: float
    """The vehicle's width [m]."""
    held: bool = False
    """A plan: the vehicle stays at its last point."""
    first: bool = True
    """Whether the AV waits for it as for any vehicle; ``False`` for an AV with a larger id, which waits for
    this AV, so the AV waits for it only once it can no longer stop before the conflict."""
    decel: float = 0.0
    """A ray's vehicle brakes at this deceleration [m/s²] (0: it does not brake, :data:`SLOWING_DECEL`): it
    keeps braking along its ray, stops after ``v² / (2 decel)``, and is not expected to speed up
    (:func:`soonest`)."""
    cum: np.ndarray = field(init=False, repr=False, compare=False)
    """Cumulative lengths [m] along ``xy``, the first 0."""
    pieces: list[tuple[int, float, float, float, float, float]] = field(init=False, repr=False, compare=False)
    """The track's non-empty pieces (:func:`_pieces`)."""
    speed: float = field(init=False, repr=False, compare=False)
    """Speed [m/s] along the first piece: the vehicle's speed now."""

    def __post_init__(self) -> None:
        """Measure the pieces once: their lengths, cumulative lengths and the speed along the first."""
        d = np.diff(self.xy, axis=0)
        n = np.hypot(d[:, 0], d[:, 1])
        cum = np.concatenate([[0.0], np.cumsum(n)])
        object.__setattr__(self, "cum", cum)
        object.__setattr__(self, "pieces", _pieces(self.xy, d, n))
        object.__setattr__(self, "speed", float(cum[1] / self.t[1]) if len(cum) > 1 and self.t[1] > 0 else 0.0)

    @classmethod
    def ray(cls, x: float, y: float, vx: float, vy: float, length: float, width: float,
            first: bool = True, decel: float = 0.0) -> Track:
        """Along the velocity from ``(x, y)``: at constant velocity for :data:`LOOK_AHEAD` seconds, or braking."""
        return cls(np.array([0.0, LOOK_AHEAD]), np.array([[x, y], [x + vx * LOOK_AHEAD, y + vy * LOOK_AHEAD]]),
                   length, width, False, first, decel)

    def time_at(self, s: float) -> float:
        """Time [s] at which the centre is ``s`` [m] along the track.

        A braking ray's vehicle never gets past where it stops (``inf``); behind its first point it runs
        on backwards at its speed now (its tail).
        """
        t, cum, v = self.t, self.cum, self.speed
        if self.decel > 0.0 and s > 0.0:
            disc = v * v - 2.0 * self.decel * s
            return (v - math.sqrt(disc)) / self.decel if disc >= 0.0 else math.inf
        if s <= 0.0:
            return s / v if v > 1e-9 else -math.inf
        if s >= cum[-1]:
            if self.held:
                return math.inf
            v = (cum[-1] - cum[-2]) / (t[-1] - t[-2])
            return t[-1] + (s - cum[-1]) / v if v > 1e-9 else math.inf
        i = int(np.searchsorted(cum, s, side="left"))
        return float(t[i - 1] + (t[i] - t[i - 1]) * (s - cum[i - 1]) / (cum[i] - cum[i - 1]))


def _time_to(s: float, v: float, a: float, v_max: float) -> float:
    """Time [s] to cover ``s`` [m] from speed ``v`` speeding up at ``a`` [m/s²] to at most ``v_max``."""
    if s <= 0:
        return 0.0
    v = min(max(v, 0.0), v_max)
    t_full = (v_max - v) / a
    s_full = v * t_full + 0.5 * a * t_full**2
    if s >= s_full:
        return t_full + (s - s_full) / v_max
    return (-v + math.sqrt(v * v + 2 * a * s)) / a


def soonest(s: float, v: float, p: VehicleParams) -> float:
    """The soonest time [s] a vehicle at speed ``v`` [m/s] covers ``s`` [m] ahead (``-inf`` behind it).

    Speeding up at the AV's own ``max_accel`` up to its ``max_speed`` (or ``v`` if faster): the observation
    carries no other vehicle's bounds, and a car's are near the AV's.
    """
    if s < 0:
        return -math.inf
    return _time_to(s, v, p.max_accel, max(p.max_speed, v))


_COS_CROSSING = (math.cos(CROSSING[1]), math.cos(CROSSING[0]))
"""The cosines of :data:`CROSSING`'s bounds: a crossing's cosine lies strictly between them."""


def _pieces(pts: list[tuple[float, float]] | np.ndarray, d: np.ndarray | None = None,
            n: np.ndarray | None = None) -> list[tuple[int, float, float, float, float, float]]:
    """The non-empty pieces of a polyline: ``(index, x, y, dx, dy, length)`` [m].

    ``d`` ``[m-1, 2]`` and ``n`` ``[m-1]`` the pieces' vectors and lengths when already measured.
    """
    out = []
    for k in range(len(pts) - 1):
        (ax, ay), (bx, by) = pts[k], pts[k + 1]
        if d is None or n is None:
            dx, dy = float(bx) - float(ax), float(by) - float(ay)
            length = math.hypot(dx, dy)
        else:
            dx, dy, length = float(d[k, 0]), float(d[k, 1]), float(n[k])
        if length >= 1e-9:
            out.append((k, float(ax), float(ay), dx, dy, length))
    return out


def _crossing(path: list[tuple[int, float, float, float, float, float]],
              tr: Track) -> tuple[float, float, float] | None:
    """The first crossing of ``tr`` with the AV's ``path`` (its :func:`_pieces`): ``(s_av, s_other, sin)``.

    ``s_av`` [m] along the path, ``s_other`` [m] along the track (negative: behind its first point), ``sin``
    of the crossing angle; None without one. The earliest along the track on the path's first piece it
    crosses.
    """
    last = len(tr.t) - 2
    track, cum = tr.pieces, tr.cum
    s0 = 0.0
    for _, ax, ay, ex, ey, seg in path:
        for k, px, py, dx, dy, piece in track:
            ux, uy = dx / piece, dy / piece
            cos_c = (ux * ex + uy * ey) / seg
            den = ux * ey - uy * ex
            if not _COS_CROSSING[0] < cos_c < _COS_CROSSING[1] or abs(den) < 1e-9:
                continue
            # p + r u = a + q e  (r along the track's piece [m], q in [0, 1] along the AV's piece)
            wx, wy = ax - px, ay - py
            r = (wx * ey - wy * ex) / den
            q = (wx * uy - wy * ux) / den
            if 0.0 <= q <= 1.0 and (r <= piece or k == last and not tr.held) and (r >= 0 or k == 0):
                return s0 + q * seg, float(cum[k]) + r, abs(den) / seg  # sin ≥ sin 30°: CROSSING
        s0 += seg
    return None


def clear_of(sin_c: float, half_band: float, length: float, width: float) -> float:
    """How far [m] before a band's centre line a rectangle's centre keeps the whole rectangle out of the band.

    The band (``half_band`` [m] either side of a line) crosses the rectangle's axis at an angle of sine
    ``sin_c``; its nearest corner is ``(length/2) sin + (width/2) |cos|`` nearer the line than its centre.
    """
    cos_c = math.sqrt(max(0.0, 1.0 - sin_c * sin_c))
    return length / 2 + (half_band + width / 2 * cos_c) / sin_c


def path_of(x: float, y: float, h: float, goal: np.ndarray, ext: float) -> list[tuple[float, float]]:
    """The AV's path from ``(x, y)`` heading ``h`` [rad] to ``goal`` ``(x, y, h)``, then ``ext`` [m] on.

    A cubic Bézier curve leaving along ``h`` and arriving along the goal's heading, in
    :data:`PATH_PIECES` pieces: a vehicle turns through a junction and cannot cut its corner, so the chord
    of a left turn crosses where the oncoming left turners wait while the AV's wheels pass metres beside
    them. Its handles make a circular arc where the two headings allow one (``4/3 tan(θ/4)`` of the arc's
    radius for a turn of ``θ``); with the goal behind the AV's heading the chord.
    """
    gx, gy, gh = (float(g) for g in goal[:3])
    dx, dy = gx - x, gy - y
    d = math.hypot(dx, dy)
    tail = (gx + ext * math.cos(gh), gy + ext * math.sin(gh))
    if d < 1e-6 or dx * math.cos(h) + dy * math.sin(h) <= 0.0:
        return [(x, y), (gx, gy), tail]
    turn = abs(math.remainder(gh - h, 2 * math.pi))
    half = math.sin(turn / 2)
    k = d / 3 if half < 1e-6 else 4 / 3 * math.tan(turn / 4) * d / (2 * half)
    c = np.array([[x, y], [x + k * math.cos(h), y + k * math.sin(h)],
                  [gx - k * math.cos(gh), gy - k * math.sin(gh)], [gx, gy]])
    u = np.linspace(0.0, 1.0, PATH_PIECES + 1)[:, None]
    pts = (1 - u) ** 3 * c[0] + 3 * (1 - u) ** 2 * u * c[1] + 3 * (1 - u) * u**2 * c[2] + u**3 * c[3]
    return [*map(tuple, pts.tolist()), tail]


def reach(tracks: list[Track], p: VehicleParams, spread: float) -> float:
    """The farthest [m] the AV's centre keeps before a crossing track's line to stay out of its band.

    The widest track's band, spread over :data:`LOOK_AHEAD`, crossed at :data:`CROSSING`'s shallowest angle
    (:func:`clear_of`): past its stopping distance plus this, no crossing can stop the AV.
    """
    band = max(tr.width for tr in tracks) / 2 + MARGIN + spread * LOOK_AHEAD
    return clear_of(math.sin(CROSSING[0]), band, p.length, p.width)


def must_yield(ego: np.ndarray, goal: np.ndarray, tracks: list[Track], p: VehicleParams,
               spread: float = 0.0, junction_ahead: float = 0.0) -> tuple[int, float, float] | None:
    """The crossing vehicle the AV must wait for: ``(index in tracks, its time to the conflict [s], stop [m])``.

    ``stop`` is how far along its path the AV may go before it stops, short of the nearest conflict it
    waits for.

    ``ego`` ``[5]`` the AV's state, ``goal`` ``[3]`` its exit pose, ``tracks`` the other vehicles' predicted
    tracks (:func:`tracks_of`), ``spread`` [m/s] how fast a track's band widens with the time until the
    other reaches the conflict (``PreferenceConfig.other_growth``), ``junction_ahead`` [m] from the goal to
    the next junction (``Place.junction_ahead``; -1: none). ``None`` when no crossing vehicle needs a wait,
    and wherever the path's tail ends before the next junction: on an edge everyone drives along the road
    (the planner predicts them so), and a ray of a vehicle in a curve, held straight, crosses the AV's way
    where that vehicle never goes.
    """
    if not tracks:
        return None
    x, y = float(ego[0]), float(ego[1])
    v = math.hypot(float(ego[2]), float(ego[3]))
    brake = v * v / (2 * p.max_accel)
    ext = brake + reach(tracks, p, spread)
    if junction_ahead < 0.0 or junction_ahead > ext:
        return None
    path = _pieces(path_of(x, y, float(ego[4]), goal, ext))
    best = None
    for j, tr in enumerate(tracks):
        c = _crossing(path, tr)
        if c is None:
            continue
        s_av, s_o, sin_c = c  # a shallow crossing takes longer to clear
        clr_o = clear_of(sin_c, p.width / 2 + MARGIN, tr.length, tr.width)
        o_in, o_out = tr.time_at(s_o - clr_o), tr.time_at(s_o + clr_o)
        if not tr.held and tr.decel <= 0.0:  # a ray: the vehicle may speed up (one that starts is early on it)
            o_in = min(o_in, soonest(s_o - clr_o, tr.speed, p))
        if o_out < 0 or o_in > LOOK_AHEAD:
            continue
        # the AV's centre this far before the conflict keeps its footprint out of the other's swept band,
        # which widens as its track's direction is uncertain over the time until it gets there
        clr_av = clear_of(sin_c, tr.width / 2 + MARGIN + spread * max(o_in, 0.0), p.length, p.width)
        if s_av - clr_av < brake:  # cannot stop before it any more: committed
            continue
        if not tr.first:  # it waits for this AV unless it can no longer stop before the conflict
            if s_o - clr_o >= tr.speed * tr.speed / (2 * p.max_accel):
                continue
        av_in = _time_to(s_av - clr_av, v, p.max_accel, p.max_speed)
        av_out = _time_to(s_av + clr_av, v, p.max_accel, p.max_speed)
        if av_in < o_out + SAFETY_GAP and o_in < av_out + SAFETY_GAP:
            t = float(max(o_in, 0.0))
            stop = s_av - clr_av if best is None else min(best[2], s_av - clr_av)
            best = (j, t, stop) if best is None or t < best[1] else (best[0], best[1], stop)
    return best


def brake_for(stop: float, v: float, p: VehicleParams, dt: float) -> float | None:
    """The throttle [m/s²] that stops the AV at speed ``v`` [m/s] within ``stop`` [m], or None: not yet.

    None while, after one more step of ``dt`` [s] at full throttle, :data:`COMFORT_DECEL` (or the AV's
    ``max_accel``, if lower) still stops it in time; else the deceleration that stops it at ``stop``, at most
    ``max_accel`` and no more than it takes to stop within the step.
    """
    comfort = min(COMFORT_DECEL, p.max_accel)
    v1 = min(v + p.max_accel * dt, max(p.max_speed, v))
    if stop - (v + v1) / 2 * dt > v1 * v1 / (2 * comfort):
        return None
    room = stop - v * dt / 2  # braking evenly over whole steps covers half a step's travel more
    need = v * v / (2 * room) if room > 1e-6 else math.inf
    return -min(need, p.max_accel, v / dt if dt > 0 else math.inf)


def creep_for(v: float, p: VehicleParams, dt: float) -> float:
    """The most throttle [m/s²] while giving way at speed ``v`` [m/s].

    Toward :data:`CREEP_SPEED` within one step of ``dt`` [s], at most ``max_accel``, slowing at no more than
    :data:`COMFORT_DECEL`.
    """
    comfort = min(COMFORT_DECEL, p.max_accel)
    return max(min((CREEP_SPEED - v) / dt, p.max_accel), -comfort)


class Slowing:
    """Each vehicle's loss of speed per second over the last :data:`SLOWING_WINDOW` of observations."""

    def __init__(self) -> None:
        """No speeds seen yet."""
        self._past: deque[tuple[float, dict[str, float]]] = deque()

    def update(self, obs: Observation) -> dict[str, float]:
        """Note ``obs``'s speeds; the deceleration [m/s²] by id since the oldest observation in the window.

        A vehicle not seen that long ago (or the first observation) has none.
        """
        now = {o.id: math.hypot(o.vx, o.vy) for o in obs.others}
        self._past.append((obs.t, now))
        while len(self._past) > 1 and obs.t - self._past[1][0] >= SLOWING_WINDOW - 1e-9:
            self._past.popleft()
        t0, old = self._past[0]
        span = obs.t - t0
        if span <= 1e-9:
            return {}
        return {k: (old[k] - v) / span for k, v in now.items() if k in old}


def tracks_of(obs: Observation, decel: dict[str, float] | None = None) -> list[Track]:
    """The tracks of every vehicle in ``obs`` that may move: a ray each while it moves, an AV's plan as well.

    A ray from a vehicle slower than :data:`MOVING` is left out (it gives way); a plan is kept (the AV
    means to go). AVs with a larger id than ``obs.av`` wait for this one (``Track.first`` false).
    ``decel`` [m/s²] by id (:meth:`Slowing.update`): a vehicle that loses speed faster than
    :data:`SLOWING_DECEL` brakes (``Track.decel``).
    """
    out = []
    for o in obs.others:
        if o.kind == "parked":
            continue
        first = not (o.kind == "av" and o.id > obs.av)
        v = math.hypot(o.vx, o.vy)
        if v >= MOVING:
            d = decel.get(o.id, 0.0) if decel is not None else 0.0
            out.append(Track.ray(o.x, o.y, o.vx, o.vy, o.length, o.width, first, d if d > SLOWING_DECEL else 0.0))
        if o.plan and (pl := plan_track(o, obs.t)) is not None:
            out.append(Track(pl[0], np.ascontiguousarray(pl[1][:, :2]), o.length, o.width, True, first))
    return out
