"""In-process decision latency and compute of the aif and mpc controllers: python bench/controller_latency.py

One observation in the 10-spot lot (5 parked cars), the controller's own thread count (torch: 1 thread,
as in a controller process). Prints p50 / p99 / min [ms] per decision, the rollouts (candidate-steps)
and CPU time per decision.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from controllers.aif import AIFConfig, AIFController
from controllers.mpc import MPCConfig, MPPIController
from controllers.testing import GoalSeekingPredictor, make_observation, parked_cars
from controllers.vfe import VFEConfig
from cosim.dynamics import VehicleParams, make_state
from networks.geometry import parking_lot


def latency(ctrl, obs, n: int) -> tuple[float, float, float, float]:
    """p50, p99, min wall [ms] and mean CPU [ms] per decision (after 10 warm-up decisions)."""
    ctrl.reset(obs)
    for _ in range(10):
        ctrl.act(obs)
    wall, cpu = [], []
    for _ in range(n):
        t, c = time.perf_counter(), time.process_time()
        ctrl.act(obs)
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    return float(np.median(wall)), float(np.percentile(wall, 99)), float(min(wall)), float(np.mean(cpu))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=200, help="decisions per controller")
    ap.add_argument("--fake", action="store_true", help="AIF with the goal-seeking fake instead of the predictor")
    args = ap.parse_args()
    lot = parking_lot("p", 5)
    p = VehicleParams()
    sp = lot.spots
    cars = parked_cars([sp[0], sp[2], sp[6], sp[7], sp[8]], p)
    obs = make_observation(lot, make_state(4.0, 9.5, 1.0, 0.0), sp[1], cars, 0, 0.1, p)
    if args.fake:
        pred = GoalSeekingPredictor()
    else:
        import torch

        from controllers.predictor import load_predictor

        torch.set_num_threads(1)
        pred = load_predictor(None)
    # the same observation every decision is no transition: the VFE monitor off (it would refine on it)
    a = AIFController(0, pred, AIFConfig(vfe=VFEConfig(enabled=False)))
    c = a.cfg
    n_aif = c.n_prior + c.n_local + 2 + 2 * len(c.primitive_speeds) * 3 * (4 if c.two_phase else 1)
    m = MPCConfig()
    for name, ctrl, work in (("aif", a, f"{n_aif} candidates x {c.horizon} steps"),
                             ("mpc", MPPIController(0, m), f"{m.samples} x {m.horizon} x {m.iterations} iterations")):
        p50, p99, lo, cpu = latency(ctrl, obs, args.n)
        print(f"{name}: p50 {p50:.2f} p99 {p99:.2f} min {lo:.2f} ms, CPU {cpu:.2f} ms per decision ({work})")


if __name__ == "__main__":
    main()
