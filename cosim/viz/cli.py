"""The ``plot``, ``render`` and ``export`` subcommands of ``cosim`` (registered by :func:`add_commands`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def _plot(args: argparse.Namespace) -> int:
    from cosim.viz.folder import check_output, load
    from cosim.viz.plot import plot_run

    run = load(args.run_dir)
    out = check_output(args.out or run.path / "trajectories.png", (".png",), args.force)
    print(f"cosim: {plot_run(run.path, out)}")
    return 0


def _render(args: argparse.Namespace) -> int:
    from cosim.viz.render import render

    r = render(args.run_dir, args.out, fps=args.fps, follow=args.follow, force=args.force)
    print(f"cosim: {r.frames} frames at {r.fps:g} fps in {r.path} ({r.seconds:.1f} s)")
    return 0


def _export(args: argparse.Namespace) -> int:
    from cosim.viz.export import export

    print(f"cosim: {export(args.run_dir, args.format, args.out, force=args.force)}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``plot``, ``render`` and ``export`` to the ``cosim`` subcommands ``sub``."""
    p = sub.add_parser("plot", help="draw a recorded run's trajectories.png (runs made with --no-plot)")
    p.add_argument("run_dir", type=Path, help="a run folder written by cosim run")
    p.add_argument("--out", type=Path, default=None, help="PNG file (default RUN_DIR/trajectories.png)")
    p.add_argument("--force", action="store_true", help="overwrite an existing picture")
    p.set_defaults(func=_plot)

    r = sub.add_parser("render", help="an animation of a recorded run: MP4 or GIF")
    r.add_argument("run_dir", type=Path, help="a run folder written by cosim run")
    r.add_argument("--out", type=Path, required=True, help="video file: FILE.mp4 or FILE.gif")
    r.add_argument("--fps", type=float, default=10.0, help="frames per second of sim time (default 10)")
    r.add_argument(
        "--follow", default=None, help="AV id the view follows (default: the whole lot; on a road the first AV)"
    )
    r.add_argument("--force", action="store_true", help="overwrite an existing --out")
    r.set_defaults(func=_render)

    e = sub.add_parser("export", help="a recorded run's trajectories as Parquet, SUMO FCD or INTERACTION tracks")
    e.add_argument("run_dir", type=Path, help="a run folder written by cosim run")
    # no argparse choices: an unknown format is a UserError (one line, exit 2) like every other bad value
    e.add_argument("--format", required=True, help="parquet | fcd | tracks (docs/viz.md)")
    e.add_argument("--out", type=Path, required=True, help="output file")
    e.add_argument("--force", action="store_true", help="overwrite an existing --out")
    e.set_defaults(func=_export)
