"""Scenario files (TOML): network, AVs and their goals, parked cars, human demand, seed, step length.

Over 400 lines: the file format (:func:`parse`) and its consistency with the network (:func:`validate`)
stay together, so every rule a scenario must follow is in one module.

Built-in names (``cosim scenarios``) resolve to the files shipped in ``networks/scenarios/``; any other
argument is a path. Every mistake is reported as :class:`UserError` naming the file, the field, the
value and what was expected.

Example::

    name = "parking-6x4"
    description = "Fig. 7a/8a: 6 spots, 4 cars; 2 AVs drive to their spots, 2 stay parked"
    network = "parking-6x4"
    seed = 1
    step_length = 0.1    # [s]
    steps = 600          # time limit, in steps

    [[av]]
    id = "av0"
    goal = "B1"          # a spot id, or "exit" on a road (drive every segment to the end)
    start = "random"     # or { x = 5.0, y = 9.5, h = 0.0, speed = 1.0 }
    direction = "either" # in the spot: "either" way, "forward" (nose-in) or "reverse" (tail-in)

    [[parked]]
    spot = "B0"

    [[flow]]
    type = "car"         # car | truck | motorcycle | bicycle
    route = "east"
    vehs_per_hour = 600
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from cosim.core import checks
from cosim.core.bus import DIRECTIONS
from cosim.core.checks import tomllib  # noqa: F401  (re-exported: replays and tests parse recorded TOML)
from cosim.core.dynamics import VehicleParams
from cosim.core.errors import UserError
from cosim.core.mismatch import MISMATCH_FIELDS, Mismatch
from networks.demand import Flow, Parked, flow_problem

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "networks" / "scenarios"
"""Where the built-in scenario files live."""
HUMAN_TYPES = ("car", "truck", "motorcycle", "bicycle")
"""The human vehicle types of flows and parked cars (``networks.demand.HUMAN_TYPES``)."""


@dataclass(frozen=True)
class StartPose:
    """A fixed start: centre position [m], heading [rad], signed speed [m/s]."""

    x: float
    y: float
    h: float
    speed: float = 0.0


@dataclass(frozen=True)
class AVSpec:
    """One AV of a scenario."""

    id: str
    goal: str
    """A spot id of the lot, or ``exit`` (a road: every segment to the end)."""
    start: StartPose | None = None
    """None: random inside the lot (paper Fig. 8), or the road's entry."""
    plant: Mismatch | None = None
    """Its plant mismatch (``[av.plant]`` over ``[plant]``); None: the scenario's :attr:`Scenario.plant`."""
    direction: str = "either"
    """How it ends in its spot: ``either`` way, ``forward`` (nose-in) or ``reverse`` (tail-in)."""
    route: tuple[str, ...] = ()
    """SUMO networks: its own route (edge ids); empty: ``from``/``to``, or the ``[network]``'s route."""
    ends: tuple[str, str] | None = None
    """SUMO networks: its own first and last edge (``from``, ``to``; SUMO's router finds the route between)."""


@dataclass(frozen=True)
class Scenario:
    """A resolved, validated scenario."""

    name: str
    description: str
    network: str | dict
    """A built-in network name, or a ``[network]`` table (:func:`networks.resolve` builds either)."""
    seed: int
    step_length: float
    """SUMO step and control period [s]."""
    steps: int
    """Time limit in steps."""
    avs: tuple[AVSpec, ...]
    parked: tuple[Parked, ...] = ()
    flows: tuple[Flow, ...] = ()
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    """The AVs' physical parameters."""
    process_noise: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    """Std of the plant's additive state noise on ``[x, y, vx, vy, h]`` ("slippery" runs); 0 = none."""
    plant: Mismatch = field(default_factory=Mismatch)
    """Every AV's plant mismatch (``[plant]``), never told to the controllers; the default is nominal."""
    route_files: tuple[str, ...] = ()
    """Extra SUMO route files loaded after the generated demand (absolute, resolved against the file)."""
    source: str = ""
    """The file it was read from."""


def builtin_scenarios() -> dict[str, Path]:
    """Built-in scenario names → files."""
    return {p.stem: p for p in sorted(SCENARIO_DIR.glob("*.toml"))}


def resolve(name_or_path: str) -> Path:
    """The file of a built-in scenario name, or the given path if it exists."""
    builtins = builtin_scenarios()
    if name_or_path in builtins:
        return builtins[name_or_path]
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.is_dir():
        raise UserError(f"{name_or_path}: a folder; expected a scenario TOML file or a built-in scenario name")
    raise UserError(
        f"{name_or_path}: no such scenario file, and not a built-in scenario (built-ins: {', '.join(builtins)})"
    )


