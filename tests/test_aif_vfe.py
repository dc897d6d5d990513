"""VFE monitor: triggers when the plant differs from the model, and the bounded refinement lowers the error."""

import math

import numpy as np
import pytest

from controllers.aif import AIFConfig, AIFController, NumpyPredictor
from controllers.aif.vfe import VFEConfig, VFEMonitor, threshold_from_validation
from controllers.testing import GoalSeekingPredictor, run_episode
from cosim.core.dynamics import VehicleParams, make_state, step
from networks.geometry import parking_lot

NOISE = np.array([0.02, 0.02, 0.05, 0.05, 0.01])


def transitions(plant, n=120, noise=None, seed=0, steer=0.5):
    rng = np.random.default_rng(seed)
    s = make_state(5.0, 9.5, 3.0, 0.0)
    out = []
    for _ in range(n):
        a = np.array([rng.uniform(-1, 1), rng.uniform(-steer, steer)])
        eps = None if noise is None else rng.normal(0, 1, 5) * noise
        nxt = step(s, a, plant, 0.1, eps)
        out.append((s, a, nxt))
        s = nxt if abs(nxt[0]) < 50 else make_state(5.0, 9.5, 2.0, 0.0)
    return out


def feed(mon, trans, p):
    for k, (s, a, n) in enumerate(trans):
        mon.observe(s, a, n, np.zeros(3), p, 0.1, k)


def test_calibrated_plant_never_triggers():
    p = VehicleParams()
    mon = VFEMonitor(NOISE, VFEConfig())
    feed(mon, transitions(p, noise=NOISE), p)
    assert mon.windowed_error() < 2.0
    assert mon.events == []


@pytest.mark.slow
def test_refinement_lowers_error_with_process_noise():
    p = VehicleParams()
    mon = VFEMonitor(NOISE, VFEConfig(budget_ms=50.0, iters_per_step=60, iterations=60, cooldown=1000))
    feed(mon, transitions(p, noise=5 * NOISE), p)
    kinds = [e["kind"] for e in mon.events]
    assert kinds[:2] == ["vfe_trigger", "vfe_refined"]
    done = mon.events[1]
    assert done["z2_after"] < 0.5 * done["z2_before"]
    assert done["vfe_after"] < done["vfe_before"]
    assert np.all(mon.noise_std > NOISE)  # it learned that the plant is noisier


def test_refinement_lowers_error_with_another_wheelbase():
    """The mean-z² test's path: a shape error the gains explain only in part (the score test off)."""
    declared, plant = VehicleParams(), VehicleParams(wheelbase=4.0)
    mon = VFEMonitor(NOISE, VFEConfig(budget_ms=50.0, iters_per_step=80, iterations=80, cooldown=1000,
                                      score_threshold=math.inf))
    trans = transitions(plant, noise=NOISE, steer=0.75)
    feed(mon, trans, declared)
    done = [e for e in mon.events if e["kind"] == "vfe_refined"]
    assert done and done[0]["z2_after"] < 0.5 * done[0]["z2_before"]
    assert mon.gains[1] < 0.95  # a longer wheelbase turns less: the steering gain fell


def test_refinement_time_is_bounded_per_step():
    p = VehicleParams()
    mon = VFEMonitor(NOISE, VFEConfig(budget_ms=1.0, iters_per_step=100, iterations=40))
    mon.warm_up(p, 0.1)  # torch's import and first Adam step, paid before step 0 as a controller process does
    import time

    worst, steps = 0.0, []
    for k, (s, a, n) in enumerate(transitions(p, noise=5 * NOISE, n=80)):
        left, n_events = mon._iters_left, len(mon.events)
        t0 = time.process_time()  # CPU time: a loaded machine's preemptions are not the monitor's work
        mon.observe(s, a, n, np.zeros(3), p, 0.1, k)
        worst = max(worst, (time.process_time() - t0) * 1e3)
        if any(e["kind"] == "vfe_trigger" for e in mon.events[n_events:]):
            left = 40  # triggered in this step, and worked on at once
        if left:
            steps.append(left - mon._iters_left)
    assert any(e["kind"] == "vfe_refined" for e in mon.events)
    # the 40 iterations spread over steps, each step's share cut by the budget, never the whole refinement
    assert len(steps) >= 2 and max(steps) < 40 and min(steps) >= 1
    assert worst < 25.0  # one Adam step (a few ms at most) past the 1 ms budget


