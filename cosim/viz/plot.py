"""The picture of a run: every vehicle's footprint to scale over the lot or road, from the run folder.

``trajectories.png`` (drawn at the end of every run, :func:`plot_trajectories`) shows each AV's footprint
at regular intervals in time (outlined while driving forward, hatched with a dashed outline while
reversing) along its centre path (solid forward, dashed in reverse), the parked cars, the human traffic
faintly, the drivable boundary, the spots and the road segments; collisions (red ✕ on the AV, both
footprints outlined red) and fallback steps (orange ○) from ``events.jsonl``; a legend naming each AV's
goal and outcome from ``summary.json``. The helpers (:func:`draw_network`, :func:`draw_footprints`,
:func:`footprint_verts`, :func:`draw_run`) draw into any matplotlib axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cosim.viz.folder import RunFolder, load

AV_COLORS = ("tab:blue", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "navy")
"""Colour of the i-th AV (cycled)."""
HUMAN_COLOR = "tab:orange"
"""Human traffic."""
PARKED_COLOR = "0.35"
"""Parked cars."""
FOOTPRINTS_PER_AV = 80
"""At most this many footprints per AV; fewer than one per second only on long runs."""
MAX_HUMAN_FOOTPRINTS = 30_000
"""At most this many faint human footprints in one picture (a long road run has millions of rows)."""


def footprint_verts(x: Any, y: Any, h: Any, length: Any, width: Any) -> np.ndarray:
    """Corners ``[n, 4, 2]`` of footprints centred at ``(x, y)`` with heading ``h`` [rad], size [m]."""
    x, y, h = np.atleast_1d(x).astype(float), np.atleast_1d(y).astype(float), np.atleast_1d(h).astype(float)
    hl, hw = 0.5 * np.broadcast_to(length, x.shape), 0.5 * np.broadcast_to(width, x.shape)
    c, s = np.cos(h), np.sin(h)
    out = np.empty((len(x), 4, 2))
    for i, (a, b) in enumerate(((1, -1), (1, 1), (-1, 1), (-1, -1))):  # front-right, front-left, rear-left, rear-right
        out[:, i, 0] = x + a * hl * c - b * hw * s
        out[:, i, 1] = y + a * hl * s + b * hw * c
    return out


def draw_footprints(ax: Any, x: Any, y: Any, h: Any, length: Any, width: Any, **style: Any) -> Any:
    """Add footprints to ``ax`` as one ``PolyCollection`` (``style``: its keyword arguments); returns it."""
    from matplotlib.collections import PolyCollection

    coll = PolyCollection(footprint_verts(x, y, h, length, width), **style)
    ax.add_collection(coll)
    return coll


def draw_network(
    ax: Any, boundary: Any, spots: Sequence[Any] = (), segments: Sequence[Any] = (), labels: bool = True,
    background: Sequence[Any] = (),
) -> list[Any]:
    """Draw the drivable boundary (filled), the segments and the spots (shapely geometry) into ``ax``.

    ``background`` is the rest of the network (a SUMO network's lanes and junction shapes, see
    :func:`network_background`), drawn lighter under the AVs' area.
    """
    artists = []
    for g in background:
        for part in getattr(g, "geoms", [g]):
            artists += ax.fill(*part.exterior.xy, color="0.97", ec="0.8", lw=0.4, zorder=0)
    geoms = getattr(boundary, "geoms", [boundary])
    for g in geoms:
        artists += ax.fill(*g.exterior.xy, color="0.93", ec="goldenrod", lw=1.5, zorder=0)
        for hole in g.interiors:
            artists += ax.fill(*hole.xy, color="white", ec="goldenrod", lw=1.0, zorder=0)
    for seg in segments:
        artists += ax.plot(*seg.polygon.exterior.xy, color="0.7", lw=0.6, zorder=1)
        if labels:
            c = seg.polygon.centroid
            artists.append(ax.text(c.x, c.y, str(seg.index), color="0.6", fontsize=6, ha="center", va="center"))
    for s in spots:
        artists += ax.plot(*s.polygon().exterior.xy, color="0.55", lw=0.8, zorder=1)
        if labels:
            artists.append(ax.text(s.x, s.y, s.id, color="0.55", fontsize=7, ha="center", va="center", zorder=1))
    return artists


def _every(dt: float, n: int) -> int:
    """Footprint interval [steps]: one per second, fewer on long runs (at most ``FOOTPRINTS_PER_AV``)."""
    return max(1, round(1.0 / dt), math.ceil(n / FOOTPRINTS_PER_AV))


def outcome(run: RunFolder, av: str) -> str:
    """One line naming an AV's goal and outcome, from ``summary.json`` (``"no summary"`` without one)."""
    goal = next((a.get("goal") for a in run.config["scenario"]["avs"] if a["id"] == av), "?")
    rec = next((a for a in (run.summary or {}).get("avs", []) if a.get("id") == av), None)
    if rec is None:
        return f"{av} → {goal}: no summary"
    if rec.get("segments_total"):
        what = f"segments {rec.get('segments_completed', 0)}/{rec['segments_total']}"
    else:
        what = ""
    if rec.get("reached"):
        res = f"reached in {rec.get('time_to_goal_s'):.1f} s"
    else:
        err = rec.get("position_error_m")
        res = "not reached" + (f" ({err:.1f} m off)" if isinstance(err, (int, float)) else "")
    extra = [what] if what else []
    if rec.get("collisions"):
        extra.append(f"{rec['collisions']} contact{'s' if rec['collisions'] > 1 else ''}")
    if rec.get("fallback_steps"):
        extra.append(f"{rec['fallback_steps']} fallback steps")
    return f"{av} → {goal}: {res}" + (f", {', '.join(extra)}" if extra else "")


