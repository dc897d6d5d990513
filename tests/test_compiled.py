"""The controllers' compiled loops (numba) against the numpy code they implement: equal to the bit.

Each reference below is the loop's numpy version. A compiled loop performs the same IEEE operations in
the same order, so its results are numpy's exactly, and so are the controllers' decisions
(docs/performance.md, "Controllers"). Where the loop calls sin, cos, tan or atan, that holds where
numpy's float64 versions are the C library's, as on this project's machines (numpy's AVX-512 builds have
their own): ``LIBM`` checks it, and elsewhere the test asks for 1e-12.
"""

import dataclasses
import math

import numpy as np
import pytest

import controllers.preference as reward
from controllers import kernels
from controllers.aif import efe
from controllers.aif.adapter import NumpyPredictor, _goal_frame_features
from controllers.preference import clearance, scene
from cosim.core.dynamics import VehicleParams

P = VehicleParams()
_x = np.random.default_rng(0).uniform(-10, 10, 20000)
LIBM = all(np.array_equal(f(_x), [g(v) for v in _x.tolist()])
           for f, g in ((np.sin, math.sin), (np.cos, math.cos), (np.tan, math.tan), (np.arctan, math.atan)))


def same(a, b, trig: bool = False):
    if trig and not LIBM:
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    else:
        assert np.array_equal(a, b), np.max(np.abs(np.asarray(a, float) - np.asarray(b, float)))


def np_vehicle_clearance(states, scene, poses):
    ox, oy, oh = poses
    dx, dy = ox - states[..., 0, None], oy - states[..., 1, None]
    hl, hw = scene.params.length / 2, scene.params.width / 2
    ohl, ohw = scene.others[:, 5] / 2, scene.others[:, 6] / 2
    h = states[..., 4]
    ec, es = np.cos(h)[..., None], np.sin(h)[..., None]
    oc, os_ = np.cos(oh), np.sin(oh)
    c = np.abs(ec * oc + es * os_)
    s = np.abs(es * oc - ec * os_)
    g1 = np.abs(ec * dx + es * dy) - hl - ohl * c - ohw * s
    g2 = np.abs(ec * dy - es * dx) - hw - ohl * s - ohw * c
    g3 = np.abs(oc * dx + os_ * dy) - ohl - hl * c - hw * s
    g4 = np.abs(oc * dy - os_ * dx) - ohw - hl * s - hw * c
    return np.maximum(np.maximum(g1, g2), np.maximum(g3, g4))


def np_convex_boundary(states, a, b):
    e = b - a
    elen = np.hypot(e[:, 0], e[:, 1])
    nx, ny = -e[:, 1] / elen, e[:, 0] / elen
    ex, ey = states[..., 0, None], states[..., 1, None]
    ec, es = np.cos(states[..., 4])[..., None], np.sin(states[..., 4])[..., None]
    centre = nx * (ex - a[:, 0]) + ny * (ey - a[:, 1])
    support = P.length / 2 * np.abs(nx * ec + ny * es) + P.width / 2 * np.abs(ny * ec - nx * es)
    return (centre - support).min(-1)


def np_propagate_variance(states, nv, dt, wheelbase, steer):
    T = states.shape[-2]
    nv = np.broadcast_to(np.asarray(nv, dtype=float), (*states.shape[:-2], T, 5))
    q_v = 0.5 * (nv[..., 2] + nv[..., 3])
    var_v = np.cumsum(q_v, -1)
    var_v_prev = var_v - q_v
    sin_b = np.sin(np.arctan(0.5 * np.tan(steer)))
    var_h = np.cumsum(nv[..., 4] + (dt * sin_b / (wheelbase / 2)) ** 2 * var_v_prev, -1)
    var_h_prev = var_h - nv[..., 4]
    c, s = np.cos(states[..., 4]), np.sin(states[..., 4])
    v = states[..., 2] * c + states[..., 3] * s
    c2, s2 = c**2, s**2
    lat = (v * dt) ** 2 * var_h_prev
    var_x = np.cumsum(nv[..., 0] + dt**2 * var_v_prev * c2 + lat * s2, -1)
    var_y = np.cumsum(nv[..., 1] + dt**2 * var_v_prev * s2 + lat * c2, -1)
    var_vx = var_v * c2 + v**2 * var_h * s2
    var_vy = var_v * s2 + v**2 * var_h * c2
    return np.stack([var_x, var_y, var_vx + 1e-12, var_vy + 1e-12, var_h], -1)


def np_features(s, g, pos, spd):
    dx, dy = s[:, 0] - g[:, 0], s[:, 1] - g[:, 1]
    cg, sg = np.cos(g[:, 2]), np.sin(g[:, 2])
    ch, sh = np.cos(s[:, 4]), np.sin(s[:, 4])
    rel = s[:, 4] - g[:, 2]
    dist = np.sqrt(dx * dx + dy * dy + 1e-12)
    bx, by = -(ch * dx + sh * dy), -(-sh * dx + ch * dy)
    far = dist > 1e-6
    safe = np.where(far, dist, 1.0)
    return np.stack([(cg * dx + sg * dy) / pos, (-sg * dx + cg * dy) / pos, np.cos(rel), np.sin(rel),
                     (s[:, 2] * ch + s[:, 3] * sh) / spd, (-s[:, 2] * sh + s[:, 3] * ch) / spd,
                     np.where(far, bx / safe, 1.0), np.where(far, by / safe, 0.0), dist / pos], -1).astype(np.float32)


def _scene(others=None, a=None, b=None, convex=True):
    z = np.zeros((0, 2))
    return reward.Scene(np.zeros(3), True, P, 0.2, np.zeros((0, 7)) if others is None else others,
                        z if a is None else a, z if b is None else b, convex)


def _random_scene(rng, spread: float, others_spread: float):
    """Rollouts ``[B, T, 5]``, a scene with 1-8 others of random sizes, and the others' poses ``[T, n]``."""
    B, T, n = rng.integers(1, 40), rng.integers(1, 25), rng.integers(1, 9)
    states = rng.normal(0, spread, (B, T, 5))
    others = np.column_stack([rng.normal(0, others_spread, (n, 5)), rng.uniform(1, 8, n), rng.uniform(0.5, 3, n)])
    scene = _scene(others)
    return states, scene, scene.other_poses(T)


@pytest.mark.parametrize("seed", range(4))
def test_vehicle_clearance_is_numpy_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        states, scene, poses = _random_scene(rng, 5.0, 5.0)
        for s in (states, states[0], states[:, ::-1]):  # a [T, 5] rollout, and a non-contiguous view
            # the cosines of the headings are numpy's in both (Heading.of): the loop has no trigonometry
            same(reward.vehicle_clearance(s, scene, poses), np_vehicle_clearance(s, scene, poses))


