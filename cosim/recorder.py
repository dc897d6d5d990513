"""The run folder, written as the run goes.

``DIR/``
  ``config.json``        the resolved scenario and run options (written first, atomically)
  ``trajectories.csv``   one row per vehicle per step, ENU centre frame; flushed every step
  ``events.jsonl``       one JSON object per event (collision, fallback, goal reached, ...); flushed; the
                         last line is the ``closed`` event
  ``bus.log``            every bus message (observations, commands, rejects) with step and wall time, each
                         record with its length and CRC-32; an ``end`` record after each step's commands
                         and a ``closed`` record last
  ``summary.json``       written atomically at the end, also after Ctrl-C or a failure (``status``), with
                         the size and sha256 of the three files above (``files``)
  ``trajectories.png``   every vehicle's footprint over the lot/road geometry (:mod:`cosim.viz.plot`)

Every file is strict JSON / msgpack: no NaN or infinity (a non-finite number is written as null).

CSV rather than parquet: a row-appending text file survives a crash with every finished step intact and
needs no extra dependency; a 500-vehicle, 10 000-step run is ~300 MB, which tools read in seconds.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec

from cosim.core.errors import UserError
from cosim.viz.plot import plot_trajectories

__all__ = ["Recorder", "complete_bus_log", "plot_trajectories", "read_bus_log", "scan_bus_log", "verify_run",
           "write_json_atomic"]

TRAJECTORY_COLUMNS = ("step", "t", "id", "kind", "x", "y", "vx", "vy", "h", "speed")


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` via a temporary file and ``os.replace``: never a half-written file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    text = strict_json(obj, indent=2)
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def strict_json(obj: Any, indent: int | None = None) -> str:
    """JSON text without NaN or infinity: a non-finite float becomes null."""
    try:
        return json.dumps(obj, indent=indent, default=_jsonable, allow_nan=False)
    except ValueError:
        return json.dumps(_finite(obj), indent=indent, default=_jsonable, allow_nan=False)


def _finite(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    if hasattr(o, "tolist"):
        return _finite(o.tolist())
    return o


def _jsonable(o: Any) -> Any:
    if hasattr(o, "__fspath__"):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class Recorder:
    """Owns the run folder; a context manager that always closes its files."""

    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self._traj_f = open(self.out / "trajectories.csv", "w", newline="", encoding="utf-8")
        self._events_f = open(self.out / "events.jsonl", "w", encoding="utf-8")
        self._bus_f = open(self.out / "bus.log", "wb")
        self._digest = {name: [0, hashlib.sha256()] for name in ("trajectories.csv", "events.jsonl", "bus.log")}
        self._write("trajectories.csv", self._traj_f, ",".join(TRAJECTORY_COLUMNS) + "\n")
        self._write("bus.log", self._bus_f, BUS_LOG_MAGIC)
        self.n_events = 0
        self.closed = False

    def _write(self, name: str, f: Any, data: str | bytes) -> None:
        raw = data.encode("utf-8") if isinstance(data, str) else data
        d = self._digest[name]
        d[0] += len(raw)
        d[1].update(raw)
        f.write(data)

    def config(self, cfg: dict) -> None:
        """Write the resolved configuration."""
        write_json_atomic(self.out / "config.json", cfg)

    def event(self, name: str, step: int, t: float, /, **fields: Any) -> None:
        """Append one event ``name`` and flush it (``fields`` may hold any key, ``kind`` too)."""
        rec = {"event": name, "step": step, "t": round(t, 6), **fields}
        self._write("events.jsonl", self._events_f, strict_json(rec) + "\n")
        self._events_f.flush()
        self.n_events += 1

    def step_text(self, text: str) -> None:
        """Append one step's CSV rows (already formatted, see ``TRAJECTORY_COLUMNS``) and flush.

        The bus log is flushed with it: both hold every finished step.
        """
        self._write("trajectories.csv", self._traj_f, text)
        self._traj_f.flush()
        self._bus_f.flush()

    def message(self, kind: str, step: int, av: str, payload: bytes, note: str = "") -> None:
        """Append one bus message to ``bus.log`` (see :func:`read_bus_log`)."""
        rec = _bus_encoder.encode((kind, step, time.time_ns(), av, note, payload))
        # one write: no interrupt splits a record
        head = len(rec).to_bytes(4, "little") + zlib.crc32(rec).to_bytes(4, "little")
        self._write("bus.log", self._bus_f, head + rec)

    def step_done(self, step: int) -> None:
        """Mark step ``step``'s bus messages complete in ``bus.log`` (an ``end`` record)."""
        self.message("end", step, "", b"")

    def finish(self, steps: int, status: str) -> dict:
        """Close the record: a ``closed`` record in bus.log and a ``closed`` event; flush everything.

        Returns each file's size and sha256 for summary.json (``files``): a reader compares them to tell a
        complete file from a truncated or altered one.
        """
        self.message("closed", steps, "", status.encode())
        self.event("closed", steps, 0.0, status=status, events=self.n_events + 1)
        for f in (self._traj_f, self._events_f, self._bus_f):
            f.flush()
        self.closed = True
        return {name: {"bytes": n, "sha256": h.hexdigest()} for name, (n, h) in self._digest.items()}

    def summary(self, summary: dict) -> None:
        """Write summary.json atomically."""
        write_json_atomic(self.out / "summary.json", summary)

    def close(self) -> None:
        """Close the files (idempotent)."""
        for f in (self._traj_f, self._events_f, self._bus_f):
            if not f.closed:
                f.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_bus_encoder = msgspec.msgpack.Encoder()