def test_threshold_from_validation():
    z2 = np.random.default_rng(0).chisquare(5, 5000) / 5
    thr = threshold_from_validation(z2, 20)
    assert 1.2 < thr < 2.5


def test_controller_logs_refinement_with_noisy_plant():
    lot = parking_lot("t", 3)
    spot = {s.id: s for s in lot.spots}["B1"]
    c = AIFController(0, GoalSeekingPredictor(), AIFConfig())
    r = run_episode(c, lot, make_state(4.0, 9.5, 1.0, 0.0), spot, [], steps=100, noise_std=3 * NOISE, seed=1,
                    stop_when_parked=1000)
    assert not r.collided
    assert any(e["kind"] == "vfe_refined" for e in c.events)
    assert math.isfinite(c.vfe.noise_std.sum())


def slow_transitions(gains, n=200, seed=0):
    """Parking-speed manoeuvres (≈ 1 m/s) through a plant whose actuator scales the action by ``gains``."""
    p, rng = VehicleParams(), np.random.default_rng(seed)
    s, out = make_state(5.0, 9.5, 1.0, 0.0), []
    for _ in range(n):
        a = np.array([rng.uniform(-1.5, 1.5) - 0.5 * (s[2] - 1.0), rng.uniform(-0.6, 0.6)])
        nxt = step(s, a * np.asarray(gains), p, 0.1)
        out.append((s, a, nxt))
        s = nxt
    return out


def test_a_small_gain_mismatch_is_found_by_the_score_test():
    """0.7 / 0.6 at ≈ 1 m/s changes a step by less than σ: the mean z² stays low, the score test triggers."""
    p, truth = VehicleParams(), np.array([0.7, 0.6])
    mon = VFEMonitor(NOISE * 2, VFEConfig())
    z2 = []
    for k, (s, a, n) in enumerate(slow_transitions(truth)):
        mon.observe(s, a, n, np.zeros(3), p, 0.1, k)
        z2.append(mon.windowed_error())
    trig = [e for e in mon.events if e["kind"] == "vfe_trigger"]
    assert trig and trig[0]["test"] == "score" and trig[0]["z2"] < VFEConfig().threshold
    first = next(e for e in mon.events if e["kind"] == "vfe_refined")
    assert np.all(np.abs(np.array(first["gains"]) - truth) <= 0.1 * truth), first["gains"]
    assert first["z2_after"] < first["z2_before"] and first["vfe_after"] < first["vfe_before"]


def test_an_exact_plant_leaves_the_gains_at_exactly_one():
    p = VehicleParams()
    mon = VFEMonitor(NOISE, VFEConfig())
    for k, (s, a, n) in enumerate(slow_transitions([1.0, 1.0])):
        mon.observe(s, a, n, np.zeros(3), p, 0.1, k)
    assert mon.events == [] and mon.score_statistic() < 1e-6
    assert mon.gains.tolist() == [1.0, 1.0]


def test_gain_estimates_stay_positive_and_bounded():
    p = VehicleParams()
    cfg = VFEConfig(gain_bounds=(0.3, 2.0))
    mon = VFEMonitor(NOISE, cfg)
    for k, (s, a, n) in enumerate(slow_transitions([0.05, 0.05])):
        mon.observe(s, a, n, np.zeros(3), p, 0.1, k)
    assert any(e["kind"] == "vfe_refined" for e in mon.events)
    assert np.all(mon.gains >= 0.3 - 1e-12) and np.all(mon.gains <= 2.0 + 1e-12)


def test_the_planner_keeps_the_trained_noise_after_a_gain_fit():
    """Fitted gains make a deterministic plant's residuals ≈ 0: the monitor's σ shrinks, the planner's stays σ_0."""
    p = VehicleParams()
    for floor in (True, False):
        mon = VFEMonitor(NOISE, VFEConfig(noise_floor=floor))
        for k, (s, a, n) in enumerate(slow_transitions([0.7, 0.6])):
            mon.observe(s, a, n, np.zeros(3), p, 0.1, k)
        assert any(e["kind"] == "vfe_refined" for e in mon.events)
        assert np.all(mon.noise_std < 0.6 * NOISE)
        np.testing.assert_array_equal(mon.planning_noise_std, mon.noise_std0 if floor else mon.noise_std)


