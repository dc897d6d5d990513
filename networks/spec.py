"""Places described in a scenario file: a ``[network]`` table of kind lot, road, sumo or a junction scene.

:func:`network_from_table` validates every field (a :class:`~cosim.core.errors.UserError` naming the file,
the field, the value and what was expected) and builds the :class:`~networks.network.Network` with the
factories of :mod:`networks.lot`, :mod:`networks.road`, :mod:`networks.sumonet` and
:mod:`networks.junctions`.
"""

from __future__ import annotations

import math
import re
import sys
from pathlib import Path
from typing import Any

from cosim.core.dynamics import VehicleParams
from cosim.core.errors import UserError
from networks.network import Network
from networks.segmenter import LATERAL_MARGIN
from networks.vtypes import AV_PARAMS, HUMAN_TYPES

KINDS = ("lot", "road", "sumo", "crossroads", "t-junction", "roundabout", "merge", "town")
"""Values of ``network.kind``."""
SPOT_ANGLES = (90.0, 60.0, 45.0)
"""Values of ``network.spot_angle`` [deg]: perpendicular or angled spots."""
LAYOUTS = ("two-lane", "shared", "one-way")
"""Values of ``network.layout`` (roads), as :mod:`networks.road`."""


class TableReader:
    """Typed access to one table of a TOML file; every mistake names file, field, value and expectation."""

    def __init__(self, source: str, table: dict, where: str) -> None:
        self.source, self.table, self.where = source, table, where

    def fail(self, key: str, value: Any, expected: str) -> UserError:
        """Return the error for field ``key`` holding ``value``."""
        return UserError(f"{self.source}: field '{self.where}{key}' = {repr(value)[:200]}: expected {expected}")

    def unknown(self, allowed: set[str]) -> None:
        """Refuse fields outside ``allowed``."""
        extra = sorted(set(self.table) - allowed)
        if extra:
            raise UserError(
                f"{self.source}: unknown field '{self.where}{extra[0]}' (allowed: {', '.join(sorted(allowed))})"
            )

    def get(self, key: str, kind: type | tuple, default: Any = ..., expected: str = "") -> Any:
        """Return field ``key`` of type ``kind`` (ints are numbers too), or ``default`` when absent."""
        names = {int: "an integer", float: "a number", str: "a string", bool: "true or false", list: "a list",
                 dict: "a table"}  # fmt: skip
        want = expected or (
            " or ".join(names[k] for k in kind) if isinstance(kind, tuple) else names.get(kind, str(kind))
        )
        if key not in self.table:
            if default is ...:
                raise UserError(f"{self.source}: missing field '{self.where}{key}' ({want})")
            return default
        v = self.table[key]
        if kind is float and isinstance(v, int) and not isinstance(v, bool) and abs(v) <= sys.float_info.max:
            v = float(v)
        if (isinstance(v, bool) and kind is not bool) or not isinstance(v, kind):
            raise self.fail(key, v, want)
        if isinstance(v, float) and not math.isfinite(v):
            raise self.fail(key, v, "a finite number")
        return v

    def number(self, key: str, default: Any = ..., *, above: float = 0.0, at_least: float | None = None,
               expected: str = "") -> float:  # fmt: skip
        """Return a number field greater than ``above`` (or at least ``at_least``)."""
        v = self.get(key, float, default, expected or "a positive number")
        if (at_least is not None and v < at_least) or (at_least is None and not v > above):
            raise self.fail(key, v, expected or ("a positive number" if at_least is None else f">= {at_least:g}"))
        return v

    def choice(self, key: str, options: tuple[str, ...], default: Any = ...) -> str:
        """Return a string field that is one of ``options``."""
        v = self.get(key, str, default, expected=f"one of {', '.join(options)}")
        if v not in options:
            raise self.fail(key, v, f"one of {', '.join(options)}")
        return v


def network_name(table: dict, source: str) -> str:
    """The network's name: ``network.name``, or the scenario file's stem (letters, digits, ``-``, ``_``)."""
    raw = table.get("name") if isinstance(table.get("name"), str) else Path(source).stem
    return re.sub(r"[^A-Za-z0-9_-]+", "-", raw).strip("-") or "network"


def network_from_table(
    table: dict, source: str, base_dir: Path | None = None, vehicle: VehicleParams = AV_PARAMS
) -> Network:
    """Validate a ``[network]`` table and build its :class:`Network`.

    ``source`` names the scenario file in error messages; ``base_dir`` is where relative paths
    (``net_file``) are looked up (default: the file's folder); ``vehicle`` is the AV the place must fit.
    """
    base = Path(base_dir) if base_dir is not None else Path(source).parent
    r = TableReader(source, table, "network.")
    kind = r.choice("kind", KINDS)
    name = network_name(table, source)
    description = r.get("description", str, "")
    if kind == "lot":
        return _lot(r, name, description, vehicle)
    if kind == "road":
        return _road(r, name, description, vehicle)
    if kind == "sumo":
        from networks.sumonet import sumo_from_table

        return sumo_from_table(r, name, description, base, vehicle)
    from networks.junctions import scene_from_table

    return scene_from_table(r, kind, name, description, vehicle)


