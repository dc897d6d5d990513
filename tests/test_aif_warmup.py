"""The AIF controller's warm-up and reset: nothing of the made-up decisions reaches a run."""

import math

import numpy as np
import pytest

from controllers.aif import AIFConfig, AIFController
from controllers.testing import GoalSeekingPredictor, make_observation
from cosim.core.dynamics import VehicleParams, make_state
from networks.geometry import parking_lot

LOT = parking_lot("t", 3)
SPOT = next(s for s in LOT.spots if s.id == "B1")


def test_reset_drops_the_behaviour_events_of_earlier_decisions():
    c = AIFController(0, GoalSeekingPredictor(), AIFConfig(reentry_after=0.0))
    p = VehicleParams()
    askew = make_state(SPOT.x + 0.6, SPOT.y, 0.0, SPOT.h + 0.6)  # at rest askew beside the spot: a re-entry
    goal = np.array([SPOT.x, SPOT.y, SPOT.h])
    for k in range(3):
        obs = make_observation(LOT, askew, SPOT, [], k, 0.1, p)
        c.behaviour.subgoal(askew, goal, obs)
    assert [e["kind"] for e in c.behaviour.events] == ["reentry_start"]
    c.reset(make_observation(LOT, make_state(4.0, 9.5, 0.0, 0.0), SPOT, [], 0, 0.1, p))
    assert c.take_events() == []


@pytest.mark.slow
def test_a_registered_controller_starts_without_events_and_with_the_prior_gains():
    from controllers.registry import make_controller

    # seeds whose warm-up decisions start a re-entry in the made-up lot (the warm-up's dummy transitions
    # also refine the gains there; the factory resets them)
    for seed in (2000, 2001):
        c = make_controller("aif", seed)
        assert c.take_events() == []
        np.testing.assert_array_equal(c.vfe.gains, [1.0, 1.0])
        assert math.isfinite(float(c.vfe.gain_std.max()))
