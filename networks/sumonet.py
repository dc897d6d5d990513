"""Any SUMO network (``.net.xml``) as a place: made unmarked, routed, cut into edge and junction segments.

Frame: the ``.net.xml``'s own coordinates (ENU metres). Steps:

- :func:`unmarked_net` rebuilds a network so that each edge is one lane of the edge's whole width (a
  plain-XML round trip through netconvert: ``--plain-output-prefix``, lanes merged, rebuilt), cached by
  the content hash of the input like the built-ins.
- :class:`RoadGraph` reads the built network (sumolib): edges, lanes, junction shapes, SUMO's router.
- :func:`route_segments` cuts the AV's route: pieces of each edge (:func:`networks.segmenter.segment_road`
  along the edge's centre line) and one segment per junction crossing, whose polygon is the junction's
  shape plus the band of the internal lanes the AV drives, entered at the incoming edge's end and left
  at the outgoing edge's start, so the exit of each segment is exactly the entry of the next.
- :func:`sumo_network` makes the :class:`~networks.network.Network` (kind ``road``: the AV drives it
  segment by segment to the route's end).

Over 400 lines: the whole way from a ``.net.xml`` to a place (the rebuild, the graph and its router, the
cut into segments, the scenario table that names edges and routes) is in one module.
"""

from __future__ import annotations

import functools
import hashlib
import math
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from shapely.geometry import LineString, MultiPolygon, Polygon
from shapely.ops import unary_union

from cosim.core.dynamics import VehicleParams
from cosim.core.errors import UserError
from networks.geometry import Pose, Segment
from networks.network import (
    NETCONVERT_OPTIONS,
    BuiltNetwork,
    NetSource,
    Network,
    _sumo_env,
    cached_dir,
    netconvert_version,
    sumo_binary,
)
from networks.segmenter import LATERAL_MARGIN, segment_road
from networks.vtypes import AV_PARAMS, HUMAN_TYPES

if TYPE_CHECKING:
    from networks.spec import TableReader

LATERAL_RESOLUTION = 0.75
"""Default SUMO ``--lateral-resolution`` [m] of SUMO networks (as the built-in roads)."""
SEGMENT_LENGTH = 50.0
"""Default length [m] of the pieces an edge is cut into."""
UNMARKED_VERSION = "1"
"""Part of the cache key of :func:`unmarked_net`: changes with the rewrite's rules."""
SLIVER = 0.01
"""Half the width [m] below which a strip of a cut polygon is a numerical sliver, dropped."""
SLIVER_AREA = 1.0
"""Holes [m²] smaller than this in the union of routes' segments are gaps between polygons, filled."""
PEDESTRIAN_ONLY = "pedestrian"
"""``allow`` of a sidewalk lane: left out of the merged lane's width."""


def _run(cmd: list[str], cwd: Path, what: str) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=_sumo_env(Path(cmd[0])))
    if res.returncode != 0:
        raise RuntimeError(f"{what} failed: {' '.join(cmd)}\n{res.stderr[-2000:]}")
    return res


