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
from cosim.core.frames import centre_to_sumo, sumo_to_centre

# TraCI variable ids (traci/constants.py); libsumo uses the same numbers.
_VAR_SPEED = 0x40
_VAR_POSITION = 0x42
_VAR_ANGLE = 0x43
_VAR_TYPE = 0x4F
_VAR_ACCELERATION = 0x72
_SUB_VARS = (_VAR_POSITION, _VAR_ANGLE, _VAR_SPEED, _VAR_TYPE, _VAR_ACCELERATION)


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
        dims, cos, sin = self._type_dims, math.cos, math.sin
        for vid, r in self._m.vehicle.getAllSubscriptionResults().items():
            if _VAR_POSITION not in r:
                continue
            vtype = r[_VAR_TYPE]
            length, width = dims[vtype] if vtype in dims else self._dims(vtype)
            (xf, yf), angle = r[_VAR_POSITION], r[_VAR_ANGLE]
            x, y, h = sumo_to_centre(xf, yf, angle, length)
            v = r[_VAR_SPEED]
            ids.append(vid)
            types.append(vtype)
            rows.append((x, y, h, v, r[_VAR_ACCELERATION], length, width, v * cos(h), v * sin(h)))
        return World(tuple(ids), tuple(types), np.array(rows, dtype=float).reshape(-1, len(COLUMNS)))

    def vehicles(self) -> list[SumoVehicle]:
        """Every vehicle in the network after the last step, as records."""
        return self.world().records()

    def collisions(self) -> list[SumoCollision]:
        """Collisions SUMO detected during the last step."""
        return [SumoCollision(c.collider, c.victim, c.type) for c in self._m.simulation.getCollisions()]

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
        """Put a vehicle at an ENU centre pose for the next step; humans react to ``speed``."""
        xf, yf, angle = centre_to_sumo(x, y, h, length)
        self._m.vehicle.moveToXY(vid, "", -1, xf, yf, angle, keepRoute=2)
        self._m.vehicle.setPreviousSpeed(vid, max(0.0, speed))

    def release(self, vid: str) -> None:
        """Let SUMO's own car-following and lane-changing models drive ``vid`` (fallback driver)."""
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

    def resume(self, vid: str) -> None:
        """Take ``vid`` back from SUMO's driver: positions come from :meth:`place` again."""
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
