"""Human traffic for a network: flows and parked cars, written as a SUMO route file."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np

from networks.network import Network, Visit
from networks.vtypes import (
    AV_COLOR,
    AV_PARAMS,
    AV_TYPE_ID,
    HUMAN_TYPES,
    PARKED_PREFIX,
    SUBLANE_ATTRS,
    HumanType,
)

__all__ = [
    "AV_ROUTE_ID",
    "BACKLOG_WARN",
    "HUMAN_TYPES",
    "Flow",
    "Parked",
    "backlog_by_flow",
    "insertion_backlog",
    "av_route_id",
    "write_routes",
]

AV_ROUTE_ID = "av_route"
"""``<route id>`` over ``Network.av_route``."""


def av_route_id(av_id: str) -> str:
    """The ``<route id>`` of an AV's own route (``Network.av_routes``)."""
    return f"{AV_ROUTE_ID}.{av_id}"


PARKED_MIN_GAP = 0.1
"""minGap of the parked types [m]: they are inserted on the aisle side by side before they park."""
PARKED_UNTIL = 1e9
"""End of a parked car's stop [s]: it stays for the whole run."""


@dataclass(frozen=True)
class Flow:
    """A human traffic flow."""

    type: str
    """A key of :data:`HUMAN_TYPES`: ``car``, ``truck``, ``motorcycle`` or ``bicycle``."""
    route: str
    """A key of ``Network.flows_from_to``."""
    vehs_per_hour: float
    """Insertion rate [1/h]."""
    begin: float = 0.0
    """First insertion [s] (plus a seeded phase within one period)."""
    end: float = 3600.0
    """No insertion after this [s]."""
    park_s: float | None = None
    """On a visiting route of a busy lot (``Network.visits``): how long each vehicle parks [s];
    ``None``: the network's default."""
    ends: tuple[str, str] | None = None
    """``(from, to)`` edges of a SUMO network instead of ``route`` (SUMO routes each vehicle between them)."""


@dataclass(frozen=True)
class Parked:
    """A human vehicle standing in a spot for the whole run (an obstacle)."""

    spot: str
    """Spot id of the network's lot."""
    type: str = "car"
    """A key of :data:`HUMAN_TYPES` that fits the spot."""


def _vtype(type_id: str, t: HumanType, min_gap: float | None = None, color: str | None = None) -> str:
    attrs = {
        "id": type_id,
        "vClass": t.vclass,
        "length": f"{t.length:g}",
        "width": f"{t.width:g}",
        "minGap": f"{t.min_gap if min_gap is None else min_gap:g}",
        "maxSpeed": f"{t.max_speed:g}",
        "accel": f"{t.accel:g}",
        "decel": f"{t.decel:g}",
        "maxSpeedLat": f"{t.max_speed_lat:g}",
        "minGapLat": f"{t.min_gap_lat:g}",
        "guiShape": t.gui_shape,
        "color": color or t.color,
        **SUBLANE_ATTRS,
    }
    return "    <vType " + " ".join(f"{k}={quoteattr(v)}" for k, v in attrs.items()) + "/>"


def flow_problem(network: Network, flow: Flow) -> tuple[str, str, str] | None:
    """``(field, value, expected)`` if ``flow`` does not fit ``network`` (its route or its edges), else ``None``."""
    if flow.ends is None:
        if flow.route not in network.flows_from_to:
            return "route", flow.route, f"one of {', '.join(network.flows_from_to)}"
        return None
    if network.graph is None:
        return "from", flow.ends[0], "a named route (flows between edges need a SUMO network)"
    for fld, edge in zip(("from", "to"), flow.ends, strict=True):
        if not network.graph.has_edge(edge):
            return fld, edge, f"an edge of network {network.name!r} ({network.graph.edge_hint()})"
    if network.graph.route(*flow.ends, HUMAN_TYPES[flow.type].vclass) is None:
        return "to", flow.ends[1], f"an edge a {flow.type} can reach from {flow.ends[0]!r}"
    return None


