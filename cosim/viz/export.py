"""``cosim export``: a run's trajectories in the formats other tools read.

- ``parquet``: one table, the columns of ``trajectories.csv`` typed (``step`` int64, ``t`` float64,
  ``id``/``kind`` string, ``x, y, vx, vy, h, speed`` float64), and the run's ``config.json`` and
  ``summary.json`` in the schema metadata (keys ``cosim.config``, ``cosim.summary``).
- ``fcd``: SUMO floating-car data (``<fcd-export><timestep time><vehicle id x y angle type speed pos lane
  slope/>``) as SUMO writes it: the front bumper's position and the compass angle (cosim.core.frames),
  the vehicle's SUMO type; ``pos``/``lane`` are not recorded (an AV is placed off-lane), written as
  ``0``/``""``; ``slope`` 0 (the networks are flat).
- ``tracks``: INTERACTION-style track CSV, ``track_id, frame_id, timestamp_ms, agent_type, x, y, vx, vy,
  psi_rad, length, width``; ``track_id`` numbers the vehicle ids in the order they first appear in
  ``trajectories.csv`` (from 1), ``frame_id`` is the step, ``agent_type`` ``av`` or the human type.

One row (or ``<vehicle>``) per recorded sample; positions are the ENU centre frame except in FCD.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cosim.core import frames
from cosim.core.errors import UserError
from cosim.viz.folder import RunFolder, agent_class, check_output, json_text, load

FORMATS = ("parquet", "fcd", "tracks")
"""The export formats."""
TRACK_COLUMNS = ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad", "length",
                 "width")  # fmt: skip
"""Columns of the ``tracks`` export."""


def export(run_dir: Path | str, fmt: str, out: Path | str, force: bool = False) -> Path:
    """Write the run folder's trajectories as ``fmt`` to ``out``.

    Raises:
        UserError: an unknown format, a bad run folder or an output path that may not be written.
    """
    if fmt not in FORMATS:
        raise UserError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    run = load(run_dir)
    out = check_output(Path(out), (), force)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        {"parquet": write_parquet, "fcd": write_fcd, "tracks": write_tracks}[fmt](run, tmp)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def write_parquet(run: RunFolder, path: Path) -> None:
    """The trajectories as one Parquet table; ``config.json``/``summary.json`` in the schema metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    c = run.columns
    arrays = {
        "step": pa.array(c["step"], pa.int64()),
        "t": pa.array(c["t"], pa.float64()),
        "id": pa.array(c["id"].tolist(), pa.string()),
        "kind": pa.array(c["kind"].tolist(), pa.string()),
        **{k: pa.array(c[k], pa.float64()) for k in ("x", "y", "vx", "vy", "h", "speed")},
    }
    meta = {"cosim.config": json_text(run.config), "cosim.run_dir": str(run.path)}
    if run.summary is not None:
        meta["cosim.summary"] = json_text(run.summary)
    table = pa.table(arrays).replace_schema_metadata(meta)
    pq.write_table(table, path)


def write_fcd(run: RunFolder, path: Path) -> None:
    """SUMO FCD XML: one ``<timestep>`` per step, one ``<vehicle>`` per recorded sample (front bumper, compass)."""
    c = run.columns
    length, _ = run.length_width()
    step, t = c["step"], c["t"]
    with open(path, "w", encoding="utf-8") as f:
        f.write('<?xml version="1.0" encoding="UTF-8"?>\n')
        f.write("<!-- cosim export: the recorded states of a cosim run, SUMO FCD frame -->\n")
        f.write('<fcd-export xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
                'xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/fcd_file.xsd">\n')  # fmt: skip
        current = None
        for r in range(len(step)):
            if step[r] != current:
                if current is not None:
                    f.write("    </timestep>\n")
                current = step[r]
                f.write(f'    <timestep time="{t[r]:.6f}">\n')
            xf, yf, angle = frames.centre_to_sumo(c["x"][r], c["y"][r], c["h"][r], length[r])
            vid = c["id"][r]
            f.write(
                f'        <vehicle id="{_xml(vid)}" x="{xf:.6f}" y="{yf:.6f}" angle="{angle:.6f}" '
                f'type="{_xml(run.types[vid])}" speed="{c["speed"][r]:.6f}" pos="0.00" lane="" slope="0.00"/>\n'
            )
        if current is not None:
            f.write("    </timestep>\n")
        f.write("</fcd-export>\n")


def _xml(s: str) -> str:
    return s.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;").replace(">", "&gt;")


def track_ids(run: RunFolder) -> dict[str, int]:
    """Track id of each vehicle id: 1, 2, ... in the order of first appearance in ``trajectories.csv``."""
    return {vid: i + 1 for i, vid in enumerate(dict.fromkeys(run.columns["id"].tolist()))}


def write_tracks(run: RunFolder, path: Path) -> None:
    """INTERACTION-style track CSV (:data:`TRACK_COLUMNS`), one row per recorded sample."""
    c = run.columns
    length, width = run.length_width()
    ids = track_ids(run)
    agent = {vid: agent_class(t) for vid, t in run.types.items()}
    ms = np.rint(c["t"] * 1000.0).astype(np.int64)
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(",".join(TRACK_COLUMNS) + "\n")
        for r in range(len(c["step"])):
            vid = c["id"][r]
            f.write(
                f"{ids[vid]},{c['step'][r]},{ms[r]},{agent[vid]},{c['x'][r]:.6f},{c['y'][r]:.6f},{c['vx'][r]:.6f},"
                f"{c['vy'][r]:.6f},{c['h'][r]:.6f},{length[r]:g},{width[r]:g}\n"
            )