def _row_at(run: RunFolder, vid: str, step: int) -> int | None:
    """The row of ``vid`` at ``step`` (rows are in step order: only that step's rows are searched)."""
    c = run.columns
    lo, hi = np.searchsorted(c["step"], [step, step + 1])
    rows = np.flatnonzero(c["id"][lo:hi] == vid)
    return int(lo + rows[0]) if len(rows) else None


def draw_run(ax: Any, run: RunFolder) -> dict[str, list[Any]]:
    """Draw a run's vehicles and events into ``ax`` (the geometry is :func:`draw_network`'s).

    Returns the artists by role: ``av_path``, ``av_footprints``, ``reverse_footprints``, ``parked``,
    ``humans``, ``collision`` (markers at the AV's centre at each collision's step), ``collision_footprints``,
    ``fallback``, ``goal``.
    """
    from matplotlib.collections import LineCollection

    c = run.columns
    length, width = run.length_width()
    rev = run.reversing()
    art: dict[str, list[Any]] = {
        k: []
        for k in (
            "av_path",
            "av_footprints",
            "reverse_footprints",
            "parked",
            "humans",
            "collision",
            "collision_footprints",
            "fallback",
            "goal",
        )
    }
    kind = c["kind"]
    parked_rows = np.flatnonzero(kind == "parked")
    if len(parked_rows):
        # a parked car stands still: draw it where it was last seen
        _, last = np.unique(c["id"][parked_rows][::-1], return_index=True)
        r = parked_rows[::-1][last]
        art["parked"].append(
            draw_footprints(
                ax, c["x"][r], c["y"][r], c["h"][r], length[r], width[r], fc=PARKED_COLOR, ec="k", lw=0.5, zorder=2
            )
        )
    human_rows = np.flatnonzero(kind == "human")
    if len(human_rows):
        every = _every(run.dt, 0)
        sel = human_rows[c["step"][human_rows] % every == 0]
        if len(sel) > MAX_HUMAN_FOOTPRINTS:
            sel = sel[:: math.ceil(len(sel) / MAX_HUMAN_FOOTPRINTS)]
        art["humans"].append(
            draw_footprints(
                ax,
                c["x"][sel],
                c["y"][sel],
                c["h"][sel],
                length[sel],
                width[sel],
                fc=HUMAN_COLOR,
                ec="none",
                alpha=0.12,
                zorder=2,
            )
        )
    handles = []
    for i, av in enumerate(run.av_ids):
        rows = run.rows_of(av)
        if not len(rows):
            continue
        color = AV_COLORS[i % len(AV_COLORS)]
        xy = np.column_stack([c["x"][rows], c["y"][rows]])
        if len(rows) > 1:
            pieces = np.stack([xy[:-1], xy[1:]], axis=1)
            back = rev[rows][1:]
            fwd_lc = LineCollection(pieces[~back], colors=color, lw=1.6, zorder=4)
            rev_lc = LineCollection(pieces[back], colors=color, lw=1.6, linestyles="--", zorder=4)
            ax.add_collection(fwd_lc)
            ax.add_collection(rev_lc)
            art["av_path"] += [fwd_lc, rev_lc]
        every = _every(run.dt, len(rows))
        pick = np.unique(np.concatenate([np.arange(0, len(rows), every), [len(rows) - 1]]))
        sel = rows[pick]
        f, b = sel[~rev[sel]], sel[rev[sel]]
        art["av_footprints"].append(
            draw_footprints(
                ax, c["x"][f], c["y"][f], c["h"][f], length[f], width[f], fc=color, ec=color, alpha=0.25, lw=0.8,
                zorder=3,
            )
        )
        rc = draw_footprints(
            ax, c["x"][b], c["y"][b], c["h"][b], length[b], width[b], fc="none", ec=color, lw=0.8,
            linestyles="--", hatch="////", zorder=3,
        )
        art["reverse_footprints"].append(rc)
        # the heading: a tick from the centre to the front bumper of each drawn footprint
        hx = c["x"][sel] + 0.5 * length[sel] * np.cos(c["h"][sel])
        hy = c["y"][sel] + 0.5 * length[sel] * np.sin(c["h"][sel])
        ax.add_collection(
            LineCollection(np.stack([xy[pick], np.column_stack([hx, hy])], axis=1), colors=color, lw=0.8, zorder=4)
        )
        ax.plot(*xy[0], "o", color=color, ms=4, zorder=5)
        (h,) = ax.plot([], [], color=color, lw=2, label=outcome(run, av))
        handles.append(h)
    col_xy, col_verts, fb_xy, goal_xy = [], [], [], []
    for e in run.events:
        kind_e, av, step = e.get("event"), e.get("av"), e.get("step")
        if kind_e not in ("collision", "fallback", "goal_reached") or av is None or step is None:
            continue
        r = _row_at(run, av, int(step))
        if r is None:
            continue
        if kind_e == "collision":
            col_xy.append((c["x"][r], c["y"][r]))
            col_verts.append(footprint_verts(c["x"][r], c["y"][r], c["h"][r], length[r], width[r])[0])
            o = _row_at(run, str(e.get("other")), int(step))
            if o is not None:
                col_verts.append(footprint_verts(c["x"][o], c["y"][o], c["h"][o], length[o], width[o])[0])
        elif kind_e == "fallback":
            fb_xy.append((c["x"][r], c["y"][r]))
        else:
            goal_xy.append((c["x"][r], c["y"][r]))
    if col_xy:
        from matplotlib.collections import PolyCollection

        pc = PolyCollection(col_verts, fc="none", ec="red", lw=1.5, zorder=6, gid="collision_footprints")
        ax.add_collection(pc)
        art["collision_footprints"].append(pc)
        art["collision"].append(
            ax.scatter(*np.array(col_xy).T, marker="X", s=90, c="red", ec="k", lw=0.5, zorder=7, gid="collision",
                       label=f"collision ({len(col_xy)})")
        )
        handles.append(art["collision"][-1])
    if fb_xy:
        art["fallback"].append(
            ax.scatter(*np.array(fb_xy).T, marker="o", s=25, fc="none", ec="darkorange", lw=1.0, zorder=6,
                       gid="fallback", label=f"fallback step ({len(fb_xy)})")
        )
        handles.append(art["fallback"][-1])
    if goal_xy:
        art["goal"].append(
            ax.scatter(*np.array(goal_xy).T, marker="*", s=80, c="gold", ec="k", lw=0.5, zorder=7, gid="goal",
                       label="goal reached")
        )
        handles.append(art["goal"][-1])
    (rev_h,) = ax.plot([], [], color="k", lw=1.2, ls="--", label="reverse (hatched footprint)")
    handles.append(rev_h)
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    return art


