"""A network definition (geometry + SUMO plain-XML source) and its cached netconvert build.

Frame: SUMO network coordinates = ENU, metres. netconvert runs with ``--offset.disable-normalization`` so
the ``.net.xml`` coordinates equal the numbers in :mod:`networks.geometry`.

Over 400 lines: the definition, its plain-XML source and its cached build change together (the cache key
is the source's content).
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal
from xml.sax.saxutils import quoteattr

from shapely.geometry import LineString, Polygon

from networks.geometry import Lot, Segment, Spot

if TYPE_CHECKING:
    from networks.sumonet import RandomTrips, RoadGraph

NETCONVERT_OPTIONS: tuple[str, ...] = (
    "--offset.disable-normalization",
    "true",
    "--no-turnarounds",
    "true",
)
"""Options of every build: keep our coordinates, and no U-turn links at the road's joints."""
CACHE_ENV = "COSIM_CACHE"
"""Environment variable naming the cache root (default ``~/.cache/cosim/networks``)."""


@dataclass(frozen=True)
class PlainNode:
    """A ``<node>`` of the plain-XML source."""

    id: str
    x: float
    """[m]"""
    y: float
    """[m]"""
    type: str = "priority"
    """netconvert node type."""


@dataclass(frozen=True)
class PlainEdge:
    """A one-lane ``<edge>`` of the plain-XML source."""

    id: str
    from_node: str
    to_node: str
    width: float
    """Lane width [m]."""
    speed: float
    """Speed limit [m/s]."""
    spread_type: Literal["right", "center"] = "right"
    """``right``: the lane lies right of the node line (two-way roads); ``center``: on it."""
    shape: tuple[tuple[float, float], ...] = ()
    """Points between the end nodes [m] (curves); empty: a straight edge."""
    bidi: bool = False
    """Shares its lane's geometry with the reverse edge (SUMO ``bidi``: one carriageway both ways)."""
    priority: int | None = None
    """netconvert edge ``priority`` (a junction's main road); ``None``: netconvert's default."""


@dataclass(frozen=True)
class ParkingSpace:
    """A ``<parkingArea>`` with exactly one ``<space>``: one per spot, so a parked car picks its spot.

    SUMO puts a parked vehicle's front bumper at ``(x, y)`` and faces it ``angle - 90`` degrees
    counter-clockwise from east (measured with SUMO 1.28: ``angle`` 0 faces south, 90 east), i.e.
    ``angle = degrees(h) + 90`` for an ENU heading ``h``; this is not the compass angle SUMO uses elsewhere.
    """

    id: str
    lane: str
    start_pos: float
    """Start of the access stretch on ``lane`` [m]."""
    end_pos: float
    """End of the access stretch [m]: where a vehicle is inserted before it jumps into the space."""
    x: float
    """Front bumper of the parked vehicle [m]."""
    y: float
    """[m]"""
    angle: float
    """SUMO space angle [deg], see the class docstring."""
    width: float
    """Drawn width [m]."""
    length: float
    """Drawn length from the front bumper backwards [m]."""


@dataclass(frozen=True)
class RoadsideSpot:
    """A place on a road's shoulder where a parked car stands on the lane (an obstacle, not off-road).

    SUMO writes it as a stop on ``lane`` at ``pos`` with lateral offset ``pos_lat`` (sublane model).
    """

    spot: Spot
    """Footprint and id (``Parked(spot.id)`` on the road) [m]."""
    lane: str
    """SUMO lane id."""
    pos: float
    """Lane position of the parked car's centre [m]."""
    pos_lat: float
    """Lateral offset of its centre from the lane's centre line, positive left [m]."""


@dataclass(frozen=True)
class Rerouter:
    """A SUMO ``<rerouter>`` with ``<parkingAreaReroute>`` on ``edge``.

    A vehicle entering ``edge`` whose parking area is full is sent to a free one of ``areas`` (how the
    visitors of a busy lot find free spaces).
    """

    id: str
    edge: str
    areas: tuple[str, ...]