def _lot(r: TableReader, name: str, description: str, vehicle: VehicleParams) -> Network:
    from networks.geometry import parking_lot
    from networks.lot import lot_network

    r.unknown({"kind", "name", "description", "rows", "spots_per_row", "spot_width", "spot_length", "aisle_width",
               "margin", "spot_angle"})  # fmt: skip
    rows = r.get("rows", int, 2, expected="1 or 2")
    if rows not in (1, 2):
        raise r.fail("rows", rows, "1 or 2")
    n = r.get("spots_per_row", int, expected="a positive integer")
    if not 1 <= n <= 500:
        raise r.fail("spots_per_row", n, "an integer in [1, 500] (a lot of 0 spots has nowhere to park)")
    car = HUMAN_TYPES["car"]
    fits_w, fits_l = max(vehicle.width, car.width), max(vehicle.length, car.length)
    w = r.number("spot_width", 3.0, above=fits_w, expected=f"a width [m] > {fits_w:g} (the AV's and a car's width)")
    d = r.number("spot_length", 5.5, above=fits_l,
                 expected=f"a length [m] > {fits_l:g} (the AV's and a car's length)")  # fmt: skip
    turn = f"a width [m] >= {vehicle.length:g} (the AV's length: room to turn into a spot)"
    aisle = r.number("aisle_width", 8.0, at_least=vehicle.length, expected=turn)
    margin = r.number("margin", 6.0, at_least=0.0, expected="a length [m] >= 0")
    angle = r.get("spot_angle", float, 90.0, expected="90, 60 or 45 [deg]")
    if angle not in SPOT_ANGLES:
        raise r.fail("spot_angle", angle, "90, 60 or 45 [deg] (between the aisle and the spots' axes)")
    lot = parking_lot(name, n, w, d, aisle, margin, rows=rows, angle=angle)
    minx, miny, maxx, maxy = lot.boundary.bounds
    text = description or (
        f"{rows * n}-spot lot ({rows} row{'s' * (rows > 1)} of {n}, {w:g} x {d:g} m spots"
        f"{'' if angle == 90 else f' at {angle:g} deg'}), "
        f"{maxx - minx:.1f} x {maxy - miny:.1f} m, {aisle:g} m aisle"
    )
    return lot_network(lot, text)


def _road(r: TableReader, name: str, description: str, vehicle: VehicleParams) -> Network:
    from networks.road import LATERAL_RESOLUTION, ROAD_SPEED, reference_line, road_network

    r.unknown({"kind", "name", "description", "pieces", "layout", "width", "segment_length", "edge_length", "speed",
               "lateral_resolution"})  # fmt: skip
    layout = r.choice("layout", LAYOUTS, "two-lane")
    width = r.number("width", 12.0, expected="the carriageway's width [m], a positive number")
    band = width / 2 if layout != "one-way" else width  # the AV's band: one direction's half, or all
    need = vehicle.width + 2 * LATERAL_MARGIN
    if band < need:
        raise r.fail("width", width, f"a width [m] giving the AV's band at least {need:g} m "
                     f"(its {vehicle.width:g} m plus {LATERAL_MARGIN:g} m each side; {layout}: "
                     f"{'half' if layout != 'one-way' else 'all'} of the carriageway)")  # fmt: skip
    raw = r.get("pieces", list, expected="a list of [length, curvature] pairs")
    if not raw:
        raise r.fail("pieces", raw, "at least one [length, curvature] pair")
    pieces = []
    for i, p in enumerate(raw):
        key = f"pieces[{i}]"
        ok = isinstance(p, list) and len(p) == 2 and all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in p
        )
        if not ok:
            raise r.fail(key, p, "[length [m], curvature [1/m]]")
        length, kappa = float(p[0]), float(p[1])
        if not length > 0:
            raise r.fail(key, p, "a positive length [m] first")
        if kappa != 0 and 1.0 / abs(kappa) <= width / 2:
            raise r.fail(key, p, f"a curvature whose radius 1/|k| exceeds half the width ({width / 2:g} m)")
        pieces.append((length, kappa))
    total = sum(p[0] for p in pieces)
    seg = r.number("segment_length", 100.0, at_least=vehicle.length,
                   expected=f"a length [m] >= {vehicle.length:g} (the AV's length)")  # fmt: skip
    if total < vehicle.length:
        raise r.fail("pieces", raw, f"a road at least the AV's length ({vehicle.length:g} m) long")
    edge = r.number("edge_length", 100.0)
    speed = r.number("speed", ROAD_SPEED, expected="a speed limit [m/s], a positive number")
    lat = r.number("lateral_resolution", LATERAL_RESOLUTION, expected="a sublane width [m], a positive number")
    try:
        return road_network(
            name,
            reference_line(pieces),
            layout=layout,  # type: ignore[arg-type]
            width=band if layout == "two-lane" else width,
            edge_length=edge,
            segment_length=seg,
            speed=speed,
            lateral_resolution=lat,
            description=description or f"{total:g} m {layout} road without lane markings, {width:g} m wide",
        )
    except ValueError as e:  # the segmenter's own checks (a band folding over itself)
        raise UserError(f"{r.source}: [network]: {e}") from None