def _decision(gains, invert, speed=0.8):
    from controllers.testing import make_observation, parked_cars

    lot = parking_lot("t", 3)
    spots = {s.id: s for s in lot.spots}
    from controllers.predictor import load_predictor

    c = AIFController(0, load_predictor(None), AIFConfig(invert_gains=invert))
    c.vfe.theta[:2] = np.log(gains)
    p = VehicleParams()
    ego = make_state(12.0, 9.5, speed, 0.3)
    obs = make_observation(lot, ego, spots["B1"], parked_cars([spots["B0"]], p), 0, 0.1, p)
    c.reset(obs)
    a = c.act(obs)
    return c, a


def test_the_predictors_proposals_reach_the_plant_as_intended_under_estimated_gains():
    """With ``invert_gains`` a prior candidate's command times the gains is what the nominal controller commands."""
    g = np.array([0.7, 0.6])
    nominal, _ = _decision([1.0, 1.0], True)
    inverted, _ = _decision(g, True)
    scaled, _ = _decision(g, False)
    rows = nominal.last_rollout[0][:AIFConfig().n_prior, 0]  # the first action of each prior candidate
    inside = np.abs(rows / g) < [VehicleParams().max_accel, VehicleParams().max_steer]  # not clipped
    assert inside.sum() >= 10
    got = inverted.last_rollout[0][:AIFConfig().n_prior, 0] * g
    np.testing.assert_allclose(got[inside], rows[inside], rtol=1e-9, atol=1e-12)
    # without the inversion the same proposals are commanded as they are, and the plant gets g times them
    np.testing.assert_allclose(scaled.last_rollout[0][:AIFConfig().n_prior, 0], rows, rtol=1e-9, atol=1e-12)


def test_braking_is_commanded_over_the_throttle_gain():
    c, _ = _decision([0.7, 0.6], True)
    p = VehicleParams()
    np.testing.assert_allclose(c._command(np.array([-0.7, 0.0]), p), [-1.0, 0.0])
    np.testing.assert_allclose(c._command(np.array([-p.max_accel, 0.0]), p), [-p.max_accel, 0.0])  # within bounds
    off, _ = _decision([0.7, 0.6], False)
    np.testing.assert_array_equal(off._command(np.array([-0.7, 0.0]), p), [-0.7, 0.0])


def test_the_turn_radius_ratio_is_the_plants_at_full_lock():
    """Heading change per metre at full lock on the kernel: nominal over steer gain 0.6 is the ratio."""
    from controllers.aif.candidates import turn_radius_ratio

    p = VehicleParams()

    def turn_per_metre(gain):
        s = make_state(0.0, 0.0, 1.0, 0.0)
        for _ in range(10):
            s = step(s, np.array([0.0, gain * p.max_steer]), p, 0.1)
        return s[4] / 1.0  # 1 m at 1 m/s

    assert turn_radius_ratio(1.0, p.max_steer) == 1.0 and turn_radius_ratio(1.5, p.max_steer) == 1.0
    assert math.isclose(turn_radius_ratio(0.6, p.max_steer), turn_per_metre(1.0) / turn_per_metre(0.6), rel_tol=1e-6)


def test_a_wider_turning_circle_adds_the_scaled_manoeuvre_speeds_to_the_nominal_ones():
    """Gain 1: the config's speeds, as they are; gain 0.6: those and each times the radius ratio, capped."""
    from controllers.aif.candidates import manoeuvre_speeds, turn_radius_ratio

    p = VehicleParams()
    cfg = AIFConfig()
    assert manoeuvre_speeds(cfg, 1.0, p) == cfg.primitive_speeds
    r = turn_radius_ratio(0.6, p.max_steer)
    got = manoeuvre_speeds(cfg, 0.6, p)
    assert got == tuple(sorted(cfg.primitive_speeds + tuple(v * r for v in cfg.primitive_speeds)))
    assert manoeuvre_speeds(AIFConfig(invert_gains=False), 0.6, p) == cfg.primitive_speeds
    fast = AIFConfig(primitive_speeds=(1.2, 10.0))
    assert manoeuvre_speeds(fast, 0.6, p) == (1.2, 1.2 * r, 10.0, p.max_speed)