def unmarked_net(name: str, net_file: Path, cache_dir: Path | None = None) -> Path:
    """Rebuild ``net_file`` with each edge one lane of the edge's whole width; return the new ``.net.xml``.

    netconvert writes the network as plain XML (``--plain-output-prefix``); each ``<edge>`` then gets
    ``numLanes="1"`` and the sum of its lanes' widths (sidewalks left out), its ``<lane>`` elements and
    the connection and traffic-light files are dropped (their lane indices no longer exist), and
    netconvert builds the result with :data:`~networks.network.NETCONVERT_OPTIONS`. Cached by the hash of
    the input file, the options and netconvert's version.
    """
    netconvert = str(sumo_binary("netconvert"))
    data = Path(net_file).read_bytes()
    parts = [hashlib.sha256(data).hexdigest(), " ".join(NETCONVERT_OPTIONS), UNMARKED_VERSION,
             netconvert_version(netconvert)]  # fmt: skip
    widths = _edge_widths(Path(net_file))

    def make(tmp: Path) -> None:
        shutil.copy(net_file, tmp / "input.net.xml")
        _run([netconvert, "--sumo-net-file", "input.net.xml", "--plain-output-prefix", "plain",
              "--offset.disable-normalization", "true"], tmp, f"netconvert (plain output of {net_file})")  # fmt: skip
        tree = ET.parse(tmp / "plain.edg.xml")
        for e in tree.getroot().iter("edge"):
            w = widths.get(e.get("id", ""))
            for lane in list(e.findall("lane")):
                e.remove(lane)
            e.set("numLanes", "1")
            if w:
                e.set("width", f"{w:.3f}")
        tree.write(tmp / "unmarked.edg.xml")
        cmd = [netconvert, "-n", "plain.nod.xml", "-e", "unmarked.edg.xml"]
        if (tmp / "plain.typ.xml").exists():
            cmd += ["-t", "plain.typ.xml"]
        res = _run([*cmd, *NETCONVERT_OPTIONS, "-o", f"{name}.net.xml"], tmp, f"netconvert (unmarked {net_file})")
        (tmp / "netconvert.log").write_text(res.stdout + res.stderr)
        (tmp / "input.net.xml").unlink()

    return cached_dir(f"{name}-unmarked", parts, make, cache_dir) / f"{name}.net.xml"


def _edge_widths(net_file: Path) -> dict[str, float]:
    """Sum of each normal edge's lane widths [m], sidewalks (``allow="pedestrian"``) left out."""
    out = {}
    for _, e in ET.iterparse(net_file):
        if e.tag != "edge" or e.get("function") == "internal":
            continue
        lanes = [ln for ln in e.findall("lane") if ln.get("allow") != PEDESTRIAN_ONLY] or e.findall("lane")
        out[e.get("id", "")] = sum(float(ln.get("width", "3.2")) for ln in lanes)
        e.clear()
    return out