@pytest.mark.parametrize("seed", range(4))
def test_convex_boundary_clearance_is_numpy_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        m = rng.integers(3, 9)
        ang = np.sort(rng.uniform(0, 2 * np.pi, m))
        r = rng.uniform(5, 30)
        a, b, convex = reward.boundary_edges(np.column_stack([r * np.cos(ang), r * np.sin(ang)]) + rng.normal(0, 3, 2))
        assert convex
        states = rng.normal(0, 8, (rng.integers(1, 40), rng.integers(1, 25), 5))
        for s in (states, states[0], states[:, ::-1]):
            same(reward.boundary_clearance(s, _scene(a=a, b=b)), np_convex_boundary(s, a, b))


@pytest.mark.parametrize("seed", range(4))
def test_variance_propagation_is_numpy_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    for i in range(50):
        B, T = rng.integers(1, 40), rng.integers(1, 25)
        states, steer = rng.normal(0, 5, (B, T, 5)), rng.uniform(-0.8, 0.8, (B, T))
        nv = rng.uniform(0, 0.1, (B, T, 5)) if i % 2 else rng.uniform(0, 0.1, 5)
        dt = float(rng.uniform(0.05, 0.5))
        got = efe.propagate_variance(states, nv, dt, 2.7, steer)
        same(got, np_propagate_variance(states, nv, dt, 2.7, steer), trig=True)
        one = efe.propagate_variance(states[0], nv[0] if nv.ndim == 3 else nv, dt, 2.7, steer[0])
        same(one, got[0])  # a single rollout is row 0 of the batch
        assert np.all(np.diff(got[..., [0, 1, 4]], axis=-2) >= 0)  # variances only grow along a rollout


def test_predictor_features_are_numpy_bit_for_bit():
    rng = np.random.default_rng(5)
    s = rng.normal(size=(300, 5)) * np.array([5, 5, 2, 2, 3])
    g = rng.normal(size=(300, 3)) * np.array([5, 5, 3])
    g[:20, :2] = s[:20, :2]  # at the goal: the bearing features take their defaults
    out = np.empty((300, 9), dtype=np.float32)
    _goal_frame_features(s, g, 10.0, 5.0, out)
    same(out, np_features(s, g, 10.0, 5.0), trig=True)
    assert np.all(out[:20, 6] == 1.0) and np.all(out[:20, 7] == 0.0)


def test_fast_predictor_heads_are_the_functional_torch_path_bit_for_bit():
    """The heads' features written into a reused tensor and each matmul into a reused output (``out=``, in-place
    activation) are the allocating torch calls they replaced, to the bit, for any batch size and after a sync."""
    torch = pytest.importorskip("torch")
    from controllers.predictor import ModelConfig, MotionPredictor
    from controllers.predictor.model import POS_SCALE, SPEED_SCALE

    module = MotionPredictor(P, 0.1, ModelConfig(hidden=16)).eval()
    pred = NumpyPredictor(module)
    lin = [m for m in module.encoder if isinstance(m, torch.nn.Linear)]
    act = type(module.encoder[1])
    rng = np.random.default_rng(6)
    for n in (1, 40, 1, 7, 40):
        s, g = rng.normal(0, 4, (n, 5)), rng.normal(0, 4, (n, 3))
        with torch.no_grad():
            t = torch.from_numpy(np_features(s, g, float(POS_SCALE), float(SPEED_SCALE)))
            for i, m in enumerate(lin):
                t = torch.addmm(m.bias, t, m.weight.T.contiguous())
                t = act()(t) if i < len(lin) - 1 else t
        h = t.numpy().astype(float)
        c = module.config
        mean, std, noise = pred.heads(s, g)
        same(mean, h[:, :2] * pred._half, trig=True)
        lo, span = c.sigma_floor, 1.0 - 2 * c.reg_eps - c.sigma_floor
        same(std, (lo + span / (1.0 + np.exp(-h[:, 2:4]))) * pred._half, trig=True)
        assert noise.shape == (n, 5) and np.all(noise > 0)
        m2 = pred.heads(s, g, noise=False)[0]
        same(m2, mean)  # the buffers are reused: the earlier results are copies, not views
    with torch.no_grad():
        lin[-1].bias += 0.5  # a refinement changed the model: sync() re-reads it
    pred.sync()
    assert not np.array_equal(pred.heads(s, g)[0], mean)


@pytest.mark.parametrize("n", [0, 1, 2, 5, 7, 8, 9, 16, 17, 40, 129, 300])
def test_sum_in_numpys_order(n):
    """The compiled loops' sums over others or dimensions add in numpy's (pairwise) order: equal to the bit."""
    a = np.random.default_rng(n).normal(0, 1, n) ** 2
    assert kernels.numpy_sum(a, n) == np.sum(a)


def np_ambiguity(var):
    return 0.5 * np.sum(efe._LOG_2PI_E + np.log(var), -1)


def test_ambiguity_is_numpy_bit_for_bit():
    rng = np.random.default_rng(8)
    for shape in [(5,), (7, 5), (30, 20, 5), (3, 4, 9)]:
        var = rng.uniform(1e-6, 4.0, shape)
        same(efe.ambiguity(var), np_ambiguity(var))
    wide, narrow = efe.ambiguity(np.full(5, 2.0)), efe.ambiguity(np.full(5, 1.0))
    assert wide - narrow == pytest.approx(2.5 * math.log(2.0))  # ½ Σ log 2 over five dimensions


def test_plan_perturbations_are_numpys_einsum_bit_for_bit():
    from controllers.planning import ar1_map as _ar1
    from controllers.planning import correlate as _correlate

    rng = np.random.default_rng(9)
    for T, rho in ((20, 0.8), (16, 0.5), (7, 0.95), (1, 0.8)):
        e = rng.standard_normal((40, T, 2))
        same(_correlate(_ar1(T, rho), e), np.einsum("ts,lsk->ltk", _ar1(T, rho), e))
    w = _correlate(_ar1(200, 0.8), rng.standard_normal((400, 200, 1)))
    assert abs(np.std(w) - 1.0) < 0.05  # an AR(1) sequence of unit variance
    assert abs(np.mean(w[:, 1:] * w[:, :-1]) - 0.8) < 0.05  # and lag-one correlation rho


def test_action_heads_are_numpy_bit_for_bit():
    from controllers.aif.adapter import _action_heads

    rng = np.random.default_rng(10)
    h = rng.normal(0, 3, (50, 9)).astype(np.float32)
    half, lo, span = np.array([5.0, 0.785]), 0.05, 0.9
    mean, std = np.empty((50, 2)), np.empty((50, 2))
    _action_heads(h, half, lo, span, mean, std)
    hf = h.astype(float)
    same(mean, hf[:, :2] * half)
    same(std, (lo + span / (1.0 + np.exp(-hf[:, 2:4]))) * half)
    assert np.all((std > lo * half) & (std < (lo + span) * half))  # a sigmoid between the floor and the top


