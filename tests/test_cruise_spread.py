"""The cruise candidates' predicted spread is their closed loop's (controllers.aif.candidates.cruise_feedback,
controllers.aif.efe.propagate_variance): checked against noisy rollouts of the compiled cruise block itself."""

import numpy as np
import pytest

from controllers.aif.candidates import _cruise_block, cruise_feedback
from controllers.aif.efe import propagate_variance
from cosim.core.dynamics import VehicleParams

P = VehicleParams()
DT, DT_C, T = 0.2, 0.1, 20
SIGMA = np.array([0.042, 0.042, 0.083, 0.091, 0.017]) * np.sqrt(2)  # the shipped predictor's σ_0, 2 periods a step
WALLS = tuple(np.ascontiguousarray(w) for w in (
    np.array([[600.0, 1.2]]), np.array([[-50.0, 1.2]]), np.array([[-50.0, -1.2]]), np.array([[600.0, -1.2]])))
MODEL = (1.0, 1.0, P.max_accel, P.max_steer, P.wheelbase / 2, DT, 0.5 * (DT - DT_C), P.max_reverse_speed,
         P.max_speed, max(DT, 0.5), 1.0)


def _cruise(n, v0, y0, target, rng=None):
    """``n`` cruise rollouts from ``(0, y0)`` at ``v0`` along +x toward ``target`` (speed, offset); with ``rng``
    the plant noise SIGMA is added after every step (x, y, speed, heading)."""
    x, y, v, h = np.zeros(n), np.full(n, y0), np.full(n, v0), np.zeros(n)
    acts, states = np.zeros((n, T, 2)), np.zeros((n, T, 5))
    targets = np.tile(np.asarray(target, dtype=float), (n, 1))
    q = np.array([SIGMA[0], SIGMA[1], np.sqrt(0.5 * (SIGMA[2] ** 2 + SIGMA[3] ** 2)), SIGMA[4]])
    for t in range(T):
        _cruise_block(x, y, v, h, acts, states, 0, targets, *WALLS, float(P.wheelbase), 1.0, t, t + 1,
                      np.zeros((0, T)), *MODEL)
        if rng is not None:
            for a, s in zip((x, y, v, h), q, strict=True):
                a += rng.normal(0.0, s, n)
            states[:, t, 0], states[:, t, 1], states[:, t, 2], states[:, t, 4] = x, y, v, h
    return acts, states


def _predicted(v0, y0, target, closed=True):
    acts, st = _cruise(1, v0, y0, target)
    speeds = np.concatenate([[[v0]], st[:, :-1, 2]], 1)
    fb = cruise_feedback(speeds, acts, P, np.ones(2), DT, DT_C)
    mean = st.copy()
    mean[..., 2], mean[..., 3] = st[..., 2] * np.cos(st[..., 4]), st[..., 2] * np.sin(st[..., 4])
    return propagate_variance(mean, SIGMA**2, DT, P.wheelbase, acts[..., 1], None,
                              (slice(0, 1), fb) if closed else None)[0]


@pytest.mark.parametrize("v0, y0, target", [(13.89, 0.0, (13.89, 0.0)), (3.47, 0.0, (3.47, 0.0)),
                                            (10.0, -0.6, (12.0, 0.6))])
def test_cruise_spread_matches_noisy_closed_loop_rollouts(v0, y0, target):
    """Lateral (y) and longitudinal (x) variance at every step within 10 % of 4000 noisy rollouts of the same
    closed loop; the open-loop propagation is off by far more at speed."""
    _, mc = _cruise(4000, v0, y0, target, np.random.default_rng(7))
    want_x, want_y = mc[..., 0].var(0), mc[..., 1].var(0)
    var = _predicted(v0, y0, target)
    np.testing.assert_allclose(var[:, 1], want_y, rtol=0.1)
    np.testing.assert_allclose(var[:, 0], want_x, rtol=0.1)
    if v0 > 10:
        assert _predicted(v0, y0, target, closed=False)[-1, 1] > 5 * want_y[-1]


def test_closed_loop_lateral_spread_does_not_grow_with_speed():
    """At 13.9 m/s the lateral std after 4 s stays within 1.5 × that at 3.5 m/s and under 0.3 m (open loop it
    is 2.5 times larger, ~1 m): a car steering back to its line does not spread across the road with speed."""
    fast, slow = (np.sqrt(_predicted(v, 0.0, (v, 0.0))[-1, 1]) for v in (13.89, 3.47))
    assert fast < 0.3 and fast < 1.5 * slow
    open_fast, open_slow = (np.sqrt(_predicted(v, 0.0, (v, 0.0), closed=False)[-1, 1]) for v in (13.89, 3.47))
    assert open_fast > 2 * open_slow and open_fast > 3 * fast