class RoadGraph:
    """A built SUMO network read with sumolib: edges, lanes, junction shapes and SUMO's router."""

    def __init__(self, net_file: Path) -> None:
        import sumolib

        self.net_file = Path(net_file)
        self.net = sumolib.net.readNet(str(net_file), withInternal=True)

    def has_edge(self, edge: str) -> bool:
        """True if ``edge`` is a normal (not internal) edge of the network."""
        return self.net.hasEdge(edge) and not self.net.getEdge(edge).isSpecial()

    def edge_ids(self) -> list[str]:
        """The normal edges' ids, sorted."""
        return sorted(e.getID() for e in self.net.getEdges(withInternal=False))

    def edge_hint(self) -> str:
        """A few of the edge ids, for error messages."""
        ids = self.edge_ids()
        return ", ".join(ids[:8]) + (f", ... ({len(ids)} edges)" if len(ids) > 8 else "")

    def route(self, a: str, b: str, vclass: str = "passenger") -> list[str] | None:
        """SUMO's shortest route (sumolib's router, by travel time) from edge ``a`` to ``b``; ``None``: none."""
        path, _ = self.net.getShortestPath(self.net.getEdge(a), self.net.getEdge(b), vClass=vclass)
        return None if path is None else [e.getID() for e in path]

    def connected(self, a: str, b: str) -> bool:
        """True if a vehicle can drive from the end of edge ``a`` onto edge ``b``."""
        return self.net.getEdge(b) in self.net.getEdge(a).getOutgoing()

    def edge_width(self, edge: str) -> float:
        """Width [m] of the edge's lanes together."""
        return sum(ln.getWidth() for ln in self.net.getEdge(edge).getLanes())

    def centre_line(self, edge: str) -> LineString:
        """The middle of the edge's lanes together, in its direction of travel."""
        lanes = self.net.getEdge(edge).getLanes()
        line = _clean(lanes[0].getShape())
        if len(lanes) == 1:
            return line
        shift = (self.edge_width(edge) - lanes[0].getWidth()) / 2  # lane 0 is the rightmost
        return _clean(list(line.offset_curve(shift).coords))

    def via(self, a: str, b: str) -> list[Any]:
        """The internal lanes from edge ``a`` to edge ``b`` (the connection of their middle lanes)."""
        e_a, e_b = self.net.getEdge(a), self.net.getEdge(b)
        cons = e_a.getOutgoing().get(e_b, [])
        if not cons:
            return []
        con = cons[len(cons) // 2]
        lanes, via = [], con.getViaLaneID()
        while via:
            lane = self.net.getLane(via)
            lanes.append(lane)
            outs = [o for o in lane.getOutgoing() if o.getToLane().getEdge() in (e_b, *[ln.getEdge() for ln in lanes])]
            nxt = outs[0] if outs else (lane.getOutgoing() or [None])[0]
            if nxt is None:
                break
            to = nxt.getToLane()
            via = nxt.getViaLaneID() or (to.getID() if to.getID().startswith(":") else "")
        return lanes

    def junction_shape(self, a: str) -> Polygon | None:
        """The shape of the junction at the end of edge ``a`` (``None`` when SUMO gives none)."""
        pts = self.net.getEdge(a).getToNode().getShape()
        if len(pts) < 3:
            return None
        poly = Polygon(pts)
        return poly if poly.is_valid else poly.buffer(0)

    def mouth(self, edge: str, at_end: bool, depth: float, side: float = 0.0) -> Polygon:
        """The band of ``edge`` from its end ``depth`` [m] on (``at_end``), or up to its start.

        ``side`` [m] wider on each side than the edge.
        """
        line = self.centre_line(edge)
        p = line.coords[-1] if at_end else line.coords[0]
        h = _heading(line, at_end)
        c, s = math.cos(h), math.sin(h)
        w = self.edge_width(edge) / 2 + side
        d0, d1 = (0.0, depth) if at_end else (-depth, 0.0)
        return Polygon([(p[0] + c * d + k * s * w, p[1] + s * d - k * c * w)
                        for d, k in ((d0, -1), (d1, -1), (d1, 1), (d0, 1))])  # fmt: skip

    def mouths(self, a: str, b: str, depth: float) -> list[Polygon]:
        """The other edges' ends at the junction from ``a`` to ``b``, each ``depth`` [m] into the junction.

        An incoming edge's band from its end forward, an outgoing one's from its start back, ``depth``
        wider on each side (the junction's rounded corners between two arms): the places where the
        other approaches' vehicles wait to enter and where they leave.
        """
        node = self.net.getEdge(a).getToNode()
        ends = [(e, True) for e in node.getIncoming()] + [(e, False) for e in node.getOutgoing()]
        return [self.mouth(e.getID(), at_end, depth, depth) for e, at_end in ends
                if e.getID() not in (a, b) and not e.isSpecial()]

    def fringe(self) -> tuple[list[str], list[str]]:
        """The edges where vehicles enter the network and those where they leave it.

        The fringe nodes are the dead ends (one neighbour), or without any the nodes on the convex hull of
        all nodes (a grid's outer ring); entries lead from a fringe node inwards, exits to one.
        """
        from shapely.geometry import MultiPoint, Point

        nodes = self.net.getNodes()

        def neighbours(node: Any) -> set[str]:
            return ({e.getFromNode().getID() for e in node.getIncoming()}
                    | {e.getToNode().getID() for e in node.getOutgoing()})  # fmt: skip

        fringe = {n.getID() for n in nodes if len(neighbours(n)) <= 1}
        if not fringe:
            hull = MultiPoint([n.getCoord()[:2] for n in nodes]).convex_hull.exterior
            fringe = {n.getID() for n in nodes if hull.distance(Point(n.getCoord()[:2])) < 1.0}
        edges = self.net.getEdges(withInternal=False)
        entries = sorted(e.getID() for e in edges
                         if e.getFromNode().getID() in fringe and e.getToNode().getID() not in fringe)  # fmt: skip
        exits = sorted(e.getID() for e in edges
                       if e.getToNode().getID() in fringe and e.getFromNode().getID() not in fringe)  # fmt: skip
        return entries, exits

    def spread_routes(self, first: tuple[str, ...], n: int) -> list[tuple[str, str]]:
        """``n`` AVs' (from, to): the first drives ``first``, the others enter at other fringe edges.

        The other entries in order of their bearing round the network's centre from the first's, taken
        evenly spaced; each AV takes, of the exits it reaches by a route at least half as long (in edges)
        as its longest, the k-th by turn (the heading change from its entry edge to the exit edge, right
        first): the AVs come from different approaches and make different movements. With fewer entries
        than AVs, entries repeat (the AVs queue on them).
        """
        entries, exits = self.fringe()
        pts = np.array([n.getCoord()[:2] for n in self.net.getNodes()])
        cx, cy = pts.mean(axis=0)

        def bearing(e: str) -> float:
            x, y = self.centre_line(e).coords[0]
            return math.atan2(y - cy, x - cx)

        b0 = bearing(first[0])
        others = sorted((e for e in entries if e != first[0]), key=lambda e: ((bearing(e) - b0) % (2 * math.pi), e))
        others = others or [first[0]]
        out = [(first[0], first[-1])]
        for k in range(1, n):
            a = others[(k * len(others)) // n % len(others)]
            h_in = _heading(self.centre_line(a), True)
            back = self.net.getEdge(a).getFromNode().getID()  # a U-turn back to the entry's own arm
            routes = {b: self.route(a, b) for b in exits if self.net.getEdge(b).getToNode().getID() != back}
            routes = {b: r for b, r in routes.items() if r is not None}
            if not routes:
                raise ValueError(f"edge {a!r}: no exit of the network is reachable from it")
            longest = max(len(r) for r in routes.values())
            far = [b for b, r in routes.items() if 2 * len(r) >= longest]
            turn = sorted(far, key=lambda b: (_wrap(_heading(self.centre_line(b), False) - h_in), b))
            out.append((a, turn[k % len(turn)]))
        return out

    def junction_id(self, a: str) -> str:
        """The id of the junction at the end of edge ``a``."""
        return self.net.getEdge(a).getToNode().getID()

    def drawing(self) -> tuple[list[Polygon], list[Polygon]]:
        """Every normal lane's area and every junction's shape (for plots)."""
        lanes = []
        for e in self.net.getEdges(withInternal=False):
            for ln in e.getLanes():
                line = _clean(ln.getShape())
                lanes.append(line.buffer(ln.getWidth() / 2, cap_style="flat"))
        junctions = []
        for n in self.net.getNodes():
            pts = n.getShape()
            if len(pts) >= 3:
                junctions.append(Polygon(pts).buffer(0))
        return lanes, junctions


def _clean(pts: list) -> LineString:
    """A polyline without repeated points."""
    out = [tuple(map(float, pts[0][:2]))]
    for p in pts[1:]:
        q = (float(p[0]), float(p[1]))
        if math.hypot(q[0] - out[-1][0], q[1] - out[-1][1]) > 1e-6:
            out.append(q)
    if len(out) < 2:
        out.append((out[0][0] + 1e-3, out[0][1]))
    return LineString(out)


def _wrap(a: float) -> float:
    """An angle in [-pi, pi) [rad]."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def _heading(line: LineString, at_end: bool) -> float:
    c = np.asarray(line.coords)
    a, b = (c[-2], c[-1]) if at_end else (c[0], c[1])
    return math.atan2(b[1] - a[1], b[0] - a[0])


def route_segments(
    graph: RoadGraph,
    route: list[str],
    segment_length: float = SEGMENT_LENGTH,
    vehicle: VehicleParams = AV_PARAMS,
) -> tuple[Segment, ...]:
    """Cut the AV's ``route`` into edge pieces and junction crossings (``Segment.kind``).

    Each edge is one band of its whole width along :meth:`RoadGraph.centre_line`, cut every
    ``segment_length`` [m] (an edge shorter than the AV is one piece). Between two edges a junction
    segment: the junction's shape united with the band of the internal lanes from one edge to the next
    (their width), entered at the incoming edge's exit pose and left at the outgoing edge's entry pose.
    Ids ``s0, s1, ...`` in driving order; ``extra`` holds ``edge`` or ``junction`` and ``from``/``to``.
    ``ValueError`` naming the edge if an edge is narrower than the AV plus its margins.
    """
    pieces: list[list[Segment]] = []
    for edge in route:
        line = graph.centre_line(edge)
        width = graph.edge_width(edge)
        try:
            segs = segment_road(line, width, seg_length=max(segment_length, vehicle.length),
                                av_length=min(vehicle.length, 0.999 * line.length), av_width=vehicle.width)  # fmt: skip
        except ValueError as e:
            raise ValueError(f"edge {edge!r}: {e}") from None
        pieces.append([replace(s, extra={**s.extra, "edge": edge}) for s in segs])
    out: list[Segment] = []

    def add(seg: Segment) -> None:
        out.append(replace(seg, id=f"s{len(out)}", index=len(out)))

    for i, edge in enumerate(route):
        if i > 0:
            prev, nxt = out[-1], pieces[i][0]
            add(_junction_segment(graph, route[i - 1], edge, prev.exit_pose, nxt.entry, prev.exit_width,
                                  nxt.exit_width, vehicle))  # fmt: skip
            # the edge's first piece starts where the junction ends: the same pose object
            pieces[i][0] = replace(nxt, entry=out[-1].exit_pose)
        for s in pieces[i]:
            add(s)
    return tuple(out)


def _junction_segment(
    graph: RoadGraph, a: str, b: str, entry: Pose, exit_pose: Pose, w_in: float, w_out: float,
    vehicle: VehicleParams = AV_PARAMS,
) -> Segment:
    """The crossing from edge ``a`` onto edge ``b``: junction shape plus the internal lanes' band.

    The other edges' mouths (:meth:`RoadGraph.mouths`, one ``vehicle`` length deep) are left out.
    """
    pts = [(entry.x, entry.y)]
    for lane in graph.via(a, b):
        pts += [tuple(map(float, p[:2])) for p in lane.getShape()]
    pts.append((exit_pose.x, exit_pose.y))
    path = _clean(pts)
    width = max(w_in, w_out)
    parts = [path.buffer(width / 2, cap_style="flat", join_style="round")]
    # the entry and exit edges as straight caps, so the polygon's sides meet the edges' sides there
    for p, w in ((entry, w_in), (exit_pose, w_out)):
        c, s = math.cos(p.h), math.sin(p.h)
        nx, ny = -s * w / 2, c * w / 2
        ex, ey = 0.5 * c, 0.5 * s
        corners = [(p.x + nx - ex, p.y + ny - ey), (p.x + nx + ex, p.y + ny + ey),
                   (p.x - nx + ex, p.y - ny + ey), (p.x - nx - ex, p.y - ny - ey)]  # fmt: skip
        parts.append(Polygon(corners))
    shape = graph.junction_shape(a)
    if shape is not None:
        # the junction without the other approaches' mouths (their waiting and leaving places), so the
        # AV is in its exit edge's band before it leaves the polygon; its own mouths and path band stay
        d = vehicle.length
        own = [graph.mouth(a, True, d), graph.mouth(b, False, d)]
        rest = shape.difference(unary_union(graph.mouths(a, b, d)))
        parts.append(rest.buffer(-SLIVER, join_style="mitre").buffer(SLIVER, join_style="mitre"))  # no slivers
        parts += [shape.intersection(m) for m in own]
    # closed: the parts touch along lines (own mouths against the rest), which must not leave cracks
    poly = unary_union(parts).buffer(SLIVER, join_style="mitre").buffer(-SLIVER, join_style="mitre")
    # cut away what lies behind the entry edge and beyond the exit edge: the edges' own segments are there
    for p, sign in ((entry, -1.0), (exit_pose, 1.0)):
        c, s = math.cos(p.h), math.sin(p.h)
        big = 1e3
        half = Polygon([(p.x - s * big, p.y + c * big), (p.x + s * big, p.y - c * big),
                        (p.x + s * big + sign * c * big, p.y - c * big + sign * s * big),
                        (p.x - s * big + sign * c * big, p.y + c * big + sign * s * big)])  # fmt: skip
        cut = poly.difference(half)
        if not cut.is_empty:
            poly = cut
    if poly.geom_type != "Polygon":
        polys = sorted(getattr(poly, "geoms", [poly]), key=lambda g: -g.area)
        poly = polys[0] if polys and polys[0].geom_type == "Polygon" else Polygon(path.buffer(width / 2).exterior)
    poly = Polygon(poly.exterior).simplify(1e-3, preserve_topology=True)
    return Segment(
        id="",
        index=0,
        polygon=poly,
        entry=entry,
        exit_pose=exit_pose,
        exit_width=w_out,
        extra={"junction": graph.junction_id(a), "from": a, "to": b},
        kind="junction",
    )


@dataclass(frozen=True)
class RandomTrips:
    """Background demand by SUMO's ``randomTrips.py``: a trip every ``period`` [s] between random edges."""

    period: float
    """Mean time between two departures [s]."""
    types: tuple[str, ...] = ("car",)
    """Human types, drawn at random per trip."""
    begin: float = 0.0
    """First departure [s]."""
    end: float = 3600.0
    """Last departure [s]."""
    fringe_factor: float = 1.0
    """``--fringe-factor``: how much more often trips start and end at the network's fringe."""
    min_distance: float = 0.0
    """``--min-distance`` [m] between a trip's origin and destination."""


def random_trip_lines(net_file: Path, trips: RandomTrips, seed: int, tmp: Path) -> list[tuple[float, str]]:
    """Run ``randomTrips.py`` (seeded by ``seed``, validated by duarouter) and return its trips as route-file rows.

    Every trip gets a type of ``trips.types`` drawn by a generator seeded with ``seed``.
    """
    import sumo

    script = Path(sumo.SUMO_HOME) / "tools" / "randomTrips.py"
    tmp.mkdir(parents=True, exist_ok=True)
    out = tmp / "random.trips.xml"
    cmd = [sys.executable, str(script), "-n", str(net_file), "-o", str(out), "--seed", str(seed),
           "-b", f"{trips.begin:g}", "-e", f"{trips.end:g}", "-p", f"{trips.period:g}", "--validate",
           "--fringe-factor", f"{trips.fringe_factor:g}", "--min-distance", f"{trips.min_distance:g}",
           "--prefix", "rt", "--vclass", "passenger"]  # fmt: skip
    env = _sumo_env(sumo_binary("duarouter"))
    env["SUMO_HOME"] = sumo.SUMO_HOME
    res = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, env=env)
    if res.returncode != 0 or not out.exists():
        raise RuntimeError(f"randomTrips.py failed: {' '.join(cmd)}\n{res.stderr[-2000:]}")
    rng = np.random.default_rng(seed)
    rows = []
    for t in ET.parse(out).getroot():
        if t.tag not in ("trip", "vehicle"):
            continue
        kind = trips.types[int(rng.integers(len(trips.types)))]
        depart = float(t.get("depart", "0"))
        if t.tag == "trip":
            where = f'from="{t.get("from")}" to="{t.get("to")}"'
            body = "/>"
        else:
            route = t.find("route")
            edges = route.get("edges", "") if route is not None else ""
            where, body = "", f'>\n        <route edges="{edges}"/>\n    </vehicle>'
        tag = t.tag
        rows.append((depart, f'    <{tag} id="{t.get("id")}" type="{kind}" depart="{depart:.2f}" {where}'
                             f' departLane="best" departPosLat="random" departSpeed="max"{body}'))  # fmt: skip
    return rows


def sumo_network(
    name: str,
    net_file: Path,
    route: list[str],
    *,
    description: str = "",
    lateral_resolution: float = LATERAL_RESOLUTION,
    segment_length: float = SEGMENT_LENGTH,
    routes: dict[str, tuple[str, str]] | None = None,
    random_trips: RandomTrips | None = None,
    vehicle: VehicleParams = AV_PARAMS,
    graph: RoadGraph | None = None,
) -> Network:
    """Make the place of a built ``net_file`` whose AV drives ``route`` (edge ids, consecutive).

    The AV's boundary is its route's segments together (:func:`route_segments`); ``routes`` names
    origin/destination edge pairs for flows (``Network.flows_from_to``).
    """
    graph = graph or RoadGraph(net_file)
    segments = route_segments(graph, route, segment_length, vehicle)
    boundary = unary_union([s.polygon for s in segments]).buffer(1e-6)
    if boundary.geom_type != "Polygon":
        boundary = max(boundary.geoms, key=lambda g: g.area)
    boundary = Polygon(boundary.exterior)
    n_j = sum(s.kind == "junction" for s in segments)
    return Network(
        name=name,
        description=description or f"SUMO network {Path(net_file).name}: the AV's route crosses {n_j} junctions",
        kind="road",
        boundary=boundary,
        lot=None,
        segments=segments,
        av_route=tuple(route),
        lateral_resolution=lateral_resolution,
        flows_from_to=dict(routes or {}),
        source=NetSource((), ()),
        prebuilt=BuiltNetwork(Path(net_file), (), lateral_resolution),
        graph=graph,
        random_trips=random_trips,
        segment_length=segment_length,
    )


def with_av_routes(net: Network, routes: dict[str, list[str]], vehicle: VehicleParams = AV_PARAMS) -> Network:
    """``net`` with AVs' own routes (AV id → edges, consecutive): each cut into its own segments.

    The network's boundary becomes every route's segments together; AVs not in ``routes`` keep
    ``net.segments``. ``ValueError`` naming the edge if an edge is narrower than the AV plus its margins.
    """
    if not routes:
        return net
    length = net.segment_length or SEGMENT_LENGTH
    segs = {a: route_segments(net.graph, list(r), length, vehicle) for a, r in routes.items()}
    parts = [net.boundary] + [s.polygon for ss in segs.values() for s in ss]
    union = unary_union(parts).buffer(1e-6)
    # slivers between neighbouring polygons filled; blocks that routes ring stay holes (no road there)
    polys = [Polygon(g.exterior, [h for h in g.interiors if Polygon(h).area > SLIVER_AREA])
             for g in getattr(union, "geoms", [union])]
    boundary = polys[0] if len(polys) == 1 else MultiPolygon(polys)
    return replace(net, boundary=boundary, av_routes={a: tuple(r) for a, r in routes.items()}, av_segments=segs)


@functools.cache
def _graph(net_file: str, mtime: float) -> RoadGraph:
    return RoadGraph(Path(net_file))


def graph_of(net_file: Path) -> RoadGraph:
    """A :class:`RoadGraph` of ``net_file``, read once per file version."""
    return _graph(str(net_file), Path(net_file).stat().st_mtime)


def av_route(r: TableReader, graph: RoadGraph) -> list[str]:
    """The AV's route of a table: ``route = [...]`` (checked edge by edge) or ``from``/``to`` (SUMO's router)."""
    if "route" in r.table:
        if "from" in r.table or "to" in r.table:
            raise r.fail("route", r.table["route"], "either route or from/to, not both")
        edges = r.get("route", list, expected="a list of edge ids")
        if not edges or not all(isinstance(e, str) for e in edges):
            raise r.fail("route", edges, "a non-empty list of edge ids")
        for i, e in enumerate(edges):
            if not graph.has_edge(e):
                raise r.fail(f"route[{i}]", e, f"an edge of the network ({graph.edge_hint()})")
            if i and not graph.connected(edges[i - 1], e):
                raise r.fail(f"route[{i}]", e, f"an edge reachable from the end of {edges[i - 1]!r}")
        return list(edges)
    a, b = r.get("from", str, expected="the AV's first edge"), r.get("to", str, expected="the AV's last edge")
    for key, e in (("from", a), ("to", b)):
        if not graph.has_edge(e):
            raise r.fail(key, e, f"an edge of the network ({graph.edge_hint()})")
    path = graph.route(a, b)
    if path is None:
        raise r.fail("to", b, f"an edge SUMO's router reaches from {a!r} (there is no route)")
    return path


def named_routes(r: TableReader, graph: RoadGraph) -> dict[str, tuple[str, str]]:
    """``routes = { name = [from, to], ... }`` of a table, each edge checked."""
    raw = r.get("routes", dict, {}, expected="a table of name = [from_edge, to_edge]")
    out = {}
    for k, v in raw.items():
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(e, str) for e in v)):
            raise r.fail(f"routes.{k}", v, "[from_edge, to_edge]")
        for e in v:
            if not graph.has_edge(e):
                raise r.fail(f"routes.{k}", v, f"edges of the network ({graph.edge_hint()})")
        if graph.route(*v) is None:
            raise r.fail(f"routes.{k}", v, "two edges with a route between them")
        out[k] = (v[0], v[1])
    return out