def test_a_wider_turning_circle_keeps_the_short_legs_among_the_candidates():
    """At steer gain 0.6 the held manoeuvres include those at the nominal speeds: a leg of 2 s at 0.4 m/s."""
    from controllers.aif.candidates import generate
    from controllers.preference import Scene
    from controllers.testing import GoalSeekingPredictor, make_observation
    from networks.geometry import parking_lot

    lot = parking_lot("t", 3)
    spot = lot.spots[1]
    p = VehicleParams()
    ego = make_state(spot.x + 3.0, spot.y + 6.0, 0.0, spot.h)
    obs = make_observation(lot, ego, spot, [], 0, 0.1, p)
    goal = np.array([spot.x, spot.y, spot.h])
    cfg = AIFConfig()
    scene = Scene.from_observation(obs, cfg.pref.max_others, 0.2, goal)
    pred = NumpyPredictor(GoalSeekingPredictor())

    def targets(gain):
        c = generate(ego, goal, scene, p, 0.1, np.zeros((20, 2)), np.random.default_rng(0), pred,
                     np.array([1.0, gain]), np.ones(5), cfg, 4)
        states = c.states[c.blocks.manoeuvres]
        return {round(float(np.hypot(*s[-1, 2:4])), 1) for s in states if not (s[:, 2:4] == 0).all()}

    nominal = targets(1.0)
    assert 0.4 in nominal and 0.7 not in nominal
    assert {0.4, 0.7, 1.2, 2.2} <= targets(0.6)


def _neg_log_posterior(mon, theta):
    """½ Σ r̃² + ½ ρ ‖log g − log g_0‖² of the buffer at gains ``exp(theta[:2])`` (σ the monitor's)."""
    s, a, n, _ = (np.stack(c) for c in zip(*mon.buf, strict=True))
    r = n - step(s, a * np.exp(theta[:2]), mon._params, mon._dt)
    r[:, 4] = (r[:, 4] + np.pi) % (2 * np.pi) - np.pi
    prior = theta[:2] - mon.theta0[:2]
    return 0.5 * ((r / mon.noise_std) ** 2).sum() + 0.5 * mon.cfg.prior_precision * prior @ prior


def test_the_score_statistic_is_twice_the_log_posterior_gain_of_a_gauss_newton_step():
    p = VehicleParams()
    mon = VFEMonitor(NOISE, VFEConfig(score_threshold=math.inf))  # observes, never refines
    for k, (s, a, n) in enumerate(slow_transitions([0.97, 0.95], n=100)):
        mon.observe(s, a, n, np.zeros(3), p, 0.1, k)
    T = mon.score_statistic()
    before = mon.theta.copy()
    buf = [np.stack(c) for c in zip(*mon.buf, strict=True)][:3]
    mon._gauss_newton(*buf)
    gain = _neg_log_posterior(mon, before) - _neg_log_posterior(mon, mon.theta)
    assert T > 1.0 and math.isclose(gain, T / 2, rel_tol=0.05), (gain, T)