@dataclass(frozen=True)
class Visit:
    """What a flow on a visiting route does: park in one free space of ``areas``, stay, leave."""

    areas: tuple[str, ...]
    """``parkingArea`` ids the visitors may use; the first free one at writing time is the target, the
    rerouter on the entry edge redirects to another free one if it is taken."""
    duration: float
    """Default parking duration [s] (``Flow.park_s`` overrides)."""
    edges: tuple[str, ...] = ()
    """The visitors' route: entry road, aisle, exit road."""


@dataclass(frozen=True)
class NetSource:
    """The source of a SUMO network: plain-XML nodes and edges, plus parking areas and rerouters."""

    nodes: tuple[PlainNode, ...]
    edges: tuple[PlainEdge, ...]
    parking: tuple[ParkingSpace, ...] = ()
    rerouters: tuple[Rerouter, ...] = ()

    def nod_xml(self) -> str:
        """Return the ``.nod.xml`` text."""
        rows = [f'    <node id="{n.id}" x="{n.x:.3f}" y="{n.y:.3f}" type="{n.type}"/>' for n in self.nodes]
        return "<nodes>\n" + "\n".join(rows) + "\n</nodes>\n"

    def edg_xml(self) -> str:
        """Return the ``.edg.xml`` text (one lane per edge)."""
        rows = []
        for e in self.edges:
            shape = ""
            if e.shape:
                ends = {n.id: (n.x, n.y) for n in self.nodes if n.id in (e.from_node, e.to_node)}
                pts = [ends[e.from_node], *e.shape, ends[e.to_node]]
                shape = ' shape="' + " ".join(f"{x:.3f},{y:.3f}" for x, y in pts) + '"'
            bidi = ' bidi="true"' if e.bidi else ""
            if e.priority is not None:
                bidi += f' priority="{e.priority}"'
            rows.append(
                f'    <edge id="{e.id}" from="{e.from_node}" to="{e.to_node}" numLanes="1" speed="{e.speed:.3f}"'
                f' spreadType="{e.spread_type}"{shape}{bidi}>\n        <lane index="0" width="{e.width:.3f}"/>\n'
                "    </edge>"
            )
        return "<edges>\n" + "\n".join(rows) + "\n</edges>\n"

    def add_xml(self) -> str | None:
        """Return the additional file with the parking areas and rerouters, or ``None`` without any."""
        if not self.parking and not self.rerouters:
            return None
        rows = []
        for p in self.parking:
            rows.append(
                f'    <parkingArea id={quoteattr(p.id)} lane="{p.lane}" startPos="{p.start_pos:.3f}"'
                f' endPos="{p.end_pos:.3f}" roadsideCapacity="0">\n'
                f'        <space x="{p.x:.3f}" y="{p.y:.3f}" angle="{p.angle:.3f}" width="{p.width:.3f}"'
                f' length="{p.length:.3f}"/>\n    </parkingArea>'
            )
        for r in self.rerouters:
            areas = "".join(f'\n            <parkingAreaReroute id={quoteattr(a)} visible="true"/>' for a in r.areas)
            rows.append(
                f"    <rerouter id={quoteattr(r.id)} edges={quoteattr(r.edge)}>\n"
                f'        <interval begin="0" end="1e9">{areas}\n        </interval>\n    </rerouter>'
            )
        return "<additional>\n" + "\n".join(rows) + "\n</additional>\n"


@dataclass(frozen=True)
class BuiltNetwork:
    """The files of a built network, ready for ``sumo``/``sumo-gui``/``netedit``."""

    net_file: Path
    additional_files: tuple[Path, ...] = ()
    lateral_resolution: float | None = None
    """SUMO ``--lateral-resolution`` [m], ``None``: no sublane model."""

    def sumo_args(self) -> list[str]:
        """Return the network arguments of a SUMO command line (no step length, no routes)."""
        args = ["-n", str(self.net_file)]
        if self.additional_files:
            args += ["--additional-files", ",".join(str(p) for p in self.additional_files)]
        if self.lateral_resolution is not None:
            args += ["--lateral-resolution", f"{self.lateral_resolution:g}"]
        return args