def _validate(network: Network, flows: Sequence[Flow], parked: Sequence[Parked]) -> None:
    for f in flows:
        if f.type not in HUMAN_TYPES:
            raise ValueError(f"flow type {f.type!r} unknown; types: {sorted(HUMAN_TYPES)}")
        if f.ends is not None:
            bad = flow_problem(network, f)
            if bad is not None:
                raise ValueError(f"flow {bad[0]} {bad[1]!r}: expected {bad[2]}")
        elif f.route not in network.flows_from_to:
            raise ValueError(
                f"flow route {f.route!r} unknown on {network.name!r}; routes: {sorted(network.flows_from_to)}"
            )
        if not (f.vehs_per_hour > 0 and np.isfinite(f.vehs_per_hour)):
            raise ValueError(f"flow vehs_per_hour must be positive, got {f.vehs_per_hour!r}")
        if not (0 <= f.begin < f.end):
            raise ValueError(f"flow needs 0 <= begin < end, got begin={f.begin!r} end={f.end!r}")
        if f.park_s is not None:
            if f.route not in network.visits:
                raise ValueError(
                    f"flow park_s needs a visiting route; {network.name!r} has {sorted(network.visits) or 'none'}"
                )
            if not (f.park_s > 0 and np.isfinite(f.park_s)):
                raise ValueError(f"flow park_s must be positive, got {f.park_s!r}")
    if parked and network.lot is None and not network.roadside:
        raise ValueError(
            f"network {network.name!r} has no parking spots; parked cars need a lot or a road with shoulder places"
        )
    seen = set()
    for p in parked:
        if p.type not in HUMAN_TYPES:
            raise ValueError(f"parked type {p.type!r} unknown; types: {sorted(HUMAN_TYPES)}")
        if network.lot is None:
            spot = network.roadside_spot(p.spot).spot  # KeyError naming the places
        else:
            spot = network.lot.spot(p.spot)  # KeyError naming the spots
        if p.spot in seen:
            raise ValueError(f"spot {p.spot!r} holds two parked vehicles")
        seen.add(p.spot)
        t = HUMAN_TYPES[p.type]
        if t.length > spot.depth or t.width > spot.width:
            raise ValueError(f"a {p.type} ({t.length} x {t.width} m) does not fit spot {p.spot!r}")


def _insertion_waves(network: Network, parked: Sequence[Parked]) -> list[Parked]:
    """Order parked cars so that SUMO inserts as many as possible per step.

    A parked car is first inserted on the aisle at its parking area's ``end_pos`` and enters its space one
    step later; SUMO stops trying an edge's insertions at the first vehicle that does not fit (no
    ``--eager-insert``), so cars whose aisle footprints do not overlap go first, wave by wave.
    """
    if network.lot is None:
        return list(parked)  # shoulder places are on different stretches of the road
    pa = {s.id: s for s in network.source.parking}
    items = sorted(parked, key=lambda p: -pa[network.parking_area(p.spot)].end_pos)
    order: list[Parked] = []
    while items:
        free_until = float("inf")
        rest = []
        for p in items:
            end = pa[network.parking_area(p.spot)].end_pos
            if end <= free_until:
                order.append(p)
                free_until = end - HUMAN_TYPES[p.type].length - PARKED_MIN_GAP
            else:
                rest.append(p)
        items = rest
    return order


VISIT_SLACK = 30.0
"""Time [s] booked before and after a visitor's stay for driving in and out: a space is given to the next
visitor only this long after the previous one is due to have left."""


def _visitor_vehicles(
    network: Network, visits: list[tuple[float, str, Flow, Visit]], taken: set[str]
) -> list[tuple[float, str]]:
    """Write the visitors of a busy lot as vehicles, each with a stop in a space free when it arrives.

    SUMO's parking search (the ``<rerouter>`` on the entry edge) picks a space that is free when the
    vehicle passes the rerouter, so several visitors pick the same one and queue on the aisle; booking the
    spaces here, in arrival order with :data:`VISIT_SLACK`, keeps the aisle clear. An arrival that finds
    every space booked is dropped (the lot is full: the demand above its capacity never comes).
    """
    free_at: dict[str, float] = {}
    out = []
    for t, vid, f, visit in sorted(visits, key=lambda v: (v[0], v[1])):
        duration = visit.duration if f.park_s is None else f.park_s
        areas = [a for a in visit.areas if a not in taken and free_at.get(a, -1.0) <= t]
        if not areas:
            continue
        a = areas[0]
        free_at[a] = t + duration + 2 * VISIT_SLACK
        out.append(
            (
                t,
                f'    <vehicle id="{vid}" type="{f.type}" depart="{t:.2f}" departLane="best" departSpeed="max">\n'
                f'        <route edges="{" ".join(visit.edges)}"/>\n'
                f'        <stop parkingArea="{a}" duration="{duration:g}"/>\n    </vehicle>',
            )
        )
    return out