def test_rollout_is_the_numpy_step_bit_for_bit():
    """cosim.core.dynamics.rollout on numpy arrays (compiled) == step after step (numpy), for MPPI's batches."""
    from cosim.core import dynamics as d

    rng = np.random.default_rng(11)
    for p in (P, d.VehicleParams(wheelbase=3.5, max_speed=8.0, max_reverse_speed=0.0)):
        N, T = 64, 20
        s0 = np.column_stack([rng.normal(0, 20, (N, 2)), rng.normal(0, 5, (N, 2)), rng.uniform(-4, 4, N)])
        acts = np.stack([rng.normal(0, 8, (N, T)), rng.normal(0, 1.5, (N, T))], -1)  # beyond the bounds too
        for start in (s0, np.broadcast_to(s0[0], (N, 5))):  # one start for every sample, as MPPI's
            s, ref = start, []
            for t in range(T):
                s = d.step(s, acts[:, t], p, 0.1)
                ref.append(s)
            same(d.rollout(start, acts, p, 0.1), np.stack(ref, -2), trig=True)
        same(d.rollout(s0[0], acts[0], p, 0.1), d.rollout(s0[:1], acts[:1], p, 0.1)[0])


def test_unwrap_is_numpys_bit_for_bit():
    rng = np.random.default_rng(12)
    for m in (1, 2, 5, 21):
        for _ in range(200):
            p = np.cumsum(rng.normal(0, 2.5, m)) % (2 * np.pi) - np.pi  # jumps of either sign across ±π
            same(kernels.unwrap(p), np.unwrap(p))
    p = np.array([3.0, -3.0, 3.0, np.pi, -np.pi])  # the ±π boundary case of np.unwrap
    same(kernels.unwrap(p), np.unwrap(p))
    assert np.all(np.abs(np.diff(kernels.unwrap(p))) <= np.pi)


def test_rollout_glue_is_numpy_bit_for_bit():
    """The AIF's per-block glue: the prior candidates' states for the predictor, their sampled actions,
    and the planned speeds turned into velocities — each against the numpy lines it replaced."""
    from controllers.aif.candidates import _as_states, _sample_block, _velocities

    rng = np.random.default_rng(13)
    x, y, v, h = (rng.normal(0, 5, 60) for _ in range(4))
    same(_as_states(x, y, v, h, 48), np.stack([x[:48], y[:48], v[:48] * np.cos(h[:48]),
                                               v[:48] * np.sin(h[:48]), h[:48]], -1), trig=True)
    mean, std, xi = rng.normal(0, 3, (48, 2)), rng.uniform(-1e-3, 2, (48, 2)), rng.normal(0, 1, (48, 2))
    low, high = P.action_low, P.action_high
    acts = np.zeros((60, 20, 2))
    _sample_block(mean, std, xi, low, high, acts, 4, 8)
    ref = np.minimum(np.maximum(mean + np.maximum(std, 1e-3) * xi, low), high)
    same(acts[:48, 4:8], np.broadcast_to(ref[:, None], (48, 4, 2)))
    assert not acts[:48, :4].any() and not acts[:48, 8:].any() and not acts[48:].any()  # only that block
    states = rng.normal(0, 3, (60, 20, 5))
    want = states.copy()
    ch, sh = np.cos(want[..., 4]), np.sin(want[..., 4])
    vv = want[..., 2].copy()
    want[..., 2], want[..., 3] = vv * ch, vv * sh
    c, s = _velocities(states)
    same(states, want, trig=True)
    same(c, ch, trig=True)
    same(s, sh, trig=True)


def test_reward_terms_match_the_numpy_helpers():
    """The reward loop's goal terms are :func:`references.goal_terms` and its road collision probability is the
    numpy Φ it replaced: with one weight on, R is that term alone, to the bit."""
    import dataclasses

    from references import goal_terms

    from controllers.preference import PreferenceConfig
    from controllers.preference.objective import _normal_cdf_one

    rng = np.random.default_rng(14)
    states = rng.normal(0, 6, (30, 12, 5))
    acts = np.zeros((30, 12, 2))
    zero = {f.name: 0.0 for f in dataclasses.fields(PreferenceConfig) if f.name in (
        "goal", "heading", "speed", "lot_overspeed", "safety", "infeasible", "collide", "smooth", "progress",
        "exit_lateral", "overspeed")}
    for spot in (True, False):
        scene = dataclasses.replace(_scene(), goal=np.array([3.0, -2.0, 0.7]), spot=spot)
        d, e_h, _ = goal_terms(states, scene, PreferenceConfig().lateral)
        only = PreferenceConfig(**{**zero, "goal": 1.0, "heading": 0.0}) if spot else None
        if spot:
            same(reward.reward(states, acts, np.zeros(2), scene, only), -d, trig=True)
        hd = PreferenceConfig(**{**zero, "heading": 2.0})
        u = np.cos(0.7) * (states[..., 0] - 3.0) + np.sin(0.7) * (states[..., 1] + 2.0)
        fade = np.exp(-d / hd.heading_radius) if spot else np.exp(-np.abs(u) / hd.heading_radius)
        same(reward.reward(states, acts, np.zeros(2), scene, hd), -0.0 - 2.0 * e_h * fade if spot
             else 0.0 * u - 0.0 - 2.0 * e_h * fade - 0.0, trig=True)
    x = np.concatenate([rng.normal(0, 3, 500), [0.0, -0.0, 40.0, -40.0]])
    z = np.abs(x) / math.sqrt(2.0)
    t = 1.0 / (1.0 + 0.3275911 * z)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    phi = 0.5 * (1.0 + np.sign(x) * (1.0 - poly * np.exp(-z * z)))
    same(np.array([_normal_cdf_one(v) for v in x]), phi)
    assert abs(_normal_cdf_one(1.0) - 0.8413447) < 2e-7 and _normal_cdf_one(0.0) == 0.5


def np_within_reach(states, scene, poses, reach):
    T = states.shape[-2]
    xy = states[..., :2].reshape(-1, T, 2)
    lo, hi = xy.min(0), xy.max(0)
    ox, oy, _ = poses
    ddx = np.maximum(np.maximum(lo[:, :1] - ox, ox - hi[:, :1]), 0.0)
    ddy = np.maximum(np.maximum(lo[:, 1:] - oy, oy - hi[:, 1:]), 0.0)
    o = scene.others
    bound = (np.hypot(ddx, ddy).min(0) / math.sqrt(2) - max(P.length, P.width) / 2
             - np.hypot(o[:, 5], o[:, 6]) / 2)
    return bound, np.flatnonzero(bound < reach)


