"""Users' lots: the AIF in lots of other sizes than the built-ins, in process (no scenario table needed).

``python bench/place_check.py [--seeds 20] [--first-seed 0] [--direction either forward] [--dt 0.1 0.2] [--lots ...]
[--fitted] [--no-turn-in]``
builds each lot with ``networks.geometry.parking_lot``, parks cars (the goal's two neighbours, and in the
2.5 m lots more, to 5), starts the AV at a random pose in the aisle facing along it (seeded) and drives it
with the shipped predictor (``controllers.testing.run_episode``, the plant the bicycle model at the run's
step; at 0.2 s the 0.1 s predictor resampled, :class:`controllers.predictor.Resampled`). Ends after 60 s.
Runs every lot, direction and step for seed 0, then seed 1, ...; prints one line per episode and, after each
seed, a markdown table of success and contacts per lot, direction and step so far.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

from controllers.aif import AIFConfig, AIFController
from controllers.aif.adapter import default_predictor
from controllers.predictor import Resampled
from controllers.testing import run_episode
from cosim.core.dynamics import VehicleParams, make_state
from networks.geometry import Lot, Spot, parked, parking_lot

LOTS = {
    "1 row, 2.5x5 m spots, 7 m aisle": (parking_lot("one-row", 6, 2.5, 5.0, 7.0, rows=1), VehicleParams(), 5),
    "2 rows, 2.5x5 m spots, 7 m aisle": (parking_lot("two-row", 5, 2.5, 5.0, 7.0), VehicleParams(), 5),
    "4x8 m spots, 20 m aisle, 5 m car": (parking_lot("wide", 4, 4.0, 8.0, 20.0), VehicleParams(length=5.0), 2),
}
"""The users' lots: the lot, the car, and how many cars are parked in it."""
FITTED = AIFConfig(approach_row=2.75, approach_lateral=4.5, approach_aisle=8.0, reentry_radius=3.0,
                   reentry_distance=6.0)
"""The distances the built-in lots derive, fixed (``--fitted``): what a lot-blind controller would use."""
DURATION = 60.0
"""An episode's length [s]."""


def setup(lot: Lot, p: VehicleParams, n_parked: int, seed: int) -> tuple[Spot, list[Spot], np.ndarray]:
    """The goal (a bottom spot with two neighbours), the spots with parked cars and the start (seeded)."""
    rng = np.random.default_rng(seed)
    bottom = [s for s in lot.spots if s.id.startswith("B")]
    i = 1 + int(rng.integers(len(bottom) - 2))
    spot = bottom[i]
    taken = [bottom[i - 1], bottom[i + 1]]
    rest = [s for s in lot.spots if s is not spot and s not in taken]
    extra = rng.permutation(len(rest))[: max(0, n_parked - 2)]
    taken += [rest[j] for j in sorted(extra.tolist())]
    x0, _, x1, _ = lot.boundary.bounds
    start = make_state(float(rng.uniform(x0 + p.length, x1 - p.length)),
                       lot.aisle_y + float(rng.uniform(-0.25, 0.25)) * lot.aisle_width, 0.0,
                       float(rng.choice([0.0, math.pi])))
    return spot, taken, start


def main() -> None:
    """Run every lot, direction and step seed by seed; print each episode and the table after each seed."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20, help="run seeds first-seed .. seeds - 1")
    ap.add_argument("--first-seed", type=int, default=0, help="the first seed to run")
    ap.add_argument("--direction", nargs="+", default=["either", "forward"], choices=["either", "forward", "reverse"])
    ap.add_argument("--dt", nargs="+", type=float, default=[0.1, 0.2], help="step lengths [s]")
    ap.add_argument("--lots", nargs="+", type=int, default=list(range(len(LOTS))), help="indices into LOTS")
    ap.add_argument("--fitted", action="store_true", help="the built-in lots' distances instead of derived ones")
    ap.add_argument("--no-turn-in", action="store_true", help="without the turn-in poses (AIFConfig.turn_in)")
    args = ap.parse_args()
    cfg = FITTED if args.fitted else AIFConfig()
    cfg = dataclasses.replace(cfg, turn_in=not args.no_turn_in)
    pred = default_predictor()
    configs = [(li, dt, direction) for li in args.lots for dt in args.dt for direction in args.direction]
    tally = {c: [0, 0, 0] for c in configs}  # parked, contacts, episodes
    names = list(LOTS)
    # every configuration per seed: a cut-short run still covers them all
    for seed in range(args.first_seed, args.seeds):
        for c in configs:
            li, dt, direction = c
            lot, p, n_parked = LOTS[names[li]]
            model = pred if abs(dt - pred.dt) < 1e-9 else Resampled(pred, dt)
            spot, taken, start = setup(lot, p, n_parked, seed)
            ctrl = AIFController(seed, model, cfg)
            r = run_episode(ctrl, lot, start, spot, taken, steps=round(DURATION / dt), dt=dt, params=p, seed=seed,
                            direction=direction)
            s = r.states[-1]
            good = r.parked and parked(s[0], s[1], s[4], 0.0, (spot.x, spot.y, spot.h), direction)
            t = tally[c]
            t[0] += good
            t[1] += r.collided
            t[2] += 1
            print(f"  {names[li]}, {direction}, {dt:g} s, seed {seed} {spot.id}: parked={good} "
                  f"contact={r.collided} t={r.steps * dt:.1f} s", flush=True)
        print(f"\nafter seed {seed}:\n| lot | direction | step [s] | parked | contacts |\n|---|---|---|---|---|")
        for (li, dt, direction), (ok, contacts, n) in tally.items():
            print(f"| {names[li]} | {direction} | {dt:g} | {ok}/{n} | {contacts} |", flush=True)


if __name__ == "__main__":
    main()
