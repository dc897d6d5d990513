"""The bus: typed, versioned messages and the zenoh session both sides share.

Messages are msgspec structs encoded as msgpack. Every message carries the schema version, the run id,
the step index and the simulation time. Key expressions are per run and per AV::

    cosim/<run>/av/<av>/obs     simulator → controller   Observation for step k
    cosim/<run>/av/<av>/cmd     controller → simulator   Command for step k
    cosim/<run>/ctl/<av>        liveliness token of the controller that drives <av>
    cosim/<run>/sim             liveliness token of the simulator (controllers stop when it goes away)

Zenoh defaults to peer mode with multicast scouting off: the simulator listens on a loopback TCP port and
controllers connect to it. ``--connect``, ``--listen`` and ``--config`` take any zenoh endpoint or config
file (router, TLS, access control) for runs across machines.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec

from cosim.core.errors import BadMessage, UserError

SCHEMA_VERSION = 3
"""Bumped on every incompatible change of a message struct (3: the place, :class:`Place`)."""

DIRECTIONS = ("either", "forward", "reverse")
"""How an AV may end in its spot: either way along the axis, nose-in (``forward``) or tail-in (``reverse``)."""

MAX_PLAN = 64
"""Most poses a command's (and so an observed vehicle's) ``plan`` may carry."""


class Vehicle(msgspec.Struct, array_like=True, frozen=True):
    """Another vehicle as the AV observes it; centre frame (ENU, metres, radians)."""

    id: str
    kind: str
    """``human``, ``parked`` or ``av``."""
    x: float
    y: float
    vx: float
    vy: float
    h: float
    length: float
    width: float
    plan: tuple[tuple[float, float, float], ...] = ()
    """Another AV's intended path, as its controller last sent it: centre poses ``(x, y, h)`` at sim times
    ``plan_t0, plan_t0 + plan_dt, ...`` (empty for humans, parked cars and AVs whose controller sends none)."""
    plan_t0: float = 0.0
    """Sim time of the first pose of ``plan`` [s]."""
    plan_dt: float = 0.0
    """Time between the poses of ``plan`` [s]."""


class VehicleSpec(msgspec.Struct, array_like=True, frozen=True):
    """The AV's physical parameters (``cosim.core.dynamics.VehicleParams`` on the wire)."""

    length: float
    width: float
    wheelbase: float
    max_accel: float
    max_steer: float
    max_speed: float
    max_reverse_speed: float


Point = tuple[float, float]
"""A point ``(x, y)`` [m]."""


class Place(msgspec.Struct, array_like=True, frozen=True):
    """The static structure around the AV's goal: what the controller derives its distances from."""

    spot: tuple[Point, ...] = ()
    """The goal spot's polygon [m] (a lot); on a road the segment's polygon."""
    mouth: tuple[Point, ...] = ()
    """The two corners of the spot's side open to the aisle [m] (a road: the exit edge's)."""
    aisle_width: float = 0.0
    """Width of the aisle in front of the spot [m] (a road: the exit edge's width)."""
    aisle: tuple[Point, ...] = ()
    """The aisle's polygon [m] (a road: the segment's)."""
    obstacles: tuple[tuple[Point, ...], ...] = ()
    """Static obstacles inside the drivable area other than vehicles, as polygons [m]."""
    direction: str = "either"
    """One of :data:`DIRECTIONS`: which way round the AV ends in its spot (``either`` on roads)."""
    ends: tuple[tuple[float, float, float], ...] = ()
    """A road: the observed boundary's two open ends as poses ``(x, y, h)`` [m, rad], each the middle of its
    edge with the road's heading there: the segment's entry, then the far end (the exit of the last segment the
    boundary joins: the next one's, the edge's after a junction, else the segment's own). Empty in a lot."""
    junction_ahead: float = 0.0
    """A road: the distance [m] along the AV's route from the goal (the segment's exit) to the next junction
    segment's entry: 0 in a junction or just before one, -1 where no junction follows. Where the AV's way
    meets no junction, no one crosses it (everyone on an edge drives along it)."""


