"""A parking lot as a SUMO network: one aisle edge and one single-space parking area per spot."""

from __future__ import annotations

import math
from dataclasses import replace

from networks.geometry import Lot
from networks.network import NetSource, Network, ParkingSpace, PlainEdge, PlainNode, parking_area_id
from networks.vtypes import HUMAN_TYPES

AISLE_EDGE = "aisle"
"""Edge id of the aisle."""
AISLE_SPEED = 5.0
"""Speed limit on the aisle [m/s]."""
PARKED_REFERENCE_LENGTH = HUMAN_TYPES["car"].length
"""Body length [m] for which a parked vehicle's centre is exactly the spot's centre (SUMO places the
front bumper at the space's point, whatever the vehicle's length)."""


def lot_network(lot: Lot, description: str) -> Network:
    """Make the SUMO network of ``lot``: the aisle edge along ``lot.aisle_y`` spanning the lot.

    The aisle's one lane is ``lot.aisle_width`` wide and centred on ``aisle_y``. Each spot gets its own
    ``parkingArea`` with one ``<space>``, so a parked vehicle names its spot; the space faces front-in
    (heading ``spot.h``) and puts a car of :data:`PARKED_REFERENCE_LENGTH` with its centre on the spot's.
    """
    minx, _, maxx, _ = lot.boundary.bounds
    nodes = (PlainNode("a0", minx, lot.aisle_y, "dead_end"), PlainNode("a1", maxx, lot.aisle_y, "dead_end"))
    edges = (PlainEdge(AISLE_EDGE, "a0", "a1", lot.aisle_width, AISLE_SPEED, "center"),)
    lane_length = maxx - minx
    half = PARKED_REFERENCE_LENGTH / 2
    parking = []
    for s in lot.spots:
        c, si = math.cos(s.h), math.sin(s.h)
        pos = s.x - minx
        parking.append(
            ParkingSpace(
                id=parking_area_id(s.id),
                lane=f"{AISLE_EDGE}_0",
                start_pos=max(0.0, pos - s.width / 2),
                end_pos=min(lane_length, pos + s.width / 2),
                x=s.x + c * half,
                y=s.y + si * half,
                angle=math.degrees(s.h) + 90.0,
                width=s.width,
                # drawn from the front bumper back to the spot's aisle-side edge
                length=half + s.depth / 2,
            )
        )
    return Network(
        name=lot.name,
        description=description,
        kind="lot",
        boundary=lot.boundary,
        lot=lot,
        segments=(),
        av_route=(AISLE_EDGE,),
        lateral_resolution=None,
        flows_from_to={"aisle": (AISLE_EDGE, AISLE_EDGE)},
        source=NetSource(nodes, edges, tuple(parking)),
    )


ACCESS_EDGES = ("lot_in", "lot_out")
"""Edge ids of a busy lot's entry road (west of the lot) and exit road (east of it)."""
VISIT_ROUTE = "visit"
"""Key of ``flows_from_to`` of a busy lot: in, park in a free space, out."""


def busy_lot_network(
    lot: Lot,
    description: str,
    visitor_spots: tuple[str, ...],
    park_s: float = 60.0,
    access_length: float = 40.0,
    access_width: float = 4.0,
) -> Network:
    """Make ``lot`` with an entry road from the west and an exit road to the east for visiting humans.

    Flows on route :data:`VISIT_ROUTE` drive ``lot_in`` → ``aisle`` → ``lot_out`` and stop ``park_s`` [s]
    in a space of ``visitor_spots`` that is free when they arrive (booked by ``write_routes``; a
    ``<rerouter>`` on ``lot_in`` sends a vehicle to another free space should its own be taken).
    Keep the AVs' goals out of ``visitor_spots``. The drivable area of the AVs
    (``boundary``) stays the lot; the access roads are ``access_length`` x ``access_width`` [m].
    """
    from networks.network import Rerouter, Visit

    base = lot_network(lot, description)
    for s in visitor_spots:
        lot.spot(s)  # KeyError naming the spots
    if not visitor_spots:
        raise ValueError("a busy lot needs at least one visitor spot")
    minx, _, maxx, _ = lot.boundary.bounds
    y = lot.aisle_y
    nodes = (
        PlainNode("in0", minx - access_length, y, "dead_end"),
        PlainNode("a0", minx, y, "priority"),
        PlainNode("a1", maxx, y, "priority"),
        PlainNode("out1", maxx + access_length, y, "dead_end"),
    )
    edges = (
        PlainEdge(ACCESS_EDGES[0], "in0", "a0", access_width, AISLE_SPEED, "center"),
        base.source.edges[0],
        PlainEdge(ACCESS_EDGES[1], "a1", "out1", access_width, AISLE_SPEED, "center"),
    )
    areas = tuple(parking_area_id(s) for s in visitor_spots)
    source = NetSource(nodes, edges, base.source.parking, (Rerouter("visit_reroute", ACCESS_EDGES[0], areas),))
    return replace(
        base,
        flows_from_to={**base.flows_from_to, VISIT_ROUTE: ACCESS_EDGES},
        source=source,
        visits={VISIT_ROUTE: Visit(areas, park_s, (ACCESS_EDGES[0], AISLE_EDGE, ACCESS_EDGES[1]))},
    )
