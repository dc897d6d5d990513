"""The AIF's behaviour toward a spot beyond its planning horizon: approach via the aisle, re-entry, unsticking.

:class:`SpotBehaviour` decides, each decision, where the planner heads and with which preference. Two
independent states:

- the target: ``SPOT`` (plan toward the goal) or ``STAGING`` (toward a staging pose on the spot's axis, out
  in the aisle, or off a narrow aisle a turn-in pose along it). It enters ``STAGING`` when the AV is in the
  spot's row off to the side or in the opposite row (cause ``row``), is askew to its spot in a narrow
  aisle at its first decision (``turn_in``), or has got nowhere near the spot (``near``) or anywhere else (``far``)
  for a while; it leaves it when the pose is reached (on the axis: lined up with the spot,
  :meth:`SpotBehaviour.lined_up`; a turn-in pose: where the full-lock turn from there ends near the axis)
  or after a timeout. From a reached turn-in pose the AV heads along that turn to its end on the axis
  (cause ``turn``), a staging pose as well. A pull-out-and-re-enter is longer than the planning
  horizon: the planner alone does not find it.
- the margin: ``GROWING`` (the preference's growing margin to vehicles that may move) or ``UNSTUCK`` (without
  it, for a while, once the AV has got nowhere for long enough; staggered by id so that one AV moves first):
  two AVs that each pad the other by it can stand facing each other for good.

Every transition is an event (``reentry_start``, ``reentry_end``, ``unstick``) in the run's events.jsonl.
Settings: :class:`~controllers.aif.config.AIFConfig` (``reentry_*``, ``approach_*``, ``unstick_*``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from controllers.aif.config import AIFConfig
from controllers.place import SpotPlace, spot_place
from controllers.preference import PreferenceConfig, in_spot
from cosim.core.bus import Observation
from cosim.core.dynamics import slip_angle, speed_one, turning_radius
from cosim.core.frames import enu_to_lot

SPOT, STAGING = "spot", "staging"
"""The target states: the goal itself, or a staging pose."""
GROWING, UNSTUCK = "growing", "unstuck"
"""The margin states: the preference's growing margin, or none."""


@dataclass(frozen=True)
class Distances:
    """The behaviour's distances [m] for one spot and AV: the config's, or derived from the place (None there)."""

    approach_row: float
    """Less than this in front of the spot's centre: in its row (half the spot's depth)."""
    approach_lateral: float
    """Farther than this off the spot's axis: off to the side (one and a half spot widths)."""
    approach_aisle: float
    """The aisle's width: farther than ``approach_row`` + this in front: in the opposite row."""
    reentry_radius: float
    """Getting nowhere within this of the spot's centre is ``near`` (the spot's width)."""
    reentry_distance: float
    """The staging pose's distance from the spot's centre toward the aisle."""
    turn_radius: float = 0.0
    """The AV's centre's turning circle at full lock (:func:`cosim.core.dynamics.turning_radius`)."""
    turn_in: float = 0.0
    """Nose-in: the turn-in pose's distance from the spot's mouth into the aisle (:meth:`SpotBehaviour.turn_in`)."""
    turn_slip: float = 0.0
    """The centre's slip angle β at full lock [rad] (:func:`cosim.core.dynamics.slip_angle`), velocity to heading."""
    back_in: float = 0.0
    """Back-in: the turn-in pose's distance from the mouth, the front's swing ``pref.margin`` short of the
    aisle's far side; 0 where the reverse turn would not end with the tail out of the mouth [m]."""

    @classmethod
    def of(cls, cfg: AIFConfig, place: SpotPlace, length: float, width: float = 0.0,
           radius: float = 0.0, slip: float = 0.0) -> Distances:
        """Each ``None`` of ``cfg`` derived from ``place`` and the AV's ``length``, ``width``, turning ``radius`` [m].

        AIFConfig's docstrings give the derivations. At full lock (slip angle ``slip`` [rad]) the turn's centre
        lies ``R cos β`` aside and ``R sin β`` back of the AV's centre. ``turn_in`` is the far side of the
        aisle (the AV's outer side, or its rear's outer corner's swing ``hypot(length / 2 − R sin β, width / 2 +
        R cos β) − R cos β`` as it turns, ``pref.margin`` from the opposite row), at most a turning radius
        beyond the on-axis staging pose's ``length / 2 + reentry_clearance``. ``back_in`` likewise, reversing:
        the front's outer corner swings ``hypot(length / 2 + R sin β, width / 2 + R cos β) − R cos β`` out.
        """
        half = place.depth / 2
        out = half + length / 2 + cfg.reentry_clearance  # the AV's near end this far out of the mouth
        room = half + place.aisle - length / 2 - cfg.reentry_clearance  # its far end as far from the opposite row
        stage = out if out <= room else half + place.aisle / 2
        sb, cb = radius * math.sin(slip), radius * math.cos(slip)
        # forward at full lock the rear's outer corner swings out beyond the side the AV starts with
        swing = max(width / 2, math.hypot(length / 2 - sb, width / 2 + cb) - cb) if radius > 0 else width / 2
        turn_in = min(place.aisle - swing - cfg.pref.margin, radius + length / 2 + cfg.reentry_clearance)

        turn_in = max(turn_in, 0.0)
        back = min(turn_in, place.aisle - cfg.pref.margin - math.hypot(length / 2 + sb, width / 2 + cb) + cb)
        back = back if radius > 0 and back - (cb - sb) >= length / 2 else 0.0

        def pick(v: float | None, d: float) -> float:
            return d if v is None else v

        return cls(pick(cfg.approach_row, half), pick(cfg.approach_lateral, 1.5 * place.width),
                   pick(cfg.approach_aisle, place.aisle), pick(cfg.reentry_radius, place.width),
                   pick(cfg.reentry_distance, stage), radius, turn_in, slip, back)


