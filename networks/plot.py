"""Draw places: ``python -m networks.plot [OUT_DIR]`` writes ``<OUT_DIR>/<name>.png``.

It draws every built-in network, the example tables of :data:`EXAMPLES` (a user lot and a user road as a
scenario file describes them) and the places of the built-in junction scenarios. ``OUT_DIR`` defaults to
``docs/img``. Each plot shows the drivable boundary, the AV's segments (roads; junction crossings in
orange) with their exit poses, the parking spots (lots) and the shoulder places (roads); a SUMO network
is drawn from its ``.net.xml`` (every lane and junction shape), in ENU metres.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import networks
from networks.network import Network

EXAMPLES: dict[str, dict] = {
    "user-lot": {"kind": "lot", "name": "user-lot", "rows": 1, "spots_per_row": 6, "spot_width": 2.5,
                 "spot_length": 5.0, "aisle_width": 7.0, "margin": 5.0},
    "user-lot-wide": {"kind": "lot", "name": "user-lot-wide", "rows": 2, "spots_per_row": 3, "spot_width": 4.0,
                      "spot_length": 8.0, "aisle_width": 20.0, "margin": 6.0},
    "user-lot-angled": {"kind": "lot", "name": "user-lot-angled", "rows": 2, "spots_per_row": 5, "spot_width": 2.6,
                        "spot_length": 5.0, "aisle_width": 6.0, "margin": 4.0, "spot_angle": 60},
    "user-road": {"kind": "road", "name": "user-road", "pieces": [[200.0, 0.0], [125.0, 0.008], [200.0, 0.0]],
                  "layout": "two-lane", "width": 12.0, "segment_length": 50.0},
    "user-road-shared": {"kind": "road", "name": "user-road-shared", "pieces": [[150.0, 0.0], [100.0, -0.01]],
                         "layout": "shared", "width": 8.0, "segment_length": 40.0},
}  # fmt: skip
"""``[network]`` tables drawn into docs/img (docs/networks.md shows them)."""
SCENES = ("unmarked-crossroads", "unmarked-t-junction", "unmarked-roundabout", "unmarked-merge", "unmarked-town")
"""Built-in scenarios whose ``[network]`` table is a junction scene."""


def plot_network(net: Network, path: Path) -> Path:
    """Draw ``net`` into ``path`` (PNG) and return it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    minx, miny, maxx, maxy = net.boundary.bounds
    if net.graph is not None:
        lanes, junctions = net.graph.drawing()
        minx, miny, maxx, maxy = _bounds(lanes + junctions)
    aspect = (maxy - miny + 10) / (maxx - minx + 10)
    fig, ax = plt.subplots(figsize=(10, max(2.5, min(10, 10 * aspect))))
    if net.graph is not None:
        for g in lanes:
            ax.fill(*g.exterior.xy, color="0.9", ec="0.7", lw=0.3)
        for g in junctions:
            ax.fill(*g.exterior.xy, color="0.75", ec="0.55", lw=0.3)
    ax.fill(*net.boundary.exterior.xy, color="0.85" if net.graph is None else "#cfe3cf", label="drivable")
    for i, s in enumerate(net.segments):
        colour = "tab:orange" if s.kind == "junction" else ("tab:blue" if i % 2 else "tab:cyan")
        ax.plot(*s.polygon.exterior.xy, color=colour, lw=0.8)
        e = s.exit_pose
        tip = (e.x + 4 * math.cos(e.h), e.y + 4 * math.sin(e.h))
        ax.annotate("", tip, (e.x, e.y), arrowprops={"arrowstyle": "->", "color": "tab:red"})
    if net.reference_line is not None:
        ax.plot(*net.reference_line.xy, color="k", lw=0.5, ls="--", label="reference line")
    if net.lot is not None:
        visitors = set(next(iter(net.visits.values())).areas) if net.visits else set()
        for sp in net.lot.spots:
            pa = f"pa_{sp.id}"
            ax.fill(*sp.polygon().exterior.xy, color="tab:orange" if pa in visitors else "white", ec="k", lw=0.5)
            ax.text(sp.x, sp.y, sp.id, ha="center", va="center", fontsize=7)
    for r in net.roadside:
        ax.fill(*r.spot.polygon().exterior.xy, color="tab:gray", ec="k", lw=0.5)
        ax.text(r.spot.x, r.spot.y, r.spot.id, ha="center", va="center", fontsize=7, color="w")
    for e in net.source.edges:  # access roads of a busy lot lie outside the AV's boundary
        if e.id.startswith("lot_"):
            n = {p.id: p for p in net.source.nodes}
            a, b = n[e.from_node], n[e.to_node]
            ax.plot([a.x, b.x], [a.y, b.y], color="0.6", lw=6, solid_capstyle="butt")
    ax.set_aspect("equal")
    ax.set_title(f"{net.name}: {net.description}", fontsize=8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _bounds(geoms: list) -> tuple[float, float, float, float]:
    b = [g.bounds for g in geoms]
    return min(v[0] for v in b), min(v[1] for v in b), max(v[2] for v in b), max(v[3] for v in b)


def main(argv: list[str] | None = None) -> int:
    """Write one PNG per built-in network, example table and junction scene."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib

    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else Path("docs/img")
    for name in networks.names():
        print(plot_network(networks.get(name), out / f"{name}.png"))
    for name, table in EXAMPLES.items():
        print(plot_network(networks.resolve(table, f"{name}.toml"), out / f"{name}.png"))
    for name in SCENES:
        path = Path(__file__).resolve().parent / "scenarios" / f"{name}.toml"
        table = tomllib.loads(path.read_text(encoding="utf-8"))["network"]
        print(plot_network(networks.resolve(table, str(path)), out / f"{name}.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
