"""MPPI baseline: parks in the in-process lot, registered, deterministic."""

import math

import numpy as np

from controllers.mpc import MPPIController
from controllers.registry import make_controller
from controllers.testing import run_episode
from cosim.core.dynamics import make_state
from networks.geometry import parking_lot

LOT = parking_lot("t", 3)
SPOTS = {s.id: s for s in LOT.spots}


def test_mpc_parks_in_empty_lot():
    r = run_episode(MPPIController(0), LOT, make_state(4.0, 9.5, 1.0, 0.0), SPOTS["B1"], [], steps=200)
    assert r.parked and not r.collided


def test_mpc_parks_between_cars_and_is_deterministic():
    start = make_state(16.0, 10.0, 0.5, math.pi)
    runs = [run_episode(make_controller("mpc", 3), LOT, start, SPOTS["B1"], [SPOTS["B0"], SPOTS["B2"]], steps=200)
            for _ in range(2)]
    assert runs[0].parked and not runs[0].collided
    np.testing.assert_array_equal(runs[0].actions, runs[1].actions)
