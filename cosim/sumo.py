"""The one SUMO adapter: libsumo in-process by default, TraCI + sumo-gui with ``gui=True``.

This is the only module that imports libsumo or traci, and it does so inside :func:`start`: nothing
happens at import time. Results leave this module in the ENU centre frame (:mod:`cosim.core.frames`): the
whole network as one columnar :class:`World` per step (what the simulator reads), or
:class:`SumoVehicle` records of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cosim.core.errors import FatalError
from cosim.core.frames import centre_to_sumo, compass_to_heading, heading_to_compass, sumo_to_centre

# TraCI variable ids (traci/constants.py); libsumo uses the same numbers.
_VAR_SPEED = 0x40
_VAR_POSITION = 0x42
_VAR_ANGLE = 0x43
_VAR_TYPE = 0x4F
_VAR_ACCELERATION = 0x72
_SUB_VARS = (_VAR_POSITION, _VAR_ANGLE, _VAR_SPEED, _VAR_TYPE, _VAR_ACCELERATION)

ASKEW_TOL = 0.01
"""[m] How far a placed vehicle's footprint may stick out of the lane-aligned box SUMO makes of its own size
and front bumper before :meth:`Sumo.place` gives SUMO the footprint's extent in the lane frame instead."""


@dataclass(frozen=True)
class SumoVehicle:
    """One vehicle as SUMO reports it, converted to the ENU centre frame."""

    id: str
    type: str
    x: float
    y: float
    h: float
    speed: float
    """[m/s], along the heading."""
    accel: float
    """[m/s²]; negative is braking."""
    length: float
    width: float


COLUMNS = ("x", "y", "h", "speed", "accel", "length", "width", "vx", "vy")
"""The columns of :attr:`World.data`: :class:`SumoVehicle`'s fields, plus the velocity
``vx = speed cos h``, ``vy = speed sin h`` [m/s]."""
X, Y, H, SPEED, ACCEL, LENGTH, WIDTH, VX, VY = range(len(COLUMNS))


@dataclass(frozen=True)
class World:
    """Every vehicle in the network after a step, as columns: row ``i`` is vehicle ``ids[i]``.

    One numpy array built straight from SUMO's subscription results, no object per vehicle: the simulator
    reads the world once per step and every per-step check works on these columns.
    """

    ids: tuple[str, ...]
    types: tuple[str, ...]
    data: np.ndarray
    """``[n, 9]`` float, columns :data:`COLUMNS`."""

    def __len__(self) -> int:
        return len(self.ids)

    def take(self, rows: list[int]) -> World:
        """The vehicles of ``rows``, in that order."""
        return World(tuple(self.ids[i] for i in rows), tuple(self.types[i] for i in rows), self.data[rows])

    def records(self) -> list[SumoVehicle]:
        """One :class:`SumoVehicle` per row."""
        return [
            SumoVehicle(vid, vt, *row[:VX])
            for vid, vt, row in zip(self.ids, self.types, self.data.tolist(), strict=True)
        ]


@dataclass(frozen=True)
class SumoCollision:
    """A collision SUMO detected in the last step."""

    collider: str
    victim: str
    kind: str


def sumo_binary(gui: bool = False) -> str:
    """Path of the ``sumo`` (or ``sumo-gui``) binary: the eclipse-sumo wheel, ``$SUMO_HOME/bin``, ``PATH``."""
    from networks.network import sumo_binary as find_tool

    try:
        return str(find_tool("sumo-gui" if gui else "sumo"))
    except FileNotFoundError as e:
        raise FatalError(str(e)) from None