BUS_LOG_MAGIC = b"COSIM-BUS-LOG 3\n"
"""First bytes of a ``bus.log``; then records ``len u32 LE | crc32 u32 LE | msgpack``."""
BUS_LOG_KINDS = ("obs", "cmd", "rejected", "dropped", "end", "closed")
"""``obs``: published observation; ``cmd``: accepted (and applied) command; ``rejected``: invalid payload
(``note`` = reason); ``dropped``: a valid command for another step; ``end``: every message of ``step`` is
above; ``closed``: the run's last record (``step`` = steps run, ``payload`` = its status)."""


@dataclass(frozen=True)
class BusLogScan:
    """What :func:`scan_bus_log` found: the intact records, and whether the log is complete."""

    records: list[tuple[str, int, int, str, str, bytes]]
    """Every intact record up to the first damaged one."""
    last_step: int | None
    """The last step with an ``end`` record (None: not even step 0 is complete)."""
    closed: int | None
    """Steps run, from the ``closed`` record (None: no closed record: the log is truncated or the run died)."""
    problem: str
    """Why the log is incomplete ('' when it is complete)."""

    def complete(self) -> bool:
        """The log ends with its ``closed`` record and nothing damaged before it."""
        return self.closed is not None and not self.problem


def scan_bus_log(path: Path) -> BusLogScan:
    """Read a ``bus.log``: its intact records, its last complete step and what is wrong with it, if anything."""
    data = Path(path).read_bytes()
    if not data.startswith(BUS_LOG_MAGIC):
        return BusLogScan([], None, None, "not a cosim bus.log (no header)")
    i, records, last, closed, problem = len(BUS_LOG_MAGIC), [], None, None, ""
    while i < len(data):
        if i + 8 > len(data):
            problem = f"cut inside a record header at byte {i}"
            break
        n = int.from_bytes(data[i : i + 4], "little")
        crc = int.from_bytes(data[i + 4 : i + 8], "little")
        body = data[i + 8 : i + 8 + n]
        if len(body) < n:
            problem = f"cut inside a record at byte {i}"
            break
        if zlib.crc32(body) != crc:
            problem = f"a damaged record (checksum) at byte {i}"
            break
        try:
            kind, step, t_ns, av, note, payload = msgspec.msgpack.decode(body)
        except (msgspec.DecodeError, ValueError, TypeError):
            problem = f"an unreadable record at byte {i}"
            break
        if closed is not None:
            problem = f"records after the closed record at byte {i}"
            break
        if kind == "end":
            last = step
        elif kind == "closed":
            closed = step
        records.append((kind, step, t_ns, av, note, payload))
        i += 8 + n
    if not problem and closed is None:
        problem = "no closed record (the file is truncated, or the run was killed)"
    return BusLogScan(records, last, closed, problem)


def read_bus_log(path: Path) -> Iterator[tuple[str, int, int, str, str, bytes]]:
    """Intact records of a ``bus.log``: ``(kind, step, wall_time_ns, av, note, payload)``, up to a damaged one."""
    yield from scan_bus_log(path).records


def complete_bus_log(path: Path, partial: bool = False) -> BusLogScan:
    """:func:`scan_bus_log` for a reader that needs the whole run.

    UserError naming the last complete step when the log is incomplete, unless ``partial`` (then the scan,
    to be cut at ``last_step``).
    """
    try:
        scan = scan_bus_log(path)
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None
    if scan.complete():
        return scan
    upto = "no step is complete" if scan.last_step is None else f"the last complete step is {scan.last_step}"
    if partial and scan.last_step is not None:
        return scan
    hint = "; --partial uses the steps up to it" if scan.last_step is not None else ""
    raise UserError(f"{path}: incomplete: {scan.problem}; {upto}{hint}")


def verify_run(run_dir: Path) -> list[str]:
    """What is wrong with a run folder's data files against its ``summary.json`` (empty: all complete)."""
    run_dir = Path(run_dir)
    try:
        files = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        return [f"{run_dir / 'summary.json'}: no file sizes to check against ({e})"]
    problems = []
    for name, want in files.items():
        p = run_dir / name
        try:
            raw = p.read_bytes()
        except OSError as e:
            problems.append(f"{p}: {e.strerror}")
            continue
        if len(raw) != want["bytes"]:
            problems.append(f"{p}: {len(raw)} bytes, summary.json says {want['bytes']} (truncated or appended)")
        elif hashlib.sha256(raw).hexdigest() != want["sha256"]:
            problems.append(f"{p}: sha256 differs from summary.json (altered)")
    return problems
