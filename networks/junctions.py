"""Junction scenes without traffic lights or markings: crossroads, T-junction, roundabout, merge, town.

Each scene is SUMO plain XML written here (one wide lane per direction: unmarked) or a netgenerate grid
made unmarked by :func:`networks.sumonet.unmarked_net`, built by netconvert (cached), then made a place by
:func:`networks.sumonet.sumo_network`: the AV's route is cut into edge and junction segments. Frame: ENU
metres, the scene's central junction at (0, 0) (town: the grid's south-west corner).

Edge ids: ``<from><to>`` of the node names (``S``, ``N``, ``E``, ``W`` for the arms, ``C`` the centre);
named routes ``"<arm>-<arm>"`` (``Network.flows_from_to``) for flows from every approach to every exit.
"""

from __future__ import annotations

import math
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING

from shapely.geometry import Polygon

from cosim.core.dynamics import VehicleParams
from cosim.core.errors import UserError
from networks.network import (
    NetSource,
    Network,
    PlainEdge,
    PlainNode,
    _sumo_env,
    cached_dir,
    netconvert_version,
    sumo_binary,
)
from networks.road import ROAD_SPEED
from networks.sumonet import (
    LATERAL_RESOLUTION,
    SEGMENT_LENGTH,
    av_route,
    graph_of,
    random_trips_of,
    sumo_network,
    unmarked_net,
)

if TYPE_CHECKING:
    from networks.spec import TableReader

ARM_LENGTH = 100.0
"""Length [m] of each approach of a crossroads, T-junction, roundabout (centre to the arm's end)."""
LANE_WIDTH = 6.0
"""Width [m] of the one lane per direction (as the built-in two-lane roads)."""
RING_RADIUS = 20.0
"""Radius [m] of the roundabout's centre line."""
RING_WIDTH = 7.0
"""Width [m] of the roundabout's one-way ring."""
JUNCTION_TYPES = ("priority", "right_before_left")
"""Values of ``junction`` (netconvert node types without traffic lights)."""
TURNS = ("left", "straight", "right")
"""Values of ``turn``: where the AV goes at the junction, coming from the south."""
ARMS = {"N": (0.0, 1.0), "E": (1.0, 0.0), "S": (0.0, -1.0), "W": (-1.0, 0.0)}
"""Unit directions of the arms from the centre."""
TURN_EXIT = {"left": "W", "straight": "N", "right": "E"}
"""The arm the AV leaves by, coming from ``S``."""


def _build(name: str, source: NetSource, lateral_resolution: float) -> Path:
    """Build the plain XML ``source`` with netconvert (cached like every built-in) and return the ``.net.xml``."""
    shell = Network(name, "", "road", Polygon(), None, (), (), lateral_resolution, {}, source)  # only its build()
    return shell.build().net_file


def _two_way(a: str, b: str, nodes: dict[str, PlainNode], priority: int | None) -> list[PlainEdge]:
    return [
        PlainEdge(f"{a}{b}", a, b, LANE_WIDTH, ROAD_SPEED, "right", (), False, priority),
        PlainEdge(f"{b}{a}", b, a, LANE_WIDTH, ROAD_SPEED, "right", (), False, priority),
    ]


def _arm_routes(arms: list[str], via: str = "C") -> dict[str, tuple[str, str]]:
    return {f"{a}-{b}": (f"{a}{via}", f"{via}{b}") for a in arms for b in arms if a != b}


def crossroads(name: str, junction: str = "priority", arms: tuple[str, ...] = ("N", "E", "S", "W")) -> Path:
    """Build a 4-way (or, with three ``arms``, a T) junction ``C`` of ``junction`` type; return the net file.

    A ``priority`` junction's main road is the east-west one (edge priority 2 against 1).
    """
    nodes = {"C": PlainNode("C", 0.0, 0.0, junction)}
    for a in arms:
        ux, uy = ARMS[a]
        nodes[a] = PlainNode(a, ux * ARM_LENGTH, uy * ARM_LENGTH, "dead_end")
    edges = []
    for a in arms:
        edges += _two_way(a, "C", nodes, 2 if a in ("E", "W") else 1)
    return _build(name, NetSource(tuple(nodes.values()), tuple(edges)), LATERAL_RESOLUTION)