class Observation(msgspec.Struct, frozen=True, tag="obs"):
    """What one AV observes at the start of step ``step`` (sim time ``t``)."""

    version: int
    run: str
    step: int
    t: float
    """Simulation time [s]."""
    dt: float
    """Step length [s]: the command is applied for this long."""
    av: str
    ego: tuple[float, float, float, float, float]
    """``[x, y, vx, vy, h]`` of the AV, centre frame."""
    goal: tuple[float, float, float]
    """Goal pose ``(x, y, h)``: the assigned spot, or the current segment's exit."""
    goal_kind: str
    """``spot``: park there along the axis (``h`` points from the aisle into the space; which way round is
    ``place.direction``), speed ≈ 0. ``exit``: a segment's exit, drive through it along ``h``."""
    boundary: tuple[tuple[float, float], ...]
    """Drivable area (lot walls or segment) as polygon vertices [m]."""
    others: tuple[Vehicle, ...]
    vehicle: VehicleSpec
    segment: int = 0
    """Index of the road segment the AV is in (0 in a lot)."""
    place: Place = msgspec.field(default_factory=Place)
    """The goal's spot, mouth and aisle, the static obstacles and the goal's direction."""


class Command(msgspec.Struct, frozen=True, tag="cmd"):
    """A controller's action for one AV and one step."""

    version: int
    run: str
    step: int
    t: float
    av: str
    throttle: float
    """Longitudinal acceleration [m/s²]."""
    steer: float
    """Front wheel angle [rad]."""
    compute_ms: float = 0.0
    """Time the controller spent deciding [ms]."""
    token: str = ""
    """Authority token handed to the controller at start (empty when not enforced)."""
    events: tuple[str, ...] = ()
    """Controller events since its previous command (JSON objects, e.g. a VFE refinement); logged by the
    simulator as ``controller_event``."""
    plan: tuple[tuple[float, float, float], ...] = ()
    """Optional: the path the controller intends, centre poses ``(x, y, h)`` at ``t + plan_dt``,
    ``t + 2 plan_dt``, ... (at most :data:`MAX_PLAN`). The simulator passes it on to the other AVs'
    observations (``Vehicle.plan``), so planners can coordinate; it never moves the AV."""
    plan_dt: float = 0.0
    """Time between the poses of ``plan`` [s] (> 0 when ``plan`` is not empty)."""


Message = Observation | Command
_encoder = msgspec.msgpack.Encoder()
_decoders = {
    Observation: msgspec.msgpack.Decoder(Observation),
    Command: msgspec.msgpack.Decoder(Command),
}


def encode(msg: Message) -> bytes:
    """Serialise a message to msgpack bytes."""
    return _encoder.encode(msg)


def _finite(values: Any) -> bool:
    return all(math.isfinite(v) for v in values)


def _plan_ok(plan: tuple[tuple[float, float, float], ...], plan_dt: float) -> bool:
    """A plan is finite, at most :data:`MAX_PLAN` poses, and has a positive spacing when not empty."""
    if not plan:
        return True
    if len(plan) > MAX_PLAN or not (math.isfinite(plan_dt) and plan_dt > 0):
        raise BadMessage("malformed", f"plan of {len(plan)} poses with plan_dt {plan_dt} "
                                      f"(expected at most {MAX_PLAN} poses and plan_dt > 0)")
    return _finite(c for p in plan for c in p)


def _place_ok(p: Place) -> bool:
    """A place is finite, its mouth two corners or none, its ends two or none, its direction in :data:`DIRECTIONS`."""
    if p.direction not in DIRECTIONS or len(p.mouth) not in (0, 2):
        raise BadMessage("malformed", f"place with direction {p.direction!r} and {len(p.mouth)} mouth corners "
                                      f"(expected one of {DIRECTIONS} and 2 corners or none)")
    if len(p.ends) not in (0, 2):
        raise BadMessage("malformed", f"place with {len(p.ends)} ends (expected 2 or none)")
    pts = (*p.spot, *p.mouth, *p.aisle, *(q for o in p.obstacles for q in o))
    return (math.isfinite(p.aisle_width) and math.isfinite(p.junction_ahead) and _finite(c for q in pts for c in q)
            and _finite(c for e in p.ends for c in e))


