"""A recorded run folder, read into arrays: the input of the picture, the animation and the exports.

Only the recorded files are read (``config.json``, ``trajectories.csv``, ``events.jsonl``,
``summary.json``, ``routes.rou.xml``). Each vehicle's SUMO type and body size come from the run's route
file (its ``<vType>``, ``<flow>`` and ``<vehicle>`` elements); the AVs' from the scenario's vehicle.
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cosim.core.errors import UserError
from networks.vtypes import AV_TYPE_ID, HUMAN_TYPES, PARKED_PREFIX

COLUMNS = ("step", "t", "id", "kind", "x", "y", "vx", "vy", "h", "speed")
"""Columns of ``trajectories.csv`` (``cosim.recorder.TRAJECTORY_COLUMNS``)."""
REVERSE_SPEED = 0.05
"""A vehicle drives in reverse when its velocity along its heading is below minus this [m/s]."""


@dataclass
class RunFolder:
    """A run folder's records; the trajectory columns as numpy arrays, one entry per CSV row."""

    path: Path
    """The run folder."""
    config: dict
    """``config.json``."""
    summary: dict | None
    """``summary.json``; ``None`` if the run wrote none (killed hard)."""
    events: list[dict]
    """``events.jsonl``, in order."""
    columns: dict[str, np.ndarray]
    """``trajectories.csv`` by column: ``step`` int64, ``id``/``kind`` str objects, the rest float64."""
    types: dict[str, str] = field(default_factory=dict)
    """SUMO ``vType`` id of each vehicle id (``av`` for the AVs)."""
    sizes: dict[str, tuple[float, float]] = field(default_factory=dict)
    """Body length and width [m] of each vehicle id."""

    @property
    def dt(self) -> float:
        """Step length [s]."""
        return float(self.config["scenario"]["step_length"])

    @property
    def av_ids(self) -> list[str]:
        """The scenario's AV ids, in order."""
        return [a["id"] for a in self.config["scenario"]["avs"]]

    @property
    def network(self) -> str | dict:
        """The run's network as its scenario names it: a built-in name or a ``[network]`` table."""
        return self.config["scenario"]["network"]

    @property
    def source(self) -> str:
        """The scenario file the run was made from (a table's relative paths are looked up beside it)."""
        return str(self.config["scenario"].get("source", "config.json"))

    def __len__(self) -> int:
        return len(self.columns["step"])

    def length_width(self) -> tuple[np.ndarray, np.ndarray]:
        """Body length and width [m] of every row."""
        lw = np.array([self.sizes[i] for i in self.columns["id"]], dtype=float).reshape(-1, 2)
        return lw[:, 0], lw[:, 1]

    def reversing(self) -> np.ndarray:
        """Per row: the velocity along the heading is negative (the vehicle backs up)."""
        c = self.columns
        return c["vx"] * np.cos(c["h"]) + c["vy"] * np.sin(c["h"]) < -REVERSE_SPEED

    def rows_of(self, vid: str) -> np.ndarray:
        """Row indices of vehicle ``vid``, in step order."""
        return np.flatnonzero(self.columns["id"] == vid)


def read_trajectories(path: Path) -> dict[str, np.ndarray]:
    """``trajectories.csv`` as typed numpy columns (``step`` int64, ``id``/``kind`` str, the rest float64)."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    types = {c: pa.float64() for c in COLUMNS}
    types.update(step=pa.int64(), id=pa.string(), kind=pa.string())
    if path.stat().st_size == 0 or len(path.read_bytes()[:4096].splitlines()) < 2:  # no step recorded yet
        return {c: np.array([], dtype=np.int64 if c == "step" else object if c in ("id", "kind") else float)
                for c in COLUMNS}  # fmt: skip
    try:
        table = pcsv.read_csv(path, convert_options=pcsv.ConvertOptions(column_types=types))
    except (OSError, pa.ArrowInvalid) as e:
        raise UserError(f"{path}: not a trajectories.csv of a cosim run ({e})") from None
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise UserError(f"{path}: columns {', '.join(missing)} missing; expected {', '.join(COLUMNS)}")
    out: dict[str, np.ndarray] = {}
    for c in COLUMNS:
        col = table.column(c)
        out[c] = np.array(col.to_pylist(), dtype=object) if c in ("id", "kind") else col.to_numpy()
    return out


def check_output(out: Path, suffixes: tuple[str, ...], force: bool, flag: str = "--out") -> Path:
    """An output path the user may write: its suffix known, its folder writable, not there unless ``force``.

    Raises:
        UserError: naming the flag, the value and what was expected.
    """
    out = Path(out)
    if suffixes and out.suffix.lower() not in suffixes:
        raise UserError(f"{flag} {out}: expected a file ending in {' or '.join(suffixes)}")
    if out.exists() and not force:
        raise UserError(f"{flag} {out}: exists; pass --force to overwrite it")
    if out.is_dir():
        raise UserError(f"{flag} {out}: is a folder; expected a file")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"{flag} {out}: cannot write into {parent} (no such folder, or not writable)")
    return out


def load(run_dir: Path | str) -> RunFolder:
    """Read a run folder.

    Raises:
        UserError: ``run_dir`` is not a folder written by ``cosim run`` (naming the missing or bad file).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: no such run folder")
    cfg_path = run_dir / "config.json"
    try:
        config = json.loads(cfg_path.read_text(encoding="utf-8"))
        config["scenario"]["step_length"], config["scenario"]["avs"], config["scenario"]["network"]
    except FileNotFoundError:
        raise UserError(f"{run_dir}: not a run folder (no config.json)") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"{cfg_path}: not the config.json of a cosim run ({e})") from None
    traj = run_dir / "trajectories.csv"
    if not traj.is_file():
        raise UserError(f"{run_dir}: not a run folder (no trajectories.csv)")
    summary = None
    try:
        summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        pass
    except (OSError, ValueError) as e:
        raise UserError(f"{run_dir / 'summary.json'}: not JSON ({e})") from None
    events = []
    try:
        with open(run_dir / "events.jsonl", encoding="utf-8") as f:
            for line in f:
                try:
                    events.append(json.loads(line))
                except ValueError:
                    break  # a line torn by a crash: everything before it is intact
    except FileNotFoundError:
        pass
    run = RunFolder(run_dir, config, summary, events, read_trajectories(traj))
    run.types, run.sizes = vehicle_types(run)
    return run