def roundabout(name: str) -> Path:
    """Build a one-way ring (counter-clockwise, radius :data:`RING_RADIUS`) with four two-way arms."""
    ring = {a: (RING_RADIUS * ux, RING_RADIUS * uy) for a, (ux, uy) in ARMS.items()}
    nodes = [PlainNode(f"R{a}", x, y, "priority") for a, (x, y) in ring.items()]
    nodes += [PlainNode(a, ux * ARM_LENGTH, uy * ARM_LENGTH, "dead_end") for a, (ux, uy) in ARMS.items()]
    edges = []
    order = ["E", "N", "W", "S"]  # counter-clockwise
    for i, a in enumerate(order):
        b = order[(i + 1) % 4]
        t0 = math.atan2(*ARMS[a][::-1])
        pts = tuple((RING_RADIUS * math.cos(t0 + k * math.pi / 16), RING_RADIUS * math.sin(t0 + k * math.pi / 16))
                    for k in range(1, 8))  # fmt: skip
        edges.append(PlainEdge(f"R{a}R{b}", f"R{a}", f"R{b}", RING_WIDTH, ROAD_SPEED / 2, "center", pts, False, 3))
    for a in order:
        edges.append(PlainEdge(f"{a}R{a}", a, f"R{a}", LANE_WIDTH, ROAD_SPEED, "right", (), False, 1))
        edges.append(PlainEdge(f"R{a}{a}", f"R{a}", a, LANE_WIDTH, ROAD_SPEED, "right", (), False, 1))
    return _build(name, NetSource(tuple(nodes), tuple(edges)), LATERAL_RESOLUTION)


def merge(name: str) -> Path:
    """Build a one-way main road ``W`` → ``M`` → ``E`` and a ramp ``R`` joining it at ``M`` (ramp yields)."""
    nodes = (
        PlainNode("W", -200.0, 0.0, "dead_end"),
        PlainNode("R", -150.0, -45.0, "dead_end"),
        PlainNode("M", 0.0, 0.0, "priority"),
        PlainNode("E", 250.0, 0.0, "dead_end"),
    )
    edges = (
        PlainEdge("WM", "W", "M", LANE_WIDTH, ROAD_SPEED, "center", (), False, 2),
        PlainEdge("RM", "R", "M", 4.5, ROAD_SPEED, "center", ((-60.0, -8.0),), False, 1),
        PlainEdge("ME", "M", "E", LANE_WIDTH + 2.0, ROAD_SPEED, "center", (), False, 2),
    )
    return _build(name, NetSource(nodes, edges), LATERAL_RESOLUTION)


def town_grid(name: str, size: int, block: float) -> Path:
    """A netgenerate grid of ``size`` x ``size`` priority junctions ``block`` [m] apart, 2 lanes a direction."""
    netgenerate = str(sumo_binary("netgenerate"))
    args = ["--grid", "--grid.number", str(size), "--grid.length", f"{block:g}", "--default.lanenumber", "2",
            "--default-junction-type", "priority", "--tls.guess", "false", "--no-turnarounds", "true"]  # fmt: skip

    def make(tmp: Path) -> None:
        res = subprocess.run([netgenerate, *args, "-o", f"{name}.net.xml"], cwd=tmp, capture_output=True,
                             text=True, env=_sumo_env(Path(netgenerate)))  # fmt: skip
        if res.returncode != 0:
            raise RuntimeError(f"netgenerate failed: {' '.join(args)}\n{res.stderr[-2000:]}")

    out = cached_dir(f"{name}-grid", [" ".join(args), netconvert_version(netgenerate)], make)
    return unmarked_net(name, out / f"{name}.net.xml")