def random_trips_of(r: TableReader) -> RandomTrips | None:
    """The ``random_trips`` sub-table (period, types, begin, end, fringe_factor, min_distance), if any."""
    from networks.spec import TableReader

    if "random_trips" not in r.table:
        return None
    raw = r.get("random_trips", dict, expected="a table {period, types, ...}")
    t = TableReader(r.source, raw, "random_trips.")
    t.unknown({"period", "types", "begin", "end", "fringe_factor", "min_distance"})
    types = t.get("types", list, ["car"], expected=f"a list of {', '.join(HUMAN_TYPES)}")
    if not types or not all(isinstance(k, str) and k in HUMAN_TYPES for k in types):
        raise t.fail("types", types, f"a non-empty list of {', '.join(HUMAN_TYPES)}")
    begin = t.number("begin", 0.0, at_least=0.0, expected="a time [s] >= 0")
    end = t.number("end", 3600.0, above=begin, expected=f"a time [s] after begin ({begin:g})")
    return RandomTrips(
        t.number("period", expected="the time between departures [s], a positive number"),
        tuple(types),
        begin,
        end,
        t.number("fringe_factor", 1.0, at_least=1.0, expected="a number >= 1"),
        t.number("min_distance", 0.0, at_least=0.0, expected="a distance [m] >= 0"),
    )