@pytest.mark.parametrize("seed", range(3))
def test_reach_filter_is_numpys_bit_for_bit(seed):
    rng = np.random.default_rng(20 + seed)
    for _ in range(50):
        states, scene, poses = _random_scene(rng, 6.0, 15.0)
        others, n = scene.others, len(scene.others)
        want, idx = np_within_reach(states, scene, poses, 2.0)
        got = np.empty(n)
        clearance._reach_bounds(states, *(np.ascontiguousarray(q) for q in poses[:2]), others[:, 5].copy(),
                             others[:, 6].copy(), max(P.length, P.width) / 2, got)
        same(got, want)
        same(clearance.within_reach(states, scene, poses, 2.0), idx)
        same(clearance.within_reach(states[:, ::-1], scene, poses, 2.0),
             np_within_reach(states[:, ::-1], scene, poses, 2.0)[1])  # a non-contiguous view


def np_plan_track(v, now):
    ts = v.plan_t0 - now + v.plan_dt * np.arange(len(v.plan))
    keep = ts > 1e-9
    if not keep.any():
        return None
    poses = np.concatenate([[(v.x, v.y, v.h)], np.asarray(v.plan, dtype=float)[keep]])
    poses[:, 2] = np.unwrap(poses[:, 2])
    return np.concatenate([[0.0], ts[keep]]), poses


def test_plan_track_is_numpys_bit_for_bit():
    from cosim.core.bus import Vehicle

    rng = np.random.default_rng(23)
    for m in (1, 2, 7, 20):
        for _ in range(50):
            plan = tuple(map(tuple, np.column_stack([rng.normal(0, 20, (m, 2)), rng.uniform(-np.pi, np.pi, m)])))
            v = Vehicle("av1", "av", *rng.normal(0, 10, 4), float(rng.uniform(-np.pi, np.pi)), 4.5, 1.8,
                        plan=plan, plan_t0=float(rng.uniform(0, 2)), plan_dt=0.2)
            now = float(rng.uniform(0, 2 + 0.2 * m))
            got, want = scene.plan_track(v, now), np_plan_track(v, now)
            assert (got is None) == (want is None)
            if want is not None:
                same(got[0], want[0])
                same(got[1], want[1])


def test_local_candidates_are_numpys_bit_for_bit():
    from controllers.planning import ar1_map as _ar1
    from controllers.planning import perturb as _perturb

    rng = np.random.default_rng(24)
    m, e = _ar1(20, 0.8), rng.standard_normal((40, 20, 2))
    plan = rng.normal(0, 2, (40, 2))[::2]  # a strided view, as the plan at the planning step is
    std, low, high = np.array([2.0, 0.35]), P.action_low, P.action_high
    acts = np.zeros((100, 20, 2))
    _perturb(m, e, plan, std, low, high, acts, 50)
    same(acts[50:90], np.minimum(np.maximum(plan + np.einsum("ts,lsk->ltk", m, e) * std, low), high))
    assert not acts[:50].any() and not acts[90:].any()


def test_one_noise_level_is_the_same_as_it_broadcast():
    """Σ given once ``[5]`` (the AIF's) is read in place; the variances are those of it repeated per state."""
    rng = np.random.default_rng(25)
    states, steer, nv = rng.normal(0, 3, (30, 20, 5)), rng.normal(0, 0.4, (30, 20)), rng.uniform(1e-4, 0.1, 5)
    full = np.ascontiguousarray(np.broadcast_to(nv, (30, 20, 5)))
    same(efe.propagate_variance(states, nv, 0.2, 2.7, steer), efe.propagate_variance(states, full, 0.2, 2.7, steer))
    same(efe.propagate_variance(states, nv, 0.2, 2.7, steer), np_propagate_variance(states, nv, 0.2, 2.7, steer),
         trig=True)


def test_one_previous_action_is_the_same_as_it_broadcast():
    from controllers.preference import PreferenceConfig

    rng = np.random.default_rng(26)
    states, acts, prev = rng.normal(0, 5, (20, 10, 5)), rng.normal(0, 1, (20, 10, 2)), np.array([0.7, -0.2])
    scene = _scene(np.column_stack([rng.normal(0, 5, (3, 5)), np.full(3, 4.5), np.full(3, 1.8)]))
    cfg = PreferenceConfig()
    same(reward.reward(states, acts, prev, scene, cfg),
         reward.reward(states, acts, np.broadcast_to(prev, (20, 2)), scene, cfg))
    assert not np.array_equal(reward.reward(states, acts, prev, scene, cfg),
                              reward.reward(states, acts, prev + 1.0, scene, cfg))  # prev is read


def test_the_vfe_error_on_floats_is_numpys_bit_for_bit():
    from controllers.aif.vfe import VFEConfig, VFEMonitor
    from cosim.core.dynamics import wrap_angle

    rng = np.random.default_rng(28)
    mon = VFEMonitor(rng.uniform(0.01, 0.2, 5), VFEConfig())
    mon.theta[:] += rng.normal(0, 0.1, 7)  # gains and noise levels other than the trained ones
    for _ in range(300):
        s = np.concatenate([rng.normal(0, 10, 2), rng.normal(0, 3, 2), rng.uniform(-4, 4, 1)])
        a, nxt = rng.normal(0, 3, 2), s + rng.normal(0, 0.3, 5)
        nxt[4] = rng.uniform(-4, 4)  # headings across ±π
        r = nxt - mon.predict(s, a, P, 0.1)
        r[4] = wrap_angle(r[4])
        same(mon.standardized_error(s, a, nxt, P, 0.1), float(np.mean((r / mon.noise_std) ** 2)), trig=True)
        mon.z2.append(mon.standardized_error(s, a, nxt, P, 0.1))
        same(mon.windowed_error(), float(np.mean(mon.z2)))


def test_interpolation_is_numpys_bit_for_bit():
    rng = np.random.default_rng(29)
    for m in (1, 2, 3, 8, 21):
        for _ in range(200):
            xp = np.cumsum(rng.uniform(1e-3, 0.5, m)) - rng.uniform(0, 1)
            if m > 2 and rng.random() < 0.3:
                xp[1] = xp[2]  # a repeated knot: non-decreasing is enough
            fp = rng.normal(0, 10, m)
            vs = np.concatenate([rng.uniform(xp[0] - 1, xp[-1] + 1, 20), xp, [np.nan]])  # the knots themselves too
            got, want = np.array([kernels.interp(v, xp, fp) for v in vs]), np.interp(vs, xp, fp)
            assert np.array_equal(got, want, equal_nan=True), (m, got - want)


