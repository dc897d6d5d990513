"""Held-out places: the AIF in lots of other sizes than the built-ins, in process (no scenario table needed).

``python bench/place_check.py [--seeds 5] [--direction either]`` builds each lot with
``networks.geometry.parking_lot``, parks cars in the goal's two neighbours, starts the AV at a random pose in
the aisle (seeded) and drives it with the shipped predictor (``controllers.testing.run_episode``, the plant
the bicycle model at 0.1 s). Prints success and contacts per lot.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from controllers.aif import AIFConfig, AIFController
from controllers.aif.adapter import default_predictor
from controllers.testing import run_episode
from cosim.core.dynamics import VehicleParams, make_state
from networks.geometry import parked, parking_lot

LOTS = {
    "2.5x5 m spots, 7 m aisle, 4.5 m car": (parking_lot("narrow", 5, 2.5, 5.0, 7.0), VehicleParams()),
    "4x8 m spots, 20 m aisle, 5 m car": (parking_lot("wide", 4, 4.0, 8.0, 20.0), VehicleParams(length=5.0)),
}
"""The held-out lots and cars."""
FITTED = AIFConfig(approach_row=2.75, approach_lateral=4.5, approach_aisle=8.0, reentry_radius=3.0,
                   reentry_distance=6.0)
"""The distances the built-in lots derive, fixed (``--fitted``): what a lot-blind controller would use."""


def main() -> None:
    """Run every lot over the seeds and print success and contacts."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--direction", default="either", choices=["either", "forward", "reverse"])
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--fitted", action="store_true", help="the built-in lots' distances instead of derived ones")
    args = ap.parse_args()
    pred = default_predictor()
    for name, (lot, p) in LOTS.items():
        ok = contacts = 0
        for seed in range(args.seeds):
            rng = np.random.default_rng(seed)
            spot = lot.spots[1 + int(rng.integers(len(lot.spots) // 2 - 2))]  # a bottom spot with two neighbours
            i = lot.spots.index(spot)
            x0, _, x1, _ = lot.boundary.bounds
            start = make_state(float(rng.uniform(x0 + p.length, x1 - p.length)),
                               lot.aisle_y + float(rng.uniform(-0.25, 0.25)) * lot.aisle_width, 0.0,
                               float(rng.choice([0.0, math.pi])))
            ctrl = AIFController(seed, pred, FITTED if args.fitted else None)
            r = run_episode(ctrl, lot, start, spot, [lot.spots[i - 1], lot.spots[i + 1]], steps=args.steps, params=p,
                            seed=seed, direction=args.direction)
            s = r.states[-1]
            good = r.parked and parked(s[0], s[1], s[4], 0.0, (spot.x, spot.y, spot.h), args.direction)
            ok += good
            contacts += r.collided
            print(f"  {name} seed {seed} {spot.id}: parked={good} contact={r.collided} steps={r.steps}", flush=True)
        tag = ", fitted" if args.fitted else ""
        print(f"{name}, direction {args.direction}{tag}: {ok}/{args.seeds} parked, {contacts} contacts", flush=True)


if __name__ == "__main__":
    main()
