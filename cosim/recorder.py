"""The run folder, written as the run goes.

``DIR/``
  ``config.json``        the resolved scenario and run options (written first, atomically)
  ``trajectories.csv``   one row per vehicle per step, ENU centre frame; flushed every step
  ``events.jsonl``       one JSON object per event (collision, fallback, goal reached, ...); flushed
  ``bus.log``            every bus message (observations, commands, rejects) with step and wall time
  ``summary.json``       written atomically at the end, also after Ctrl-C (``"interrupted": true``)
  ``trajectories.png``   every vehicle's footprint over the lot/road geometry (:mod:`cosim.viz.plot`)

CSV rather than parquet: a row-appending text file survives a crash with every finished step intact and
needs no extra dependency; a 500-vehicle, 10 000-step run is ~300 MB, which tools read in seconds.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec

from cosim.viz.plot import plot_trajectories

__all__ = ["Recorder", "plot_trajectories", "read_bus_log", "write_json_atomic"]

TRAJECTORY_COLUMNS = ("step", "t", "id", "kind", "x", "y", "vx", "vy", "h", "speed")


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` via a temporary file and ``os.replace``: never a half-written file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2, sort_keys=False, default=_jsonable)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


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
        self._traj_f.write(",".join(TRAJECTORY_COLUMNS) + "\n")
        self._events_f = open(self.out / "events.jsonl", "w", encoding="utf-8")
        self._bus_f = open(self.out / "bus.log", "wb")
        self.n_events = 0

    def config(self, cfg: dict) -> None:
        """Write the resolved configuration."""
        write_json_atomic(self.out / "config.json", cfg)

    def event(self, name: str, step: int, t: float, /, **fields: Any) -> None:
        """Append one event ``name`` and flush it (``fields`` may hold any key, ``kind`` too)."""
        rec = {"event": name, "step": step, "t": round(t, 6), **fields}
        self._events_f.write(json.dumps(rec, default=_jsonable) + "\n")
        self._events_f.flush()
        self.n_events += 1

    def step_text(self, text: str) -> None:
        """Append one step's CSV rows (already formatted, see ``TRAJECTORY_COLUMNS``) and flush.

        The bus log is flushed with it: both hold every finished step.
        """
        self._traj_f.write(text)
        self._traj_f.flush()
        self._bus_f.flush()

    def message(self, kind: str, step: int, av: str, payload: bytes, note: str = "") -> None:
        """Append one bus message to ``bus.log`` (see :func:`read_bus_log`)."""
        rec = _bus_encoder.encode((kind, step, time.time_ns(), av, note, payload))
        self._bus_f.write(len(rec).to_bytes(4, "little") + rec)  # one write: no interrupt splits a record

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
BUS_LOG_KINDS = ("obs", "cmd", "rejected", "dropped")
"""``obs``: published observation; ``cmd``: accepted (and applied) command; ``rejected``: invalid payload
(``note`` = reason); ``dropped``: a valid command for another step."""


def read_bus_log(path: Path) -> Iterator[tuple[str, int, int, str, str, bytes]]:
    """Records of a ``bus.log``: ``(kind, step, wall_time_ns, av, note, payload)``; stops at a torn tail."""
    data = Path(path).read_bytes()
    i = 0
    while i + 4 <= len(data):
        n = int.from_bytes(data[i : i + 4], "little")
        if i + 4 + n > len(data):
            break  # a record cut by a crash: everything before it is intact
        kind, step, t_ns, av, note, payload = msgspec.msgpack.decode(data[i + 4 : i + 4 + n])
        yield kind, step, t_ns, av, note, payload
        i += 4 + n