def decode(data: bytes, kind: type[Observation] | type[Command]) -> Any:
    """Decode and validate a message of type ``kind``.

    Raises:
        BadMessage: with ``reason`` one of ``malformed``, ``version``, ``non_finite``, ``bad_step``.
    """
    try:
        msg = _decoders[kind].decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError) as e:
        raise BadMessage("malformed", str(e)) from None
    if msg.version != SCHEMA_VERSION:
        raise BadMessage("version", f"schema {msg.version}, expected {SCHEMA_VERSION}")
    if msg.step < 0:
        raise BadMessage("bad_step", f"step {msg.step}")
    if isinstance(msg, Command):
        ok = _finite((msg.t, msg.throttle, msg.steer, msg.compute_ms, msg.plan_dt)) and _plan_ok(msg.plan, msg.plan_dt)
    else:
        ok = (
            _finite((msg.t, msg.dt, *msg.ego, *msg.goal, *msgspec.structs.astuple(msg.vehicle)))
            and _finite(c for p in msg.boundary for c in p)
            and _finite(c for o in msg.others for c in (o.x, o.y, o.vx, o.vy, o.h, o.length, o.width, o.plan_t0))
            and all(_plan_ok(o.plan, o.plan_dt) for o in msg.others)
            and _place_ok(msg.place)
        )
    if not ok:
        raise BadMessage("non_finite", "NaN or inf in a numeric field")
    return msg


# --- key expressions -------------------------------------------------------------------------------


def key_obs(run: str, av: str) -> str:
    """Key of the observations of ``av``."""
    return f"cosim/{run}/av/{av}/obs"


def key_cmd(run: str, av: str) -> str:
    """Key of the commands for ``av``."""
    return f"cosim/{run}/av/{av}/cmd"


def key_alive(run: str, av: str) -> str:
    """Liveliness token key of the controller of ``av``."""
    return f"cosim/{run}/ctl/{av}"


def key_sim(run: str) -> str:
    """Liveliness token key of the simulator of ``run``: controllers exit when it goes away."""
    return f"cosim/{run}/sim"


def av_from_key(key: str) -> str:
    """The AV id in ``cosim/<run>/av/<av>/...`` or ``cosim/<run>/ctl/<av>``."""
    parts = str(key).split("/")
    return parts[3] if len(parts) > 3 and parts[2] == "av" else parts[-1]


# --- zenoh session ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class BusConfig:
    """How to open the zenoh session (the same flags for every process)."""

    connect: tuple[str, ...] = ()
    """Endpoints to connect to, e.g. ``tcp/10.0.0.5:7447``."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on."""
    config_file: Path | None = None
    """A zenoh JSON5 config file (TLS, access control, router mode); flags above override its endpoints."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--connect``, ``--listen`` and ``--config`` (zenoh-python's example flags)."""
    g = parser.add_argument_group("bus (zenoh)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to connect to")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to listen on")
    g.add_argument("--config", dest="zenoh_config", type=Path, metavar="FILE", help="zenoh config file (JSON5)")


def bus_config_from_args(ns: argparse.Namespace) -> BusConfig:
    """Build the :class:`BusConfig` of parsed bus flags."""
    return BusConfig(tuple(ns.connect), tuple(ns.listen), ns.zenoh_config)


def zenoh_config(cfg: BusConfig) -> Any:
    """Build a ``zenoh.Config``: peer mode, multicast scouting off, unless the config file says otherwise."""
    import zenoh

    if cfg.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(cfg.config_file))
        except Exception as e:  # zenoh raises its own ZError for unreadable/invalid files
            raise UserError(f"{cfg.config_file}: not a valid zenoh config file ({e})") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
    try:
        if cfg.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
        if cfg.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    except Exception as e:
        raise UserError(f"--listen/--connect: invalid zenoh endpoint in {cfg.listen + cfg.connect} ({e})") from None
    return conf


def open_session(cfg: BusConfig) -> Any:
    """Open a zenoh session; it is a context manager."""
    import zenoh

    try:
        return zenoh.open(zenoh_config(cfg))
    except UserError:
        raise
    except Exception as e:
        raise UserError(f"cannot open the zenoh session with {cfg}: {e}") from None


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free right now on ``host`` (for the simulator's default listen endpoint)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