class Sumo:
    """A started SUMO: step it, read vehicles, place the AVs. Use as a context manager."""

    def __init__(self, mod: Any, gui: bool) -> None:
        self._m = mod
        self.gui = gui
        self._type_dims: dict[str, tuple[float, float]] = {}
        self._own: dict[str, tuple[str, float, float]] = {}
        """Placed vehicle → its type and the type's length, width [m] (SUMO's may be the lane-frame extent)."""
        self._askew: dict[str, tuple[float, float, float, float, float]] = {}
        """Vehicle SUMO has at its lane-frame extent → the ENU centre pose, length and speed it was placed at."""
        self._releasing: dict[str, float] = {}
        """Vehicle :meth:`release` hands to SUMO's driver after the next step → its speed [m/s]."""
        self._held: dict[str, float] = {}
        """Vehicle handed over after the last step → the speed [m/s] it has (SUMO reports the jump's)."""
        self._closed = False

    # --- lifecycle ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop SUMO (idempotent)."""
        if not self._closed:
            self._closed = True
            try:
                self._m.close()
            except Exception:  # already gone (crashed or closed by the GUI)
                pass

    def __enter__(self) -> Sumo:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- sumo → us ---------------------------------------------------------------------------------
    def step(self) -> None:
        """Advance one step; a SUMO failure becomes :class:`FatalError`."""
        try:
            self._m.simulationStep()
            self._held, self._releasing = self._releasing, {}
            present = set(self._m.vehicle.getIDList()) if self._held else set()
            for vid, speed in self._held.items():
                if vid in present:
                    self._m.vehicle.setPreviousSpeed(vid, speed)
                    self._hand_over(vid)
            for vid in self._m.simulation.getDepartedIDList():
                self._m.vehicle.subscribe(vid, _SUB_VARS)
        except Exception as e:
            raise FatalError(f"SUMO failed while stepping: {e}") from e

    def time(self) -> float:
        """Simulation time [s]."""
        return float(self._m.simulation.getTime())

    def world(self) -> World:
        """Every vehicle in the network after the last step, as columns."""
        ids, types, rows = [], [], []
        dims, own, askew, cos, sin = self._type_dims, self._own, self._askew, math.cos, math.sin
        for vid, r in self._m.vehicle.getAllSubscriptionResults().items():
            if _VAR_POSITION not in r:
                continue
            if vid in own:  # SUMO's type and size for it may be the lane-frame extent (see place())
                vtype, length, width = own[vid]
            else:
                vtype = r[_VAR_TYPE]
                length, width = dims[vtype] if vtype in dims else self._dims(vtype)
            if vid in askew:
                x, y, h = askew[vid][:3]
            else:
                (xf, yf), angle = r[_VAR_POSITION], r[_VAR_ANGLE]
                x, y, h = sumo_to_centre(xf, yf, angle, length)
            v, accel = (r[_VAR_SPEED], r[_VAR_ACCELERATION]) if vid not in self._held else (self._held[vid], 0.0)
            ids.append(vid)
            types.append(vtype)
            rows.append((x, y, h, v, accel, length, width, v * cos(h), v * sin(h)))
        return World(tuple(ids), tuple(types), np.array(rows, dtype=float).reshape(-1, len(COLUMNS)))

    def vehicles(self) -> list[SumoVehicle]:
        """Every vehicle in the network after the last step, as records."""
        return self.world().records()

    def collisions(self) -> list[SumoCollision]:
        """Collisions SUMO detected during the last step.

        One with a vehicle SUMO has at its lane-frame extent (see :meth:`place`) counts only if the real
        footprints touch: that extent is a box around the footprint, larger than it.
        """
        found = [SumoCollision(c.collider, c.victim, c.type) for c in self._m.simulation.getCollisions()]
        return [c for c in found if not ({c.collider, c.victim} & self._askew.keys()) or self._touch(c)]

    def _footprint(self, vid: str) -> Any:
        from networks.geometry import vehicle_polygon

        if vid in self._askew:
            _, length, width = self._own[vid]
            return vehicle_polygon(*self._askew[vid][:3], length, width)
        v = self._m.vehicle
        length, width = self._own[vid][1:] if vid in self._own else self._dims(v.getTypeID(vid))
        return vehicle_polygon(*sumo_to_centre(*v.getPosition(vid), v.getAngle(vid), length), length, width)

    def _touch(self, c: SumoCollision) -> bool:
        try:
            return bool(self._footprint(c.collider).intersects(self._footprint(c.victim)))
        except Exception:  # one of them has already left SUMO: keep SUMO's report
            return True

    def _dims(self, vtype: str) -> tuple[float, float]:
        if vtype not in self._type_dims:
            vt = self._m.vehicletype
            self._type_dims[vtype] = (float(vt.getLength(vtype)), float(vt.getWidth(vtype)))
        return self._type_dims[vtype]

    # --- us → sumo ---------------------------------------------------------------------------------
    def add_vehicle(self, vid: str, route: str, vtype: str, depart_pos: float = 0.0) -> None:
        """Insert a vehicle now on ``route`` (AVs: they are then placed with :meth:`place`)."""
        self._m.vehicle.add(vid, route, typeID=vtype, depart="now", departPos=str(depart_pos), departSpeed="0")
        self._m.vehicle.setSpeedMode(vid, 0)
        self._m.vehicle.setLaneChangeMode(vid, 0)

    def place(self, vid: str, x: float, y: float, h: float, speed: float, length: float) -> None:
        """Put a vehicle at an ENU centre pose for the next step; humans react to ``speed``.

        SUMO's sublane model sees every vehicle as a box aligned with its lane, its own width across it,
        its own length behind the front bumper, laterally where the bumper is. A vehicle at an angle
        ``d`` to its lane covers ``L |sin d| + W |cos d|`` across it and ``L |cos d| + W |sin d|`` along
        it, around its centre: humans would pass "beside" it through its real body. So when the footprint
        sticks out of SUMO's box by more than :data:`ASKEW_TOL`, SUMO gets that extent as the vehicle's
        length and width, and the front of that box (the centre plus half its length along the lane) as
        its position; its angle stays the vehicle's own. The lane is the one SUMO had it on after the
        last step. :meth:`world` and :meth:`collisions` keep using the vehicle's own size and pose.
        """
        m = self._m
        own = self._own.get(vid)
        if own is None:
            vtype = m.vehicle.getTypeID(vid)
            own = self._own[vid] = (vtype, *self._dims(vtype))
        width = own[2]
        lane = m.vehicle.getLaneID(vid)
        box = None
        if lane:
            hl = compass_to_heading(m.lane.getAngle(lane, m.vehicle.getLanePosition(vid)))
            c, s = abs(math.cos(h - hl)), abs(math.sin(h - hl))
            box_l, box_w = length * c + width * s, length * s + width * c
            if max(abs(box_l - length), abs(box_w - width), 0.5 * length * s) > ASKEW_TOL:
                box = (box_l, box_w, x + 0.5 * box_l * math.cos(hl), y + 0.5 * box_l * math.sin(hl))
        if box is not None:
            box_l, box_w, xf, yf = box
            m.vehicle.setLength(vid, box_l)
            m.vehicle.setWidth(vid, box_w)
            m.vehicle.moveToXY(vid, "", -1, xf, yf, heading_to_compass(h), keepRoute=2)
            self._askew[vid] = (x, y, h, length, max(0.0, speed))
        else:
            self._own_box(vid, x, y, h, length)
        m.vehicle.setPreviousSpeed(vid, max(0.0, speed))

    def _own_box(self, vid: str, x: float, y: float, h: float, length: float) -> None:
        """Give SUMO ``vid`` at its type's size (if it had the lane-frame extent), its front at centre pose x, y, h."""
        if self._askew.pop(vid, None) is not None:
            _, type_length, type_width = self._own[vid]
            self._m.vehicle.setLength(vid, type_length)
            self._m.vehicle.setWidth(vid, type_width)
        xf, yf, angle = centre_to_sumo(x, y, h, length)
        self._m.vehicle.moveToXY(vid, "", -1, xf, yf, angle, keepRoute=2)

    def release(self, vid: str) -> None:
        """Let SUMO's own car-following and lane-changing models drive ``vid`` (fallback driver).

        One that SUMO has at its lane-frame extent (see :meth:`place`) first stands one step at its own
        size and front bumper, at its speed, and is handed over after it: moved by ``moveToXY`` in the step
        SUMO's driver takes it, or even one step before, it keeps the speed SUMO makes of that jump, so
        its speed is set again after that step.
        """
        pose = self._askew.get(vid)
        if pose is None:
            self._hand_over(vid)
            return
        speed = pose[4]
        self._own_box(vid, *pose[:4])
        self._m.vehicle.setPreviousSpeed(vid, speed)
        self._releasing[vid] = speed

    def _hand_over(self, vid: str) -> None:
        self._m.vehicle.setSpeedMode(vid, 31)
        self._m.vehicle.setLaneChangeMode(vid, 1621)
        self._m.vehicle.setSpeed(vid, -1)

    def remove(self, vid: str) -> None:
        """Take ``vid`` out of the simulation: an AV past the end of its road, as SUMO does at routes' ends.

        Its subscription goes first: removed while subscribed, libsumo fails the next step with "Vehicle
        is not known" (libsumo 1.28; tests/test_road_metrics.py).
        """
        self._m.vehicle.unsubscribe(vid)
        self._m.vehicle.remove(vid)
        self._askew.pop(vid, None)
        self._own.pop(vid, None)

    def resume(self, vid: str) -> None:
        """Take ``vid`` back from SUMO's driver: positions come from :meth:`place` again."""
        self._releasing.pop(vid, None)
        self._m.vehicle.setSpeedMode(vid, 0)
        self._m.vehicle.setLaneChangeMode(vid, 0)

    def pending_ids(self) -> list[str]:
        """Vehicles SUMO wanted to insert but could not yet."""
        return list(self._m.simulation.getPendingVehicles())

    def ids(self) -> set[str]:
        """Ids of the vehicles currently in the network."""
        return set(self._m.vehicle.getIDList())


def start(argv: list[str], gui: bool = False) -> Sumo:
    """Start SUMO with ``argv`` (options only, no binary): libsumo, or TraCI + sumo-gui when ``gui``.

    Raises:
        FatalError: SUMO could not start; the message carries SUMO's own reason.
    """
    binary = sumo_binary(gui)
    try:
        if gui:
            import traci as mod

            mod.start([binary, "--start", "--quit-on-end", *argv])
        else:
            import libsumo as mod

            mod.start([binary, *argv])
    except ImportError as e:
        raise FatalError(f"cannot import {'traci' if gui else 'libsumo'}: {e}; pip install libsumo traci") from e
    except Exception as e:
        raise FatalError(f"SUMO did not start with {' '.join(argv)}: {e}") from e
    return Sumo(mod, gui)