@dataclass(frozen=True)
class Network:
    """A built-in or user network: geometry for the controllers, source for SUMO."""

    name: str
    description: str
    """One line."""
    kind: Literal["lot", "road"]
    boundary: Polygon
    """Whole drivable area (lot walls / road carriageway) [m]."""
    lot: Lot | None
    """The lot for ``kind == "lot"``."""
    segments: tuple[Segment, ...]
    """For ``kind == "road"``: consecutive pieces of the AV's direction of travel."""
    av_route: tuple[str, ...]
    """SUMO edge ids to insert the AV on (it is then moved with ``moveToXY`` anywhere)."""
    lateral_resolution: float | None
    """SUMO ``--lateral-resolution`` [m] (sublane model) for roads, ``None`` for lots."""
    flows_from_to: dict[str, tuple[str, str]]
    """Named origin/destination edge pairs for demand."""
    source: NetSource = field(repr=False)
    """The SUMO source this network is built from."""
    reference_line: LineString | None = field(default=None, repr=False)
    """Roads: the line the road frame ``(s, d)`` is measured against (:mod:`cosim.core.frames`), in the AV's
    direction of travel; ``None`` for lots."""
    roadside: tuple[RoadsideSpot, ...] = ()
    """Roads: shoulder places for ``Parked`` cars (ids ``P0, P1, ...``)."""
    visits: dict[str, Visit] = field(default_factory=dict)
    """Routes (keys of ``flows_from_to``) whose vehicles park in the lot and leave (busy lots)."""
    depart_pos_lat: str = "random"
    """SUMO ``departPosLat`` of the flows: ``right`` on a carriageway shared by both directions, so a new
    vehicle does not appear in front of oncoming traffic."""
    prebuilt: BuiltNetwork | None = None
    """SUMO networks: the ``.net.xml`` already built (cached); :meth:`build` returns it."""
    graph: RoadGraph | None = field(default=None, repr=False, compare=False)
    """SUMO networks: edges, junctions and SUMO's router (flows between edges are checked against it)."""
    random_trips: RandomTrips | None = None
    """SUMO networks: background demand by ``randomTrips.py`` (written by ``write_routes``)."""
    segment_length: float | None = None
    """SUMO networks: the length [m] edges are cut into (:func:`networks.sumonet.route_segments`)."""
    av_routes: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """SUMO networks: AV id → its own route (``[[av]]`` ``route`` or ``from``/``to``); others drive ``av_route``."""
    av_segments: dict[str, tuple[Segment, ...]] = field(default_factory=dict, repr=False)
    """AV id → the segments of its own route (:attr:`av_routes`); others drive :attr:`segments`."""

    def segments_of(self, av_id: str) -> tuple[Segment, ...]:
        """The segments AV ``av_id`` drives: those of its own route, or the network's :attr:`segments`."""
        return self.av_segments.get(av_id, self.segments)

    def route_of(self, av_id: str) -> tuple[str, ...]:
        """The SUMO edges AV ``av_id`` is inserted on: its own route, or :attr:`av_route`."""
        return self.av_routes.get(av_id, self.av_route)

    def roadside_spot(self, spot_id: str) -> RoadsideSpot:
        """Return the shoulder place ``spot_id``; ``KeyError`` naming the known ones otherwise."""
        for r in self.roadside:
            if r.spot.id == spot_id:
                return r
        raise KeyError(
            f"network {self.name!r} has no roadside spot {spot_id!r}; spots: {[r.spot.id for r in self.roadside]}"
        )

    def parking_area(self, spot_id: str) -> str:
        """Return the SUMO ``parkingArea`` id of a spot; ``KeyError`` if the network has no such spot."""
        if self.lot is None:
            raise KeyError(f"network {self.name!r} is a road and has no parking spots")
        self.lot.spot(spot_id)
        return parking_area_id(spot_id)

    def build(self, cache_dir: Path | None = None) -> BuiltNetwork:
        """Build (or reuse) the SUMO files of this network.

        The build directory is ``<cache>/<name>-<hash>`` with the hash over the generated plain XML, the
        netconvert options and the netconvert version, so a changed source builds afresh and an unchanged
        one reuses the files. ``cache_dir`` defaults to ``$COSIM_CACHE`` or ``~/.cache/cosim/networks``.
        """
        if self.prebuilt is not None:
            return self.prebuilt
        nod, edg, add = self.source.nod_xml(), self.source.edg_xml(), self.source.add_xml()
        netconvert = sumo_binary("netconvert")
        parts = [nod, edg, add or "", " ".join(NETCONVERT_OPTIONS), netconvert_version(str(netconvert))]

        def make(tmp: Path) -> None:
            (tmp / f"{self.name}.nod.xml").write_text(nod)
            (tmp / f"{self.name}.edg.xml").write_text(edg)
            if add is not None:
                (tmp / f"{self.name}.add.xml").write_text(add)
            cmd = [
                str(netconvert),
                "-n", f"{self.name}.nod.xml",
                "-e", f"{self.name}.edg.xml",
                *NETCONVERT_OPTIONS,
                "-o", f"{self.name}.net.xml",
            ]  # fmt: skip
            res = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, env=_sumo_env(netconvert))
            if res.returncode != 0:
                msg = f"netconvert failed for network {self.name!r}: {' '.join(cmd)}\n{res.stderr}"
                raise RuntimeError(msg)
            (tmp / "netconvert.log").write_text(res.stdout + res.stderr)

        out = cached_dir(self.name, parts, make, cache_dir)
        return BuiltNetwork(
            out / f"{self.name}.net.xml",
            (out / f"{self.name}.add.xml",) if add is not None else (),
            self.lateral_resolution,
        )