def _panels(bounds: tuple[float, float, float, float]) -> tuple[int, bool]:
    """How many panels a long, thin picture is cut into, and whether the cut runs along x."""
    minx, miny, maxx, maxy = bounds
    w, h = max(maxx - minx, 1e-6), max(maxy - miny, 1e-6)
    along_x = w >= h
    ratio = (w / h) if along_x else (h / w)
    return (int(min(6, max(1, math.ceil(ratio / 8)))), along_x)


def run_figure(
    run: RunFolder, boundary: Any, spots: Sequence[Any] = (), segments: Sequence[Any] = (),
    background: Sequence[Any] = (),
) -> tuple[Any, dict[str, list[Any]]]:
    """The figure of a run over its geometry; a long road is cut into up to 6 stacked panels.

    With a ``background`` (:func:`network_background`) the figure spans the whole network.

    Returns the figure and its artists by role (see :func:`draw_run`; lists over all panels).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bounds = _bounds([boundary, *background])
    n, along_x = _panels(bounds)
    minx, miny, maxx, maxy = bounds
    span = ((maxx - minx) if along_x else (maxy - miny)) / n
    pw, ph = (span, maxy - miny) if along_x else (maxx - minx, span)
    aspect = max(0.15, min(1.2, ph / max(pw, 1e-6)))
    fig, axes = plt.subplots(n, 1, figsize=(10, max(3.0, n * 10 * aspect + 0.8)), squeeze=False)
    art: dict[str, list[Any]] = {}
    for i, ax in enumerate(axes[:, 0]):
        draw_network(ax, boundary, spots, segments, labels=n == 1, background=background)
        for k, v in draw_run(ax, run).items():
            art.setdefault(k, []).extend(v)
        pad = 2.0
        if along_x:
            ax.set_xlim(minx + i * span - pad, minx + (i + 1) * span + pad)
            ax.set_ylim(miny - pad, maxy + pad)
        else:
            ax.set_xlim(minx - pad, maxx + pad)
            ax.set_ylim(miny + i * span - pad, miny + (i + 1) * span + pad)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        if i:
            ax.get_legend().remove()
    s = run.summary or {}
    axes[0, 0].set_title(
        f"{run.config['scenario']['name']} · {run.config.get('controller', '?')} · seed {run.config.get('seed')} · "
        f"{s.get('sim_time_s', '?')} s (footprints every {_every(run.dt, 0) * run.dt:g} s or fewer; ○ start)",
        fontsize=9,
    )
    fig.tight_layout()
    return fig, art


def _bounds(geoms: Sequence[Any]) -> tuple[float, float, float, float]:
    """``(minx, miny, maxx, maxy)`` over shapely geometries."""
    b = np.array([g.bounds for g in geoms], dtype=float)
    return float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max())


def network_background(net: Any) -> list[Any]:
    """A SUMO network's every lane area and junction shape (``.net.xml``), or ``[]`` for lots and roads."""
    if getattr(net, "graph", None) is None:
        return []
    lanes, junctions = net.graph.drawing()
    return [g for g in lanes + junctions if not g.is_empty]


