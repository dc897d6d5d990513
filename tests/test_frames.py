import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cosim.core import frames

angles = st.floats(-720, 720, allow_nan=False)
coords = st.floats(-1e4, 1e4, allow_nan=False)


def test_compass_known_values():
    assert frames.compass_to_heading(0.0) == pytest.approx(math.pi / 2)  # north
    assert frames.compass_to_heading(90.0) == pytest.approx(0.0)  # east
    assert abs(frames.compass_to_heading(270.0)) == pytest.approx(math.pi)  # west
    assert frames.heading_to_compass(-math.pi / 2) == pytest.approx(180.0)  # south


def test_front_bumper_is_half_a_length_ahead():
    # a 4 m car facing east with its front bumper at (10, 5) has its centre at (8, 5)
    x, y, h = frames.sumo_to_centre(10.0, 5.0, 90.0, 4.0)
    assert (x, y, h) == pytest.approx((8.0, 5.0, 0.0))
    # facing north (compass 0): centre is below the bumper
    x, y, _ = frames.sumo_to_centre(0.0, 0.0, 0.0, 4.0)
    assert (x, y) == pytest.approx((0.0, -2.0), abs=1e-12)


@given(coords, coords, angles, st.floats(0.5, 20))
def test_round_trip(x, y, angle, length):
    xc, yc, h = frames.sumo_to_centre(x, y, angle, length)
    xf, yf, a2 = frames.centre_to_sumo(xc, yc, h, length)
    assert xf == pytest.approx(x, abs=1e-6)
    assert yf == pytest.approx(y, abs=1e-6)
    assert math.cos(math.radians(a2 - angle)) == pytest.approx(1.0, abs=1e-9)
    assert 0.0 <= a2 < 360.0