def test_other_poses_along_plans_are_numpys_bit_for_bit():
    rng = np.random.default_rng(30)
    for _ in range(100):
        n, T = rng.integers(1, 8), rng.integers(1, 25)
        others = np.column_stack([rng.normal(0, 5, (n, 5)), rng.uniform(1, 8, n), rng.uniform(0.5, 3, n)])
        plans = []
        for _ in range(n):
            m = rng.integers(1, 20)
            ts = np.concatenate([[0.0], np.cumsum(rng.uniform(0.05, 0.3, m - 1))]) if m > 1 else np.zeros(1)
            plans.append((ts, rng.normal(0, 5, (m, 3))) if rng.random() < 0.6 else None)
        scene = dataclasses.replace(_scene(others), dt=float(rng.uniform(0.05, 0.3)), plans=tuple(plans))
        tau = np.arange(1, T + 1)[:, None] * scene.dt
        want = [others[:, 0] + others[:, 2] * tau, others[:, 1] + others[:, 3] * tau,
                np.broadcast_to(others[:, 4], (T, n)).copy()]
        for j, pl in enumerate(plans):
            if pl is not None:
                for k in range(3):
                    want[k][:, j] = np.interp(tau[:, 0], pl[0], pl[1][:, k])
        for got, ref in zip(scene.other_poses(T), want, strict=True):
            same(got, ref)


def test_action_nll_is_numpys_bit_for_bit():
    rng = np.random.default_rng(31)
    a = rng.normal(0, 3, (60, 2))
    for mean, std in ((rng.normal(0, 1, (1, 2)), rng.uniform(1e-3, 2, (1, 2))),
                      (rng.normal(0, 1, 2), rng.uniform(1e-3, 2, 2)),
                      (rng.normal(0, 1, (60, 2)), rng.uniform(1e-3, 2, (60, 2)))):
        z = (a - mean) / std
        want = np.sum(0.5 * z**2 + np.log(std) + 0.5 * math.log(2 * math.pi), -1)
        for acts in (a, np.ascontiguousarray(np.stack([a, a], 1))[:, 0]):  # and a strided view, as the AIF's
            same(efe.action_nll(acts, mean, std), want)


# --- a road's walls and frame, the cruise candidates, the boundary of a segment and of a non-convex polygon ---


def np_chain_nearest(px, py, ca, cb):
    e = cb - ca
    el2 = np.maximum(e[:, 0] ** 2 + e[:, 1] ** 2, 1e-12)
    dx, dy = px[..., None] - ca[:, 0], py[..., None] - ca[:, 1]
    t = np.clip((dx * e[:, 0] + dy * e[:, 1]) / el2, 0.0, 1.0)
    rx, ry = dx - t * e[:, 0], dy - t * e[:, 1]
    d2 = rx * rx + ry * ry
    j = np.argmin(d2, -1)[..., None]
    qx = np.take_along_axis(ca[:, 0] + t * e[:, 0], j, -1)[..., 0]
    qy = np.take_along_axis(ca[:, 1] + t * e[:, 1], j, -1)[..., 0]
    ex, ey = e[j[..., 0], 0], e[j[..., 0], 1]
    side = ex * (py - qy) - ey * (px - qx)
    dist = np.sqrt(np.take_along_axis(d2, j, -1)[..., 0])
    return qx, qy, np.where(side >= 0, dist, -dist)


def np_road_frame(px, py, walls):
    la, lb, ra, rb = walls
    lx, ly, _ = np_chain_nearest(px, py, la, lb)
    rx, ry, _ = np_chain_nearest(px, py, ra, rb)
    wx, wy = lx - rx, ly - ry
    w = np.maximum(np.hypot(wx, wy), 1e-9)
    nx, ny = wx / w, wy / w
    cx, cy = 0.5 * (lx + rx), 0.5 * (ly + ry)
    lat = (px - cx) * nx + (py - cy) * ny
    return cx, cy, nx, ny, lat, 0.5 * w


def np_cruise_action(x, y, v, h, targets, walls, p, dt):
    cx, cy, nx, ny, _, _ = np_road_frame(x, y, walls)
    ld = np.maximum(6.0, 0.8 * np.abs(v))
    ax, ay = cx + ny * ld, cy - nx * ld
    cx, cy, nx, ny, _, _ = np_road_frame(ax, ay, walls)
    tx, ty = cx + nx * targets[:, 1], cy + ny * targets[:, 1]
    alpha = (np.arctan2(ty - y, tx - x) - h + math.pi) % (2 * math.pi) - math.pi
    dist = np.maximum(np.hypot(tx - x, ty - y), 1e-3)
    sin_b = np.clip(p.wheelbase * np.sin(alpha) / dist, -0.99, 0.99)
    steer = np.clip(np.arctan(2.0 * np.tan(np.arcsin(sin_b))), -p.max_steer, p.max_steer)
    thr = np.clip((targets[:, 0] - v) / max(dt, 0.5), -p.max_accel, p.max_accel)
    return np.stack([thr, steer], -1)


def np_wall_signed(px, py, ca, cb):
    """A point's signed distance to a wall (inside on the left); at a vertex between two edges inside when
    on the left of either at a right turn, of both at a left turn."""
    e = cb - ca
    m = len(ca)
    el2 = np.maximum(e[:, 0] ** 2 + e[:, 1] ** 2, 1e-12)
    dx, dy = px[..., None] - ca[:, 0], py[..., None] - ca[:, 1]
    t = np.clip((dx * e[:, 0] + dy * e[:, 1]) / el2, 0.0, 1.0)
    rx, ry = dx - t * e[:, 0], dy - t * e[:, 1]
    d2 = rx * rx + ry * ry
    j = np.argmin(d2, -1)
    tj = np.take_along_axis(t, j[..., None], -1)[..., 0]
    qx, qy = ca[j, 0] + tj * e[j, 0], ca[j, 1] + tj * e[j, 1]
    side = e[j, 0] * (py - qy) - e[j, 1] * (px - qx)
    i1 = np.where((tj == 1.0) & (j + 1 < m), j, np.where((tj == 0.0) & (j > 0), j - 1, -1))
    ia, ib = np.clip(i1, 0, m - 1), np.clip(i1 + 1, 0, m - 1)
    s1 = e[ia, 0] * (py - qy) - e[ia, 1] * (px - qx)
    s2 = e[ib, 0] * (py - qy) - e[ib, 1] * (px - qx)
    turn = e[ia, 0] * e[ib, 1] - e[ia, 1] * e[ib, 0]
    inside = np.where(i1 >= 0, np.where(turn < 0, (s1 >= 0) | (s2 >= 0), (s1 >= 0) & (s2 >= 0)), side >= 0)
    dist = np.sqrt(np.take_along_axis(d2, j[..., None], -1)[..., 0])
    return np.where(inside, dist, -dist)


