"""The run folder, written as the run goes.

``DIR/``
  ``config.json``        the resolved scenario and run options (written first, atomically)
  ``trajectories.csv``   one row per vehicle per step, ENU centre frame; flushed every step
  ``events.jsonl``       one JSON object per event (collision, fallback, goal reached, ...); flushed
  ``bus.log``            every bus message (observations, commands, rejects) with step and wall time
  ``summary.json``       written atomically at the end, also after Ctrl-C (``"interrupted": true``)
  ``trajectories.png``   the paths of every AV and the lot/road geometry (like the paper's Fig. 10)

CSV rather than parquet: a row-appending text file survives a crash with every finished step intact and
needs no extra dependency; a 500-vehicle, 10 000-step run is ~300 MB, which tools read in seconds.
"""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec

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

    def event(self, kind: str, step: int, t: float, **fields: Any) -> None:
        """Append one event and flush it."""
        rec = {"event": kind, "step": step, "t": round(t, 6), **fields}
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


def plot_trajectories(out: Path, boundary: Any, spots: list[Any], segments: list[Any], av_ids: list[str]) -> Path:
    """Draw ``trajectories.png`` from ``trajectories.csv``: AV paths over the lot or road geometry."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: dict[str, list[tuple[float, float]]] = {}
    others: list[tuple[float, float]] = []
    with open(out / "trajectories.csv", newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            xy = (float(row["x"]), float(row["y"]))
            if row["kind"] == "av":
                paths.setdefault(row["id"], []).append(xy)
            elif len(others) < 200_000:
                others.append(xy)
    bx, by = boundary.exterior.xy
    w, h = max(bx) - min(bx), max(by) - min(by)
    aspect = max(0.15, min(1.0, h / max(w, 1e-6)))
    fig, ax = plt.subplots(figsize=(10, max(2.5, 10 * aspect)))
    ax.plot(bx, by, color="goldenrod", lw=2, label="boundary")
    for seg in segments:
        sx, sy = seg.polygon.exterior.xy
        ax.plot(sx, sy, color="lightgray", lw=0.6)
    for s in spots:
        px, py = s.polygon().exterior.xy
        ax.plot(px, py, color="gray", lw=0.8)
    if others:
        ox, oy = zip(*others, strict=True)
        ax.scatter(ox, oy, s=0.5, color="tab:orange", alpha=0.3, label="other vehicles")
    for i, av in enumerate(av_ids):
        if av in paths:
            xs, ys = zip(*paths[av], strict=True)
            ax.plot(xs, ys, lw=1.8, color=f"C{(i + 2) % 10}", label=av)
            ax.plot(xs[0], ys[0], "o", color=f"C{(i + 2) % 10}")
            ax.plot(xs[-1], ys[-1], "s", color=f"C{(i + 2) % 10}")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title("AV trajectories (o start, ■ end)")
    fig.tight_layout()
    path = out / "trajectories.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
