import math

import numpy as np

from controllers.predictor.forward import SamplerConfig, collect
from controllers.predictor.reverse import reverse_dataset, reverse_state
from cosim.core import dynamics as dyn

P = dyn.VehicleParams()


def _replay_errors(dt):
    cfg = SamplerConfig(episodes=60, horizon=80, dt=dt, state_noise_std=(0.0,) * 5)
    tr = reverse_dataset(collect(cfg, 2))
    rep = dyn.step(tr.states, tr.actions, cfg.params, cfg.dt)
    err = rep - tr.next_states
    err[:, 4] = dyn.wrap_angle(err[:, 4])
    return tr, rep, err


def test_reverse_state_keeps_heading_and_negates_speed():
    s = dyn.make_state(1.0, 2.0, 3.0, 0.4)
    r = reverse_state(s)
    assert r[4] == s[4] and r[0] == s[0] and r[1] == s[1]
    assert math.isclose(dyn.speed(r), -3.0)
    np.testing.assert_array_equal(reverse_state(r), s)


def test_replaying_reversed_actions_reproduces_reversed_states():
    tr, rep, err = _replay_errors(0.1)
    # Speed: exact. Heading: exact unless the needed wheel angle is beyond the bound (rare), O(dt²) then.
    np.testing.assert_allclose(dyn.speed(rep), dyn.speed(tr.next_states), atol=1e-9)
    exact_h = np.abs(err[:, 4]) < 1e-9
    assert exact_h.mean() > 0.97
    # Positions: the explicit-Euler truncation error (speed and heading change within one step, O(dt²);
    # the order is checked below); at most a few decimetres at full lock and speed.
    pos = np.hypot(err[:, 0], err[:, 1])
    assert pos.max() < 1.0
    assert np.sqrt((pos**2).mean()) < 0.06


def test_reversal_error_is_second_order_in_dt():
    _, _, e1 = _replay_errors(0.1)
    _, _, e2 = _replay_errors(0.05)
    r1 = np.sqrt((e1[:, :2] ** 2).sum(1).mean())
    r2 = np.sqrt((e2[:, :2] ** 2).sum(1).mean())
    assert r1 / r2 > 3.0  # ≈ 4 for O(dt²)


def test_eq7_flip_is_not_feasible():
    # The paper's eq. 7 reverses the heading to π - h: from that state no action of the bicycle model
    # brings the car back along its own track (the car points elsewhere), unlike S' = [x, y, -vx, -vy, h].
    s0 = dyn.make_state(0.0, 0.0, 4.0, 0.8)
    s1 = dyn.step(s0, np.array([0.0, 0.0]), P, 0.1)
    paper = np.array([s1[0], s1[1], -s1[2], -s1[3], math.pi - s1[4]])
    best = min(
        np.hypot(*(dyn.step(paper, np.array([a, d]), P, 0.1)[:2] - s0[:2]))
        for a in np.linspace(-5, 5, 21)
        for d in np.linspace(-P.max_steer, P.max_steer, 21)
    )
    ours = dyn.step(reverse_state(s1), np.array([0.0, 0.0]), P, 0.1)
    assert best > 0.2
    np.testing.assert_allclose(ours[:2], s0[:2], atol=1e-12)


def test_reversed_order_and_previous_action():
    cfg = SamplerConfig(episodes=10, horizon=40)
    ds = collect(cfg, 4)
    tr = reverse_dataset(ds)
    assert len(tr) == ds.n_transitions
    # Drive 0: first reversed state is the forward end, last reversed next-state the start (reversed).
    states, _ = ds.drive(0)
    sel = tr.drive == 0
    np.testing.assert_allclose(tr.states[sel][0], reverse_state(states[-1]))
    np.testing.assert_allclose(tr.next_states[sel][-1], reverse_state(states[0]))
    np.testing.assert_allclose(tr.states[sel][1:], tr.next_states[sel][:-1])
    np.testing.assert_array_equal(tr.prev_actions[sel][0], 0.0)
    np.testing.assert_allclose(tr.prev_actions[sel][1:], tr.actions[sel][:-1])
    # Same throttle as the forward drive (effective, after the speed clip).
    fwd_thr = ds.drive(0)[1][:, 0][::-1]
    np.testing.assert_allclose(tr.actions[sel][:, 0], np.clip(fwd_thr, -5, 5), atol=1e-9)
