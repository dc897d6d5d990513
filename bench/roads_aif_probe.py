"""What the road mechanisms each do: the AIF controller in-process on the empty `unmarked-road`.

    python bench/roads_aif_probe.py --steps 600 --out runs/roads/aif-probe.json

No SUMO, no bus, no traffic: the AV's bicycle model (cosim.core.dynamics, as in the simulator) and
`controllers.aif.AIFController` with an observation built in the bench (goal = the current segment's exit
pose, the middle of the exit edge when the road is empty; handover when the AV's centre crosses the
exit). Variants change only the observation and configuration, never the controller's code:

- `as-simulator`: the current segment alone as the boundary, the exit as the goal.
- `open-exit`: boundary = current segment ∪ next segment (the exit edge is no wall).
- `open-exit+lookahead-goal`: as `open-exit`, and the goal is the exit pose moved 10 m beyond the exit
  (inside the next segment), so the handover point is not the goal's minimum.
- `open-exit+lookahead-goal+road-speeds`: as the last, and the AIF's
  manoeuvre candidates given road target speeds (`AIFConfig(primitive_speeds=(0.4, 1.2, 6.0, 14.0))`, a
  configuration value, not a code change; the defaults 0.4 and 1.2 m/s are lot speeds).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

VARIANTS = ("as-simulator", "open-exit", "open-exit+lookahead-goal", "open-exit+lookahead-goal+road-speeds")


def probe(variant: str, steps: int, seed: int = 0, start_speed: float = 5.0) -> dict:
    import math

    import networks
    from controllers.registry import make_controller
    from cosim.core import dynamics
    from cosim.core.bus import SCHEMA_VERSION, Observation, VehicleSpec

    net = networks.get("unmarked-road")
    segs = net.segments
    p = dynamics.VehicleParams()
    e0 = segs[0].entry
    state = np.array([e0.x + 5.0, e0.y, start_speed * math.cos(e0.h), start_speed * math.sin(e0.h), e0.h])
    if variant.endswith("road-speeds"):
        from controllers.aif import AIFConfig, AIFController
        from controllers.warmup import warm_up

        ctrl = AIFController(seed, config=AIFConfig(primitive_speeds=(0.4, 1.2, 6.0, 14.0)))
        warm_up(ctrl)
    else:
        ctrl = make_controller("aif", seed)
    ahead = 10.0
    seg, dt = 0, 0.1
    done_t, speeds, xs, boundary_hits = [], [], [], 0
    spec = VehicleSpec(p.length, p.width, p.wheelbase, p.max_accel, p.max_steer, p.max_speed, p.max_reverse_speed)
    t0 = time.perf_counter()
    for k in range(steps):
        cur = segs[min(seg, len(segs) - 1)]
        poly = cur.polygon
        if variant != "as-simulator" and seg + 1 < len(segs):
            poly = poly.union(segs[seg + 1].polygon)
        ex = cur.exit_pose
        goal = (ex.x, ex.y, ex.h)
        if "lookahead-goal" in variant:
            goal = (ex.x + ahead * math.cos(ex.h), ex.y + ahead * math.sin(ex.h), ex.h)
        bnd = tuple((float(x), float(y)) for x, y in poly.exterior.coords[:-1])
        obs = Observation(SCHEMA_VERSION, "probe", k, k * dt, dt, "av0", tuple(map(float, state)), goal, "exit",
                          bnd, (), spec, seg)
        if k == 0:
            ctrl.reset(obs)
        a = ctrl.act(obs)
        state = dynamics.step(state, np.array([a.throttle, a.steer]), p, dt)
        speeds.append(abs(float(dynamics.speed(state))))
        xs.append(float(state[0]))
        fx = state[0] + p.length / 2 * math.cos(state[4])
        if fx > cur.s_end + 0.01 and variant == "as-simulator":
            boundary_hits += 1
        while seg < len(segs):
            e = segs[seg].exit_pose
            if (state[0] - e.x) * math.cos(e.h) + (state[1] - e.y) * math.sin(e.h) <= 0:
                break
            done_t.append(round((k + 1) * dt, 1))
            seg += 1
        if seg >= len(segs):
            break
    xs_a = np.array(xs)
    cur = segs[min(seg, len(segs) - 1)]
    return {
        "variant": variant, "steps": len(xs), "sim_time_s": round(len(xs) * dt, 1),
        "segments_completed": seg, "segments_total": len(segs), "segment_completed_t": done_t,
        "mean_speed_mps": round(float(np.mean(speeds)), 3), "end_x_m": round(float(xs_a[-1]), 2),
        "end_distance_to_exit_m": round(float(cur.exit_pose.x - xs_a[-1]), 2),
        "end_speed_mps": round(speeds[-1], 3),
        "standing_share": round(float(np.mean(np.array(speeds) < 0.5)), 3),
        "front_past_exit_steps": boundary_hits,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    res = []
    for v in args.variants:
        r = probe(v, args.steps)
        print(json.dumps(r), flush=True)
        res.append(r)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