def sumo_from_table(r: TableReader, name: str, description: str, base: Path, vehicle: VehicleParams) -> Network:
    """``kind = "sumo"``: net_file (relative to the scenario), unmarked, lateral_resolution, the AV's route."""
    r.unknown({"kind", "name", "description", "net_file", "unmarked", "lateral_resolution", "segment_length",
               "from", "to", "route", "routes", "random_trips"})  # fmt: skip
    rel = r.get("net_file", str, expected="a SUMO .net.xml file, relative to the scenario file")
    path = base / rel
    try:
        found = path.is_file()
    except OSError:
        found = False
    if not found:
        raise r.fail("net_file", rel, f"an existing SUMO .net.xml file (looked for {path})")
    unmarked = r.get("unmarked", bool, True)
    lat = r.number("lateral_resolution", LATERAL_RESOLUTION, expected="a sublane width [m], a positive number")
    seg = r.number("segment_length", SEGMENT_LENGTH, at_least=vehicle.length,
                   expected=f"a length [m] >= {vehicle.length:g} (the AV's length)")  # fmt: skip
    try:
        ET.parse(path).getroot()
    except (ET.ParseError, OSError) as e:
        raise r.fail("net_file", rel, f"a SUMO .net.xml file ({e})") from None
    try:
        built = unmarked_net(name, path) if unmarked else path.resolve()
    except RuntimeError as e:
        raise r.fail("net_file", rel, f"a network netconvert can read ({str(e).splitlines()[-1][:200]})") from None
    graph = graph_of(built)
    route = av_route(r, graph)
    routes = named_routes(r, graph)
    trips = random_trips_of(r)
    try:
        return sumo_network(name, built, route, description=description, lateral_resolution=lat,
                            segment_length=seg, routes=routes, random_trips=trips, vehicle=vehicle,
                            graph=graph)  # fmt: skip
    except ValueError as e:
        need = vehicle.width + 2 * LATERAL_MARGIN
        raise UserError(f"{r.source}: [network]: the AV's route: {e} (needs {need:g} m)") from None


__all__ = ["RandomTrips", "RoadGraph", "random_trip_lines", "route_segments", "sumo_network", "unmarked_net",
           "with_av_routes"]