def cached_dir(name: str, key_parts: list[str], make: Callable[[Path], None], cache_dir: Path | None = None) -> Path:
    """Return ``<cache>/<name>-<hash of key_parts>``, made by ``make(tmp_dir)`` once.

    ``make`` fills a fresh temporary folder that is then renamed into place, so a reader never sees a half
    build and concurrent builders of the same key agree (their files are identical). ``cache_dir`` defaults
    to ``$COSIM_CACHE`` or ``~/.cache/cosim/networks``.
    """
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = hashlib.sha256("\0".join(key_parts).encode()).hexdigest()[:16]
    out = root / f"{name}-{key}"
    if (out / "BUILT").exists():
        return out
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=root))
    try:
        make(tmp)
        (tmp / "BUILT").write_text("\n".join(key_parts[-2:]) + "\n")
        if out.exists() and not (out / "BUILT").exists():
            # Left over by a build that died before it finished: move it aside, then drop it.
            stale = Path(tempfile.mkdtemp(prefix=f".stale-{name}-", dir=root))
            out.rename(stale / "old")
            shutil.rmtree(stale, ignore_errors=True)
        try:
            tmp.rename(out)
        except OSError:
            # Another process built the same key meanwhile; its files are identical.
            if not (out / "BUILT").exists():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def parking_area_id(spot_id: str) -> str:
    """Return the SUMO ``parkingArea`` id of the spot ``spot_id``."""
    return f"pa_{spot_id}"


def default_cache_dir() -> Path:
    """Return ``$COSIM_CACHE`` or ``~/.cache/cosim/networks``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path.home() / ".cache" / "cosim" / "networks"


def sumo_binary(name: str) -> Path:
    """Return the path of a SUMO tool (``netconvert``, ``sumo``, ``sumo-gui``).

    Looks in the ``eclipse-sumo`` package, then ``$SUMO_HOME/bin``, then ``PATH``.
    """
    candidates = []
    try:
        import sumo  # the eclipse-sumo wheel

        candidates.append(Path(sumo.SUMO_HOME) / "bin" / name)
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        candidates.append(Path(os.environ["SUMO_HOME"]) / "bin" / name)
    for c in candidates:
        if c.exists():
            return c
    found = shutil.which(name)
    if found:
        return Path(found)
    raise FileNotFoundError(
        f"SUMO's {name} not found (looked in the eclipse-sumo package, $SUMO_HOME/bin and PATH); "
        "install it with `pip install eclipse-sumo`"
    )


def _sumo_env(binary: Path) -> dict[str, str]:
    # SUMO tools warn (and skip XML validation) without SUMO_HOME; the binary's parent's parent is it.
    env = dict(os.environ)
    env.setdefault("SUMO_HOME", str(binary.parent.parent))
    return env


@functools.cache
def netconvert_version(netconvert: str) -> str:
    """Return the first line of ``netconvert --version`` (part of the cache key)."""
    res = subprocess.run([netconvert, "--version"], capture_output=True, text=True, check=True)
    return res.stdout.splitlines()[0].strip()