def drawn_segments(net: Any, av_ids: Sequence[str] = ()) -> list[Any]:
    """The segments of every AV's route, each once: an AV's own (``Network.segments_of``) or the network's."""
    out, seen = [], set()
    for a in av_ids or [None]:
        for seg in net.segments_of(a) if a is not None else net.segments:
            key = seg.polygon.wkb
            if key not in seen:
                seen.add(key)
                out.append(seg)
    return out


def with_recorded_routes(net: Any, avs: Sequence[dict], vehicle: dict | None = None) -> Any:
    """``net`` with the recorded AVs' own routes (config.json's ``route`` or ``ends``), each segmented.

    ``avs`` are config.json's ``scenario.avs``; ``vehicle`` its ``scenario.vehicle`` (the AV's size sets the
    segments' margins). AVs without a route of their own keep the network's.
    """
    if getattr(net, "graph", None) is None:
        return net
    from cosim.core.dynamics import VehicleParams
    from networks.sumonet import with_av_routes

    routes = {}
    for a in avs:
        if a.get("route"):
            routes[a["id"]] = list(a["route"])
        elif a.get("ends"):
            path = net.graph.route(*a["ends"])
            if path is not None:
                routes[a["id"]] = path
    return with_av_routes(net, routes, VehicleParams(**vehicle)) if vehicle else with_av_routes(net, routes)