class _Reader:
    """Typed field access that names file, field, value and expectation on error."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, fld: str, value: Any, expected: str) -> UserError:
        return UserError(f"{self.source}: field '{fld}' = {checks.shown(value)}: expected {expected}")

    def get(self, d: dict, key: str, kind: type | tuple, where: str, default: Any = ..., expected: str = "") -> Any:
        fld = f"{where}{key}"
        if key not in d:
            if default is ...:
                raise UserError(f"{self.source}: missing field '{fld}' ({expected or _name(kind)})")
            return default
        v = d[key]
        if kind is float and isinstance(v, int) and not isinstance(v, bool):
            if abs(v) > sys.float_info.max:
                raise self.fail(fld, v, expected or "a finite number")
            v = float(v)
        if isinstance(v, bool) and kind is not bool or not isinstance(v, kind):
            raise self.fail(fld, v, expected or _name(kind))
        if isinstance(v, float) and not math.isfinite(v):
            raise self.fail(fld, v, expected or "a finite number")
        return v

    def positive(self, d: dict, key: str, kind: type, where: str, default: Any = ...) -> Any:
        expected = "a positive integer" if kind is int else "a positive number"
        v = self.get(d, key, kind, where, default, expected=expected)
        if v <= 0:
            raise self.fail(f"{where}{key}", v, expected)
        return v

    def unknown(self, d: dict, allowed: set[str], where: str) -> None:
        extra = sorted(set(d) - allowed)
        if extra:
            raise UserError(f"{self.source}: unknown field '{where}{extra[0]}' (allowed: {', '.join(sorted(allowed))})")


def _name(kind: type | tuple) -> str:
    names = {
        int: "an integer",
        float: "a number",
        str: "a string",
        bool: "true or false",
        dict: "a table",
        list: "a list",
    }
    if isinstance(kind, tuple):
        return " or ".join(names.get(k, k.__name__) for k in kind)
    return names.get(kind, kind.__name__)


def load(name_or_path: str | Path, network_names: list[str] | None = None) -> Scenario:
    """Read and validate a scenario file (or built-in name)."""
    path = resolve(str(name_or_path))
    return parse(checks.read_toml(path), str(path), network_names)


def parse(raw: dict, source: str, network_names: list[str] | None = None) -> Scenario:
    """Validate a parsed TOML document."""
    r = _Reader(source)
    r.unknown(
        raw,
        {
            "name",
            "description",
            "network",
            "seed",
            "step_length",
            "steps",
            "av",
            "parked",
            "flow",
            "vehicle",
            "process_noise",
            "route_files",
            "plant",
            "random_trips",
        },
        "",
    )
    network = r.get(raw, "network", (str, dict), "", expected="a built-in network name or a [network] table")
    if isinstance(network, str) and network_names is not None and network not in network_names:
        raise r.fail("network", network, f"one of {', '.join(network_names)} or a [network] table")
    if "random_trips" in raw:  # background demand of a SUMO network: part of the place's table
        if not isinstance(network, dict) or network.get("kind") not in ("sumo", "town"):
            raise r.fail("random_trips", raw["random_trips"], 'a [network] table of kind "sumo" or "town"')
        network = {**network, "random_trips": raw["random_trips"]}
    seed = r.get(raw, "seed", int, "", 0)
    if not 0 <= seed < 2**31:
        raise r.fail("seed", seed, "an integer in [0, 2**31) (SUMO's --seed range)")
    step_length = r.positive(raw, "step_length", float, "", 0.1)
    if step_length > 1.0:
        raise r.fail("step_length", step_length, "a step length in (0, 1] seconds")
    steps = r.positive(raw, "steps", int, "", 600)

    avs_raw = r.get(raw, "av", list, "", expected="a list of [[av]] tables")
    if not avs_raw:
        raise r.fail("av", avs_raw, "at least one [[av]] table")
    avs, seen, av_plants = [], set(), []
    for i, a in enumerate(avs_raw):
        where = f"av[{i}]."
        if not isinstance(a, dict):
            raise r.fail(f"av[{i}]", a, "a table")
        r.unknown(a, {"id", "goal", "start", "plant", "direction", "from", "to", "route"}, where)
        vid = r.get(a, "id", str, where)
        if not checks.KEY_CHUNK.fullmatch(vid) or len(vid) > checks.KEY_CHUNK_MAX or vid in seen:
            raise r.fail(f"{where}id", vid, f"a unique id of 1 to {checks.KEY_CHUNK_MAX} letters, digits, '_', '.' "
                                            "or '-' (it is part of bus keys and file names)")
        seen.add(vid)
        goal = r.get(a, "goal", str, where)
        start = r.get(a, "start", (str, dict), where, "random")
        if isinstance(start, str):
            if start != "random":
                raise r.fail(f"{where}start", start, '"random" or a table {x, y, h, speed}')
            pose = None
        else:
            r.unknown(start, {"x", "y", "h", "speed"}, f"{where}start.")
            pose = StartPose(
                *(r.get(start, k, float, f"{where}start.") for k in ("x", "y", "h")),
                r.get(start, "speed", float, f"{where}start.", 0.0),
            )
        direction = r.get(a, "direction", str, where, "either")
        if direction not in DIRECTIONS:
            raise r.fail(f"{where}direction", direction, " | ".join(f'"{d}"' for d in DIRECTIONS))
        route, ends = _av_route_fields(r, a, where)
        avs.append(AVSpec(vid, goal, pose, direction=direction, route=route, ends=ends))
        av_plants.append(r.get(a, "plant", dict, where, None))

    parked = []
    for i, p in enumerate(r.get(raw, "parked", list, "", [])):
        where = f"parked[{i}]."
        if not isinstance(p, dict):
            raise r.fail(f"parked[{i}]", p, "a table")
        r.unknown(p, {"spot", "type"}, where)
        t = r.get(p, "type", str, where, "car")
        if t not in HUMAN_TYPES:
            raise r.fail(f"{where}type", t, f"one of {', '.join(HUMAN_TYPES)}")
        parked.append(Parked(r.get(p, "spot", str, where), t))
    flows = []
    for i, f in enumerate(r.get(raw, "flow", list, "", [])):
        where = f"flow[{i}]."
        if not isinstance(f, dict):
            raise r.fail(f"flow[{i}]", f, "a table")
        r.unknown(f, {"type", "route", "from", "to", "vehs_per_hour", "begin", "end", "park_s"}, where)
        t = r.get(f, "type", str, where)
        if t not in HUMAN_TYPES:
            raise r.fail(f"{where}type", t, f"one of {', '.join(HUMAN_TYPES)}")
        ends = None
        if "from" in f or "to" in f:  # between two edges of a SUMO network, instead of a named route
            if "route" in f:
                raise r.fail(f"{where}route", f["route"], "either route or from/to, not both")
            ends = (r.get(f, "from", str, where), r.get(f, "to", str, where))
        route = r.get(f, "route", str, where) if ends is None else ""
        rate = r.positive(f, "vehs_per_hour", float, where)
        begin = r.get(f, "begin", float, where, 0.0)
        if begin < 0:
            raise r.fail(f"{where}begin", begin, "a time >= 0 [s]")
        end = r.get(f, "end", float, where, 3600.0)
        if end <= begin:
            raise r.fail(f"{where}end", end, f"a time after begin = {begin:g} [s]")
        park_s = r.positive(f, "park_s", float, where, None) if "park_s" in f else None
        flows.append(Flow(t, route, rate, begin, end, park_s, ends))

    veh_raw = r.get(raw, "vehicle", dict, "", {})
    r.unknown(veh_raw, set(VehicleParams.__dataclass_fields__), "vehicle.")
    try:
        vehicle = VehicleParams(**{k: r.get(veh_raw, k, float, "vehicle.") for k in veh_raw})
    except ValueError as e:
        raise UserError(f"{source}: [vehicle]: {e}") from None
    noise = r.get(raw, "process_noise", list, "", [0.0] * 5)
    if len(noise) != 5 or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and 0 <= v <= sys.float_info.max for v in noise
    ):
        raise r.fail("process_noise", noise, "5 non-negative numbers (std of x, y, vx, vy, h)")
    plant = _plant(r, r.get(raw, "plant", dict, "", {}), "plant.", Mismatch(), vehicle, step_length, steps)
    avs = [a if d is None else replace(a, plant=_plant(r, d, f"av[{i}].plant.", plant, vehicle, step_length, steps))
           for i, (a, d) in enumerate(zip(avs, av_plants, strict=True))]
    route_files = []
    for i, rf in enumerate(r.get(raw, "route_files", list, "", [])):
        if not isinstance(rf, str):
            raise r.fail(f"route_files[{i}]", rf, "a path to a SUMO route file")
        path = Path(source).parent / rf
        try:
            found = path.is_file()
        except OSError:  # a name too long for the file system, for example
            found = False
        if not found:
            raise r.fail(f"route_files[{i}]", rf, f"an existing SUMO route file (looked for {path})")
        route_files.append(str(path.resolve()))
    return Scenario(
        route_files=tuple(route_files),
        name=r.get(raw, "name", str, "", Path(source).stem),
        description=r.get(raw, "description", str, "", ""),
        network=network,
        seed=seed,
        step_length=step_length,
        steps=steps,
        avs=tuple(avs),
        parked=tuple(parked),
        flows=tuple(flows),
        vehicle=vehicle,
        process_noise=tuple(float(v) for v in noise),
        plant=plant,
        source=source,
    )


def _av_route_fields(r: _Reader, a: dict, where: str) -> tuple[tuple[str, ...], tuple[str, str] | None]:
    """An ``[[av]]``'s own route: ``route = [edges]`` or ``from``/``to`` (checked against the network later)."""
    if "route" in a:
        if "from" in a or "to" in a:
            raise r.fail(f"{where}route", a["route"], "either route or from/to, not both")
        edges = r.get(a, "route", list, where, expected="a list of edge ids")
        if not edges or not all(isinstance(e, str) for e in edges):
            raise r.fail(f"{where}route", edges, "a non-empty list of edge ids")
        return tuple(edges), None
    if "from" in a or "to" in a:
        return (), (r.get(a, "from", str, where, expected="the AV's first edge"),
                    r.get(a, "to", str, where, expected="the AV's last edge"))
    return (), None


