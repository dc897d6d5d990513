"""In-process decision latency and compute of the aif and mpc controllers: python bench/controller_latency.py

One observation in the 10-spot lot (5 parked cars), the controller's own thread count (torch: 1 thread,
as in a controller process). Prints p50 / p99 / min [ms] per decision, the rollouts (candidate-steps)
and CPU time per decision.

``--breakdown`` adds the AIF's CPU time per part of a decision; ``--variants`` times cheaper AIF settings
round-robin with the default (so that the machine's load hits all alike) and prints their cost ratios.

``--run RUN_DIR [--av AV]`` times the AIF on a recorded run's observations instead (a road or a junction:
``cosim run unmarked-road --steps 300 --out RUN_DIR``): the run's AIF with the VFE monitor on, every recorded
observation of the AV in step order, ``-n`` decisions in all (the run's observations again from the start
when it has fewer), CPU per decision p50 and mean and, with ``--breakdown``, per part.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from controllers.aif import AIFConfig, AIFController
from controllers.aif.vfe import VFEConfig
from controllers.mpc import MPCConfig, MPPIController
from controllers.testing import GoalSeekingPredictor, make_observation, parked_cars
from cosim.core.dynamics import VehicleParams, make_state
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


VARIANTS = {
    "default": {},
    "horizon 16": {"horizon_s": 3.2},
    "fewer candidates (32 prior, 24 local)": {"n_prior": 32, "n_local": 24},
    "no two-phase manoeuvres": {"two_phase": False},
    "10 steps x 0.4 s (requery 2)": {"horizon_s": 4.0, "plan_step_s": 0.4, "requery_s": 0.8},
    "horizon 16, 24 prior, 16 local": {"horizon_s": 3.2, "n_prior": 24, "n_local": 16},
    "the last, no two-phase manoeuvres": {"horizon_s": 3.2, "n_prior": 24, "n_local": 16, "two_phase": False},
}
"""Cheaper AIF settings for ``--variants`` (AIFConfig fields); docs/performance.md says why none is the default."""


_PARTS = [("Scene", "from_observation", "scene"),
          ("aif", "generate", "candidates and rollouts"),
          ("pred", "heads", "  predictor heads (1 + re-queries)"),
          ("aif", "expected_free_energy", "EFE (the parts below)"),
          ("efe", "surprise", "  reward"),
          ("reward", "clearances", "    vehicle clearance"),
          ("reward", "boundary_clearance", "    boundary clearance"),
          ("efe", "propagate_variance", "  variance propagation"),
          ("efe", "ambiguity", "  ambiguity"),
          ("aif", "must_yield", "junction gap acceptance"),
          ("vfe", "observe", "VFE monitor")]
"""(module or object, function, label) of :func:`breakdown`; an indented label is part of the one above."""


def breakdown(ctrl: AIFController, obs, n: int) -> dict[str, float]:
    """CPU [ms] per decision spent in each part of an AIF decision (the parts nest: the EFE holds the reward).

    ``obs`` is one observation, decided ``n`` times, or a list of a run's observations, decided in turn.
    """
    import controllers.aif.controller as aif_mod
    import controllers.aif.efe as efe_mod
    import controllers.preference.objective as reward_mod
    from controllers.preference import Scene

    acc: dict[str, float] = {}
    patched = []

    def wrap(owner, name: str, label: str) -> None:
        f = getattr(owner, name)

        def timed(*a, **k):
            t = time.process_time()
            try:
                return f(*a, **k)
            finally:
                acc[label] = acc.get(label, 0.0) + time.process_time() - t

        patched.append((owner, name, f))
        setattr(owner, name, timed)

    owners = {"aif": aif_mod, "efe": efe_mod, "vfe": ctrl.vfe, "reward": reward_mod, "pred": ctrl.pred, "Scene": Scene}
    for owner, name, label in _PARTS:
        wrap(owners[owner], name, label)
    seq = obs if isinstance(obs, list) else [obs]
    try:
        ctrl.reset(seq[0])
        for _ in range(10 if len(seq) == 1 else 0):
            ctrl.act(seq[0])
        acc.clear()
        t0 = time.process_time()
        for i in range(n):
            if i and i % len(seq) == 0:
                ctrl.reset(seq[0])
            ctrl.act(seq[i % len(seq)])
        total = time.process_time() - t0
    finally:
        for owner, name, f in reversed(patched):
            setattr(owner, name, f)
    order = [label for _, _, label in _PARTS]
    out = {"decision": total, **{k: acc.get(k, 0.0) for k in order}}
    out["rollout loop and the rest"] = total - sum(acc.get(k, 0.0) for k in order if not k.startswith(" "))
    return {k: v / n * 1e3 for k, v in out.items()}


def variants(pred, obs, n: int) -> None:
    """CPU per decision of the :data:`VARIANTS`, measured round-robin, and their ratio to the default."""
    ctrls = {k: AIFController(0, pred, AIFConfig(vfe=VFEConfig(enabled=False), **v)) for k, v in VARIANTS.items()}
    for c in ctrls.values():
        c.reset(obs)
        for _ in range(10):
            c.act(obs)
    cpu: dict[str, list[float]] = {k: [] for k in ctrls}
    for _ in range(n):
        for k, c in ctrls.items():
            t = time.process_time()
            c.act(obs)
            cpu[k].append((time.process_time() - t) * 1e3)
    base = float(np.median(cpu["default"]))
    for k, c in ctrls.items():
        med = float(np.median(cpu[k]))
        print(f"  {k:40s} {len(c.last.G):4d} x {c.last_rollout[0].shape[1]:2d}  CPU p50 {med:5.2f} ms  "
              f"ratio {med / base:.2f}")


def recorded(run_dir: Path, av: str | None) -> tuple[AIFController, list]:
    """The run's AIF controller (as ``cosim redecide`` builds it) and the AV's recorded observations in order."""
    from controllers.registry import make_controller
    from cosim.redecide import open_run

    cfg = json.loads((run_dir / "config.json").read_text())
    av = av or cfg["scenario"]["avs"][0]["id"]
    run = open_run(run_dir, av)
    ctrl = make_controller(run.controller, run.seed)
    if not isinstance(ctrl, AIFController):
        raise SystemExit(f"controller_latency: {run_dir}: a run of {run.controller!r}; expected one of aif")
    return ctrl, [run.observations[s] for s in sorted(run.commands)]


def on_run(args: argparse.Namespace) -> None:
    """``--run``: CPU per decision of the run's AIF on its recorded observations, and its parts."""
    ctrl, seq = recorded(args.run, args.av)
    ctrl.reset(seq[0])
    for o in seq[:3]:  # the first decisions of a scene's kind compile nothing after the factory's warm-up; but
        ctrl.act(o)    # a numba cache made stale by an edit is re-compiled here, not in the timed decisions
    cpu = []
    for i in range(max(args.n, len(seq))):
        if i % len(seq) == 0:
            ctrl.reset(seq[0])
        c = time.process_time()
        ctrl.act(seq[i % len(seq)])
        cpu.append((time.process_time() - c) * 1e3)
    print(f"aif on {args.run} ({len(seq)} observations, {len(cpu)} decisions): CPU p50 {np.median(cpu):.2f} "
          f"mean {np.mean(cpu):.2f} p99 {np.percentile(cpu, 99):.2f} ms per decision "
          f"({len(ctrl.last.G)} candidates at the last)")
    if args.breakdown:
        print("aif CPU per decision by part [ms]:")
        for k, v in breakdown(recorded(args.run, args.av)[0], seq, max(args.n, len(seq))).items():
            print(f"  {k:40s} {v:5.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=200, help="decisions per controller")
    ap.add_argument("--fake", action="store_true", help="AIF with the goal-seeking fake instead of the predictor")
    ap.add_argument("--breakdown", action="store_true", help="the AIF's CPU time per part of a decision")
    ap.add_argument("--variants", action="store_true", help="cheaper AIF settings side by side with the default")
    ap.add_argument("--run", type=Path, help="time the AIF on this recorded run's observations (a road, a junction)")
    ap.add_argument("--av", help="the AV of --run (default: its first)")
    args = ap.parse_args()
    if args.run is not None:
        import torch

        torch.set_num_threads(1)
        on_run(args)
        return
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
    m = MPCConfig()
    for name, ctrl, work in (("aif", a, lambda: f"{len(a.last.G)} candidates x {a.last_rollout[0].shape[1]} steps"),
                             ("mpc", MPPIController(0, m),
                              lambda: f"{m.samples} x {m.horizon_s} s x {m.iterations} iterations")):
        p50, p99, lo, cpu = latency(ctrl, obs, args.n)
        print(f"{name}: p50 {p50:.2f} p99 {p99:.2f} min {lo:.2f} ms, CPU {cpu:.2f} ms per decision ({work()})")
    if args.breakdown:
        print("aif CPU per decision by part [ms]:")
        for k, v in breakdown(AIFController(0, pred, AIFConfig(vfe=VFEConfig(enabled=False))), obs, args.n).items():
            print(f"  {k:40s} {v:5.2f}")
    if args.variants:
        print("aif variants (candidates x planning steps), CPU per decision, round-robin:")
        variants(pred, obs, args.n)


if __name__ == "__main__":
    main()