def network_geometry(spec: str | dict, source: str = "config.json", avs: Sequence[dict] = (),
                     vehicle: dict | None = None) -> tuple[Any, list[Any], list[Any], list[Any]]:
    """Boundary, spots (a lot's, or a road's shoulder places), segments and background of a run's network.

    ``spec`` is the scenario's ``network`` field as recorded: a built-in name or a ``[network]`` table;
    ``avs`` and ``vehicle`` the recorded AVs and their size: the segments are every AV's route's
    (:func:`with_recorded_routes`, :func:`drawn_segments`). The background is :func:`network_background`.
    """
    import networks

    net = with_recorded_routes(networks.resolve(spec, source), avs, vehicle)
    spots = list(net.lot.spots) if net.lot else [r.spot for r in net.roadside]
    return net.boundary, spots, drawn_segments(net, [a["id"] for a in avs]), network_background(net)


def run_geometry(run: RunFolder) -> tuple[Any, list[Any], list[Any], list[Any]]:
    """:func:`network_geometry` of a run folder: its network with its AVs' own routes."""
    scen = run.config["scenario"]
    return network_geometry(run.network, run.source, scen.get("avs") or (), scen.get("vehicle"))


def save_figure(fig: Any, path: Path, dpi: int = 110) -> Path:
    """Save ``fig`` to ``path`` and close it."""
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_run(run_dir: Path | str, out: Path | None = None) -> Path:
    """Draw the picture of a run folder into ``out`` (default ``RUN_DIR/trajectories.png``)."""
    run = load(run_dir)
    fig, _ = run_figure(run, *run_geometry(run))
    return save_figure(fig, Path(out) if out else run.path / "trajectories.png")


def plot_trajectories(out: Path, boundary: Any, spots: list[Any], segments: list[Any], av_ids: list[str],
                      background: Sequence[Any] = ()) -> Path:
    """Draw ``out/trajectories.png`` of the finished run in ``out`` over the given geometry.

    ``av_ids`` is the run's AVs; the picture takes them (and everything else) from the run folder.
    ``background`` is :func:`network_background`.
    """
    run = load(out)
    missing = [a for a in av_ids if a not in run.av_ids]
    if missing:
        raise ValueError(f"AVs {missing} are not in {out}/config.json")
    fig, _ = run_figure(run, boundary, spots, segments, background)
    return save_figure(fig, Path(out) / "trajectories.png")