def _plant(r: _Reader, d: dict, where: str, base: Mismatch, vehicle: VehicleParams, step_length: float,
           steps: int) -> Mismatch:
    """A ``[plant]`` table: its fields over ``base``, each checked against the vehicle and the run."""
    r.unknown(d, set(MISMATCH_FIELDS), where)
    out = {k: getattr(base, k) for k in MISMATCH_FIELDS}
    for k in ("throttle_gain", "steer_gain"):
        if k in d:
            out[k] = r.positive(d, k, float, where)
    if "steer_offset" in d:
        v = r.get(d, "steer_offset", float, where)
        if not abs(v) < vehicle.max_steer:
            raise r.fail(f"{where}steer_offset", v, f"an angle within the steering limit ±{vehicle.max_steer:g} rad")
        out["steer_offset"] = v
    if "delay_steps" in d:
        v = r.get(d, "delay_steps", int, where)
        if not 0 <= v < steps:
            raise r.fail(f"{where}delay_steps", v, f"an integer in [0, {steps}) (shorter than the run)")
        out["delay_steps"] = v
    if "drag" in d:
        v = r.get(d, "drag", float, where)
        if not 0 <= v * step_length < 1:  # at drag · dt ≥ 1 one Euler step reverses the speed
            raise r.fail(f"{where}drag", v, f"a number in [0, {1 / step_length:g}) [1/s] (below 1/step_length)")
        out["drag"] = v
    return Mismatch(**out)


