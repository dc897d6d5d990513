"""Road and parking-lot networks: geometry for the controllers, SUMO files for the simulator.

``names()`` lists the built-ins, ``get(name)`` returns one, ``resolve(spec, source)`` takes a scenario's
``network`` field (a built-in name or a ``[network]`` table); ``Network.build()`` runs netconvert (cached).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

from networks.geometry import parking_lot
from networks.lot import busy_lot_network, lot_network
from networks.network import BuiltNetwork, Network
from networks.road import reference_line, road_network, unmarked_road

__all__ = ["BuiltNetwork", "Network", "get", "names", "resolve"]

_BUILTINS: dict[str, Callable[[], Network]] = {
    "parking-6x4": lambda: lot_network(
        parking_lot("parking-6x4", 3), "6-spot lot (2 rows of 3, the paper's Fig. 7a), 21 x 19 m, 8 m aisle"
    ),
    "parking-10x6": lambda: lot_network(
        parking_lot("parking-10x6", 5), "10-spot lot (2 rows of 5), 27 x 19 m, 8 m aisle"
    ),
    "parking-busy": lambda: busy_lot_network(
        parking_lot("parking-busy", 6),
        "12-spot lot (2 rows of 6), 30 x 19 m, with entry/exit roads: human visitors park 60 s in the top row "
        "and B0/B5, then leave",
        visitor_spots=("T0", "T1", "T2", "T3", "T4", "T5", "B0", "B5"),
    ),
    "unmarked-road": lambda: unmarked_road("unmarked-road"),
    "unmarked-road-long": lambda: unmarked_road("unmarked-road-long", length=5000.0),
    "unmarked-curve": lambda: road_network(
        "unmarked-curve",
        # 100 m straight, 90 deg left and 90 deg right at 80 m radius, 100 m straight: 451 m
        reference_line([(100.0, 0.0), (40 * math.pi, 1 / 80), (40 * math.pi, -1 / 80), (100.0, 0.0)]),
        segment_length=50.0,
        description="451 m S-curve (2 x 90 deg at 80 m radius), no lane markings: one 6 m lane per direction, "
        "50 m segments",
    ),
    "unmarked-bottleneck": lambda: road_network(
        "unmarked-bottleneck",
        reference_line([(600.0, 0.0)]),
        narrowing=(250.0, 350.0, 3.5),
        shoulder=(120.0, 170.0),
        description="600 m two-way road, 6 m lanes; the eastbound lane narrows to 3.5 m on 250-350 m; "
        "shoulder places P0 (120 m), P1 (170 m)",
    ),
    "unmarked-two-way": lambda: road_network(
        "unmarked-two-way",
        reference_line([(1000.0, 0.0)]),
        layout="shared",
        width=9.0,
        description="1000 m straight road, one 9 m carriageway shared by both directions (SUMO bidi edges)",
    ),
}


def names() -> list[str]:
    """Return the built-in network names, sorted."""
    return sorted(_BUILTINS)


def get(name: str) -> Network:
    """Return the built-in network ``name``; ``KeyError`` listing the known names otherwise."""
    try:
        factory = _BUILTINS[name]
    except KeyError:
        raise KeyError(f"unknown network {name!r}; known networks: {', '.join(names())}") from None
    return factory()


def resolve(spec: str | dict, source: str, base_dir: Path | None = None) -> Network:
    """Return the network of a scenario's ``network`` field: a built-in name or a ``[network]`` table.

    ``source`` is the scenario file (errors name it; relative paths in the table are looked up in its
    folder unless ``base_dir`` is given). A :class:`~cosim.core.errors.UserError` names the bad field.
    """
    from cosim.core.errors import UserError

    if isinstance(spec, str):
        if spec in _BUILTINS:
            return _BUILTINS[spec]()
        raise UserError(f"{source}: field 'network' = {spec!r}: expected one of {', '.join(names())} or a table")
    if isinstance(spec, dict):
        from networks.spec import network_from_table

        return network_from_table(spec, source, base_dir)
    raise UserError(f"{source}: field 'network' = {repr(spec)[:200]}: expected a built-in name or a table")
