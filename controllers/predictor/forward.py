"""Forward process (paper §III-B-a, eq. 3–5, Algorithm 1 lines 1–5): random drives out of parking spots.

Cars start parked in their spots (front-in or back-in, at rest); the moving ones drive with random
throttle and steering ``a_i ~ N(a_{i-1}, σ_i²)`` clipped to the physical bounds, ``σ_i`` growing linearly
from ``σ_min`` to ``σ_max`` over the horizon, until they hit the lot's wall or another car. Many episodes
run at once (numpy, batched over episodes and cars); all randomness comes from one seeded generator.

Collisions are rectangle tests in numpy: a separating-axis test between car footprints and a
corner-in-convex-polygon test against the wall (``tests/test_predictor_forward.py`` cross-checks both
against shapely).

Mirrored speed bounds: the sampler drives with forward and reverse speed bounds swapped (forward up to
``v_rev``, reversing up to ``v_max``), so that the time-reversed drive, whose signed speed is the negated
forward speed, stays inside the real bounds ``[-v_rev, v_max]`` of :class:`cosim.core.dynamics.VehicleParams`
(docs/predictor.md, "Speed bounds").

One module of some 420 lines: the sampler's settings, its batched simulation and the dataset file it
writes change together (a dataset file carries the settings that made it).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosim.core import dynamics as dyn
from cosim.core.dynamics import VehicleParams
from networks.geometry import Lot, parking_lot

from .errors import PredictorError

DATASET_FORMAT = "cosim-predictor-dataset/1"
"""Format tag stored in every dataset file; loading refuses other tags."""


@dataclass(frozen=True)
class LotSpec:
    """One lot of the forward process: which built-in lot, how many cars, how many of them move."""

    name: str
    """Lot name (see :func:`networks.geometry.parking_lot`)."""
    spots_per_row: int
    """Spots per row of the lot."""
    n_cars: int
    """Cars placed in random spots at the start of an episode."""
    n_moving: int
    """How many of those cars drive randomly; the rest stay parked (paper Fig. 3, 7)."""

    def lot(self) -> Lot:
        """The lot geometry."""
        return parking_lot(self.name, self.spots_per_row)


@dataclass(frozen=True)
class SamplerConfig:
    """Everything that defines a forward-process dataset (stored in the file)."""

    lots: tuple[LotSpec, ...] = (
        LotSpec("parking-6x4", 3, 4, 2),
        LotSpec("parking-10x6", 5, 6, 3),
    )
    """Lots the episodes cycle through (the paper's two scenarios, §IV-A)."""
    episodes: int = 4000
    """Episodes to run (each episode: one lot, random spots, several moving cars)."""
    horizon: int = 100
    """Maximum steps per drive; ``T - 1`` of eq. 5 (a drive that has not collided by then is cut)."""
    dt: float = 0.1
    """Time step [s] (the simulator step)."""
    sigma_min: tuple[float, float] = (0.05, 0.05)
    """``σ_min`` of eq. 5 per action, as a fraction of the action's half-range (throttle, steer)."""
    sigma_max: tuple[float, float] = (0.5, 0.5)
    """``σ_max`` of eq. 5 per action, as a fraction of the action's half-range (throttle, steer)."""
    initial_throttle: tuple[float, float] = (0.2, 0.6)
    """``a_0`` throttle magnitude range, fraction of ``max_accel``, signed out of the spot."""
    state_noise_std: tuple[float, float, float, float, float] = (0.02, 0.02, 0.05, 0.05, 0.01)
    """Plant noise ε added to every step's state ``[x, y, vx, vy, h]`` ([m], [m/s], [rad])."""
    back_in_fraction: float = 0.5
    """Share of cars that start parked back-in (facing the aisle); the rest start front-in."""
    batch_episodes: int = 1024
    """Episodes simulated at once (memory/speed only; part of the config because it orders the draws)."""
    params: VehicleParams = field(default_factory=VehicleParams)
    """The vehicle (the controller's real bounds; the sampler mirrors the speed bounds)."""

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.horizon < 2 or self.batch_episodes < 1:
            raise ValueError("episodes, batch_episodes must be >= 1 and horizon >= 2")
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ValueError(f"dt must be positive, got {self.dt!r}")
        for lo, hi in zip(self.sigma_min, self.sigma_max, strict=True):
            if not (0 <= lo <= hi):
                raise ValueError("need 0 <= sigma_min <= sigma_max per action")
        for spec in self.lots:
            n_spots = 2 * spec.spots_per_row
            if not (1 <= spec.n_moving <= spec.n_cars <= n_spots):
                raise ValueError(f"lot {spec.name}: need 1 <= n_moving <= n_cars <= {n_spots} spots")

    @property
    def sampler_params(self) -> VehicleParams:
        """The vehicle with forward and reverse speed bounds swapped (see module docstring)."""
        return dataclasses.replace(
            self.params, max_speed=self.params.max_reverse_speed, max_reverse_speed=self.params.max_speed
        )

    def to_dict(self) -> dict:
        """JSON-able form."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SamplerConfig:
        """Inverse of :meth:`to_dict`; ``KeyError``/``TypeError``/``ValueError`` on a bad dict."""
        d = dict(d)
        d["lots"] = tuple(LotSpec(**x) for x in d["lots"])
        d["params"] = VehicleParams(**d["params"])
        for k in ("sigma_min", "sigma_max", "initial_throttle", "state_noise_std"):
            d[k] = tuple(float(v) for v in d[k])
        return cls(**d)


@dataclass
class Dataset:
    """Forward drives, concatenated.

    Drive ``k`` has states ``states[s0[k]:s0[k+1]]`` (``T_k + 1`` of them) and actions
    ``actions[a0[k]:a0[k+1]]`` (``T_k``), ``a0[k] = s0[k] - k``.
    """

    config: SamplerConfig
    seed: int
    states: np.ndarray
    """``[n_states, 5]`` ``[x, y, vx, vy, h]``."""
    actions: np.ndarray
    """``[n_actions, 2]`` effective (clipped) ``[throttle, steer]`` applied at each state."""
    theta: np.ndarray
    """``[n_states]`` direction [rad, ENU] from the car to its start spot (the paper's θ)."""
    dist: np.ndarray
    """``[n_states]`` distance [m] to the start spot (the paper's l)."""
    offsets: np.ndarray
    """``[n_drives + 1]`` start index of each drive's states."""
    goals: np.ndarray
    """``[n_drives, 3]`` start spot ``(x, y, h)``; ``h`` is the spot axis aisle → space."""
    episode: np.ndarray
    """``[n_drives]`` episode index (drives of one episode share it)."""
    lot_index: np.ndarray
    """``[n_drives]`` index into ``config.lots``."""
    back_in: np.ndarray
    """``[n_drives]`` True if the car started back-in (facing the aisle)."""
    end: np.ndarray
    """``[n_drives]`` 0 = horizon reached, 1 = hit the wall, 2 = hit a car."""
    sha256: str = ""
    """Hash of the file it was loaded from (empty if never saved)."""

    @property
    def n_drives(self) -> int:
        """Number of drives."""
        return len(self.offsets) - 1

    @property
    def n_transitions(self) -> int:
        """Number of (state, action, next state) transitions."""
        return len(self.actions)

    def drive(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """States ``[T+1, 5]`` and actions ``[T, 2]`` of drive ``k``."""
        s0, s1 = self.offsets[k], self.offsets[k + 1]
        return self.states[s0:s1], self.actions[s0 - k : s1 - k - 1]


# --------------------------------------------------------------------------------------------- geometry


def _box_axes(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit body axes (forward, left) ``[..., 2]`` for headings ``h``."""
    c, s = np.cos(h), np.sin(h)
    return np.stack([c, s], -1), np.stack([-s, c], -1)


def boxes_overlap(
    ca: np.ndarray, ha: np.ndarray, cb: np.ndarray, hb: np.ndarray, half_len: float, half_wid: float
) -> np.ndarray:
    """Separating-axis test for equal rectangles centred ``ca``/``cb`` ``[..., 2]`` with headings ``ha``/``hb``.

    Returns a boolean array of the broadcast shape: True where the rectangles overlap (touching counts).
    """
    ua, va = _box_axes(ha)
    ub, vb = _box_axes(hb)
    d = cb - ca
    overlap = np.ones(np.broadcast_shapes(ca.shape[:-1], cb.shape[:-1], ha.shape, hb.shape), dtype=bool)
    for axis in (ua, va, ub, vb):
        ra = half_len * np.abs((ua * axis).sum(-1)) + half_wid * np.abs((va * axis).sum(-1))
        rb = half_len * np.abs((ub * axis).sum(-1)) + half_wid * np.abs((vb * axis).sum(-1))
        overlap &= np.abs((d * axis).sum(-1)) <= ra + rb
    return overlap


def corners(c: np.ndarray, h: np.ndarray, half_len: float, half_wid: float) -> np.ndarray:
    """Corners ``[..., 4, 2]`` of rectangles centred ``c`` ``[..., 2]`` with headings ``h``."""
    u, v = _box_axes(h)
    signs = np.array([(1, -1), (1, 1), (-1, 1), (-1, -1)], dtype=float)
    return c[..., None, :] + signs[:, 0, None] * half_len * u[..., None, :] + signs[:, 1, None] * half_wid * v[
        ..., None, :
    ]


def convex_halfplanes(lot: Lot) -> tuple[np.ndarray, np.ndarray]:
    """Inward normals ``n`` ``[m, 2]`` and offsets ``b`` ``[m]`` with ``inside ⇔ n·p >= b`` for every edge."""
    poly = lot.boundary
    if not math.isclose(poly.convex_hull.area, poly.area, rel_tol=1e-9):
        raise ValueError(f"lot {lot.name}: the sampler's wall test needs a convex boundary")
    pts = np.asarray(poly.exterior.coords, dtype=float)[:-1]
    if poly.exterior.is_ccw is False:
        pts = pts[::-1]
    e = np.roll(pts, -1, axis=0) - pts
    n = np.stack([-e[:, 1], e[:, 0]], -1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n, (n * pts).sum(-1)


def outside_wall(cs: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """True where any corner of ``cs`` ``[..., 4, 2]`` lies outside the convex polygon."""
    return ((cs @ normals.T) < offsets).any(-1).any(-1)


# ---------------------------------------------------------------------------------------------- sampler


def _sigma_schedule(cfg: SamplerConfig) -> np.ndarray:
    """``σ_i`` of eq. 5 for ``i = 1 .. horizon - 1`` (row ``i``), in action units ``[horizon, 2]``."""
    p = cfg.params
    half = np.array([p.max_accel, p.max_steer])
    lo, hi = np.array(cfg.sigma_min) * half, np.array(cfg.sigma_max) * half
    i = np.arange(cfg.horizon)[:, None]
    return lo + (hi - lo) * i / (cfg.horizon - 1)


def _run_batch(cfg: SamplerConfig, spec: LotSpec, n_ep: int, rng: np.random.Generator) -> dict:
    """Simulate ``n_ep`` episodes of one lot at once; returns per-drive arrays."""
    lot = spec.lot()
    p = cfg.params
    sp = cfg.sampler_params
    hl, hw = p.length / 2, p.width / 2
    normals, offsets = convex_halfplanes(lot)
    spots = np.array([(s.x, s.y, s.h) for s in lot.spots])
    n, m, T = spec.n_cars, spec.n_moving, cfg.horizon

    # Random spots per episode (first m cars move), random orientation.
    chosen = np.argsort(rng.random((n_ep, len(spots))), axis=1)[:, :n]
    goal = spots[chosen]  # [E, n, 3]
    back_in = rng.random((n_ep, n)) < cfg.back_in_fraction
    h0 = dyn.wrap_angle(goal[..., 2] + np.where(back_in, math.pi, 0.0))
    state = dyn.make_state(goal[..., 0], goal[..., 1], np.zeros((n_ep, n)), h0)

    # a_0: throttle out of the spot (forward if facing the aisle, reverse otherwise), straight wheels.
    lo, hi = cfg.initial_throttle
    mag = rng.uniform(lo, hi, (n_ep, m)) * p.max_accel
    a = np.stack([np.where(back_in[:, :m], mag, -mag), np.zeros((n_ep, m))], -1)
    sig = _sigma_schedule(cfg)
    noise_std = np.array(cfg.state_noise_std)

    states = np.zeros((T + 1, n_ep, m, 5))
    actions = np.zeros((T, n_ep, m, 2))
    states[0] = state[:, :m]
    alive = np.ones((n_ep, m), dtype=bool)
    length = np.full((n_ep, m), T)
    end = np.zeros((n_ep, m), dtype=np.int8)
    idx_self = np.arange(m)
    for i in range(T):
        if i > 0:
            a = a + sig[i] * rng.standard_normal((n_ep, m, 2))
        a = dyn.clip_action(a, p)
        cur = state[:, :m]
        clean = dyn.step(cur, a, sp, cfg.dt)
        # Effective throttle: what the speed actually did (the speed clip can eat part of the command).
        eff = np.stack([(dyn.speed(clean) - dyn.speed(cur)) / cfg.dt, a[..., 1]], -1)
        nxt = clean + noise_std * rng.standard_normal(clean.shape)
        nxt[..., 4] = dyn.wrap_angle(nxt[..., 4])
        nxt = np.where(alive[..., None], nxt, cur)
        state = state.copy()
        state[:, :m] = nxt
        actions[i] = np.where(alive[..., None], eff, 0.0)
        states[i + 1] = nxt

        cs = corners(nxt[..., :2], nxt[..., 4], hl, hw)
        hit_wall = outside_wall(cs, normals, offsets)
        pair = boxes_overlap(
            nxt[:, :, None, :2], nxt[:, :, None, 4], state[:, None, :, :2], state[:, None, :, 4], hl, hw
        )  # [E, m, n]
        pair[:, idx_self, idx_self] = False
        hit_car = pair.any(-1)
        hit = alive & (hit_wall | hit_car)
        length = np.where(hit, i + 1, length)
        end = np.where(hit, np.where(hit_wall, 1, 2), end).astype(np.int8)
        alive &= ~hit
        if not alive.any():
            break
    return {
        "states": states,
        "actions": actions,
        "length": length,
        "goal": goal[:, :m],
        "back_in": back_in[:, :m],
        "end": end,
    }


def collect(
    cfg: SamplerConfig, seed: int, progress: Callable[[int], None] | None = None
) -> Dataset:
    """Run the forward process; ``progress(n)`` is called with the episodes finished in each batch."""
    rng = np.random.default_rng(seed)
    per_lot = [
        (cfg.episodes // len(cfg.lots)) + (1 if j < cfg.episodes % len(cfg.lots) else 0)
        for j in range(len(cfg.lots))
    ]
    chunks_s, chunks_a, offsets, goals, episode, lot_index, back_in, end = [], [], [0], [], [], [], [], []
    ep0 = 0
    for j, spec in enumerate(cfg.lots):
        done = 0
        while done < per_lot[j]:
            n_ep = min(cfg.batch_episodes, per_lot[j] - done)
            out = _run_batch(cfg, spec, n_ep, rng)
            for e in range(n_ep):
                for c in range(spec.n_moving):
                    t = int(out["length"][e, c])
                    chunks_s.append(out["states"][: t + 1, e, c])
                    chunks_a.append(out["actions"][:t, e, c])
                    offsets.append(offsets[-1] + t + 1)
                    goals.append(out["goal"][e, c])
                    episode.append(ep0 + done + e)
                    lot_index.append(j)
                    back_in.append(bool(out["back_in"][e, c]))
                    end.append(int(out["end"][e, c]))
            done += n_ep
            if progress is not None:
                progress(n_ep)
        ep0 += per_lot[j]
    states = np.concatenate(chunks_s)
    goals_a = np.array(goals, dtype=float)
    drive_of_state = np.repeat(np.arange(len(goals)), np.diff(offsets))
    g = goals_a[drive_of_state]
    d = g[:, :2] - states[:, :2]
    return Dataset(
        config=cfg,
        seed=seed,
        states=states,
        actions=np.concatenate(chunks_a),
        theta=np.arctan2(d[:, 1], d[:, 0]),
        dist=np.hypot(d[:, 0], d[:, 1]),
        offsets=np.array(offsets, dtype=np.int64),
        goals=goals_a,
        episode=np.array(episode, dtype=np.int64),
        lot_index=np.array(lot_index, dtype=np.int64),
        back_in=np.array(back_in, dtype=bool),
        end=np.array(end, dtype=np.int8),
    )


# ------------------------------------------------------------------------------------------------- I/O

_ARRAYS = ("states", "actions", "theta", "dist", "offsets", "goals", "episode", "lot_index", "back_in", "end")


def save_dataset(ds: Dataset, path: str | Path) -> str:
    """Write ``ds`` as a compressed ``.npz`` carrying its config; returns the file's sha256."""
    meta = {"format": DATASET_FORMAT, "seed": ds.seed, "config": ds.config.to_dict()}
    buf = io.BytesIO()
    np.savez_compressed(buf, meta=np.array(json.dumps(meta)), **{k: getattr(ds, k) for k in _ARRAYS})
    data = buf.getvalue()
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    ds.sha256 = hashlib.sha256(data).hexdigest()
    return ds.sha256


def load_dataset(path: str | Path) -> Dataset:
    """Read a dataset file; :class:`PredictorError` naming the file if it is missing, corrupt or empty."""
    path = Path(path)
    if not path.is_file():
        raise PredictorError(path, "dataset file not found")
    data = path.read_bytes()
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in _ARRAYS}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError, EOFError) as e:
        raise PredictorError(path, f"not a predictor dataset (corrupt or wrong format: {e})") from None
    if meta.get("format") != DATASET_FORMAT:
        raise PredictorError(path, f"dataset format {meta.get('format')!r}, this code reads {DATASET_FORMAT!r}")
    try:
        cfg = SamplerConfig.from_dict(meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise PredictorError(path, f"dataset config does not match this code: {e}") from None
    ds = Dataset(config=cfg, seed=int(meta["seed"]), sha256=hashlib.sha256(data).hexdigest(), **arrays)
    n_drives = len(ds.offsets) - 1
    ok = (
        ds.states.ndim == 2
        and ds.states.shape[1] == 5
        and ds.actions.ndim == 2
        and ds.actions.shape[1] == 2
        and n_drives >= 0
        and len(ds.actions) == len(ds.states) - n_drives
        and (n_drives == 0 or ds.offsets[-1] == len(ds.states))
        and len(ds.goals) == n_drives
    )
    if not ok:
        raise PredictorError(path, "dataset arrays are inconsistent (truncated or edited file?)")
    if ds.n_transitions == 0:
        raise PredictorError(path, "dataset is empty (no transitions)")
    if not np.isfinite(ds.states).all() or not np.isfinite(ds.actions).all():
        raise PredictorError(path, "dataset holds non-finite numbers")
    return ds