def np_shape_terms(states, best, verts, ea, ee, elen):
    """The corners' clearance ``best`` with the vertices' signed distances to the rectangle and the
    separating-axis gaps of the edges crossing it with both ends outside."""
    hl, hw = P.length / 2, P.width / 2
    xb, yb = states[..., 0, None], states[..., 1, None]
    c, s = np.cos(states[..., 4])[..., None], np.sin(states[..., 4])[..., None]
    dx, dy = verts[:, 0] - xb, verts[:, 1] - yb
    du, dw = np.abs(c * dx + s * dy) - hl, np.abs(c * dy - s * dx) - hw
    vg = np.where((du <= 0) & (dw <= 0), np.maximum(du, dw), np.hypot(np.maximum(du, 0.0), np.maximum(dw, 0.0)))
    x0, y0, ex, ey = ea[:, 0], ea[:, 1], ee[:, 0], ee[:, 1]
    u0, w0 = c * (x0 - xb) + s * (y0 - yb), c * (y0 - yb) - s * (x0 - xb)
    u1, w1 = u0 + (c * ex + s * ey), w0 + (c * ey - s * ex)
    gu = np.maximum(np.minimum(u0, u1) - hl, -hl - np.maximum(u0, u1))
    gw = np.maximum(np.minimum(w0, w1) - hw, -hw - np.maximum(w0, w1))
    out0 = (np.abs(u0) > hl) | (np.abs(w0) > hw)
    out1 = (np.abs(u1) > hl) | (np.abs(w1) > hw)
    cc = np.abs(ex * (y0 - yb) - ey * (x0 - xb))
    gn = (cc - hl * np.abs(ex * s - ey * c) - hw * np.abs(ex * c + ey * s)) / np.where(elen > 0, elen, 1.0)
    g = np.where(elen > 0, np.maximum(np.maximum(gu, gw), gn), np.maximum(gu, gw))
    eg = np.where(out0 & out1 & (gu < 0) & (gw < 0) & (g < 0), g, np.inf)
    return np.where(np.isnan(best), best, np.minimum(np.minimum(best, vg.min(-1)), eg.min(-1)))


def np_wall_clearance(states, walls, shapes=True):
    hl, hw = P.length / 2, P.width / 2
    ax, ay = np.array([1.0, 1.0, -1.0, -1.0]) * hl, np.array([-1.0, 1.0, 1.0, -1.0]) * hw
    ex, ey = states[..., 0, None], states[..., 1, None]
    ec, es = np.cos(states[..., 4])[..., None], np.sin(states[..., 4])[..., None]
    px, py = ex + ec * ax - es * ay, ey + es * ax + ec * ay
    la, lb, ra, rb = walls
    best = np.minimum(np_wall_signed(px, py, la, lb), np_wall_signed(px, py, ra, rb)).min(-1)
    if not shapes:  # the corners alone
        return best
    verts = np.concatenate([la, lb[-1:], ra, rb[-1:]])
    ea, eb = np.concatenate([la, ra]), np.concatenate([lb, rb])
    ee = eb - ea
    return np_shape_terms(states, best, verts, ea, ee, np.hypot(ee[:, 0], ee[:, 1]))


def np_polygon_clearance(states, a, b, shapes=True):
    hl, hw = P.length / 2, P.width / 2
    e = b - a
    elen = np.hypot(e[:, 0], e[:, 1])
    ax, ay = np.array([1.0, 1.0, -1.0, -1.0]) * hl, np.array([-1.0, 1.0, 1.0, -1.0]) * hw
    ex, ey = states[..., 0, None], states[..., 1, None]
    ec, es = np.cos(states[..., 4])[..., None], np.sin(states[..., 4])[..., None]
    px = (ex + ec * ax - es * ay)[..., None]
    py = (ey + es * ax + ec * ay)[..., None]
    t = np.clip(((px - a[:, 0]) * e[:, 0] + (py - a[:, 1]) * e[:, 1]) / elen**2, 0.0, 1.0)
    dist = np.hypot(px - a[:, 0] - t * e[:, 0], py - a[:, 1] - t * e[:, 1]).min(-1)
    y0, y1 = a[:, 1], b[:, 1]
    straddle = (y0 > py) != (y1 > py)
    xcross = a[:, 0] + (py - y0) * e[:, 0] / np.where(e[:, 1] == 0, 1e-12, e[:, 1])
    inside = (np.sum(straddle & (px < xcross), -1) % 2) == 1
    best = np.where(inside, dist, -dist).min(-1)
    return np_shape_terms(states, best, a, a, e, elen) if shapes else best


def _band(rng, m: int):
    """A random curved road band: its walls ``(left_a, left_b, right_a, right_b)`` (inside on the left of
    each edge) from a centre line of ``m`` pieces, and the band's polygon (counter-clockwise)."""
    h = np.cumsum(np.concatenate([[rng.uniform(-np.pi, np.pi)], rng.normal(0, 0.3, m - 1)]))
    step = rng.uniform(2, 40, m)
    c = np.concatenate([rng.normal(0, 50, (1, 2)), np.cumsum(np.stack([step * np.cos(h), step * np.sin(h)], -1), 0)])
    c[1:] += c[0]
    hh = np.concatenate([h, h[-1:]])
    half = rng.uniform(2, 8)
    n = np.stack([-np.sin(hh), np.cos(hh)], -1) * half
    right, left = c - n, (c + n)[::-1]
    poly = np.concatenate([right, left])
    return (left[:-1], left[1:], right[:-1], right[1:]), poly, c


def _points_near(rng, c, n: int, spread: float):
    """Points ``[n]`` near a centre line ``c``: some on its vertices exactly (ties between two pieces)."""
    k = rng.integers(0, len(c), n)
    px, py = c[k, 0] + rng.normal(0, spread, n), c[k, 1] + rng.normal(0, spread, n)
    on = rng.random(n) < 0.1
    px[on], py[on] = c[k[on], 0], c[k[on], 1]
    return px, py


