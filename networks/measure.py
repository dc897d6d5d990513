"""Measure SUMO's cost per step and the humans' lateral spread on a road, per lateral resolution.

Run ``python -m networks.measure`` (``--help`` for options); docs/networks.md quotes its output.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from networks.demand import Flow, write_routes
from networks.network import sumo_binary
from networks.road import unmarked_road


def demand(scale: float) -> list[Flow]:
    """Return all four human types in both directions; ``scale`` 1 is 2800 veh/h per direction."""
    rates = {"car": 1800.0, "truck": 200.0, "motorcycle": 600.0, "bicycle": 200.0}
    return [Flow(t, r, v * scale) for r in ("east", "west") for t, v in rates.items()]


def measure(
    resolution: float | None, scale: float, warmup: int, steps: int, work: Path, seed: int = 1
) -> dict[str, float]:
    """Run the road at ``resolution`` (``None``: no sublane model) and time ``steps`` steps of 0.1 s."""
    import libsumo

    net = unmarked_road(lateral_resolution=resolution or 1.0)
    built = net.build(work / "cache")
    routes = write_routes(work / f"r{scale}.rou.xml", net, demand(scale), [], seed)
    args = ["-n", str(built.net_file)]
    if resolution is not None:
        args += ["--lateral-resolution", f"{resolution:g}"]
    libsumo.start(
        [str(sumo_binary("sumo")), *args, "-r", str(routes), "--step-length", "0.1", "--no-step-log", "true",
         "--no-warnings", "true", "--seed", str(seed)]
    )  # fmt: skip
    try:
        for _ in range(warmup):
            libsumo.simulationStep()
        t0 = time.perf_counter()
        counts = []
        for _ in range(steps):
            libsumo.simulationStep()
            counts.append(libsumo.vehicle.getIDCount())
        dt = (time.perf_counter() - t0) / steps
        lat = [libsumo.vehicle.getLateralLanePosition(v) for v in libsumo.vehicle.getIDList()]
    finally:
        libsumo.close()
    return {
        "ms_per_step": 1e3 * dt,
        "vehicles": statistics.mean(counts),
        "lat_std_m": statistics.pstdev(lat) if len(lat) > 1 else 0.0,
    }


def main(argv: list[str] | None = None) -> int:
    """Print one table row per lateral resolution."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--resolutions", default="none,0.4,0.6,0.8,1.0,1.5", help="comma list; none: no sublane")
    p.add_argument("--scales", default="1,3", help="demand multipliers (1 = 2800 veh/h per direction)")
    p.add_argument("--warmup", type=int, default=1500, help="steps before timing (fill the 1 km road)")
    p.add_argument("--steps", type=int, default=300)
    a = p.parse_args(argv)
    print("| demand x | lateral resolution [m] | vehicles | ms/step | lateral std [m] |")
    print("| --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for scale in (float(s) for s in a.scales.split(",")):
            for r in a.resolutions.split(","):
                res = None if r == "none" else float(r)
                m = measure(res, scale, a.warmup, a.steps, Path(tmp))
                cells = [
                    f"{scale:g}",
                    r,
                    f"{m['vehicles']:.0f}",
                    f"{m['ms_per_step']:.2f}",
                    f"{m['lat_std_m']:.2f}",
                ]
                print("| " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