class Dwell:
    """How long a vehicle has stayed within ``radius`` of one place ("got nowhere"), from its poses over time."""

    def __init__(self, radius: float) -> None:
        self.radius = radius
        """The distance [m] that counts as moving on."""
        self._since: tuple[float, float, float] | None = None

    def update(self, t: float, state: np.ndarray) -> float:
        """Seconds since the vehicle was last more than ``radius`` from where it has been since then."""
        s = self._since
        if s is None or math.hypot(state[0] - s[1], state[1] - s[2]) > self.radius:
            self.reset(t, state)
        return t - self._since[0]

    def reset(self, t: float | None = None, state: np.ndarray | None = None) -> None:
        """Start again (from ``state`` at ``t``, or at the next :meth:`update`)."""
        self._since = None if t is None else (t, float(state[0]), float(state[1]))


class SpotBehaviour:
    """The target and margin states of one AV (module docstring); spots only, a no-op toward exits."""

    def __init__(self, cfg: AIFConfig) -> None:
        self.cfg = cfg
        """The controller's settings."""
        self.events: list[dict] = []
        """Transitions since the controller last took them."""
        self._near_still = Dwell(cfg.reentry_still)
        self._still = Dwell(cfg.unstick_still)
        self._staging: tuple[np.ndarray, float] | None = None
        self._unstuck_until = -math.inf
        self._pref_unstuck = dataclasses.replace(cfg.pref, other_growth=0.0)
        self._fresh = True
        self._turning_in = False
        self._back = False
        self._arc: tuple[np.ndarray, np.ndarray, float, float] | None = None
        self._d: Distances | None = None

    @property
    def target(self) -> str:
        """``SPOT`` or ``STAGING``."""
        return SPOT if self._staging is None else STAGING

    def margin(self, t: float) -> str:
        """``GROWING`` or ``UNSTUCK`` at time ``t`` [s]."""
        return UNSTUCK if t < self._unstuck_until else GROWING

    def reset(self) -> None:
        """Back to ``SPOT`` and ``GROWING``, nothing dwelt."""
        self._near_still.reset()
        self._staging = None
        self._arc = None
        self._still.reset()
        self._unstuck_until = -math.inf
        self._fresh = True

    def plan_for(self, ego: np.ndarray, goal: np.ndarray, obs: Observation,
                 steer_gain: float = 1.0) -> tuple[np.ndarray, PreferenceConfig]:
        """The pose to plan toward now and the preference to plan with, after this decision's transitions.

        ``steer_gain``: the plant's steering gain as estimated (the VFE monitor's), which sets the turning
        radius the turn-in poses are laid out for (:meth:`subgoal`).

        ``goal`` itself (the same object) while the target is ``SPOT``; a staging pose is planned toward with
        ``reentry_lateral`` for the funnel (it lies out in the aisle, not in a space), a turn-in pose with the
        funnel along the aisle (the AV lines up with the aisle's far side before it reaches the pose), and
        within ``reentry_reached`` of it the start the AV's heading needs (:meth:`turn_start`) with the funnel
        across the aisle (:meth:`across_aisle`).
        """
        pref = self.preference(ego, obs)
        sub = self.subgoal(ego, goal, obs, steer_gain)
        at_pose = self._turning_in and sub is not goal and \
            math.hypot(ego[0] - sub[0], ego[1] - sub[1]) <= self.cfg.reentry_reached[0]
        if at_pose:  # the start the turn from the AV's own heading needs, with the aisle's funnel turned across
            return self.turn_start(ego, sub, goal, self._d, self._back, obs.vehicle.max_accel), \
                self.across_aisle(pref)
        if sub is not goal and not self._turning_in:
            pref = dataclasses.replace(pref, lateral=self.cfg.reentry_lateral)
        return sub, pref

    @staticmethod
    def across_aisle(pref: PreferenceConfig) -> PreferenceConfig:
        """At a turn-in pose: the error along the aisle weighs ``pref.lateral`` times the one across it.

        The turn carries the error along the aisle into the spot one for one, as an offset across its axis,
        which the spot's funnel weighs ``pref.lateral`` times its error along it; ``λ_goal · k`` with
        ``lateral = 1 / k`` is the same funnel turned a quarter turn.
        """
        k = max(pref.lateral, 1.0)
        return dataclasses.replace(pref, goal=pref.goal * k, lateral=1.0 / k)

    @classmethod
    def turn_start(cls, ego: np.ndarray, stage: np.ndarray, goal: np.ndarray, d: Distances, back: bool,
                   max_accel: float) -> np.ndarray:
        """The turn-in pose ``stage`` moved along the aisle to where the AV's own turn ends on the spot's axis.

        The full-lock turn from where the AV stops (braking at ``max_accel`` [m/s²], :meth:`turn_end`) ends
        off the axis by the AV's error along the aisle and, through its heading error, by the turn's shorter
        or longer sweep. The turn moves with its start, so the start the AV's heading needs lies that offset
        back along the aisle from where it stops; across the aisle ``stage``'s (an error there ends along
        the axis, which the straight entry takes up), and ``stage``'s heading.
        """
        end = cls.turn_end(ego, goal, d, back, max_accel)
        _, e = cls._aisle_way(ego, goal)
        v = speed_one(ego)
        s = v * abs(v) / (2 * max(max_accel, 1e-6))
        h = float(ego[4])
        stop = (float(ego[0]) + s * math.cos(h), float(ego[1]) + s * math.sin(h))
        off = float((end[0] - goal[0]) * e[0] + (end[1] - goal[1]) * e[1])
        along = (stop[0] - stage[0]) * e[0] + (stop[1] - stage[1]) * e[1] - off
        return np.array([stage[0] + along * e[0], stage[1] + along * e[1], stage[2]])

    def preference(self, ego: np.ndarray, obs: Observation) -> PreferenceConfig:
        """``cfg.pref``, or without the growing margin while ``UNSTUCK``."""
        c = self.cfg
        if not c.unstick or obs.goal_kind != "spot":
            return c.pref
        t = float(obs.t)
        stuck_for = self._still.update(t, ego)
        if self.margin(t) == UNSTUCK:
            return self._pref_unstuck
        before = sum(1 for o in obs.others if o.kind == "av" and o.id < obs.av)
        if stuck_for >= c.unstick_after + c.unstick_stagger * before - 1e-9:
            self._still.reset(t, ego)
            self._unstuck_until = t + c.unstick_time
            self.events.append({"kind": "unstick", "step": obs.step, "until": round(self._unstuck_until, 3)})
            return self._pref_unstuck
        return c.pref

    def subgoal(self, ego: np.ndarray, goal: np.ndarray, obs: Observation, steer_gain: float = 1.0) -> np.ndarray:
        """``goal``, or the staging pose while ``STAGING``.

        The turn-in geometry is the turning circle the AV achieves: at full lock the plant steers
        ``min(steer_gain, 1) · max_steer`` (it clips at the stop whatever the gain).
        """
        c = self.cfg
        if not c.reentry or obs.goal_kind != "spot":
            return goal
        t = float(obs.t)
        v = obs.vehicle
        place = spot_place(obs)
        lock = min(float(steer_gain), 1.0) * v.max_steer
        d = self._d = Distances.of(c, place, v.length, v.width, turning_radius(lock, v), slip_angle(lock))
        if self._staging is not None:
            stage, until = self._staging
            # a turn-in pose faces along the aisle the way the AV drives: reached only that way round
            way = "forward" if self._turning_in else obs.place.direction
            reached = in_spot(ego, stage, c.reentry_reached[0], c.reentry_reached[1], np.inf, way)
            if reached and self._turning_in:  # the full-lock turn from where the AV stops ends lined up
                end = self.turn_end(ego, goal, d, self._back, v.max_accel)
                # within a share of the spot's slack: the rest for the turn's own error
                narrow = place.width - (1.0 - c.turn_in_slack) * max(place.width - v.width, 0.0)
                reached = self.lined_up(end, goal, narrow, v.length, v.width, "reverse" if self._back else "forward")
            elif reached:  # on the axis: lined up for the straight entry as well
                reached = self.lined_up(ego, stage, place.width, v.length, v.width, way)
            if t < until and not reached:
                return stage if self._arc is None else self._along_arc(ego, *self._arc)
            self._staging = None
            self._arc = None
            self.events.append({"kind": "reentry_end", "step": obs.step, "reached": t < until})
            if self._turning_in and t < until:  # the turn next: along it to where it ends, on the axis
                self._turning_in = False
                end = self.turn_end_pose(goal, d, self._back)
                self._arc = self.arc_of(stage, goal, d, self._back, max(c.primitive_speeds) * c.horizon_s / 2)
                self._stage(end, t, obs.step, ego, goal, "turn")
                return self._along_arc(ego, *self._arc)
        ahead, side, _ = enu_to_lot(tuple(goal), ego[0], ego[1], ego[4])  # the AV's centre in the spot's frame
        in_row = d.approach_row > 0 and (ahead > -d.approach_row and abs(side) > d.approach_lateral
                                         or ahead < -d.approach_row - d.approach_aisle)
        dist = float(np.hypot(ego[0] - goal[0], ego[1] - goal[1]))
        near = dist <= d.reentry_radius
        still = self._near_still.update(t, ego)
        # where the aisle is too narrow to turn onto the spot's axis but from its far side; tail-in only where
        # there is a back-in pose
        direction = obs.place.direction
        # nose-in only where the forward quarter turn ends with the centre out of the mouth
        front = d.turn_in >= self._turn(d)[1] - 1e-9
        nose_in = (c.turn_in and (front if direction == "forward" else d.back_in > 0 if direction == "reverse"
                                  else front or d.back_in > 0)
                   and d.turn_in < d.turn_radius + v.length / 2 + c.reentry_clearance - 1e-9)
        fresh, self._fresh = self._fresh, False
        # from the aisle along it: the turn into the spot needs a turning radius of run-up (turn_in); askew is
        # more than 45° off the way the AV ends (either way round: off both ways along the axis)
        off = math.remainder(float(ego[4]) - float(goal[2]) - (math.pi if direction == "reverse" else 0.0), math.tau)
        askew = abs(math.remainder(off, math.pi) if direction == "either" else off) > math.pi / 4
        if in_row:
            cause = "row"
        elif fresh and nose_in and askew and ahead < -d.approach_row:
            cause = "turn_in"
        elif still >= (c.reentry_after if near else c.reentry_far_after) - 1e-9:
            cause = "near" if near else "far"
        else:
            return goal
        self._near_still.reset()
        # facing the spot already (askew in its mouth after a turn): straight back onto the axis and in again
        self._turning_in = nose_in and cause != "near" and askew
        if self._turning_in:
            back = direction == "reverse" or direction == "either" and (
                not front or self.backs_in(ego, goal, d, v.max_accel, c.reentry_reached[0]))
            self._back = back
            stage = self.turn_in(ego, goal, d, back)
        else:
            stage = goal - np.array([d.reentry_distance * np.cos(goal[2]), d.reentry_distance * np.sin(goal[2]),
                                     0.0])
        return self._stage(stage, t, obs.step, ego, goal, cause)

    def _stage(self, stage: np.ndarray, t: float, step: int, ego: np.ndarray, goal: np.ndarray,
               cause: str) -> np.ndarray:
        """Head for ``stage`` from time ``t`` [s] until reached or ``reentry_timeout``: a ``reentry_start`` event."""
        self._staging = (stage, t + self.cfg.reentry_timeout)
        dist = float(np.hypot(ego[0] - goal[0], ego[1] - goal[1]))
        self.events.append({"kind": "reentry_start", "step": step, "staging": stage.round(3).tolist(),
                            "position_error_m": round(dist, 3), "cause": cause})
        return stage

    @classmethod
    def arc_of(cls, pose: np.ndarray, goal: np.ndarray, d: Distances, back: bool,
               ahead: float) -> tuple[np.ndarray, np.ndarray, float, float]:
        """The full-lock quarter turn from the turn-in ``pose`` onto the axis: centre, start, angle, look-ahead.

        ``(centre [2], pose [3], turn [rad], ahead / R [rad])``: the pose turned about the centre by
        ``θ ∈ [0, turn]`` is the AV on the turn (:meth:`turn_end`); ``ahead`` [m] of arc ahead of the AV is
        where it heads (:meth:`_along_arc`).
        """
        start = np.array([pose[0], pose[1], 0.0, 0.0, pose[2]])
        end = cls.turn_end(start, goal, d, back, 1.0)
        h, r = float(pose[2]), d.turn_radius
        turn = math.remainder(float(end[4]) - h, math.tau)
        centre = np.array(cls._turn_centre(pose[0], pose[1], h, turn, back, d))
        return centre, np.asarray(pose, dtype=float), turn, ahead / r

    @staticmethod
    def _along_arc(ego: np.ndarray, centre: np.ndarray, pose: np.ndarray, turn: float, ahead: float) -> np.ndarray:
        """The pose on the turn ``ahead`` [rad] beyond the AV's own angle about its centre (at most its end)."""
        p0, e = pose[:2] - centre, ego[:2] - centre
        done = math.atan2(p0[0] * e[1] - p0[1] * e[0], p0[0] * e[0] + p0[1] * e[1])
        th = math.copysign(min(max(done * math.copysign(1.0, turn), 0.0) + ahead, abs(turn)), turn)
        c, s = math.cos(th), math.sin(th)
        return np.array([centre[0] + c * p0[0] - s * p0[1], centre[1] + s * p0[0] + c * p0[1],
                         math.remainder(float(pose[2]) + th, math.tau)])

    @classmethod
    def turn_end_pose(cls, goal: np.ndarray, d: Distances, back: bool) -> np.ndarray:
        """Where the full-lock quarter turn from the turn-in pose ends: on the spot's axis, ``goal``'s heading.

        Nose-in ``d.turn_in − b`` out of the mouth, back-in ``d.back_in − a`` (:meth:`turn_in`); a staging
        pose on the axis like the straight one, so reached only lined up with the spot (:meth:`lined_up`).
        """
        a, b = cls._turn(d)
        out = d.approach_row + (d.back_in - a if back else d.turn_in - b)
        return np.asarray(goal, dtype=float) - np.array([out * math.cos(goal[2]), out * math.sin(goal[2]), 0.0])

    @staticmethod
    def lined_up(ego: np.ndarray, stage: np.ndarray, spot_width: float, length: float, width: float,
                 direction: str = "either") -> bool:
        """Whether the AV at ``ego`` is lined up with the spot to drive straight in from the staging pose ``stage``.

        In the staging pose's frame (its heading the spot's axis), the AV's footprint, offset ``y`` across
        the axis and turned ``ψ`` off it (either way round for ``either``, facing away for ``reverse``),
        lies within the spot's sides once moved along it:
        ``|y| + (length / 2) |sin ψ| + (width / 2) cos ψ <= spot_width / 2`` [m]. The spot's slack
        (``spot_width − width``) bounds the offset when square, and the heading error it allows over the
        car's length bounds ψ when centred; an AV off by more would enter against a side.
        """
        h = float(stage[2])
        u = (math.cos(h), math.sin(h))
        dx, dy = float(ego[0] - stage[0]), float(ego[1] - stage[1])
        y = dx * -u[1] + dy * u[0]
        off = math.remainder(float(ego[4]) - h - (math.pi if direction == "reverse" else 0.0), math.tau)
        if direction == "either":
            off = math.remainder(off, math.pi)
        if abs(off) >= math.pi / 2:
            return False
        return abs(y) + length / 2 * abs(math.sin(off)) + width / 2 * math.cos(off) <= spot_width / 2 + 1e-9

    @staticmethod
    def _turn_centre(x: float, y: float, h: float, turn: float, back: bool, d: Distances) -> tuple[float, float]:
        """The centre of the full-lock circle that turns heading ``h`` by ``turn`` [rad] from centre ``x, y``.

        ``back``: in reverse. The circle has radius ``d.turn_radius`` about a point aside and, at the slip
        angle ``d.turn_slip``, behind the centre.
        """
        r = d.turn_radius
        left = (turn > 0) != back  # steering left turns the heading up forward, down in reverse
        beta = d.turn_slip if left else -d.turn_slip
        side = 1.0 if left else -1.0
        return x + r * math.cos(h + beta + side * math.pi / 2), y + r * math.sin(h + beta + side * math.pi / 2)

    @staticmethod
    def turn_end(ego: np.ndarray, goal: np.ndarray, d: Distances, back: bool, max_accel: float) -> np.ndarray:
        """Where a full-lock turn onto the spot's axis, from where the AV stops, ends: a state at rest ``[5]``.

        The AV brakes at ``max_accel`` [m/s²] from its speed along its heading, then turns at full lock
        forward (``back`` False: to face the spot, ``goal[2]``) or in reverse (to face the aisle) until its
        heading is the axis'. Its centre drives a circle of ``d.turn_radius`` about a point ``R cos β`` aside
        and ``R sin β`` behind it (:meth:`turn_in`): an error along the aisle at the start ends as an offset
        across the axis, one for one, and a heading error shortens or lengthens the turn.
        """
        v = speed_one(ego)
        h = float(ego[4])
        s = v * abs(v) / (2 * max(max_accel, 1e-6))
        x, y = float(ego[0]) + s * math.cos(h), float(ego[1]) + s * math.sin(h)
        target = float(goal[2]) + (math.pi if back else 0.0)
        turn = math.remainder(target - h, math.tau)
        r = d.turn_radius
        if not math.isfinite(r):
            return np.array([x, y, 0.0, 0.0, target])
        cx, cy = SpotBehaviour._turn_centre(x, y, h, turn, back, d)
        c, sn = math.cos(turn), math.sin(turn)
        return np.array([cx + c * (x - cx) - sn * (y - cy), cy + sn * (x - cx) + c * (y - cy), 0.0, 0.0, target])

    @staticmethod
    def _aisle_way(ego: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit vectors: the spot's axis (aisle → space), and along the aisle the way nearer the AV's heading."""
        h = float(goal[2])
        u = np.array([math.cos(h), math.sin(h)])
        e = np.array([-u[1], u[0]])
        if math.cos(float(ego[4])) * e[0] + math.sin(float(ego[4])) * e[1] < 0:
            e = -e
        return u, e

    @classmethod
    def backs_in(cls, ego: np.ndarray, goal: np.ndarray, d: Distances, max_accel: float, reach: float) -> bool:
        """Either way round: back in unless the front-in turn-in pose is the nearer one the AV reaches.

        Where it stops (braking at ``max_accel`` [m/s²] from its speed), measured along the aisle the way it
        faces: the front-in pose lies before the spot's axis, the back-in one past it. A pose is reached
        along the aisle only with the run, less ``reach`` (the distance [m] within which it counts as
        reached), that an S-bend of two full-lock arcs takes to cross the aisle to it (:meth:`s_bend`): with
        less the AV arrives beside it or askew. The AV takes the nearer pose it reaches driving on, else the
        nearer one it reaches behind it; where it reaches neither, the nearer one ahead, else behind. Never
        where ``d.back_in`` is 0.
        """
        if d.back_in <= 0:
            return False
        u, e = cls._aisle_way(ego, goal)
        v = speed_one(ego)
        s = float((ego[0] - goal[0]) * e[0] + (ego[1] - goal[1]) * e[1]) + v * abs(v) / (2 * max(max_accel, 1e-6))
        a, b = cls._turn(d)
        poses = []  # (not reached, behind, run, back)
        for back, at in ((False, -a), (True, b)):
            pose = cls.turn_in(ego, goal, d, back)
            across = float((pose[0] - ego[0]) * u[0] + (pose[1] - ego[1]) * u[1])
            run = at - s
            poses.append((abs(run) + reach < cls.s_bend(across, d.turn_radius) - 1e-9, run < -1e-9, abs(run), back))
        return min(poses)[3]

    @staticmethod
    def s_bend(across: float, radius: float) -> float:
        """The run along [m] of an S-bend of two opposite arcs of ``radius`` [m] that moves ``across`` [m] aside.

        Each arc turns by θ with ``R (1 − cos θ) = |across| / 2``: ``2 sqrt(R |across| − across² / 4)``, and
        ``2 R`` beyond ``2 R`` aside (two quarter turns and a straight across).
        """
        w = min(abs(across), 2 * radius)
        return 2 * math.sqrt(max(radius * w - w * w / 4, 0.0))

    @classmethod
    def turn_in(cls, ego: np.ndarray, goal: np.ndarray, d: Distances, back: bool = False) -> np.ndarray:
        """The turn-in pose: in the aisle, heading along it, a quarter turn of full lock from the spot's axis.

        Facing the aisle's way nearer the AV's heading (no turning round). A quarter turn at full lock moves
        the centre ``a = R (cos β − sin β)`` along its first heading and ``b = R (cos β + sin β)`` across (its
        velocity is β off the heading). Nose-in: ``d.turn_in`` out from the mouth and ``a`` before the axis;
        the turn forward ends on the axis facing the spot, ``d.turn_in − b`` out of the mouth, and drives
        straight in. Back-in (``back``): ``d.back_in`` out and ``b`` past the axis; the turn in reverse ends
        on the axis facing the aisle, ``d.back_in − a`` out, and reverses straight in.
        """
        u, e = cls._aisle_way(ego, goal)
        half = d.approach_row  # half the spot's depth
        a, b = cls._turn(d)
        out, along = (d.back_in, b) if back else (d.turn_in, -a)
        xy = goal[:2] - (half + out) * u + along * e
        return np.array([xy[0], xy[1], math.atan2(e[1], e[0])])

    @staticmethod
    def _turn(d: Distances) -> tuple[float, float]:
        """A full-lock quarter turn's moves of the centre [m]: along its first heading, and across it."""
        r, beta = d.turn_radius, d.turn_slip
        return r * (math.cos(beta) - math.sin(beta)), r * (math.cos(beta) + math.sin(beta))
