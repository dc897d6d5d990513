"""Road and parking-lot networks: geometry for the controllers, SUMO files for the simulator.

``names()`` lists the built-ins, ``get(name)`` returns one; ``Network.build()`` runs netconvert (cached).
"""

from __future__ import annotations

from collections.abc import Callable

from networks.geometry import parking_lot
from networks.lot import lot_network
from networks.network import BuiltNetwork, Network
from networks.road import unmarked_road

__all__ = ["BuiltNetwork", "Network", "get", "names"]

_BUILTINS: dict[str, Callable[[], Network]] = {
    "parking-6x4": lambda: lot_network(
        parking_lot("parking-6x4", 3), "6-spot lot (2 rows of 3, the paper's Fig. 7a), 21 x 19 m, 8 m aisle"
    ),
    "parking-10x6": lambda: lot_network(
        parking_lot("parking-10x6", 5), "10-spot lot (2 rows of 5), 27 x 19 m, 8 m aisle"
    ),
    "unmarked-road": lambda: unmarked_road("unmarked-road"),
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