def write_routes(path: Path, network: Network, flows: Sequence[Flow], parked: Sequence[Parked], seed: int) -> Path:
    """Write a SUMO route file for ``network``: vTypes, the AV route, flows and parked cars.

    Types: one per human type (sublane-free, see :data:`networks.vtypes.SUBLANE_ATTRS`), ``parked_<type>``
    for parked ones, and ``av``. Flows insert at ``vehsPerHour`` from their route's origin edge to its
    destination edge with a random lateral position; ``seed`` draws each flow's phase within its first
    period so equal-rate flows do not all insert at the same instants (SUMO's own randomness, e.g.
    ``departPosLat="random"``, follows its ``--seed``). Parked cars depart at 0 at their spot's parking
    area and stand in it from the first steps.
    """
    _validate(network, flows, parked)
    rng = np.random.default_rng(seed)
    lines = [f"<!-- networks.demand.write_routes: {network.name}, seed {seed} -->", "<routes>"]
    for type_id, t in HUMAN_TYPES.items():
        lines.append(_vtype(type_id, t))
    for type_id in sorted({p.type for p in parked}):
        lines.append(_vtype(PARKED_PREFIX + type_id, HUMAN_TYPES[type_id], PARKED_MIN_GAP, "160,160,160"))
    lines.append(
        f'    <vType id="{AV_TYPE_ID}" vClass="passenger" length="{AV_PARAMS.length:g}"'
        f' width="{AV_PARAMS.width:g}" guiShape="passenger" color="{AV_COLOR}" latAlignment="arbitrary"'
        ' minGap="0.5"/>'
    )
    lines.append(f'    <route id="{AV_ROUTE_ID}" edges="{" ".join(network.av_route)}"/>')
    for av_id, edges in sorted(network.av_routes.items()):
        lines.append(f'    <route id="{av_route_id(av_id)}" edges="{" ".join(edges)}"/>')
    departures = []
    taken = {network.parking_area(p.spot) for p in parked} if network.lot is not None else set()
    visits: list[tuple[float, str, Flow, Visit]] = []
    for i, f in enumerate(flows):
        o, d = network.flows_from_to[f.route] if f.ends is None else f.ends
        label = f.route if f.ends is None else f"{o}-{d}"
        period = 3600.0 / f.vehs_per_hour
        begin = f.begin + float(rng.uniform(0.0, min(period, f.end - f.begin)))
        head = (
            f'    <flow id={quoteattr(f"flow{i}_{f.type}_{label}")} type="{f.type}" from="{o}" to="{d}"'
            f' begin="{begin:.2f}" end="{f.end:.2f}" vehsPerHour="{f.vehs_per_hour:g}"'
            f' departLane="best" departPosLat="{network.depart_pos_lat}" departSpeed="max"'
        )
        visit = network.visits.get(f.route)
        if visit is None:
            departures.append((begin, head + "/>"))
            continue
        k = 0
        while begin + k * period < f.end:
            visits.append((begin + k * period, f"flow{i}_{f.type}_{f.route}.{k}", f, visit))
            k += 1
    departures += _visitor_vehicles(network, visits, taken)
    if network.random_trips is not None:
        import tempfile

        from networks.sumonet import random_trip_lines

        with tempfile.TemporaryDirectory(prefix="cosim-trips-") as tmp:
            departures += random_trip_lines(network.build().net_file, network.random_trips, seed, Path(tmp))
    areas = {s.id: s for s in network.source.parking}
    for p in _insertion_waves(network, parked):
        if network.lot is None:
            r = network.roadside_spot(p.spot)
            t = HUMAN_TYPES[p.type]
            edge = r.lane.rsplit("_", 1)[0]
            front = r.pos + t.length / 2
            departures.append(
                (
                    0.0,
                    f'    <vehicle id="parked_{p.spot}" type="{PARKED_PREFIX}{p.type}" depart="0"'
                    f' departPos="{front:.3f}" departPosLat="{r.pos_lat:.3f}" departSpeed="0">\n'
                    f'        <route edges="{edge}"/>\n'
                    f'        <stop lane="{r.lane}" startPos="{front - t.length:.3f}" endPos="{front:.3f}"'
                    f' posLat="{r.pos_lat:.3f}" until="{PARKED_UNTIL:g}"/>\n'
                    "    </vehicle>",
                )
            )
            continue
        area = areas[network.parking_area(p.spot)]
        edge = area.lane.rsplit("_", 1)[0]
        departures.append(
            (
                0.0,
                f'    <vehicle id="parked_{p.spot}" type="{PARKED_PREFIX}{p.type}" depart="0"'
                f' departPos="stop">\n        <route edges="{edge}"/>\n'
                f'        <stop parkingArea="{network.parking_area(p.spot)}" until="{PARKED_UNTIL:g}"/>\n'
                "    </vehicle>",
            )
        )
    # SUMO wants departures sorted; sorted() is stable, so the parked cars keep their wave order.
    lines += [text for _, text in sorted(departures, key=lambda d: d[0])]
    lines.append("</routes>")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def backlog_by_flow(pending_ids: Iterable[str]) -> dict[str, int]:
    """Count pending insertions (``simulation.getPendingVehicles()``) per flow id (``flow.N`` → ``flow``).

    A backlog that keeps growing means the demand exceeds what the network can take at its entry (SUMO
    then delays insertions silently): the simulator logs a ``demand_backlog`` warning event when a flow's
    backlog reaches :data:`BACKLOG_WARN` vehicles rather than report the run's demand as given.
    """
    counts: dict[str, int] = {}
    for vid in pending_ids:
        flow = vid.rsplit(".", 1)[0]
        counts[flow] = counts.get(flow, 0) + 1
    return counts


def insertion_backlog(sumo_module: Any) -> dict[str, int]:
    """:func:`backlog_by_flow` of a connected ``libsumo``/``traci`` module (this package imports neither)."""
    return backlog_by_flow(sumo_module.simulation.getPendingVehicles())


BACKLOG_WARN = 5
"""Pending insertions of one flow [vehicles] from which the demand counts as not insertable."""