@pytest.mark.parametrize("seed", range(4))
def test_chain_nearest_and_road_frame_are_numpys_bit_for_bit(seed):
    from controllers.preference.geometry import chain_nearest

    rng = np.random.default_rng(100 + seed)
    for _ in range(40):
        walls, _, c = _band(rng, int(rng.integers(1, 30)))
        px, py = _points_near(rng, c, 200, 10.0)
        for a, b in ((walls[0], walls[1]), (walls[2], walls[3]), (c[:-1], c[1:])):
            for got, want in zip(chain_nearest(px, py, a, b), np_chain_nearest(px, py, a, b), strict=True):
                same(got, want)
        scene = dataclasses.replace(_scene(), walls=walls)
        for got, want in zip(reward.road_frame(px, py, scene), np_road_frame(px, py, walls), strict=True):
            same(got, want)
        q = (px.reshape(20, 10), py.reshape(20, 10))  # any shape of points
        same(reward.road_frame(*q, scene)[4], np_road_frame(*q, walls)[4])
    # a zero-length edge (el² floored at 1e-12) and two equally near edges (the first wins)
    a, b = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]]), np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    px, py = np.array([2.0, 1.0, 0.5, 1.5, 1.0]), np.array([-1.0, 0.0, 0.5, 0.5, -0.5])
    for got, want in zip(chain_nearest(px, py, a, b), np_chain_nearest(px, py, a, b), strict=True):
        same(got, want)


@pytest.mark.parametrize("seed", range(3))
def test_cruise_candidates_are_numpys_bit_for_bit(seed):
    """The compiled cruise block (pure pursuit and rollout per step) against the numpy action and the rollout."""
    from controllers.aif.candidates import _cruise_block, _rollout

    rng = np.random.default_rng(200 + seed)
    for _ in range(10):
        walls, _, c = _band(rng, int(rng.integers(1, 20)))
        B, c0, T = 30, 18, 10
        x, y = _points_near(rng, c, B, 3.0)
        v, h = rng.uniform(-2, 15, B), rng.uniform(-np.pi, np.pi, B)
        targets = np.column_stack([rng.uniform(0, 14, B - c0), rng.normal(0, 2, B - c0)])
        inv = np.array([1.0, 1.0]) if rng.random() < 0.5 else 1.0 / rng.uniform(0.5, 1.0, 2)  # the VFE's gains
        model = (1.0, rng.uniform(0.8, 1.2), P.max_accel, P.max_steer, P.wheelbase / 2, 0.2, 0.05,
                 P.max_reverse_speed, P.max_speed, 0.5, float(inv[0]))
        prim_v = np.zeros((0, T))
        got = [q.copy() for q in (x, y, v, h)] + [np.zeros((B, T, 2)), np.zeros((B, T, 5))]
        want = [q.copy() for q in got]
        cw = tuple(np.ascontiguousarray(w) for w in walls)
        _cruise_block(*got, c0, targets, *cw, float(P.wheelbase), float(inv[1]), 2, 7, prim_v, *model)
        wx, wy, wv, wh, wa, ws = want
        for t in range(2, 7):
            wa[c0:, t] = np.clip(np_cruise_action(wx[c0:], wy[c0:], wv[c0:], wh[c0:], targets, walls, P, 0.2) * inv,
                                 P.action_low, P.action_high)
            _rollout(wx, wy, wv, wh, wa, ws, c0, B, t, t + 1, -1, B, prim_v, *model)
        for g, w in zip(got, want, strict=True):
            same(g, w, trig=True)
        assert not got[4][:c0].any() and got[4][c0:, 2:7].any()  # only the cruise rows, only those steps


@pytest.mark.parametrize("seed", range(3))
def test_segment_and_polygon_boundary_clearance_are_numpys_bit_for_bit(seed):
    rng = np.random.default_rng(300 + seed)
    for _ in range(30):
        walls, poly, c = _band(rng, int(rng.integers(1, 20)))
        a, b, convex = reward.boundary_edges(poly)
        B, T = int(rng.integers(1, 30)), int(rng.integers(1, 20))
        x, y = _points_near(rng, c, B * T, 4.0)
        states = np.concatenate([np.stack([x, y], -1).reshape(B, T, 2), rng.normal(0, 3, (B, T, 2)),
                                 rng.uniform(-np.pi, np.pi, (B, T, 1))], -1)
        seg = dataclasses.replace(_scene(a=a, b=b, convex=convex), walls=walls)
        poly_scene = _scene(a=a, b=b, convex=False)
        for s in (states, states[0], states[:, ::-1]):
            same(reward.boundary_clearance(s, seg), np_wall_clearance(s, walls))
            same(reward.boundary_clearance(s, poly_scene), np_polygon_clearance(s, a, b))
    # a repeated vertex: a zero-length edge's 0 / 0 is numpy's NaN, not an error
    a, b, _ = reward.boundary_edges(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]]))
    states = np.random.default_rng(9).uniform(-2, 12, (4, 6, 5))
    with np.errstate(invalid="ignore"):
        want = np_polygon_clearance(states, a, b)
    assert np.isnan(want).all()
    np.testing.assert_array_equal(reward.boundary_clearance(states, _scene(a=a, b=b, convex=False)), want)


def _spiky_road(rng):
    """A straight road 4-10 m wide whose walls have triangular spikes into it (kerb corners, narrow posts):
    its walls (inside on the left of each edge) and polygon (counter-clockwise)."""
    def wall(y0, sign):
        pts, x = [(0.0, y0)], 0.0
        while x < 60.0:
            w = rng.uniform(0.2, 4.0)
            pts += [(x + rng.uniform(1, 6), y0), (x + rng.uniform(1, 6) + w / 2, y0 + sign * rng.uniform(0.3, 3.0))]
            pts.append((pts[-1][0] + w / 2, y0))
            x = pts[-1][0]
        return np.array(pts)

    half = rng.uniform(2.0, 5.0)
    right, left = wall(-half, 1.0), wall(half, -1.0)[::-1]
    return (left[:-1], left[1:], right[:-1], right[1:]), np.concatenate([right, left]), half


@pytest.mark.parametrize("seed", range(3))
def test_boundary_vertices_and_crossing_edges_are_numpys_bit_for_bit(seed):
    """Footprints among spikes of a segment's walls and of a polygon: the vertices' and crossing edges' terms
    decide many of the clearances, the compiled loops' prune among them included."""
    rng = np.random.default_rng(400 + seed)
    decided = [0, 0]
    for _ in range(15):
        walls, poly, half = _spiky_road(rng)
        a, b, convex = reward.boundary_edges(poly)
        assert not convex
        B, T = int(rng.integers(1, 30)), int(rng.integers(1, 20))
        states = np.stack([rng.uniform(5, 55, (B, T)), rng.uniform(-half, half, (B, T)), rng.normal(0, 3, (B, T)),
                           rng.normal(0, 3, (B, T)), rng.normal(0, 0.6, (B, T))], -1)
        seg = dataclasses.replace(_scene(a=a, b=b, convex=False), walls=walls)
        poly_scene = _scene(a=a, b=b, convex=False)
        for s in (states, states[0], states[:, ::-1]):
            same(reward.boundary_clearance(s, seg), np_wall_clearance(s, walls))
            same(reward.boundary_clearance(s, poly_scene), np_polygon_clearance(s, a, b))
        decided[0] += int((np_wall_clearance(states, walls) < np_wall_clearance(states, walls, False)).sum())
        decided[1] += int((np_polygon_clearance(states, a, b) < np_polygon_clearance(states, a, b, False)).sum())
    assert min(decided) > 50, decided