def test_the_score_is_taken_at_the_refined_gains_after_a_refinement():
    p = VehicleParams()
    mon = VFEMonitor(NOISE * 2, VFEConfig())
    for k, (s, a, n) in enumerate(slow_transitions([0.7, 0.6])):
        mon.observe(s, a, n, np.zeros(3), p, 0.1, k)
        if mon.events:
            break
    trig, done = mon.events
    assert trig["kind"] == "vfe_trigger" and done["kind"] == "vfe_refined" and done["step"] == trig["step"]
    assert len(mon.score) == len(mon.buf)  # the whole buffer's evidence, re-evaluated at the new gains
    for (s, a, n, _), (sc, info) in zip(mon.buf, mon.score, strict=True):
        want_sc, want_info = mon.score_terms(s, a, n, p, 0.1)
        np.testing.assert_allclose(sc, want_sc, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(info, want_info, rtol=1e-6, atol=1e-9)
    assert mon.score_statistic() < 0.1 * VFEConfig().score_threshold  # the fit used the evidence


def lock_transitions(gains, n=100):
    """Full-lock turns, 2 s each way, speeding up to 1.5 m/s and slowing to 0.5 m/s each second."""
    p = VehicleParams()
    s, out = make_state(5.0, 9.5, 0.5, 0.0), []
    for k in range(n):
        target = 0.5 if (k // 10) % 2 == 0 else 1.5
        a = np.array([3.0 * (target - s[2]), p.max_steer * (1 if (k // 20) % 2 == 0 else -1)])
        nxt = step(s, a * np.asarray(gains), p, 0.1)
        out.append((s, a, nxt))
        s = nxt
    return out


def test_a_full_lock_command_shows_a_smaller_steering_gain():
    """At the steering stop a larger gain changes nothing (the kernel clips) and a smaller one turns less:
    the sensitivity is the one from below, and full-lock turns at parking speed trigger within 1.5 s."""
    p = VehicleParams()
    mon = VFEMonitor(NOISE, VFEConfig())
    s = make_state(5.0, 9.5, 1.0, 0.0)
    a = np.array([0.0, p.max_steer])
    sc, info = mon.score_terms(s, a, step(s, a * [1.0, 0.6], p, 0.1), p, 0.1)
    assert info[1, 1] > 1.0 and sc[1] < 0  # the heading fell short of the model's: evidence for g_steer < 1
    truth = np.array([0.7, 0.6])
    for k, (s, a, n) in enumerate(lock_transitions(truth)):
        mon.observe(s, a, n, np.zeros(3), p, 0.1, k)
    refined = [e for e in mon.events if e["kind"] == "vfe_refined"]
    assert refined and refined[0]["step"] <= 15
    near = [e["step"] for e in refined if np.all(np.abs(np.array(e["gains"]) - truth) <= 0.1 * truth)]
    assert near and near[0] - refined[0]["step"] <= 50  # later refinements take the estimate to the truth
    assert np.all(np.abs(mon.gains - truth) <= 0.1 * truth)


def test_the_score_test_false_alarm_rate_is_at_most_its_level():
    """A calibrated plant with the model's gains: T passes 2 ln 20 in at most ≈ 5 % of independent buffers."""
    p = VehicleParams()
    cfg = VFEConfig(score_threshold=math.inf)
    passed = 0
    for seed in range(200):
        mon = VFEMonitor(NOISE, cfg)
        for k, (s, a, n) in enumerate(transitions(p, n=30, noise=NOISE, seed=seed)):
            mon.observe(s, a, n, np.zeros(3), p, 0.1, k)
        passed += mon.score_statistic() > VFEConfig().score_threshold
    assert passed / 200 <= 0.08, passed


def test_unsettled_gains_are_refined_as_information_arrives_and_not_at_rest():
    """After the first refinement the gains are refined again as the transitions carry information (trace
    J̃ᵀJ̃ ≥ ρ), until their posterior std is below 10 %; transitions at rest add none and refine nothing."""
    p, truth = VehicleParams(), np.array([0.7, 0.6])
    mon = VFEMonitor(NOISE, VFEConfig())
    trans = lock_transitions(truth, n=40)
    for k, (s, a, n) in enumerate(trans):
        mon.observe(s, a, n, np.zeros(3), p, 0.1, k)
    tests = [e["test"] for e in mon.events if e["kind"] == "vfe_trigger"]
    assert tests[0] == "score" and "settle" in tests
    settled = mon.gain_std.max() <= VFEConfig().settle_std
    off = VFEMonitor(NOISE, VFEConfig(settle_std=math.inf))  # the 20 : 1 test alone
    for k, (s, a, n) in enumerate(trans):
        off.observe(s, a, n, np.zeros(3), p, 0.1, k)
    # after 4 s the estimate is closer to the truth than with the 20 : 1 test alone
    err = np.abs(np.log(mon.gains / truth)).sum()
    assert err < np.abs(np.log(off.gains / truth)).sum() and (settled or err < 0.2)
    # at rest: an unsettled monitor gets no information and stays where it is
    rest = VFEMonitor(NOISE, VFEConfig())
    for k, (s, a, n) in enumerate(trans[:12]):
        rest.observe(s, a, n, np.zeros(3), p, 0.1, k)
    assert rest.events and rest.gain_std.max() > VFEConfig().settle_std
    n_events, still = len(rest.events), make_state(5.0, 9.5, 0.0, 0.0)
    for k in range(12, 60):
        rest.observe(still, np.zeros(2), step(still, np.zeros(2), p, 0.1), np.zeros(3), p, 0.1, k)
    assert len(rest.events) == n_events