def _route_types(paths: list[Path]) -> tuple[dict[str, tuple[float, float]], dict[str, str]]:
    """``<vType>`` sizes and the type of each ``<vehicle>``/``<flow>``/``<trip>`` id of SUMO route files."""
    vtypes: dict[str, tuple[float, float]] = {}
    of: dict[str, str] = {}
    for p in paths:
        try:
            root = ET.parse(p).getroot()
        except (OSError, ET.ParseError):
            continue
        for el in root.iter():
            if el.tag == "vType" and "id" in el.attrib:
                vtypes[el.get("id")] = (float(el.get("length", 5.0)), float(el.get("width", 1.8)))
            elif el.tag in ("vehicle", "flow", "trip") and "id" in el.attrib:
                of[el.get("id")] = el.get("type", "DEFAULT_VEHTYPE")
    return vtypes, of


def vehicle_types(run: RunFolder) -> tuple[dict[str, str], dict[str, tuple[float, float]]]:
    """SUMO type id and body size (length, width) [m] of every vehicle id of the run.

    The AVs: the scenario's vehicle. The others: the run's ``routes.rou.xml`` and the scenario's route
    files (a flow's vehicles are ``FLOW.N``); failing those, a ``flowI_TYPE_ROUTE`` or ``parked_SPOT`` id
    names its built-in type; failing that, SUMO's default car.
    """
    scen = run.config["scenario"]
    veh = scen.get("vehicle") or {}
    av_size = (float(veh.get("length", 4.5)), float(veh.get("width", 1.8)))
    routes = [run.path / "routes.rou.xml", *[Path(p) for p in scen.get("route_files", [])]]
    vtypes, of = _route_types(routes)
    vtypes.setdefault("DEFAULT_VEHTYPE", (5.0, 1.8))
    for name, t in HUMAN_TYPES.items():
        vtypes.setdefault(name, (t.length, t.width))
        vtypes.setdefault(PARKED_PREFIX + name, (t.length, t.width))
    parked = {f"parked_{p['spot']}": PARKED_PREFIX + p.get("type", "car") for p in scen.get("parked", [])}
    avs = set(run.av_ids)
    types: dict[str, str] = {}
    sizes: dict[str, tuple[float, float]] = {}
    for vid in dict.fromkeys(run.columns["id"].tolist()):
        if vid in avs:
            types[vid], sizes[vid] = AV_TYPE_ID, av_size
            continue
        t = of.get(vid) or of.get(vid.rsplit(".", 1)[0]) or parked.get(vid) or _type_from_id(vid)
        types[vid] = t if t in vtypes else "DEFAULT_VEHTYPE"
        sizes[vid] = vtypes[types[vid]]
    return types, sizes


def _type_from_id(vid: str) -> str:
    """The built-in type named by a ``flowI_TYPE_ROUTE.N`` id (networks.demand), else SUMO's default."""
    parts = vid.split(".", 1)[0].split("_")
    if len(parts) >= 2 and parts[0].startswith("flow") and parts[1] in HUMAN_TYPES:
        return parts[1]
    return "DEFAULT_VEHTYPE"


def agent_class(vtype: str) -> str:
    """A vehicle class for a SUMO type id: ``av``, or the built-in human type it is (``car``, ``truck``, ...)."""
    if vtype == AV_TYPE_ID:
        return "av"
    base = vtype.removeprefix(PARKED_PREFIX)
    return base if base in HUMAN_TYPES else "car"


def segment_of(run: RunFolder) -> dict[str, list[tuple[int, int]]]:
    """Per AV, the ``(step, segment index)`` of each ``segment_completed`` event (the AV is in index+1 after)."""
    out: dict[str, list[tuple[int, int]]] = {}
    for e in run.events:
        if e.get("event") == "segment_completed":
            out.setdefault(e["av"], []).append((int(e["step"]), int(e["segment"])))
    return out


def json_text(obj: Any) -> str:
    """Compact JSON of ``obj`` (for metadata)."""
    return json.dumps(obj, separators=(",", ":"), sort_keys=False)
