"""Scenario studies on Ray: ``cosim study`` runs them, ``cosim report`` tabulates them.

``cosim study STUDY.toml --out DIR`` runs every seeded episode of a grid of scenarios and controllers as real
``cosim run`` processes; ``cosim report DIR`` makes the tables and plots.

An entry point: it runs ``cosim run`` as a subprocess and reads run folders; it never imports controllers.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path


def add_study_commands(sub: argparse._SubParsersAction,
                       controller_names: Callable[[], list[str] | Callable[[str], str | None]]) -> None:
    """Register ``study`` and ``report`` on the ``cosim`` parser.

    `controller_names` lists ``cosim run``'s controllers or makes a check of one controller spec
    (:func:`cosim.study.spec.load`).
    """
    s = sub.add_parser("study", help="run a study file's seeded episodes on Ray (resumable)")
    s.add_argument("study_file", type=Path, help="a study TOML file (docs/studies.md), e.g. studies/parking.toml")
    s.add_argument("--out", type=Path, required=True, help="study folder: one run folder per episode, episodes.parquet")
    s.add_argument("--workers", type=int, default=None,
                   help="episodes at once (default: CPUs of this machine or the cluster over episode.cpus)")
    s.add_argument("--address", default=None, help="a Ray cluster's address (ray start --head); default: local")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=lambda a: _study(a, controller_names))

    r = sub.add_parser("report", help="markdown tables and plots of a study folder (report.md)")
    r.add_argument("study_dir", type=Path, help="a folder written by cosim study")
    r.add_argument("--complete", action="store_true",
                   help="only the seeds every cell has finished (a study stopped early or still running)")
    r.set_defaults(func=_report)


def _study(args: argparse.Namespace, controller_names: Callable[[], list[str] | Callable[[str], str | None]]) -> int:
    from cosim.study import spec
    from cosim.study.engine import StudyConfig, main

    study = spec.load(args.study_file, controller_names())
    return main(StudyConfig(study, args.out, args.workers, args.address, not args.no_progress))


def _report(args: argparse.Namespace) -> int:
    from cosim.study.report import main

    return main(args.study_dir, args.complete)
