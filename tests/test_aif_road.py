"""AIF on an unmarked road (issue 5, item 3): the lot-trained controller drives through segments.

A real `cosim run` of `unmarked-road` (libsumo, zenoh, the controller process, human traffic), shortened
with `--steps`; and the road-lot geometry the exit preference relies on (open ends, side walls).
"""

import json
import subprocess
import sys

import numpy as np
import pytest
from shapely.ops import unary_union

import networks
from controllers.reward import _chain_nearest, boundary_edges, road_walls


@pytest.mark.parametrize("name", ["unmarked-road", "unmarked-curve", "unmarked-bottleneck", "unmarked-two-way"])
@pytest.mark.parametrize("joined", [False, True])
def test_road_walls_leave_both_ends_open(name, joined):
    """For every segment, alone or joined with the next, the walls are the two sides: the entry, the exit and
    the far end are open (the centre of each end is well inside both walls)."""
    segs = networks.get(name).segments
    for i, seg in enumerate(segs):
        nxt = segs[i + 1] if joined and i + 1 < len(segs) else None
        poly = unary_union([seg.polygon, nxt.polygon]) if nxt else seg.polygon
        a, b, _ = boundary_edges(np.asarray(poly.exterior.coords[:-1]))
        e = seg.exit_pose
        walls = road_walls(a, b, np.array([e.x, e.y, e.h]))
        assert walls is not None, (name, i)
        for p in (seg.entry, e, (nxt or seg).exit_pose):
            for ca, cb in (walls[:2], walls[2:]):
                d = _chain_nearest(np.array([p.x]), np.array([p.y]), ca, cb)[2][0]
                assert d > 1.0, (name, i, joined, p, d)


def test_aif_drives_through_road_segments(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", "unmarked-road", "--controller", "aif", "--seed", "1",
                        "--steps", "400", "--out", str(out), "--deadline-ms", "1000"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["segments_completed"] >= 4, s
    assert s["collisions"] == 0 and s["sumo_collisions"] == 0 and s["fallback_steps"] == 0, s
    assert s["av_speed_mps"] > 8.0, s
