import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.predictor import PredictorError
from controllers.predictor.forward import (
    SamplerConfig,
    boxes_overlap,
    collect,
    convex_halfplanes,
    corners,
    load_dataset,
    outside_wall,
    save_dataset,
)
from cosim.core import dynamics as dyn
from networks.geometry import parking_lot, vehicle_polygon

P = dyn.VehicleParams()
HL, HW = P.length / 2, P.width / 2
SMALL = SamplerConfig(episodes=40, horizon=60)

coord = st.floats(-6, 6, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(coord, coord, angle, coord, coord, angle)
def test_sat_matches_shapely(x1, y1, h1, x2, y2, h2):
    a = vehicle_polygon(x1, y1, h1, P.length, P.width)
    b = vehicle_polygon(x2, y2, h2, P.length, P.width)
    got = bool(boxes_overlap(np.array([x1, y1]), np.array(h1), np.array([x2, y2]), np.array(h2), HL, HW))
    # Touching within 1e-9 may go either way.
    if abs(a.distance(b)) > 1e-9 or a.intersection(b).area > 1e-9:
        assert got == a.intersects(b)


@settings(max_examples=300, deadline=None)
@given(st.floats(-2, 24, allow_nan=False), st.floats(-2, 21, allow_nan=False), angle)
def test_wall_matches_shapely(x, y, h):
    lot = parking_lot("parking-6x4", 3)
    n, b = convex_halfplanes(lot)
    poly = vehicle_polygon(x, y, h, P.length, P.width)
    got = bool(outside_wall(corners(np.array([x, y]), np.array(h), HL, HW)[None], n, b)[0])
    if abs(lot.boundary.exterior.distance(poly)) > 1e-9:
        assert got == (not lot.boundary.contains(poly))


def test_corners_match_dynamics_footprint():
    s = dyn.make_state(3.0, -1.0, 2.0, 0.7)
    np.testing.assert_allclose(corners(s[:2], s[4], HL, HW), dyn.footprint(s, P))


def test_default_config_is_not_easy():
    cfg = SamplerConfig()
    assert min(cfg.sigma_max) >= 0.3
    assert cfg.dt == 0.1


def test_seeded_and_reproducible():
    a, b, c = collect(SMALL, 7), collect(SMALL, 7), collect(SMALL, 8)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.states.shape != c.states.shape or not np.array_equal(a.states, c.states)


def _shapely_hits(ds, k):
    """Per state of drive k: does the car leave the lot or overlap a parked/other car (from its own start)?"""
    lot = ds.config.lots[ds.lot_index[k]].lot()
    states, _ = ds.drive(k)
    return [not lot.boundary.contains(vehicle_polygon(s[0], s[1], s[4], P.length, P.width)) for s in states]


def test_drives_start_parked_and_end_at_the_wall_or_a_car():
    ds = collect(SMALL, 3)
    assert ds.n_drives == 20 * 2 + 20 * 3
    lengths = np.diff(ds.offsets) - 1
    assert (lengths >= 1).all() and (lengths <= SMALL.horizon).all()
    # Start: at rest in the spot centre, along the spot axis either way.
    first = ds.states[ds.offsets[:-1]]
    np.testing.assert_allclose(first[:, :2], ds.goals[:, :2])
    np.testing.assert_allclose(dyn.speed(first), 0.0, atol=1e-12)
    rel = dyn.wrap_angle(first[:, 4] - ds.goals[:, 2])
    np.testing.assert_allclose(np.where(ds.back_in, np.abs(rel), rel), np.where(ds.back_in, math.pi, 0), atol=1e-9)
    assert set(np.unique(ds.end)) <= {0, 1, 2}
    # Wall endings agree with shapely: inside the lot until the last state, outside at it.
    for k in np.flatnonzero(ds.end == 1)[:15]:
        hits = _shapely_hits(ds, k)
        assert hits[-1] and not any(hits[:-1])
    # Actions stay in the physical bounds; θ and l are the direction and distance to the spot.
    assert (np.abs(ds.actions) <= P.action_high + 1e-9).all()
    d = ds.goals[np.repeat(np.arange(ds.n_drives), lengths + 1), :2] - ds.states[:, :2]
    np.testing.assert_allclose(ds.dist, np.hypot(d[:, 0], d[:, 1]))
    np.testing.assert_allclose(ds.theta, np.arctan2(d[:, 1], d[:, 0]))


def test_car_collisions_are_real():
    ds = collect(SamplerConfig(episodes=60, horizon=60, state_noise_std=(0.0,) * 5), 5)
    checked = 0
    for k in np.flatnonzero(ds.end == 2)[:10]:
        states = ds.drive(k)[0]
        t_hit = len(states) - 1
        me = vehicle_polygon(*states[-1][[0, 1, 4]], P.length, P.width)
        lot = ds.config.lots[ds.lot_index[k]].lot()
        # Parked cars sit in spots (which ones is not stored: take every spot no moving car started from).
        starts = {(round(g[0], 6), round(g[1], 6)) for g in ds.goals[ds.episode == ds.episode[k]]}
        others = [vehicle_polygon(sp.x, sp.y, sp.h, P.length, P.width)
                  for sp in lot.spots if (round(sp.x, 6), round(sp.y, 6)) not in starts]
        for j in np.flatnonzero(ds.episode == ds.episode[k]):
            if j != k:
                sj = ds.drive(j)[0]
                others.append(vehicle_polygon(*sj[min(t_hit, len(sj) - 1)][[0, 1, 4]], P.length, P.width))
        assert any(me.intersects(o) for o in others)
        assert lot.boundary.contains(me)
        checked += 1
    assert checked > 0


def test_roundtrip_and_bad_files(tmp_path):
    ds = collect(SMALL, 1)
    path = tmp_path / "d.npz"
    sha = save_dataset(ds, path)
    back = load_dataset(path)
    assert back.sha256 == sha and back.seed == 1 and back.config == SMALL
    np.testing.assert_array_equal(back.states, ds.states)

    with pytest.raises(PredictorError, match="not found") as e:
        load_dataset(tmp_path / "missing.npz")
    assert "missing.npz" in str(e.value)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(PredictorError, match="corrupt"):
        load_dataset(bad)
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(path.read_bytes()[:200])
    with pytest.raises(PredictorError, match="trunc.npz"):
        load_dataset(trunc)
    empty = ds
    empty.states, empty.actions = ds.states[:0], ds.actions[:0]
    empty.theta, empty.dist = ds.theta[:0], ds.dist[:0]
    empty.offsets = np.zeros(1, dtype=np.int64)
    for k in ("goals", "episode", "lot_index", "back_in", "end"):
        setattr(empty, k, getattr(ds, k)[:0])
    save_dataset(empty, tmp_path / "empty.npz")
    with pytest.raises(PredictorError, match="empty"):
        load_dataset(tmp_path / "empty.npz")


def test_halfplanes_match_shapely_box():
    from shapely.geometry import Point

    lot = parking_lot("parking-10x6", 5)
    n, b = convex_halfplanes(lot)
    pts = np.array([[1.0, 1.0], [-0.1, 3.0], [26.9, 18.9], [27.1, 5.0], [13.0, 19.5]])
    inside = (pts @ n.T >= b).all(-1)
    assert list(inside) == [lot.boundary.covers(Point(p)) for p in pts]
