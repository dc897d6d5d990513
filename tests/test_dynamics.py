import math

import numpy as np
import pytest
import torch

from cosim.core import dynamics as d

P = d.VehicleParams()
DT = 0.05


def drive(state, action, n, p=P):
    for _ in range(n):
        state = d.step(state, np.asarray(action, dtype=float), p, DT)
    return state


def test_straight_at_zero_steer_keeps_heading_and_line():
    s0 = d.make_state(1.0, 2.0, 3.0, 0.7)
    s = drive(s0, [0.0, 0.0], 100)
    assert s[4] == pytest.approx(0.7)
    assert d.speed(s) == pytest.approx(3.0)
    travelled = np.hypot(s[0] - 1.0, s[1] - 2.0)
    assert travelled == pytest.approx(3.0 * 100 * DT)
    assert math.atan2(s[1] - 2.0, s[0] - 1.0) == pytest.approx(0.7)


@pytest.mark.parametrize("wheelbase", [2.0, 2.7, 4.0])
@pytest.mark.parametrize("steer", [0.2, -0.4])
def test_turning_radius_matches_wheelbase(wheelbase, steer):
    p = d.VehicleParams(wheelbase=wheelbase)
    s = d.make_state(0.0, 0.0, 2.0, 0.0)
    pts = []
    for _ in range(4000):
        s = d.step(s, np.array([0.0, steer]), p, 0.005)
        pts.append(s[:2])
    pts = np.array(pts)
    # least-squares circle through the path: x² + y² = 2ax + 2by + c
    A = np.column_stack([2 * pts[:, 0], 2 * pts[:, 1], np.ones(len(pts))])
    (a, b, c), *_ = np.linalg.lstsq(A, (pts**2).sum(axis=1), rcond=None)
    centre = np.array([a, b])
    radius = math.sqrt(c + a * a + b * b)
    expected = d.turning_radius(steer, p)
    assert radius == pytest.approx(expected, rel=0.01)
    assert np.hypot(*(pts - centre).T).std() < 0.01 * expected  # really a circle
    # the rear axle's radius is L / tan(delta): the classic bicycle relation
    assert math.sqrt(expected**2 - (wheelbase / 2) ** 2) == pytest.approx(wheelbase / math.tan(abs(steer)), rel=1e-9)
    assert np.sign(centre[1]) == np.sign(steer)  # starts east: the centre is left of it for positive steer


def test_bounds_respected():
    rng = np.random.default_rng(0)
    s = d.make_state(0.0, 0.0, 0.0, 0.0)
    for _ in range(2000):
        a = rng.normal(0, 20, size=2)
        prev = s
        s = d.step(s, a, P, DT)
        v0, v1 = d.speed(prev), d.speed(s)
        assert -P.max_reverse_speed - 1e-9 <= v1 <= P.max_speed + 1e-9
        assert abs(v1 - v0) <= P.max_accel * DT + 1e-9
        # heading rate bounded by the steering bound
        beta_max = math.atan(0.5 * math.tan(P.max_steer))
        dh = abs(d.wrap_angle(s[4] - prev[4]))
        assert dh <= abs(v0) * math.sin(beta_max) / (P.wheelbase / 2) * DT + 1e-9
    clipped = d.clip_action(np.array([[100.0, -9.0]]), P)
    assert clipped.tolist() == [[P.max_accel, -P.max_steer]]


def test_reversing_moves_backwards():
    s = d.make_state(0.0, 0.0, -2.0, 0.0)
    s = drive(s, [0.0, 0.0], 10)
    assert s[0] == pytest.approx(-2.0 * 10 * DT)
    assert s[4] == pytest.approx(0.0)


def test_numpy_and_torch_agree_batched():
    rng = np.random.default_rng(1)
    states = np.column_stack([rng.normal(size=(64, 2)), rng.normal(size=(64, 2)), rng.uniform(-3, 3, 64)])
    actions = rng.normal(size=(64, 2))
    out_np = d.step(states, actions, P, 0.1)
    out_t = d.step(torch.tensor(states), torch.tensor(actions), P, 0.1)
    np.testing.assert_allclose(out_np, out_t.numpy(), atol=1e-12)


def test_torch_step_is_differentiable():
    s = torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0])
    a = torch.tensor([0.5, 0.1], requires_grad=True)
    d.step(s, a, P, 0.1)[1].backward()
    assert a.grad is not None and a.grad[1] > 0


def test_braking_action_stops():
    s = d.make_state(0.0, 0.0, 4.0, 0.3)
    for _ in range(200):
        s = d.step(s, d.braking_action(s, P, DT), P, DT)
    assert abs(d.speed(s)) < 1e-9


def test_params_validation():
    with pytest.raises(ValueError, match="wheelbase"):
        d.VehicleParams(wheelbase=0.0)
    with pytest.raises(ValueError, match="max_steer"):
        d.VehicleParams(max_steer=2.0)


def test_one_vehicle_fast_path_equals_the_vectorised_step():
    """step_one / speed_one (Python floats, the simulator's plant) == step / speed on numpy arrays."""
    rng = np.random.default_rng(2)
    n = 500
    states = np.column_stack([rng.normal(0, 50, (n, 2)), rng.normal(0, 6, (n, 2)), rng.uniform(-4, 4, n)])
    # actions beyond the bounds too: both clip the same way
    actions = np.column_stack([rng.normal(0, 8, n), rng.normal(0, 1.5, n)])
    noise = rng.normal(0, 0.05, (n, 5))
    for p in (P, d.VehicleParams(wheelbase=3.5, max_speed=8.0, max_reverse_speed=0.0)):
        for eps in (None, noise):
            batched = d.step(states, actions, p, 0.1, eps)
            one = np.array(
                [d.step_one(states[i], actions[i], p, 0.1, None if eps is None else eps[i]) for i in range(n)]
            )
            np.testing.assert_allclose(one, batched, rtol=0, atol=1e-12)
    np.testing.assert_allclose([d.speed_one(s) for s in states], d.speed(states), rtol=0, atol=1e-12)
    # any sequence of numbers, and the result is plain floats
    out = d.step_one(tuple(states[0]), list(actions[0]), P, 0.1)
    assert all(type(c) is float for c in out) and type(d.speed_one(list(states[0]))) is float
    np.testing.assert_allclose(out, d.step(states[0], actions[0], P, 0.1), rtol=0, atol=1e-12)
