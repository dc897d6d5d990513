"""Draw the built-in networks: ``python -m networks.plot [OUT_DIR]`` writes ``<OUT_DIR>/<name>.png``.

``OUT_DIR`` defaults to ``docs/img``. Each plot shows the drivable boundary, the AV's segments (roads) with
their exit poses, the parking spots (lots) and the shoulder places (roads), in ENU metres.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import networks
from networks.network import Network


def plot_network(net: Network, path: Path) -> Path:
    """Draw ``net`` into ``path`` (PNG) and return it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    minx, miny, maxx, maxy = net.boundary.bounds
    aspect = (maxy - miny + 10) / (maxx - minx + 10)
    fig, ax = plt.subplots(figsize=(10, max(2.5, min(10, 10 * aspect))))
    ax.fill(*net.boundary.exterior.xy, color="0.85", label="drivable")
    for i, s in enumerate(net.segments):
        ax.plot(*s.polygon.exterior.xy, color="tab:blue" if i % 2 else "tab:cyan", lw=0.8)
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


def main(argv: list[str] | None = None) -> int:
    """Write one PNG per built-in network."""
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else Path("docs/img")
    for name in networks.names():
        print(plot_network(networks.get(name), out / f"{name}.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