def test_the_collision_probability_is_zero_where_the_reward_skips_it():
    """The road reward skips Φ(x) below ``_PHI_ZERO``: there it is exactly 0.0, so the skip changes nothing."""
    from controllers.preference.objective import _PHI_ZERO, _normal_cdf_one

    x = np.concatenate([np.linspace(_PHI_ZERO, -1e4, 20000), -np.logspace(4, 300, 200), [-np.inf]])
    assert all(_normal_cdf_one(v) == 0.0 and not math.copysign(1.0, _normal_cdf_one(v)) < 0 for v in x)
    assert _normal_cdf_one(np.nextafter(_PHI_ZERO, 0.0)) >= 0.0 and _normal_cdf_one(-8.0) > 0.0


def test_the_warm_up_reaches_the_road_and_polygon_loops():
    """A controller's warm-up decides on a road and in a non-convex lot too: their compiled loops load before
    step 0, not in a run's first decision (run alone, nothing else has called them)."""
    from controllers.aif import AIFController
    from controllers.aif.candidates import _cruise_block
    from controllers.preference.clearance import _polygon_gaps, _wall_gaps
    from controllers.preference.geometry import _road_frame
    from controllers.warmup import warm_up

    warm_up(AIFController(0))
    for loop in (_wall_gaps, _polygon_gaps, _cruise_block, _road_frame):
        assert loop.signatures, loop


def np_aligned_turns(ego, scene, p, steer_gain, speeds, locks, T, dt):
    from cosim.core.dynamics import slip_angle, speed_one

    gh = float(scene.goal[2])
    period = 2 * math.pi if scene.directed else math.pi
    v0, h0 = speed_one(ego), float(ego[4])
    tau = max(dt, 0.5)
    out = []
    for d in (s * v for v in speeds for s in (1.0, -1.0)):
        for k in (sign * lock for lock in locks for sign in (1.0, -1.0)):
            sin_b = math.sin(slip_angle(min(abs(k) * steer_gain, 1.0) * p.max_steer)) * math.copysign(1.0, k)
            v, h = v0, h0
            e_prev = math.remainder(h - gh, period)
            for t in range(T):
                a = min(max((d - v) / tau, -p.max_accel), p.max_accel)
                vm = v + 0.5 * a * dt
                v = min(max(v + a * dt, -p.max_reverse_speed), p.max_speed)
                h += vm * dt * sin_b / (p.wheelbase / 2)
                e = math.remainder(h - gh, period)
                if t > 0 and e * e_prev <= 0 and abs(e - e_prev) < period / 2:
                    ts = t + 1 if abs(e) <= abs(e_prev) else t
                    if 1 <= ts <= T - 1:
                        seq = np.zeros((T, 2))
                        seq[:, 0] = d
                        seq[:ts, 1] = k * p.max_steer
                        out.append(seq)
                    break
                e_prev = e
    return np.array(out).reshape(-1, T, 2)


@pytest.mark.parametrize("seed", range(4))
def test_aligned_turns_are_the_python_loops_bit_for_bit(seed):
    from types import SimpleNamespace

    from controllers.aif.candidates import aligned_turns

    rng = np.random.default_rng(seed)
    n_found = 0
    for i in range(60):
        h = rng.uniform(-4, 4)
        v = rng.uniform(-1.5, 2.0) if i % 3 else 0.0
        ego = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), v * math.cos(h), v * math.sin(h), h])
        sc = SimpleNamespace(goal=np.array([0.0, 0.0, rng.uniform(-4, 4)]), directed=bool(i % 2))
        speeds = tuple(sorted(rng.uniform(0.3, 2.5, 1 + i % 3)))
        locks = (1.0, 0.6)[: 1 + i % 2]
        gain, T, dt = rng.uniform(0.5, 1.3), int(rng.integers(2, 30)), (0.2, 0.4, 0.6)[i % 3]
        got = aligned_turns(ego, sc, P, gain, speeds, locks, T, dt)
        same(got, np_aligned_turns(ego, sc, P, gain, speeds, locks, T, dt), trig=True)
        n_found += len(got)
    assert n_found > 100  # the crossings are found, not only the empty case


def test_remainder_is_pythons():
    from controllers.aif.candidates import _remainder

    rng = np.random.default_rng(0)
    xs = [*rng.uniform(-20, 20, 2000), 3.0, -3.0, 1.0, 0.0, -0.0, math.pi, -math.pi, 5 * math.pi / 2,
          math.nan]
    for y in (math.pi, 2 * math.pi, 2.0, 0.5, math.inf):
        for x in xs:
            r, want = _remainder(float(x), y), math.remainder(float(x), y)
            assert (math.isnan(r) and math.isnan(want)) or (r == want and math.copysign(1, r) == math.copysign(1, want))


def np_primitives(max_steer, T, speeds, two_phase, locks=(), switch=(), stops=False):
    out = []
    for d in (s * v for v in speeds for s in (1.0, -1.0)):
        for k1 in (-1.0, 0.0, 1.0):
            out.append(np.broadcast_to((d, k1 * max_steer), (T, 2)))
            if two_phase and T >= 2:
                for k2 in (-1.0, 0.0, 1.0):
                    seq = np.empty((T, 2))
                    seq[: T // 2] = (d, k1 * max_steer)
                    seq[T // 2:] = (-d, k2 * max_steer)
                    out.append(seq)
    for d in (s * v for v in speeds for s in (1.0, -1.0)):
        for k in (sign * lock for lock in locks for sign in (1.0, -1.0)):
            for ts in switch:
                seq = np.zeros((T, 2))
                seq[:, 0] = d
                seq[:ts, 1] = k * max_steer
                out.append(seq)
        for ts in switch if stops else ():
            seq = np.zeros((T, 2))
            seq[:ts, 0] = d
            out.append(seq)
    return np.array(out)


@pytest.mark.parametrize("args", [(0.6, 20, (0.5, 1.0), True), (0.6, 20, (0.5, 1.0), False, (1.0, 0.5), (5, 10), True),
                                  (0.5, 1, (0.7,), True, (1.0,), (), True), (0.6, 12, (0.0, 0.4), True, (1.0,), (6,)),
                                  (0.6, 10, (), True)])
def test_primitives_from_cached_blocks_are_the_loops(args):
    from controllers.aif.candidates import _primitives

    got, want = _primitives(*args), np_primitives(*args)
    assert got.shape == want.shape and np.array_equal(got, want)
    assert np.array_equal(np.signbit(got), np.signbit(want))
