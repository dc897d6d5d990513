"""The simulator's per-step collision and clearance checks (cosim.run.metrics.Collisions): the
bounding-circle prefilter gives what the exact footprint test against every candidate gives. Pure: no SUMO."""

import math

import numpy as np
import shapely

import networks
from cosim.run.area import Area
from cosim.run.metrics import CLEARANCE_REACH, Collisions
from cosim.run.vehicles import AV
from cosim.scenario import load
from cosim.sumo import COLUMNS, World
from networks.geometry import footprints, vehicle_polygon


class Recorder:
    def __init__(self):
        self.events = []

    def event(self, kind, step, t, **fields):
        self.events.append((step, kind, fields))


def exact(area, world, avs, prev):
    """Min clearance and contacts per AV: every vehicle within CLEARANCE_REACH and every other AV, exactly."""
    out = {}
    for av in avs:
        x, y, h = av.plant.state[[0, 1, 4]]
        me = vehicle_polygon(x, y, h, av.plant.params.length, av.plant.params.width)
        d = world.data
        near = np.flatnonzero(np.hypot(d[:, 0] - x, d[:, 1] - y) < CLEARANCE_REACH)
        ids = [world.ids[j] for j in near] + [o.id for o in avs if o is not av]
        rows = [d[j, [0, 1, 2, 5, 6]] for j in near]
        rows += [(*o.plant.state[[0, 1, 4]], o.plant.params.length, o.plant.params.width) for o in avs if o is not av]
        clearance, contacts = prev[av.id], set()
        if rows:
            dist = shapely.distance(me, footprints(*np.array(rows).T))
            clearance = min(clearance, float(dist.min()))
            contacts = {ids[j] for j in np.flatnonzero(dist <= 0)}
        if not area.drivable.contains(me):
            contacts.add("boundary")
        out[av.id] = (clearance, contacts)
    return out


def test_prefiltered_collision_checks_equal_the_exact_ones(tmp_path):
    scen_file = tmp_path / "three.toml"
    scen_file.write_text(
        'network = "unmarked-road"\n' + "".join(f'[[av]]\nid = "av{i}"\ngoal = "exit"\n' for i in range(3))
    )
    scen = load(str(scen_file), networks.names())
    area, rec = Area(networks.get(scen.network)), Recorder()
    checks = Collisions(area, rec)
    rng = np.random.default_rng(7)
    starts = [(150.0, -3.0), (158.0, -2.5), (190.0, 3.0)]
    avs = [AV.at(f"av{i}", "exit", np.array([x, y, 5.0, 0.0, 0.0]), scen.vehicle) for i, (x, y) in enumerate(starts)]
    contacts = {a.id: set() for a in avs}
    clearance = {a.id: math.inf for a in avs}
    collisions = {a.id: 0 for a in avs}
    for k in range(200):
        for av in avs:  # the AVs wander, sometimes into each other and off the road
            av.plant.state = av.plant.state + np.array([*rng.normal(0, 0.6, 2), 0.0, 0.0, rng.normal(0, 0.05)])
        n = int(rng.integers(0, 12))
        data = np.zeros((n, len(COLUMNS)))
        data[:, 0] = rng.uniform(120, 220, n)
        data[:, 1] = rng.uniform(-7, 7, n)
        data[:, 2] = rng.uniform(-math.pi, math.pi, n)
        data[:, 5], data[:, 6] = rng.uniform(2, 12, n), rng.uniform(0.8, 2.6, n)
        world = World(tuple(f"h{k}_{j % 4}" for j in range(n)), ("car",) * n, data)
        expected = exact(area, world, avs, clearance)
        checks.check(k, k * 0.1, world, avs)
        for av in avs:
            c, touching = expected[av.id]
            collisions[av.id] += len(touching - contacts[av.id])
            clearance[av.id], contacts[av.id] = c, touching
            t = av.tally
            assert t.min_clearance == c and t.contacts == touching and t.collisions == collisions[av.id]
    assert sum(collisions.values()) > 20 and all(0 <= c < 0.5 for c in clearance.values())
    assert len(rec.events) == sum(collisions.values())


def test_a_centre_deep_inside_means_a_footprint_inside(tmp_path):
    """The boundary shortcut: a centre in _deep_inside(r) puts any footprint within r of it inside the
    drivable area, on lots, curves and narrowings (concave corners), right up to the shrunk edge."""
    rng = np.random.default_rng(8)
    for name in ("parking-6x4", "unmarked-curve", "unmarked-bottleneck"):
        scen = load(name, networks.names())
        area = Area(networks.get(scen.network))
        length, width = scen.vehicle.length, scen.vehicle.width
        r = 0.5 * math.hypot(length, width)
        inner = area.deep_inside(r)
        # centres on and near the shrunk edge, where the shortcut is tightest
        ring = inner.boundary
        pts = shapely.line_interpolate_point(ring, rng.uniform(0, ring.length, 4000))
        xy = shapely.get_coordinates(pts) + rng.normal(0, 0.05, (4000, 2))
        h = rng.uniform(-math.pi, math.pi, 4000)
        deep = shapely.contains_xy(inner, xy[:, 0], xy[:, 1])
        assert 1000 < deep.sum() < 3000
        fps = footprints(xy[deep, 0], xy[deep, 1], h[deep], length, width)
        assert shapely.contains(area.drivable, fps).all()