END_OVERLAP = 1e-3
"""How far the open ends' boxes reach back into the road, more than float error in their union [m]."""


def drivable(net: Any) -> Any:
    """Where a footprint is not a wall contact: the lot, or the road with its open ends.

    An AV leaving the last segment, or still behind the first one, is off the road's polygon but has hit
    nothing.
    """
    from networks.geometry import vehicle_polygon

    if net.kind != "road" or not net.segments:
        return net.boundary
    area = net.boundary
    for segs in (net.segments, *getattr(net, "av_segments", {}).values()):  # each route's open ends
        for pose, sign in ((segs[-1].exit_pose, 1.0), (segs[0].entry, -1.0)):
            c, s = math.cos(pose.h), math.sin(pose.h)
            # reaching END_OVERLAP into the road: a box ending on the road's end edge leaves float slivers (a
            # notch a footprint crossing the end "touches") where that edge is not axis-aligned
            m = 15 - END_OVERLAP / 2
            area = area.union(vehicle_polygon(pose.x + sign * m * c, pose.y + sign * m * s, pose.h,
                                              30.0 + END_OVERLAP, 60.0))
    return area


def validate(scen: Scenario, net: Any) -> None:
    """Check a scenario against its network before SUMO starts; :class:`UserError` naming the field.

    Goals exist, are unique and not visitors' spots; no more AVs than free spots; parked cars stand in free
    spots (or a road's shoulder places) they fit; flows use the network's routes (``park_s`` only on a
    visiting route); fixed starts lie inside the drivable area and overlap neither each other nor a parked car.
    """
    from networks.demand import HUMAN_TYPES as TYPES
    from networks.geometry import vehicle_polygon

    src = scen.source
    parked_fp = []
    if net.kind == "lot":
        spot_ids = {s.id for s in net.lot.spots}
        visitor = {v for visit in getattr(net, "visits", {}).values() for v in visit.areas}
        free = sorted(s for s in spot_ids if net.parking_area(s) not in visitor)
        n_free = len(free) - len({p.spot for p in scen.parked} & set(free))
        if len(scen.avs) > n_free:
            raise UserError(f"{src}: field 'av' has {len(scen.avs)} AVs: expected at most {n_free}, the free spots "
                            f"of {net.name} ({len(free)} spots for AVs, {len(scen.parked)} parked cars)")
        used: dict[str, str] = {}
        for i, a in enumerate(scen.avs):
            if a.goal not in spot_ids:
                raise UserError(
                    f"{src}: field 'av[{i}].goal' = {a.goal!r}: expected a spot of "
                    f"{net.name}: {', '.join(sorted(spot_ids))}"
                )
            if net.parking_area(a.goal) in visitor:
                raise UserError(
                    f"{src}: field 'av[{i}].goal' = {a.goal!r}: expected a spot human visitors do not use "
                    f"(visitors park in {', '.join(sorted(v.removeprefix('pa_') for v in visitor))})"
                )
            if a.goal in used:
                raise UserError(f"{src}: field 'av[{i}].goal' = {a.goal!r}: expected a spot no other AV has "
                                f"({used[a.goal]} has it)")
            used[a.goal] = f"av[{i}].goal"
        for i, p in enumerate(scen.parked):
            if p.spot not in spot_ids or p.spot in used:
                raise UserError(
                    f"{src}: field 'parked[{i}].spot' = {p.spot!r}: expected a free spot of "
                    f"{net.name} (not {', '.join(sorted(used)) or 'any goal'})"
                )
            used[p.spot] = f"parked[{i}]"
    else:
        for i, a in enumerate(scen.avs):
            if a.goal != "exit":
                raise UserError(f"{src}: field 'av[{i}].goal' = {a.goal!r}: expected \"exit\" on road {net.name}")
        places = {r.spot.id: r.spot for r in getattr(net, "roadside", ())}
        seen: set[str] = set()
        for i, p in enumerate(scen.parked):
            if p.spot not in places or p.spot in seen:
                raise UserError(f"{src}: field 'parked[{i}].spot' = {p.spot!r}: expected a free shoulder place of "
                                f"{net.name} ({', '.join(sorted(places)) or 'it has none'})")
            seen.add(p.spot)
    for i, p in enumerate(scen.parked):
        spot = net.lot.spot(p.spot) if net.kind == "lot" else {r.spot.id: r.spot for r in net.roadside}[p.spot]
        t = TYPES[p.type]
        if t.length > spot.depth or t.width > spot.width:
            raise UserError(f"{src}: field 'parked[{i}].type' = {p.type!r}: a {p.type} ({t.length:g} x {t.width:g} m) "
                            f"does not fit spot {p.spot} ({spot.depth:g} x {spot.width:g} m); expected a smaller type")
        parked_fp.append((f"parked[{i}]", vehicle_polygon(spot.x, spot.y, spot.h, t.length, t.width)))
    visits = getattr(net, "visits", {})
    for i, f in enumerate(scen.flows):
        bad = flow_problem(net, f)
        if bad is not None:
            raise UserError(f"{src}: field 'flow[{i}].{bad[0]}' = {bad[1]!r}: expected {bad[2]}")
        if f.park_s is not None and f.route not in visits:
            raise UserError(f"{src}: field 'flow[{i}].park_s' = {f.park_s!r}: expected only on a visiting route "
                            f"({', '.join(sorted(visits)) or f'{net.name} has none'})")
    area = drivable(net)
    placed = list(parked_fp)
    v = scen.vehicle
    for i, a in enumerate(scen.avs):
        if a.start is None:
            continue
        fp = vehicle_polygon(a.start.x, a.start.y, a.start.h, v.length, v.width)
        where = f"{src}: field 'av[{i}].start' = (x {a.start.x:g}, y {a.start.y:g}, h {a.start.h:g})"
        if not area.contains(fp):
            x0, y0, x1, y1 = area.bounds
            raise UserError(f"{where}: expected a pose whose footprint lies inside the drivable area of {net.name} "
                            f"(x {x0:.1f}..{x1:.1f}, y {y0:.1f}..{y1:.1f} m)")
        for name, other in placed:
            if fp.intersects(other):
                raise UserError(f"{where}: expected a pose clear of {name}, whose footprint it overlaps")
        placed.append((f"av[{i}]", fp))