def scene_from_table(r: TableReader, kind: str, name: str, description: str, vehicle: VehicleParams) -> Network:
    """``kind = "crossroads" | "t-junction" | "roundabout" | "merge" | "town"`` with its options."""
    common = {"kind", "name", "description", "segment_length", "lateral_resolution"}
    seg = r.number("segment_length", SEGMENT_LENGTH, at_least=vehicle.length,
                   expected=f"a length [m] >= {vehicle.length:g} (the AV's length)")  # fmt: skip
    lat = r.number("lateral_resolution", LATERAL_RESOLUTION, expected="a sublane width [m], a positive number")
    trips = None
    if kind in ("crossroads", "t-junction"):
        r.unknown(common | {"turn", "junction"})
        junction = r.choice("junction", JUNCTION_TYPES, "priority")
        if kind == "crossroads":
            turn = r.choice("turn", TURNS, "straight")
            arms = ("N", "E", "S", "W")
        else:
            turn = r.choice("turn", ("left", "right"), "left")
            arms = ("E", "S", "W")
        net_file = crossroads(f"{kind}-{junction}", junction, arms)
        route = ["SC", f"C{TURN_EXIT[turn]}"]
        routes = _arm_routes(list(arms))
        text = f"{len(arms)}-way {junction} junction, {LANE_WIDTH:g} m lanes, no markings; the AV turns {turn}"
    elif kind == "roundabout":
        r.unknown(common | {"exit"})
        exit_no = r.get("exit", int, 2, expected="1, 2 or 3 (the exit the AV takes, counted from its entry)")
        if exit_no not in (1, 2, 3):
            raise r.fail("exit", exit_no, "1, 2 or 3 (the exit the AV takes, counted from its entry)")
        net_file = roundabout("roundabout")
        out = ["E", "N", "W"][exit_no - 1]
        route = graph_of(net_file).route("SRS", f"R{out}{out}")
        routes = {f"{a}-{b}": (f"{a}R{a}", f"R{b}{b}") for a in ARMS for b in ARMS if a != b}
        text = f"4-arm roundabout, {RING_RADIUS:g} m radius, {RING_WIDTH:g} m ring; the AV takes exit {exit_no}"
    elif kind == "merge":
        r.unknown(common)
        net_file = merge("merge")
        route = ["RM", "ME"]
        routes = {"main": ("WM", "ME"), "ramp": ("RM", "ME")}
        text = "on-ramp (4.5 m) merging into a one-way 6 m road that widens to 8 m, no markings; the AV on the ramp"
    else:  # town
        r.unknown(common | {"size", "block", "from", "to", "route", "random_trips"})
        size = r.get("size", int, 6, expected="an integer in [3, 12] (junctions per side)")
        if not 3 <= size <= 12:
            raise r.fail("size", size, "an integer in [3, 12] (junctions per side)")
        block = r.number("block", 200.0, at_least=40.0, expected="a block length [m] >= 40")
        net_file = town_grid(f"town-{size}x{size}-{block:g}", size, block)
        graph = graph_of(net_file)
        last = chr(ord("A") + size - 1)
        if not any(k in r.table for k in ("from", "to", "route")):
            r.table = {**r.table, "from": "A0B0", "to": f"{last}{size - 2}{last}{size - 1}"}
        route = av_route(r, graph)
        routes = {}
        trips = random_trips_of(r)
        text = f"netgenerate grid of {size} x {size} junctions, {block:g} m blocks, unmarked 6.4 m lanes"
    if route is None:  # pragma: no cover - the scenes are connected by construction
        raise UserError(f"{r.source}: [network]: no route for the AV in {kind}")
    return sumo_network(name, net_file, route, description=description or text, lateral_resolution=lat,
                        segment_length=seg, routes=routes, random_trips=trips, vehicle=vehicle,
                        graph=graph_of(net_file))  # fmt: skip


__all__ = ["crossroads", "merge", "roundabout", "scene_from_table", "town_grid"]
